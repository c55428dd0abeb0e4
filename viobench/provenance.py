"""Which code produced a record: the viobench version, its git commit, Python, numpy and numpy's BLAS kernel."""

from __future__ import annotations

import functools
import platform
import re
import subprocess
from pathlib import Path

import numpy as np

_GIT: str | None = None


def git_commit() -> str:
    """The git commit of the viobench source tree (+dirty), or 'unknown' (not a checkout, or git missing)."""
    global _GIT
    if _GIT is None:
        src = Path(__file__).resolve().parent.parent
        try:
            out = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True,
                                 timeout=5)
            sha = out.stdout.strip()
            _GIT = sha if out.returncode == 0 and re.fullmatch(r"[0-9a-f]{40}", sha) else "unknown"
            if _GIT != "unknown":
                dirty = subprocess.run(["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
                                       capture_output=True, text=True, timeout=5)
                if dirty.returncode == 0 and dirty.stdout.strip():
                    _GIT += "+dirty"
        except (OSError, subprocess.SubprocessError):
            _GIT = "unknown"
    return _GIT


def set_git_commit(commit: str | None) -> None:
    """Name `commit` in this process's records (a distributed worker records the driver's code)."""
    global _GIT
    if commit:
        _GIT = commit


@functools.lru_cache(maxsize=1)
def blas_core() -> str:
    """The kernel family numpy's OpenBLAS runs on this CPU (e.g. Haswell, SkylakeX), or 'unknown'.

    It sets the last bits of LAPACK's results, which a filter and RANSAC carry into a metric's 4th digit:
    a record is reproduced byte for byte under the same kernel (`OPENBLAS_CORETYPE` picks one)."""
    import ctypes

    libs = Path(np.__file__).resolve().parent.parent / "numpy.libs"
    for lib in sorted(libs.glob("libscipy_openblas*.so*")) if libs.is_dir() else []:
        try:
            handle = ctypes.CDLL(str(lib))
        except OSError:
            continue
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename"):
            fn = getattr(handle, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                core = fn()
                return core.decode("ascii", "replace").strip() if core else "unknown"
    return "unknown"


def versions() -> dict[str, str]:
    from viobench import __version__

    return {"viobench": __version__, "git_commit": git_commit(), "python": platform.python_version(),
            "numpy": np.__version__, "blas_core": blas_core()}
