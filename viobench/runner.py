"""How one grid cell runs (`run_cell`), and the runner's public API (cells from `viobench.cells`, executors and
`run_grid` from `viobench.grid`, re-exported here).

    cells = make_cells(models=["stereo-vo"], corruptions=["none", "all"], sequences=["04", "07", "10"])
    summary = run_grid(cells, "results/", LocalExecutor(jobs=4))

One cell (`run_cell`): open the sequence, refuse clearly when the model needs IMU or stereo that the sequence
lacks, build the corrupted env, hand the model a `SequenceInfo` (calibration, no ground truth) and its
seed, then loop `obs -> as_estimate(model.step(obs)) -> env.step(estimate.as_action())` over the frames.
The model only ever sees observations (`reveal_ground_truth` is always False) and the `SequenceInfo`; the
runner reads ground truth itself, after the loop, to score the trajectory with
`viobench.metrics.evaluate_trajectory`. An exception in the model or the env, or a non-finite estimate,
makes a failed record naming the reason and the frame; it never stops the grid.

Timings: `ms_per_frame` is the model's own time (`model.step`, `time.perf_counter`), `env_ms_per_frame` the
env's (`env.step`, corruptions included). Peak memory: the process's peak resident set during the cell.
On Linux the kernel's high-water mark (`VmHWM`) is reset by writing 5 to `/proc/self/clear_refs` when the
cell starts and read when it ends (`peak_mem_method: "VmHWM"`, exact and free); elsewhere it is
`resource.getrusage(RUSAGE_SELF).ru_maxrss` at the end (`"ru_maxrss"`, the process's lifetime peak, an
upper bound when several cells share a worker). `peak_mem_delta_mb` is the growth over the resident set at
the cell's start. (`tracemalloc` is too slow for per-frame work, and misses native allocations.)

Cells are identified by `Cell.hash`: sha256 of the canonical JSON (sorted keys, no spaces) of the model
name and full configuration (registry defaults included), the corruption string, severity and parameter
overrides, the sequence, the seed, the dataset source and checksum, the frame range, the env settings
(stereo, image size, IMU window) and the alignment. The data root is not part of it: the checksum is.

Executors run cells and yield records as they complete; `run_grid` (the driver) is the only writer of the
store. Workers never write files: a record carries its trajectory files as `artifacts` (bytes), which the
driver writes before the record (so a distributed backend only has to ship records back).
"""

from __future__ import annotations

import io
import platform
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable
from typing import Sequence as Seq

import numpy as np

from viobench import atomic
from viobench.cells import (  # noqa: F401  (the runner's public API includes the cells)
    CELL_HASH_VERSION,
    DATASETS,
    EVERY,
    Cell,
    canonical_json,
    dataset_checksum,
    expand_corruptions,
    make_cells,
    parse_frames,
    parse_severity,
    sha256_hex,
)
from viobench.results import ResultRecord, now_iso
from viobench.trajectory_io import kitti_text, tum_text


# ===================================================================== one cell
class CellFailure(Exception):
    """A cell could not produce a trajectory: `reason` and the `frame` where it stopped (None: before)."""

    def __init__(self, reason: str, frame: int | None = None, error_type: str | None = None):
        super().__init__(reason)
        self.reason, self.frame, self.error_type = reason, frame, error_type


_GIT: str | None = None


def git_commit() -> str:
    """The git commit of the viobench source tree, or 'unknown' (not a checkout, or git missing)."""
    global _GIT
    if _GIT is None:
        src = Path(__file__).resolve().parent.parent
        try:
            out = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True,
                                 timeout=5)
            sha = out.stdout.strip()
            _GIT = sha if out.returncode == 0 and re.fullmatch(r"[0-9a-f]{40}", sha) else "unknown"
            if _GIT != "unknown":
                dirty = subprocess.run(["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
                                       capture_output=True, text=True, timeout=5)
                if dirty.returncode == 0 and dirty.stdout.strip():
                    _GIT += "+dirty"
        except (OSError, subprocess.SubprocessError):
            _GIT = "unknown"
    return _GIT


def versions() -> dict[str, str]:
    from viobench import __version__

    return {"viobench": __version__, "git_commit": git_commit(), "python": platform.python_version(),
            "numpy": np.__version__}


# ------------------------------------------------------------ memory
def _vm_kb(field_name: str) -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field_name + ":"):
                    return float(line.split()[1])
    except OSError:
        return None
    return None


