"""`ukf-vio`: a classical loosely coupled visual-inertial UKF (the shared `viobench.ukf` filter).

State and process model: `viobench.baselines.imu_state` (18-d: the last frame interval's motion as a
stochastic clone, velocity, gravity, gyro and accel biases; the IMU window predicts), shared with
`proposed`.
update (measurement model g): the camera-0 relative pose of (dp, dr) against the stereo-VO relative pose
with R = the VO covariance times `vo_r_scale`; rotation-vector mean / residual via `RotationStateOps`.
Skipped (`update(None)`) on omitted frames, VO failures and innovations beyond the chi-square gate `gate`
(squared Mahalanobis, 6 dof).

Sigma points: `SigmaPoints(18, alpha, beta, gamma)`, the paper's kappa = alpha^2 (n + gamma) - n.
Output: the posterior mean of g(x) with its unscented covariance. The first frame outputs the identity; the
filter starts at the first window with IMU samples: g from the mean accelerometer reading, v = 0 with a
15 m/s standard deviation (the first VO update fixes it), biases 0.
"""

from __future__ import annotations

import numpy as np
from viobench.baselines.imu_state import N, ImuNoise, ImuStateFilter
from viobench.baselines.inertial import require_calibration
from viobench.baselines.stereo_vo import StereoTracker

from viobench.geometry import pose_to_vec, vec_to_pose
from viobench.model_api import Estimate, SequenceInfo, register_model
from viobench.ukf import SigmaPoints, UKFNumericalError


@register_model("ukf-vio", requires=("imu", "stereo"),
                description="Loosely coupled UKF: IMU propagation, stereo-VO relative-pose update")
class UkfVio:
    """Loosely coupled UKF visual-inertial odometry.

    Parameters: `alpha` (1e-3), `beta` (2), `gamma` (the paper's secondary scaling, 1); process noise
    densities `acc_noise` (0.2 m/s^2/sqrt(s)), `gyro_noise` (0.003 rad/s/sqrt(s)), `acc_bias_walk` (1e-3),
    `gyro_bias_walk` (1e-5), `gravity_walk` (0.01 m/s^2/sqrt(s)); `vo_r_scale` (1.0), `gate` (60),
    `dropout_q_scale` (25); `imu_time_offset` (0 s: the IMU's lag behind the frames,
    `ImuStateFilter.time_offset`); `tracker`: keyword overrides of the stereo front end.
    """

    def __init__(self, alpha: float = 1e-3, beta: float = 2.0, gamma: float = 1.0, acc_noise: float = 0.2,
                 gyro_noise: float = 0.003, acc_bias_walk: float = 1e-3, gyro_bias_walk: float = 1e-5,
                 gravity_walk: float = 0.01, vo_r_scale: float = 1.0, gate: float = 60.0,
                 dropout_q_scale: float = 25.0, imu_time_offset: float = 0.0, tracker: dict | None = None):
        self.alpha, self.beta, self.gamma = float(alpha), float(beta), float(gamma)
        self.noise = ImuNoise(float(acc_noise), float(gyro_noise), float(acc_bias_walk), float(gyro_bias_walk),
                              float(gravity_walk), float(dropout_q_scale))
        self.vo_r_scale, self.gate = float(vo_r_scale), float(gate)
        self.imu_time_offset = float(imu_time_offset)
        self.tracker_cfg = dict(tracker or {})
        SigmaPoints(N, self.alpha, self.beta, self.gamma)  # validate early

    @property
    def ukf(self):
        return self.filter.ukf

    @property
    def n_no_imu(self) -> int:
        return self.filter.n_no_imu

    @property
    def points(self) -> SigmaPoints:
        return self.filter.points

    # -------------------------------------------------------------- model API
    def reset(self, info: SequenceInfo, seed: int) -> None:
        frames = require_calibration(info, "ukf-vio")
        if not info.stereo:
            raise ValueError("ukf-vio needs stereo observations (image_right); make the env with stereo=True")
        self.tracker = StereoTracker(info.K, info.baseline_m, **self.tracker_cfg)
        self.filter = ImuStateFilter(frames, SigmaPoints(N, self.alpha, self.beta, self.gamma), self.noise, "ukf-vio",
                                     time_offset=self.imu_time_offset)
        self.t_prev: float | None = None
        self.n_updates = self.n_skipped = self.n_gated = 0

    def step(self, obs: dict) -> Estimate:
        t = float(obs["t"])
        if self.t_prev is None:  # first frame of the episode
            self.t_prev = t
            self.tracker.measure(obs, np.eye(4))
            self.tracker.commit(np.eye(4))
            return Estimate(np.zeros(6), np.eye(6) * 1e-6)
        t0, self.t_prev = self.t_prev, t
        f = self.filter
        try:
            f.predict(obs, t0, t)
            zp, Pz = f.output()
            res = self.tracker.measure(obs, vec_to_pose(zp))
            if res.ok:
                z = pose_to_vec(res.T_prev_cur)
                R = res.covariance * self.vo_r_scale
                if f.mahalanobis2(z, R, zp, Pz) <= self.gate:
                    f.update(z, R)
                    self.n_updates += 1
                    zp, Pz = f.output()
                else:
                    self.n_gated += 1
                    f.skip()
            else:
                self.n_skipped += 1
                f.skip()
        except UKFNumericalError as e:
            raise RuntimeError(f"lost track at frame {int(obs['index'])}: UKF numerical failure ({e})") from e
        self.tracker.commit(vec_to_pose(zp))
        return Estimate(zp, Pz)
