"""IMU-state UKF speed: the vectorized filter (as shipped) against one model call per sigma point, side by side.

Usage: python benchmarks/bench_imu_filter.py [--model ukf-vio] [--sequence 04] [--frames 150]
          [--corruption none] [--repeats 2]
Runs the model over the first --frames frames twice per repeat, alternating the shipped filter and the
per-sigma-point reference (`ImuStateFilter(vectorized=False)`), and prints the filter's own time (predict,
output, update) and the model's step time per frame, their ratio, and whether the two runs' outputs are
identical to the bit (they must be).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine, one_core  # noqa: E402

one_core()

import numpy as np  # noqa: E402

import viobench.baselines.imu_state as imu_state  # noqa: E402
from viobench.baselines.episode import run_episode  # noqa: E402
from viobench.env import make_kitti_env  # noqa: E402
from viobench.registry import create_model  # noqa: E402

TIMED = ("predict", "output", "update", "skip", "mahalanobis2", "zero_motion_update")
spent: Counter = Counter()


def _timed(name: str):
    method = getattr(imu_state.ImuStateFilter, name)

    def run(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return method(self, *args, **kwargs)
        finally:
            spent["filter"] += time.perf_counter() - t0

    return run


for _name in TIMED:
    setattr(imu_state.ImuStateFilter, _name, _timed(_name))


class _Filtered:
    """The model with its IMU-state filter switched to the vectorized or the per-sigma-point form."""

    def __init__(self, model, vectorized: bool):
        self.model, self.vectorized = model, vectorized

    def reset(self, info, seed):
        self.model.reset(info, seed)
        if not isinstance(getattr(self.model, "filter", None), imu_state.ImuStateFilter):
            raise SystemExit(f"{type(self.model).__name__} has no IMU-state filter (`.filter`); try --model ukf-vio")
        self.model.filter.vectorized = self.vectorized

    def step(self, obs):
        return self.model.step(obs)


def _run(args, vectorized: bool):
    env = make_kitti_env(args.sequence, root=args.root, corruption=args.corruption, seed=0, stereo=True)
    stop = min(args.frames, len(env.unwrapped.sequence))
    spent.clear()
    base, times = run_episode(_Filtered(create_model(args.model), vectorized), env, 0, stop)
    n = len(times)
    return base.estimated_poses(), base.estimated_covariances(), 1000 * spent["filter"] / n, 1000 * times.sum() / n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="ukf-vio", help="a model whose `.filter` is an ImuStateFilter")
    ap.add_argument("--sequence", default="04")
    ap.add_argument("--root", default=None)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--corruption", default="none")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)
    print(machine())
    rows = {True: [], False: []}
    same = True
    for _ in range(args.repeats):
        ref = _run(args, vectorized=False)
        new = _run(args, vectorized=True)
        rows[False].append(ref[2:])
        rows[True].append(new[2:])
        same &= np.array_equal(ref[0], new[0]) and np.array_equal(ref[1], new[1])
    f_ref, s_ref = np.median(rows[False], axis=0)
    f_new, s_new = np.median(rows[True], axis=0)
    print(f"{args.model} seq {args.sequence} {args.corruption} {args.frames} frames, median of {args.repeats}:")
    print(f"  per sigma point: filter {f_ref:6.1f} ms/frame, step {s_ref:6.1f} ms/frame")
    print(f"  vectorized:      filter {f_new:6.1f} ms/frame, step {s_new:6.1f} ms/frame")
    print(f"  filter {f_ref / f_new:.2f}x faster, step {s_ref / s_new:.2f}x; outputs identical to the bit: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
