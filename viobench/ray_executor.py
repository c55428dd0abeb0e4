"""`RayExecutor`: the runner's executor on a Ray cluster (or a local Ray instance), behind `Executor`.

    viobench run --model stereo-vo,ukf-vio --corruption none,all --executor ray [--ray-address auto]

    from viobench.ray_executor import RayExecutor
    run_grid(cells, "results/", RayExecutor(address="auto"))

Ray is an optional extra (`pip install 'viobench[ray]'`); this is the only module that imports it, and only
when an executor is used (`RayExecutor(...)` itself does not start Ray: the first `run` does).

Each task (a `CellTask`, or a `viobench.tasks.BatchTask`) becomes one Ray task with the model's resource
needs (`register_model(..., resources={"num_cpus": 1, "num_gpus": 0.25})`; one CPU by default). On a
cluster without GPUs a GPU request is dropped (with a warning) rather than left pending forever. At most
`max_in_flight` tasks are submitted at a time (default: twice the cluster's CPUs), and completed records
stream back in completion order to the driver, the store's single writer: workers return records with their
trajectory files as in-memory artifacts and never touch the output folder.

Workers: a task ships the driver's registry entry of its model (factory, defaults, requires, resources) by
Ray's serialisation, and the worker installs it before running, so a worker builds exactly the model the
cell hash was computed for. The factory must be importable on the workers (viobench's own models, an
installed plugin), or defined in the driver script (`__main__`, which cloudpickle ships by value).

Data: a KITTI cell reads `cell.root`, which must be the same path on every node (a shared filesystem). An
embedded-dataset cell is prepared by the worker that runs it, into its own cache root (`cell.root`, else
`$VIOBENCH_DATA` or the user cache), once per node: `prepare_sequence` is idempotent and holds a
per-sequence file lock, so workers of one node never render the same sequence twice. The rendered data's
checksum must equal the cell's (the driver's), else the cell fails saying so.

Failures: a worker process that dies (killed, out of memory, `os._exit`) is retried by Ray
(`max_retries`, default 3); after that the cell gets a failed record (`WorkerDied`) and the grid goes on.
An exception escaping a task (a bug, not a model failure, which `run_cell` records itself) gives a failed
record (`ExecutorError`). Ctrl-C (or any exception in the consumer) cancels the tasks in flight; the store
keeps every record already written whole, so rerunning the command submits only the missing cells.

Versions: a worker whose viobench version differs from the driver's fails its cells (`VersionMismatch`);
`versions.git_commit` is the driver's (the code that defined the grid; worker nodes often have no git
checkout), `python` and `numpy` the worker's own. Records name the executor in `timing["executor"]`
("ray"); `timing` and `created` are not compared between executors (`viobench.cell_record.comparable_record`).
"""

from __future__ import annotations

import os
import warnings
from collections import deque
from typing import Any, Iterator, Sequence as Seq

from viobench.results import ResultRecord

INSTALL_HINT = "install it with: pip install 'viobench[ray]'"
DEFAULT_RESOURCES = {"num_cpus": 1.0}


class RayNotInstalled(RuntimeError):
    """`--executor ray` without Ray installed."""


def _import_ray():
    try:
        import ray
    except ImportError as e:
        raise RayNotInstalled(f"the Ray executor needs Ray, which is not installed ({e}); {INSTALL_HINT}") from None
    return ray


def _ensure_data(cell) -> str | None:
    """Prepare an embedded sequence on this node if needed; a failure reason, or None when ready."""
    if cell.dataset != "embedded":
        return None
    from pathlib import Path

    from viobench.data import cache

    root = Path(cell.root).expanduser() if cell.root else cache.default_root()
    if not cache.is_prepared(root, cell.sequence):
        res = cache.prepare_sequence(cell.sequence, root, jobs=1, progress=False)
        if res.status == "skipped":
            return f"worker could not prepare embedded sequence {cell.sequence} in {root}: {res.message}"
    manifest = cache.read_manifest(root, cell.sequence) or {}
    if cell.checksum and manifest.get("checksum") and manifest["checksum"] != cell.checksum:
        return (f"the embedded sequence {cell.sequence} this worker rendered in {root} has checksum "
                f"{manifest['checksum'][:16]}..., the driver's cell has {cell.checksum[:16]}... "
                "(different viobench versions on the nodes?)")
    return None


def ray_run_task(task, shipped: dict) -> list[ResultRecord]:
    """The body of one Ray task: install the driver's model entries and code version, prepare data, run the
    task (no store writes)."""
    import viobench
    from viobench.grid import worker_init
    from viobench.provenance import set_git_commit
    from viobench.tasks import run_task, task_failed_records

    worker_init()
    drv = shipped["versions"]
    if drv.get("viobench") != viobench.__version__:
        return task_failed_records(task, f"this Ray worker has viobench {viobench.__version__}, the driver "
                                         f"{drv.get('viobench')}: install the same version on every node",
                                   "VersionMismatch")
    set_git_commit(drv.get("git_commit"))  # the records name the driver's code
    from viobench.registry import install_entries

    install_entries(shipped["entries"].values())  # the driver's view is the cells' truth
    for cell in task.cells:
        reason = _ensure_data(cell)
        if reason is not None:
            return task_failed_records(task, reason, "DataNotReady")
    recs = run_task(task)
    for r in recs:
        r.timing["executor"] = "ray"
    return recs


