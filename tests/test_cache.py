"""The embedded cache: layout, prepare, manifest, verify, resume after interruption, and the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from viobench import cli
from viobench.data import cache, embedded
from viobench.data.odometry import CENTRE_TOL, load_sequence, read_calib

MINI = Path(__file__).parent / "data" / "kitti_mini"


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


def test_shipped_calibrations_put_the_principal_point_near_the_centre(tmp_path):
    """The figures of docs/DATA.md: |2 cx - W| / W <= 0.0214 and |2 cy - H| / H <= 0.0148 over P0..P3 of 00-10."""
    rel = []
    for name in embedded.SEQUENCES:
        if not embedded.info(name).has_calib:
            continue
        f = tmp_path / f"calib_{name}.txt"
        f.write_bytes(embedded.member(f"sequences/{name}/calib.txt"))
        calib = read_calib(f)
        w, h = cache.IMAGE_SIZE[name]
        rel += [(abs(2 * cx - w) / w, abs(2 * cy - h) / h) for cx, cy in map(calib.principal_point, range(4))]
    assert len(rel) == 10 * 4
    worst_x, worst_y = np.max(rel, axis=0)
    assert worst_x == pytest.approx(0.0214, abs=1e-4) and worst_y == pytest.approx(0.0148, abs=1e-4)
    assert max(worst_x, worst_y) < CENTRE_TOL / 10  # the rule's margin
    mini = read_calib(MINI / "sequences" / "06" / "calib.txt")  # the real files: 04-10's calibration
    cx, cy = mini.principal_point(0)
    assert (2 * cx - 1226) / 1226 == pytest.approx(-0.0181, abs=1e-4)
    assert (2 * cy - 370) / 370 == pytest.approx(-0.0102, abs=1e-4)


def test_embedded_layout_with_images_of_the_rendered_size_loads(tmp_path):
    """The layout the cache writes, with images of the size it renders (placeholders), passes the size rule."""
    cache.write_layout("04", tmp_path)
    w, h = cache.IMAGE_SIZE["04"]
    ok, png = cv2.imencode(".png", np.zeros((h, w), np.uint8))
    for c in cache.RENDERED_CAMERAS:
        folder = tmp_path / "sequences" / "04" / f"image_{c}"
        folder.mkdir()
        for k in range(embedded.info("04").frames):
            (folder / f"{k:06d}.png").write_bytes(png.tobytes())
    seq = load_sequence(tmp_path, "04")
    assert seq.image_size == (1226, 370) and seq.cameras == (0, 1) and seq.image(270, 1).shape == (370, 1226)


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
    assert cli.main(["data", "info", "--sequences", "11"]) == 2  # without --root: the embedded names
    assert "unknown sequence '11'; embedded sequences are 00, 01" in capsys.readouterr().err


def _root_with_11(tmp_path: Path) -> Path:
    """kitti_mini with its sequence 06 renamed 11, plus a non-numeric sequence 'city-a' without images."""
    root = Path(shutil.copytree(MINI, tmp_path / "r"))
    (root / "sequences" / "06").rename(root / "sequences" / "11")
    (root / "poses" / "06.txt").rename(root / "poses" / "11.txt")
    (root / "imus" / "06.mat").rename(root / "imus" / "11.mat")
    shutil.copytree(root / "sequences" / "11", root / "sequences" / "city-a", ignore=shutil.ignore_patterns("image_*"))
    return root


def test_info_and_verify_take_the_roots_own_names(tmp_path, capsys):
    root = str(_root_with_11(tmp_path))
    assert cli.main(["data", "info", "--root", root, "--sequences", "11"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[3:]]
    assert [r[0] for r in rows] == ["11"] and rows[0][1] == "51" and rows[0][6] == "1226x370" and rows[0][7] == "kitti"
    assert cli.main(["data", "info", "--root", root]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()[3:] if not line.startswith(" ")]
    assert names == ["11", "city-a"]
    assert cli.main(["data", "verify", "--root", root, "--sequences", "11,city-a", "--quiet"]) == 0
    assert capsys.readouterr().out.splitlines() == ["11: ok", "city-a: ok"]
    assert cli.main(["data", "verify", "--root", root, "--quiet"]) == 0
    assert capsys.readouterr().out.splitlines() == ["11: ok", "city-a: ok"]
    for cmd in ("info", "verify"):
        assert cli.main(["data", cmd, "--root", root, "--sequences", "11,04"]) == 2
        err = capsys.readouterr().err
        assert f"{Path(root) / 'sequences'}: no sequence '04' (expected one of 11, city-a)" in err, err


def test_default_root_honours_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("VIOBENCH_DATA", str(tmp_path / "x"))
    assert cache.default_root() == tmp_path / "x"
    monkeypatch.delenv("VIOBENCH_DATA")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.default_root() == tmp_path / "xdg" / "viobench" / "kitti"


@pytest.mark.slow
def test_an_extra_world_is_other_scenery_along_the_same_poses_with_camera_0_only(prepared_04):
    root1 = cache.world_root(1, prepared_04)
    assert root1 == prepared_04 / "worlds" / "1" and cache.world_root(0, prepared_04) == prepared_04
    res = cache.prepare_sequence("04", root1, jobs=2, progress=False, world=1)
    assert res.status in ("prepared", "already prepared")
    m = json.loads(cache.manifest_path(root1, "04").read_text())
    assert m["world_seed"] == cache.WORLD_SEED + 4 + cache.WORLD_STRIDE and m["world"] == 1 and m["cameras"] == [0]
    assert cache.is_prepared(root1, "04", 1) and not cache.is_prepared(root1, "04", 0)
    assert cache.is_prepared(prepared_04, "04", 0) and not cache.is_prepared(prepared_04, "04", 1)
    s0, s1 = load_sequence(prepared_04, "04"), load_sequence(root1, "04")
    assert s1.cameras == (0,) and s1.source.kind == "embedded-rendered"
    np.testing.assert_array_equal(s1.poses, s0.poses)
    np.testing.assert_array_equal(s1.timestamps, s0.timestamps)
    np.testing.assert_array_equal(s1.imu.acc, s0.imu.acc)
    np.testing.assert_array_equal(s1.imu.gyro, s0.imu.gyro)
    a, b = s0.image(100, 0).astype(int), s1.image(100, 0).astype(int)
    assert a.shape == b.shape and np.abs(a - b).mean() > 10  # another street, not the same pixels
    assert cache.prepare_sequence("04", root1, progress=False, world=1).status == "already prepared"


def test_bad_worlds_are_refused(tmp_path):
    with pytest.raises(ValueError, match="world must be >= 0"):
        cache.prepare_sequence("04", tmp_path, progress=False, world=-1)
    from viobench.data import open_sequence

    with pytest.raises(ValueError, match="only for the embedded dataset"):
        open_sequence("06", root=MINI, world=1)
