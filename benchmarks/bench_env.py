"""Replay-env speed: env steps/s at native resolution for `none`, each corruption and `all`, on one core.

Usage: python benchmarks/bench_env.py [--sequence 04] [--root R] [--frames 200] [--repeats 3] [--synthetic]
Reads the embedded sequence from the decoded cache (prepared first if missing); --synthetic replays an
in-memory synthetic sequence of native size (1226x370) instead, to time the env without the data layer.
Each figure is the best of --repeats passes over the first --frames frames (reset excluded).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine, one_core  # noqa: E402

one_core()

import numpy as np  # noqa: E402

from viobench.corruptions import ALL_ORDER  # noqa: E402
from viobench.env import make_kitti_env  # noqa: E402


def _sequence(args):
    if args.synthetic:
        sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
        from synthetic import make_sequence

        return make_sequence(max(args.frames, 2), size=(1226, 370), name=args.sequence)
    from viobench.data import open_sequence

    return open_sequence(args.sequence, root=args.root)


def bench(seq, corruption: str, frames: int, repeats: int, stereo: bool) -> tuple[float, float]:
    env = make_kitti_env(seq, corruption=corruption, seed=0, stereo=stereo)
    action = {"pose": np.zeros(6)}
    best, reset_s = 0.0, float("inf")
    stop = min(len(seq), frames)
    for k in range(stop):  # warm-up: page in the cached frames before timing
        seq.image(k, 0)
    for _ in range(repeats):
        t0 = time.perf_counter()
        env.reset(seed=0, options={"start": 0, "stop": stop})
        reset_s = min(reset_s, time.perf_counter() - t0)
        t0 = time.perf_counter()
        n = 0
        terminated = False
        while not terminated:
            _, _, terminated, _, _ = env.step(action)
            n += 1
        best = max(best, n / (time.perf_counter() - t0))
    return best, reset_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", default="04")
    ap.add_argument("--root", default=None)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--stereo", action="store_true")
    ap.add_argument("--synthetic", action="store_true")
    args = ap.parse_args()
    seq = _sequence(args)
    print(f"machine: {machine()}")
    src = "synthetic in-memory" if args.synthetic else f"{seq.source.kind} ({seq.source.root})"
    print(f"sequence {seq.name}: {len(seq)} frames, {seq.image_size[0]}x{seq.image_size[1]}, {src}, "
          f"{'stereo' if args.stereo else 'left only'}, first {min(len(seq), args.frames)} frames")
    bench(seq, "none", args.frames, 1, args.stereo)  # warm-up: allocator and page cache
    print(f"{'corruption':<16} {'steps/s':>8} {'reset_ms':>9}")
    for c in ("none",) + ALL_ORDER + ("all",):
        sps, reset_s = bench(seq, c, args.frames, args.repeats, args.stereo)
        print(f"{c:<16} {sps:>8.0f} {reset_s * 1e3:>9.1f}")


if __name__ == "__main__":
    main()
