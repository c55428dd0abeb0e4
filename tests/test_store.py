"""ResultStore: atomic adds, WAL, filters, tolerance of corrupt or foreign records and indexes, and access
errors (read-only, locked) said as what they are, never mistaken for a corrupt index."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import sqlite3
import stat
import tempfile
import warnings
from pathlib import Path

import pytest

from viobench.results import ResultRecord
from viobench.store import ResultStore, StoreError, StoreLockedError, StoreReadOnlyError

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


def _quiet_store(out, **kw) -> ResultStore:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return ResultStore(out, **kw)


def test_unreadable_records_count_as_missing_and_are_rerun(tmp_path):
    with ResultStore(tmp_path) as s:
        for i in range(4):
            s.add(rec(i))
        s.add(rec(5, status={"state": "failed", "reason": "boom", "frame": 3}, metrics=None))
    files = {i: tmp_path / "records" / f"{rec(i).cell_id}.json" for i in (0, 1, 2, 3, 5)}
    truncated = files[1].read_text()[:80]
    files[1].write_text(truncated)                                   # does not parse
    newer = json.loads(files[2].read_text())
    newer["schema_version"] = 99
    files[2].write_text(json.dumps(newer))                           # parses, does not validate
    files[3].write_text(files[0].read_text())                        # valid, but another cell's record
    good = {rec(0).cell_hash, rec(5).cell_hash}
    s = _quiet_store(tmp_path)
    with pytest.warns(UserWarning, match="counted as missing"):
        assert s.hashes() == good                                    # what the runner skips
    assert s.hashes(ok_only=True) == {rec(0).cell_hash}              # --retry-failed: the failed one too
    assert not s.has(rec(1).cell_hash) and not s.has(rec(2).cell_hash) and s.has(rec(0).cell_hash)
    assert {r["cell_hash"] for r in s.rows()} == good                # the rows of unreadable files are gone
    text = "\n".join(s.problems)
    assert f"{files[1]}: not valid JSON" in text and f"{files[2]}: schema_version 99 is newer" in text
    assert f"{files[3]}: its cell_hash" in text and "differs from the index" in text
    s.close()

    s = _quiet_store(tmp_path)  # reopened: the files are still there, so still named, still missing
    assert not s.has(rec(1).cell_hash) and rec(1).cell_hash not in s.hashes()
    assert any(str(files[1]) in m for m in s.problems) and any(str(files[2]) in m for m in s.problems)
    with pytest.warns(UserWarning, match="kept as"):
        s.add(rec(1))                                                # the rerun of cell 1
    aside = list((tmp_path / "records").glob(f"{files[1].name}.corrupt-*"))
    assert len(aside) == 1 and aside[0].read_text() == truncated     # the bad file is kept, not lost
    assert rec(1).cell_hash in s.hashes() and s.get(rec(1).cell_hash).cell_id == rec(1).cell_id
    s.close()
    with pytest.warns(UserWarning, match="schema_version 99") as seen:
        s = ResultStore(tmp_path)  # the aside file is not a record file: never indexed, never named
    assert rec(1).cell_hash in s.hashes() and not any(".corrupt-" in str(w.message) for w in seen)
    s.close()


def _snapshot(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}


@pytest.mark.parametrize("message, error, text", [
    ("attempt to write a readonly database", StoreReadOnlyError, "results.sqlite is read-only"),
    ("database is locked", StoreLockedError, "locked by another process"),
    ("disk I/O error", StoreError, "I/O error"),
])
def test_access_errors_on_open_leave_the_index_alone(tmp_path, monkeypatch, message, error, text):
    with ResultStore(tmp_path) as s:
        s.add(rec(0))
    before = _snapshot(tmp_path)

    def failing(self):
        raise sqlite3.OperationalError(message)

    monkeypatch.setattr(ResultStore, "_open_db", failing)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "unreadable index" warning either
        with pytest.raises(error, match=text) as e:
            ResultStore(tmp_path)
    assert str(tmp_path / "results.sqlite") in str(e.value)
    assert isinstance(e.value, PermissionError) == (error is StoreReadOnlyError)
    assert _snapshot(tmp_path) == before and not list(tmp_path.glob("*.corrupt-*"))


def test_write_to_a_query_only_index_is_read_only_error(tmp_path, monkeypatch):
    with ResultStore(tmp_path) as s:
        s.add(rec(0))
    real = ResultStore._open_db

    def query_only(self):
        db = real(self)
        db.execute("PRAGMA query_only = ON")
        return db

    monkeypatch.setattr(ResultStore, "_open_db", query_only)
    with ResultStore(tmp_path) as s:  # reading works
        assert s.hashes() == {rec(0).cell_hash}
        with pytest.raises(StoreReadOnlyError, match="results.sqlite is read-only"):
            s.add(rec(1))
    assert not list(tmp_path.glob("*.corrupt-*"))


def test_a_real_lock_held_by_another_connection(tmp_path):
    with ResultStore(tmp_path) as s:
        s.add(rec(0))
    other = sqlite3.connect(tmp_path / "results.sqlite", isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")
    try:
        with ResultStore(tmp_path, timeout=0.2) as s:
            with pytest.raises(StoreLockedError, match="database is locked by another process"):
                s.add(rec(1))
    finally:
        other.execute("ROLLBACK")
        other.close()
    assert not list(tmp_path.glob("*.corrupt-*"))
    with ResultStore(tmp_path) as s:  # the JSON written before the lock stopped the row: reconciled
        assert s.hashes() == {rec(0).cell_hash, rec(1).cell_hash}


def _open_unprivileged(out: str, q) -> None:
    """In a child: drop root to `nobody` (a non-root user is already unprivileged), then open the store."""
    if os.geteuid() == 0:
        import pwd

        nobody = pwd.getpwnam("nobody")
        os.setgroups([])
        os.setgid(nobody.pw_gid)
        os.setuid(nobody.pw_uid)
    try:
        ResultStore(out).close()
        q.put(("opened", ""))
    except BaseException as e:
        q.put((type(e).__name__, str(e)))


def test_a_really_read_only_store(tmp_path):
    """chmod does not stop root: as root the check runs in a child turned into the user `nobody`."""
    if os.geteuid() == 0:
        pwd = pytest.importorskip("pwd")
        try:
            pwd.getpwnam("nobody")
        except KeyError:
            pytest.skip("no user 'nobody' to drop root privileges to")
    base = Path(tempfile.mkdtemp(prefix="viobench-ro-"))  # tmp_path's parents are private to root
    out = base / "results"
    try:
        with ResultStore(out) as s:
            s.add(rec(0))
        before = _snapshot(out)
        for p in [out, *out.rglob("*")]:
            p.chmod(0o555 if p.is_dir() else 0o444)
        base.chmod(0o755)
        ctx = mp.get_context("fork")
        q = ctx.Queue()
        child = ctx.Process(target=_open_unprivileged, args=(str(out), q))
        child.start()
        kind, msg = q.get(timeout=30)
        child.join(30)
        assert kind == "StoreReadOnlyError", msg
        assert "results.sqlite is read-only" in msg and str(out / "results.sqlite") in msg
        assert _snapshot(out) == before and not list(out.glob("*.corrupt-*"))
    finally:
        for p in [base, out, *out.rglob("*")]:
            p.chmod(p.stat().st_mode | stat.S_IWUSR | stat.S_IXUSR)
        shutil.rmtree(base)


def test_a_stored_cell_that_ran_other_weights_is_run_again(tmp_path):
    """Weights are not part of a cell's identity, so the grid compares each stored learned-model record's
    weights_sha256 with the weights the model would load now (here the package's shipped `proposed`)."""
    from viobench.baselines.learned import find_weights, read_sidecar
    from viobench.cells import Cell
    from viobench.grid import stale_weights
    from viobench.leaderboard.demo import synthetic_record
    from viobench.store import ResultStore

    shipped = read_sidecar(find_weights("proposed"))["sha256"]
    cells, recs = [], []
    for seq, model, ran in (("04", "proposed", "0" * 64), ("07", "proposed", shipped), ("10", "stereo-vo", "0" * 64),
                            ("04", "proposed-vision-only", "0" * 64)):
        rec = synthetic_record(model, "none", seq)
        rec.diagnostics = {"weights_sha256": ran}
        recs.append(rec)
        cells.append(Cell(model=model, sequence=seq, dataset="embedded", checksum="synthetic"))
    failed = synthetic_record("proposed", "all", "04", fail="diverged")
    cells.append(Cell(model="proposed", sequence="04", corruption="all", dataset="embedded", checksum="synthetic"))
    with ResultStore(tmp_path / "res") as store:
        for r in recs + [failed]:
            store.add(r)
        assert all(store.has(c.hash) for c in cells)
        # stale: only proposed on 04 (other weights); 07 ran the shipped ones, stereo-vo has no weights,
        # the untrained vision-only variant has none to compare with, a failed record names none
        assert [(c.model, c.sequence) for c in stale_weights(cells, store)] == [("proposed", "04")]
