"""`ukf-vio`: a classical loosely coupled visual-inertial UKF (the shared `viobench.ukf` filter).

State (18, all in the IMU frame of the current frame after `predict`):

    x = [dp (3), dr (3), v (3), g (3), b_g (3), b_a (3)]

dp / dr: translation and rotation vector of T_i_prev_i_cur, the motion over the last frame interval (a
stochastic clone: `predict` overwrites them, so their prior covariance comes from the sigma points of v,
g and the biases); v: velocity; g: gravity (renormalised to 9.81 m/s^2); b_g, b_a: gyro / accel biases.

predict (process model f): integrate the observation's IMU window (`viobench.baselines.inertial`, masked
samples skipped) from v, g with the biases removed; with no valid sample in the window the last valid
sample is held (constant acceleration and rate) and Q is inflated by `dropout_q_scale`.
update (measurement model g): the camera-0 relative pose T_c0c1 = T_cam0_imu T_i0i1 inv(T_cam0_imu) of
(dp, dr), against the stereo-VO relative pose with R = the VO covariance times `vo_r_scale`;
rotation-vector mean / residual via `RotationStateOps`. Skipped (`update(None)`) on omitted frames, VO
failures and innovations beyond the chi-square gate `gate` (squared Mahalanobis, 6 dof).

Sigma points: `SigmaPoints(18, alpha, beta, gamma)`, the paper's kappa = alpha^2 (n + gamma) - n.
Output: the posterior mean of g(x) with its unscented covariance. The first frame outputs the identity; the
filter starts at the first window with IMU samples: g from the mean accelerometer reading, v = 0 with a
15 m/s standard deviation (the first VO update fixes it), biases 0.
"""

from __future__ import annotations

import numpy as np
from viobench.baselines.inertial import (
    GRAVITY,
    gravity_from_accel,
    integrate,
    pieces,
    require_calibration,
    so3_exp,
    so3_log,
    window_samples,
)
from viobench.baselines.stereo_vo import StereoTracker

from viobench.geometry import make_pose, pose_to_vec, vec_to_pose
from viobench.model_api import Estimate, SequenceInfo, register_model
from viobench.ukf import SigmaPoints, UKFNumericalError, UnscentedKalmanFilter
from viobench.ukf_ops import RotationStateOps

N = 18
DP, DR, V, G, BG, BA = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), slice(15, 18))


@register_model("ukf-vio", requires=("imu", "stereo"),
                description="Loosely coupled UKF: IMU propagation, stereo-VO relative-pose update")
