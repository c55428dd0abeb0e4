"""The benchmark grid: cells (model x corruption x severity x sequence x seed), how one runs, and executors.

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

import hashlib
import io
import json
import os
import platform
import re
import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Protocol, runtime_checkable
from typing import Sequence as Seq

import numpy as np

from viobench import atomic
from viobench.results import ResultRecord, jsonable, now_iso
from viobench.trajectory_io import kitti_text, tum_text

CELL_HASH_VERSION = 1
DATASETS = ("embedded", "kitti")
EVERY = "every"  # --corruption every: none, each single built-in corruption, all


# ===================================================================== cells
def canonical_json(obj: Any) -> str:
    return json.dumps(jsonable(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def sha256_hex(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj).encode("utf-8")).hexdigest()


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+@-]+", "-", str(text)).strip("-") or "x"


@dataclass(frozen=True, eq=False)
class Cell:
    """One point of the grid. `model_config` is the full configuration (registry defaults included)."""

    model: str
    sequence: str
    corruption: str = "none"
    severity: int | None = None  # 1..5; None = the paper's setting
    seed: int = 0
    model_config: dict[str, Any] = field(default_factory=dict)
    corruption_params: dict[str, dict[str, Any]] | None = None
    dataset: str = "embedded"  # "embedded" or "kitti"
    root: str | None = None  # data root (None: the embedded cache); not hashed
    raw_root: str | None = None  # KITTI raw root for IMU; not hashed
    checksum: str = ""  # the dataset's checksum (manifest) or fingerprint, see dataset_checksum
    frames: tuple[int, int | None] | None = None  # (start, stop); None = the whole sequence
    stereo: bool = False
    image_size: tuple[int, int] | None = None
    imu_window: int = 11
    alignment: str = "se3"

    def key(self) -> dict[str, Any]:
        """The canonical configuration the cell hash is taken over (plain JSON)."""
        return jsonable({
            "v": CELL_HASH_VERSION,
            "model": {"name": self.model, "config": self.model_config},
            "corruption": {"spec": self.corruption, "severity": self.severity, "params": self.corruption_params},
            "sequence": self.sequence, "seed": int(self.seed),
            "dataset": {"source": self.dataset, "checksum": self.checksum},
            "frames": None if self.frames is None else list(self.frames),
            "env": {"stereo": bool(self.stereo), "image_size": None if self.image_size is None else list(self.image_size),
                    "imu_window": int(self.imu_window)},
            "alignment": self.alignment,
        })

    @property
    def hash(self) -> str:
        h = self.__dict__.get("_hash")
        if h is None:
            h = sha256_hex(self.key())
            object.__setattr__(self, "_hash", h)
        return h

    @property
    def model_config_hash(self) -> str:
        return sha256_hex({"name": self.model, "config": self.model_config})

    @property
    def cell_id(self) -> str:
        sev = "paper" if self.severity is None else f"sev{self.severity}"
        fr = "" if self.frames is None else f"_f{self.frames[0]}-{'' if self.frames[1] is None else self.frames[1]}"
        return (f"{_slug(self.model)}_{_slug(self.corruption)}_{sev}_{_slug(self.sequence)}{fr}_"
                f"s{self.seed}_{self.hash[:10]}")

    def label(self) -> str:
        sev = "" if self.severity is None else f"@{self.severity}"
        return f"{self.model} {self.corruption}{sev} {self.sequence} seed {self.seed}"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Cell) and other.hash == self.hash

    def __hash__(self) -> int:
        return hash(self.hash)


def parse_frames(text: str | None) -> tuple[int, int | None] | None:
    """'START:STOP' (either may be empty) -> (start, stop or None); None or '' or ':' -> None."""
    if text is None or text.strip() in ("", ":"):
        return None
    a, sep, b = text.strip().partition(":")
    if not sep:
        raise ValueError(f"--frames must be START:STOP (e.g. 0:100, 100:), got {text!r}")
    try:
        start = int(a) if a.strip() else 0
        stop = int(b) if b.strip() else None
    except ValueError:
        raise ValueError(f"--frames must be START:STOP with integers, got {text!r}") from None
    if start < 0 or (stop is not None and stop <= start + 1):
        raise ValueError(f"--frames {text!r}: need 0 <= START and STOP > START + 1 (at least 2 frames)")
    return start, stop


def expand_corruptions(specs: Iterable[str]) -> list[str]:
    """Corruption strings of the grid: each is validated; 'every' expands to none, each built-in, all."""
    from viobench.corruptions import ALL_ORDER, parse_corruption

    out: list[str] = []
    for s in specs:
        s = s.strip()
        if not s:
            continue
        names = ["none", *ALL_ORDER, "all"] if s == EVERY else [s]
        for n in names:
            parse_corruption(n)  # a clear error for unknown names
            if n not in out:
                out.append(n)
    return out or ["none"]


def parse_severity(v: int | str | None) -> int | None:
    if v is None or v == "" or v == "paper":
        return None
    try:
        s = int(v)
    except (TypeError, ValueError):
        raise ValueError(f"severity must be 1..5 or 'paper', got {v!r}") from None
    if s not in (1, 2, 3, 4, 5):
        raise ValueError(f"severity must be 1..5 or 'paper', got {v!r}")
    return s


def dataset_checksum(dataset: str, root: str | Path | None, sequence: str) -> str:
    """The checksum of a sequence's data: the manifest's when it has one (the embedded dataset always does),
    else `fingerprint:<sha256>` over times.txt, calib files, the pose file, the IMU .mat and the names and
    sizes of the image files (cheap: it reads no image)."""
    from viobench.data import cache
    from viobench.data.odometry import read_manifest

    root = Path(cache.default_root() if root is None else root).expanduser()
    seq_dir = root / "sequences" / sequence
    _, checksum = read_manifest(seq_dir / "manifest.json")
    if checksum:
        return checksum
    h = hashlib.sha256()
    for rel in (f"sequences/{sequence}/times.txt", f"sequences/{sequence}/calib.txt",
                f"sequences/{sequence}/calib_imu.txt", f"poses/{sequence}.txt", f"imus/{sequence}.mat"):
        p = root / rel
        h.update(rel.encode())
        h.update(cache.sha256_file(p).encode() if p.is_file() else b"-")
    for d in sorted(seq_dir.glob("image_*")):
        if d.is_dir():
            for f in sorted(d.iterdir()):
                h.update(f"{d.name}/{f.name}:{f.stat().st_size}".encode())
    return "fingerprint:" + h.hexdigest()


def _prepare_dataset(dataset: str, root: str | None, sequences: list[str], progress: bool) -> list[str]:
    from viobench.data import cache, embedded
    from viobench.data.errors import DataError
    from viobench.data.odometry import list_sequences

    if dataset == "embedded":
        names = embedded.resolve_names(",".join(sequences)) if sequences else list(embedded.SPLITS["test"])
        r = Path(root).expanduser() if root else cache.default_root()
        for n in names:
            if not cache.is_prepared(r, n):
                res = cache.prepare_sequence(n, r, progress=progress)
                if res.status == "skipped":
                    raise DataError(r, res.message)
        return names
    if dataset == "kitti":
        if not root:
            raise ValueError("--dataset kitti needs --root (a KITTI odometry root)")
        have = list_sequences(root)
        names = [f"{int(s):02d}" if s.isdigit() and len(s) <= 2 else s for s in sequences] or have
        missing = [n for n in names if n not in have]
        if missing:
            raise ValueError(f"{root}: no sequence {', '.join(missing)}; found {', '.join(have) or 'none'}")
        return names
    raise ValueError(f"unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")


def _severities(spec: str, sevs: list[int | None], params: dict | None) -> list[int | None]:
    """The distinct severities of one corruption string: a level that gives the same configs as the paper's
    setting is the paper's (None); 'none' has no severity."""
    from viobench.corruptions import build_configs

    if spec == "none":
        return [None]
    paper = build_configs(spec, None, params)
    out: list[int | None] = []
    for s in sevs:
        s = None if s is not None and build_configs(spec, s, params) == paper else s
        if s not in out:
            out.append(s)
    return out


