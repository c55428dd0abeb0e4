"""How cells run: set each cell up (its data, its corrupted env, the model's `SequenceInfo`), host its model
(in a worker process by default, `viobench.worker`), drive the one step loop, then score the trajectory and
fill the record.

    rec = run_cell(cell)                         # one cell
    recs = run_cells(cells)                      # several cells of one batch-capable model, stepped together

The model only ever sees observations (`reveal_ground_truth` is always False) and the `SequenceInfo`; the
runner reads ground truth itself, after the loop, to score the trajectory (`viobench.scoring`). With
`isolation="process"` (the default) the model lives in a fresh worker process that has none of the
runner's objects; `isolation="none"` calls it in this process (debugging, and the benchmarks' baseline).

The loop (`drive`) serves one cell and a batch alike: `host.reset(infos, seeds)`, then
`host.step([obs_i or None]) -> env_i.step(estimate_i)` until every episode is over. With one cell the model's
`reset` and `step` are called; with B > 1 cells its `reset_batch` and `step_batch` (`viobench.tasks`), and a
finished cell's slot gets None. An exception from the model, a malformed or non-finite estimate, a limit, or
the worker's death makes a failed record naming the reason and the frame; it never stops the grid. Cells of a
batch see the same observations and send the same actions as alone, so their records are equal but for
`VOLATILE_FIELDS` (timing).

Timings: `ms_per_frame` is the model's own time (measured around the model's call, in its process; a
batch call's time is shared among its active slots), `env_ms_per_frame` the env's (`env.step`, corruptions
included), `ipc_ms_per_frame` what the worker's transport added per frame, `worker_start_s` the worker's
start (interpreter, imports, building the model). Peak memory is the model's process's (`viobench.memory`).

Workers never write files: without `out`, a record carries its trajectory files as `artifacts` (bytes),
which the grid's driver writes before the record (`write_artifacts`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable
from typing import Sequence as Seq

import numpy as np

from viobench import atomic
from viobench.cell_record import CellFailure, base_record, comparable_record, error_text, failed_record  # noqa: F401
from viobench.cells import Cell, dataset_checksum, expand_corruptions, make_cells, parse_frames  # noqa: F401
from viobench.memory import PeakMemory
from viobench.model_host import InProcessHost, ModelCallError
from viobench.results import ResultRecord
from viobench.trajectory_io import kitti_text, tum_text
from viobench.worker import Limits, ProcessHost, WorkerFailure

ISOLATIONS = ("process", "none")


@dataclass(eq=False)
class CellRun:
    """One cell in progress: its record, env, current observation, the model's `SequenceInfo`, counters."""

    cell: Cell
    rec: ResultRecord
    t_wall: float
    entry: Any = None
    env: Any = None
    seq: Any = None
    obs: Any = None
    info: Any = None
    n_steps: int = 0
    model_s: float = 0.0
    env_s: float = 0.0
    extra: dict = field(default_factory=dict)

    def fail(self, f: CellFailure) -> None:
        self.rec.status = {"state": "failed", "reason": f.reason, "frame": f.frame, "error_type": f.error_type}


# ------------------------------------------------------------------ data
_OPENED: dict[tuple, Any] = {}


def open_cell_sequence(cell: Cell):
    """The cell's Sequence, kept open per process (images are memory-mapped, reading is lazy)."""
    from viobench.data import open_sequence

    key = (cell.dataset, cell.root, cell.raw_root, cell.sequence)
    seq = _OPENED.get(key)
    if seq is None:
        if cell.dataset == "kitti" and cell.root is None:
            raise ValueError("a kitti cell needs a root")
        seq = open_sequence(cell.sequence, root=cell.root, raw_root=cell.raw_root, progress=False)
        if len(_OPENED) >= 8:
            _OPENED.pop(next(iter(_OPENED)))
        _OPENED[key] = seq
    return seq


