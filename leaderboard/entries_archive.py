"""The published records as one archive: how the wheel ships `leaderboard/entries/`, and where it is read.

    write_archive(folder, out) -> int     the folder's *.json as one reproducible tar.gz (setup.py's build_py)
    entries_dir() -> Path                 the folder of published records: the source tree's, else the archive's
    is_published(path) -> bool            whether `path` is that folder (either form)

A source checkout (and an editable install) reads `leaderboard/entries/*.json` directly. A wheel carries
`entries.tar.gz` instead: one gzip stream over all records compresses them about 3x better than the wheel's
per-file deflate, because the records share most of their text. On first use it is unpacked, once, into
`<cache>/leaderboard/entries-<sha256[:16]>/` (`<cache>` = $VIOBENCH_CACHE, else $XDG_CACHE_HOME/viobench,
else ~/.cache/viobench), by way of a temporary folder and a rename, so an interrupted unpack leaves nothing
half-written. `write_archive` needs the standard library only: setup.py loads this file before
viobench's dependencies exist.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import os
import shutil
import tarfile
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
FOLDER = "entries"
ARCHIVE = "entries.tar.gz"


class EntriesError(OSError):
    """The published records cannot be found or unpacked."""


def write_archive(folder: str | Path, out: str | Path) -> int:
    """Write `folder`'s record files (*.json, sorted) to `out` as a tar.gz that depends on nothing but their bytes."""
    files = sorted(p for p in Path(folder).glob("*.json") if not p.name.startswith("."))
    if not files:
        raise EntriesError(f"{folder}: no record files (*.json) to archive")
    raw = io.BytesIO()
    with tarfile.open(fileobj=raw, mode="w", format=tarfile.PAX_FORMAT) as tf:
        for p in files:
            data = p.read_bytes()
            info = tarfile.TarInfo(p.name)
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            tf.addfile(info, io.BytesIO(data))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    with open(tmp, "wb") as f, gzip.GzipFile(filename="", mode="wb", fileobj=f, compresslevel=9, mtime=0) as gz:
        gz.write(raw.getvalue())
    os.replace(tmp, out)
    return len(files)


def cache_base() -> Path:
    """viobench's cache folder, as for file digests (`viobench.data.fingerprint.cache_path`)."""
    from viobench.data.fingerprint import cache_path  # not at import: setup.py loads this file on its own

    return cache_path().parent


def unpack(archive: str | Path, cache: str | Path | None = None) -> Path:
    """The folder that `archive`'s records are unpacked into (unpacking them the first time)."""
    archive = Path(archive)
    parent = (Path(cache) if cache is not None else cache_base()) / "leaderboard"
    dest = parent / f"entries-{hashlib.sha256(archive.read_bytes()).hexdigest()[:16]}"  # a few MB
    if dest.is_dir():
        return dest
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".entries-", dir=parent))
    except OSError as e:
        raise EntriesError(f"cannot unpack the published records into {parent} ({e}); set $VIOBENCH_CACHE to a "
                           f"writable folder") from None
    try:
        with tarfile.open(archive, mode="r:gz") as tf:
            for m in tf:
                name = m.name
                if not m.isfile() or "/" in name or "\\" in name or not name.endswith(".json") or name[0] == ".":
                    raise EntriesError(f"{archive}: unexpected member {name!r} (expected flat *.json records)")
                (tmp / name).write_bytes(tf.extractfile(m).read())
        try:
            os.rename(tmp, dest)
        except OSError:  # another process unpacked the same archive first
            if not dest.is_dir():
                raise
    except EntriesError:
        raise
    except (OSError, tarfile.TarError, EOFError) as e:
        raise EntriesError(f"{archive}: cannot be unpacked ({type(e).__name__}: {e})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest


def entries_dir(here: str | Path = HERE) -> Path:
    """The published records' folder: `<here>/entries/` where it holds records, else `<here>/entries.tar.gz` unpacked."""
    here = Path(here)
    folder = here / FOLDER
    if folder.is_dir() and any(folder.glob("*.json")):
        return folder
    archive = here / ARCHIVE
    if archive.is_file():
        return unpack(archive)
    raise EntriesError(f"no published records: neither {folder} holds *.json nor {archive} exists "
                       f"(reinstall viobench, or pass --results)")


def is_published(path: str | Path, here: str | Path = HERE) -> bool:
    """Whether `path` is the published records' folder: `<here>/entries/` or an unpacked archive in the cache."""
    p = Path(path).expanduser().resolve()
    if p == (Path(here) / FOLDER).resolve():
        return True
    return p.parent == (cache_base() / "leaderboard").resolve() and p.name.startswith("entries-")
