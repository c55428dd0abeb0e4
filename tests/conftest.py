"""Test-wide setup: an isolated embedded-dataset cache, and shared fixtures."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"

# Tests never touch the user's real cache: the embedded dataset renders into a temporary root, once.
_CACHE = Path(tempfile.mkdtemp(prefix="viobench-test-cache-"))
# ... and removes it at exit: a session renders about 1 GB there (VIOBENCH_KEEP_TEST_CACHE=1 keeps it)
if not os.environ.get("VIOBENCH_KEEP_TEST_CACHE"):
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
os.environ["VIOBENCH_DATA"] = str(_CACHE)
# ... nor the user's trained weights: learned models find none unless a test gives them some.
os.environ["VIOBENCH_WEIGHTS"] = str(_CACHE / "weights")
# ... nor its cache of file digests (dataset fingerprints of KITTI roots).
os.environ["VIOBENCH_CACHE"] = str(_CACHE / "cache")
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def embedded_root() -> Path:
    """The test session's embedded cache root ($VIOBENCH_DATA)."""
    return _CACHE


@pytest.fixture(scope="session")
def prepared_04(embedded_root: Path) -> Path:
    """Embedded sequence 04 rendered into the session cache (271 frames, both gray cameras)."""
    from viobench.data import cache

    cache.prepare_sequence("04", embedded_root, progress=False)
    return embedded_root