def use_sequence(cell: Cell, seq) -> None:
    """Serve `seq` (e.g. an in-memory sequence of a benchmark) as `cell`'s data in this process."""
    _OPENED[(cell.dataset, cell.root, cell.raw_root, cell.sequence)] = seq


def check_requirements(requires: Seq[str], seq, model: str) -> None:
    """CellFailure ("MissingRequirement") when `seq` lacks the IMU or the right camera that `model` requires."""
    if "imu" in requires and seq.imu is None:
        raise CellFailure(f"model {model!r} requires IMU, which sequence {seq.name} "
                          f"({seq.source.kind}, {seq.source.root}) does not have", None, "MissingRequirement")
    if "stereo" in requires and 1 not in seq.cameras:
        raise CellFailure(f"model {model!r} requires stereo images, but sequence {seq.name} "
                          f"({seq.source.kind}, {seq.source.root}) has no right camera (image_1)", None,
                          "MissingRequirement")


def frame_range(frames: tuple[int, int | None] | None, sequence: str, n: int) -> tuple[int, int]:
    """(start, stop) of a cell's frame slice in a sequence of `n` frames; CellFailure ("BadFrames") if it
    does not fit."""
    if frames is None:
        return 0, n
    start, stop = frames
    stop = n if stop is None else stop
    if not (0 <= start < stop <= n) or stop - start < 2:
        raise CellFailure(f"frames {start}:{stop} do not fit sequence {sequence} with {n} frames "
                          "(need 0 <= START, START + 2 <= STOP <= frames)", None, "BadFrames")
    return start, stop


def setup_cell(run: CellRun) -> None:
    """Open the data, check the model's requirements and the frame range, build and reset the env, and give
    `run.info`; raises CellFailure."""
    from viobench.corruptions import describe
    from viobench.env import make_kitti_env
    from viobench.registry import get_model_entry, sequence_info

    cell, rec = run.cell, run.rec
    try:
        run.entry = entry = get_model_entry(cell.model)
        rec.model["requires"] = list(entry.requires)
        rec.model["source"] = entry.source
        run.seq = seq = open_cell_sequence(cell)
        rec.dataset["source"] = seq.source.kind
        check_requirements(entry.requires, seq, cell.model)
        start, stop = frame_range(cell.frames, cell.sequence, len(seq))
        rec.dataset["frames"] = [start, stop]
        rec.dataset["n_frames"] = stop - start
        run.env = env = make_kitti_env(seq, corruption=cell.corruption, severity=cell.severity, seed=cell.seed,
                                       stereo=cell.stereo, image_size=cell.image_size, imu_window=cell.imu_window,
                                       corruption_params=cell.corruption_params, reveal_ground_truth=False)
        run.obs, _ = env.reset(seed=cell.seed, options={"start": start, "stop": stop})
        rec.corruption["applied"] = describe(env)
        run.info = sequence_info(env)
    except CellFailure:
        raise
    except Exception as e:
        raise CellFailure(f"setup failed: {error_text(e)}", None, type(e).__name__) from e


def check_estimate(est, frame: int) -> None:
    """CellFailure for a non-finite pose or covariance."""
    if not np.isfinite(est.pose).all():
        raise CellFailure(f"non-finite estimate at frame {frame}: {np.array2string(est.pose, precision=4)}",
                          frame, "NonFiniteEstimate")
    if est.covariance is not None and not np.isfinite(est.covariance).all():
        raise CellFailure(f"non-finite covariance at frame {frame}", frame, "NonFiniteEstimate")


