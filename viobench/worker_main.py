"""The model's worker process (`python -m viobench.worker_main FD PARENT_PID`): see `viobench.worker`."""

from __future__ import annotations

import mmap
import os
import pickle
import sys
from multiprocessing.connection import Connection


def _die_with_parent(parent_pid: int) -> None:
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            ctypes.CDLL(None).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the runner died before the line above
        os._exit(1)


def _send(conn: Connection, kind: str, payload) -> None:
    conn.send_bytes(pickle.dumps((kind, payload), protocol=pickle.HIGHEST_PROTOCOL))


def serve(conn: Connection) -> None:
    """Answer the runner's messages until it says close (or goes away)."""
    from viobench.memory import PeakMemory

    mem = PeakMemory()
    op, init = pickle.loads(conn.recv_bytes())
    assert op == "init", op
    sys.path[:] = list(init["sys_path"]) + [p for p in sys.path if p not in init["sys_path"]]
    try:
        if init.get("cv2_threads") is not None:
            import cv2

            cv2.setNumThreads(int(init["cv2_threads"]))
        from viobench.model_host import ModelCaller, ModelCallError, build_model, supports_batching
        from viobench.worker import ObsLayout, encode_step, read_observation

        kind, obj = pickle.loads(init["model"])
        model = obj() if kind == "factory" else build_model(obj, init["config"])
        layout = ObsLayout.from_spec(init["layout"])
        with open(init["shm"], "r+b") as f:
            buf = mmap.mmap(f.fileno(), layout.size)
        views = layout.views(buf)
        slots = int(init["slots"])
        batching = supports_batching(model)
        caller = ModelCaller(model, slots) if slots == 1 or batching else None
    except Exception as e:
        _send(conn, "setup-error", {"type": type(e).__name__, "text": f"setup failed: {type(e).__name__}: {e}"})
        return
    _send(conn, "ok", {"ready": caller is not None, "batching": batching})
    if caller is None:
        return
    while True:
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):
            return
        try:
            if data[:1] == b"S":  # a step: b"S" and one active flag per slot
                obs = [read_observation(views[i], layout) if a else None for i, a in enumerate(data[1:])]
                res = caller.step(obs)
                raw = encode_step(res)
                if raw is not None:
                    conn.send_bytes(raw)
                else:
                    _send(conn, "ok", res)
                continue
            op, arg = pickle.loads(data)
            if op == "reset":
                _send(conn, "ok", caller.reset(*arg))
            elif op == "diagnostics":
                _send(conn, "ok", caller.diagnostics())
            elif op == "close":
                _send(conn, "ok", mem.summary())
                return
            else:
                _send(conn, "setup-error", {"type": "ProtocolError", "text": f"unknown message {op!r}"})
                return
        except ModelCallError as e:
            _send(conn, "call-error", {"call": e.call, "type": e.error_type, "text": e.text})


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    fd, parent = int(argv[0]), int(argv[1])
    _die_with_parent(parent)
    from viobench.malloc import keep_freed_memory

    keep_freed_memory()  # the model's image buffers are reused, not re-faulted each frame
    serve(Connection(fd))
    sys.stdout.flush()
    os._exit(0)  # no interpreter teardown: a model's threads or atexit hooks must not keep the worker alive


if __name__ == "__main__":
    main()
