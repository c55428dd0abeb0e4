"""What a model's worker process last wrote, so that a crash's record can say it.

Two sources: the worker's stderr, read through a pipe by a thread that passes every line on to the runner's
stderr (so warnings still show) and keeps the last lines; and a log file for native output a model redirects
(ORB-SLAM3's std::cout): an unlinked temporary file opened for appending, inherited by the worker as file
descriptor `$VIOBENCH_WORKER_LOG_FD`. Being unlinked, it never outlives the two processes.
"""

from __future__ import annotations

import collections
import fcntl
import os
import sys
import tempfile
import threading

LOG_FD_ENV = "VIOBENCH_WORKER_LOG_FD"
TAIL_LINES = 4
TAIL_CHARS = 600


class OutputTail:
    """The worker's stderr tee and log file; `text()` is the last few lines of both."""

    def __init__(self, keep: int = 50):
        fd, path = tempfile.mkstemp(prefix="viobench-worker-log-")
        os.unlink(path)
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | os.O_APPEND)
        self.log_fd = fd
        self.stderr_lines: collections.deque[str] = collections.deque(maxlen=keep)
        self._thread: threading.Thread | None = None

    def env(self) -> dict[str, str]:
        return {LOG_FD_ENV: str(self.log_fd)}

    def attach(self, pipe) -> None:
        """Start passing the worker's stderr pipe on to this process's stderr."""
        self._thread = threading.Thread(target=self._tee, args=(pipe,), name="viobench-worker-stderr", daemon=True)
        self._thread.start()

    def _tee(self, pipe) -> None:
        try:
            for raw in iter(pipe.readline, b""):
                line = raw.decode("utf-8", "replace")
                self.stderr_lines.append(line.rstrip("\n"))
                try:
                    sys.stderr.write(line)
                    sys.stderr.flush()
                except (OSError, ValueError):
                    pass
        finally:
            pipe.close()

    def _log_lines(self) -> list[str]:
        try:
            size = os.fstat(self.log_fd).st_size
            data = os.pread(self.log_fd, 4096, max(0, size - 4096))
        except OSError:
            return []
        return data.decode("utf-8", "replace").splitlines()

    def text(self) -> str:
        """The last non-empty lines the worker wrote (its stderr, then its log), or ''."""
        if self._thread is not None:
            self._thread.join(2.0)  # the pipe's last lines, now that the process is gone
        parts = []
        for name, lines in (("stderr", list(self.stderr_lines)), ("log", self._log_lines())):
            kept = [s.strip() for s in lines if s.strip()][-TAIL_LINES:]
            if kept:
                parts.append(f"{name}: " + " | ".join(kept))
        out = "; ".join(parts)
        return out if len(out) <= TAIL_CHARS else "..." + out[-TAIL_CHARS:]

    def close(self) -> None:
        if self._thread is not None:
            self._thread.join(1.0)  # the worker's last stderr lines reach the runner's stderr
        if self.log_fd >= 0:
            os.close(self.log_fd)
            self.log_fd = -1