def make_cells(models: Iterable[str], corruptions: Iterable[str] = ("none",), severities: Iterable = (None,),
               sequences: Iterable[str] = (), seeds: Iterable[int] = (0,), *, dataset: str = "embedded",
               root: str | Path | None = None, raw_root: str | Path | None = None,
               model_config: dict[str, Any] | None = None, corruption_params: dict | None = None,
               frames: tuple[int, int | None] | str | None = None, image_size: tuple[int, int] | None = None,
               imu_window: int = 11, alignment: str = "se3", progress: bool = True) -> list[Cell]:
    """The grid model x corruption x severity x sequence x seed, validated, with dataset checksums.

    Defaults: the paper's test split (04, 07, 10) of the embedded dataset (rendered now if needed), seed 0,
    the paper's severity. 'none' runs once whatever the severities, and a severity giving the same
    configuration as the paper's setting is recorded as the paper's (None). A model that `requires` stereo gets
    stereo observations.
    """
    from viobench.alignment import ALIGNMENTS
    from viobench.registry import get_model_entry

    if alignment not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {alignment!r}; one of {', '.join(ALIGNMENTS)}")
    entries = [get_model_entry(m) for m in models]
    if not entries:
        raise ValueError("no model given")
    corrs = expand_corruptions(corruptions)
    sevs = list(dict.fromkeys(parse_severity(s) for s in severities)) or [None]
    seed_list = [int(s) for s in seeds] or [0]
    if any(s < 0 for s in seed_list):
        raise ValueError(f"seeds must be non-negative, got {seed_list}")
    if isinstance(frames, str):
        frames = parse_frames(frames)
    root_s = None if root is None else str(Path(root).expanduser().resolve())
    names = _prepare_dataset(dataset, root_s, list(sequences), progress)
    sums = {n: dataset_checksum(dataset, root_s, n) for n in names}
    cells: list[Cell] = []
    for e in entries:
        cfg = jsonable({**e.defaults, **(model_config or {})})
        for c in corrs:
            for sev in _severities(c, sevs, corruption_params):
                for n in names:
                    for seed in seed_list:
                        cell = Cell(model=e.name, sequence=n, corruption=c, severity=sev, seed=seed,
                                    model_config=cfg, corruption_params=corruption_params, dataset=dataset,
                                    root=root_s, raw_root=None if raw_root is None else str(raw_root),
                                    checksum=sums[n], frames=None if frames is None else tuple(frames),
                                    stereo="stereo" in e.requires,
                                    image_size=None if image_size is None else tuple(image_size),
                                    imu_window=int(imu_window), alignment=alignment)
                        if cell not in cells:
                            cells.append(cell)
    return cells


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


