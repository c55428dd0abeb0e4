"""Trajectory files: KITTI pose files (12 floats a row) and TUM files (t tx ty tz qx qy qz qw).

Writers format in memory and write atomically (a temporary name beside the target, then a rename):

    kitti_text(poses) -> str            write_kitti(path, poses)
    tum_text(times, poses) -> str       write_tum(path, times, poses)

KITTI rows are the row-major 3x4 [R|t] of each 4x4 pose; TUM rows are the time, the translation and the
unit quaternion (x, y, z, w; scipy's order, w >= 0). Every number is written as Python's `repr(float)`: the
shortest decimal that reads back as the same float64, so a file holds exactly the poses that were scored
and `viobench score` reproduces the stored metrics from it. (`%.6e`, the KITTI ground truth's style, keeps 7
significant digits and moved a rescored ATE by 4e-6 relative; `%.9e` keeps 10, still short of the 17 a
float64 can need; `%.17g` also round-trips but writes noise digits.) Any reader of `%e`/`%g` numbers,
the KITTI devkit's `fscanf("%lf")` included, reads these.

Readers raise `viobench.data.DataError` naming the file, the 1-based line and what was expected:

    read_kitti(path, expected_rows=None) -> (N, 4, 4)
    read_tum(path) -> (times (N,), poses (N, 4, 4))
    check_kitti(path, expected_rows=None, max_problems=20) -> list[str]

`check_kitti` does not stop at the first bad line: it returns one message per problem (wrong column
count, unparsable or non-finite number, non-orthonormal rotation, wrong row count), for validating a
submitted pose file and telling its author everything that is wrong at once. `read_kitti` goes through
`viobench.data.odometry.read_poses`, the reader of KITTI ground truth, so a submission passes exactly
the checks ground truth passes.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from viobench import atomic
from viobench.data.errors import DataError
from viobench.data.odometry import ORTHONORMAL_TOL, read_poses
from viobench.data.text import read_rows, read_text
from viobench.geometry import make_pose, poses_to_kitti_rows

__all__ = ["check_kitti", "kitti_text", "read_kitti", "read_tum", "tum_text", "write_atomic_text",
           "write_kitti", "write_tum"]


def _as_poses(poses) -> np.ndarray:
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (N, 4, 4), got {P.shape}")
    return P


def _row(values) -> str:
    """One text row: each float64 as its shortest round-trip repr."""
    return " ".join(map(repr, np.asarray(values, dtype=np.float64).tolist())) + "\n"


def kitti_text(poses) -> str:
    """KITTI pose-file text: one row of 12 floats (shortest round-trip repr) per pose."""
    return "".join(_row(row) for row in poses_to_kitti_rows(_as_poses(poses)))


def tum_text(times, poses) -> str:
    """TUM trajectory text: `t tx ty tz qx qy qz qw` per pose."""
    P = _as_poses(poses)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if len(t) != len(P):
        raise ValueError(f"{len(t)} timestamps for {len(P)} poses")
    if len(P) == 0:
        return ""
    q = Rotation.from_matrix(P[:, :3, :3]).as_quat()  # x, y, z, w
    q[q[:, 3] < 0] *= -1.0
    return "".join(_row(row) for row in np.column_stack([t, P[:, :3, 3], q]))


def write_atomic_text(path: str | Path, text: str) -> Path:
    """Write `text` to a temporary file beside `path`, fsync it, and rename it over `path`."""
    return atomic.write_text(path, text)


def write_kitti(path: str | Path, poses) -> Path:
    return write_atomic_text(path, kitti_text(poses))


def write_tum(path: str | Path, times, poses) -> Path:
    return write_atomic_text(path, tum_text(times, poses))


def read_kitti(path: str | Path, expected_rows: int | None = None) -> np.ndarray:
    """Poses (N, 4, 4) from a KITTI pose file; DataError (file, line, expected) on the first problem."""
    P = read_poses(path)
    if expected_rows is not None and len(P) != expected_rows:
        raise DataError(path, f"{len(P)} poses", expected=f"{expected_rows} rows, one per frame")
    return P


def check_kitti(path: str | Path, expected_rows: int | None = None, max_problems: int = 20) -> list[str]:
    """Every problem of a KITTI pose file as `file, line N: problem (expected ...)` messages; [] when valid.

    At most `max_problems` messages, plus a last one counting the rest.
    """
    try:
        text = read_text(path)
    except DataError as e:
        return [str(e)]
    problems: list[str] = []
    extra = 0
    rows = 0

    def report(line: int | None, problem: str, expected: str | None = None) -> None:
        nonlocal extra
        if len(problems) < max_problems:
            problems.append(str(DataError(path, problem, line=line, expected=expected)))
        else:
            extra += 1

    for i, raw in enumerate(text.splitlines(), start=1):
        tokens = raw.split()
        if not tokens:
            continue
        rows += 1
        if len(tokens) != 12:
            report(i, f"expected 12 numbers (a 3x4 pose), got {len(tokens)}")
            continue
        vals = []
        for j, tok in enumerate(tokens):
            try:
                v = float(tok)
            except ValueError:
                report(i, f"cannot parse {tok!r} as a number (column {j + 1})", "12 numbers (a 3x4 pose)")
                break
            if not math.isfinite(v):
                report(i, f"non-finite value {tok!r} (column {j + 1})", "finite numbers")
                break
            vals.append(v)
        else:
            R = np.asarray(vals).reshape(3, 4)[:, :3]
            err = float(np.abs(R @ R.T - np.eye(3)).max())
            det = float(np.linalg.det(R))
            if err > ORTHONORMAL_TOL or det < 0:
                report(i, f"rotation is not orthonormal (|R R^T - I| = {err:.2e}, det = {det:.6f})",
                       f"a rotation within {ORTHONORMAL_TOL:g}")
    if rows == 0:
        report(None, "file is empty", "rows of 12 numbers (a 3x4 pose)")
    elif expected_rows is not None and rows != expected_rows:
        report(None, f"{rows} poses", f"{expected_rows} rows, one per frame")
    if extra:
        problems.append(f"{path}: ... and {extra} more problem(s)")
    return problems


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(times (N,), poses (N, 4, 4)) from a TUM file; DataError naming the line of a bad row or quaternion."""
    rows, lines = read_rows(path, 8, what="numbers (t tx ty tz qx qy qz qw)")
    q = rows[:, 4:8]
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
    if bad.size:
        i = int(bad[0])
        raise DataError(path, f"quaternion norm is {norm[i]:.6f}", line=int(lines[i]), expected="a unit quaternion")
    order = np.diff(rows[:, 0])
    bad = np.flatnonzero(order <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise DataError(path, f"timestamp {rows[i, 0]!r} is not after the previous one", line=int(lines[i]),
                        expected="strictly increasing timestamps")
    return rows[:, 0].copy(), make_pose(Rotation.from_quat(q), rows[:, 1:4])
