"""dataset_checksum of a KITTI root covers image contents; each file is read once, then served from the cache."""

from __future__ import annotations

import json
import os
import shutil
import struct
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from viobench.cells import dataset_checksum
from viobench.data import fingerprint as F

MINI = Path(__file__).parent / "data" / "kitti_mini"
FRAME = "sequences/06/image_0/000010.png"
HOUR_AGO_NS = time.time_ns() - 3600 * 10**9


@pytest.fixture()
def root(tmp_path, monkeypatch) -> Path:
    """A copy of kitti_mini whose files were last modified an hour ago (old enough to be cached)."""
    r = tmp_path / "kitti"
    shutil.copytree(MINI, r)
    for p in r.rglob("*"):
        if p.is_file():
            os.utime(p, ns=(HOUR_AGO_NS, HOUR_AGO_NS))
    monkeypatch.setenv("VIOBENCH_CACHE", str(tmp_path / "user-cache"))
    return r


@pytest.fixture()
def reads(monkeypatch) -> list[str]:
    """Every file a fingerprint reads, in order."""
    seen: list[str] = []
    real = F.hash_file

    def counting(path):
        seen.append(Path(path).name)
        return real(path)

    monkeypatch.setattr(F, "hash_file", counting)
    return seen


def black_png_of_size(path: Path, size: int) -> bytes:
    """A black PNG of the image at `path`'s shape, padded with a tEXt chunk to exactly `size` bytes."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    ok, enc = cv2.imencode(".png", np.zeros_like(img))
    data = enc.tobytes()
    pad = size - len(data) - 12  # a chunk: length, type, data, crc
    assert ok and pad >= 8, "the fixture frame compresses too well to pad"
    body = b"Comment\0" + b"x" * (pad - 8)
    chunk = struct.pack(">I", len(body)) + b"tEXt" + body + struct.pack(">I", zlib.crc32(b"tEXt" + body))
    iend = data.rindex(b"IEND") - 4
    out = data[:iend] + chunk + data[iend:]
    assert len(out) == size
    return out


def replace_keeping_size_and_mtime(path: Path, data: bytes) -> None:
    """Swap in `data` the way a copy tool would (a temporary file, a rename), with the old mtime restored."""
    st = path.stat()
    assert len(data) == st.st_size
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_black_frame_of_the_same_size_changes_the_checksum(root, reads):
    images = sorted(p.name for p in (root / "sequences/06/image_0").iterdir())
    first = dataset_checksum("kitti", root, "06")
    assert first.startswith("fingerprint:") and len(images) == 51
    assert sorted(reads) == sorted(["times.txt", "calib.txt", "06.txt", "06.mat", *images])  # each file once
    reads.clear()
    assert dataset_checksum("kitti", root, "06") == first and reads == []  # all from the cache

    frame = root / FRAME
    original = frame.read_bytes()
    st = frame.stat()
    replace_keeping_size_and_mtime(frame, black_png_of_size(frame, st.st_size))
    assert frame.stat().st_size == st.st_size and frame.stat().st_mtime_ns == st.st_mtime_ns
    assert not cv2.imread(str(frame), cv2.IMREAD_UNCHANGED).any()  # a valid, all-black image
    changed = dataset_checksum("kitti", root, "06")
    assert changed != first and reads == ["000010.png"]  # only the replaced file was read again

    replace_keeping_size_and_mtime(frame, original)
    assert dataset_checksum("kitti", root, "06") == first  # a function of the contents, nothing else


def test_the_checksum_covers_every_image_and_aux_file(root):
    first = dataset_checksum("kitti", root, "06")
    for rel in (FRAME, "sequences/06/times.txt", "poses/06.txt"):
        p = root / rel
        data = bytearray(p.read_bytes())
        data[-2] ^= 1  # one bit, same size
        replace_keeping_size_and_mtime(p, bytes(data))
        assert dataset_checksum("kitti", root, "06") != first, rel
        data[-2] ^= 1
        replace_keeping_size_and_mtime(p, bytes(data))
        assert dataset_checksum("kitti", root, "06") == first, rel
    extra = root / "sequences/06/image_1"
    extra.mkdir()
    shutil.copy(root / FRAME, extra / "000010.png")
    assert dataset_checksum("kitti", root, "06") != first  # a new camera folder is part of the data


def test_recent_files_are_hashed_but_not_cached(root, reads):
    frame = root / FRAME
    frame.write_bytes(frame.read_bytes())  # modified just now: its digest might be racy
    first = dataset_checksum("kitti", root, "06")
    reads.clear()
    assert dataset_checksum("kitti", root, "06") == first and reads == ["000010.png"]


def test_an_unusable_cache_never_fails_the_checksum(root, reads, tmp_path, monkeypatch):
    expected = dataset_checksum("kitti", root, "06")
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("VIOBENCH_CACHE", str(blocker / "cache"))  # mkdir fails, even as root
    monkeypatch.setattr(F, "_warned", set())
    reads.clear()
    with pytest.warns(UserWarning, match="file digest cache not usable"):
        assert dataset_checksum("kitti", root, "06") == expected
    n = len(reads)
    assert n > 0 and dataset_checksum("kitti", root, "06") == expected and len(reads) == 2 * n  # no cache


def test_a_corrupt_cache_is_replaced(root, reads, tmp_path):
    F.cache_path().parent.mkdir(parents=True)
    F.cache_path().write_bytes(b"garbage, not SQLite" * 50)
    expected = dataset_checksum("kitti", root, "06")
    reads.clear()
    assert dataset_checksum("kitti", root, "06") == expected and reads == []


def test_a_manifest_is_used_as_is(root, reads):
    (root / "sequences/06/manifest.json").write_text(json.dumps({"source": "kitti", "checksum": "sha256:abc"}))
    assert dataset_checksum("kitti", root, "06") == "sha256:abc" and reads == []


def test_cache_location(monkeypatch, tmp_path):
    monkeypatch.setenv("VIOBENCH_CACHE", str(tmp_path / "c"))
    assert F.cache_path() == tmp_path / "c" / "file_hashes.sqlite"
    monkeypatch.delenv("VIOBENCH_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert F.cache_path() == tmp_path / "xdg" / "viobench" / "file_hashes.sqlite"


def test_progress_bar_when_many_files(root, monkeypatch, capsys):
    monkeypatch.setattr(F, "PROGRESS_MIN", 10)
    F.sequence_fingerprint(root, "06", progress=True)
    assert "hashing sequence 06" in capsys.readouterr().err
    F.sequence_fingerprint(root, "06", progress=True)  # nothing left to read: no bar
    assert "hashing" not in capsys.readouterr().err
