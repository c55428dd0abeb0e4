"""Memory of a process: the peak resident set over a span of work, and another process's resident set.

On Linux the kernel's high-water mark (`VmHWM`) is reset by writing 5 to `/proc/self/clear_refs` when the
span starts and read when it ends (`"VmHWM"`, exact and free); elsewhere it is
`resource.getrusage(RUSAGE_SELF).ru_maxrss` at the end (`"ru_maxrss"`, the process's lifetime peak).
(`tracemalloc` is too slow for per-frame work, and misses native allocations.)
"""

from __future__ import annotations

import sys


def _vm_kb(field_name: str, pid: int | str = "self") -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(field_name + ":"):
                    return float(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def rss_mb(pid: int) -> float | None:
    """The resident set of process `pid` in MB, or None where /proc cannot tell (not Linux, gone)."""
    kb = _vm_kb("VmRSS", pid)
    return None if kb is None else kb / 1024.0


class PeakMemory:
    """Peak resident memory of this process from its construction on (see the module docstring)."""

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

    def summary(self) -> dict:
        """The record's timing fields: peak_mem_mb, peak_mem_delta_mb, peak_mem_method."""
        peak = self.peak_mb()
        return {"peak_mem_mb": round(peak, 1), "peak_mem_delta_mb": round(max(0.0, peak - self.start_mb), 1),
                "peak_mem_method": self.method}


def physical_memory_mb() -> float | None:
    """The machine's physical memory in MB, or None when the OS does not say."""
    try:
        import os

        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20
    except (ValueError, OSError, AttributeError):
        return None
