"""glibc's allocator in viobench's own processes: keep freed image-sized buffers for reuse.

An env step allocates and frees several image-sized arrays (noise, lookup indices, blurred copies). By
default glibc serves blocks of 128 KiB and more with mmap and gives the top of the heap back to the OS once
it passes its trim threshold, so each frame pays for fresh, zero-filled pages: measured with
`benchmarks/bench_env.py` at native 1226x370, one core, `gaussian_noise` ran at 131-160 steps/s that way
and at 527-623 with freed memory kept (docs/PERFORMANCE.md). `keep_freed_memory` raises both thresholds;
the CLI, the grid's pool workers and the model's worker process call it. Nothing changes what is computed.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's largest allowed value on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX)
TRIM_THRESHOLD = 64 << 20  # keep up to 64 MiB of freed heap instead of returning it


def keep_freed_memory() -> bool:
    """Serve blocks under 32 MiB from the heap and keep up to 64 MiB freed: True where glibc took both."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1 and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
