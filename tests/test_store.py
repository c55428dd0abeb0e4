"""ResultStore: atomic adds, WAL, filters, and tolerance of corrupt or foreign records and indexes."""

from __future__ import annotations

import json
import multiprocessing as mp
import sqlite3

import pytest

from viobench.results import ResultRecord
from viobench.store import ResultStore, StoreError

from test_results import make_record


def rec(i: int, **kw) -> ResultRecord:
    h = f"{i:02x}" * 32
    r = make_record(cell_hash=h, cell_id=f"m_none_paper_06_s{i}_{h[:10]}", **kw)
    r.corruption = dict(r.corruption, seed=i)
    return r


def test_add_has_records_and_filters(tmp_path):
    with ResultStore(tmp_path) as s:
        assert len(s) == 0 and not s.has("00" * 32)
        for i in range(4):
            s.add(rec(i))
        s.add(rec(9, status={"state": "failed", "reason": "boom", "frame": 3}, metrics=None))
        assert len(s) == 5 and s.has(rec(2).cell_hash)
        assert not s.has(rec(9).cell_hash, ok_only=True) and s.has(rec(9).cell_hash)
        assert [r.corruption["seed"] for r in s.records(seed=[1, 3])] == [1, 3]
        assert [r.reason for r in s.records(status="failed")] == ["boom"]
        assert len(s.records(model="m", sequence="06", severity=None)) == 5
        assert s.records(model="other") == []
        assert s.get(rec(1).cell_hash).cell_id == rec(1).cell_id and s.get("ff" * 32) is None
        with pytest.raises(ValueError, match="unknown filter 'colour'"):
            s.records(colour="red")
        s.add(rec(1, alignment="sim3"))  # same cell: replaced, not duplicated
        assert len(s) == 5 and s.get(rec(1).cell_hash).alignment == "sim3"
        assert s.hashes(ok_only=True) == {rec(i).cell_hash for i in range(4)}
        assert s._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert not list((tmp_path / "records").glob(".*"))


def test_corrupt_and_foreign_records_are_reported_and_skipped(tmp_path):
    with ResultStore(tmp_path) as s:
        for i in range(3):
            s.add(rec(i))
    p = tmp_path / "records" / f"{rec(1).cell_id}.json"
    p.write_text(p.read_text()[:50])  # truncated
    (tmp_path / "records" / "stranger.json").write_text(json.dumps({"hello": "world"}))
    with pytest.warns(UserWarning, match="stranger.json"):
        s = ResultStore(tmp_path)
    with pytest.warns(UserWarning, match="not valid JSON"):
        got = s.records()
    assert [r.corruption["seed"] for r in got] == [0, 2]
    assert any("stranger.json: not a viobench result record" in m for m in s.problems)
    assert any(f"{rec(1).cell_id}.json: not valid JSON" in m for m in s.problems)
    s.close()


def test_crash_between_file_and_row_is_reconciled(tmp_path):
    with ResultStore(tmp_path) as s:
        s.add(rec(0))
    r = rec(1)
    (tmp_path / "records" / f"{r.cell_id}.json").write_text(r.to_json())  # the row never made it
    (tmp_path / "records" / f"{rec(0).cell_id}.json").unlink()  # a file removed by hand
    with ResultStore(tmp_path) as s:
        assert s.hashes() == {r.cell_hash}
        assert s.rebuild() == 1 and len(s) == 1


def test_corrupt_index_is_rebuilt_and_foreign_db_refused(tmp_path):
    with ResultStore(tmp_path) as s:
        s.add(rec(0))
        s.add(rec(1))
    for suffix in ("-wal", "-shm"):
        (tmp_path / f"results.sqlite{suffix}").unlink(missing_ok=True)
    (tmp_path / "results.sqlite").write_bytes(b"this is not a database" * 100)
    with pytest.warns(UserWarning, match="unreadable index"):
        s = ResultStore(tmp_path)
    assert len(s) == 2 and list(tmp_path.glob("results.sqlite.corrupt-*"))
    s.close()

    other = tmp_path / "other"
    other.mkdir()
    db = sqlite3.connect(other / "results.sqlite")
    db.execute("CREATE TABLE accounts (id INTEGER)")
    db.commit()
    db.close()
    with pytest.raises(StoreError, match="not a viobench results store"):
        ResultStore(other)


def _writer(out, start):
    with ResultStore(out) as s:
        for i in range(start, start + 10):
            s.add(rec(i))


def test_parallel_writers(tmp_path):
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_writer, args=(tmp_path, k * 10)) for k in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    with ResultStore(tmp_path) as s:
        assert len(s) == 30 and len(s.records()) == 30 and not s.problems
