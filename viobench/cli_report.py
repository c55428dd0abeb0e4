"""`viobench report`: the tables and figures of a results store.

    viobench report [--results DIR] [--format md,csv,tex] [--model M] [--metric ate_trans_m,rpe_trans_m] [--no-plots]

Prints every table as Markdown and writes `<results>/report/tables/*.md|csv|tex`, `<results>/report/plots/*.png|svg`
and `<results>/report/README.md` (the folder is swapped in whole, so it is never half written). Records that
cannot be read are named, one warning each, on stderr. `--out` is a deprecated spelling of `--results`.
"""

from __future__ import annotations

import argparse
import re
import sys
import warnings

from viobench.cli_common import add_results_option

PLOT_METRICS = ("ate_trans_m", "ate_rot_deg", "ate_rot_origin_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct",
                "r_rel_deg_per_100m")


def _list(text: str, choices: tuple[str, ...], what: str) -> list[str]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in items if x not in choices]
    if bad or not items:
        raise ValueError(f"--{what}: unknown {', '.join(bad) or 'empty value'}; choose from {', '.join(choices)}")
    return items


def _report(args: argparse.Namespace) -> int:
    from viobench.report import FORMATS, write_report
    from viobench.store import UNREADABLE

    formats = _list(args.format, FORMATS, "format")
    metrics = _list(args.metric, PLOT_METRICS, "metric")
    with warnings.catch_warnings():  # the store's own warnings: said once each below, without a traceback line
        warnings.filterwarnings("ignore", message=re.escape(UNREADABLE))
        rep = write_report(args.results, formats=formats, model=args.model, metrics=metrics,
                           plots=not args.no_plots)
    sys.stdout.write(rep.markdown())
    n_plots = sum(p.suffix == ".png" for p in rep.files)
    print(f"\nwrote {len(rep.tables)} table(s) x {len(formats)} format(s) and {n_plots} plot(s) "
          f"(PNG + SVG) to {rep.files[-1].parent}")
    for problem in rep.problems:
        print(f"viobench: warning: {problem}", file=sys.stderr)
    if rep.problems:
        print(f"viobench: warning: {len(rep.problems)} record file(s) could not be read and are not in the "
              "report; `viobench run` of the same grid recomputes their cells", file=sys.stderr)
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add `report` to the `viobench` command's subparsers."""
    p = subparsers.add_parser("report", help="tables (md, csv, tex) and figures of stored results")
    add_results_option(p, old=("--out",))
    p.add_argument("--format", default="md,csv,tex", help="comma-separated table formats (default: md,csv,tex)")
    p.add_argument("--model", default=None, help="the model of the degradation table (default: one table per model)")
    p.add_argument("--metric", default="ate_trans_m,ate_rot_deg,rpe_trans_m,rpe_rot_deg",
                   help="comma-separated metrics of the Fig. 4 and severity plots, from "
                        f"{', '.join(PLOT_METRICS)} (default: the four of the paper's tables)")
    p.add_argument("--no-plots", action="store_true", help="tables only")
    p.set_defaults(func=_report)
    return p