class PeakMemory:
    """Peak resident memory of this process over a span of work (see the module docstring)."""

    def __init__(self) -> None:
        self.start_mb = (_vm_kb("VmRSS") or 0.0) / 1024.0
        self.method = "ru_maxrss"
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # reset the high-water mark (Linux >= 4.0)
            if _vm_kb("VmHWM") is not None:
                self.method = "VmHWM"
        except OSError:
            pass

    def peak_mb(self) -> float:
        if self.method == "VmHWM":
            v = _vm_kb("VmHWM")
            if v is not None:
                return v / 1024.0
        import resource

        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


# ------------------------------------------------------------ helpers
_OPENED: dict[tuple, Any] = {}


def _open_sequence(cell: Cell):
    """The cell's Sequence, kept open per worker process (images are memory-mapped, reading is lazy)."""
    from viobench.data import open_sequence

    key = (cell.dataset, cell.root, cell.raw_root, cell.sequence)
    seq = _OPENED.get(key)
    if seq is None:
        root = cell.root
        if cell.dataset == "kitti" and root is None:
            raise ValueError("a kitti cell needs a root")
        seq = open_sequence(cell.sequence, root=root, raw_root=cell.raw_root, progress=False)
        if len(_OPENED) >= 8:
            _OPENED.pop(next(iter(_OPENED)))
        _OPENED[key] = seq
    return seq


def _check_requirements(requires: Seq[str], seq, cell: Cell) -> None:
    if "imu" in requires and seq.imu is None:
        raise CellFailure(f"model {cell.model!r} requires IMU, which sequence {seq.name} "
                          f"({seq.source.kind}, {seq.source.root}) does not have", None, "MissingRequirement")
    if "stereo" in requires and 1 not in seq.cameras:
        raise CellFailure(f"model {cell.model!r} requires stereo images, but sequence {seq.name} "
                          f"({seq.source.kind}, {seq.source.root}) has no right camera (image_1)", None,
                          "MissingRequirement")


def _frame_range(cell: Cell, n: int) -> tuple[int, int]:
    if cell.frames is None:
        return 0, n
    start, stop = cell.frames
    stop = n if stop is None else stop
    if not (0 <= start < stop <= n) or stop - start < 2:
        raise CellFailure(f"frames {start}:{stop} do not fit sequence {cell.sequence} with {n} frames "
                          "(need 0 <= START, START + 2 <= STOP <= frames)", None, "BadFrames")
    return start, stop


SOURCE_OF = {"embedded": "embedded-rendered", "kitti": "kitti"}  # what a record names as its dataset source


def _base_record(cell: Cell) -> ResultRecord:
    return ResultRecord(
        cell_hash=cell.hash, cell_id=cell.cell_id, cell=cell.key(),
        model={"name": cell.model, "config": cell.model_config, "config_hash": cell.model_config_hash,
               "requires": [], "source": None},
        corruption={"spec": cell.corruption, "severity": cell.severity, "params": cell.corruption_params,
                    "seed": cell.seed, "applied": None},
        dataset={"source": SOURCE_OF.get(cell.dataset, cell.dataset), "sequence": cell.sequence,
                 "checksum": cell.checksum, "root": cell.root,
                 "frames": None if cell.frames is None else list(cell.frames), "n_frames": None},
        env={"stereo": cell.stereo, "image_size": None if cell.image_size is None else list(cell.image_size),
             "imu_window": cell.imu_window},
        metrics=None, alignment=cell.alignment,
        timing={"ms_per_frame": None, "env_ms_per_frame": None, "reset_ms": None, "score_s": None, "wall_s": None,
                "frames": 0, "peak_mem_mb": None, "peak_mem_delta_mb": None, "peak_mem_method": None},
        status={"state": "failed", "reason": "not run", "frame": None, "error_type": None},
        versions=versions(), files={"kitti": None, "tum": None, "plot": None}, created=now_iso())


