"""The records the data layer hands out: Calibration, ImuStream, SourceInfo and Sequence."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from viobench.data.errors import MissingImuError, Notice

CAMERAS = (0, 1, 2, 3)  # image_0 gray left, image_1 gray right, image_2 colour left, image_3 colour right


@dataclass(frozen=True, eq=False)
class Calibration:
    """Rectified projections P0..P3 (3x4), velodyne->camera-0 `Tr` and IMU->camera-0 (4x4, or None)."""

    P: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    Tr: np.ndarray | None = None
    T_cam0_imu: np.ndarray | None = None

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsics of camera 0 (all rectified cameras share them up to the principal point)."""
        return self.P[0][:, :3].copy()

    def K_of(self, camera: int) -> np.ndarray:
        """The 3x3 intrinsics of one camera."""
        return self.P[camera][:, :3].copy()

    def principal_point(self, camera: int) -> tuple[float, float]:
        """(cx, cy) of one camera, in pixels."""
        P = self.P[camera]
        return float(P[0, 2]), float(P[1, 2])

    def T_cam0_cam(self, camera: int) -> np.ndarray:
        """Pose of a rectified camera in the camera-0 frame (a pure x offset, from P[camera][0, 3])."""
        P = self.P[camera]
        T = np.eye(4)
        T[0, 3] = -P[0, 3] / P[0, 0]
        return T

    @property
    def baseline_m(self) -> float:
        """Stereo baseline between the gray cameras 0 and 1, in metres."""
        return float(self.T_cam0_cam(1)[0, 3])


@dataclass(frozen=True, eq=False)
class ImuStream:
    """IMU samples at their own rate, in the IMU frame (x forward, y left, z up; gravity included)."""

    t: np.ndarray  # (M,) seconds, on the sequence's clock (frame 0 at t = timestamps[0])
    acc: np.ndarray  # (M, 3) m/s^2
    gyro: np.ndarray  # (M, 3) rad/s
    source: str = ""
    nominal_rate_hz: float | None = None  # the rate the source declares (the .mat files: 100 Hz)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def rate_hz(self) -> float:
        """The measured sampling rate in Hz, from the median spacing of the timestamps.

        The 100 Hz `.mat` files put 10 samples in each ~0.104 s frame interval, so they measure ~96 Hz.
        """
        if len(self) < 2:
            return float("nan")
        return float(1.0 / np.median(np.diff(self.t)))

    def between(self, t0: float, t1: float) -> slice:
        """The slice of samples with t0 <= t <= t1 (both ends included)."""
        lo = int(np.searchsorted(self.t, t0, side="left"))
        hi = int(np.searchsorted(self.t, t1, side="right"))
        return slice(lo, hi)


@dataclass(frozen=True)
class SourceInfo:
    """Where a sequence came from: real KITTI files or the embedded rendered dataset."""

    kind: Literal["kitti", "embedded-rendered"]
    root: str
    checksum: str = ""  # sha256 over the sequence's files as recorded by a manifest, when there is one
    imu_source: str = ""


ImageLoader = Callable[[int, int], np.ndarray]


@dataclass(eq=False)
class Sequence:
    """One KITTI odometry sequence: frame times, lazy images, IMU, ground truth and calibration."""

    name: str
    timestamps: np.ndarray  # (N,) seconds
    calib: Calibration
    image_size: tuple[int, int] | None  # (width, height), None when the root has no images
    cameras: tuple[int, ...]  # which image_k folders are present
    poses: np.ndarray | None  # (N, 4, 4) camera-0 pose of frame k in camera-0 of frame 0
    imu: ImuStream | None
    source: SourceInfo
    notices: list[Notice] = field(default_factory=list)
    _load_image: ImageLoader | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def num_frames(self) -> int:
        return len(self)

    def image(self, k: int, camera: int = 0) -> np.ndarray:
        """Frame k of camera 0..3: uint8 HxW for gray, HxWx3 (BGR) for colour."""
        if camera not in self.cameras or self._load_image is None:
            raise KeyError(f"sequence {self.name}: camera image_{camera} is not available (have {list(self.cameras)})")
        if not 0 <= k < len(self):
            raise IndexError(f"sequence {self.name}: frame {k} out of range 0..{len(self) - 1}")
        return self._load_image(k, camera)

    @property
    def has_imu(self) -> bool:
        return self.imu is not None

    def require_imu(self) -> ImuStream:
        """The IMU stream, or a clear error for models that cannot run without it."""
        if self.imu is None:
            raise MissingImuError(self.source.root, f"sequence {self.name} has no IMU data; "
                                  "this model needs IMU (vision-only models still run)")
        return self.imu

    @property
    def duration_s(self) -> float:
        return float(self.timestamps[-1] - self.timestamps[0]) if len(self) else 0.0

    @property
    def path_length_m(self) -> float:
        """Length of the ground-truth path of camera 0, in metres (nan without ground truth)."""
        if self.poses is None:
            return float("nan")
        return float(np.linalg.norm(np.diff(self.poses[:, :3, 3], axis=0), axis=1).sum())

    def imu_window(self, k: int) -> slice:
        """IMU samples from frame k-1 to frame k, both end points included (empty for k = 0)."""
        if self.imu is None or k == 0:
            return slice(0, 0)
        return self.imu.between(float(self.timestamps[k - 1]), float(self.timestamps[k]))


def as_path(p: str | Path) -> Path:
    return Path(p).expanduser()
