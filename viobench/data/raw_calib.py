"""Readers for the KITTI raw calibration files of one recording day (`<raw_root>/<date>/calib_*.txt`).

- `calib_imu_to_velo.txt`, `calib_velo_to_cam.txt`: `R:` 9 floats (row-major), `T:` 3 floats (metres);
  they give T_velo_imu and T_cam0unrect_velo (points of the source frame into the target frame).
- `calib_cam_to_cam.txt`: `R_rect_00:` 9 floats, `P_rect_00..03:` 12 floats each (and more we do not use).

The odometry `Tr` (velodyne -> rectified camera 0) is R_rect_00 (as 4x4) @ T_cam0unrect_velo, and the
IMU -> rectified camera 0 transform is T_cam0_imu = Tr @ T_velo_imu.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viobench.data.errors import DataError
from viobench.data.text import read_key_values
from viobench.geometry import make_pose

ORTHONORMAL_TOL = 1e-5  # raw calib rotations are printed with 7 significant digits


def _check_rotation(R: np.ndarray, path: Path, key: str, line: int) -> None:
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > ORTHONORMAL_TOL or det < 0:
        raise DataError(path, f"{key} is not a rotation (|R R^T - I| = {err:.2e}, det = {det:.6f})", line=line,
                        expected=f"orthonormal within {ORTHONORMAL_TOL:g}, det +1")


def read_rigid(path: str | Path) -> np.ndarray:
    """A 4x4 transform from a raw `R: 9 floats` / `T: 3 floats` file."""
    p = Path(path)
    kv = read_key_values(p)
    R = kv.matrix("R", (3, 3))
    _check_rotation(R, p, "R", kv.entries["R"][1])
    return make_pose(R, kv.floats("T", 3))


@dataclass(frozen=True, eq=False)
class CamToCam:
    """What viobench uses from calib_cam_to_cam.txt."""

    R_rect_00: np.ndarray  # (3, 3) unrectified camera 0 -> rectified camera 0
    P_rect: tuple[np.ndarray, ...]  # four (3, 4) rectified projections


def read_cam_to_cam(path: str | Path) -> CamToCam:
    """R_rect_00 and P_rect_00..03 from calib_cam_to_cam.txt."""
    p = Path(path)
    kv = read_key_values(p)
    R = kv.matrix("R_rect_00", (3, 3))
    _check_rotation(R, p, "R_rect_00", kv.entries["R_rect_00"][1])
    P = tuple(kv.matrix(f"P_rect_0{i}", (3, 4)) for i in range(4))
    return CamToCam(R, P)


@dataclass(frozen=True, eq=False)
class RawCalibration:
    """The raw calibration of one day, with the derived odometry-style transforms."""

    T_velo_imu: np.ndarray  # (4, 4) IMU -> velodyne
    T_cam0unrect_velo: np.ndarray  # (4, 4) velodyne -> unrectified camera 0
    R_rect_00: np.ndarray  # (3, 3)
    P_rect: tuple[np.ndarray, ...]

    @property
    def Tr(self) -> np.ndarray:
        """Velodyne -> rectified camera 0 (4x4), as `Tr` in odometry calib.txt."""
        R4 = np.eye(4)
        R4[:3, :3] = self.R_rect_00
        return R4 @ self.T_cam0unrect_velo

    @property
    def T_cam0_imu(self) -> np.ndarray:
        """IMU -> rectified camera 0 (4x4)."""
        return self.Tr @ self.T_velo_imu


def read_raw_calibration(day_dir: str | Path) -> RawCalibration:
    """Read the three calib files in a raw day folder such as `<raw_root>/2011_09_30`."""
    d = Path(day_dir)
    c2c = read_cam_to_cam(d / "calib_cam_to_cam.txt")
    return RawCalibration(
        T_velo_imu=read_rigid(d / "calib_imu_to_velo.txt"),
        T_cam0unrect_velo=read_rigid(d / "calib_velo_to_cam.txt"),
        R_rect_00=c2c.R_rect_00,
        P_rect=c2c.P_rect,
    )


def has_raw_calibration(day_dir: str | Path) -> bool:
    """Whether all three raw calib files exist in the folder."""
    d = Path(day_dir)
    return all((d / f).is_file() for f in ("calib_cam_to_cam.txt", "calib_imu_to_velo.txt", "calib_velo_to_cam.txt"))

