"""`viobench leaderboard` and `viobench submit`.

    viobench leaderboard [--store DIR ...] [--out DIR] [--reference-model stereo-vo] [--no-plots] [--skip-invalid]
    viobench submit --name N --trajectories DIR --meta meta.json [--store DIR] [--root KITTI_ROOT]
                    [--alignment se3] [--replace]

`leaderboard` reads the records of every `--store` (a `viobench run --out` folder, or a folder of record JSON
files; default: the project's published `leaderboard/entries/`), validates each against
`leaderboard/schema.json`, and writes `<out>/LEADERBOARD.md` (+ `<out>/images/`) and `<out>/index.html`
(default out: ./leaderboard_out). `submit` checks a third party's trajectories (docs/SUBMITTING.md), scores
them and stores them as "submitted" records; any problem is reported per file and line and nothing is
written.
"""

from __future__ import annotations

import argparse
import sys


def _leaderboard(args: argparse.Namespace) -> int:
    from viobench.leaderboard.site import write_leaderboard

    ref = None if args.reference_model in ("", "none") else args.reference_model
    site = write_leaderboard(args.store or None, args.out, reference_model=ref, plots=not args.no_plots,
                             skip_invalid=args.skip_invalid)
    for p in site.problems:
        print(f"warning: skipped {p}", file=sys.stderr)
    for b in site.boards:
        print(f"{b.title}: {len(b.rows)} model(s), {len(b.conditions)} condition(s), "
              f"sequences {', '.join(b.sequences)}")
    print(f"{site.n_records} record(s) -> {site.markdown} and {site.html}"
          + (f" ({len(site.images)} image(s) in {site.markdown.parent / 'images'})" if site.images else ""))
    return 0


def _submit(args: argparse.Namespace) -> int:
    from viobench.leaderboard.submit import SubmissionError, submit

    try:
        recs = submit(args.name, args.trajectories, args.meta, args.store, root=args.root, alignment=args.alignment,
                      replace=args.replace)
    except SubmissionError as e:
        print(str(e), file=sys.stderr)
        return 2
    for r in recs:
        sev = "" if r.corruption["severity"] is None else f"@{r.corruption['severity']}"
        print(f"{r.model['name']:<16} {r.corruption['spec'] + sev:<22} {r.dataset['sequence']:>4} "
              f"seed {r.corruption['seed']:<3} ATE {r.metrics['ate_trans_m']:.4f} m  "
              f"RPE {r.metrics['rpe_trans_m']:.4f} m")
    print(f"stored {len(recs)} submitted record(s) in {args.store}")
    return 0


def add_parser(subparsers) -> None:
    """Add `leaderboard` and `submit` to the `viobench` command's subparsers."""
    from viobench.leaderboard.site import DEFAULT_OUT

    p = subparsers.add_parser("leaderboard", help="LEADERBOARD.md and a static index.html from result records")
    p.add_argument("--store", action="append", metavar="DIR",
                   help="a results store (viobench run --out) or a folder of record JSON files; repeatable "
                        "(default: the project's leaderboard/entries/)")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default: ./{DEFAULT_OUT})")
    p.add_argument("--reference-model", default="stereo-vo",
                   help="the model mCE normalises by (default: stereo-vo; 'none' for no mCE)")
    p.add_argument("--no-plots", action="store_true", help="tables only")
    p.add_argument("--skip-invalid", action="store_true",
                   help="skip record files that fail the schema (warned) instead of stopping")
    p.set_defaults(func=_leaderboard)

    s = subparsers.add_parser("submit", help="validate, score and store a third party's trajectories")
    s.add_argument("--name", default=None, help="the method's name (default: meta.json's name; must agree)")
    s.add_argument("--trajectories", required=True, metavar="DIR",
                   help="<DIR>/<corruption>/<sequence>.txt KITTI pose files (docs/SUBMITTING.md)")
    s.add_argument("--meta", required=True, metavar="meta.json", help="the submission's metadata")
    s.add_argument("--store", default="results", metavar="DIR", help="the results store (default: ./results)")
    s.add_argument("--root", default=None, help="a KITTI odometry root (ground truth) for dataset 'kitti'")
    s.add_argument("--alignment", choices=["se3", "sim3", "origin", "none"], default="se3",
                   help="alignment of ATE/RPE (default: se3, as viobench run)")
    s.add_argument("--replace", action="store_true", help="overwrite cells of this name already stored")
    s.set_defaults(func=_submit)
