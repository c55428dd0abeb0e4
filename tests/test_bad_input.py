"""Every reader on broken copies of the fixtures: the DataError names the file, the line and what was expected."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.io import loadmat, savemat

from viobench.data.errors import DataError
from viobench.data.imu_mat import read_imu_mat
from viobench.data.odometry import load_sequence, read_calib, read_poses, read_times
from viobench.data.oxts import load_raw_imu, read_stamps
from viobench.data.raw_calib import read_raw_calibration, read_rigid
from viobench.data.text import read_key_values, read_table

DATA = Path(__file__).parent / "data"
MINI = DATA / "kitti_mini"
K04 = DATA / "kitti_04"
RAW = DATA / "raw"


def mini(tmp_path: Path, images: bool = True) -> Path:
    return Path(shutil.copytree(MINI, tmp_path / "m", ignore=None if images else shutil.ignore_patterns("image_0")))


def edit_line(path: Path, line: int, text: str | None) -> None:
    """Replace (or with None, delete) 1-based line `line` of a text file."""
    lines = path.read_text().splitlines()
    if text is None:
        del lines[line - 1]
    else:
        lines[line - 1] = text
    path.write_text("\n".join(lines) + "\n")


def raises(fn, *args, path: Path | str, line: int | None = None, has: tuple[str, ...] = ()) -> DataError:
    with pytest.raises(DataError) as ei:
        fn(*args)
    msg = str(ei.value)
    assert str(path) in msg, msg
    if line is not None:
        assert f"line {line}:" in msg and ei.value.line == line, msg
    for h in has:
        assert h in msg, msg
    return ei.value


# ---------------------------------------------------------------- text tables


def test_table_errors(tmp_path):
    f = tmp_path / "t.txt"
    raises(read_table, f, 3, path=f, has=("file not found",))
    f.write_text("")
    raises(read_table, f, 3, path=f, has=("file is empty",))
    f.write_text("\n  \n")
    raises(read_table, f, 3, path=f, has=("file is empty",))
    f.write_text("1 2 3\n4 5\n")
    raises(read_table, f, 3, path=f, line=2, has=("expected 3 numbers, got 2",))
    f.write_text("1 2 3\n\n4 5 x7\n")
    raises(read_table, f, 3, path=f, line=3, has=("cannot parse 'x7'", "column 3"))
    f.write_text("1 2 3\n4 nan 6\n")
    raises(read_table, f, 3, path=f, line=2, has=("non-finite", "'nan'"))
    f.write_text("1 2 3\n4 5 -inf\n")
    raises(read_table, f, 3, path=f, line=2, has=("non-finite",))
    f.write_bytes(b"\xff\xfe1 2 3\n")
    raises(read_table, f, 3, path=f, has=("not a text file",))
    raises(read_table, tmp_path, 3, path=tmp_path, has=("not a regular file",))


def test_key_value_errors(tmp_path):
    f = tmp_path / "kv.txt"
    f.write_text("P0: 1 2\nno colon here\n")
    raises(read_key_values, f, path=f, line=2, has=("expected 'key: values'",))
    f.write_text("P0: 1 2\nP0: 3 4\n")
    raises(read_key_values, f, path=f, line=2, has=("repeated", "first on line 1"))


# ---------------------------------------------------------------- times, calib, poses


def test_times_errors(tmp_path):
    root = mini(tmp_path, images=False)
    f = root / "sequences" / "06" / "times.txt"
    lines = f.read_text().splitlines()
    edit_line(f, 10, "1.0e-02")  # goes backwards
    raises(read_times, f, path=f, line=10, has=("not after the previous one", "strictly increasing"))
    edit_line(f, 10, lines[8])
    raises(read_times, f, path=f, line=10, has=("not after",))  # equal is not increasing either
    edit_line(f, 10, "0.93 1")
    raises(read_times, f, path=f, line=10, has=("expected 1 number (a timestamp), got 2",))
    edit_line(f, 10, "inf")
    raises(read_times, f, path=f, line=10, has=("non-finite",))
    f.unlink()
    raises(load_sequence, root, "06", path=f, has=("file not found",))


def test_calib_errors(tmp_path):
    root = mini(tmp_path, images=False)
    f = root / "sequences" / "06" / "calib.txt"
    original = f.read_text()
    edit_line(f, 3, None)  # drop P2
    raises(read_calib, f, path=f, has=("missing key 'P2'",))
    f.write_text(original)
    edit_line(f, 1, "P0: " + " ".join(["1"] * 11))
    raises(read_calib, f, path=f, line=1, has=("expected 12 numbers for P0, got 11",))
    f.write_text(original)
    edit_line(f, 5, "Tr: " + " ".join(["0"] * 11 + ["nan"]))
    raises(load_sequence, root, "06", path=f, line=5, has=("non-finite",))


def test_pose_errors(tmp_path):
    root = mini(tmp_path, images=False)
    f = root / "poses" / "06.txt"
    rows = f.read_text().splitlines()
    edit_line(f, 7, " ".join(rows[6].split()[:11]))
    raises(read_poses, f, path=f, line=7, has=("expected 12 numbers (a 3x4 pose), got 11",))
    edit_line(f, 7, rows[6])
    bad = rows[2].split()
    bad[0] = "1.5"  # R[0, 0]: no longer orthonormal
    edit_line(f, 3, " ".join(bad))
    raises(read_poses, f, path=f, line=3, has=("not orthonormal",))
    mirrored = "-1 0 0 0 0 1 0 0 0 0 1 0"  # orthonormal but det -1
    edit_line(f, 3, mirrored)
    raises(read_poses, f, path=f, line=3, has=("det = -1",))
    edit_line(f, 3, rows[2])
    edit_line(f, 51, None)
    raises(load_sequence, root, "06", path=f, has=("50 poses for 51 timestamps",))


# ---------------------------------------------------------------- images


def test_missing_and_extra_frames(tmp_path):
    root = mini(tmp_path)
    folder = root / "sequences" / "06" / "image_0"
    (folder / "000017.png").unlink()
    raises(load_sequence, root, "06", path=folder, has=("frame 000017.png is missing", "50 frames for 51 timestamps"))
    shutil.copy(MINI / "sequences" / "06" / "image_0" / "000017.png", folder / "000017.png")
    shutil.copy(folder / "000000.png", folder / "000051.png")
    raises(load_sequence, root, "06", path=folder, has=("extra frame 000051.png", "52 frames for 51 timestamps"))
    (folder / "000051.png").unlink()
    (folder / "frame7.png").write_bytes(b"")
    raises(load_sequence, root, "06", path=folder, has=("unexpected image name 'frame7.png'",))


def test_image_count_vs_timestamps(tmp_path):
    root = mini(tmp_path)
    (root / "poses" / "06.txt").unlink()
    f = root / "sequences" / "06" / "times.txt"
    f.write_text(f.read_text() + "5.3\n")
    raises(load_sequence, root, "06", path=root / "sequences" / "06" / "image_0",
           has=("frame 000051.png is missing", "51 frames for 52 timestamps"))


def test_unreadable_image(tmp_path):
    root = mini(tmp_path)
    folder = root / "sequences" / "06" / "image_0"
    (folder / "000003.png").write_bytes(b"not a png")
    seq = load_sequence(root, "06")  # lazy: only frame 0's PNG header is read up front
    raises(seq.image, 3, path=folder / "000003.png", has=("cannot read or decode image",))
    (folder / "000000.png").write_bytes(b"")
    raises(load_sequence, root, "06", path=folder / "000000.png", has=("cannot read or decode",))


def resize_frames(folder: Path, size: tuple[int, int], frames: range | None = None, colour: bool = False) -> None:
    """Rewrite the PNGs of an image folder (all, or `frames`) resized to (width, height)."""
    for k in frames if frames is not None else range(51):
        png = folder / f"{k:06d}.png"
        img = cv2.resize(cv2.imread(str(MINI / "sequences" / "06" / "image_0" / png.name), cv2.IMREAD_GRAYSCALE), size)
        cv2.imwrite(str(png), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if colour else img)


SIZE_RULE = "so that |2 cx - W| <= 0.25 W and |2 cy - H| <= 0.25 H"


def test_image_size_contradicting_the_calibration(tmp_path, capsys):
    """300x100 images under the 1226x370 calibration of 06: refused at load time, naming frame 0 and the size."""
    root = mini(tmp_path)
    folder = root / "sequences" / "06" / "image_0"
    resize_frames(folder, (300, 100))
    err = raises(load_sequence, root, "06", path=folder / "000000.png",
                 has=("image is 300x100", f"P0 of {root / 'sequences' / '06' / 'calib.txt'} (line 1)",
                      "principal point (601.9, 183.1)", "expected an image of about 1204x366",
                      "width 964..1605, height 293..488", SIZE_RULE))
    assert err.expected.startswith("an image of about 1204x366")
    # the same pixels in a non-PNG file named .png are decoded instead of header-read, and refused alike
    ok, jpg = cv2.imencode(".jpg", cv2.imread(str(folder / "000000.png"), cv2.IMREAD_GRAYSCALE))
    (folder / "000000.png").write_bytes(jpg.tobytes())
    raises(load_sequence, root, "06", path=folder / "000000.png", has=("image is 300x100", "about 1204x366"))
    # the command line refuses it too
    from viobench import cli

    capsys.readouterr()
    assert cli.main(["data", "info", "--root", str(root)]) == 2
    assert f"{folder / '000000.png'}: image is 300x100" in capsys.readouterr().err
    assert cli.main(["data", "verify", "--root", str(root), "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "06: FAILED" in out and "image is 300x100" in out and "about 1204x366" in out


def test_image_size_limits_of_the_rule(tmp_path):
    """Half resolution is refused; a 1241x376 image (KITTI 00-02) under the 04-10 calibration passes the rule."""
    root = mini(tmp_path)
    folder = root / "sequences" / "06" / "image_0"
    resize_frames(folder, (613, 185))
    raises(load_sequence, root, "06", path=folder / "000000.png", has=("image is 613x185", "about 1204x366"))
    resize_frames(folder, (1241, 376))
    assert load_sequence(root, "06").image_size == (1241, 376)


def test_image_size_changing_within_a_sequence(tmp_path, capsys):
    root = mini(tmp_path)
    folder = root / "sequences" / "06" / "image_0"
    resize_frames(folder, (300, 100), frames=range(7, 8))
    seq = load_sequence(root, "06")  # frame 0 is right; frame 7 is checked when it is read
    assert seq.image(6).shape == (370, 1226)
    raises(seq.image, 7, path=folder / "000007.png",
           has=("image is 300x100, unlike 000000.png", "expected 1226x370, one size for every image"))
    from viobench import cli

    assert cli.main(["data", "verify", "--root", str(root), "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "06: FAILED" in out and str(folder / "000007.png") in out and "expected 1226x370" in out


def test_cameras_disagree_on_image_size(tmp_path):
    root = mini(tmp_path)
    sd = root / "sequences" / "06"
    right = sd / "image_1"
    shutil.copytree(sd / "image_0", right)
    resize_frames(right, (300, 100))
    raises(load_sequence, root, "06", path=right / "000000.png",
           has=("image is 300x100", f"P1 of {sd / 'calib.txt'} (line 2)", "about 1204x366"))
    resize_frames(right, (1241, 376))  # plausible for the calibration, but not the left camera's size
    raises(load_sequence, root, "06", path=right / "000000.png",
           has=("image_1 is 1241x376 but image_0 is 1226x370", str(sd / "image_0" / "000000.png"),
                "expected 1226x370, one size for every camera"))
    shutil.rmtree(right)
    colour = sd / "image_2"
    colour.mkdir()
    resize_frames(colour, (300, 100), colour=True)
    raises(load_sequence, root, "06", path=colour / "000000.png",
           has=("image is 300x100", f"P2 of {sd / 'calib.txt'} (line 3)"))


def test_npy_cache_errors(tmp_path):
    root = mini(tmp_path, images=False)
    npy = root / "sequences" / "06" / "image_0.npy"
    np.save(npy, np.zeros((50, 4, 5), np.uint8))
    raises(load_sequence, root, "06", path=npy, has=("50 frames for 51 timestamps",))
    np.save(npy, np.zeros((51, 4, 5), np.float32))
    raises(load_sequence, root, "06", path=npy, has=("float32", "uint8 (N, H, W)"))
    npy.write_bytes(b"garbage")
    raises(load_sequence, root, "06", path=npy, has=("cannot read decoded image cache",))
    np.save(npy, np.zeros((51, 100, 300), np.uint8))  # a cache alone is checked against the calibration too
    raises(load_sequence, root, "06", path=npy, has=("image is 300x100", "P0 of", "about 1204x366"))


# ---------------------------------------------------------------- IMU .mat


def test_imu_mat_errors(tmp_path):
    root = mini(tmp_path, images=False)
    mat = root / "imus" / "06.mat"
    data = loadmat(str(mat))["imu_data_interp"]
    times = read_times(root / "sequences" / "06" / "times.txt")
    savemat(mat, {"imu_data_interp": data[:500]})
    raises(load_sequence, root, "06", path=mat, has=("500 rows", "51 frames", "501 rows"))
    savemat(mat, {"imu_data_interp": data[:, :5]})
    raises(read_imu_mat, mat, times, path=mat, has=("shape (501, 5)", "6 columns"))
    savemat(mat, {"imu": data})
    raises(read_imu_mat, mat, times, path=mat, has=("variable 'imu_data_interp' not found",))
    bad = data.copy()
    bad[42, 4] = np.nan
    savemat(mat, {"imu_data_interp": bad})
    raises(read_imu_mat, mat, times, path=mat, has=("non-finite", "row 42"))
    mat.write_bytes(b"garbage that is not a mat file at all" * 10)
    raises(read_imu_mat, mat, times, path=mat, has=("cannot read MATLAB file",))
    raises(read_imu_mat, tmp_path / "none.mat", times, path=tmp_path / "none.mat", has=("file not found",))


# ---------------------------------------------------------------- OXTS


def raw_copy(tmp_path: Path, variant: str) -> tuple[Path, Path]:
    raw = Path(shutil.copytree(RAW, tmp_path / "raw"))
    other = "extract" if variant == "sync" else "sync"
    shutil.rmtree(raw / "2011_09_30" / f"2011_09_30_drive_0016_{other}")
    return raw, raw / "2011_09_30" / f"2011_09_30_drive_0016_{variant}"


TIMES04 = read_times(K04 / "sequences" / "04" / "times.txt")


def test_oxts_field_count_and_values(tmp_path):
    raw, drive = raw_copy(tmp_path, "sync")
    f = drive / "oxts" / "data" / "0000000012.txt"
    fields = f.read_text().split()
    f.write_text(" ".join(fields[:29]) + "\n")
    raises(load_raw_imu, raw, "04", TIMES04, path=f, line=1, has=("expected 30 OXTS fields, got 29",))
    fields[18] = "nan"
    f.write_text(" ".join(fields) + "\n")
    raises(load_raw_imu, raw, "04", TIMES04, path=f, line=1, has=("non-finite", "column 19"))
    fields[18] = "0.5"
    f.write_text(" ".join(fields) + "\n" + " ".join(fields) + "\n")
    raises(load_raw_imu, raw, "04", TIMES04, path=f, has=("exactly one row",))


def test_oxts_timestamp_errors(tmp_path):
    raw, drive = raw_copy(tmp_path, "extract")
    ts = drive / "oxts" / "timestamps.txt"
    lines = ts.read_text().splitlines()
    edit_line(ts, 21, lines[19])  # a repeat of line 20
    raises(load_raw_imu, raw, "04", TIMES04[:30], path=ts, line=21, has=("not after the previous one",))
    edit_line(ts, 21, "2011-09-30 12:55:28,5")
    raises(read_stamps, ts, path=ts, line=21, has=("cannot parse timestamp",))


def test_oxts_missing_files(tmp_path):
    raw, drive = raw_copy(tmp_path, "extract")
    (drive / "oxts" / "data" / "0000000100.txt").unlink()
    raises(load_raw_imu, raw, "04", TIMES04[:30], path=drive / "oxts" / "data",
           has=("missing 0000000100.txt", "300 OXTS files for 301 timestamps"))
    (drive / "oxts" / "data" / "0000000100.txt").write_text("x")
    (drive / "image_00" / "timestamps.txt").unlink()
    raises(load_raw_imu, raw, "04", TIMES04[:30], path=drive / "oxts",
           has=("needs the raw camera timestamps", "image_00/timestamps.txt"))
    (drive / "oxts" / "timestamps.txt").unlink()
    raises(load_raw_imu, raw, "04", TIMES04[:30], path=drive / "oxts", has=())


def test_oxts_sync_missing_timestamps_file(tmp_path):
    raw, drive = raw_copy(tmp_path, "sync")
    (drive / "oxts" / "timestamps.txt").unlink()
    raises(load_raw_imu, raw, "04", TIMES04, path=drive / "oxts" / "timestamps.txt", has=("file not found",))


def test_oxts_camera_stamps_too_short(tmp_path):
    raw, drive = raw_copy(tmp_path, "sync")
    cam = drive / "image_00" / "timestamps.txt"
    cam.write_text("".join(cam.read_text().splitlines(keepends=True)[:3]))
    from viobench.data.drives import RawDrive

    raises(load_raw_imu, raw, "04", TIMES04[:5], RawDrive("2011_09_30", "0016", 10, 14), path=cam,
           has=("no raw frame 10",))


# ---------------------------------------------------------------- raw calib, manifest


def test_raw_calib_errors(tmp_path):
    day = Path(shutil.copytree(RAW / "2011_09_30", tmp_path / "day", ignore=shutil.ignore_patterns("*drive*")))
    f = day / "calib_imu_to_velo.txt"
    original = f.read_text()
    edit_line(f, 3, None)  # drop T
    raises(read_raw_calibration, day, path=f, has=("missing key 'T'",))
    f.write_text(original)
    edit_line(f, 2, "R: 2 0 0 0 1 0 0 0 1")
    raises(read_rigid, f, path=f, line=2, has=("not a rotation",))
    f.write_text(original)
    c2c = day / "calib_cam_to_cam.txt"
    edit_line(c2c, 9, "R_rect_00: 1 0 0 0 1 0 0 0")
    raises(read_raw_calibration, day, path=c2c, line=9, has=("expected 9 numbers for R_rect_00, got 8",))


def test_manifest_errors(tmp_path):
    root = mini(tmp_path, images=False)
    m = root / "sequences" / "06" / "manifest.json"
    m.write_text('{"source": "embedded-rendered",\n "checksum": }\n')
    raises(load_sequence, root, "06", path=m, line=2, has=("malformed JSON",))
    m.write_text(json.dumps({"source": "somewhere"}))
    raises(load_sequence, root, "06", path=m, has=("unknown source 'somewhere'",))
    m.write_text("[1, 2]")
    raises(load_sequence, root, "06", path=m, has=("a JSON object",))


def test_missing_sequence_and_root(tmp_path):
    raises(load_sequence, MINI, "07", path=MINI / "sequences" / "07", has=("sequence folder not found", "['06']"))
    from viobench.data.odometry import list_sequences

    raises(list_sequences, tmp_path, path=tmp_path / "sequences", has=("folder not found",))
