"""`viobench score`: recompute every stored record's metrics from its trajectory files and the ground truth.

    viobench score --trajectories DIR [--results R]

For each ok record of the store at R (default ./results) the KITTI pose file named in `files.kitti` is read
from DIR (by its file name), the ground truth of the record's frames (`dataset.frames`) is read as the
runner read it, and `viobench.scoring.score` recomputes the metrics under the record's alignment. Every
number of the stored `metrics` that the files determine (the flat values, the statistics in `detail`, the
KITTI segments, the alignment and its conditioning) is compared with the recomputed one; one line per
record gives the largest relative difference and where it is. NEES and coverage need the covariances,
which are not in the trajectory files: they are not checked (the line says so).

Exit status 1 when any record differs by more than `TOLERANCE` relative, its file is missing or
unreadable, or a record file itself cannot be read (named on stderr); else 0. Relative difference: ``|a - b| / max(|a|, |b|)``; a difference below `ABS_FLOOR` (the
rounding noise of a zero, e.g. the first frame's error under origin alignment) counts as none.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any, Iterator

from viobench.cli_common import add_results_option

TOLERANCE = 1e-9
ABS_FLOOR = 1e-12
NOT_IN_FILES = ("nees_mean", "coverage_1sigma", "coverage_2sigma", "uncertainty")  # need the covariances


def numbers(obj: Any, path: str = "") -> Iterator[tuple[str, float]]:
    """(dotted path, value) of every number in a JSON-like tree, leaving out `NOT_IN_FILES` subtrees."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k not in NOT_IN_FILES:
                yield from numbers(v, f"{path}.{k}" if path else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from numbers(v, f"{path}[{i}]")
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield path, float(obj)


def relative_difference(a: float, b: float) -> float:
    """``|a - b| / max(|a|, |b|)``, 0 below `ABS_FLOOR` absolute; inf where exactly one is not finite."""
    if not (math.isfinite(a) and math.isfinite(b)):
        return 0.0 if a == b else math.inf
    d = abs(a - b)
    return 0.0 if d <= ABS_FLOOR else d / max(abs(a), abs(b))


def compare(stored: dict, recomputed: dict) -> tuple[float, str | None, int]:
    """(largest relative difference, its path, how many numbers were compared) of the stored numbers of a
    `metrics` dict against a recomputed one; a stored number that was not recomputed counts as an infinite
    difference (numbers only the recomputation has, from a newer viobench, are not compared)."""
    a, b = dict(numbers(stored)), dict(numbers(recomputed))
    worst, where = 0.0, None
    for path in sorted(a):
        d = relative_difference(a[path], b[path]) if path in b else math.inf
        if d > worst or where is None and d == worst:
            worst, where = d, path
    return worst, where, len(a)


def rescore(record, trajectories: str | Path) -> dict:
    """The metrics of `record` recomputed from its KITTI file under `trajectories` and the ground truth."""
    from viobench import scoring
    from viobench.trajectory_io import read_kitti

    gt = scoring.record_ground_truth(record)
    rel = (record.files or {}).get("kitti")
    if not rel:
        raise ValueError("the record names no KITTI trajectory file")
    est = read_kitti(Path(trajectories) / Path(rel).name, expected_rows=len(gt))
    return scoring.score(gt, est, record.alignment, None)


def check_record(record, trajectories: str | Path) -> tuple[bool, str]:
    """(reproduced, one line of text) for one record."""
    if not record.ok:
        return True, "failed run: nothing to reproduce"
    if not isinstance((record.metrics or {}).get("detail"), dict):
        return True, "not scored (no ground truth): nothing to reproduce"
    try:
        new = rescore(record, trajectories)
    except (OSError, ValueError) as e:
        return False, f"NOT REPRODUCED: {e}"
    worst, where, n = compare(record.metrics, new)
    ok = worst <= TOLERANCE
    text = f"{'reproduced' if ok else 'DIFFERS'}: largest relative difference {worst:.3g}"
    text += f" ({where})" if where and worst > 0 else ""
    text += f" over {n} numbers"
    if record.metrics.get("nees_mean") is not None:
        text += "; NEES/coverage not checked (the covariances are not in the trajectory files)"
    return ok, text


def _score(args: argparse.Namespace) -> int:
    from viobench.report import load_records

    traj = Path(args.trajectories)
    if not traj.is_dir():
        raise ValueError(f"--trajectories {traj}: not a folder")
    records, problems = load_records(args.results)
    bad = 0
    for rec in sorted(records, key=lambda r: r.cell_id):
        ok, text = check_record(rec, traj)
        bad += not ok
        print(f"{rec.cell_id}: {text}")
    for p in problems:
        print(f"viobench: warning: unreadable record, not checked: {p}", file=sys.stderr)
    print(f"{len(records) - bad} of {len(records)} record(s) reproduced to {TOLERANCE:g} relative"
          + (f"; {bad} not" if bad else "") + (f"; {len(problems)} unreadable" if problems else ""))
    return 1 if bad or problems else 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add `score` to the `viobench` command's subparsers."""
    p = subparsers.add_parser("score", help="recompute stored metrics from the trajectory files (reproducibility)")
    p.add_argument("--trajectories", required=True, metavar="DIR",
                   help="the folder of the records' trajectory files (e.g. <results>/trajectories)")
    add_results_option(p)
    p.set_defaults(func=_score)
    return p
