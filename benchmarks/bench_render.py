"""Benchmark: rendered frames per second of viobench's procedural KITTI renderer, on one core.

    python benchmarks/bench_render.py [--frames N] [--sequence 04] [--synthetic] [--depth]

Uses the real KITTI ground-truth poses and intrinsics of ``--sequence`` shipped with the embedded
dataset (the same world and camera that `viobench data prepare` renders); ``--synthetic`` uses a
synthetic drive with the intrinsics of sequence 04 (fx=fy=707.0912, cx=601.8873, cy=183.1104, 1226x370).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import machine  # noqa: E402

from viobench.data.render import Renderer  # noqa: E402
from viobench.data.world import build_world  # noqa: E402
from viobench.geometry import make_pose  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

K04 = np.array([[707.0912, 0, 601.8873], [0, 707.0912, 183.1104], [0, 0, 1.0]])


def synthetic_poses(n: int = 600) -> np.ndarray:
    """A drive: straight, a 90-degree left curve, straight; ~1 m per frame, gentle pitch/roll wobble."""
    yaw, x, z = 0.0, 0.0, 0.0
    out = []
    for k in range(n):
        rate = np.deg2rad(1.5) if 200 <= k < 260 else 0.0
        yaw -= rate
        x += np.sin(yaw)
        z += np.cos(yaw)
        R = Rotation.from_euler("yxz", [yaw, 0.01 * np.sin(k / 17), 0.008 * np.sin(k / 23)]).as_matrix()
        out.append(make_pose(R, [x, 0.02 * np.sin(k / 9), z]))
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--sequence", default="04")
    ap.add_argument("--synthetic", action="store_true", help="a synthetic drive instead of the real poses")
    ap.add_argument("--depth", action="store_true", help="also return the depth map")
    ap.add_argument("--seed", type=int, default=None, help="world seed (default: the cache's seed)")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    if not args.synthetic:
        from viobench.data import cache

        poses, P0, _ = cache._pose_and_calib(args.sequence)
        K = P0[:, :3]
        W, H = cache.IMAGE_SIZE[args.sequence]
        seed = cache.WORLD_SEED + int(args.sequence) if args.seed is None else args.seed
        source = f"KITTI {args.sequence} ground truth ({len(poses)} poses)"
    else:
        poses = synthetic_poses()
        K, W, H = K04, 1226, 370
        seed = args.seed or 0
        source = "synthetic trajectory (KITTI 04 intrinsics)"

    print(f"machine: {machine()}; cv2 threads={cv2.getNumThreads()}")
    print(f"poses: {source}; image {W}x{H}")
    t0 = time.perf_counter()
    world = build_world(poses, seed)
    t1 = time.perf_counter()
    ren = Renderer(world, K, W, H)
    t2 = time.perf_counter()
    print(f"build_world {t1 - t0:.2f} s ({world.n_buildings} buildings, {world.n_trees} trees, "
          f"{world.n_poles} poles); Renderer init {t2 - t1:.2f} s")
    n = min(args.frames, len(poses))
    frames = np.linspace(0, len(poses) - 1, n).astype(int)
    ren.render(poses[frames[0]], return_depth=args.depth)  # warm-up
    times = []
    for k in frames:
        t = time.perf_counter()
        ren.render(poses[k], return_depth=args.depth)
        times.append(time.perf_counter() - t)
    times = np.array(times)
    print(f"frames {n}: {n / times.sum():.1f} frames/s (mean {1e3 * times.mean():.1f} ms, "
          f"median {1e3 * np.median(times):.1f} ms, max {1e3 * times.max():.1f} ms)")


if __name__ == "__main__":
    main()
