"""Options shared by several `viobench` subcommands, so that one thing has one name everywhere."""

from __future__ import annotations

import argparse
import sys

DEFAULT_RESULTS = "results"


class _Deprecated(argparse.Action):
    """Store (or append) like the new option, and say on stderr that the old spelling is deprecated."""

    def __init__(self, option_strings, dest, *, new: str, append: bool = False, **kw):
        self.new, self.append = new, append
        super().__init__(option_strings, dest, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"viobench: warning: {option_string} is deprecated here, use {self.new}", file=sys.stderr)
        if self.append:
            items = list(getattr(namespace, self.dest, None) or [])
            items.append(values)
            setattr(namespace, self.dest, items)
        else:
            setattr(namespace, self.dest, values)


def csv_list(text: str | None) -> list[str]:
    """A comma-separated option as a list of its non-empty, stripped items."""
    return [t.strip() for t in (text or "").split(",") if t.strip()]


def add_results_option(p: argparse.ArgumentParser, *, old: tuple[str, ...] = (), repeatable: bool = False,
                       help: str | None = None) -> None:
    """`--results DIR`: the results folder of `viobench run` (records, trajectories, results.sqlite).

    `old` spellings stay accepted as deprecated aliases (a warning on stderr). With `repeatable`, the option
    may be given several times and `args.results` is a list (None when not given)."""
    text = help or f"the results folder of `viobench run` (default: ./{DEFAULT_RESULTS})"
    if repeatable:
        p.add_argument("--results", action="append", metavar="DIR", default=None, help=text)
    else:
        p.add_argument("--results", default=DEFAULT_RESULTS, metavar="DIR", help=text)
    for o in old:
        p.add_argument(o, dest="results", action=_Deprecated, new="--results", append=repeatable, metavar="DIR",
                       help="deprecated spelling of --results")
