"""ORB-SLAM3 settings (OpenCV YAML) written from a `SequenceInfo`, never by hand.

The file uses ORB-SLAM3's original key set (the one of its KITTI examples: `Camera.fx`, `Camera.bf`, `Tbc`),
not the `File.version: "1.0"` one: with rectified stereo the 1.0 reader leaves camera 2 unset and the
wheel's ORB-SLAM3 dereferences it while printing the settings (a segfault at start-up, seen here).

What comes from where (docs/BASELINES.md, "ORB-SLAM3"):
- `Camera.fx/fy/cx/cy`, `Camera.width/height`: the intrinsics of camera 0 at the size the model receives
  (`SequenceInfo.K`, `image_size`); the images are rectified, so no distortion, and
  `Camera.bf` = `SequenceInfo.baseline_m` x fx;
- `Camera.fps`: the sequence's mean frame rate, rounded (`SequenceInfo.frame_rate_hz`; 10 for KITTI);
- `Tbc`: camera 0 -> IMU, the inverse of `SequenceInfo.T_cam0_imu`; `IMU.Frequency`: the IMU rate;
- `IMU.NoiseGyro/NoiseAcc/GyroWalk/AccWalk`: continuous-time densities, by default the figures of
  viobench's own `ukf-vio` (0.003 rad/s/sqrt(Hz), 0.2 m/s^2/sqrt(Hz), 1e-5, 1e-3), overridable;
- `ORBextractor.*` and `ThDepth`: the values of ORB-SLAM3's KITTI stereo examples (1200 features,
  scale 1.2, 8 levels, FAST 20/7, close points within 35 baselines).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viobench.geometry import invert
from viobench.model_api import SequenceInfo

__all__ = ["OrbSettings", "settings_text", "settings_values", "write_settings"]


@dataclass(frozen=True)
class OrbSettings:
    """The tunable part of the settings; the rest comes from the sequence."""

    n_features: int = 1200
    scale_factor: float = 1.2
    n_levels: int = 8
    ini_th_fast: int = 20
    min_th_fast: int = 7
    th_depth: float = 35.0
    noise_gyro: float = 0.003
    noise_acc: float = 0.2
    gyro_walk: float = 1e-5
    acc_walk: float = 1e-3


_VIEWER = {"Viewer.KeyFrameSize": 0.6, "Viewer.KeyFrameLineWidth": 2.0, "Viewer.GraphLineWidth": 1.0,
           "Viewer.PointSize": 2.0, "Viewer.CameraSize": 0.7, "Viewer.CameraLineWidth": 3.0,
           "Viewer.ViewpointX": 0.0, "Viewer.ViewpointY": -100.0, "Viewer.ViewpointZ": -0.1,
           "Viewer.ViewpointF": 2000.0}  # required keys, unused without a viewer


def settings_values(info: SequenceInfo, inertial: bool, opts: OrbSettings = OrbSettings()) -> dict:
    """Every key of the settings file with its value (floats stay floats: ORB-SLAM3 checks the YAML type)."""
    if not info.stereo:
        raise ValueError(f"sequence {info.name}: ORB-SLAM3 stereo needs the right camera (image_1)")
    if not info.baseline_m or info.baseline_m <= 0:
        raise ValueError(f"sequence {info.name}: stereo baseline is {info.baseline_m!r}, expected > 0 m")
    K = np.asarray(info.K, dtype=np.float64)
    w, h = (int(v) for v in info.image_size)
    fps = info.frame_rate_hz if info.frame_rate_hz else 10.0
    fx = float(K[0, 0])
    v: dict = {"Camera.type": "PinHole", "Camera.fx": fx, "Camera.fy": float(K[1, 1]),
               "Camera.cx": float(K[0, 2]), "Camera.cy": float(K[1, 2]),
               "Camera.k1": 0.0, "Camera.k2": 0.0, "Camera.p1": 0.0, "Camera.p2": 0.0,
               "Camera.width": w, "Camera.height": h, "Camera.fps": max(1, int(round(fps))), "Camera.RGB": 0,
               "Camera.bf": float(info.baseline_m) * fx, "ThDepth": float(opts.th_depth)}
    if inertial:
        if not info.has_imu or info.T_cam0_imu is None:
            raise ValueError(f"sequence {info.name}: ORB-SLAM3 stereo-inertial needs the IMU and its "
                             "calibration (T_cam0_imu)")
        if not info.imu_rate_hz:
            raise ValueError(f"sequence {info.name}: the IMU rate is unknown")
        v.update({"Tbc": invert(np.asarray(info.T_cam0_imu, dtype=np.float64)).astype(np.float32),
                  "IMU.NoiseGyro": float(opts.noise_gyro), "IMU.NoiseAcc": float(opts.noise_acc),
                  "IMU.GyroWalk": float(opts.gyro_walk), "IMU.AccWalk": float(opts.acc_walk),
                  "IMU.Frequency": int(round(info.imu_rate_hz))})  # an integer in this key set
    v.update({"ORBextractor.nFeatures": int(opts.n_features), "ORBextractor.scaleFactor": float(opts.scale_factor),
              "ORBextractor.nLevels": int(opts.n_levels), "ORBextractor.iniThFAST": int(opts.ini_th_fast),
              "ORBextractor.minThFAST": int(opts.min_th_fast)})
    v.update(_VIEWER)
    return v


def _yaml_value(value) -> str:
    """One value as OpenCV YAML: reals always with a decimal point, ints bare, strings quoted, 4x4 matrices."""
    if isinstance(value, str):
        return '"' + value.replace('"', '') + '"'
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not np.isfinite(value):
            raise ValueError(f"a setting is {value!r}, expected a finite number")
        return f"{value:.10e}"
    a = np.asarray(value, dtype=np.float32)
    data = ", ".join(f"{float(x):.9e}" for x in a.reshape(-1))
    return f"!!opencv-matrix\n   rows: {a.shape[0]}\n   cols: {a.shape[1]}\n   dt: f\n   data: [ {data} ]"


def settings_text(info: SequenceInfo, inertial: bool, opts: OrbSettings = OrbSettings()) -> str:
    """The settings file's text (OpenCV's writer refuses the dotted key names ORB-SLAM3 reads)."""
    lines = ["%YAML:1.0", f"# ORB-SLAM3 settings written by viobench for sequence {info.name}"]
    lines += [f"{key}: {_yaml_value(value)}" for key, value in settings_values(info, inertial, opts).items()]
    return "\n".join(lines) + "\n"


def write_settings(path: str | Path, info: SequenceInfo, inertial: bool, opts: OrbSettings = OrbSettings()) -> Path:
    """Write the settings file atomically and return its path."""
    from viobench.atomic import write_text

    return write_text(Path(path), settings_text(info, inertial, opts))
