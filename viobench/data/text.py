"""Numeric text tables and `key: values` files, with errors that name the file, the line and what was expected.

Every text reader in viobench.data goes through these two entry points:

- `read_table(path, columns)` for whitespace-separated numeric tables (times.txt, pose files, OXTS rows);
- `read_key_values(path)` plus `key_floats(...)` for `key: v1 v2 ...` files (calib.txt, raw calib files).

Blank lines are skipped (line numbers still count them). Tables have no comment syntax, as in KITTI;
in `key: values` files a line starting with `#` is a comment (the viobench calib_imu.txt uses one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viobench.data.errors import DataError


def read_text(path: str | Path) -> str:
    """The whole file as text, or a DataError when it is missing, a folder, unreadable or not UTF-8."""
    p = Path(path)
    if not p.exists():
        raise DataError(p, "file not found")
    if not p.is_file():
        raise DataError(p, "not a regular file")
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DataError(p, f"not a text file ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise DataError(p, f"cannot read file ({e.strerror})") from None


def parse_numbers(path: str | Path, tokens: list[str], line: int, expected: int | None = None,
                  what: str = "numbers") -> list[float]:
    """Parse tokens as finite floats; `expected` (if given) is the required count. Errors name path and line."""
    if expected is not None and len(tokens) != expected:
        raise DataError(path, f"expected {expected} {what}, got {len(tokens)}", line=line)
    out = []
    for j, tok in enumerate(tokens):
        try:
            v = float(tok)
        except ValueError:
            raise DataError(path, f"cannot parse {tok!r} as a number (column {j + 1})", line=line,
                            expected=f"{expected if expected is not None else len(tokens)} {what}") from None
        if not math.isfinite(v):
            raise DataError(path, f"non-finite value {tok!r} (column {j + 1})", line=line,
                            expected="finite numbers")
        out.append(v)
    return out


def read_rows(path: str | Path, columns: int, what: str = "numbers") -> tuple[np.ndarray, np.ndarray]:
    """A float64 array (rows, columns) from a whitespace-separated text table, and each row's 1-based line.

    Raises DataError (file, 1-based line, what was expected) for a missing file, an empty file, a row
    with the wrong number of columns, an unparsable token or a nan/inf value.
    """
    text = read_text(path)
    rows: list[list[float]] = []
    lines: list[int] = []
    for i, raw in enumerate(text.splitlines(), start=1):
        tokens = raw.split()
        if not tokens:
            continue
        rows.append(parse_numbers(path, tokens, i, columns, what))
        lines.append(i)
    if not rows:
        raise DataError(path, "file is empty", expected=f"rows of {columns} {what}")
    return np.asarray(rows, dtype=np.float64).reshape(len(rows), columns), np.asarray(lines, dtype=np.int64)


def read_table(path: str | Path, columns: int, what: str = "numbers") -> np.ndarray:
    """Like `read_rows`, without the line numbers."""
    return read_rows(path, columns, what)[0]


@dataclass(frozen=True)
class KeyValues:
    """The entries of a `key: values` file: raw value text and 1-based line number per key."""

    path: str
    entries: dict[str, tuple[str, int]]

    def __contains__(self, key: str) -> bool:
        return key in self.entries

    def text(self, key: str) -> str:
        """The raw value text of a key (DataError if absent)."""
        if key not in self.entries:
            raise DataError(self.path, f"missing key {key!r}", expected=f"a line '{key}: ...'")
        return self.entries[key][0]

    def floats(self, key: str, count: int) -> np.ndarray:
        """The value of a key as exactly `count` finite floats (DataError naming the line otherwise)."""
        value = self.text(key)
        line = self.entries[key][1]
        return np.asarray(parse_numbers(self.path, value.split(), line, count,
                                        what=f"numbers for {key}"), dtype=np.float64)

    def matrix(self, key: str, shape: tuple[int, int]) -> np.ndarray:
        """The value of a key reshaped row-major to `shape`."""
        return self.floats(key, shape[0] * shape[1]).reshape(shape)


def read_key_values(path: str | Path) -> KeyValues:
    """Parse a `key: values` file (`#` lines are comments); a line without a colon or a repeated key raises DataError."""
    text = read_text(path)
    entries: dict[str, tuple[str, int]] = {}
    for i, raw in enumerate(text.splitlines(), start=1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        key, sep, value = raw.partition(":")
        key = key.strip()
        if not sep or not key:
            raise DataError(path, f"cannot parse {raw.strip()[:40]!r}", line=i, expected="'key: values'")
        if key in entries:
            raise DataError(path, f"key {key!r} repeated (first on line {entries[key][1]})", line=i)
        entries[key] = (value.strip(), i)
    if not entries:
        raise DataError(path, "file is empty", expected="'key: values' lines")
    return KeyValues(str(path), entries)
