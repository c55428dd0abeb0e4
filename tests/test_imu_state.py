"""The shared IMU-state UKF's time offset: re-timed samples integrate the frame interval they were measured in."""

from __future__ import annotations

import numpy as np
import pytest

from viobench.baselines.imu_state import DR, N, ImuStateFilter
from viobench.baselines.inertial import CameraImuFrames
from viobench.ukf import SigmaPoints

A = 2.0  # yaw acceleration, rad/s^2: the rate w(t) = A t changes within a frame interval


def _window(t0: float, t1: float, lag: float) -> dict:
    """11 samples stamped t0..t1 by a clock that runs `lag` s behind: each was measured at stamp - lag."""
    stamps = np.linspace(t0, t1, 11)
    imu = np.zeros((11, 6))
    imu[:, 2] = 9.81
    imu[:, 5] = A * (stamps - lag)
    return {"imu_t": stamps, "imu": imu, "imu_mask": np.ones(11)}


def _yaw_error(time_offset: float, lag: float = 0.055) -> float:
    f = ImuStateFilter(CameraImuFrames(np.eye(4)), SigmaPoints(N, 1e-3, 2.0, 1.0), time_offset=time_offset)
    t0, t1 = 1.0, 1.1
    f.predict(_window(t0, t1, lag), t0, t1)
    true = 0.5 * A * (t1 ** 2 - t0 ** 2)  # the yaw turned over [t0, t1], from the rate's integral
    return abs(float(f.ukf.x[DR][2]) - true)


def test_time_offset_integrates_the_interval_the_samples_were_measured_in():
    late, matched = _yaw_error(0.0), _yaw_error(0.055)
    # as stamped, the window is 55 ms late: error A * lag * dt; re-timed, only the held 55 ms at the end is off
    assert late == pytest.approx(A * 0.055 * 0.1, rel=0.02)
    assert matched == pytest.approx(0.5 * A * 0.055 ** 2, rel=0.05) and matched < 0.3 * late
    assert _yaw_error(0.0, lag=0.0) < 1e-9  # a clock without lag needs no offset


def test_time_offset_is_checked():
    with pytest.raises(ValueError, match="time offset"):
        ImuStateFilter(CameraImuFrames(np.eye(4)), SigmaPoints(N, 1e-3, 2.0, 1.0), time_offset=float("nan"))