# ===================================================================== executors
@dataclass(frozen=True)
class CellTask:
    """What an executor runs: a cell, and whether to draw its trajectory plot.

    The other kind of task is `viobench.batching.BatchTask` (several cells stepped together through one
    batch-capable model); both have `cells` and `key`, and `run_task(task)` runs either."""

    cell: Cell
    plot: bool = False

    @property
    def cells(self) -> tuple[Cell, ...]:
        return (self.cell,)

    @property
    def key(self) -> str:
        return self.cell.hash


def execute_task(task: CellTask) -> ResultRecord:
    """Run one task in a worker: the record, with its files as artifacts (the worker writes nothing)."""
    return run_cell(task.cell, None, plot=task.plot)


def run_task(task) -> list[ResultRecord]:
    """Run a `CellTask` or a `BatchTask` in a worker: its records (one per cell), with artifacts."""
    if isinstance(task, CellTask):
        return [execute_task(task)]
    return list(task.execute())


def task_failed_records(task, reason: str, error_type: str | None = None) -> list[ResultRecord]:
    """Failed records for every cell of a task that produced none (its worker died)."""
    return [failed_record(c, reason, error_type) for c in task.cells]


def _worker_init() -> None:
    """One thread per worker process for OpenCV and BLAS: the pool already uses the cores."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:
        pass


@runtime_checkable
class Executor(Protocol):
    """Runs tasks and yields one record per cell as they complete (any order). A task is a `CellTask` or a
    `viobench.batching.BatchTask` (`task.cells`, `task.key`; `run_task(task)` gives its records). It must turn
    its own infrastructure failures (a worker that died) into failed records (`task_failed_records`) rather
    than raise, and must not write the store: the driver does. `close()` releases workers (also after
    Ctrl-C). Implementations: `LocalExecutor`, `viobench.ray_executor.RayExecutor`."""

    def run(self, tasks: Seq[CellTask]) -> Iterator[ResultRecord]: ...

    def close(self) -> None: ...


class LocalExecutor:
    """In this process when `jobs == 1`, else a `ProcessPoolExecutor` of `jobs` workers (0: one per CPU).

    A worker that dies (killed, out of memory) breaks the pool: the pool is rebuilt and the unfinished cells
    resubmitted; a cell caught in `max_worker_deaths` breaks is run once more alone, and gets a failed record
    if its worker dies then too (so a crashing cell cannot fail its neighbours). `jobs == 1` runs in this
    process: a crash there ends the grid (stored records stay).
    """

    def __init__(self, jobs: int = 1, max_worker_deaths: int = 2):
        jobs = int(jobs)
        if jobs < 0:
            raise ValueError(f"jobs must be >= 0, got {jobs}")
        self.jobs = jobs or max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
        self.max_worker_deaths = max_worker_deaths
        self._pool: ProcessPoolExecutor | None = None

    def _new_pool(self, n: int) -> ProcessPoolExecutor:
        import multiprocessing as mp

        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
        return ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_worker_init)

    def run(self, tasks: Seq[CellTask]) -> Iterator[ResultRecord]:
        tasks = list(tasks)
        if not tasks:
            return
        if self.jobs == 1 or len(tasks) == 1:
            for t in tasks:
                yield from run_task(t)
            return
        deaths: dict[str, int] = {}
        pending, isolated = list(tasks), []
        while pending:
            round_, pending = pending, []
            for t, res in self._round(round_, min(self.jobs, len(round_))):
                if res is not None:
                    yield from res
                    continue
                h = t.key
                deaths[h] = deaths.get(h, 0) + 1
                (isolated if deaths[h] >= self.max_worker_deaths else pending).append(t)
        for t in isolated:  # alone in a pool of one: a death now is this cell's own
            for _, res in self._round([t], 1):
                yield from res if res is not None else task_failed_records(
                    t, f"the worker process running this cell died {deaths[t.key] + 1} times, the last "
                       "time alone (killed, out of memory, or the model exited the process)", "WorkerDied")

    def _round(self, tasks: list, workers: int) -> Iterator[tuple[Any, list[ResultRecord] | None]]:
        """Run tasks in a new pool; yield (task, records), or (task, None) for a task whose worker died."""
        self._pool = pool = self._new_pool(workers)
        futures = {pool.submit(run_task, t): t for t in tasks}
        broken = False
        not_done = set(futures)
        try:
            while not_done:
                done, not_done = wait(not_done, return_when=FIRST_COMPLETED)
                for fut in done:
                    t = futures[fut]
                    try:
                        rec = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        yield t, None
                    except Exception as e:  # e.g. a record that would not unpickle
                        yield t, task_failed_records(t, f"executor error: {_error_text(e)}", type(e).__name__)
                    else:
                        yield t, rec
        except BaseException:  # Ctrl-C, or the consumer stopped: abandon the cells in flight at once
            self._kill(pool)
            raise
        if self._pool is pool:
            self._pool = None
            pool.shutdown(wait=not broken, cancel_futures=True)

    def _kill(self, pool: ProcessPoolExecutor) -> None:
        if self._pool is pool:
            self._pool = None
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:  # cells in flight are abandoned: they were not stored, a rerun redoes them
            try:
                p.terminate()
            except Exception:
                pass

    def close(self) -> None:
        if self._pool is not None:
            self._kill(self._pool)


# ===================================================================== the grid
@dataclass
class GridSummary:
    """What `run_grid` did: records made this run, cells skipped as already stored, and store problems."""

    out: Path
    records: list[ResultRecord]
    skipped: list[Cell]
    problems: list[str]

    @property
    def failed(self) -> list[ResultRecord]:
        return [r for r in self.records if not r.ok]


def run_grid(cells: Iterable[Cell], out: str | Path, executor: Executor | None = None, *, progress: bool = True,
             plot: bool = False, retry_failed: bool = False,
             on_record: Callable[[ResultRecord], None] | None = None, batch: int = 1) -> GridSummary:
    """Run every cell not yet stored under `out` (see module docstring); the driver alone writes the store.

    A rerun skips stored cells (failed ones too, unless `retry_failed`), so an interrupted grid resumes
    where it stopped. Ctrl-C stops the grid and leaves the store consistent (each record is stored whole or
    not at all) and re-raises KeyboardInterrupt. `batch` > 1 steps up to that many cells of one
    batch-capable model together (`viobench.batching`); the records are those of batch 1.
    """
    from tqdm import tqdm

    from viobench.store import ResultStore

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    unique = list(dict.fromkeys(cells))
    store = ResultStore(out)
    executor = executor if executor is not None else LocalExecutor(1)
    records: list[ResultRecord] = []
    try:
        stored = store.hashes(ok_only=retry_failed)
        todo = [c for c in unique if c.hash not in stored]
        skipped = [c for c in unique if c.hash in stored]
        tqdm.monitor_interval = 0  # no monitor thread: workers are forked
        bar = tqdm(total=len(todo), desc="viobench run", unit="cell", disable=not progress or not todo,
                   dynamic_ncols=True)
        n_failed = 0
        try:
            if batch > 1:
                from viobench.batching import make_tasks

                tasks = make_tasks(todo, batch, plot=plot)
            else:
                tasks = [CellTask(c, plot) for c in todo]
            for rec in executor.run(tasks):
                write_artifacts(out, rec)
                store.add(rec)
                records.append(rec)
                n_failed += not rec.ok
                bar.set_postfix_str(f"{rec.cell_id[:40]} {rec.status['state']}" +
                                    (f", {n_failed} failed" if n_failed else ""), refresh=False)
                bar.update(1)
                if on_record is not None:
                    on_record(rec)
        finally:
            bar.close()
        return GridSummary(out, records, skipped, list(store.problems))
    finally:
        executor.close()
        store.close()