class UkfVio:
    """Loosely coupled UKF visual-inertial odometry.

    Parameters: `alpha` (1e-3), `beta` (2), `gamma` (the paper's secondary scaling, 1); process noise
    densities `acc_noise` (0.2 m/s^2/sqrt(s)), `gyro_noise` (0.003 rad/s/sqrt(s)), `acc_bias_walk` (1e-3),
    `gyro_bias_walk` (1e-5), `gravity_walk` (0.01 m/s^2/sqrt(s)); `vo_r_scale` (1.0), `gate` (60),
    `dropout_q_scale` (25); `tracker`: keyword overrides of the stereo front end.
    """

    def __init__(self, alpha: float = 1e-3, beta: float = 2.0, gamma: float = 1.0, acc_noise: float = 0.2,
                 gyro_noise: float = 0.003, acc_bias_walk: float = 1e-3, gyro_bias_walk: float = 1e-5,
                 gravity_walk: float = 0.01, vo_r_scale: float = 1.0, gate: float = 60.0,
                 dropout_q_scale: float = 25.0, tracker: dict | None = None):
        self.alpha, self.beta, self.gamma = float(alpha), float(beta), float(gamma)
        self.acc_noise, self.gyro_noise = float(acc_noise), float(gyro_noise)
        self.acc_bias_walk, self.gyro_bias_walk, self.gravity_walk = (float(acc_bias_walk), float(gyro_bias_walk),
                                                                      float(gravity_walk))
        self.vo_r_scale, self.gate, self.dropout_q_scale = float(vo_r_scale), float(gate), float(dropout_q_scale)
        self.tracker_cfg = dict(tracker or {})
        SigmaPoints(N, self.alpha, self.beta, self.gamma)  # validate early

    # -------------------------------------------------------------- models
    def _fx(self, x, u):
        segs = u
        R, p, v1, g1 = integrate(segs, x[V], x[G], x[BG], x[BA])
        out = x.copy()
        out[DP] = p
        out[DR] = so3_log(R)
        out[V] = v1
        out[G] = GRAVITY * g1 / max(np.linalg.norm(g1), 1e-6)
        return out

    def _hx(self, x):
        T = self.frames.T_ci @ make_pose(so3_exp(x[DR]), x[DP]) @ self.frames.T_ic
        return np.concatenate([T[:3, 3], so3_log(T[:3, :3])])

    def _Q(self, dt: float, scale: float) -> np.ndarray:
        q = np.zeros(N)
        q[DP] = (0.5 * self.acc_noise * dt ** 1.5) ** 2 * scale + 1e-6
        q[DR] = self.gyro_noise ** 2 * dt * scale + 1e-8
        q[V] = self.acc_noise ** 2 * dt * scale
        q[G] = self.gravity_walk ** 2 * dt
        q[BG] = self.gyro_bias_walk ** 2 * dt
        q[BA] = self.acc_bias_walk ** 2 * dt
        return np.diag(q)

    def _unscented_h(self, x, P):
        sig = self.points.sigma_points(x, P, what="ukf-vio output")
        Z = np.array([self._hx(s) for s in sig])
        m = self.zops.mean(Z, self.points.Wm)
        d = np.array([self.zops.residual(z, m) for z in Z])
        C = (d.T * self.points.Wc) @ d
        return m, 0.5 * (C + C.T)

    # -------------------------------------------------------------- model API
    def reset(self, info: SequenceInfo, seed: int) -> None:
        self.frames = require_calibration(info, "ukf-vio")
        if not info.stereo:
            raise ValueError("ukf-vio needs stereo observations (image_right); make the env with stereo=True")
        self.tracker = StereoTracker(info.K, info.baseline_m, **self.tracker_cfg)
        self.points = SigmaPoints(N, self.alpha, self.beta, self.gamma)
        self.zops = RotationStateOps(6, rotvec_blocks=[3])
        self.ukf: UnscentedKalmanFilter | None = None
        self.t_prev: float | None = None
        self.last_sample = None
        self.n_updates = self.n_skipped = self.n_gated = self.n_no_imu = 0

    def _init_filter(self, acc):
        x0 = np.zeros(N)
        x0[G] = gravity_from_accel(acc) if acc is not None and len(acc) else np.array([0.0, 0.0, -GRAVITY])
        p0 = np.zeros(N)
        p0[DP], p0[DR], p0[V], p0[G] = 1e-4, 1e-6, 15.0 ** 2, 0.05 ** 2
        p0[BG], p0[BA] = 0.002 ** 2, 0.1 ** 2
        self.ukf = UnscentedKalmanFilter(N, 6, self._fx, self._hx, self.points, x0, np.diag(p0), self._Q(0.1, 1.0),
                                         np.eye(6) * 1e-2, residual_z=self.zops.residual, mean_z=self.zops.mean)

    def step(self, obs: dict) -> Estimate:
        t = float(obs["t"])
        if self.t_prev is None:  # first frame of the episode
            self.t_prev = t
            self.tracker.measure(obs, np.eye(4))
            self.tracker.commit(np.eye(4))
            return Estimate(np.zeros(6), np.eye(6) * 1e-6)
        t0, self.t_prev = self.t_prev, t
        dt = max(t - t0, 1e-6)
        ts, acc, gyro = window_samples(obs)
        if self.ukf is None:
            self._init_filter(acc)
        scale = 1.0
        if len(ts):
            self.last_sample = (acc[-1].copy(), gyro[-1].copy())
            segs = pieces(t0, t, ts, acc, gyro)
        else:
            self.n_no_imu += 1
            scale = self.dropout_q_scale
            if self.last_sample is None:
                segs = [(dt, -self.ukf.x[G], np.zeros(3))]
            else:
                segs = [(dt, self.last_sample[0], self.last_sample[1])]
        try:
            self.ukf.predict(segs, Q=self._Q(dt, scale))
            zp, Pz = self._unscented_h(self.ukf.x, self.ukf.P)
            res = self.tracker.measure(obs, vec_to_pose(zp))
            if res.ok:
                z = pose_to_vec(res.T_prev_cur)
                R = res.covariance * self.vo_r_scale
                d = self.zops.residual(z, zp)
                m2 = float(d @ np.linalg.solve(Pz + R, d))
                if m2 <= self.gate:
                    self.ukf.update(z, R=R)
                    self.n_updates += 1
                    zp, Pz = self._unscented_h(self.ukf.x, self.ukf.P)
                else:
                    self.n_gated += 1
                    self.ukf.update(None)
            else:
                self.n_skipped += 1
                self.ukf.update(None)
        except UKFNumericalError as e:
            raise RuntimeError(f"lost track at frame {int(obs['index'])}: UKF numerical failure ({e})") from e
        self.tracker.commit(vec_to_pose(zp))
        return Estimate(zp, Pz)