class RayExecutor:
    """Runs tasks as Ray tasks and yields their records as they complete (see the module docstring).

    `address`: None starts a local Ray instance unless one is already running in this process (or
    `RAY_ADDRESS` names a cluster); "auto" joins the cluster of this machine; "ray://host:port" connects
    through Ray Client. `num_cpus` (local instance only) caps the CPUs Ray may use. `max_retries`: Ray's
    retries of a task whose worker died. `resources` overrides every model's per-cell resources.
    `init_kwargs` go to `ray.init`. Ray started by this executor is shut down by `close()`; a Ray the
    caller started is left running.
    """

    name = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, max_retries: int = 3,
                 max_in_flight: int | None = None, resources: dict[str, float] | None = None,
                 init_kwargs: dict[str, Any] | None = None):
        _import_ray()  # fail now, with the install hint, rather than at the first cell
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        self.address = address
        self.num_cpus = num_cpus
        self.max_retries = int(max_retries)
        self.max_in_flight = max_in_flight
        self.resources = None if resources is None else dict(resources)
        self.init_kwargs = dict(init_kwargs or {})
        self._owns_ray = False
        self._pending: dict[Any, Any] = {}
        self._remote = None
        self._gpus: float | None = None

    # ------------------------------------------------------------ Ray
    def _ray(self):
        ray = _import_ray()
        if not ray.is_initialized():
            kw: dict[str, Any] = {"ignore_reinit_error": True, "log_to_driver": True}
            if self.address is None and not os.environ.get("RAY_ADDRESS"):
                kw["include_dashboard"] = False
                if self.num_cpus is not None:
                    kw["num_cpus"] = int(self.num_cpus)
            kw.update(self.init_kwargs)
            ray.init(address=self.address, **kw)
            self._owns_ray = True
        if self._remote is None:
            self._remote = ray.remote(ray_run_task)
        return ray

    def _cluster_gpus(self, ray) -> float:
        if self._gpus is None:
            try:
                self._gpus = float(ray.cluster_resources().get("GPU", 0.0))
            except Exception:
                self._gpus = 0.0
        return self._gpus

    def task_resources(self, entry, ray=None) -> dict[str, float]:
        """The Ray resources of one task of `entry`'s model (the GPU request dropped on a cluster without)."""
        res = dict(DEFAULT_RESOURCES)
        res.update(entry.resources or {})
        if self.resources is not None:
            res.update(self.resources)
        if res.get("num_gpus") and ray is not None and self._cluster_gpus(ray) <= 0:
            warnings.warn(f"model {entry.name!r} asks for num_gpus={res['num_gpus']}, but the Ray cluster has no "
                          "GPU: running it on CPUs", RuntimeWarning, stacklevel=2)
            res.pop("num_gpus")
        return {k: v for k, v in res.items() if v}

    # ------------------------------------------------------------ Executor
    def run(self, tasks: Seq) -> Iterator[ResultRecord]:
        from viobench.registry import get_model_entry
        from viobench.cell_record import error_text
        from viobench.tasks import task_failed_records

        tasks = list(tasks)
        if not tasks:
            return
        ray = self._ray()
        from ray import exceptions as rex

        entries = {}
        for t in tasks:
            for c in t.cells:
                if c.model not in entries:
                    entries[c.model] = get_model_entry(c.model)
        from viobench.provenance import versions

        entries_ref = ray.put({"entries": entries, "versions": versions()})
        options: dict[str, dict] = {}
        for name, e in entries.items():
            with warnings.catch_warnings():
                warnings.simplefilter("always")
                options[name] = {**self.task_resources(e, ray), "max_retries": self.max_retries,
                                 "retry_exceptions": False}
        window = self.max_in_flight
        if window is None:
            try:
                window = max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
            except Exception:
                window = 8
        queue = deque(tasks)
        pending = self._pending
        try:
            while queue or pending:
                while queue and len(pending) < window:
                    t = queue.popleft()
                    ref = self._remote.options(**options[t.cells[0].model]).remote(t, entries_ref)
                    pending[ref] = t
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    t = pending.pop(ref)
                    try:
                        recs = ray.get(ref)
                    except (rex.WorkerCrashedError, rex.NodeDiedError, rex.LocalRayletDiedError) as e:
                        recs = task_failed_records(
                            t, f"the Ray worker running this cell died {self.max_retries + 1} times (killed, out of "
                               f"memory, or the model exited the process): {type(e).__name__}", "WorkerDied")
                    except rex.TaskCancelledError:
                        continue
                    except rex.RayTaskError as e:
                        cause = getattr(e, "cause", None) or e
                        recs = task_failed_records(t, f"executor error: {error_text(cause)}", "ExecutorError")
                    except rex.RayError as e:
                        recs = task_failed_records(t, f"executor error: {error_text(e)}", type(e).__name__)
                    yield from recs
        except BaseException:  # Ctrl-C, or the consumer stopped: cancel what is in flight, at once
            self._cancel()
            raise

    def _cancel(self) -> None:
        if not self._pending:
            return
        try:
            import ray

            for ref in list(self._pending):
                try:
                    ray.cancel(ref, force=True)
                except Exception:
                    pass
        except ImportError:
            pass
        self._pending.clear()

    def close(self) -> None:
        self._cancel()
        if self._owns_ray:
            import ray

            self._owns_ray = False
            self._remote = None
            try:
                ray.shutdown()
            except Exception:
                pass