def _error_text(e: BaseException) -> str:
    msg = str(e) or repr(e)
    return f"{type(e).__name__}: {msg}"


def _plot_png(title: str, gt: np.ndarray | None, est: np.ndarray, est_label: str) -> bytes:
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 6), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    if gt is not None and len(gt):
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], color="0.3", lw=2, label="ground truth")
        ax.plot(gt[0, 0, 3], gt[0, 2, 3], "ko", ms=5)
    if len(est):
        ax.plot(est[:, 0, 3], est[:, 2, 3], color="tab:red", lw=1.2, label=est_label)
    ax.set_xlabel("x [m] (right)")
    ax.set_ylabel("z [m] (forward)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


@dataclass(eq=False)
class CellRun:
    """One cell in progress (the runner's and `viobench.batching`'s shared state): its record, env, the
    current observation, the model's `SequenceInfo`, and the counters the timing fields come from."""

    cell: Cell
    rec: ResultRecord
    t_wall: float
    env: Any = None
    seq: Any = None
    obs: Any = None
    info: Any = None
    mem: "PeakMemory | None" = None
    n_steps: int = 0
    model_s: float = 0.0
    env_s: float = 0.0

    def fail(self, f: "CellFailure") -> None:
        self.rec.status = {"state": "failed", "reason": f.reason, "frame": f.frame, "error_type": f.error_type}


def setup_cell(run: CellRun) -> None:
    """Open the data, check the model's requirements and the frame range, build and reset the env, and give
    `run.info`; raises CellFailure (everything but the model: `create_model` is the caller's)."""
    from viobench.corruptions import describe
    from viobench.env import make_kitti_env
    from viobench.registry import get_model_entry, sequence_info

    cell, rec = run.cell, run.rec
    try:
        entry = get_model_entry(cell.model)
        rec.model["requires"] = list(entry.requires)
        rec.model["source"] = entry.source
        run.seq = seq = _open_sequence(cell)
        rec.dataset["source"] = seq.source.kind
        _check_requirements(entry.requires, seq, cell)
        start, stop = _frame_range(cell, len(seq))
        rec.dataset["frames"] = [start, stop]
        rec.dataset["n_frames"] = stop - start
        run.env = env = make_kitti_env(seq, corruption=cell.corruption, severity=cell.severity, seed=cell.seed,
                                       stereo=cell.stereo, image_size=cell.image_size, imu_window=cell.imu_window,
                                       corruption_params=cell.corruption_params, reveal_ground_truth=False)
        run.mem = PeakMemory()
        run.obs, _ = env.reset(seed=cell.seed, options={"start": start, "stop": stop})
        rec.corruption["applied"] = describe(env)
        run.info = sequence_info(env)
    except CellFailure:
        raise
    except Exception as e:
        raise CellFailure(f"setup failed: {_error_text(e)}", None, type(e).__name__) from e


def build_model(cell: Cell, model_factory: Callable[[], Any] | None = None):
    """The cell's model (`create_model` with its configuration); raises CellFailure('setup failed: ...')."""
    from viobench.registry import create_model

    try:
        return model_factory() if model_factory is not None else create_model(cell.model, **cell.model_config)
    except Exception as e:
        raise CellFailure(f"setup failed: {_error_text(e)}", None, type(e).__name__) from e


def check_estimate(est, frame: int) -> None:
    """CellFailure for a non-finite pose or covariance."""
    if not np.isfinite(est.pose).all():
        raise CellFailure(f"non-finite estimate at frame {frame}: {np.array2string(est.pose, precision=4)}",
                          frame, "NonFiniteEstimate")
    if est.covariance is not None and not np.isfinite(est.covariance).all():
        raise CellFailure(f"non-finite covariance at frame {frame}", frame, "NonFiniteEstimate")


def run_cell(cell: Cell, out: str | Path | None = None, *, plot: bool = False,
             model_factory: Callable[[], Any] | None = None) -> ResultRecord:
    """Run one cell and return its record; never raises for a model's or the data's failure.

    With `out`, the trajectory files (and the plot) are written under it (`trajectories/<cell_id>.kitti.txt`,
    `.tum.txt`, `plots/<cell_id>.png`); without, they ride along as `record.artifacts` for the caller to
    write (`write_artifacts`). `model_factory` replaces `create_model` (benchmarks).
    """
    run = CellRun(cell, _base_record(cell), time.perf_counter())
    try:
        setup_cell(run)
        run_model(run, build_model(cell, model_factory))
    except CellFailure as f:
        run.fail(f)
    return finish_cell(run, out, plot=plot)


def run_model(run: CellRun, model) -> None:
    """`model.reset`, then `obs -> model.step -> env.step` until the episode ends; the record's state is
    "ok" afterwards. Raises CellFailure (naming the frame) for an exception or a non-finite estimate."""
    from viobench.registry import as_estimate

    cell, env, obs, timing = run.cell, run.env, run.obs, run.rec.timing
    try:
        t0 = time.perf_counter()
        model.reset(run.info, cell.seed)
        timing["reset_ms"] = (time.perf_counter() - t0) * 1e3
    except Exception as e:
        raise CellFailure(f"model.reset raised {_error_text(e)}", None, type(e).__name__) from e
    perf = time.perf_counter
    while True:
        frame = int(obs["index"])
        try:
            t0 = perf()
            out_ = model.step(obs)
            t1 = perf()
            run.model_s += t1 - t0
            est = as_estimate(out_)
        except Exception as e:
            raise CellFailure(f"model.step raised {_error_text(e)} at frame {frame}", frame,
                              type(e).__name__) from e
        check_estimate(est, frame)
        try:
            t0 = perf()
            obs, _, terminated, truncated, _ = env.step(est.as_action())
            run.env_s += perf() - t0
        except Exception as e:
            raise CellFailure(f"env.step raised {_error_text(e)} at frame {frame}", frame,
                              type(e).__name__) from e
        run.n_steps += 1
        if terminated or truncated:
            break
    run.rec.status = {"state": "ok", "reason": None, "frame": None, "error_type": None}


def finish_cell(run: CellRun, out: str | Path | None = None, *, plot: bool = False) -> ResultRecord:
    """After the loop: the timings, the trajectory files (artifacts), the score (ground truth read here) and
    the plot; closes the env and returns the record."""
    from viobench.metrics import evaluate_trajectory

    cell, rec, env, seq, n_steps = run.cell, run.rec, run.env, run.seq, run.n_steps
    timing = rec.timing
    timing["frames"] = n_steps
    if n_steps:
        timing["ms_per_frame"] = run.model_s / n_steps * 1e3
        timing["env_ms_per_frame"] = run.env_s / n_steps * 1e3
    mem = run.mem
    if mem is not None:
        peak = mem.peak_mb()
        timing.update(peak_mem_mb=round(peak, 1), peak_mem_delta_mb=round(max(0.0, peak - mem.start_mb), 1),
                      peak_mem_method=mem.method)

    # ---- the trajectory, the score (ground truth read here, after the loop) and the files
    if env is not None and n_steps:
        base = env.unwrapped
        est_poses = base.estimated_poses()
        times = base.estimated_times()
        frames = base.estimated_frames()
        rec.artifacts[f"trajectories/{cell.cell_id}.kitti.txt"] = kitti_text(est_poses).encode()
        rec.artifacts[f"trajectories/{cell.cell_id}.tum.txt"] = tum_text(times, est_poses).encode()
        rec.files["kitti"] = f"trajectories/{cell.cell_id}.kitti.txt"
        rec.files["tum"] = f"trajectories/{cell.cell_id}.tum.txt"
        gt = None
        if seq is not None and seq.poses is not None:
            from viobench.geometry import invert

            P = np.asarray(seq.poses, dtype=np.float64)[frames]
            gt = invert(P[0]) @ P
        shown, label = est_poses, "estimate (unaligned)"
        if rec.ok:
            t0 = time.perf_counter()
            if gt is None:
                rec.metrics = {**{k: None for k in ("ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg",
                                                   "t_rel_pct", "r_rel_deg_per_100m", "nees_mean",
                                                   "coverage_1sigma", "coverage_2sigma")},
                               "alignment": cell.alignment, "averaging": "per sequence", "units": {},
                               "detail": None, "note": "no ground truth for this sequence: not scored"}
            else:
                covs = base.estimated_covariances()
                have_cov = len(covs) > 1 and np.isfinite(covs[1:]).all()
                try:
                    m = evaluate_trajectory(gt, est_poses, alignment=cell.alignment,
                                            covariances=covs if have_cov else None)
                    rec.metrics = {**m.values(), "units": dict(m.units), "detail": m.to_dict()}
                    if not have_cov and np.isfinite(covs[1:]).any():
                        rec.metrics["note"] = "covariances given for some frames only: uncertainty not scored"
                    from viobench.alignment import align

                    shown, _ = align(gt, est_poses, cell.alignment)
                    label = f"estimate ({cell.alignment}-aligned)"
                except Exception as e:
                    rec.status = {"state": "failed", "reason": f"scoring failed: {_error_text(e)}", "frame": None,
                                  "error_type": type(e).__name__}
            timing["score_s"] = time.perf_counter() - t0
        if plot:
            try:
                state = "" if rec.ok else " FAILED"
                title = f"{cell.label()}{state}"
                if rec.ok and rec.metrics and rec.metrics.get("ate_trans_m") is not None:
                    title += f"\nATE {rec.metrics['ate_trans_m']:.2f} m ({cell.alignment})"
                    if rec.metrics.get("t_rel_pct") is not None:
                        title += f", t_rel {rec.metrics['t_rel_pct']:.2f} %"
                rec.artifacts[f"plots/{cell.cell_id}.png"] = _plot_png(title, gt, shown, label)
                rec.files["plot"] = f"plots/{cell.cell_id}.png"
            except Exception as e:  # a plot must never fail a cell
                rec.files["plot"] = None
                rec.status.setdefault("warnings", []).append(f"plot failed: {_error_text(e)}")
    if env is not None:
        try:
            env.close()
        except Exception:
            pass
    timing["wall_s"] = time.perf_counter() - run.t_wall
    if out is not None:
        write_artifacts(out, rec)
    return rec


def write_artifacts(out: str | Path, rec: ResultRecord) -> None:
    """Write a record's artifacts (trajectory files, plot) under `out`, atomically, and forget them."""
    out = Path(out)
    for rel, data in rec.artifacts.items():
        atomic.write_bytes(out / rel, data)
    rec.artifacts = {}


def failed_record(cell: Cell, reason: str, error_type: str | None = None) -> ResultRecord:
    """A failed record for a cell that never produced one (e.g. its worker process died)."""
    rec = _base_record(cell)
    rec.status = {"state": "failed", "reason": reason, "frame": None, "error_type": error_type}
    return rec


# what differs legitimately between two runs of the same cell: when it ran, how long it took and how much
# memory it used (timing also names the executor)
VOLATILE_FIELDS = ("created", "timing")


def comparable_record(rec: ResultRecord) -> dict[str, Any]:
    """A record as plain JSON without `VOLATILE_FIELDS`: what must be equal, bit for bit, between executors
    (local, Ray) and batch sizes for the same cell on the same code and machine. The trajectory files are
    compared separately (their bytes)."""
    d = rec.to_dict()
    for k in VOLATILE_FIELDS:
        d.pop(k, None)
    return d



# The executors and the grid driver live in `viobench.grid` (which imports this module); they are reachable
# from here too, loaded on first use (PEP 562), so importing either module first works.
_GRID_NAMES = frozenset({"CellTask", "Executor", "GridSummary", "LocalExecutor", "_worker_init", "execute_task",
                         "run_grid", "run_task", "task_failed_records"})


def __getattr__(name: str):
    if name in _GRID_NAMES:
        from viobench import grid

        return getattr(grid, name)
    raise AttributeError(f"module 'viobench.runner' has no attribute {name!r}")
