"""A cell's record skeleton, its failures, and what may differ between two runs of one cell."""

from __future__ import annotations

from typing import Any

from viobench.cells import Cell
from viobench.provenance import versions
from viobench.results import ResultRecord, now_iso

SOURCE_OF = {"embedded": "embedded-rendered", "kitti": "kitti"}  # what a record names as its dataset source

# what differs legitimately between two runs of the same cell: when it ran, how long it took, how much memory
# it used, and how it ran (timing also names the executor and the isolation)
VOLATILE_FIELDS = ("created", "timing")


class CellFailure(Exception):
    """A cell could not produce a trajectory: `reason` and the `frame` where it stopped (None: before)."""

    def __init__(self, reason: str, frame: int | None = None, error_type: str | None = None):
        super().__init__(reason)
        self.reason, self.frame, self.error_type = reason, frame, error_type


def error_text(e: BaseException) -> str:
    """'Type: message' of an exception (its repr when the message is empty)."""
    msg = str(e) or repr(e)
    return f"{type(e).__name__}: {msg}"


def base_record(cell: Cell) -> ResultRecord:
    """The record of `cell` before it runs: its identity filled in, state 'failed: not run'."""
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


def failed_record(cell: Cell, reason: str, error_type: str | None = None) -> ResultRecord:
    """A failed record for a cell that never produced one (e.g. its worker process died)."""
    rec = base_record(cell)
    rec.status = {"state": "failed", "reason": reason, "frame": None, "error_type": error_type}
    return rec


def comparable_record(rec: ResultRecord) -> dict[str, Any]:
    """A record as plain JSON without `VOLATILE_FIELDS`: what must be equal, bit for bit, between executors
    (local, Ray), isolations and batch sizes for the same cell on the same code and machine. The trajectory
    files are compared separately (their bytes)."""
    d = rec.to_dict()
    for k in VOLATILE_FIELDS:
        d.pop(k, None)
    return d
