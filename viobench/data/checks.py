"""Consistency checks between the IMU and the ground truth of a sequence.

The main one: per frame interval, the ground-truth angular rate in the IMU frame (from consecutive
camera-0 poses and T_cam0_imu) against the mean gyro rate over the same interval. On real KITTI the
yaw (IMU z, up) rates correlate at 0.99 or better.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from viobench.data.records import ImuStream, Sequence
from viobench.geometry import consecutive_relative


def gt_angular_rate_imu(poses: np.ndarray, times: np.ndarray, T_cam0_imu: np.ndarray) -> np.ndarray:
    """Mean angular rate (N-1, 3) [rad/s] of the IMU frame per frame interval, in the IMU frame.

    The IMU pose is T_w_imu = T_w_cam0 @ T_cam0_imu; the relative rotation over interval k is expressed
    as a rotation vector (in the IMU frame at frame k) and divided by times[k+1] - times[k].
    """
    T_w_imu = poses @ T_cam0_imu
    rel = consecutive_relative(T_w_imu)
    rotvec = Rotation.from_matrix(rel[:, :3, :3]).as_rotvec()
    return rotvec / np.diff(np.asarray(times, dtype=float))[:, None]


def gt_yaw_rate_imu(poses: np.ndarray, times: np.ndarray, T_cam0_imu: np.ndarray) -> np.ndarray:
    """Ground-truth rate about the IMU z (up) axis per frame interval, (N-1,) rad/s."""
    return gt_angular_rate_imu(poses, times, T_cam0_imu)[:, 2]


def mean_gyro_per_interval(imu: ImuStream, times: np.ndarray, lag_s: float = 0.0) -> np.ndarray:
    """Mean gyro (N-1, 3) over the samples with times[k] + lag_s <= t <= times[k+1] + lag_s (nan if none)."""
    times = np.asarray(times, dtype=float)
    out = np.full((times.shape[0] - 1, 3), np.nan)
    for k in range(times.shape[0] - 1):
        s = imu.between(float(times[k]) + lag_s, float(times[k + 1]) + lag_s)
        if s.stop > s.start:
            out[k] = imu.gyro[s].mean(axis=0)
    return out


def yaw_rates(seq: Sequence, T_cam0_imu: np.ndarray | None = None, lag_s: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """(ground-truth yaw rate, mean gyro z) per frame interval of a sequence, both (N-1,) rad/s."""
    T = T_cam0_imu if T_cam0_imu is not None else seq.calib.T_cam0_imu
    if seq.poses is None or T is None:
        raise ValueError(f"sequence {seq.name}: needs ground-truth poses and T_cam0_imu")
    gt = gt_yaw_rate_imu(seq.poses, seq.timestamps, T)
    gyro = mean_gyro_per_interval(seq.require_imu(), seq.timestamps, lag_s)[:, 2]
    return gt, gyro


def yaw_rate_correlation(seq: Sequence, T_cam0_imu: np.ndarray | None = None, lag_s: float = 0.0) -> float:
    """Pearson correlation of gyro z and ground-truth yaw rate over the frame intervals (with IMU samples).

    Low on straight drives (little yaw signal): 0.95 on the first 50 intervals of 06 and on all of 04,
    against 0.998-0.999 on the full 05-10; read it together with `yaw_rate_residual_rms`. The KITTI IMU
    (both the 100 Hz .mat and the 10 Hz synced OXTS) lags the ground truth by about 0.06 s: with
    lag_s=0.06 sequence 04 reaches 0.992 and 06, 07, 10 0.9999 (see `best_imu_lag`).
    """
    gt, gyro = yaw_rates(seq, T_cam0_imu, lag_s)
    ok = np.isfinite(gyro)
    return float(np.corrcoef(gt[ok], gyro[ok])[0, 1])


def yaw_rate_residual_rms(seq: Sequence, T_cam0_imu: np.ndarray | None = None, lag_s: float = 0.0) -> float:
    """RMS of (gyro z - ground-truth yaw rate) over the frame intervals, rad/s (about 0.002-0.01 on real KITTI)."""
    gt, gyro = yaw_rates(seq, T_cam0_imu, lag_s)
    ok = np.isfinite(gyro)
    return float(np.sqrt(np.mean((gyro[ok] - gt[ok]) ** 2)))


def best_imu_lag(seq: Sequence, lags_s: np.ndarray | None = None, T_cam0_imu: np.ndarray | None = None
                 ) -> tuple[float, float]:
    """(lag [s], correlation) maximising the yaw-rate correlation over `lags_s` (default -0.15..0.15 s by 0.01).

    A diagnostic only: the readers never shift IMU timestamps.
    """
    lags = np.round(np.arange(-0.15, 0.1501, 0.01), 6) if lags_s is None else np.asarray(lags_s, dtype=float)
    corr = [yaw_rate_correlation(seq, T_cam0_imu, float(d)) for d in lags]
    i = int(np.nanargmax(corr))
    return float(lags[i]), float(corr[i])
