"""The IMU-driven 18-d UKF shared by `ukf-vio` and `proposed`: the IMU predicts, a camera-0 relative pose updates.

State (all in the IMU frame of the current frame after `predict`):

    x = [dp (3), dr (3), v (3), g (3), b_g (3), b_a (3)]

dp / dr: translation and rotation vector of T_i_prev_i_cur, the motion over the last frame interval (a
stochastic clone: `predict` overwrites them, so their prior covariance comes from the sigma points of v,
g and the biases), or with `predict(..., compose=True)` the motion since an earlier frame, the anchor
(`predict` composes the interval onto them: T_i_anchor_i_cur, for a measurement that spans frames that
had none, as `ukf-vio`'s after omitted frames); v: velocity; g: gravity (renormalised to 9.81 m/s^2);
b_g, b_a: gyro / accel biases. With `ScaleState` (off by default) a 19th state s follows: the measurement's
translation is exp(s) x the state's (a learned model's speed bias); `output` reports the state's motion.

predict (process model f): integrate the observation's IMU window (`viobench.baselines.inertial`, masked
samples skipped) from v, g with the biases removed; with no valid sample in the window the last valid
sample is held (constant acceleration and rate) and Q is inflated by `dropout_q_scale`.
measurement model g: the camera-0 relative pose T_c0c1 = T_cam0_imu T_i0i1 inv(T_cam0_imu) of (dp, dr);
rotation-vector mean / residual via `RotationStateOps`. The filter starts at the first window with IMU
samples: g from the mean accelerometer reading, v = 0 with a 15 m/s standard deviation (the first update
fixes it), biases 0.

`time_offset` (s): the IMU clock's lag behind the frames; a sample stamped t is taken as measured at
t - time_offset. The interval [t0, t1] is then integrated from the samples re-timed so, the last one held
to t1 (the rest of the interval arrives with the next window; causal). 0 integrates the stamps as given.

Zero-motion update (`zero_motion_update`; `proposed`'s IMU variants call it by default, `ukf-vio` does not):
when `stationary` finds the window's IMU still (accelerometer std summed over the axes and the largest gyro
rate below `Stationarity`'s thresholds, chosen on the training split), the relative pose is also measured as
zero (translation and rotation, small R), which pins the velocity at a stop (a zero-velocity update, ZUPT)
and the gyro bias (zero-rate update).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from viobench.baselines.inertial import (
    GRAVITY,
    CameraImuFrames,
    gravity_from_accel,
    integrate,
    integrate_batch,
    pieces,
    so3_exp,
    so3_exp_batch,
    so3_log,
    so3_log_batch,
    window_samples,
)

from viobench.geometry import invert, make_pose, pose_to_vec, vec_to_pose
from viobench.ukf import SigmaPoints, UnscentedKalmanFilter
from viobench.ukf_ops import RotationStateOps

N = 18
DP, DR, V, G, BG, BA = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), slice(15, 18))
S = 18  # the log scale of the measured translation, in the 19-d state with `ScaleState`


@dataclass(frozen=True)
class ImuNoise:
    """Process noise densities of the IMU state (defaults: `ukf-vio`'s, tuned on the training split)."""

    acc_noise: float = 0.2  # m/s^2/sqrt(s)
    gyro_noise: float = 0.003  # rad/s/sqrt(s)
    acc_bias_walk: float = 1e-3
    gyro_bias_walk: float = 1e-5
    gravity_walk: float = 0.01  # m/s^2/sqrt(s)
    dropout_q_scale: float = 25.0  # Q inflation over a window without a valid IMU sample


@dataclass(frozen=True)
class Stationarity:
    """When a frame interval's IMU window counts as standing still, and how firmly zero motion is then measured.

    Thresholds chosen on the training split's real IMU (00, 01, 02, 05, 06, 08, 09); with the windows the
    model gets, they find 43 of its 110 standing intervals (< 0.03 m of true motion) and take no moving one
    as still (`python scripts/zupt_thresholds.py`)."""

    acc_std: float = 0.03  # m/s^2, per-axis sample std of the accelerometer, summed over the 3 axes
    gyro_max: float = 0.005  # rad/s, largest absolute rate of any axis
    min_samples: int = 5
    sigma_trans: float = 0.01  # m, the zero translation's standard deviation
    sigma_rot: float = 5e-4  # rad, the zero rotation's


@dataclass(frozen=True)
class ScaleState:
    """A 19th state, s: the measurement's translation is exp(s) x the state's (a learned model's speed bias).

    s starts at 0 with `prior_std` and walks with `walk` (per square root of a second); it is observable through the
    accelerometer while the speed changes, when the IMU's velocity change and the measured one differ by the
    factor exp(s). The reported estimate is the state's motion, not the measured (scaled) one."""

    prior_std: float = 0.1
    walk: float = 0.003

    def __post_init__(self):
        for name in ("prior_std", "walk"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"ScaleState.{name} must be a finite number >= 0, got {v!r}")


def state_size(scale: ScaleState | None) -> int:
    """The filter's state dimension: 18, or 19 with a scale state (its sigma points must match)."""
    return N + (scale is not None)


def stationary(acc: np.ndarray, gyro: np.ndarray, rule: Stationarity = Stationarity()) -> bool:
    """Whether these IMU samples (M, 3) each look like a vehicle standing still."""
    if len(acc) < rule.min_samples or len(gyro) < rule.min_samples:
        return False
    return bool(np.asarray(acc).std(axis=0).sum() < rule.acc_std and np.abs(gyro).max() < rule.gyro_max)


class ImuStateFilter:
    """The 18-d IMU-state UKF: `predict(obs)` over a frame interval, then `update(z, R)` or `skip()`."""

    def __init__(self, frames: CameraImuFrames, points: SigmaPoints, noise: ImuNoise = ImuNoise(),
                 name: str = "IMU-state", time_offset: float = 0.0, stationarity: Stationarity = Stationarity(),
                 vectorized: bool = True, scale: ScaleState | None = None):
        self.scale = scale
        self.n = state_size(scale)
        if points.n != self.n:
            raise ValueError(f"the {self.n}-d IMU state needs {self.n}-d sigma points, got {points.n}")
        if not np.isfinite(time_offset) or abs(time_offset) > 1.0:
            raise ValueError(f"imu time offset must be a finite number of seconds within [-1, 1], got {time_offset!r}")
        self.frames, self.points, self.noise, self.name = frames, points, noise, name
        self.time_offset = float(time_offset)
        self.stationarity = stationarity  # when a window is still, and the zero-motion update's R
        self.vectorized = bool(vectorized)  # False: one model call per sigma point (the reference, same result)
        self.zops = RotationStateOps(6, rotvec_blocks=[3])
        self.ukf: UnscentedKalmanFilter | None = None
        self.last_sample = None
        self.n_no_imu = 0
        self.n_zero_motion = 0
        self.still = False  # whether the last predicted window was stationary

    # -------------------------------------------------------------- models
    def _fx(self, x, u, compose: bool = False):
        R, p, v1, g1 = integrate(u, x[V], x[G], x[BG], x[BA])
        out = x.copy()
        if compose:  # T_anchor_cur = T_anchor_prev T_prev_cur
            R0 = so3_exp(x[DR])
            out[DP] = x[DP] + R0 @ p
            out[DR] = so3_log(R0 @ R)
        else:
            out[DP] = p
            out[DR] = so3_log(R)
        out[V] = v1
        out[G] = GRAVITY * g1 / max(np.linalg.norm(g1), 1e-6)
        return out

    def _hx(self, x, measured: bool = True):
        T = self.frames.T_ci @ make_pose(so3_exp(x[DR]), x[DP]) @ self.frames.T_ic
        t = T[:3, 3] * np.exp(x[S]) if measured and self.scale is not None else T[:3, 3]
        return np.concatenate([t, so3_log(T[:3, :3])])

    # The filter's models over all sigma points at once (rows): the same floating-point operations as
    # `_fx` / `_hx` on each row, 5-6x faster (`benchmarks/bench_imu_filter.py`); `tests/test_inertial_batch.py`
    # checks them against those.
    def _fx_batch(self, X, u, compose: bool = False):
        R, p, v1, g1 = integrate_batch(u, X[:, V], X[:, G], X[:, BG], X[:, BA])
        out = X.copy()
        if compose:
            R0 = so3_exp_batch(X[:, DR])
            out[:, DP] = X[:, DP] + (R0 @ p[:, :, None])[:, :, 0]
            out[:, DR] = so3_log_batch(R0 @ R)
        else:
            out[:, DP] = p
            out[:, DR] = so3_log_batch(R)
        out[:, V] = v1
        norm = np.sqrt((g1[:, None, :] @ g1[:, :, None])[:, 0, 0])
        out[:, G] = GRAVITY * g1 / np.maximum(norm, 1e-6)[:, None]
        return out

    def _hx_batch(self, X, measured: bool = True):
        T = self.frames.T_ci @ make_pose(so3_exp_batch(X[:, DR]), X[:, DP]) @ self.frames.T_ic
        t = T[:, :3, 3] * np.exp(X[:, S])[:, None] if measured and self.scale is not None else T[:, :3, 3]
        return np.concatenate([t, so3_log_batch(T[:, :3, :3])], axis=1)

    def _Q(self, dt: float, scale: float) -> np.ndarray:
        n = self.noise
        q = np.zeros(self.n)
        q[DP] = (0.5 * n.acc_noise * dt ** 1.5) ** 2 * scale + 1e-6
        q[DR] = n.gyro_noise ** 2 * dt * scale + 1e-8
        q[V] = n.acc_noise ** 2 * dt * scale
        q[G] = n.gravity_walk ** 2 * dt
        q[BG] = n.gyro_bias_walk ** 2 * dt
        q[BA] = n.acc_bias_walk ** 2 * dt
        if self.scale is not None:
            q[S] = self.scale.walk ** 2 * dt
        return np.diag(q)

    def _init_filter(self, acc):
        x0 = np.zeros(self.n)
        x0[G] = gravity_from_accel(acc) if acc is not None and len(acc) else np.array([0.0, 0.0, -GRAVITY])
        p0 = np.zeros(self.n)
        p0[DP], p0[DR], p0[V], p0[G] = 1e-4, 1e-6, 15.0 ** 2, 0.05 ** 2
        p0[BG], p0[BA] = 0.002 ** 2, 0.1 ** 2
        if self.scale is not None:
            p0[S] = self.scale.prior_std ** 2
        fx, hx = (self._fx_batch, self._hx_batch) if self.vectorized else (self._fx, self._hx)
        self.ukf = UnscentedKalmanFilter(self.n, 6, fx, hx, self.points, x0, np.diag(p0), self._Q(0.1, 1.0),
                                         np.eye(6) * 1e-2, residual_z=self.zops.residual, mean_z=self.zops.mean,
                                         vectorized=self.vectorized)

    # -------------------------------------------------------------- steps
    def predict(self, obs: dict, t0: float, t1: float, compose: bool = False) -> None:
        """Propagate the state over [t0, t1] with the observation's IMU window.

        `compose`: keep the anchor, so that dp / dr become the motion from the anchor to t1 (the clone is
        otherwise re-anchored at t0)."""
        dt = max(t1 - t0, 1e-6)
        ts, acc, gyro = window_samples(obs)
        self.still = stationary(acc, gyro, self.stationarity)
        ts = ts - self.time_offset
        if self.ukf is None:
            self._init_filter(acc)
        scale = 1.0
        if len(ts):
            self.last_sample = (acc[-1].copy(), gyro[-1].copy())
            segs = pieces(t0, t1, ts, acc, gyro)
        else:
            self.n_no_imu += 1
            scale = self.noise.dropout_q_scale
            if self.last_sample is None:
                segs = [(dt, -self.ukf.x[G], np.zeros(3))]
            else:
                segs = [(dt, self.last_sample[0], self.last_sample[1])]
        self.ukf.predict(segs, Q=self._Q(dt, scale), compose=bool(compose))

    def output(self, since: np.ndarray | None = None, measured: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The camera-0 relative pose of the current state and its unscented covariance.

        `since`: a fixed camera-0 pose T_anchor_prev (what was already output since the anchor); the
        output is then inv(since) T_anchor_cur, the motion over the last frame interval. `measured`: the
        predicted measurement instead (with `ScaleState`, its translation x exp(s))."""
        sig = self.points.sigma_points(self.ukf.x, self.ukf.P, what=f"{self.name} output")
        Z = self._hx_batch(sig, measured) if self.vectorized else np.array([self._hx(s, measured) for s in sig])
        if since is not None:
            T0 = invert(np.asarray(since, dtype=float))
            Z = pose_to_vec(T0 @ vec_to_pose(Z))
        m = self.zops.mean(Z, self.points.Wm)
        d = self.zops.residual(Z, m) if self.vectorized else np.array([self.zops.residual(z, m) for z in Z])
        C = (d.T * self.points.Wc) @ d
        return m, 0.5 * (C + C.T)

    def mahalanobis2(self, z: np.ndarray, R: np.ndarray, zp: np.ndarray, Pz: np.ndarray) -> float:
        """Squared Mahalanobis distance of a measurement z (covariance R) from the predicted (zp, Pz)."""
        d = self.zops.residual(z, zp)
        return float(d @ np.linalg.solve(Pz + R, d))

    def update(self, z: np.ndarray, R: np.ndarray) -> None:
        self.ukf.update(z, R=R)

    def skip(self) -> None:
        self.ukf.update(None)

    def zero_motion_update(self) -> bool:
        """Measure zero relative motion if the last predicted window was stationary; whether it did."""
        if not self.still:
            return False
        rule = self.stationarity
        R = np.diag([rule.sigma_trans ** 2] * 3 + [rule.sigma_rot ** 2] * 3)
        self.ukf.update(np.zeros(6), R=R)
        self.n_zero_motion += 1
        return True
