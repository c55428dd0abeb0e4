"""viobench.malloc: with freed memory kept, repeated image-sized allocations stop faulting in fresh pages."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

PROBE = """
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from viobench.malloc import keep_freed_memory
    assert keep_freed_memory()
image = np.zeros((370, 1226), np.uint8)
def frame():  # the temporaries of one noisy frame: uint32 draws, a float copy, the uint8 result
    r = np.ones(image.size, np.uint32)
    f = image.astype(np.float32) + r.reshape(image.shape)
    return f.astype(np.uint8)
for _ in range(20):
    frame()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(200):
    frame()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")
def test_kept_memory_stops_the_page_faults_of_repeated_frames():
    # the kernel's minor-fault count is the oracle: each fresh 1.8 MB block is ~440 zero-filled pages
    default, kept = _faults("default"), _faults("keep")
    assert kept < 200, kept  # no fresh pages per frame once the heap holds the frame's blocks
    assert default > 20 * kept + 1000, (default, kept)
