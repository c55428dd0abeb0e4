"""The KITTI readers on good input: real KITTI fixtures under tests/data only."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.io import loadmat

from viobench.data.checks import (best_imu_lag, gt_angular_rate_imu, mean_gyro_per_interval,
                                  yaw_rate_correlation, yaw_rate_residual_rms)
from viobench.data.drives import ODOMETRY_DRIVES, RawDrive, raw_drive
from viobench.data.errors import DataError, MissingImuError
from viobench.data.imu_mat import mat_timestamps
from viobench.data.odometry import (list_sequences, load_sequence, png_size, read_calib, read_calib_imu,
                                    read_poses, read_times, resolve_sequences)
from viobench.data.oxts import load_raw_imu, parse_stamp, read_stamps
from viobench.data.raw_calib import read_raw_calibration
from viobench.data.text import read_key_values, read_table

DATA = Path(__file__).parent / "data"
MINI = DATA / "kitti_mini"
K04 = DATA / "kitti_04"
RAW = DATA / "raw"
DAY = RAW / "2011_09_30"
SRC = DATA / "oxts_sources"


def copy_tree(src: Path, dst: Path, skip: tuple[str, ...] = ()) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(*skip) if skip else None)
    return dst


# ---------------------------------------------------------------- odometry layout


def test_kitti_mini_loads():
    seq = load_sequence(MINI, "06")
    assert seq.name == "06" and len(seq) == 51
    assert seq.image_size == (1226, 370) and seq.cameras == (0,)
    img = seq.image(0)
    assert img.dtype == np.uint8 and img.shape == (370, 1226)
    assert seq.image(50).shape == (370, 1226)
    assert seq.poses.shape == (51, 4, 4)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)
    assert seq.source.kind == "kitti" and seq.source.checksum == ""
    assert seq.calib.T_cam0_imu is None  # no raw calibration given, no calib_imu.txt
    assert seq.notices == []
    with pytest.raises(KeyError):
        seq.image(0, camera=1)
    with pytest.raises(IndexError):
        seq.image(51)


def test_kitti_mini_imu_grid():
    seq = load_sequence(MINI, "06")
    imu = seq.require_imu()
    assert len(imu) == 501 and imu.acc.shape == (501, 3) and imu.gyro.shape == (501, 3)
    assert np.array_equal(imu.t[::10], seq.timestamps)  # bitwise
    assert np.all(np.diff(imu.t) > 0)
    assert 90 < imu.rate_hz < 100  # 10 samples per ~0.104 s frame interval
    raw = loadmat(str(MINI / "imus" / "06.mat"))["imu_data_interp"]
    assert np.array_equal(imu.acc, raw[:, :3]) and np.array_equal(imu.gyro, raw[:, 3:])
    assert abs(np.median(imu.acc[:, 2]) - 9.8) < 0.3  # gravity included, z up
    w = seq.imu_window(5)
    assert w.stop - w.start == 11 and imu.t[w.start] == seq.timestamps[4] and imu.t[w.stop - 1] == seq.timestamps[5]
    assert "06.mat" in seq.source.imu_source


def test_mat_timestamps_formula():
    times = np.array([0.0, 0.1044989, 0.2077935, 0.3])
    t = mat_timestamps(times)
    assert t.shape == (31,)
    assert np.array_equal(t[::10], times)
    np.testing.assert_allclose(t[13], times[1] + 0.3 * (times[2] - times[1]), rtol=0, atol=1e-15)


def test_read_times_calib_poses_values():
    t = read_times(MINI / "sequences" / "06" / "times.txt")
    assert t.shape == (51,) and t[0] == 0.0 and t[1] == 1.044989e-01
    c = read_calib(MINI / "sequences" / "06" / "calib.txt")
    assert c.P[0][0, 0] == 707.0912 and c.P[1][0, 3] == -379.8145
    assert c.baseline_m == pytest.approx(0.537, abs=1e-3)
    assert c.Tr.shape == (4, 4) and c.Tr[0, 0] == -1.857739385241e-03 and np.array_equal(c.Tr[3], [0, 0, 0, 1])
    P = read_poses(MINI / "poses" / "06.txt")
    rows = np.loadtxt(MINI / "poses" / "06.txt")
    assert np.array_equal(P[:, :3, :].reshape(-1, 12), rows)
    assert np.array_equal(P[:, 3], np.tile([0, 0, 0, 1.0], (51, 1)))


def test_read_table_and_key_values(tmp_path):
    f = tmp_path / "t.txt"
    f.write_text("1 2 3\n\n4 5 6e-1\n")
    a = read_table(f, 3)
    assert a.dtype == np.float64 and np.array_equal(a, [[1, 2, 3], [4, 5, 0.6]])
    g = tmp_path / "kv.txt"
    g.write_text("# comment: ignored\ncalib_time: 09-Jan-2012 13:59:33\nR: 1 0 0 0 1 0 0 0 1\n")
    kv = read_key_values(g)
    assert kv.text("calib_time") == "09-Jan-2012 13:59:33"
    assert np.array_equal(kv.matrix("R", (3, 3)), np.eye(3))


def test_list_sequences(tmp_path):
    assert list_sequences(MINI) == ["06"]
    root = tmp_path / "r"
    for name in ("10", "04", "junk"):
        (root / "sequences" / name).mkdir(parents=True)
    for name in ("10", "04"):
        (root / "sequences" / name / "times.txt").write_text("0\n")
    assert list_sequences(root) == ["04", "10"]


def test_resolve_sequences(tmp_path):
    root = tmp_path / "r"
    for name in ("04", "11", "city-a"):
        (root / "sequences" / name).mkdir(parents=True)
        (root / "sequences" / name / "times.txt").write_text("0\n")
    assert resolve_sequences(root) == ["04", "11", "city-a"]
    assert resolve_sequences(root, "11, city-a,4,") == ["11", "city-a", "04"]  # '4' finds '04'
    with pytest.raises(DataError) as ei:
        resolve_sequences(root, "11,12")
    assert str(ei.value) == f"{root / 'sequences'}: no sequence '12' (expected one of 04, 11, city-a)"


def test_png_size_reads_the_header_only(tmp_path):
    png = MINI / "sequences" / "06" / "image_0" / "000000.png"
    assert png_size(png) == (1226, 370)
    head = tmp_path / "head.png"
    head.write_bytes(png.read_bytes()[:24])  # the header alone: no pixels to decode
    assert png_size(head) == (1226, 370)
    head.write_bytes(b"GIF89a" + png.read_bytes()[6:24])
    assert png_size(head) is None


def test_root_without_images_or_imu():
    seq = load_sequence(K04, "04")
    assert len(seq) == 271 and seq.poses.shape == (271, 4, 4)
    assert seq.image_size is None and seq.cameras == ()
    assert seq.imu is None and not seq.has_imu
    assert any("no IMU for sequence 04" in n.message and "IMU models will refuse" in n.message for n in seq.notices)
    with pytest.raises(MissingImuError, match="needs IMU"):
        seq.require_imu()
    with pytest.raises(KeyError):
        seq.image(0)


def test_sequence_without_poses(tmp_path):
    root = copy_tree(MINI, tmp_path / "m", skip=("poses",))
    seq = load_sequence(root, "06")
    assert seq.poses is None and np.isnan(seq.path_length_m)


def test_manifest_and_calib_imu(tmp_path):
    root = copy_tree(MINI, tmp_path / "m", skip=("image_0",))
    sd = root / "sequences" / "06"
    (sd / "manifest.json").write_text('{"source": "embedded-rendered", "checksum": "abc123", "frames": 51}')
    T = read_raw_calibration(DAY).T_cam0_imu
    (sd / "calib_imu.txt").write_text("# viobench extension: IMU -> camera 0\nT_cam0_imu: "
                                      + " ".join(f"{v:.12e}" for v in T[:3].ravel()) + "\n")
    seq = load_sequence(root, "06")
    assert seq.source.kind == "embedded-rendered" and seq.source.checksum == "abc123"
    np.testing.assert_allclose(seq.calib.T_cam0_imu, T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(read_calib_imu(sd / "calib_imu.txt"), T, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- decoded .npy cache


def _write_cache(seq_dir: Path, frames: np.ndarray) -> None:
    np.save(seq_dir / "image_0.npy", frames)


def test_npy_cache_matches_pngs(tmp_path):
    root = copy_tree(MINI, tmp_path / "m")
    sd = root / "sequences" / "06"
    png = load_sequence(root, "06")
    frames = np.stack([cv2.imread(str(sd / "image_0" / f"{k:06d}.png"), cv2.IMREAD_GRAYSCALE) for k in range(51)])
    _write_cache(sd, frames)
    cached = load_sequence(root, "06")
    assert 0 in cached._load_image.npys and cached.notices == []
    for k in range(51):
        a, b = png.image(k), cached.image(k)
        assert a.dtype == b.dtype == np.uint8 and np.array_equal(a, b)
    assert type(cached.image(3)) is np.ndarray and not isinstance(cached.image(3), np.memmap)
    again = pickle.loads(pickle.dumps(cached))  # picklable for worker processes
    assert np.array_equal(again.image(7), png.image(7))
    # a root with the cache but no PNG folder uses the cache alone
    shutil.rmtree(sd / "image_0")
    alone = load_sequence(root, "06")
    assert alone.image_size == (1226, 370) and alone.cameras == (0,)
    assert np.array_equal(alone.image(50), frames[50])


def test_npy_cache_with_wrong_shape_is_ignored(tmp_path):
    root = copy_tree(MINI, tmp_path / "m")
    sd = root / "sequences" / "06"
    _write_cache(sd, np.zeros((50, 370, 1226), np.uint8))
    seq = load_sequence(root, "06")
    assert 0 not in seq._load_image.npys
    assert any("image_0.npy" in n.path and "ignored" in n.message for n in seq.notices)
    assert seq.image(0).any()


# ---------------------------------------------------------------- raw calibration


def test_raw_calib_tr_matches_odometry_calib():
    rc = read_raw_calibration(DAY)
    for root, name in ((K04, "04"), (MINI, "06")):
        Tr = read_calib(root / "sequences" / name / "calib.txt").Tr
        assert np.abs(rc.Tr - Tr).max() < 1e-12
    np.testing.assert_array_equal(rc.T_cam0_imu, rc.Tr @ rc.T_velo_imu)
    R = rc.T_cam0_imu[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    # IMU x (forward) is camera z (forward); IMU z (up) is camera -y (down is +y)
    assert R[2, 0] > 0.999 and R[1, 2] < -0.999
    np.testing.assert_allclose(rc.P_rect[0], read_calib(K04 / "sequences" / "04" / "calib.txt").P[0], atol=1e-9)


def test_load_sequence_uses_raw_calibration():
    seq = load_sequence(MINI, "06", raw_root=RAW)
    np.testing.assert_array_equal(seq.calib.T_cam0_imu, read_raw_calibration(DAY).T_cam0_imu)
    assert "06.mat" in seq.source.imu_source  # imus/XX.mat comes first
    assert not any("differs" in n.message for n in seq.notices)


# ---------------------------------------------------------------- OXTS


def test_parse_stamp_keeps_nanoseconds():
    a = parse_stamp("2011-09-30 12:55:28.541478204")
    b = parse_stamp("2011-09-30 12:55:28.541478205")
    assert b - a == 1
    assert parse_stamp("2011-09-30 12:55:29") - a == 458521796
    assert parse_stamp("1970-01-02 00:00:00.5") == 86400 * 10**9 + 5 * 10**8
    s = read_stamps(DAY / "2011_09_30_drive_0016_sync" / "oxts" / "timestamps.txt")
    assert s.dtype == np.int64 and s.shape == (279,) and np.all(np.diff(s) > 0)


def test_drive_table():
    assert raw_drive("08") == RawDrive("2011_09_30", "0028", 1100, 5170)
    assert raw_drive("00").name == "2011_10_03_drive_0027" and raw_drive("00").num_frames == 4541
    assert raw_drive("04").num_frames == len(read_times(K04 / "sequences" / "04" / "times.txt"))
    assert raw_drive("11") is None and len(ODOMETRY_DRIVES) == 11


def _sync_only(tmp_path: Path) -> Path:
    raw = copy_tree(RAW, tmp_path / "raw")
    shutil.rmtree(raw / "2011_09_30" / "2011_09_30_drive_0016_extract")
    return raw


def test_oxts_sync_fixture(tmp_path):
    raw = _sync_only(tmp_path)
    seq = load_sequence(K04, "04", raw_root=raw)
    imu, times = seq.require_imu(), seq.timestamps
    src = np.load(SRC / "imu_04_sync10hz.npy")
    keep = (src[:, 0] >= times[0] - 0.1) & (src[:, 0] <= times[-1] + 0.1)
    assert len(imu) == keep.sum() == 271
    assert np.array_equal(imu.acc, src[keep, 1:4]) and np.array_equal(imu.gyro, src[keep, 4:7])
    np.testing.assert_allclose(imu.t, src[keep, 0], rtol=0, atol=2e-9)
    assert imu.rate_hz == pytest.approx(10, abs=0.5)
    assert "sync" in imu.source and seq.source.imu_source == imu.source
    assert seq.notices == []
    assert seq.calib.T_cam0_imu is not None


def test_oxts_sync_without_camera_stamps(tmp_path):
    raw = _sync_only(tmp_path)
    (raw / "2011_09_30" / "2011_09_30_drive_0016_sync" / "image_00" / "timestamps.txt").unlink()
    times = read_times(K04 / "sequences" / "04" / "times.txt")
    imu, notices = load_raw_imu(raw, "04", times)
    src = np.load(SRC / "imu_04_sync10hz.npy")
    assert imu.t[0] == 0.0 and np.array_equal(imu.gyro[:5], src[:5, 4:7])
    assert any("OXTS timestamp of raw frame 0" in n.message for n in notices)


def test_oxts_start_offset(tmp_path):
    """Odometry frame k = raw frame start + k: the clock is zeroed at raw frame `start`."""
    raw = _sync_only(tmp_path)
    times_all = read_times(K04 / "sequences" / "04" / "times.txt")
    start = 5
    times = times_all[start:start + 20] - times_all[start]
    imu, notices = load_raw_imu(raw, "04", times, drive=RawDrive("2011_09_30", "0016", start, start + 19))
    src = np.load(SRC / "imu_04_sync10hz.npy")
    t_src = src[:, 0] - times_all[start]
    keep = (t_src >= -0.1) & (t_src <= times[-1] + 0.1)
    np.testing.assert_allclose(imu.t, t_src[keep], atol=2e-9)
    assert np.array_equal(imu.acc, src[keep, 1:4]) and notices == []


def test_oxts_extract_fixture_preferred(tmp_path):
    root = copy_tree(K04, tmp_path / "k04")
    tf = root / "sequences" / "04" / "times.txt"
    tf.write_text("".join(tf.read_text().splitlines(keepends=True)[:30]))
    (root / "poses" / "04.txt").unlink()
    seq = load_sequence(root, "04", raw_root=RAW)
    imu, times = seq.require_imu(), seq.timestamps
    assert "extract" in imu.source
    src = np.load(SRC / "imu_04_mat_rows0-300.npy")
    t_src = mat_timestamps(read_times(K04 / "sequences" / "04" / "times.txt"))[:301]
    keep = (t_src >= times[0] - 0.1) & (t_src <= times[-1] + 0.1)
    assert 290 < keep.sum() < 301 and len(imu) == keep.sum()
    np.testing.assert_allclose(imu.t, t_src[keep], rtol=0, atol=1e-9)
    assert np.array_equal(imu.acc, src[keep, :3]) and np.array_equal(imu.gyro, src[keep, 3:])
    assert 95 < imu.rate_hz < 98
    assert seq.notices == []


def test_oxts_extract_with_its_own_camera_stamps(tmp_path):
    raw = copy_tree(RAW, tmp_path / "raw")
    shutil.rmtree(raw / "2011_09_30" / "2011_09_30_drive_0016_sync")
    times = read_times(K04 / "sequences" / "04" / "times.txt")[:30]
    imu, _ = load_raw_imu(raw, "04", times)
    assert "extract" in imu.source and imu.t[0] == 0.0


def test_oxts_coverage_notice():
    seq = load_sequence(K04, "04", raw_root=RAW)  # the extract fixture covers 3 s of 28 s
    assert "extract" in seq.imu.source
    assert any("IMU covers" in n.message for n in seq.notices)


# ---------------------------------------------------------------- gyro against ground truth


def test_gyro_yaw_rate_matches_ground_truth():
    """Mean gyro z per frame interval against the GT yaw rate in the IMU frame, 50 intervals of 06.

    Frames 0-50 of 06 are a nearly straight stretch (GT yaw rate std 0.008 rad/s), so the correlation is
    0.95, not the 0.999 of the whole sequence; the residual (0.0024 rad/s RMS) is the tighter test.
    The KITTI IMU lags the ground truth by about 0.06 s; at that lag the correlation is 0.975.
    """
    seq = load_sequence(MINI, "06", raw_root=RAW)
    assert yaw_rate_correlation(seq) >= 0.94
    assert yaw_rate_residual_rms(seq) < 0.004
    gt = gt_angular_rate_imu(seq.poses, seq.timestamps, seq.calib.T_cam0_imu)
    gyro = mean_gyro_per_interval(seq.imu, seq.timestamps)
    assert gt.shape == gyro.shape == (50, 3)
    # a wrong extrinsic (camera frame taken for the IMU frame) breaks the agreement
    wrong = np.corrcoef(gt_angular_rate_imu(seq.poses, seq.timestamps, np.eye(4))[:, 2], gyro[:, 2])[0, 1]
    assert wrong < 0.9
    lag, corr = best_imu_lag(seq)
    assert 0.03 <= lag <= 0.09 and corr > yaw_rate_correlation(seq) and corr >= 0.97
    assert yaw_rate_residual_rms(seq, lag_s=lag) < 0.002
