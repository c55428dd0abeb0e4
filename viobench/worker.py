"""The model's worker process, seen from the runner: `ProcessHost` starts it, feeds it observations through
shared memory, and enforces the cell's limits.

Isolation: every cell's model runs in a fresh interpreter (`python -m viobench.worker_main`), started with
`subprocess`, never forked from the runner, so nothing of the runner's address space (the `Sequence` and
its ground truth, the env, the store) exists in the model's process. It receives the model's registry
entry (pickled by reference, or by value with cloudpickle for a model defined in `__main__` or in a
function), its configuration, each episode's `SequenceInfo` and seed, and then, frame by frame, the
observation; it sends back the estimates. It is a child in its own session (Ctrl-C reaches the runner,
which stops it), and on Linux it dies with the runner (`PR_SET_PDEATHSIG`).

Transport: the observation arrays of every slot are written into one shared-memory file (in /dev/shm where
there is one) laid out once per cell from the first observation (`ObsLayout`); a step sends only a small
pickled control message over a socket pair, and the worker copies the arrays out, so the model owns fresh
arrays every frame, as in the runner's process. Replies are the (B, 6) poses and (B, 6, 6) covariances.

Limits (`Limits`): the cell's wall time from the worker's start (`time_s`, x B for a batch of B cells), one
call into the model (`step_time_s`: building it, a reset or a step), and the resident memory of the model's
process (`memory_mb`, read from /proc twice a second where /proc exists; a burst between two reads can pass
it, and the kernel's OOM killer then ends the worker, which is recorded as a crash). A worker past a limit is
killed (SIGKILL) and the cell fails naming the limit; a worker that dies (a signal, `os._exit`) fails the
cell naming the signal or status. Nothing the model does can stop the runner.
"""

from __future__ import annotations

import mmap
import os
import pickle
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from viobench.memory import physical_memory_mb, rss_mb
from viobench.model_host import ModelCallError, StepResult
from viobench.worker_output import OutputTail

ALIGN = 64
POLL_S = 0.5  # how often a long call is checked for the memory limit and a dead worker


@dataclass(frozen=True)
class Limits:
    """Per-cell limits of the model's worker process (None: no limit). See the module docstring."""

    time_s: float | None = 3600.0
    step_time_s: float | None = 600.0
    memory_mb: float | None = None  # None: 80 % of the machine's physical memory

    def memory(self) -> float | None:
        if self.memory_mb is not None:
            return float(self.memory_mb) if self.memory_mb > 0 else None
        phys = physical_memory_mb()
        return None if phys is None else 0.8 * phys


class WorkerFailure(Exception):
    """The worker process broke a limit or died; `text` reads before ' at frame k', `detail` after it."""

    def __init__(self, text: str, error_type: str, detail: str = ""):
        super().__init__(text + detail)
        self.text, self.error_type, self.detail = text, error_type, detail


@dataclass(frozen=True)
class Field:
    key: str
    shape: tuple[int, ...]
    dtype: str
    scalar: bool  # a numpy scalar (np.int64), not an array
    offset: int
    nbytes: int


