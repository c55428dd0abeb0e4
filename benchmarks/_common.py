"""Shared bits of the benchmark scripts: one-core setup and machine info."""

from __future__ import annotations

import os
import platform


def one_core() -> None:
    """Pin numerical libraries to one thread (call before importing numpy-heavy code)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:
        pass
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def machine() -> str:
    """CPU model, core count and library versions, for the figures' record."""
    import cv2
    import numpy

    cpu = platform.processor() or "unknown cpu"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{cpu}; {os.cpu_count()} cores; python {platform.python_version()}; "
            f"numpy {numpy.__version__}; opencv {cv2.__version__}")
