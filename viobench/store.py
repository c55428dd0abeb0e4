"""The results store of an output folder: one JSON file per record, indexed by SQLite.

    <out>/records/<cell_id>.json     the records (the source of truth; see viobench.results)
    <out>/results.sqlite             the index: one row per cell hash (WAL journal)
    <out>/trajectories/              the trajectory files the records name (written by the runner)

`add(record)` writes the JSON to a temporary name, renames it, and only then inserts the index row, in one
transaction: a crash leaves either no trace of the cell, or its JSON without its row (picked up the next
time the store opens), never a row without its file. SQLite runs in WAL mode with a busy timeout, so
several processes may add records at once; the runner keeps a single writer (the driver) anyway.

A corrupt JSON file (truncated, not JSON, not a viobench record, a newer schema) is reported in
`store.problems` and skipped; it never hides the other records. A corrupt `results.sqlite` is moved aside
to `results.sqlite.corrupt-<time>` and the index is rebuilt from the JSON files. A SQLite file that is a
different program's database is refused with a clear error.
"""

from __future__ import annotations

import os
import sqlite3
import time
import warnings
from pathlib import Path
from typing import Any, Iterable

from viobench import atomic
from viobench.results import RecordError, ResultRecord, read_record

DB_NAME = "results.sqlite"
RECORDS_DIR = "records"
STORE_SCHEMA = 1
FILTERS = ("cell_hash", "cell_id", "model", "corruption", "severity", "sequence", "seed", "dataset", "status")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS records (
    cell_hash TEXT PRIMARY KEY,
    cell_id TEXT NOT NULL,
    path TEXT NOT NULL,
    model TEXT NOT NULL,
    corruption TEXT NOT NULL,
    severity TEXT,
    sequence TEXT NOT NULL,
    seed INTEGER,
    dataset TEXT,
    status TEXT NOT NULL,
    created TEXT NOT NULL,
    mtime_ns INTEGER
);
CREATE INDEX IF NOT EXISTS records_grid ON records (model, corruption, sequence, seed);
"""


class StoreError(ValueError):
    """The output folder's store cannot be used (e.g. results.sqlite belongs to another program)."""


def _sev(v: Any) -> str | None:
    return None if v is None else str(v)


