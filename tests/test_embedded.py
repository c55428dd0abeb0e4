"""The shipped assets: real KITTI poses, times, calibration and IMU of 00-10."""

from __future__ import annotations

import numpy as np
import pytest

from viobench.data import embedded

# Frame counts of the KITTI odometry sequences 00-10 (the devkit's table).
KITTI_FRAMES = {"00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761, "06": 1101,
                "07": 1101, "08": 4071, "09": 1591, "10": 1201}


@pytest.mark.parametrize("name", embedded.SEQUENCES)
def test_every_sequence_has_poses_and_times_of_the_kitti_length(name):
    info = embedded.info(name)
    assert info.frames == KITTI_FRAMES[name]
    rows = embedded._table(f"poses/{name}.txt")
    assert rows.shape == (KITTI_FRAMES[name], 12)
    np.testing.assert_allclose(rows[0], [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0], atol=1e-6)


@pytest.mark.parametrize("name", embedded.SEQUENCES)
def test_imu_rows_match_the_frame_grid(name):
    rows = embedded.imu_rows(name)
    if name == "03":
        assert rows is None and not embedded.info(name).has_imu
        return
    assert rows.shape == (10 * (KITTI_FRAMES[name] - 1) + 1, 6)
    assert rows.dtype == np.float64 and np.isfinite(rows).all()
    # gravity is in the accelerometer: its mean norm is close to 9.81 m/s^2
    assert abs(np.linalg.norm(rows[:, :3], axis=1).mean() - 9.81) < 0.3


def test_sequence_04_is_271_frames_and_394_m():
    info = embedded.info("04")
    assert info.frames == 271
    assert info.path_length_m == pytest.approx(393.6, abs=0.5)
    assert info.duration_s == pytest.approx(28.1, abs=0.1)


def test_calibration_is_shipped_for_all_but_03():
    for name in embedded.SEQUENCES:
        assert embedded.info(name).has_calib == (name != "03")
    assert not embedded.info("03").renderable


def test_T_velo_imu_is_a_rigid_transform():
    T = embedded.T_velo_imu()
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(T[:3, 3], [-8.086759e-01, 3.195559e-01, -7.997231e-01])


@pytest.mark.parametrize("text,split,expected", [
    ("04,07,10", None, ["04", "07", "10"]),
    ("4, 7", None, ["04", "07"]),
    (None, "test", ["04", "07", "10"]),
    (None, "train", ["00", "01", "02", "05", "06", "08", "09"]),
    (None, None, ["04", "07", "10"]),
])
def test_resolve_names(text, split, expected):
    assert embedded.resolve_names(text, split) == expected


@pytest.mark.parametrize("text,split,message", [
    ("11", None, "unknown sequence '11'"),
    ("abc", None, "unknown sequence 'abc'"),
    (None, "val", "unknown split 'val'"),
    ("04", "test", "not both"),
])
def test_resolve_names_errors(text, split, message):
    with pytest.raises(ValueError, match=message):
        embedded.resolve_names(text, split)


def test_unknown_sequence_info_is_a_clear_error():
    with pytest.raises(KeyError, match="no embedded sequence '21'"):
        embedded.info("21")
