"""Executors and the grid driver: executors run tasks (`viobench.tasks`) and yield records as they complete;
`run_grid` (the driver) is the only writer of the store. Workers never write files: a record carries its
trajectory files as `artifacts` (bytes), which the driver writes before the record (so a distributed backend
only has to ship records back).

    cells = make_cells(models=["stereo-vo"], corruptions=["none", "all"], sequences=["04", "07", "10"])
    summary = run_grid(cells, "results/", LocalExecutor(jobs=4))

Whatever the executor, each cell's model runs in a worker process of its own (`viobench.worker`) under the
cell's `Limits`; the executor's processes hold the environments and the ground truth.
"""

from __future__ import annotations

import os
import sys
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Protocol, runtime_checkable
from typing import Sequence as Seq

from viobench.cell_record import error_text
from viobench.cells import Cell, make_cells  # noqa: F401  (make_cells: the grid's public API)
from viobench.results import ResultRecord
from viobench.runner import write_artifacts
from viobench.tasks import CellTask, make_tasks, run_task, task_failed_records
from viobench.worker import Limits


def worker_init() -> None:
    """One thread per worker process for OpenCV and BLAS (the pool already uses the cores); freed buffers kept."""
    from viobench.malloc import keep_freed_memory

    one_thread_per_process()
    keep_freed_memory()


def one_thread_per_process() -> None:
    """Pin OpenMP/BLAS (environment) and OpenCV to one thread in this process (and the workers it starts)."""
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
    `viobench.tasks.BatchTask` (`task.cells`, `task.key`; `run_task(task)` gives its records). It must turn
    its own infrastructure failures (a worker that died) into failed records (`task_failed_records`) rather
    than raise, and must not write the store: the driver does. `close()` releases workers (also after
    Ctrl-C). Implementations: `LocalExecutor`, `viobench.ray_executor.RayExecutor`."""

    def run(self, tasks: Seq[CellTask]) -> Iterator[ResultRecord]: ...

    def close(self) -> None: ...


class LocalExecutor:
    """In this process when `jobs == 1`, else a `ProcessPoolExecutor` of `jobs` workers (0: one per CPU).

    Models run in worker processes of their own whatever `jobs` is, so a model's crash is its cell's failed
    record. A pool process that dies all the same (killed from outside, out of memory) breaks the pool: the
    pool is rebuilt and the unfinished cells resubmitted; a cell caught in `max_worker_deaths` breaks is run
    once more alone, and gets a failed record if its process dies then too.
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
        return ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=worker_init)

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
                        yield t, task_failed_records(t, f"executor error: {error_text(e)}", type(e).__name__)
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
def stale_weights(cells: Iterable[Cell], store) -> list[Cell]:
    """Stored cells of learned models whose record names other weights (`diagnostics.weights_sha256`) than
    the ones the model would load now: the weights are not part of a cell's identity, so without this a
    rerun after retraining (or a package update) would keep the old results."""
    from viobench.baselines.learned import current_weights_sha256

    now: dict[str, str | None] = {}
    out = []
    for c in cells:
        key = repr((c.model, c.model_config.get("weights"), c.model_config.get("train_seed")))
        if key not in now:
            now[key] = current_weights_sha256(c.model, c.model_config)
        if now[key] is None:
            continue
        rec = store.get(c.hash)
        ran = (rec.diagnostics or {}).get("weights_sha256") if rec is not None and rec.ok else None
        if ran is not None and ran != now[key]:
            out.append(c)
    return out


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
             on_record: Callable[[ResultRecord], None] | None = None, batch: int = 1,
             limits: Limits | None = None, isolation: str = "process", wait: bool = True,
             retry_crashes: int = 0) -> GridSummary:
    """Run every cell not yet stored under `out`; the driver alone writes the store.

    A rerun skips stored cells (failed ones too, unless `retry_failed`), so an interrupted grid resumes
    where it stopped. Ctrl-C stops the grid and leaves the store consistent (each record is stored whole or
    not at all) and re-raises KeyboardInterrupt. The results folder is locked for the run (`viobench.lock`):
    a second run into it waits (`wait`) or stops with a clear error, then skips what the first one stored,
    so no cell is computed twice. `batch` > 1 steps up to that many cells of one batch-capable model
    together (`viobench.tasks`); the records are those of batch 1. `limits` bound each cell's model process
    (`viobench.worker.Limits`); `isolation="none"` runs models in this process (debugging only).
    `retry_crashes` reruns a cell whose worker was killed by a signal, up to that many times (`viobench.tasks`).
    """
    from tqdm import tqdm

    from viobench.lock import ResultsLock
    from viobench.store import ResultStore

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    unique = list(dict.fromkeys(cells))
    executor = executor if executor is not None else LocalExecutor(1)
    records: list[ResultRecord] = []
    try:
        with ResultsLock(out, wait=wait), ResultStore(out) as store:
            stored = store.hashes(ok_only=retry_failed)
            stale = {c.hash for c in stale_weights([c for c in unique if c.hash in stored], store)}
            todo = [c for c in unique if c.hash not in stored or c.hash in stale]
            skipped = [c for c in unique if c.hash in stored and c.hash not in stale]
            if stale:
                print(f"{len(stale)} stored cell(s) ran other weights than the ones their model loads now "
                      "(retrained or updated): running them again", file=sys.stderr)
            tqdm.monitor_interval = 0  # no monitor thread: workers are forked
            bar = tqdm(total=len(todo), desc="viobench run", unit="cell", disable=not progress or not todo,
                       dynamic_ncols=True, file=sys.stderr)
            n_failed = 0
            try:
                tasks = make_tasks(todo, batch, plot=plot, limits=limits, isolation=isolation,
                                   retry_crashes=retry_crashes)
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
