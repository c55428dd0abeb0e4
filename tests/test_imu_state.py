"""The shared IMU-state UKF: the time offset (re-timed samples integrate the frame interval they were measured in)
and the zero-motion update at a stop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from viobench.baselines.imu_state import (DP, DR, G, N, S, V, ImuStateFilter, ScaleState, Stationarity, state_size,
                                         stationary)
from viobench.baselines.inertial import CameraImuFrames
from viobench.data import cache, embedded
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


# ------------------------------------------------------------------ zero-motion update (ZUPT)

def _still(n: int = 11, acc_std: float = 0.002, gyro_std: float = 2e-4, seed: int = 0):
    rng = np.random.default_rng(seed)
    acc = np.array([0.0, 0.0, 9.81]) + rng.normal(0, acc_std, (n, 3))
    return acc, rng.normal(0, gyro_std, (n, 3))


def test_stationary_needs_a_quiet_accelerometer_a_quiet_gyro_and_enough_samples():
    acc, gyro = _still()
    assert stationary(acc, gyro)
    assert not stationary(*_still(acc_std=0.05))  # road vibration
    assert not stationary(acc, gyro + np.array([0.0, 0.0, 0.01]))  # a slow turn at constant speed
    assert not stationary(acc[:4], gyro[:4])  # too few samples to tell
    rule = Stationarity()
    assert rule.acc_std == 0.03 and rule.gyro_max == 0.005


def test_stationary_finds_the_stop_of_real_sequence_07_and_nothing_while_driving():
    rows = embedded.imu_rows("07")  # 10 intervals a frame, 11 rows each with the shared ends
    poses = cache._pose_and_calib("07")[0]
    moved = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    found = np.array([stationary(rows[10 * k + 1:10 * k + 11, :3], rows[10 * k + 1:10 * k + 11, 3:6])
                      for k in range(len(moved))])
    assert 30 <= found[(moved < 0.03)].sum() <= 65  # 07 stands still for 65 intervals (661-715, the end)
    assert found.sum() - found[moved < 0.03].sum() <= 2 and moved[found].max() < 0.1


def _stopped_filter(speed: float) -> ImuStateFilter:
    """A filter told by a network-like measurement (0.1 m std) that it moves forward at `speed` m/s, then
    given a still IMU window."""
    f = ImuStateFilter(CameraImuFrames(np.eye(4)), SigmaPoints(N, 1e-3, 2.0, 1.0))
    acc, gyro = _still()
    obs = {"imu_t": np.linspace(1.0, 1.1, 11), "imu": np.c_[acc, gyro], "imu_mask": np.ones(11)}
    f.predict(obs, 1.0, 1.1)
    f.update(np.r_[speed * 0.1, 0, 0, 0, 0, 0], np.diag([1e-2] * 3 + [1e-8] * 3))
    f.predict({**obs, "imu_t": obs["imu_t"] + 0.1}, 1.1, 1.2)
    return f


def test_zero_motion_update_stops_a_filter_that_believes_it_moves():
    f = _stopped_filter(2.0)
    v_before = float(np.linalg.norm(f.ukf.x[V]))
    assert f.still and v_before > 1.0
    assert f.zero_motion_update()
    assert float(np.linalg.norm(f.ukf.x[DP])) < 0.01 and float(np.linalg.norm(f.ukf.x[V])) < 0.2 * v_before
    assert f.n_zero_motion == 1


def test_zero_motion_update_leaves_a_moving_window_alone():
    f = _stopped_filter(2.0)
    f.still = False  # as `predict` sets it for a window that is not stationary
    x = f.ukf.x.copy()
    assert not f.zero_motion_update()
    np.testing.assert_array_equal(f.ukf.x, x)


# ------------------------------------------------------------------ a clone that spans several intervals

W, SPEED = 0.5, 10.0  # yaw rate (rad/s) and forward speed (m/s): a circle of radius 20 m


def _circle_window(t0: float, t1: float) -> dict:
    """An IMU on a car driving the circle: gyro yaw W, accelerometer the centripetal W v plus gravity's 9.81."""
    imu = np.zeros((11, 6))
    imu[:, 1], imu[:, 2], imu[:, 5] = W * SPEED, 9.81, W
    return {"imu_t": np.linspace(t0, t1, 11), "imu": imu, "imu_mask": np.ones(11)}


