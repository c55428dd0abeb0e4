"""`viobench leaderboard` and `viobench submit`.

    viobench leaderboard [--results DIR ...] [--out DIR] [--reference-model stereo-vo] [--no-plots] [--strict]
    viobench submit --name N --trajectories DIR --meta meta.json [--results DIR] [--root KITTI_ROOT]
                    [--alignment se3] [--replace] [--force]

`leaderboard` reads the records of every `--results` folder (what `viobench run` writes, or a folder of record
JSON files; default: the project's published `leaderboard/entries/`), validates each against
`leaderboard/schema.json`, and writes `<out>/LEADERBOARD.md` (+ `<out>/images/`) and `<out>/index.html`
(default out: ./leaderboard_out). A record file that does not parse or validate is named in a warning on
stderr and in both files, and the build goes on (`--strict`: exit status 1 then, after writing). `submit`
checks a third party's trajectories (docs/SUBMITTING.md), scores them and stores them as "submitted" records
in the `--results` folder; any problem is reported per file and line and nothing is written. `--store` is
the deprecated spelling of `--results` in both.
"""

from __future__ import annotations

import argparse
import sys

from viobench.cli_common import add_results_option


def _leaderboard(args: argparse.Namespace) -> int:
    from viobench.leaderboard.site import write_leaderboard

    ref = None if args.reference_model in ("", "none") else args.reference_model
    site = write_leaderboard(args.results or None, args.out, reference_model=ref, plots=not args.no_plots)
    for p in site.problems:
        print(f"warning: skipped {p}", file=sys.stderr)
    for b in site.boards:
        print(f"{b.title}: {len(b.rows)} model(s), {len(b.conditions)} condition(s), "
              f"sequences {', '.join(b.sequences)}")
    print(f"{site.n_records} record(s) -> {site.markdown} and {site.html}"
          + (f" ({len(site.images)} image(s) in {site.markdown.parent / 'images'})" if site.images else ""))
    if site.problems:
        print(f"warning: {len(site.problems)} record file(s) skipped (listed above and in both files)",
              file=sys.stderr)
    return 1 if site.problems and args.strict else 0


def _submit(args: argparse.Namespace) -> int:
    from viobench.leaderboard.submit import SubmissionError, check_submission, store_plan

    try:
        plan = check_submission(args.name, args.trajectories, args.meta, args.results, root=args.root,
                                alignment=args.alignment, replace=args.replace, force=args.force)
        for w in plan.warnings:
            print(f"warning: {w}", file=sys.stderr)
        recs = store_plan(plan, args.results, args.alignment)
    except SubmissionError as e:
        print(str(e), file=sys.stderr)
        return 2
    for r in recs:
        sev = "" if r.corruption["severity"] is None else f"@{r.corruption['severity']}"
        print(f"{r.model['name']:<16} {r.corruption['spec'] + sev:<22} {r.dataset['sequence']:>4} "
              f"seed {r.corruption['seed']:<3} ATE {r.metrics['ate_trans_m']:.4f} m  "
              f"RPE {r.metrics['rpe_trans_m']:.4f} m")
    print(f"stored {len(recs)} submitted record(s) in {args.results}")
    return 0


def add_parser(subparsers) -> None:
    """Add `leaderboard` and `submit` to the `viobench` command's subparsers."""
    from viobench.leaderboard.site import DEFAULT_OUT

    p = subparsers.add_parser("leaderboard", help="LEADERBOARD.md and a static index.html from result records")
    add_results_option(p, old=("--store",), repeatable=True,
                       help="a results folder (what `viobench run` writes) or a folder of record JSON files; "
                            "repeatable (default: the project's leaderboard/entries/)")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder of the leaderboard (default: ./{DEFAULT_OUT})")
    p.add_argument("--reference-model", default="stereo-vo",
                   help="the model mCE normalises by (default: stereo-vo; 'none' for no mCE)")
    p.add_argument("--no-plots", action="store_true", help="tables only")
    p.add_argument("--strict", action="store_true",
                   help="exit status 1 when a record file was skipped as invalid (the leaderboard is still written)")
    p.add_argument("--skip-invalid", action="store_true",
                   help="kept for old scripts: invalid record files are now always skipped with a warning")
    p.set_defaults(func=_leaderboard)

    s = subparsers.add_parser("submit", help="validate, score and store a third party's trajectories")
    s.add_argument("--name", default=None, help="the method's name (default: meta.json's name; must agree)")
    s.add_argument("--trajectories", required=True, metavar="DIR",
                   help="<DIR>/<corruption>/<sequence>.txt KITTI pose files (docs/SUBMITTING.md)")
    s.add_argument("--meta", required=True, metavar="meta.json", help="the submission's metadata")
    add_results_option(s, old=("--store",), help="the results folder to store the records in (default: ./results)")
    s.add_argument("--root", default=None, help="a KITTI odometry root (ground truth) for dataset 'kitti'")
    s.add_argument("--alignment", choices=["se3", "sim3", "origin", "none"], default="se3",
                   help="alignment of ATE/RPE (default: se3, as viobench run)")
    s.add_argument("--replace", action="store_true",
                   help="overwrite cells of this name already stored (only by the same authors, unless --force)")
    s.add_argument("--force", action="store_true",
                   help="store under a name stored by other authors; recorded in the records as `replaced`")
    s.set_defaults(func=_submit)
