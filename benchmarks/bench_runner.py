"""Runner overhead per frame beyond the model itself, on one core.

Usage: python benchmarks/bench_runner.py [--sequence 04] [--root R] [--frames 200] [--repeats 3] [--synthetic]

Three loops over the same frames with a do-nothing model (returns a constant 6-vector):

- env:    the raw env loop, `env.step(zeros)` (reading, corrupting nothing: corruption "none");
- model:  the model alone, `model.step(obs)` on prepared observations;
- runner: `viobench.runner.run_cell` (env + model + as_estimate + finiteness checks + timing, then scoring and
          formatting the trajectory files in memory), and `run_grid` (plus writing files and the store).

Overhead per frame = runner - env - model. Figures are the best of --repeats, in ms per frame. The embedded
sequence is read from the decoded cache (prepared first if missing); --synthetic uses an in-memory sequence
of native size instead, to time the runner without the data layer.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import CONSTANT_STEP, ConstantModel, machine, one_core, register_constant_model  # noqa: E402

one_core()

import numpy as np  # noqa: E402

from viobench.env import make_kitti_env  # noqa: E402
from viobench import runner  # noqa: E402

STEP = np.array(CONSTANT_STEP)
MODEL = register_constant_model()


def best(fn, repeats: int) -> float:
    out = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", default="04")
    ap.add_argument("--root", default=None, help="a KITTI root (default: the embedded dataset)")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--synthetic", action="store_true")
    args = ap.parse_args()

    if args.synthetic:
        sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
        from synthetic import make_sequence

        seq = make_sequence(max(args.frames, 2), size=(1226, 370), name=args.sequence)
        runner._OPENED[("embedded", None, None, seq.name)] = seq  # the runner reads this in-memory sequence
        cell = runner.Cell(model=MODEL, sequence=seq.name, frames=(0, args.frames), checksum="synthetic")
    else:
        cell = runner.make_cells([MODEL], sequences=[args.sequence],
                                 dataset="kitti" if args.root else "embedded", root=args.root,
                                 frames=(0, args.frames), progress=True)[0]
        seq = runner._open_sequence(cell)
    n = min(args.frames, len(seq))
    for k in range(n):  # page the frames in before timing
        seq.image(k, 0)

    env = make_kitti_env(seq, corruption="none", seed=0)

    def env_loop():
        env.reset(seed=0, options={"start": 0, "stop": n})
        done = False
        while not done:
            _, _, done, _, _ = env.step(STEP)

    obs_list = []
    obs, _ = env.reset(seed=0, options={"start": 0, "stop": n})
    for _ in range(n):
        obs_list.append(obs)
        obs, _, done, _, _ = env.step(STEP)
    model = ConstantModel()

    def model_loop():
        for o in obs_list:
            model.step(o)

    recs = []

    def cell_run():
        recs.append(runner.run_cell(cell))

    def grid_run():
        with tempfile.TemporaryDirectory() as d:
            runner.run_grid([cell], d, runner.LocalExecutor(1), progress=False)

    t_env = best(env_loop, args.repeats) / n * 1e3
    t_model = best(model_loop, args.repeats) / n * 1e3
    t_cell = best(cell_run, args.repeats) / n * 1e3
    t_grid = best(grid_run, args.repeats) / n * 1e3
    rec = recs[-1]
    assert rec.ok, rec.status
    score_ms = rec.timing["score_s"] * 1e3
    print(f"# {machine()}")
    print(f"# sequence {seq.name} ({'synthetic' if args.synthetic else seq.source.kind}), {n} frames, "
          f"{seq.image_size[0]}x{seq.image_size[1]}, best of {args.repeats}")
    print(f"{'loop':<34} {'ms/frame':>9}")
    print(f"{'env alone (env.step)':<34} {t_env:>9.3f}")
    print(f"{'model alone (do-nothing step)':<34} {t_model:>9.4f}")
    print(f"{'run_cell (loop + score + files)':<34} {t_cell:>9.3f}")
    print(f"{'run_grid (+ write files, store)':<34} {t_grid:>9.3f}")
    print(f"{'runner overhead, run_cell':<34} {t_cell - t_env - t_model:>9.3f}   "
          f"(of which scoring {score_ms / n:.3f})")
    print(f"{'runner overhead, run_grid':<34} {t_grid - t_env - t_model:>9.3f}   "
          f"(a fixed {(t_grid - t_cell) * n:.0f} ms per cell for the store and the files)")
    print(f"# the record's own timing: model {rec.timing['ms_per_frame']:.4f} ms/frame, "
          f"env {rec.timing['env_ms_per_frame']:.3f} ms/frame, peak memory {rec.timing['peak_mem_mb']} MB "
          f"({rec.timing['peak_mem_method']})")


if __name__ == "__main__":
    main()
