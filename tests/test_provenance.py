"""A record names the BLAS kernel numpy runs on: the last bits of LAPACK's results depend on it."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from viobench.provenance import blas_core, versions


def _core_under(coretype: str) -> str:
    env = {**os.environ, "OPENBLAS_CORETYPE": coretype}
    out = subprocess.run([sys.executable, "-c", "from viobench.provenance import blas_core; print(blas_core())"],
                         env=env, capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.strip()


def test_versions_name_the_blas_kernel():
    assert versions()["blas_core"] == blas_core() and blas_core()


@pytest.mark.skipif(platform.machine() != "x86_64" or blas_core() == "unknown",
                    reason="numpy's bundled OpenBLAS on x86-64 only")
def test_blas_core_is_the_kernel_openblas_was_told_to_use():
    # OpenBLAS takes OPENBLAS_CORETYPE at load time; the two names are kernels every x86-64 build has
    assert _core_under("Haswell") == "Haswell"
    assert _core_under("Sandybridge") == "Sandybridge"
