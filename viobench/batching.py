"""Batched inference: several cells of one model stepped together, so that one model call serves a batch.

    viobench run --model M --sequences 04,07,10 --seeds 0,1,2 --batch 8

A model opts in by having `reset_batch(infos, seeds)` and `step_batch(observations)` besides `reset` and
`step` (see `viobench.registry`). With `batch > 1`, `make_tasks` groups the cells of such a model that share
its configuration and env settings (stereo, image size, IMU window) into `BatchTask`s of up to
`batch` cells (different sequences, seeds, corruptions and severities); every other cell stays a
`CellTask`. An executor runs a `BatchTask` like any task (`viobench.runner.run_task`) and gets one record per
cell.

One batch (`run_batch`): each cell is set up exactly as `run_cell` does it (the same env, reset, corruption
draws and `SequenceInfo`; a cell that fails there gets its failed record and leaves the batch). The cells
left are split by observation shape (a `SyncVectorEnv` batches equal shapes and dtypes only: sequences with
different image sizes go to different vector envs), one model instance per vector env. Then

    model.reset_batch(infos, seeds)
    loop: outs = model.step_batch([obs_i or None]) -> vec.step({"pose": (B, 6), "covariance": (B, 6, 6)})

A `SyncVectorEnv` (autoreset disabled where gymnasium has the mode, masked resets otherwise) steps every
cell's env; each env is wrapped in `_Hold`, which once its episode is over (or its cell failed) ignores
further steps and resets and returns its last observation, so a finished cell is never fed a new episode
and a shorter sequence simply waits. Finished slots get `None` in `observations`. A covariance the model did
not give travels as NaN, which is what the env stores for "none". So each cell sees the same observations
and sends the same actions as with batch size 1, and its record equals batch size 1's but for
`VOLATILE_FIELDS` (timing): `ms_per_frame` is the batch call's time shared among the active slots,
`reset_ms` `reset_batch`'s shared among all, and the peak memory is the batch's.

Failures: a non-finite or malformed estimate fails only its cell; an exception from `step_batch` or
`reset_batch` fails every cell still running in that batch (the reason names the batch call and each cell's
frame); an exception from one env's step fails that cell.
"""

from __future__ import annotations

import inspect
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import gymnasium as gym
import numpy as np

from viobench.results import ResultRecord
from viobench.runner import (Cell, CellFailure, CellRun, CellTask, PeakMemory, _base_record, _error_text,
                             build_model, check_estimate, finish_cell, run_model, setup_cell, sha256_hex)

__all__ = ["BatchTask", "make_tasks", "run_batch", "supports_batching"]


def supports_batching(model_or_factory: Any) -> bool:
    """Whether a model (or its registered class) has both `reset_batch` and `step_batch`."""
    return all(callable(getattr(model_or_factory, m, None)) for m in ("reset_batch", "step_batch"))


@dataclass(frozen=True)
class BatchTask:
    """Cells of one batch-capable model run together (see the module docstring)."""

    cells: tuple[Cell, ...]
    plot: bool = False

    @property
    def key(self) -> str:
        return "batch:" + sha256_hex([c.hash for c in self.cells])

    @property
    def cell(self) -> Cell:  # the first cell, for code that labels a task by one cell
        return self.cells[0]

    def execute(self) -> list[ResultRecord]:
        return run_batch(self.cells, plot=self.plot)


def _group_key(cell: Cell) -> tuple:
    # the frame range is not part of it: each env is reset on its own, and a shorter episode waits
    return (cell.model, cell.model_config_hash, cell.stereo, cell.image_size, cell.imu_window)


