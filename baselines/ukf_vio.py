"""`ukf-vio`: a classical loosely coupled visual-inertial UKF (the shared `viobench.ukf` filter).

State and process model: `viobench.baselines.imu_state` (18-d: the last frame interval's motion as a
stochastic clone, velocity, gravity, gyro and accel biases; the IMU window predicts), shared with
`proposed`.
update (measurement model g): the camera-0 relative pose of (dp, dr) against the stereo-VO relative pose
with R = the VO covariance times `vo_r_scale`; rotation-vector mean / residual via `RotationStateOps`.
Skipped (`update(None)`) on omitted frames, VO failures and innovations beyond the chi-square gate `gate`
(squared Mahalanobis, 6 dof).

After frames without a new keyframe (omitted frames, frames with too few stereo points) the tracker
measures the motion since its keyframe, so the clone is composed over those intervals
(`predict(compose=True)`) and the update measures T_kf_cur against it, with the VO covariance it has. The
output stays the last interval's motion, inv(what was output since the keyframe) T_kf_cur. Measuring
T_kf_cur as if it were one interval's motion (as before 2026-12-24) put the drift of the unmeasured
intervals into one interval's velocity: after k - 1 unmeasured intervals a velocity error came back
with its sign flipped and up to k - 1 times as large, which diverged at 2.5 Hz (`frame_rate_drop`).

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
    `ImuStateFilter.time_offset`); `max_gap` (10 frame intervals: a match against a keyframe further back
    is not used); `tracker`: keyword overrides of the stereo front end.
    """

    def __init__(self, alpha: float = 1e-3, beta: float = 2.0, gamma: float = 1.0, acc_noise: float = 0.2,
                 gyro_noise: float = 0.003, acc_bias_walk: float = 1e-3, gyro_bias_walk: float = 1e-5,
                 gravity_walk: float = 0.01, vo_r_scale: float = 1.0, gate: float = 60.0,
                 dropout_q_scale: float = 25.0, imu_time_offset: float = 0.0, max_gap: int = 10,
                 tracker: dict | None = None):
        self.alpha, self.beta, self.gamma = float(alpha), float(beta), float(gamma)
        self.noise = ImuNoise(float(acc_noise), float(gyro_noise), float(acc_bias_walk), float(gyro_bias_walk),
                              float(gravity_walk), float(dropout_q_scale))
        self.vo_r_scale, self.gate = float(vo_r_scale), float(gate)
        self.imu_time_offset = float(imu_time_offset)
        if isinstance(max_gap, bool) or int(max_gap) != max_gap or int(max_gap) < 1:
            raise ValueError(f"ukf-vio: max_gap must be an integer >= 1 (frame intervals), got {max_gap!r}")
        self.max_gap = int(max_gap)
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

    def diagnostics(self) -> dict:
        """What the filter did in this episode (stored in the record's `diagnostics`)."""
        return {"updates": self.n_updates, "spanning_updates": self.n_spanning, "no_vo_estimate": self.n_skipped,
                "gated": self.n_gated, "too_far": self.n_too_far, "imu_windows_empty": self.filter.n_no_imu}

    # -------------------------------------------------------------- model API
    def reset(self, info: SequenceInfo, seed: int) -> None:
        frames = require_calibration(info, "ukf-vio")
        if not info.stereo:
            raise ValueError("ukf-vio needs stereo observations (image_right); make the env with stereo=True")
        self.tracker = StereoTracker(info.K, info.baseline_m, **self.tracker_cfg)
        self.filter = ImuStateFilter(frames, SigmaPoints(N, self.alpha, self.beta, self.gamma), self.noise, "ukf-vio",
                                     time_offset=self.imu_time_offset)
        self.t_prev: float | None = None
        self.n_updates = self.n_skipped = self.n_gated = self.n_too_far = self.n_spanning = 0

    def step(self, obs: dict) -> Estimate:
        t = float(obs["t"])
        if self.t_prev is None:  # first frame of the episode
            self.t_prev = t
            res = self.tracker.measure(obs, np.eye(4))
            self.tracker.commit(np.eye(4))
            self.compose, self.gap = not res.new_keyframe, 0
            return Estimate(np.zeros(6), np.eye(6) * 1e-6)
        t0, self.t_prev = self.t_prev, t
        f, tr = self.filter, self.tracker
        # the clone spans the frames since the tracker's keyframe, which is what the tracker measures
        since = tr.T_kf_prev.copy() if self.compose else None
        self.gap = self.gap + 1 if self.compose else 1
        try:
            f.predict(obs, t0, t, compose=self.compose)
            zp, Pz = f.output(since)
            res = tr.measure(obs, vec_to_pose(zp))
            if res.ok and self.gap > self.max_gap:
                self.n_too_far += 1
                f.skip()
            elif res.ok:
                z = pose_to_vec(res.T_prev_cur if since is None else res.T_kf_cur)
                za, Pa = (zp, Pz) if since is None else f.output()
                R = res.covariance * self.vo_r_scale
                if f.mahalanobis2(z, R, za, Pa) <= self.gate:
                    f.update(z, R)
                    self.n_updates += 1
                    self.n_spanning += int(self.gap > 1)
                    zp, Pz = f.output(since)
                else:
                    self.n_gated += 1
                    f.skip()
            else:
                self.n_skipped += 1
                f.skip()
        except UKFNumericalError as e:
            raise RuntimeError(f"lost track at frame {int(obs['index'])}: UKF numerical failure ({e})") from e
        tr.commit(vec_to_pose(zp))
        self.compose = not res.new_keyframe
        return Estimate(zp, Pz)
