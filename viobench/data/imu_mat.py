"""Reader for the 100 Hz per-sequence IMU files `<root>/imus/XX.mat`.

Format (MATLAB v5, read with scipy.io.loadmat): one variable `imu_data_interp`, float64, shape
(10*(N-1)+1, 6) for a sequence of N frames: `ax ay az` [m/s^2, gravity included] then `wx wy wz`
[rad/s], in the IMU frame (x forward, y left, z up). Row 10k is at frame k; rows 10k..10k+10 span
frame k -> k+1 (end points shared), i.e. the samples lie on a grid of 10 equal steps per frame interval.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from viobench.data.errors import DataError
from viobench.data.records import ImuStream

VARIABLE = "imu_data_interp"
STEPS_PER_FRAME = 10


def mat_timestamps(times: np.ndarray) -> np.ndarray:
    """Sample times t[10k+i] = times[k] + i/10 * (times[k+1] - times[k]); t[10k] == times[k] bitwise."""
    times = np.asarray(times, dtype=np.float64)
    n = times.shape[0]
    m = STEPS_PER_FRAME * (n - 1) + 1
    idx = np.arange(m)
    k = idx // STEPS_PER_FRAME
    i = idx % STEPS_PER_FRAME
    dt = np.append(np.diff(times), 0.0)  # the last row (k = N-1, i = 0) needs no step
    t = times[k] + (i / STEPS_PER_FRAME) * dt[k]
    t[i == 0] = times[k[i == 0]]  # exact by construction already; kept explicit
    return t


def read_imu_mat(path: str | Path, times: np.ndarray) -> ImuStream:
    """The IMU of a sequence with `len(times)` frames, on the sequence clock, at 100 Hz."""
    p = Path(path)
    if not p.is_file():
        raise DataError(p, "file not found")
    try:
        from scipy.io import loadmat

        mat = loadmat(str(p), variable_names=[VARIABLE])
    except NotImplementedError:
        raise DataError(p, "MATLAB v7.3 (HDF5) files are not supported", expected="a MATLAB v5 file") from None
    except Exception as e:  # scipy raises several types for corrupt files
        raise DataError(p, f"cannot read MATLAB file ({type(e).__name__}: {e})") from None
    if VARIABLE not in mat:
        raise DataError(p, f"variable {VARIABLE!r} not found", expected=f"a variable {VARIABLE!r}")
    data = np.asarray(mat[VARIABLE])
    if data.ndim != 2 or data.shape[1] != 6:
        raise DataError(p, f"{VARIABLE} has shape {data.shape}", expected="6 columns: ax ay az wx wy wz")
    if not np.issubdtype(data.dtype, np.floating):
        raise DataError(p, f"{VARIABLE} has dtype {data.dtype}", expected="floating point")
    data = data.astype(np.float64, copy=False)
    n = int(np.asarray(times).shape[0])
    want = STEPS_PER_FRAME * (n - 1) + 1
    if data.shape[0] != want:
        raise DataError(p, f"{VARIABLE} has {data.shape[0]} rows but the sequence has {n} frames",
                        expected=f"10*({n}-1)+1 = {want} rows")
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise DataError(p, f"non-finite value in {VARIABLE} row {r} (0-based; {int(bad.sum())} such rows)",
                        expected="finite numbers")
    return ImuStream(t=mat_timestamps(times), acc=data[:, :3].copy(), gyro=data[:, 3:6].copy(),
                     source=f"imu-mat-100hz:{p}", nominal_rate_hz=100.0)