# ------------------------------------------------------------------ the loop
def drive(runs: list[CellRun], host) -> None:
    """Reset the hosted model, then step every run's env with its estimates until all episodes are over."""
    from viobench.registry import Estimate

    B = len(runs)
    active = [True] * B

    def fail_active(text: str, error_type: str | None, frames: list, detail: str = "") -> None:
        for i, r in enumerate(runs):
            if active[i]:
                at = "" if frames[i] is None else f" at frame {frames[i]}"
                r.fail(CellFailure(f"{text}{at}{detail}", frames[i], error_type))
                active[i] = False

    try:
        dt = host.reset([r.info for r in runs], [r.cell.seed for r in runs])
    except (ModelCallError, WorkerFailure) as e:
        return fail_active(_failure_text(e), e.error_type, [None] * B, getattr(e, "detail", ""))
    for r in runs:
        r.rec.timing["reset_ms"] = dt / B * 1e3
    perf = time.perf_counter
    while any(active):
        frames = [int(r.obs["index"]) if active[i] else None for i, r in enumerate(runs)]
        try:
            res = host.step([r.obs if active[i] else None for i, r in enumerate(runs)])
        except (ModelCallError, WorkerFailure) as e:
            return fail_active(_failure_text(e), e.error_type, frames, getattr(e, "detail", ""))
        except TypeError as e:  # the observation could not be laid out for the worker
            return fail_active(f"env observation could not be sent: {e}", "BadObservation", frames)
        n_active = sum(active)
        for i, r in enumerate(runs):
            if not active[i]:
                continue
            f = frames[i]
            r.model_s += res.seconds / n_active
            try:
                if res.slot_errors[i] is not None:
                    etype, text = res.slot_errors[i]
                    verb = "model.step_batch gave" if B > 1 else "model.step raised"
                    raise CellFailure(f"{verb} {text} at frame {f}", f, etype)
                est = Estimate(res.poses[i], res.covariances[i] if res.has_cov[i] else None)
                check_estimate(est, f)
                try:
                    t0 = perf()
                    r.obs, _, terminated, truncated, _ = r.env.step(est.as_action())
                    r.env_s += perf() - t0
                except Exception as e:
                    raise CellFailure(f"env.step raised {error_text(e)} at frame {f}", f, type(e).__name__) from e
            except CellFailure as failure:
                r.fail(failure)
                active[i] = False
                continue
            r.n_steps += 1
            if terminated or truncated:
                r.rec.status = {"state": "ok", "reason": None, "frame": None, "error_type": None}
                active[i] = False


def _failure_text(e: ModelCallError | WorkerFailure) -> str:
    return f"{e.call} raised {e.text}" if isinstance(e, ModelCallError) else e.text


def make_host(entry, cell: Cell, slots: int, example_obs, *, isolation: str = "process",
              limits: Limits | None = None, model_factory: Callable[[], Any] | None = None):
    """The host of one model instance for `slots` cells: a worker process, or this process."""
    if isolation == "none":
        return InProcessHost(entry, cell.model_config, slots, model_factory)
    if isolation != "process":
        raise ValueError(f"unknown isolation {isolation!r}; one of {', '.join(ISOLATIONS)}")
    if os.name != "posix":
        raise ValueError("model worker processes need a POSIX system (Linux, macOS); run with --isolation none "
                         "(no isolation, no limits)")
    return ProcessHost(entry, cell.model_config, slots, example_obs, limits, model_factory)


def _host_group(runs: list[CellRun], isolation: str, limits: Limits | None, model_factory) -> None:
    """Build one host for the runs (same model, same observation layout), drive them, record its figures."""
    mem = PeakMemory() if isolation == "none" else None
    try:
        host = make_host(runs[0].entry, runs[0].cell, len(runs), runs[0].obs, isolation=isolation, limits=limits,
                         model_factory=model_factory)
    except (ValueError, TypeError) as e:
        for r in runs:
            r.fail(CellFailure(f"setup failed: {error_text(e)}", None, type(e).__name__))
        return
    figures: dict = {}
    try:
        try:
            ready = host.start()
        except WorkerFailure as e:
            for r in runs:
                r.fail(CellFailure(e.text + e.detail, None, e.error_type))
            return
        except Exception as e:
            for r in runs:
                r.fail(CellFailure(f"setup failed: {error_text(e)}", None, type(e).__name__))
            return
        if not ready:  # the class said it batches, the instance does not: one by one
            host.close()
            host = None
            for r in runs:
                _host_group([r], isolation, limits, model_factory)
            return
        drive(runs, host)
        _collect_diagnostics(runs, host)
    finally:
        if host is not None:
            figures = host.close() or {}
            for r in runs:
                t = r.rec.timing
                t["isolation"] = host.isolation
                if isinstance(host, ProcessHost):
                    t["worker_start_s"] = host.startup_s
                    t["ipc_ms_per_frame"] = host.ipc_s / max(1, sum(x.n_steps for x in runs)) * 1e3
                t.update(figures if figures else (mem.summary() if mem is not None else {}))


