"""Regenerate the KITTI-raw-format OXTS fixtures under tests/data/raw/ from real KITTI IMU arrays.

Usage: python tests/data/make_oxts_fixtures.py [KITTI_SHARED_DIR]

KITTI_SHARED_DIR holds `raw/oxts_sync_10hz/imu_04.npy` (10 Hz synced OXTS of 2011_09_30_drive_0016:
t, ax ay az, wx wy wz) and `imu_100hz/04.mat` (100 Hz IMU of odometry sequence 04). Frame times come
from tests/data/kitti_04/sequences/04/times.txt.

What is real and what is constructed:
- acc and gyro values are the real KITTI values, written with Python's round-trip float repr;
- all other OXTS fields (position, attitude, velocities, accuracies, modes) are fixed placeholders;
- absolute timestamps are constructed: BASE + times.txt for the camera, BASE + the .npy `t` column for
  the synced OXTS, BASE + the 100 Hz grid implied by the .mat (10 steps per frame interval) for the
  extract OXTS (first EXTRACT_ROWS rows only, to keep the fixture small).
The source arrays are saved beside the fixtures (tests/data/oxts_sources/) as the tests' oracle.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
from scipy.io import loadmat

HERE = Path(__file__).resolve().parent
DAY = HERE / "raw" / "2011_09_30"
DRIVE = "2011_09_30_drive_0016"
BASE = (2011, 9, 30, 12, 55, 28, 541478204)  # constructed start: date, h, m, s, ns
EXTRACT_ROWS = 301
# placeholders for the fields that are not IMU: lat lon alt roll pitch yaw vn ve vf vl vu
PRE = ["49.030860615858", "8.3398214376304", "115.43538665771", "0.025", "-0.0072", "-1.2051",
       "-4.3", "-9.7", "10.6", "0.01", "0.02"]
MID = ["0.0", "0.0", "0.0"]  # af al au, wf wl wu: placeholders (0) so a reader using them would fail
POST = ["0.03", "0.02", "4", "10", "5", "5", "6"]  # pos_accuracy vel_accuracy navstat numsats posmode velmode orimode


def stamp(offset_ns: int) -> str:
    """BASE + offset as `YYYY-MM-DD HH:MM:SS.fffffffff` (offset below one hour; no day roll-over)."""
    y, mo, d, h, mi, s, ns = BASE
    total = ((h * 60 + mi) * 60 + s) * 1_000_000_000 + ns + offset_ns
    sec, frac = divmod(total, 1_000_000_000)
    return f"{y:04d}-{mo:02d}-{d:02d} {sec // 3600:02d}:{sec // 60 % 60:02d}:{sec % 60:02d}.{frac:09d}"


def write_oxts(folder: Path, t_s: np.ndarray, acc: np.ndarray, gyro: np.ndarray) -> None:
    if folder.exists():
        shutil.rmtree(folder)
    (folder / "data").mkdir(parents=True)
    (folder / "timestamps.txt").write_text("".join(stamp(round(t * 1e9)) + "\n" for t in t_s))
    for i in range(t_s.shape[0]):
        fields = PRE + [repr(float(v)) for v in acc[i]] + MID + [repr(float(v)) for v in gyro[i]] + MID + POST
        assert len(fields) == 30
        (folder / "data" / f"{i:010d}.txt").write_text(" ".join(fields) + "\n")


def main(src: Path) -> None:
    times = np.loadtxt(HERE / "kitti_04" / "sequences" / "04" / "times.txt")
    sync = np.load(src / "raw" / "oxts_sync_10hz" / "imu_04.npy")  # (279, 7)
    mat = loadmat(str(src / "imu_100hz" / "04.mat"))["imu_data_interp"][:EXTRACT_ROWS]
    out = HERE / "oxts_sources"
    out.mkdir(exist_ok=True)
    np.save(out / "imu_04_sync10hz.npy", sync)
    np.save(out / "imu_04_mat_rows0-300.npy", mat)

    # camera-0 timestamps of all 279 raw frames: times.txt for 0..270, then the mean frame step
    n_raw = sync.shape[0]
    step = float(np.mean(np.diff(times)))
    cam = np.concatenate([times, times[-1] + step * np.arange(1, n_raw - times.shape[0] + 1)])
    for variant in ("sync", "extract"):
        img = DAY / f"{DRIVE}_{variant}" / "image_00"
        img.mkdir(parents=True, exist_ok=True)
        (img / "timestamps.txt").write_text("".join(stamp(round(t * 1e9)) + "\n" for t in cam))

    write_oxts(DAY / f"{DRIVE}_sync" / "oxts", sync[:, 0], sync[:, 1:4], sync[:, 4:7])
    k, i = np.arange(EXTRACT_ROWS) // 10, np.arange(EXTRACT_ROWS) % 10
    t100 = times[k] + i / 10 * (times[k + 1] - times[k])
    write_oxts(DAY / f"{DRIVE}_extract" / "oxts", t100, mat[:, :3], mat[:, 3:6])


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("/work/shared/data/kitti"))
