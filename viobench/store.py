"""The results store of an output folder: one JSON file per record, indexed by SQLite.

    <out>/records/<cell_id>.json     the records (the source of truth; see viobench.results)
    <out>/results.sqlite             the index: one row per cell hash (WAL journal)
    <out>/trajectories/              the trajectory files the records name (written by the runner)

`add(record)` writes the JSON to a temporary name, renames it, and only then inserts the index row, in one
transaction: a crash leaves either no trace of the cell, or its JSON without its row (picked up the next
time the store opens), never a row without its file. SQLite runs in WAL mode with a busy timeout, so
several processes may add records at once; the runner keeps a single writer (the driver) anyway.

A record file that does not parse or validate (truncated, not JSON, not a viobench record, a newer schema,
a cell hash other than its row's) counts as missing: `hashes()` and `has()` leave it out, so the runner
reruns its cell; its index row is dropped, the message is kept in `store.problems`, and when the cell is
stored again the bad file is kept aside as `records/<name>.json.corrupt-<time>`. It never hides the other
records.

Only an index that SQLite calls corrupt ("file is not a database", "database disk image is malformed") is
moved aside to `results.sqlite.corrupt-<time>` and rebuilt from the JSON files. Any other failure is said as
what it is and leaves the index alone: a read-only folder or file (`StoreReadOnlyError`, a PermissionError),
a database locked by another process past the busy timeout (`StoreLockedError`), an I/O error or a full disk
(`StoreError`). A SQLite file that is a different program's database is refused with a clear error.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import time
import warnings
from pathlib import Path
from typing import Any, Iterable, Iterator

from viobench import atomic
from viobench.results import RecordError, ResultRecord, read_record

DB_NAME = "results.sqlite"
RECORDS_DIR = "records"
STORE_SCHEMA = 1
UNREADABLE = "unreadable record, counted as missing (its cell is rerun by `viobench run`)"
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


class StoreReadOnlyError(StoreError, PermissionError):
    """The results folder or its index cannot be written (permissions, a read-only mount)."""


class StoreLockedError(StoreError):
    """Another process kept the index locked for longer than the busy timeout."""


def _kind(e: sqlite3.Error) -> str:
    """What a SQLite error is: "corrupt", "readonly", "locked", "cantopen", "io", "full" or "other"."""
    name = getattr(e, "sqlite_errorname", "") or ""  # Python >= 3.11; the message below otherwise
    primary = "_".join(name.split("_")[:2])
    by_name = {"SQLITE_NOTADB": "corrupt", "SQLITE_CORRUPT": "corrupt", "SQLITE_READONLY": "readonly",
               "SQLITE_PERM": "readonly", "SQLITE_AUTH": "readonly", "SQLITE_BUSY": "locked",
               "SQLITE_LOCKED": "locked", "SQLITE_CANTOPEN": "cantopen", "SQLITE_IOERR": "io",
               "SQLITE_FULL": "full"}
    if primary in by_name:
        return by_name[primary]
    msg = str(e).lower()
    for part, kind in (("not a database", "corrupt"), ("malformed", "corrupt"), ("readonly", "readonly"),
                       ("read-only", "readonly"), ("locked", "locked"), ("unable to open", "cantopen"),
                       ("disk i/o", "io"), ("disk is full", "full")):
        if part in msg:
            return kind
    return "other"


def _sev(v: Any) -> str | None:
    return None if v is None else str(v)


class ResultStore:
    """Records of one output folder (see the module docstring)."""

    def __init__(self, out: str | Path, *, reconcile: bool = True, timeout: float = 30.0):
        self.out = Path(out)
        self.records_dir = self.out / RECORDS_DIR
        self.db_path = self.out / DB_NAME
        self.timeout = float(timeout)  # seconds to wait for another process's write lock on the index
        try:
            self.records_dir.mkdir(parents=True, exist_ok=True)
        except PermissionError as e:
            raise StoreReadOnlyError(f"{self.records_dir}: cannot create the records folder ({e.strerror}); "
                                     "the results folder is read-only") from None
        self.problems: list[str] = []  # unreadable or foreign records met, one message each
        self._db = self._connect()
        if reconcile:
            with self._sql("reconcile the index with the record files"):
                self.reconcile()

    # ------------------------------------------------------------ connection
    def _open_db(self) -> sqlite3.Connection:
        db = sqlite3.connect(self.db_path, timeout=self.timeout, isolation_level=None)
        try:
            db.execute(f"PRAGMA busy_timeout = {int(self.timeout * 1000)}")
            db.execute("PRAGMA journal_mode = WAL")
            db.execute("PRAGMA synchronous = NORMAL")
        except BaseException:
            db.close()
            raise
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

    def _access_error(self, e: sqlite3.Error, doing: str) -> StoreError:
        """The StoreError that says what a (non-corrupt) SQLite error `e` met while `doing` really is."""
        kind = _kind(e)
        if kind == "cantopen":  # a folder or file we may not write, else a missing or unopenable path
            blocked = not os.access(self.out, os.W_OK) or (self.db_path.exists()
                                                           and not os.access(self.db_path, os.R_OK | os.W_OK))
            kind = "readonly" if blocked else "io"
        if kind == "readonly":
            return StoreReadOnlyError(f"{self.db_path}: {DB_NAME} is read-only ({e}) and viobench must write to "
                                      f"it to {doing}; check the permissions of {self.out} and {DB_NAME} (or "
                                      "copy the results folder somewhere writable); the index was left as it is")
        if kind == "locked":
            return StoreLockedError(f"{self.db_path}: the database is locked by another process (waited "
                                    f"{self.timeout:g} s to {doing}); another viobench run or a sqlite3 shell "
                                    "may hold it: retry when it is done")
        if kind == "corrupt":
            return StoreError(f"{self.db_path}: the index is corrupt ({e}) and could not {doing}; open the "
                              "store again to move it aside and rebuild it from the record files")
        if kind == "full":
            return StoreError(f"{self.db_path}: the disk is full ({e}); could not {doing}")
        if kind == "io":
            return StoreError(f"{self.db_path}: I/O error ({e}) while trying to {doing}; check the disk "
                              "and the path; the index was left as it is")
        return StoreError(f"{self.db_path}: SQLite error ({e}) while trying to {doing}")

    @contextlib.contextmanager
    def _sql(self, doing: str) -> Iterator[None]:
        """Turn a SQLite error into a StoreError that names the index and says what it is."""
        try:
            yield
        except sqlite3.Error as e:
            raise self._access_error(e, doing) from e

    def _connect(self) -> sqlite3.Connection:
        db = None
        try:
            db = self._open_db()
            self._check_schema(db)
            db.execute("SELECT count(*) FROM records").fetchone()
            return db
        except BaseException as e:
            if db is not None:
                db.close()
            if not isinstance(e, sqlite3.Error):
                raise
            if _kind(e) != "corrupt":
                raise self._access_error(e, "open the index") from e
            return self._replace_corrupt(e)

    def _replace_corrupt(self, e: sqlite3.Error) -> sqlite3.Connection:
        """Move a corrupt index (and its WAL files) aside and rebuild it from the record files."""
        aside = self.db_path.with_name(f"{DB_NAME}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}")
        for suffix in ("", "-wal", "-shm"):
            p = Path(str(self.db_path) + suffix)
            if p.exists():
                try:
                    os.replace(p, Path(str(aside) + suffix))
                except OSError as err:
                    raise StoreError(f"{self.db_path}: the index is corrupt ({e}) and cannot be moved aside "
                                     f"({err.strerror}); move it away by hand and rerun") from None
        warnings.warn(f"{self.db_path}: unreadable index ({e}); moved it to {aside.name} and "
                      "rebuilt it from the record files", stacklevel=4)
        with self._sql("create a new index"):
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
        with self._sql(f"index {path.name}"):
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.execute("INSERT OR REPLACE INTO records VALUES (?,?,?,?,?,?,?,?,?,?,?,?)", row)
                self._db.execute("COMMIT")
            except BaseException:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise

    def _keep_aside(self, path: Path) -> None:
        """Rename an unreadable record file about to be overwritten to `<name>.corrupt-<time>`."""
        if not path.is_file():
            return
        try:
            read_record(path)
            return
        except RecordError as e:
            problem = e.problem
        aside = path.with_name(f"{path.name}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}")
        os.replace(path, aside)
        self._problem(f"replaced the unreadable record {path} ({problem}); the bad file is kept as {aside.name}")

    def add(self, record: ResultRecord) -> Path:
        """Store a record: its JSON atomically, then its index row. Replaces a record of the same cell hash."""
        text = record.to_json()  # fails before anything is written if the record cannot be serialised
        target = self.record_path(record.cell_id)
        self._keep_aside(target)
        path = atomic.write_text(target, text)
        self._index(record, path)
        return path

    def _drop_row(self, cell_hash: str) -> None:
        with self._sql("drop an index row"):
            self._db.execute("DELETE FROM records WHERE cell_hash = ?", (cell_hash,))

    def remove(self, cell_hash: str) -> None:
        """Delete a record's row and JSON file (its trajectory files stay)."""
        row = self._db.execute("SELECT path FROM records WHERE cell_hash = ?", (cell_hash,)).fetchone()
        if row is None:
            return
        self._drop_row(cell_hash)
        (self.out / row[0]).unlink(missing_ok=True)

    # ------------------------------------------------------------ reading
    def has(self, cell_hash: str, *, ok_only: bool = False) -> bool:
        """Whether a readable record of this cell hash is stored; `ok_only`: and it succeeded."""
        return any(r.ok or not ok_only for r in self._load(self.rows(cell_hash=cell_hash)))

    def hashes(self, *, ok_only: bool = False) -> set[str]:
        """The cell hashes of the stored records that read and validate (`ok_only`: that succeeded).

        Every record file is read: an unreadable one is left out (so the runner reruns its cell), its row
        dropped and its problem kept in `problems`."""
        return {r.cell_hash for r in self._load(self.rows(**({"status": "ok"} if ok_only else {})))}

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
        recs = self._load(self.rows(cell_hash=cell_hash))
        return recs[0] if recs else None

    def _load(self, rows: Iterable[dict[str, Any]]) -> list[ResultRecord]:
        """The records of `rows` that read and validate; the others are reported and their rows dropped."""
        out = []
        for row in rows:
            p = self.out / row["path"]
            try:
                rec = read_record(p)
                if rec.cell_hash != row["cell_hash"]:
                    raise RecordError(p, f"its cell_hash {rec.cell_hash[:12]}... differs from the index's "
                                         f"({row['cell_hash'][:12]}...)")
            except RecordError as e:
                self._problem(f"{UNREADABLE}: {e}")
                self._drop_row(row["cell_hash"])
                continue
            out.append(rec)
        return out

    def records(self, **filters: Any) -> list[ResultRecord]:
        """Stored records matching every filter; a filter value may be one value or a list of values.

        Filters: cell_hash, cell_id, model, corruption (the spec string), severity, sequence, seed, dataset
        (the source: "embedded-rendered" or "kitti"), status ("ok" or "failed"). Corrupt files are skipped
        (their rows dropped) and reported in `problems`.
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
            self._drop_row(h)
        for tmp in self.records_dir.glob(".*.tmp"):  # left by a write that was interrupted
            try:
                if time.time() - tmp.stat().st_mtime > 60:
                    tmp.unlink()
            except OSError:
                pass
        return added

    def rebuild(self) -> int:
        """Drop the index and rebuild it from the JSON files; returns the number of records indexed."""
        with self._sql("rebuild the index"):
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
            self._problem(f"{UNREADABLE}: {e}")
            return False
        self._index(rec, p)
        return True