def make_tasks(cells: Iterable[Cell], batch: int, *, plot: bool = False) -> list:
    """The tasks of a grid at batch size `batch`: `BatchTask`s of up to `batch` cells for batch-capable
    models (grouped as in the module docstring, in the cells' order), `CellTask`s for the rest."""
    from viobench.registry import get_model_entry

    batch = int(batch)
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    cells = list(cells)
    if batch == 1:
        return [CellTask(c, plot) for c in cells]
    capable: dict[str, bool] = {}
    groups: dict[tuple, list[Cell]] = {}
    tasks: list[Any] = []
    slot: dict[tuple, int] = {}
    for c in cells:
        if c.model not in capable:
            try:
                capable[c.model] = supports_batching(get_model_entry(c.model).factory)
            except KeyError:
                capable[c.model] = False
        if not capable[c.model]:
            tasks.append(CellTask(c, plot))
            continue
        k = _group_key(c)
        if k not in groups:
            groups[k] = []
            slot[k] = len(tasks)
            tasks.append(None)  # placeholder: the group's first task keeps the group's place
        groups[k].append(c)
    out: list[Any] = []
    for i, t in enumerate(tasks):
        if t is not None:
            out.append(t)
            continue
        k = next(k for k, s in slot.items() if s == i)
        g = groups[k]
        for j in range(0, len(g), batch):
            chunk = tuple(g[j:j + batch])
            out.append(CellTask(chunk[0], plot) if len(chunk) == 1 else BatchTask(chunk, plot))
    return out


