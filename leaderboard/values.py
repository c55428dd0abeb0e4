"""The cells of the leaderboard's tables: a value (a number with its interval, "failed" or missing) and a column.

    Value(state, value, text, lo, hi, interval)     `sort`: the key the HTML sorts by; `shown`: the Markdown text
    num(v, fmt), estimated(estimate, fmt), failed()
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from viobench.tables import fmt_num

from viobench.leaderboard.stats import Estimate, interval_text

OK, FAILED, MISSING = "ok", "failed", "missing"


@dataclass
class Value:
    """One cell: a number, 'failed' or missing; `text` is how it is shown, `interval` its "[lo, hi]" if any."""

    state: str
    value: float | None = None
    text: str = "-"
    lo: float | None = None
    hi: float | None = None
    interval: str = ""

    @property
    def sort(self) -> str:
        if self.state == FAILED:
            return "Infinity"
        if self.state != OK or self.value is None:
            return ""
        return repr(float(self.value))

    @property
    def shown(self) -> str:
        """The text with its interval, as the Markdown shows it."""
        return f"{self.text} {self.interval}" if self.interval else self.text


def num(v: float | None, fmt: Callable[[float], str] = fmt_num) -> Value:
    if v is None or not math.isfinite(v):
        return Value(MISSING)
    return Value(OK, float(v), fmt(float(v)))


def estimated(e: Estimate | None, fmt: Callable[[float], str] = fmt_num) -> Value:
    if e is None:
        return Value(MISSING)
    return Value(OK, e.value, fmt(e.value), e.lo, e.hi, interval_text(e, fmt))


def failed() -> Value:
    return Value(FAILED, None, "failed")


@dataclass
class Column:
    key: str
    label: str
    kind: str = "num"       # "num" or "text"
    help: str = ""
