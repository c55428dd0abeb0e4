"""A minimal episode loop for the baselines' tests, benchmarks and measurements (the full runner is `viobench run`).

`run_episode(model, env, start, stop)` resets the model with the env's `SequenceInfo`, feeds it every
observation and returns the env (whose `estimated_poses()` / `estimated_covariances()` hold the result) and
the per-step wall times. A model's exceptions propagate; non-finite poses raise `RuntimeError`.
"""

from __future__ import annotations

import time

import numpy as np

from viobench.model_api import as_estimate, sequence_info


def run_episode(model, env, start: int | None = None, stop: int | None = None, seed: int = 0):
    """Drive `model` through one episode of `env`; returns (env.unwrapped, per-step seconds)."""
    opts = {}
    if start is not None:
        opts["start"] = start
    if stop is not None:
        opts["stop"] = stop
    obs, _ = env.reset(options=opts)
    model.reset(sequence_info(env), seed)
    times = []
    while True:
        t0 = time.perf_counter()
        est = as_estimate(model.step(obs))
        times.append(time.perf_counter() - t0)
        if not np.all(np.isfinite(est.pose)):
            raise RuntimeError(f"non-finite pose at frame {int(obs['index'])}")
        obs, _, term, trunc, _ = env.step(est.as_action())
        if term or trunc:
            break
    return env.unwrapped, np.asarray(times)