class ObsLayout:
    """Where each observation array of each slot lives in the shared buffer."""

    def __init__(self, example: dict[str, Any], slots: int):
        fields, off = [], 0
        for k, v in example.items():
            if not isinstance(v, (np.ndarray, np.generic)) or v.dtype.hasobject:
                raise TypeError(f"observation key {k!r} holds a {type(v).__name__}, which cannot be sent to the "
                                "model's worker process (numpy arrays and scalars only)")
            a = np.asarray(v)
            fields.append(Field(k, tuple(a.shape), a.dtype.str, isinstance(v, np.generic), off, a.nbytes))
            off += -(-max(a.nbytes, 1) // ALIGN) * ALIGN
        self.fields, self.stride, self.slots = tuple(fields), max(off, ALIGN), int(slots)

    @property
    def size(self) -> int:
        return self.stride * self.slots

    def views(self, buf) -> list[dict[str, np.ndarray]]:
        out = []
        for i in range(self.slots):
            base = i * self.stride
            out.append({f.key: np.frombuffer(buf, dtype=np.dtype(f.dtype), count=int(np.prod(f.shape, dtype=int)),
                                             offset=base + f.offset).reshape(f.shape) for f in self.fields})
        return out

    def spec(self) -> dict:
        return {"fields": [f.__dict__ for f in self.fields], "stride": self.stride, "slots": self.slots}

    @classmethod
    def from_spec(cls, spec: dict) -> "ObsLayout":
        self = cls.__new__(cls)
        self.fields = tuple(Field(**{**f, "shape": tuple(f["shape"])}) for f in spec["fields"])
        self.stride, self.slots = int(spec["stride"]), int(spec["slots"])
        return self


def write_observation(views: dict[str, np.ndarray], layout: ObsLayout, obs: dict[str, Any]) -> None:
    """Copy one observation into its slot, refusing one whose keys, shapes or dtypes changed."""
    if len(obs) != len(layout.fields):
        raise TypeError(f"the observation's keys changed: {sorted(obs)} against {[f.key for f in layout.fields]}")
    for f in layout.fields:
        v = obs[f.key]
        if getattr(v, "shape", None) != f.shape or getattr(v, "dtype", None) != f.dtype:
            raise TypeError(f"observation key {f.key!r} changed from {f.shape} {f.dtype} to "
                            f"{np.shape(v)} {np.asarray(v).dtype.str}")
        views[f.key][...] = v


def read_observation(views: dict[str, np.ndarray], layout: ObsLayout) -> dict[str, Any]:
    """A fresh observation (new arrays, numpy scalars as scalars) from one slot."""
    return {f.key: (views[f.key][()] if f.scalar else views[f.key].copy()) for f in layout.fields}


def encode_step(res: StepResult) -> bytes | None:
    """A step's reply as raw bytes (b"S", seconds, has_cov, poses, covariances); None when a slot failed."""
    if any(e is not None for e in res.slot_errors):
        return None
    return b"".join((b"S", struct.pack("<d", res.seconds), res.has_cov.astype(np.uint8).tobytes(),
                     np.ascontiguousarray(res.poses, "<f8").tobytes(),
                     np.ascontiguousarray(res.covariances, "<f8").tobytes()))


def decode_step(data: bytes, slots: int) -> StepResult:
    """The StepResult of `encode_step`'s bytes."""
    (seconds,) = struct.unpack_from("<d", data, 1)
    o = 9
    has_cov = np.frombuffer(data, np.uint8, slots, o).astype(bool)
    o += slots
    poses = np.frombuffer(data, "<f8", slots * 6, o).reshape(slots, 6).astype(np.float64)
    o += slots * 48
    covs = np.frombuffer(data, "<f8", slots * 36, o).reshape(slots, 6, 6).astype(np.float64)
    return StepResult(poses, covs, has_cov, [None] * slots, seconds)


def dump_model(entry, factory=None) -> bytes:
    """The entry (or a replacement factory) pickled for the worker: by reference where it can be imported
    there, else by value with cloudpickle (a model defined in `__main__` or inside a function)."""
    obj = ("entry", entry) if factory is None else ("factory", factory)
    target = entry.factory if factory is None else factory
    if getattr(target, "__module__", None) != "__main__":
        try:
            return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, AttributeError, TypeError):
            pass
    try:
        import cloudpickle
    except ImportError:
        raise TypeError(f"model factory {target!r} cannot be sent to the worker process: define it at the top "
                        "level of an importable module, or install cloudpickle") from None
    return cloudpickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def _signal_name(code: int) -> str:
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


