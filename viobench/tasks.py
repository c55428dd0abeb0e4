"""What an executor runs: a `CellTask` (one cell) or a `BatchTask` (cells of one batch-capable model stepped
together, `viobench run --batch N`), and `run_task`, which runs either and gives one record per cell.

A model opts in to batching by having `reset_batch(infos, seeds)` and `step_batch(observations)` besides
`reset` and `step` (see `viobench.registry`). With `batch > 1`, `make_tasks` groups the cells of such a model
that share its configuration and env settings (stereo, image size, IMU window) into `BatchTask`s of up to
`batch` cells (different sequences, seeds, corruptions and severities); every other cell stays a `CellTask`.
How a batch is stepped is `viobench.runner`'s (`run_cells`): cells whose observations differ in shape get
separate model instances, a finished slot gets None, and records equal batch size 1's but for timing.

`retry_crashes` (a `CellTask`'s, `viobench run --retry-crashes N`): a cell whose worker process was killed
by a signal (`WorkerCrashed`, e.g. a native library's abort; not SIGKILL, which is the kernel's
out-of-memory killer's, as memory use repeats) is run again, up to N more times; the record
kept is the last attempt's, with `status.attempts` and the reasons of the crashed ones in
`status.earlier_failures`. For non-deterministic native systems (ORB-SLAM3's threads) that crash at random.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

from viobench.cell_record import failed_record
from viobench.cells import Cell, sha256_hex
from viobench.model_host import supports_batching
from viobench.results import ResultRecord
from viobench.runner import run_cells
from viobench.worker import Limits

__all__ = ["BatchTask", "CellTask", "make_tasks", "run_task", "supports_batching", "task_failed_records"]


@dataclass(frozen=True)
class CellTask:
    """One cell, whether to draw its trajectory plot, its limits and how its model is isolated."""

    cell: Cell
    plot: bool = False
    limits: Limits | None = None
    isolation: str = "process"
    retry_crashes: int = 0

    @property
    def cells(self) -> tuple[Cell, ...]:
        return (self.cell,)

    @property
    def key(self) -> str:
        return self.cell.hash


@dataclass(frozen=True)
class BatchTask:
    """Cells of one batch-capable model run together (see the module docstring)."""

    cells: tuple[Cell, ...]
    plot: bool = False
    limits: Limits | None = None
    isolation: str = "process"

    @property
    def key(self) -> str:
        return "batch:" + sha256_hex([c.hash for c in self.cells])

    @property
    def cell(self) -> Cell:  # the first cell, for code that labels a task by one cell
        return self.cells[0]


def run_task(task) -> list[ResultRecord]:
    """Run a `CellTask` or a `BatchTask`: its records (one per cell), with their files as artifacts."""
    records = run_cells(task.cells, None, plot=task.plot, limits=task.limits, isolation=task.isolation)
    retries = task.retry_crashes if isinstance(task, CellTask) else 0
    earlier: list[str] = []
    while retries > 0 and _retryable(records[0]):
        earlier.append(records[0].status["reason"])
        retries -= 1
        records = run_cells(task.cells, None, plot=task.plot, limits=task.limits, isolation=task.isolation)
    if earlier:
        records[0].status["attempts"] = len(earlier) + 1
        records[0].status["earlier_failures"] = earlier
    return records


def _retryable(rec: ResultRecord) -> bool:
    """A native crash: killed by a signal other than SIGKILL (the kernel's out-of-memory killer, or ours)."""
    return rec.status.get("error_type") == "WorkerCrashed" and "SIGKILL" not in (rec.status.get("reason") or "")


def task_failed_records(task, reason: str, error_type: str | None = None) -> list[ResultRecord]:
    """Failed records for every cell of a task that produced none (its worker died)."""
    return [failed_record(c, reason, error_type) for c in task.cells]


def _group_key(cell: Cell) -> tuple:
    # the frame range is not part of it: each env is reset on its own, and a shorter episode waits
    return (cell.model, cell.model_config_hash, cell.stereo, cell.image_size, cell.imu_window)


def make_tasks(cells: Iterable[Cell], batch: int = 1, *, plot: bool = False, limits: Limits | None = None,
               isolation: str = "process", retry_crashes: int = 0) -> list:
    """The tasks of a grid at batch size `batch`: `BatchTask`s of up to `batch` cells for batch-capable
    models (grouped as in the module docstring, in the cells' order), `CellTask`s for the rest (with
    `retry_crashes`; a batch is not retried)."""
    from viobench.registry import get_model_entry

    batch = int(batch)
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    if int(retry_crashes) < 0:
        raise ValueError(f"retry_crashes must be >= 0, got {retry_crashes}")
    kw = {"plot": plot, "limits": limits, "isolation": isolation}
    ckw = dict(kw, retry_crashes=int(retry_crashes))
    cells = list(cells)
    if batch == 1:
        return [CellTask(c, **ckw) for c in cells]
    capable: dict[str, bool] = {}
    groups: dict[tuple, list[Cell]] = {}
    order: list[Any] = []  # a CellTask, or the key of a group at the place of its first cell
    for c in cells:
        if c.model not in capable:
            try:
                capable[c.model] = supports_batching(get_model_entry(c.model).factory)
            except KeyError:
                capable[c.model] = False
        if not capable[c.model]:
            order.append(CellTask(c, **ckw))
            continue
        k = _group_key(c)
        if k not in groups:
            groups[k] = []
            order.append(k)
        groups[k].append(c)
    out: list[Any] = []
    for item in order:
        if isinstance(item, CellTask):
            out.append(item)
            continue
        g = groups[item]
        for j in range(0, len(g), batch):
            chunk = tuple(g[j:j + batch])
            out.append(CellTask(chunk[0], **ckw) if len(chunk) == 1 else BatchTask(chunk, **kw))
    return out
