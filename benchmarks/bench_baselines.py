"""Baseline speed: ms per frame of `stereo-vo`, `imu-only` and `ukf-vio` on one core (model time only).

Usage: python benchmarks/bench_baselines.py [--sequence 04] [--root R] [--frames 150] [--corruption none]
          [--models stereo-vo,imu-only,ukf-vio] [--metrics]
Times each model's `step` over the first --frames frames of the sequence (the env's own time excluded;
the episode's first frame excluded). --metrics also prints ATE / RPE / t_rel of the run against ground
truth (the model never sees it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine, one_core  # noqa: E402

one_core()

import numpy as np  # noqa: E402

from viobench.baselines.episode import run_episode  # noqa: E402
from viobench.env import make_kitti_env  # noqa: E402
from viobench.registry import create_model  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sequence", default="04")
    ap.add_argument("--root", default=None)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--corruption", default="none")
    ap.add_argument("--models", default="stereo-vo,imu-only,ukf-vio")
    ap.add_argument("--metrics", action="store_true")
    args = ap.parse_args(argv)
    print(machine())
    for name in args.models.split(","):
        env = make_kitti_env(args.sequence, root=args.root, corruption=args.corruption, seed=0, stereo=True)
        stop = min(args.frames, len(env.unwrapped.sequence))
        base, times = run_episode(create_model(name), env, 0, stop)
        t = times[1:] * 1000.0
        line = (f"{name:10s} seq {args.sequence} {args.corruption:5s} {len(t)} frames: "
                f"{t.mean():6.1f} ms/frame mean, {np.median(t):6.1f} median, {np.percentile(t, 95):6.1f} p95")
        if args.metrics and base.sequence.poses is not None:
            from viobench.metrics import evaluate_trajectory

            gt = np.asarray(base.sequence.poses)[base.start:base.start + len(times)]
            v = evaluate_trajectory(gt, base.estimated_poses()).values()
            line += (f" | ATE {v['ate_trans_m']:.3f} m, RPE {v['rpe_trans_m']:.3f} m, "
                     f"t_rel {v['t_rel_pct']:.2f} %")
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
