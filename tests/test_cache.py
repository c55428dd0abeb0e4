"""The embedded cache: layout, prepare, manifest, verify, resume after interruption, and the CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from viobench import cli
from viobench.data import cache, embedded
from viobench.data.odometry import load_sequence


@pytest.mark.parametrize("name", ["04", "07", "10"])
def test_layout_without_images_loads_through_the_kitti_reader(tmp_path, name):
    cache.write_layout(name, tmp_path)
    seq = load_sequence(tmp_path, name)
    info = embedded.info(name)
    assert len(seq) == info.frames
    assert seq.poses.shape == (info.frames, 4, 4)
    assert seq.path_length_m == pytest.approx(info.path_length_m)
    assert seq.imu is not None and seq.imu.nominal_rate_hz == 100 and 95 < seq.imu.rate_hz < 100
    assert len(seq.imu) == 10 * (info.frames - 1) + 1
    np.testing.assert_array_equal(seq.imu.t[::10], seq.timestamps)
    np.testing.assert_allclose(seq.imu.acc, embedded.imu_rows(name)[:, :3])
    np.testing.assert_allclose(seq.calib.T_cam0_imu, cache.T_cam0_imu(name), atol=1e-11)
    assert seq.image_size is None and seq.cameras == ()


@pytest.mark.parametrize("name,lag_s", [("07", 0.0), ("10", 0.0), ("04", 0.06)])
def test_gyro_yaw_rate_follows_ground_truth(tmp_path, name, lag_s):
    """The real IMU and the real poses agree: yaw-rate correlation >= 0.99.

    07 and 10 reach 0.998 as read. 04 is a straight drive (yaw-rate std 0.0065 rad/s, the size of the
    noise) and reaches 0.946 as read; the KITTI IMU trails the ground truth by about 0.06 s, and with that
    lag 04 reaches 0.992. The readers never shift timestamps; the lag is a check-time parameter.
    """
    from viobench.data.checks import yaw_rate_correlation, yaw_rate_residual_rms

    cache.write_layout(name, tmp_path)
    seq = load_sequence(tmp_path, name)
    assert yaw_rate_correlation(seq, lag_s=lag_s) >= 0.99
    assert yaw_rate_residual_rms(seq, lag_s=0.06) < 0.005


@pytest.mark.slow
def test_prepare_04_then_info_verify_and_rerun(prepared_04, capsys):
    root = prepared_04
    m = json.loads(cache.manifest_path(root, "04").read_text())
    assert m["source"] == "embedded-rendered" and m["frames"] == 271 and m["image_size"] == [1226, 370]
    seq = load_sequence(root, "04")
    assert seq.source.kind == "embedded-rendered" and seq.source.checksum == m["checksum"]
    assert seq.cameras[:2] == (0, 1) and seq.image_size == (1226, 370)
    img = seq.image(100, 0)
    assert img.dtype == np.uint8 and img.shape == (370, 1226)
    png = __import__("cv2").imread(str(root / "sequences/04/image_0/000100.png"), 0)
    np.testing.assert_array_equal(img, png)

    assert cli.main(["data", "info", "--sequences", "04"]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("04"))
    fields = row.split()
    assert fields[1] == "271" and float(fields[3]) == pytest.approx(393.6, abs=0.5) and fields[4] == "100"
    assert "embedded-rendered" in row

    assert cli.main(["data", "verify", "--sequences", "04", "--quiet"]) == 0
    assert "04: ok" in capsys.readouterr().out
    again = cache.prepare_sequence("04", root, progress=False)
    assert again.status == "already prepared"


@pytest.mark.slow
def test_interrupted_prepare_resumes_to_the_same_checksums(prepared_04, tmp_path, monkeypatch):
    root = tmp_path / "root"
    shutil.copytree(prepared_04, root)
    want = json.loads(cache.manifest_path(root, "04").read_text())
    # Simulate an interruption: no manifest, and the last 100 frames of the left camera never written.
    cache.manifest_path(root, "04").unlink()
    for k in range(171, 271):
        (root / f"sequences/04/image_0/{k:06d}.png").unlink()
    (root / "sequences/04/.prepare.json").write_text(json.dumps(
        {"format": cache.FORMAT_VERSION, "renderer": cache._renderer_version(), "world_seed": cache.WORLD_SEED + 4}))
    calls = {"n": 0}
    real = cache._render_chunk

    def interrupted(*a):
        calls["n"] += 1
        if calls["n"] > 12:
            raise KeyboardInterrupt
        return real(*a)

    monkeypatch.setattr(cache, "_render_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt):
        cache.prepare_sequence("04", root, jobs=1, progress=False)
    assert not cache.manifest_path(root, "04").exists() and not cache.is_prepared(root, "04")
    monkeypatch.setattr(cache, "_render_chunk", real)
    res = cache.prepare_sequence("04", root, jobs=1, progress=False)
    # the interrupted run finished chunks 0-11 (frames 0-191), so 21 of the 100 missing frames are done
    assert res.status == "prepared" and res.rendered == 100 - 21 and res.reused == 2 * 271 - 79
    got = json.loads(cache.manifest_path(root, "04").read_text())
    assert got["checksum"] == want["checksum"] and got["images"] == want["images"]


@pytest.mark.slow
def test_verify_names_a_damaged_file(prepared_04, tmp_path, capsys):
    root = tmp_path / "root"
    shutil.copytree(prepared_04, root)
    png = root / "sequences/04/image_1/000007.png"
    png.write_bytes(b"not a png")
    (root / "poses/04.txt").write_text((root / "poses/04.txt").read_text().replace("e-01", "e-02", 1))
    res = cache.verify_sequence(root, "04", progress=False)
    assert not res.ok
    text = "\n".join(res.problems)
    assert "000007.png: missing or unreadable" in text and "poses/04.txt: checksum differs" in text


def test_sequence_03_is_skipped_with_a_reason(tmp_path):
    res = cache.prepare_sequence("03", tmp_path, progress=False)
    assert res.status == "skipped" and "no calibration" in res.message


def test_info_lists_unprepared_embedded_sequences(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VIOBENCH_DATA", str(tmp_path))
    assert cli.main(["data", "info"]) == 0
    out = capsys.readouterr().out
    assert "not prepared: viobench data prepare --sequences 07" in out
    assert "not renderable" in next(line for line in out.splitlines() if line.startswith("03"))


def test_cli_reports_bad_arguments(capsys):
    assert cli.main(["data", "prepare", "--sequences", "42"]) == 2
    assert "unknown sequence '42'" in capsys.readouterr().err


def test_default_root_honours_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("VIOBENCH_DATA", str(tmp_path / "x"))
    assert cache.default_root() == tmp_path / "x"
    monkeypatch.delenv("VIOBENCH_DATA")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.default_root() == tmp_path / "xdg" / "viobench" / "kitti"
