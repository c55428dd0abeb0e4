"""Strapdown IMU integration over one frame interval, shared by `imu-only` and `ukf-vio`.

Conventions: the IMU frame is x forward, y left, z up; the accelerometer measures specific force
f = a - g (gravity included, so a level IMU at rest reads +9.81 on z). Integration runs in the IMU frame at
the start of the interval (i0): attitude R(t) = R_i0_i(t), velocity v and gravity g0 expressed in i0.
A frame interval [t0, t1] is cut at the valid sample times; every piece uses the trapezoid average of the
samples around it (the first / last sample held towards the interval's ends). Dropped samples
(imu_mask = 0) are skipped, so a hole is bridged by its neighbours; a window with no valid sample is
integrated with the caller's fallback sample (e.g. the last valid one: constant acceleration and rate).
"""

from __future__ import annotations

import numpy as np

from viobench.geometry import invert, make_pose, pose_to_vec, vec_to_pose

GRAVITY = 9.81  # m/s^2


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    th2 = float(w @ w)
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th2 < 1e-12:
        return np.eye(3) + W + 0.5 * W @ W
    th = np.sqrt(th2)
    return np.eye(3) + (np.sin(th) / th) * W + ((1.0 - np.cos(th)) / th2) * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (angles well below pi here)."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return 0.5 * v
    if th > np.pi - 1e-4:  # not expected between two frames; fall back to scipy
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(R).as_rotvec()
    return th / (2.0 * np.sin(th)) * v


def _hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (K, 3, 3) of vectors (K, 3)."""
    W = np.zeros(w.shape[:1] + (3, 3))
    W[:, 0, 1], W[:, 0, 2] = -w[:, 2], w[:, 1]
    W[:, 1, 0], W[:, 1, 2] = w[:, 2], -w[:, 0]
    W[:, 2, 0], W[:, 2, 1] = -w[:, 1], w[:, 0]
    return W


def so3_exp_batch(w: np.ndarray) -> np.ndarray:
    """`so3_exp` of each row of w (K, 3), as (K, 3, 3); the same floating-point operations, row by row."""
    w = np.ascontiguousarray(w, dtype=np.float64)
    th2 = (w[:, None, :] @ w[:, :, None])[:, 0, 0]
    W = _hat(w)
    WW = W @ W
    out = np.empty_like(W)
    small = th2 < 1e-12
    if small.any():
        Ws = W[small]
        out[small] = np.eye(3) + Ws + (0.5 * Ws) @ Ws
    big = ~small
    if big.any():
        t2 = th2[big]
        th = np.sqrt(t2)
        out[big] = (np.eye(3) + (np.sin(th) / th)[:, None, None] * W[big]
                    + ((1.0 - np.cos(th)) / t2)[:, None, None] * WW[big])
    return out


def so3_log_batch(R: np.ndarray) -> np.ndarray:
    """`so3_log` of each matrix of R (K, 3, 3), as (K, 3); the same floating-point operations, row by row."""
    c = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    out = 0.5 * v
    near_pi = th > np.pi - 1e-4
    general = (th >= 1e-6) & ~near_pi
    if general.any():
        t = th[general]
        out[general] = (t / (2.0 * np.sin(t)))[:, None] * v[general]
    if near_pi.any():
        from scipy.spatial.transform import Rotation

        out[near_pi] = Rotation.from_matrix(R[near_pi]).as_rotvec()
    return out


def window_samples(obs: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The valid samples of an observation's IMU window: times (M,), accel (M, 3), gyro (M, 3), sorted."""
    mask = np.asarray(obs["imu_mask"]).astype(bool)
    t = np.asarray(obs["imu_t"], dtype=np.float64)[mask]
    imu = np.asarray(obs["imu"], dtype=np.float64)[mask]
    ok = np.all(np.isfinite(imu), axis=1) & np.isfinite(t)
    t, imu = t[ok], imu[ok]
    order = np.argsort(t, kind="stable")
    return t[order], imu[order, :3], imu[order, 3:6]


def pieces(t0: float, t1: float, ts: np.ndarray, acc: np.ndarray, gyro: np.ndarray):
    """(dt, acc, gyro) pieces covering [t0, t1] (trapezoid between samples, holds at the ends)."""
    out = []
    if t1 <= t0 or len(ts) == 0:
        return out
    # knots: t0, the samples strictly inside, t1; values at the knots by hold / interpolation
    inside = (ts > t0) & (ts < t1)
    knots = np.concatenate([[t0], ts[inside], [t1]])
    a = np.stack([np.interp(knots, ts, acc[:, i]) for i in range(3)], axis=1)
    g = np.stack([np.interp(knots, ts, gyro[:, i]) for i in range(3)], axis=1)
    dts = np.diff(knots)
    am = 0.5 * (a[1:] + a[:-1])
    gm = 0.5 * (g[1:] + g[:-1])
    return [(float(d), am[i], gm[i]) for i, d in enumerate(dts) if d > 0]


