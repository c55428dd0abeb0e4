"""Content fingerprints of KITTI sequences, each file hashed once and its digest cached.

    sequence_fingerprint(root, sequence, progress=None) -> "fingerprint:<sha256>"
    file_digests(paths, progress=None, desc="hashing") -> [sha256 hex, ...]
    cache_path() -> Path

The fingerprint of a sequence (of a root without a manifest: real KITTI) is sha256 over, in this order,
times.txt, calib.txt, calib_imu.txt, the pose file and the IMU .mat of the sequence, then every file of its
image_* folders by name: each as its path under the root and the sha256 of its bytes ("-" when absent). So
a frame replaced by another image, even one of the same byte size and modification time, changes it.

Hashing a sequence reads every image once (a progress bar when there are many). The digests go to a SQLite
cache, `file_hashes.sqlite` in `$VIOBENCH_CACHE` (default `$XDG_CACHE_HOME/viobench`, else
`~/.cache/viobench`), keyed by the absolute path and the file's size, mtime_ns, ctime_ns and inode: a file
rewritten, replaced or touched is hashed again. A file modified less than RACY_S ago is hashed but not
cached (it might change again within the same clock tick, unseen). A cache that cannot be opened, read or
written is skipped with one warning: it never fails a fingerprint. A cache SQLite cannot read is replaced.
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterable, Sequence

from viobench.data.cache import sha256_file

CACHE_ENV = "VIOBENCH_CACHE"
CACHE_NAME = "file_hashes.sqlite"
FORMAT = b"viobench sequence fingerprint v2 (file contents)\n"
RACY_S = 2.0        # files modified this recently are not cached
PROGRESS_MIN = 200  # files to hash before a progress bar is shown
BATCH = 256         # digests written to the cache per transaction (an interrupted first pass keeps them)
THREADS = min(4, os.cpu_count() or 1)
AUX_FILES = ("sequences/{s}/times.txt", "sequences/{s}/calib.txt", "sequences/{s}/calib_imu.txt",
             "poses/{s}.txt", "imus/{s}.mat")

_SCHEMA = """CREATE TABLE IF NOT EXISTS digests (path TEXT PRIMARY KEY, size INTEGER NOT NULL,
mtime_ns INTEGER NOT NULL, ctime_ns INTEGER NOT NULL, ino INTEGER NOT NULL, sha256 TEXT NOT NULL)"""
_warned: set[str] = set()


def cache_path() -> Path:
    """`$VIOBENCH_CACHE/file_hashes.sqlite`, else under `$XDG_CACHE_HOME/viobench`, else `~/.cache/viobench`."""
    env = os.environ.get(CACHE_ENV)
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME") or "~/.cache") / "viobench"
    return base.expanduser() / CACHE_NAME


def hash_file(path: Path) -> str:
    """sha256 (hex) of a file's bytes (the one place a fingerprint reads a file)."""
    return sha256_file(path)


def _key(st: os.stat_result) -> tuple[int, int, int, int]:
    return st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino


class DigestCache:
    """The per-file digest cache (see the module docstring); disabled, with one warning, when unusable."""

    def __init__(self, path: Path | None = None):
        self.path = cache_path() if path is None else Path(path)
        self._db: sqlite3.Connection | None = None
        try:
            self._db = self._open()
        except (sqlite3.Error, OSError) as e:
            self._disable(e)

    def _open(self) -> sqlite3.Connection:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for attempt in (1, 2):
            db = sqlite3.connect(self.path, timeout=5.0)
            try:
                db.execute(_SCHEMA)
                db.commit()
                return db
            except sqlite3.DatabaseError as e:
                db.close()
                if attempt == 2 or isinstance(e, sqlite3.OperationalError):  # locked, read-only: not ours to fix
                    raise
                self.path.unlink()  # not a database (a corrupt cache): start a new one
        raise AssertionError("unreachable")

    def _disable(self, e: BaseException) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
        if str(self.path) not in _warned:
            _warned.add(str(self.path))
            warnings.warn(f"{self.path}: file digest cache not usable ({e}); hashing without it (set "
                          f"${CACHE_ENV} to a writable folder to keep digests between runs)", stacklevel=4)

    def get(self, path: str, st: os.stat_result) -> str | None:
        """The cached digest of `path` if its size, mtime, ctime and inode are still `st`'s."""
        if self._db is None:
            return None
        try:
            row = self._db.execute("SELECT size, mtime_ns, ctime_ns, ino, sha256 FROM digests WHERE path = ?",
                                   (path,)).fetchone()
        except sqlite3.Error as e:
            self._disable(e)
            return None
        return row[4] if row is not None and tuple(row[:4]) == _key(st) else None

    def put(self, rows: Iterable[tuple[str, os.stat_result, str]]) -> None:
        """Remember (path, stat, digest) rows, in one transaction."""
        if self._db is None:
            return
        try:
            with self._db:
                self._db.executemany("INSERT OR REPLACE INTO digests VALUES (?,?,?,?,?,?)",
                                     [(p, *_key(st), d) for p, st, d in rows])
        except sqlite3.Error as e:
            self._disable(e)

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None


def file_digests(paths: Sequence[Path], progress: bool | None = None, desc: str = "hashing") -> list[str]:
    """The sha256 of every file, from the cache where it is still valid, else read (in a few threads).

    `progress`: True shows a bar, False never, None when stderr is a terminal; only for PROGRESS_MIN files
    or more to read."""
    from tqdm import tqdm

    names = [os.path.abspath(p) for p in paths]
    stats = [os.stat(p) for p in names]
    cache = DigestCache()
    try:
        cached = [cache.get(n, st) for n, st in zip(names, stats)]
        found = {i: d for i, d in enumerate(cached) if d is not None}
        todo = [i for i in range(len(names)) if i not in found]
        if not todo:
            return [found[i] for i in range(len(names))]
        quiet = True if len(todo) < PROGRESS_MIN else (None if progress is None else not progress)
        settled = time.time_ns() - int(RACY_S * 1e9)
        with tqdm(total=len(todo), desc=desc, unit="file", disable=quiet, dynamic_ncols=True) as bar, \
                ThreadPoolExecutor(max_workers=THREADS) as pool:
            for start in range(0, len(todo), BATCH):
                batch = todo[start:start + BATCH]
                for i, digest in zip(batch, pool.map(hash_file, [Path(names[i]) for i in batch])):
                    found[i] = digest
                    bar.update(1)
                cache.put((names[i], stats[i], found[i]) for i in batch if stats[i].st_mtime_ns < settled)
        return [found[i] for i in range(len(names))]
    finally:
        cache.close()


def sequence_files(root: str | Path, sequence: str) -> list[str]:
    """The paths (under `root`) a sequence's fingerprint covers: the AUX_FILES, then the image files."""
    root = Path(root)
    rels = [f.format(s=sequence) for f in AUX_FILES]
    seq_dir = root / "sequences" / sequence
    for d in sorted(seq_dir.glob("image_*")):
        if d.is_dir():
            rels += [f"sequences/{sequence}/{d.name}/{f.name}" for f in sorted(d.iterdir()) if f.is_file()]
    return rels


def sequence_fingerprint(root: str | Path, sequence: str, progress: bool | None = None) -> str:
    """`fingerprint:<sha256>` of a sequence's files and their contents (see the module docstring)."""
    root = Path(root)
    rels = sequence_files(root, sequence)
    present = [r for r in rels if (root / r).is_file()]
    digests = dict(zip(present, file_digests([root / r for r in present], progress,
                                             desc=f"hashing sequence {sequence}")))
    h = hashlib.sha256(FORMAT)
    for rel in rels:
        h.update(f"{rel}\0{digests.get(rel, '-')}\n".encode())
    return "fingerprint:" + h.hexdigest()
