"""`imu-only`: strapdown integration of the IMU, gravity compensated, no visual correction.

State kept between frames, in the current IMU frame: velocity v and gravity g (|g| = 9.81 m/s^2). Each
frame interval is integrated with `viobench.baselines.inertial` (trapezoid pieces, dropped samples bridged
by their neighbours; a window without a valid sample repeats the last valid sample, i.e. constant
acceleration and rate); the IMU relative pose is moved to camera 0 with T_c0c1 = T_cam0_imu T_i0i1 inv(T_cam0_imu).

Initialisation (nothing from ground truth):
- attitude: gravity (roll/pitch) from the mean accelerometer reading of the first window with samples,
  yaw arbitrary (only relative motion is output);
- velocity: `init_velocity="visual"` (default) takes it from the first frame pair that stereo VO (the
  `stereo-vo` front end, used for that one pair only) can estimate, so frames before that are integrated
  from rest and the interval of that pair is integrated again from the visual velocity (after omitted
  frames, the motion since the keyframe over the time since it, rotated into the pair's first IMU frame by
  the gyro; until 2026-12-24 it was divided by one interval, k x too fast after k - 1 omitted frames);
  `"zero"` assumes a stationary start (KITTI 04/07/10 start moving, so this drifts fast). The visual option
  needs stereo.

The covariance grows with the time since initialisation (random walk of the velocity from accelerometer
noise and bias); it is a rough, documented model, not a calibrated one.
"""

from __future__ import annotations

import numpy as np
from viobench.baselines.inertial import (
    GRAVITY,
    gravity_from_accel,
    integrate,
    pieces,
    require_calibration,
    window_samples,
)
from viobench.baselines.stereo_vo import StereoTracker

from viobench.model_api import Estimate, SequenceInfo, register_model


@register_model("imu-only", requires=("imu", "stereo"),
                description="Strapdown IMU integration (velocity initialised from the first stereo pair)")
class ImuOnly:
    """Strapdown IMU dead reckoning.

    Parameters: `init_velocity` ("visual" | "zero"), `acc_noise` (m/s^2/sqrt(s), velocity random walk of
    the covariance model, 0.1), `acc_bias` (m/s^2, 0.05), `gyro_noise` (rad/sqrt(s), 0.002).
    """

    def __init__(self, init_velocity: str = "visual", acc_noise: float = 0.1, acc_bias: float = 0.05,
                 gyro_noise: float = 0.002):
        if init_velocity not in ("visual", "zero"):
            raise ValueError(f"init_velocity must be 'visual' or 'zero', got {init_velocity!r}")
        self.init_velocity = init_velocity
        self.acc_noise, self.acc_bias, self.gyro_noise = float(acc_noise), float(acc_bias), float(gyro_noise)

    def reset(self, info: SequenceInfo, seed: int) -> None:
        self.frames = require_calibration(info, "imu-only")
        if self.init_velocity == "visual" and not info.stereo:
            raise ValueError("imu-only with init_velocity='visual' needs stereo observations; "
                             "use init_velocity='zero' for a mono/IMU-only sequence")
        self.tracker = StereoTracker(info.K, info.baseline_m) if self.init_velocity == "visual" else None
        self.v = np.zeros(3)
        self.g: np.ndarray | None = None
        self.v_known = self.init_velocity == "zero"
        self.t_prev: float | None = None
        self.t_init: float | None = None
        self.t_kf: float | None = None  # until the velocity is known: the time of the tracker's keyframe
        self.R_kf = np.eye(3)  # and the rotation from the current IMU frame to the keyframe's
        self.last_sample: tuple[np.ndarray, np.ndarray] | None = None
        self.n_no_imu = 0

    def _segs(self, obs, t0, t1):
        ts, acc, gyro = window_samples(obs)
        if len(ts) == 0:
            self.n_no_imu += 1
            if self.last_sample is None:
                return [], True
            a, w = self.last_sample
            return [(t1 - t0, a, w)], True
        self.last_sample = (acc[-1].copy(), gyro[-1].copy())
        if self.g is None:
            self.g = gravity_from_accel(acc)
        return pieces(t0, t1, ts, acc, gyro), False

    def step(self, obs: dict) -> Estimate:
        t = float(obs["t"])
        if self.t_prev is None:  # the episode's first frame: nothing to integrate yet
            self.t_prev = t
            if self.tracker is not None:
                res = self.tracker.measure(obs, np.eye(4))
                self.tracker.commit(np.eye(4))
                self.t_kf = t if res.new_keyframe else None
            return Estimate(np.zeros(6), np.eye(6) * 1e-6)
        t0, self.t_prev = self.t_prev, t
        dt = max(t - t0, 1e-6)
        segs, fallback = self._segs(obs, t0, t)
        if self.g is None:
            self.g = np.array([0.0, 0.0, -GRAVITY])
        if not self.v_known and self.tracker is not None:
            # the velocity at t0 from this pair's visual motion (expressed in i0), if VO can estimate it
            res = self.tracker.measure(obs, np.eye(4))
            new_kf = False
            if res.ok and (self.t_kf is None or self.t_kf == t0):  # the keyframe is the previous frame
                T_i = self.frames.cam_to_imu(res.T_prev_cur)
                self.v = T_i[:3, 3] / dt
            elif res.ok:  # frames omitted since the keyframe: its motion over the time since it, moved to i0
                T_i = self.frames.cam_to_imu(res.T_kf_cur)
                self.v = self.R_kf.T @ (T_i[:3, 3] / max(t - self.t_kf, 1e-6))
            else:
                self.tracker.commit(np.eye(4))
                new_kf = res.new_keyframe
                if new_kf:
                    self.t_kf = t
            if res.ok:
                self.v_known = True
                self.tracker = None  # vision is used for this one pair only
                self.t_init = t0
        R, p, v1, g1 = integrate(segs, self.v, self.g) if segs else (np.eye(3), self.v * dt, self.v, self.g)
        if not self.v_known:  # the attitude of this frame's IMU in the keyframe's (R_kf i_cur -> i_kf)
            self.R_kf = np.eye(3) if new_kf else self.R_kf @ R
        self.v, self.g = v1, GRAVITY * g1 / np.linalg.norm(g1)
        vec = self.frames.imu_vec_to_cam_vec(R, p)
        # covariance: velocity random walk + bias since initialisation, per-step integration error
        age = t - (self.t_init if self.t_init is not None else t0)
        sv2 = self.acc_noise ** 2 * age + (self.acc_bias * age) ** 2 + (0.0 if self.v_known else 100.0)
        st2 = sv2 * dt * dt + (0.01 if fallback else 1e-4)
        sr2 = self.gyro_noise ** 2 * dt * (100.0 if fallback else 1.0) + 1e-8
        return Estimate(vec, np.diag([st2] * 3 + [sr2] * 3))
