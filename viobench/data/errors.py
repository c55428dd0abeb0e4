"""The one error type for bad dataset input: it names the file, the line and what was expected."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


class DataError(ValueError):
    """A dataset file is missing or malformed; the message says where and what was expected."""

    def __init__(self, path: str | Path, problem: str, line: int | None = None, expected: str | None = None):
        self.path = str(path)
        self.line = line
        self.problem = problem
        self.expected = expected
        where = self.path if line is None else f"{self.path}, line {line}"
        msg = f"{where}: {problem}"
        if expected:
            msg += f" (expected {expected})"
        super().__init__(msg)


class MissingImuError(DataError):
    """A model that needs IMU was asked to run on a sequence without it."""


@dataclass(frozen=True)
class Notice:
    """A non-fatal remark about loaded data, e.g. 'no IMU for this sequence'."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"