class _Hold(gym.Wrapper):
    """Steps its env until the episode ends (or `hold()`), then ignores steps and resets, returning the last
    observation: a finished cell is never fed a new episode. Catches the env's exceptions (`error`) so one
    env cannot stop the vector env's step, and times the env's own step (`last_s`)."""

    def __init__(self, env: gym.Env, obs: Any):
        super().__init__(env)
        self.over = False
        self.last_obs = obs
        self.last_s = 0.0
        self.error: BaseException | None = None

    def hold(self) -> None:
        self.over = True

    def step(self, action):
        if self.over:
            return self.last_obs, 0.0, False, False, {}
        t0 = time.perf_counter()
        try:
            obs, reward, terminated, truncated, _ = self.env.step(action)
        except Exception as e:
            self.last_s = time.perf_counter() - t0
            self.error, self.over = e, True
            return self.last_obs, 0.0, False, False, {}
        self.last_s = time.perf_counter() - t0
        self.last_obs = obs
        if terminated or truncated:
            self.over = True
        # the info dicts are not batched (the runner reads none): it keeps the vector env's step cheap
        return obs, float(reward), bool(terminated), bool(truncated), {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if self.over:
            return self.last_obs, {}
        return self.env.reset(seed=seed, options=options)


def _vector_env(holds: list[_Hold]) -> gym.vector.SyncVectorEnv:
    fns = [(lambda h=h: h) for h in holds]
    kw: dict[str, Any] = {"copy": True, "observation_mode": "different"}
    if "autoreset_mode" in inspect.signature(gym.vector.SyncVectorEnv.__init__).parameters:
        kw["autoreset_mode"] = gym.vector.AutoresetMode.DISABLED
    return gym.vector.SyncVectorEnv(fns, **kw)


def _disabled(vec) -> bool:
    mode = getattr(gym.vector, "AutoresetMode", None)
    return mode is not None and getattr(vec, "autoreset_mode", None) == mode.DISABLED


def _shape_key(space: gym.spaces.Dict) -> tuple:
    return tuple((k, tuple(s.shape or ()), str(s.dtype)) for k, s in space.spaces.items())


def run_batch(cells: Iterable[Cell], out=None, *, plot: bool = False,
              model_factory: Callable[[], Any] | None = None) -> list[ResultRecord]:
    """Run cells of one model together through `step_batch`; one record per cell, in the cells' order (with
    artifacts, or written under `out`). The cells must share the model and its configuration."""
    cells = list(cells)
    if len({(c.model, c.model_config_hash) for c in cells}) > 1:
        raise ValueError("a batch holds cells of one model and configuration, got "
                         f"{sorted({c.model for c in cells})}")
    runs = [CellRun(c, _base_record(c), time.perf_counter()) for c in cells]
    groups: dict[tuple, list[CellRun]] = {}
    for r in runs:
        try:
            setup_cell(r)
        except CellFailure as f:
            r.fail(f)
            continue
        groups.setdefault(_shape_key(r.env.observation_space), []).append(r)
    for group in groups.values():
        _run_group(group, model_factory)
    return [finish_cell(r, out, plot=plot) for r in runs]


def _fail_all(runs: list[CellRun], active: list[bool], what: str, e: BaseException, frames: list) -> None:
    for i, r in enumerate(runs):
        if active[i]:
            at = "" if frames[i] is None else f" at frame {frames[i]}"
            r.fail(CellFailure(f"{what} raised {_error_text(e)}{at}", frames[i], type(e).__name__))
            active[i] = False


def _run_group(runs: list[CellRun], model_factory) -> None:
    from viobench.registry import as_estimate

    B = len(runs)
    try:
        model = build_model(runs[0].cell, model_factory)
    except CellFailure as f:
        for r in runs:
            r.fail(f)
        return
    if not supports_batching(model):  # the class said it batches, the instance does not: one by one
        for i, r in enumerate(runs):
            try:
                run_model(r, model if i == 0 else build_model(r.cell, model_factory))
            except CellFailure as f:
                r.fail(f)
        return
    mem = PeakMemory()
    for r in runs:
        r.mem = mem
    active = [True] * B
    perf = time.perf_counter
    try:
        t0 = perf()
        model.reset_batch([r.info for r in runs], [r.cell.seed for r in runs])
        dt = perf() - t0
    except Exception as e:
        _fail_all(runs, active, "model.reset_batch", e, [None] * B)
        return
    for r in runs:
        r.rec.timing["reset_ms"] = dt / B * 1e3
    holds = [_Hold(r.env, r.obs) for r in runs]
    vec = _vector_env(holds)
    obs = [r.obs for r in runs]
    try:
        while any(active):
            batch_obs = [obs[i] if active[i] else None for i in range(B)]
            frames = [None if o is None else int(o["index"]) for o in batch_obs]
            try:
                t0 = perf()
                outs = list(model.step_batch(batch_obs))
                dt = perf() - t0
                if len(outs) != B:
                    raise ValueError(f"step_batch returned {len(outs)} estimates for {B} observations")
            except Exception as e:
                _fail_all(runs, active, "model.step_batch", e, frames)
                break
            n_active = sum(active)
            poses = np.zeros((B, 6))
            covs = np.full((B, 6, 6), np.nan)
            for i, r in enumerate(runs):
                if not active[i]:
                    continue
                r.model_s += dt / n_active
                try:
                    try:
                        est = as_estimate(outs[i])
                    except Exception as e:
                        raise CellFailure(f"model.step_batch gave {_error_text(e)} at frame {frames[i]}",
                                          frames[i], type(e).__name__) from e
                    check_estimate(est, frames[i])
                except CellFailure as f:
                    r.fail(f)
                    active[i] = False
                    holds[i].hold()  # its env is not stepped with this frame's estimate (as with batch 1)
                    continue
                poses[i] = est.pose
                if est.covariance is not None:
                    covs[i] = est.covariance
            if not any(active):
                break
            vobs, _, term, trunc, _ = vec.step({"covariance": covs, "pose": poses})
            done = np.zeros(B, dtype=bool)
            for i, (r, h) in enumerate(zip(runs, holds)):
                if not active[i]:
                    continue
                r.env_s += h.last_s
                if h.error is not None:
                    e = h.error
                    r.fail(CellFailure(f"env.step raised {_error_text(e)} at frame {frames[i]}", frames[i],
                                       type(e).__name__))
                    active[i] = False
                    done[i] = True
                    continue
                r.n_steps += 1
                if term[i] or trunc[i]:
                    r.rec.status = {"state": "ok", "reason": None, "frame": None, "error_type": None}
                    active[i] = False
                    done[i] = True
            if done.any() and _disabled(vec):  # clear the autoreset flags; _Hold swallows the reset
                vec.reset(options={"reset_mask": done})
            obs = list(gym.vector.utils.iterate(vec.observation_space, vobs))
    finally:
        try:
            vec.close()
        except Exception:
            pass