def _collect_diagnostics(runs: list[CellRun], host) -> None:
    """Each run's `model.diagnostics()` into its record; a model that fails to report fails no cell."""
    if not any(r.n_steps for r in runs):
        return
    try:
        diags = host.diagnostics()
    except Exception as e:  # nothing about diagnostics may stop the grid
        text = (_failure_text(e) if isinstance(e, (ModelCallError, WorkerFailure))
                else f"diagnostics could not be read: {error_text(e)}")
        for r in runs:
            if r.n_steps:
                r.rec.diagnostics = {"error": text}
        return
    for r, d in zip(runs, diags):
        if r.n_steps and d is not None:
            r.rec.diagnostics = d


# ------------------------------------------------------------------ after the loop
def finish_cell(run: CellRun, out: str | Path | None = None, *, plot: bool = False) -> ResultRecord:
    """After the loop: the timings, the trajectory files (artifacts), the score (ground truth read here) and
    the plot; closes the env and returns the record."""
    from viobench import scoring

    cell, rec, env, seq, n_steps = run.cell, run.rec, run.env, run.seq, run.n_steps
    timing = rec.timing
    timing["frames"] = n_steps
    if n_steps:
        timing["ms_per_frame"] = run.model_s / n_steps * 1e3
        timing["env_ms_per_frame"] = run.env_s / n_steps * 1e3
    if env is not None and n_steps:
        base = env.unwrapped
        frames = base.estimated_frames()
        times = base.estimated_times()
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                est_poses = base.estimated_poses()
        except Exception as e:
            est_poses = np.zeros((0, 4, 4))
            if rec.ok:
                run.fail(CellFailure(f"the composed trajectory could not be formed: {error_text(e)}", None,
                                     "NonFiniteTrajectory"))
        bad = scoring.first_implausible(est_poses, frames)
        if bad is not None:
            keep = int(np.searchsorted(frames, bad.frame))
            est_poses, times, frames = est_poses[:keep], times[:keep], frames[:keep]
            if rec.ok:
                run.fail(bad)
        if len(est_poses):
            rec.artifacts[f"trajectories/{cell.cell_id}.kitti.txt"] = kitti_text(est_poses).encode()
            rec.artifacts[f"trajectories/{cell.cell_id}.tum.txt"] = tum_text(times, est_poses).encode()
            rec.files["kitti"] = f"trajectories/{cell.cell_id}.kitti.txt"
            rec.files["tum"] = f"trajectories/{cell.cell_id}.tum.txt"
        gt = None
        if seq is not None and seq.poses is not None and len(frames):
            from viobench.geometry import invert

            P = np.asarray(seq.poses, dtype=np.float64)[frames]
            gt = invert(P[0]) @ P
        if rec.ok:
            t0 = time.perf_counter()
            if gt is None:
                rec.metrics = scoring.unscored(cell.alignment, "no ground truth for this sequence: not scored")
            else:
                covs = base.estimated_covariances()[: len(frames)]
                have_cov = len(covs) > 1 and np.isfinite(covs[1:]).all()
                try:
                    rec.metrics = scoring.score(gt, est_poses, cell.alignment, covs if have_cov else None)
                    if not have_cov and np.isfinite(covs[1:]).any():
                        rec.metrics["note"] = "covariances given for some frames only: uncertainty not scored"
                except Exception as e:
                    rec.metrics = None
                    rec.status = scoring.scoring_failure(e)
            timing["score_s"] = time.perf_counter() - t0
        if plot:
            _plot(run, gt, est_poses)
    if env is not None:
        try:
            env.close()
        except Exception:
            pass
    timing["wall_s"] = time.perf_counter() - run.t_wall
    if out is not None:
        write_artifacts(out, rec)
    return rec


