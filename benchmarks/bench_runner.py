"""Runner overhead per frame beyond the model itself, with the model in its worker process and in-process.

Usage: python benchmarks/bench_runner.py [--sequence 04] [--root R] [--frames 200] [--repeats 3] [--stereo]
                                         [--synthetic] [--all-cores]

Loops over the same frames with a do-nothing model (returns a constant 6-vector), side by side in one run:

- env:      the raw env loop, `env.step(zeros)` (corruption "none");
- model:    the model alone, `model.step(obs)` on prepared observations;
- in-process: `run_cell(cell, isolation="none")`, today's loop before isolation (env + model + checks +
            timing, then scoring and the trajectory files in memory);
- worker:   `run_cell(cell)`, the default: the model in its own worker process, observations through
            shared memory (`viobench.worker`);
- run_grid: the worker path plus writing the files and the store.

Worker overhead per frame: the slope of (worker - in-process) time between a cell of --frames frames and one
of half as many, so that what isolation costs once per cell (the worker's start: a fresh interpreter, imports,
building the model; its stop) is not spread over the frames; that fixed cost is printed apart. Figures are the best of --repeats, in ms per frame, on one core (both processes pinned to it)
unless --all-cores. The embedded sequence is read from the decoded cache (prepared first if missing);
--synthetic uses an in-memory sequence of native size instead.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import CONSTANT_STEP, ConstantModel, machine, one_core, register_constant_model  # noqa: E402

if "--all-cores" not in sys.argv:
    one_core()

import numpy as np  # noqa: E402

from viobench import runner  # noqa: E402
from viobench.env import make_kitti_env  # noqa: E402
from viobench.grid import LocalExecutor, run_grid  # noqa: E402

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
    ap.add_argument("--stereo", action="store_true", help="observations with both cameras")
    ap.add_argument("--synthetic", action="store_true")
    ap.add_argument("--all-cores", action="store_true", help="do not pin the processes to one core")
    args = ap.parse_args()

    if args.synthetic:
        sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
        from synthetic import make_sequence

        seq = make_sequence(max(args.frames, 2), size=(1226, 370), name=args.sequence)
        cell = runner.Cell(model=MODEL, sequence=seq.name, frames=(0, args.frames), checksum="synthetic",
                           stereo=args.stereo)
        runner.use_sequence(cell, seq)  # the runner reads this in-memory sequence
    else:
        cell = runner.make_cells([MODEL], sequences=[args.sequence],
                                 dataset="kitti" if args.root else "embedded", root=args.root,
                                 frames=(0, args.frames), progress=True)[0]
        if args.stereo:
            import dataclasses

            cell = dataclasses.replace(cell, stereo=True)
        seq = runner.open_cell_sequence(cell)
    n = min(args.frames, len(seq))
    for k in range(n):  # page the frames in before timing
        for cam in (0, 1) if args.stereo else (0,):
            seq.image(k, cam)

    env = make_kitti_env(seq, corruption="none", seed=0, stereo=args.stereo)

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

    recs: dict[str, list] = {"none": [], "process": []}
    import dataclasses

    half = dataclasses.replace(cell, frames=(0, max(2, n // 2)))
    n_half = half.frames[1]

    def cell_run(isolation, c=cell):
        return lambda: recs[isolation].append(runner.run_cell(c, isolation=isolation))

    def grid_run():
        with tempfile.TemporaryDirectory() as d:
            run_grid([cell], d, LocalExecutor(1), progress=False)

    t_env = best(env_loop, args.repeats) / n * 1e3
    t_model = best(model_loop, args.repeats) / n * 1e3
    t_none = best(cell_run("none"), args.repeats) / n * 1e3
    t_proc = best(cell_run("process"), args.repeats) / n * 1e3
    t_grid = best(grid_run, args.repeats) / n * 1e3
    h_none = best(cell_run("none", half), args.repeats) / n_half * 1e3
    h_proc = best(cell_run("process", half), args.repeats) / n_half * 1e3
    # per-frame cost from the slope between n and n_half frames; the rest is fixed per cell
    slope = ((t_proc * n - h_proc * n_half) - (t_none * n - h_none * n_half)) / (n - n_half)
    fixed_ms = (t_proc - t_none) * n - slope * n
    rec, rec0 = recs["process"][-1], recs["none"][-1]
    assert rec.ok and rec0.ok, (rec.status, rec0.status)
    start_ms = min(r.timing["worker_start_s"] for r in recs["process"]) * 1e3
    ipc = min(r.timing["ipc_ms_per_frame"] for r in recs["process"])
    score_ms = rec.timing["score_s"] * 1e3
    print(f"# {machine()}")
    print(f"# sequence {seq.name} ({'synthetic' if args.synthetic else seq.source.kind}), {n} frames, "
          f"{seq.image_size[0]}x{seq.image_size[1]}{', stereo' if args.stereo else ''}, best of {args.repeats}, "
          f"{'all cores' if args.all_cores else 'one core'}")
    print(f"{'loop':<44} {'ms/frame':>9}")
    print(f"{'env alone (env.step)':<44} {t_env:>9.3f}")
    print(f"{'model alone (do-nothing step)':<44} {t_model:>9.4f}")
    print(f"{'run_cell, in-process (isolation none)':<44} {t_none:>9.3f}")
    print(f"{'run_cell, worker process (default)':<44} {t_proc:>9.3f}")
    print(f"{'run_grid, worker (+ write files, store)':<44} {t_grid:>9.3f}")
    print(f"{'runner overhead, in-process':<44} {t_none - t_env - t_model:>9.3f}   "
          f"(of which scoring {score_ms / n:.3f})")
    print(f"{'worker overhead per frame':<44} {slope:>9.3f}   "
          f"(slope {n_half} -> {n} frames; transport measured inside: {ipc:.3f})")
    print(f"{'worker fixed cost, per cell':<44} {fixed_ms:>9.1f} ms (of which the start: {start_ms:.1f} ms)")
    print(f"# the record's own timing: model {rec.timing['ms_per_frame']:.4f} ms/frame, "
          f"env {rec.timing['env_ms_per_frame']:.3f} ms/frame, model process peak {rec.timing['peak_mem_mb']} MB "
          f"({rec.timing['peak_mem_method']})")


if __name__ == "__main__":
    main()