class ResultStore:
    """Records of one output folder (see the module docstring)."""

    def __init__(self, out: str | Path, *, reconcile: bool = True):
        self.out = Path(out)
        self.records_dir = self.out / RECORDS_DIR
        self.db_path = self.out / DB_NAME
        self.records_dir.mkdir(parents=True, exist_ok=True)
        self.problems: list[str] = []  # corrupt or foreign records met, one message each
        self._db = self._connect()
        if reconcile:
            self.reconcile()

    # ------------------------------------------------------------ connection
    def _open_db(self) -> sqlite3.Connection:
        db = sqlite3.connect(self.db_path, timeout=30.0, isolation_level=None)
        db.execute("PRAGMA busy_timeout = 30000")
        db.execute("PRAGMA journal_mode = WAL")
        db.execute("PRAGMA synchronous = NORMAL")
        return db

    def _check_schema(self, db: sqlite3.Connection) -> None:
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if tables and "meta" not in tables:
            raise StoreError(f"{self.db_path}: not a viobench results store (it has tables "
                             f"{sorted(tables)}); use another --out folder")
        db.executescript(_SCHEMA)
        row = db.execute("SELECT value FROM meta WHERE key = 'store_schema'").fetchone()
        if row is None:
            db.execute("INSERT OR IGNORE INTO meta VALUES ('store_schema', ?)", (str(STORE_SCHEMA),))
        elif row[0] != str(STORE_SCHEMA):
            raise StoreError(f"{self.db_path}: store schema {row[0]} is not {STORE_SCHEMA}; "
                             "move it aside and rebuild with ResultStore(out).rebuild()")

    def _connect(self) -> sqlite3.Connection:
        try:
            db = self._open_db()
            self._check_schema(db)
            db.execute("SELECT count(*) FROM records").fetchone()
            return db
        except sqlite3.DatabaseError as e:
            try:
                db.close()
            except Exception:
                pass
            aside = self.db_path.with_name(f"{DB_NAME}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}")
            for suffix in ("", "-wal", "-shm"):
                p = Path(str(self.db_path) + suffix)
                if p.exists():
                    os.replace(p, Path(str(aside) + suffix))
            warnings.warn(f"{self.db_path}: unreadable index ({e}); moved it to {aside.name} and "
                          "rebuilt it from the record files", stacklevel=3)
            db = self._open_db()
            self._check_schema(db)
            self._db = db
            self.rebuild()
            return db

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "ResultStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ problems
    def _problem(self, msg: str) -> None:
        if msg not in self.problems:
            self.problems.append(msg)
            warnings.warn(msg, stacklevel=3)

    # ------------------------------------------------------------ writing
    def record_path(self, cell_id: str) -> Path:
        return self.records_dir / f"{cell_id}.json"

    def _index(self, rec: ResultRecord, path: Path) -> None:
        rel = path.relative_to(self.out).as_posix()
        row = (rec.cell_hash, rec.cell_id, rel, rec.model["name"], rec.corruption["spec"],
               _sev(rec.corruption.get("severity")), rec.dataset["sequence"], rec.corruption.get("seed"),
               rec.dataset.get("source"), rec.status["state"], rec.created, path.stat().st_mtime_ns)
        self._db.execute("BEGIN IMMEDIATE")
        try:
            self._db.execute("INSERT OR REPLACE INTO records VALUES (?,?,?,?,?,?,?,?,?,?,?,?)", row)
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    def add(self, record: ResultRecord) -> Path:
        """Store a record: its JSON atomically, then its index row. Replaces a record of the same cell hash."""
        text = record.to_json()  # fails before anything is written if the record cannot be serialised
        path = atomic.write_text(self.record_path(record.cell_id), text)
        self._index(record, path)
        return path

    def remove(self, cell_hash: str) -> None:
        """Delete a record's row and JSON file (its trajectory files stay)."""
        row = self._db.execute("SELECT path FROM records WHERE cell_hash = ?", (cell_hash,)).fetchone()
        if row is None:
            return
        self._db.execute("DELETE FROM records WHERE cell_hash = ?", (cell_hash,))
        (self.out / row[0]).unlink(missing_ok=True)

    # ------------------------------------------------------------ reading
    def has(self, cell_hash: str, *, ok_only: bool = False) -> bool:
        """Whether a record of this cell hash is stored (and its JSON file exists); `ok_only`: and it succeeded."""
        row = self._db.execute("SELECT path, status FROM records WHERE cell_hash = ?", (cell_hash,)).fetchone()
        if row is None or not (self.out / row[0]).is_file():
            return False
        return row[1] == "ok" if ok_only else True

    def hashes(self, *, ok_only: bool = False) -> set[str]:
        q = "SELECT cell_hash, path FROM records" + (" WHERE status = 'ok'" if ok_only else "")
        return {h for h, p in self._db.execute(q) if (self.out / p).is_file()}

    def __len__(self) -> int:
        return int(self._db.execute("SELECT count(*) FROM records").fetchone()[0])

    def rows(self, **filters: Any) -> list[dict[str, Any]]:
        """Index rows (dicts) matching `filters` (see `records`)."""
        where, args = [], []
        for k, v in filters.items():
            if k not in FILTERS:
                raise ValueError(f"unknown filter {k!r}; one of {', '.join(FILTERS)}")
            vals = list(v) if isinstance(v, (list, tuple, set, frozenset)) else [v]
            if k == "severity":
                vals = [_sev(x) for x in vals]
            if any(x is None for x in vals):
                vals = [x for x in vals if x is not None]
                where.append(f"({k} IS NULL" + (f" OR {k} IN ({','.join('?' * len(vals))}))" if vals else ")"))
            else:
                where.append(f"{k} IN ({','.join('?' * len(vals))})")
            args.extend(vals)
        q = "SELECT * FROM records" + (" WHERE " + " AND ".join(where) if where else "") + \
            " ORDER BY model, corruption, severity, sequence, seed"
        cur = self._db.execute(q, args)
        names = [c[0] for c in cur.description]
        return [dict(zip(names, r)) for r in cur.fetchall()]

    def get(self, cell_hash: str) -> ResultRecord | None:
        rows = self.rows(cell_hash=cell_hash)
        if not rows:
            return None
        recs = self._load(rows)
        return recs[0] if recs else None

    def _load(self, rows: Iterable[dict[str, Any]]) -> list[ResultRecord]:
        out = []
        for row in rows:
            p = self.out / row["path"]
            try:
                rec = read_record(p)
            except RecordError as e:
                self._problem(f"skipped a record: {e}")
                continue
            if rec.cell_hash != row["cell_hash"]:
                self._problem(f"skipped a record: {p}: its cell_hash {rec.cell_hash[:12]}... differs from the "
                              f"index ({row['cell_hash'][:12]}...); run ResultStore.rebuild()")
                continue
            out.append(rec)
        return out

    def records(self, **filters: Any) -> list[ResultRecord]:
        """Stored records matching every filter; a filter value may be one value or a list of values.

        Filters: cell_hash, cell_id, model, corruption (the spec string), severity, sequence, seed, dataset
        (the source: "embedded-rendered" or "kitti"), status ("ok" or "failed"). Corrupt files are skipped
        and reported in `problems`.
        """
        return self._load(self.rows(**filters))

    # ------------------------------------------------------------ repair
    def _json_files(self) -> list[Path]:
        return sorted(p for p in self.records_dir.glob("*.json") if not p.name.startswith("."))

    def reconcile(self) -> int:
        """Index JSON files that have no row (a crash between the rename and the insert); drop rows whose file
        is gone. Returns the number of rows added."""
        known = {r[0]: r[1] for r in self._db.execute("SELECT path, cell_hash FROM records")}
        added = 0
        for p in self._json_files():
            rel = p.relative_to(self.out).as_posix()
            if rel not in known:
                added += self._index_file(p)
        gone = [h for rel, h in known.items() if not (self.out / rel).is_file()]
        for h in gone:
            self._db.execute("DELETE FROM records WHERE cell_hash = ?", (h,))
        for tmp in self.records_dir.glob(".*.tmp"):  # left by a write that was interrupted
            try:
                if time.time() - tmp.stat().st_mtime > 60:
                    tmp.unlink()
            except OSError:
                pass
        return added

    def rebuild(self) -> int:
        """Drop the index and rebuild it from the JSON files; returns the number of records indexed."""
        self._db.execute("DELETE FROM records")
        self.problems = []
        n = 0
        for p in self._json_files():
            n += self._index_file(p)
        return n

    def _index_file(self, p: Path) -> bool:
        """Index one record file; a corrupt or foreign one is reported in `problems` and skipped."""
        try:
            rec = read_record(p)
        except RecordError as e:
            self._problem(f"skipped a record: {e}")
            return False
        self._index(rec, p)
        return True