def _plot(run: CellRun, gt, est_poses) -> None:
    """The cell's trajectory plot: the estimate aligned as it was scored (unaligned when it was not)."""
    from viobench.cell_plot import trajectory_png

    cell, rec = run.cell, run.rec
    try:
        shown, label = est_poses, "estimate (unaligned)"
        if rec.ok and gt is not None and rec.metrics and rec.metrics.get("ate_trans_m") is not None:
            from viobench.alignment import align

            used = rec.metrics["alignment"]
            shown, _ = align(gt, est_poses, used)
            label = f"estimate ({used}-aligned)"
        title = f"{cell.label()}{'' if rec.ok else ' FAILED'}"
        if rec.ok and rec.metrics and rec.metrics.get("ate_trans_m") is not None:
            title += f"\nATE {rec.metrics['ate_trans_m']:.2f} m ({rec.metrics['alignment']})"
            if rec.metrics.get("t_rel_pct") is not None:
                title += f", t_rel {rec.metrics['t_rel_pct']:.2f} %"
        rec.artifacts[f"plots/{cell.cell_id}.png"] = trajectory_png(title, gt, shown, label)
        rec.files["plot"] = f"plots/{cell.cell_id}.png"
    except Exception as e:  # a plot must never fail a cell
        rec.files["plot"] = None
        rec.status.setdefault("warnings", []).append(f"plot failed: {error_text(e)}")


def write_artifacts(out: str | Path, rec: ResultRecord) -> None:
    """Write a record's artifacts (trajectory files, plot) under `out`, atomically, and forget them."""
    out = Path(out)
    for rel, data in rec.artifacts.items():
        atomic.write_bytes(out / rel, data)
    rec.artifacts = {}


# ------------------------------------------------------------------ entry points
def run_cells(cells: Iterable[Cell], out: str | Path | None = None, *, plot: bool = False,
              model_factory: Callable[[], Any] | None = None, limits: Limits | None = None,
              isolation: str = "process") -> list[ResultRecord]:
    """Run cells of one model and configuration together (one cell: `reset`/`step`; several:
    `reset_batch`/`step_batch`); one record per cell, in the cells' order; never raises for a model's or the
    data's failure. Cells whose observations differ in shape get separate model instances."""
    cells = list(cells)
    if len({(c.model, c.model_config_hash) for c in cells}) > 1:
        raise ValueError("a batch holds cells of one model and configuration, got "
                         f"{sorted({c.model for c in cells})}")
    runs = [CellRun(c, base_record(c), time.perf_counter()) for c in cells]
    groups: dict[tuple, list[CellRun]] = {}
    for r in runs:
        try:
            setup_cell(r)
        except CellFailure as f:
            r.fail(f)
            continue
        key = tuple((k, np.shape(v), np.asarray(v).dtype.str) for k, v in r.obs.items())
        groups.setdefault(key, []).append(r)
    for group in groups.values():
        _host_group(group, isolation, limits, model_factory)
    return [finish_cell(r, out, plot=plot) for r in runs]


def run_cell(cell: Cell, out: str | Path | None = None, *, plot: bool = False,
             model_factory: Callable[[], Any] | None = None, limits: Limits | None = None,
             isolation: str = "process") -> ResultRecord:
    """Run one cell and return its record; never raises for a model's or the data's failure.

    With `out`, the trajectory files (and the plot) are written under it (`trajectories/<cell_id>.kitti.txt`,
    `.tum.txt`, `plots/<cell_id>.png`); without, they ride along as `record.artifacts` for the caller to
    write (`write_artifacts`). `model_factory` replaces the registry's factory (benchmarks).
    """
    return run_cells([cell], out, plot=plot, model_factory=model_factory, limits=limits, isolation=isolation)[0]