def _circle_pose(T: float) -> np.ndarray:
    """The true motion over T s of the circle, as a 4x4 pose (scipy's Rotation for SO(3))."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec([0.0, 0.0, W * T]).as_matrix()
    out[:3, 3] = SPEED / W * np.array([np.sin(W * T), 1 - np.cos(W * T), 0.0])
    return out


def _circle_filter() -> ImuStateFilter:
    f = ImuStateFilter(CameraImuFrames(np.eye(4)), SigmaPoints(N, 1e-3, 2.0, 1.0))
    f.predict(_circle_window(0.9, 1.0), 0.9, 1.0)
    f.ukf.x[V], f.ukf.x[G] = [SPEED, 0.0, 0.0], [0.0, 0.0, -9.81]  # the true velocity and gravity, told
    for b in (V, G):  # with certainty
        f.ukf.P[b, :] = 0.0
        f.ukf.P[:, b] = 0.0
        f.ukf.P[b, b] = np.eye(3) * 1e-8
    return f


def test_a_composed_clone_is_the_motion_since_the_anchor_and_output_since_gives_the_last_interval():
    from viobench.geometry import pose_to_vec, vec_to_pose

    f = _circle_filter()
    t = [1.0, 1.1, 1.2, 1.3]
    f.predict(_circle_window(t[0], t[1]), t[0], t[1])  # re-anchored at 1.0
    first = vec_to_pose(f.output()[0])
    for a, b in zip(t[1:], t[2:]):
        f.predict(_circle_window(a, b), a, b, compose=True)
    span = vec_to_pose(f.output()[0])
    np.testing.assert_allclose(span[:3, 3], _circle_pose(0.3)[:3, 3], atol=2e-3)
    np.testing.assert_allclose(pose_to_vec(span)[3:], [0.0, 0.0, W * 0.3], atol=1e-6)
    # what was output since the anchor (the first interval, then the second as predicted) is taken off
    since = first @ _circle_pose(0.1)
    last, Pz = f.output(since)
    np.testing.assert_allclose(last, pose_to_vec(_circle_pose(0.1)), atol=2e-3)
    assert np.all(np.linalg.eigvalsh(Pz) > 0)
    f.predict(_circle_window(1.3, 1.4), 1.3, 1.4)  # not composed: the clone is this interval alone
    np.testing.assert_allclose(f.output()[0], pose_to_vec(_circle_pose(0.1)), atol=1e-3)


def _scaled_drive(k: float, acc_noise: float, scale: ScaleState | None, n: int = 200):
    """A straight drive whose speed swings 5-11 m/s, a noiseless IMU, and a pose measurement whose translation
    is k x the true one (a learned model's speed bias): the filter and the true displacements."""
    from viobench.baselines.imu_state import ImuNoise

    f = ImuStateFilter(CameraImuFrames(np.eye(4)), SigmaPoints(state_size(scale), 1e-3, 2.0, 1.0),
                       ImuNoise(acc_noise=acc_noise), scale=scale)
    rng = np.random.default_rng(0)
    dt, true = 0.1, []
    for i in range(n):
        t0, t1 = i * dt, (i + 1) * dt
        stamps = np.linspace(t0, t1, 11)
        imu = np.zeros((11, 6))
        imu[:, 0], imu[:, 2] = 1.5 * np.sin(0.5 * stamps), 9.81  # a(t) = 1.5 sin(t / 2): v(t) = 8 - 3 cos(t / 2)
        f.predict({"imu_t": stamps, "imu": imu, "imu_mask": np.ones(11)}, t0, t1)
        d = 8.0 * dt - 6.0 * (np.sin(0.5 * t1) - np.sin(0.5 * t0))  # the integral of v over [t0, t1]
        true.append(d)
        z = np.zeros(6)
        z[:3] = [k * d, 0.0, 0.0] + rng.normal(0.0, 0.02, 3)
        f.update(z, np.diag([0.02 ** 2] * 3 + [1e-6] * 3))
    return f, np.array(true)


def test_scale_state_learns_a_measurement_scale_from_the_accelerometer():
    f, true = _scaled_drive(1.1, acc_noise=0.02, scale=ScaleState(prior_std=0.3, walk=0.0))
    assert f.ukf.x[S] == pytest.approx(math.log(1.1), abs=0.015)  # from 0, prior std 0.3
    assert math.sqrt(f.ukf.P[S, S]) < 0.015
    out = f.output()[0][0]  # the state's motion, not the scaled measurement
    assert out == pytest.approx(true[-1], rel=0.015)
    assert f.output(measured=True)[0][0] == pytest.approx(math.exp(f.ukf.x[S]) * out, rel=5e-3)
    plain, _ = _scaled_drive(1.1, acc_noise=0.02, scale=None)  # the 18-d state follows the measurement instead
    assert plain.output()[0][0] == pytest.approx(1.1 * true[-1], rel=0.03)


def test_scale_state_cannot_see_the_scale_through_a_noisy_accelerometer():
    """With the noise density `proposed` needs (0.5), the velocity's random walk hides a 10 % scale: the estimate
    ends further from it than the prior mean 0 is, and stays uncertain."""
    f, _ = _scaled_drive(1.1, acc_noise=0.5, scale=ScaleState(prior_std=0.3, walk=0.0))
    assert abs(f.ukf.x[S] - math.log(1.1)) > math.log(1.1) and math.sqrt(f.ukf.P[S, S]) > 0.03


def test_scale_state_is_checked():
    with pytest.raises(ValueError, match="prior_std"):
        ScaleState(prior_std=-1.0)
    with pytest.raises(ValueError, match="walk"):
        ScaleState(walk=float("nan"))
    with pytest.raises(ValueError, match="19-d"):
        ImuStateFilter(CameraImuFrames(np.eye(4)), SigmaPoints(N, 1e-3, 2.0, 1.0), scale=ScaleState())