def integrate(segs, v0: np.ndarray, g0: np.ndarray, bg: np.ndarray | None = None, ba: np.ndarray | None = None):
    """Integrate pieces from the state (v0, g0) in i0: returns (R_i0_i1, p_i0_i1, v1 in i1, g1 in i1)."""
    R = np.eye(3)
    p = np.zeros(3)
    v = np.asarray(v0, dtype=np.float64).copy()
    g0 = np.asarray(g0, dtype=np.float64)
    bg = np.zeros(3) if bg is None else bg
    ba = np.zeros(3) if ba is None else ba
    for dt, f, w in segs:
        dR = so3_exp((w - bg) * dt)
        Rm = R @ so3_exp((w - bg) * (0.5 * dt))  # mid-piece attitude for the acceleration
        a = Rm @ (f - ba) + g0
        p += v * dt + 0.5 * a * dt * dt
        v += a * dt
        R = R @ dR
    return R, p, R.T @ v, R.T @ g0


def integrate_batch(segs, v0: np.ndarray, g0: np.ndarray, bg: np.ndarray, ba: np.ndarray):
    """`integrate` from K states at once (v0, g0, bg, ba: (K, 3)): (R (K, 3, 3), p, v1, g1 (K, 3)).

    The same floating-point operations as `integrate` on each row (numpy's batched matmul makes the same
    BLAS call per matrix), so a filter's result does not change with it; `tests/test_inertial_batch.py` checks it."""
    v = np.array(v0, dtype=np.float64)
    g0 = np.ascontiguousarray(g0, dtype=np.float64)
    bg = np.ascontiguousarray(bg, dtype=np.float64)
    ba = np.ascontiguousarray(ba, dtype=np.float64)
    R = np.broadcast_to(np.eye(3), (len(v), 3, 3))
    p = np.zeros_like(v)
    for dt, f, w in segs:
        dR = so3_exp_batch((w - bg) * dt)
        Rm = R @ so3_exp_batch((w - bg) * (0.5 * dt))
        a = (Rm @ (f - ba)[:, :, None])[:, :, 0] + g0
        p += v * dt + 0.5 * a * dt * dt
        v += a * dt
        R = R @ dR
    R = np.ascontiguousarray(R)  # a broadcast identity when there was no piece
    Rt = R.transpose(0, 2, 1)
    return R, p, (Rt @ v[:, :, None])[:, :, 0], (Rt @ g0[:, :, None])[:, :, 0]


def gravity_from_accel(acc: np.ndarray) -> np.ndarray:
    """Gravity in the IMU frame from accelerometer samples, assuming no net acceleration (roll/pitch)."""
    f = np.mean(np.asarray(acc, dtype=np.float64).reshape(-1, 3), axis=0)
    n = np.linalg.norm(f)
    if not np.isfinite(n) or n < 1.0:
        return np.array([0.0, 0.0, -GRAVITY])
    return -GRAVITY * f / n


class CameraImuFrames:
    """Relative motion conversions between IMU and camera 0 with T_cam0_imu."""

    def __init__(self, T_cam0_imu: np.ndarray):
        self.T_ci = np.asarray(T_cam0_imu, dtype=np.float64)
        self.T_ic = invert(self.T_ci)

    def imu_to_cam(self, T_i0_i1: np.ndarray) -> np.ndarray:
        return self.T_ci @ T_i0_i1 @ self.T_ic

    def cam_to_imu(self, T_c0_c1: np.ndarray) -> np.ndarray:
        return self.T_ic @ T_c0_c1 @ self.T_ci

    def imu_vec_to_cam_vec(self, R: np.ndarray, p: np.ndarray) -> np.ndarray:
        return pose_to_vec(self.imu_to_cam(make_pose(R, p)))

    def cam_vec_to_imu(self, vec: np.ndarray) -> np.ndarray:
        return self.cam_to_imu(vec_to_pose(vec))


def require_calibration(info, model: str) -> CameraImuFrames:
    """The camera/IMU calibration, or the clear error an IMU model raises at reset without it."""
    if not info.has_imu:
        raise ValueError(f"{model} needs an IMU, but sequence {info.name} has none")
    if info.T_cam0_imu is None:
        raise ValueError(f"{model} needs T_cam0_imu (the IMU -> camera-0 calibration), which sequence "
                         f"{info.name} does not provide (a KITTI root without raw calibration); "
                         "give the raw drive's calib_imu_to_velo / calib_velo_to_cam or use the embedded dataset")
    return CameraImuFrames(info.T_cam0_imu)
