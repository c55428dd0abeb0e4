"""An advisory lock on a results folder, so that two `viobench run` into one folder never compute a cell twice.

    with ResultsLock(out):              # blocks while another process holds it, saying once who does
        ...
    with ResultsLock(out, wait=False):  # ResultsLockedError at once, naming the holder

The lock is `fcntl.flock` on `<out>/.viobench.lock`. The kernel drops it when its holder exits or crashes, so a
lock is never stale. While held, the file says who holds it (pid, start time, host, command line, as JSON),
for the messages; it is emptied on release and never deleted (deleting a lock file lets two processes lock
two different files). It is written in place, not by a rename as other files are: the lock belongs to the
file's inode, and a file renamed over it would be a second, free lock. flock is not reliable on some network
file systems (old NFS); where `fcntl` is missing (Windows) the lock is a no-op and says so once.

A process that already holds the lock of a folder may take it again (nested `with`): it is released when
the outermost holder releases it. A forked child is another process: it waits for its parent's lock.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shlex
import socket
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None  # type: ignore[assignment]

LOCK_NAME = ".viobench.lock"
POLL_S = 0.05  # how often a wait with a timeout tries again

_held: dict[str, list[int]] = {}  # lock path -> [pid, depth, fd] of the locks this process holds
_warned_no_fcntl = False


class ResultsLockedError(RuntimeError):
    """Another process holds the lock of a results folder (and `wait` was off, or the timeout passed)."""

    def __init__(self, message: str, path: Path, holder: dict[str, Any] | None):
        super().__init__(message)
        self.path = path
        self.holder = holder


def read_holder(out: str | Path) -> dict[str, Any] | None:
    """Who holds the lock of `out`, as its holder wrote it (None when free, unreadable or half written)."""
    try:
        text = (Path(out) / LOCK_NAME).read_text(encoding="utf-8")
        holder = json.loads(text) if text.strip() else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return holder if isinstance(holder, dict) else None


def describe_holder(holder: dict[str, Any] | None) -> str:
    """'pid N, started T[, on host H], command: ...' or 'holder unknown'."""
    if not holder:
        return "holder unknown"
    text = f"pid {holder.get('pid', '?')}, started {holder.get('started', '?')}"
    if holder.get("host") and holder["host"] != socket.gethostname():
        text += f", on host {holder['host']}"
    return text + (f", command: {holder['command']}" if holder.get("command") else "")


def _say(message: str) -> None:
    print(f"viobench: {message}", file=sys.stderr, flush=True)


class ResultsLock:
    """The advisory lock of one results folder (see the module docstring); a context manager.

    `wait`: block until the lock is free (after telling `on_wait`, default stderr, once who holds it);
    else raise ResultsLockedError at once. `timeout` (seconds, with `wait`): raise ResultsLockedError when
    the lock is still held after that long; None waits for ever."""

    def __init__(self, out: str | Path, wait: bool = True, timeout: float | None = None,
                 on_wait: Callable[[str], None] | None = None):
        self.out = Path(out)
        self.path = self.out / LOCK_NAME
        self.wait = wait
        self.timeout = timeout
        self.on_wait = on_wait if on_wait is not None else _say
        self._key: str | None = None  # set while this object holds (a share of) the lock

    @property
    def held(self) -> bool:
        return self._key is not None

    def acquire(self) -> "ResultsLock":
        """Take the lock (see the class docstring); returns self."""
        if self._key is not None:
            raise RuntimeError(f"{self.path}: this ResultsLock is already held; use a new one to nest")
        if fcntl is None:
            _warn_no_fcntl(self.out)
            return self
        self.out.mkdir(parents=True, exist_ok=True)
        key = os.path.realpath(self.path)
        mine = _held.get(key)
        if mine is not None and mine[0] == os.getpid():
            mine[1] += 1
            self._key = key
            return self
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if not _try_lock(fd):
                self._wait_for(fd)
            _write_holder(fd)
        except BaseException:
            os.close(fd)
            raise
        _held[key] = [os.getpid(), 1, fd]
        self._key = key
        return self

    def _wait_for(self, fd: int) -> None:
        """Block until `fd` is locked, or raise ResultsLockedError (no wait, or the timeout passed)."""
        holder = read_holder(self.out)
        if not self.wait:
            raise ResultsLockedError(f"{self.out}: another viobench run is writing into this results folder "
                                     f"({describe_holder(holder)}); wait for it to finish or use another "
                                     "results folder", self.path, holder)
        self.on_wait(f"waiting for another viobench run into {self.out} ({describe_holder(holder)}) ...")
        if self.timeout is None:
            fcntl.flock(fd, fcntl.LOCK_EX)
            return
        deadline = time.monotonic() + self.timeout
        while not _try_lock(fd):
            if time.monotonic() >= deadline:
                holder = read_holder(self.out) or holder
                raise ResultsLockedError(f"{self.out}: another viobench run still holds this results folder "
                                         f"after {self.timeout:g} s ({describe_holder(holder)})",
                                         self.path, holder)
            time.sleep(POLL_S)

    def release(self) -> None:
        """Give the lock back (the last of nested holders unlocks it); a no-op when not held."""
        key, self._key = self._key, None
        mine = _held.get(key) if key is not None else None
        if mine is None:
            return
        mine[1] -= 1
        if mine[1] > 0:
            return
        del _held[key]
        fd = mine[2]
        try:
            os.ftruncate(fd, 0)  # no stale holder in the file once free
        except OSError:
            pass
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)

    def __enter__(self) -> "ResultsLock":
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


def _write_holder(fd: int) -> None:
    """Say who holds the lock: the new text over the old from offset 0, then cut to its length, so a reader
    sees old, new or mixed bytes (read_holder then says 'unknown'), never an error."""
    holder = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": _dt.datetime.now().astimezone().isoformat(sep=" ", timespec="seconds"),
              "command": shlex.join(sys.argv) if sys.argv and sys.argv[0] else sys.executable}
    data = (json.dumps(holder) + "\n").encode("utf-8")
    try:
        os.pwrite(fd, data, 0)
        os.ftruncate(fd, len(data))
    except OSError:
        pass  # the lock holds anyway; the messages just say 'holder unknown'


def _warn_no_fcntl(out: Path) -> None:
    global _warned_no_fcntl
    if not _warned_no_fcntl:
        _warned_no_fcntl = True
        warnings.warn(f"{out}: not locked (no fcntl on this platform); do not run two viobench runs into one "
                      "results folder at once", stacklevel=3)