class ProcessHost:
    """A model in its own worker process (see the module docstring); the interface of `InProcessHost`."""

    isolation = "process"

    def __init__(self, entry, config: dict[str, Any], slots: int, example_obs: dict[str, Any],
                 limits: Limits | None = None, factory=None):
        self.entry, self.config, self.slots, self.factory = entry, dict(config), int(slots), factory
        self.limits = limits or Limits()
        self.layout = ObsLayout(example_obs, self.slots)
        self.proc: subprocess.Popen | None = None
        self.conn: Connection | None = None
        self.batching = False
        self._mm = None
        self._views: list[dict[str, np.ndarray]] = []
        self._deadline = float("inf")
        self._mem_limit = self.limits.memory()
        self._next_mem_check = 0.0
        self.startup_s: float | None = None
        self.ipc_s = 0.0
        self._output: OutputTail | None = None

    # ------------------------------------------------------------ life
    def start(self) -> bool:
        t0 = time.perf_counter()
        blob = dump_model(self.entry, self.factory)
        shm_dir = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
        fd, path = tempfile.mkstemp(prefix="viobench-obs-", dir=shm_dir)
        try:
            os.ftruncate(fd, self.layout.size)
            self._mm = mmap.mmap(fd, self.layout.size)
        finally:
            os.close(fd)
        self._views = self.layout.views(self._mm)
        parent, child = socket.socketpair()
        self._output = OutputTail()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "viobench.worker_main", str(child.fileno()), str(os.getpid())],
                pass_fds=(child.fileno(), self._output.log_fd), stdin=subprocess.DEVNULL, stderr=subprocess.PIPE,
                start_new_session=True, close_fds=True, env=dict(os.environ, VIOBENCH_WORKER="1", **self._output.env()))
        except BaseException:
            os.unlink(path)
            parent.close()
            self._output.close()
            raise
        finally:
            child.close()
        self._output.attach(self.proc.stderr)
        self.conn = Connection(parent.detach())
        self._poller = select.poll()  # one poll object, not `conn.poll`'s new selector on every call
        self._poller.register(self.conn.fileno(), select.POLLIN | select.POLLHUP | select.POLLERR)
        if self.limits.time_s is not None:
            self._deadline = time.monotonic() + float(self.limits.time_s) * self.slots
        try:
            threads = None
            if "cv2" in sys.modules:
                threads = sys.modules["cv2"].getNumThreads()
            reply = self._call(("init", {"model": blob, "config": self.config, "slots": self.slots,
                                         "layout": self.layout.spec(), "shm": path, "sys_path": list(sys.path),
                                         "cv2_threads": threads}), "building the model")
        finally:
            try:
                os.unlink(path)  # both processes have it mapped; nothing is left behind whatever happens next
            except OSError:
                pass
        self.batching = bool(reply["batching"])
        self.startup_s = time.perf_counter() - t0
        return bool(reply["ready"])

    def close(self) -> dict:
        """Stop the worker; its memory figures when it answers, else {}."""
        out: dict = {}
        if self.proc is not None and self.proc.poll() is None and self.conn is not None:
            try:
                out = self._call(("close", None), "closing", step_limit=10.0)
            except (WorkerFailure, ModelCallError, OSError):
                out = {}
        self._kill()
        return out

    def _kill(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                try:
                    self.proc.kill()
                except OSError:
                    pass
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                pass
        if self.conn is not None:
            self.conn.close()
            self.conn = None
        self._views = []
        if self._mm is not None:
            try:
                self._mm.close()
            except BufferError:  # a view still alive: the mapping goes with the process
                pass
            self._mm = None
        if self._output is not None:
            self._output.close()

    # ------------------------------------------------------------ calls
    def reset(self, infos: list, seeds: list[int]) -> float:
        return self._call(("reset", (list(infos), [int(s) for s in seeds])), "model.reset")

    def diagnostics(self) -> list:
        """What the model reports of each slot's episode; None each when the worker is gone."""
        if self.conn is None or self.proc is None or self.proc.poll() is not None:
            return [None] * self.slots
        return self._call(("diagnostics", None), "model.diagnostics", step_limit=60.0)

    def step(self, observations: list) -> StepResult:
        active = bytearray(b"S")
        for i, obs in enumerate(observations):
            if obs is not None:
                write_observation(self._views[i], self.layout, obs)
            active.append(obs is not None)
        t0 = time.perf_counter()
        res = self._call(bytes(active), "model.step")
        self.ipc_s += time.perf_counter() - t0 - res.seconds
        return res

    def _call(self, msg, what: str, step_limit: float | None = None):
        conn, proc = self.conn, self.proc
        conn.send_bytes(msg if isinstance(msg, bytes) else pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))
        limit = self.limits.step_time_s if step_limit is None else step_limit
        step_deadline = float("inf") if limit is None else time.monotonic() + float(limit)
        while True:
            now = time.monotonic()
            wait = min(POLL_S, step_deadline - now, self._deadline - now)
            if self._readable(wait):
                try:
                    data = conn.recv_bytes()
                except (EOFError, OSError):
                    self._died(what)
                break
            now = time.monotonic()
            if proc.poll() is not None and not self._readable(0.0):
                self._died(what)
            if now >= self._deadline:
                self._kill()
                raise WorkerFailure(f"time limit: the cell ran past its wall-time limit of "
                                    f"{self.limits.time_s * self.slots:g} s (--time-limit)", "TimeLimit")
            if now >= step_deadline:
                self._kill()
                raise WorkerFailure(f"time limit: {what} took longer than {limit:g} s (--step-time-limit)",
                                    "TimeLimit")
            self._check_memory(now)
        self._check_memory(time.monotonic())
        if data[:1] == b"S":
            return decode_step(data, self.slots)
        kind, payload = pickle.loads(data)
        if kind == "ok":
            return payload
        if kind == "call-error":
            raise ModelCallError(payload["call"], payload["type"], payload["text"])
        raise WorkerFailure(payload["text"], payload["type"])  # "setup-error": the model could not be built

    def _readable(self, timeout_s: float) -> bool:
        return bool(self._poller.poll(max(0, int(timeout_s * 1000.0 + 0.999))))

    def _check_memory(self, now: float) -> None:
        if self._mem_limit is None or now < self._next_mem_check:
            return
        self._next_mem_check = now + POLL_S
        rss = rss_mb(self.proc.pid)
        if rss is not None and rss > self._mem_limit:
            self._kill()
            raise WorkerFailure(f"memory limit: the model's process used {rss:.0f} MB, over the limit of "
                                f"{self._mem_limit:.0f} MB (--memory-limit)", "MemoryLimit")

    def _died(self, what: str):
        try:
            code = self.proc.wait(10)
        except subprocess.TimeoutExpired:
            try:
                self.proc.kill()
                code = self.proc.wait(10)
            except (OSError, subprocess.TimeoutExpired):
                code = self.proc.returncode
        said = self._output.text() if self._output is not None else ""  # before _kill closes the log
        said = f"; its last output: {said}" if said else ""
        self._kill()
        if code is not None and code < 0:
            raise WorkerFailure(f"the model's worker process was killed by {_signal_name(code)} during {what}",
                                "WorkerCrashed", said)
        raise WorkerFailure(f"the model's worker process exited with status {code} during {what}", "WorkerExited",
                            said)
