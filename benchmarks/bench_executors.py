"""Cells per minute of the local and the Ray executor on one machine, and Ray's overhead per cell.

Usage: python benchmarks/bench_executors.py [--cpus 2] [--frames 0:10] [--repeats 1] [--no-ray]

A small grid over the test fixture `tests/data/kitti_mini` (sequence 06): a cheap model (a constant
relative pose) x the 7 conditions of `--corruption every` x 2 seeds (14 cells of --frames each), so that
the executor's cost shows rather than the model's. Each executor runs the whole grid into a fresh output
folder (`run_grid`: store writes included):

- local-1:      `LocalExecutor(1)`: the envs in this process, each cell's model in its worker process;
- local-N:      `LocalExecutor(N)`, a process pool of --cpus workers (forked, so the pool start is cheap);
- ray-N:        `RayExecutor` on a local Ray instance of --cpus CPUs, started once before timing
                (its start-up is reported apart); one Ray task per cell.

Overhead of Ray per cell = (ray-N wall - local-N wall) / cells. Figures are the best of --repeats.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine, register_constant_model  # noqa: E402

from viobench.grid import LocalExecutor, make_cells, run_grid  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MINI = ROOT / "tests" / "data" / "kitti_mini"
MODEL = register_constant_model()


def timed(cells, make_executor, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as out:
            ex = make_executor()
            t0 = time.perf_counter()
            s = run_grid(cells, out, ex, progress=False)
            dt = time.perf_counter() - t0
            assert len(s.records) == len(cells) and not s.failed, [r.reason for r in s.failed]
        best = min(best, dt)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--frames", default="0:10")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args()

    cells = make_cells([MODEL], ["every"], sequences=["06"], seeds=[int(s) for s in args.seeds.split(",")],
                       dataset="kitti", root=MINI, frames=args.frames, progress=False)
    n = len(cells)
    print(f"# {machine()}")
    print(f"# grid: {n} cells ({MODEL} x every x seeds {args.seeds}), kitti_mini 06 frames {args.frames}")
    rows = [("local-1", timed(cells, lambda: LocalExecutor(1), args.repeats)),
            (f"local-{args.cpus}", timed(cells, lambda: LocalExecutor(args.cpus), args.repeats))]
    if not args.no_ray:
        import ray

        from ray import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[__name__])
        t0 = time.perf_counter()
        ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
        start = time.perf_counter() - t0
        from viobench.ray_executor import RayExecutor

        timed(cells[:2], RayExecutor, 1)  # warm the workers (imports) once
        rows.append((f"ray-{args.cpus}", timed(cells, RayExecutor, args.repeats)))
        ray.shutdown()
        print(f"# ray.init(num_cpus={args.cpus}): {start:.1f} s (not in the figures); workers warmed on 2 cells")
    print(f"{'executor':<10} {'wall_s':>8} {'s/cell':>8} {'cells/min':>10}")
    for name, wall in rows:
        print(f"{name:<10} {wall:>8.2f} {wall / n:>8.3f} {60 * n / wall:>10.1f}")
    if not args.no_ray:
        local_n, ray_n = rows[1][1], rows[2][1]
        print(f"ray overhead per cell vs local-{args.cpus}: {(ray_n - local_n) / n * 1e3:+.0f} ms")


if __name__ == "__main__":
    main()
