"""The published records as one archive: reproducible, unpacked once into the cache, and read like the folder."""

from __future__ import annotations

import io
import tarfile

import pytest

from viobench.leaderboard import entries_archive as ea
from viobench.leaderboard.records import load_sources
from viobench.leaderboard.demo import synthetic_records


def _entries(folder, n=3):
    folder.mkdir(parents=True)
    recs = synthetic_records(("ukf-vio",), ("none", "blur"), ("04", "07"))[:n]
    for r in recs:
        (folder / f"{r.cell_hash}.json").write_text(r.to_json(), encoding="utf-8")
    return recs


def test_archive_is_reproducible_and_round_trips(tmp_path):
    _entries(tmp_path / "entries")
    a, b = tmp_path / "a.tar.gz", tmp_path / "b.tar.gz"
    assert ea.write_archive(tmp_path / "entries", a) == 3
    ea.write_archive(tmp_path / "entries", b)
    assert a.read_bytes() == b.read_bytes()  # no time stamps, owners or order in it
    out = ea.unpack(a, cache=tmp_path / "cache")
    assert out.parent == tmp_path / "cache" / "leaderboard"
    assert {p.name: p.read_bytes() for p in out.iterdir()} == \
        {p.name: p.read_bytes() for p in (tmp_path / "entries").iterdir()}
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary folder left
    assert ea.unpack(a, cache=tmp_path / "cache") == out  # the second call reuses it


def test_entries_dir_prefers_the_folder_then_unpacks_the_archive(tmp_path, monkeypatch):
    monkeypatch.setenv("VIOBENCH_CACHE", str(tmp_path / "cache"))
    here = tmp_path / "pkg"
    recs = _entries(here / "entries")
    assert ea.entries_dir(here) == here / "entries"
    ea.write_archive(here / "entries", here / ea.ARCHIVE)
    for p in (here / "entries").iterdir():  # an installed wheel: the archive only
        p.unlink()
    d = ea.entries_dir(here)
    assert d.parent == tmp_path / "cache" / "leaderboard" and ea.is_published(d, here)
    assert ea.is_published(here / "entries", here) and not ea.is_published(tmp_path, here)
    loaded = load_sources([d])
    assert sorted(r.cell_hash for r in loaded.records) == sorted(r.cell_hash for r in recs)


def test_missing_and_unsafe_archives_are_named(tmp_path, monkeypatch):
    monkeypatch.setenv("VIOBENCH_CACHE", str(tmp_path / "cache"))
    with pytest.raises(ea.EntriesError, match="no published records"):
        ea.entries_dir(tmp_path)
    with pytest.raises(ea.EntriesError, match="no record files"):
        ea.write_archive(tmp_path, tmp_path / "x.tar.gz")
    bad = tmp_path / ea.ARCHIVE
    with tarfile.open(bad, "w:gz") as tf:
        info = tarfile.TarInfo("../escape.json")
        info.size = 2
        tf.addfile(info, io.BytesIO(b"{}"))
    with pytest.raises(ea.EntriesError, match=r"^\S+: unexpected member '\.\./escape\.json'"):
        ea.entries_dir(tmp_path)
    assert not (tmp_path / "cache" / "escape.json").exists()
    assert not [p for p in (tmp_path / "cache" / "leaderboard").iterdir()]  # the partial unpack is removed
    bad.write_bytes(b"not gzip")
    with pytest.raises(ea.EntriesError, match="cannot be unpacked"):
        ea.entries_dir(tmp_path)
