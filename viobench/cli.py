"""The `viobench` command: a thin layer over the library."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from viobench import __version__
from viobench.malloc import keep_freed_memory


def _data_prepare(args: argparse.Namespace) -> int:
    from viobench.data import cache, embedded

    names = embedded.resolve_names(args.sequences, args.split)
    root = cache.world_root(args.world, Path(args.root) if args.root else None)
    print(f"embedded dataset root: {root}" + (f" (extra training world {args.world})" if args.world else ""))
    for name in names:
        r = cache.prepare_sequence(name, root, jobs=args.jobs, progress=not args.quiet, force=args.force,
                                   world=args.world)
        if r.status == "prepared":
            print(f"{name}: prepared {r.frames} frames x {len(cache.world_cameras(args.world))} cameras in {r.seconds:.1f} s "
                  f"({r.rendered} images rendered, {r.reused} reused)")
        elif r.status == "skipped":
            print(f"{name}: skipped: {r.message}")
        else:
            print(f"{name}: {r.status}")
    return 0


def _fmt(v: float, digits: int = 1) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _data_names(args: argparse.Namespace, everything: tuple[str, ...]) -> tuple[Path, list[str]]:
    """The root and the sequence names of `data info` / `data verify`: the embedded ones, else the root's own."""
    from viobench.data import cache, embedded
    from viobench.data.odometry import resolve_sequences

    if args.root is None:
        names = embedded.resolve_names(args.sequences) if args.sequences else list(everything)
        return cache.default_root(), names
    return Path(args.root), resolve_sequences(args.root, args.sequences)


def _data_info(args: argparse.Namespace) -> int:
    from viobench.data import cache, embedded
    from viobench.data.odometry import load_sequence

    embedded_root = args.root is None
    root, names = _data_names(args, embedded.SEQUENCES)
    print(f"root: {root}")
    header = (f"{'seq':<4} {'frames':>6} {'duration_s':>10} {'path_m':>8} {'imu_hz':>6} {'measured':>8} "
              f"{'images':>11}  source")
    print(header)
    print("-" * len(header))
    for name in names:
        if embedded_root and not cache.is_prepared(root, name):
            i = embedded.info(name)
            note = "not renderable (no calibration)" if not i.renderable else \
                f"not prepared: viobench data prepare --sequences {name}"
            imu = "100" if i.has_imu else "-"
            print(f"{name:<4} {i.frames:>6} {i.duration_s:>10.1f} {i.path_length_m:>8.1f} {imu:>6} {'-':>8} {'-':>11}  "
                  f"embedded ({note})")
            continue
        seq = load_sequence(root, name, raw_root=args.raw_root)
        size = f"{seq.image_size[0]}x{seq.image_size[1]}" if seq.image_size else "-"
        imu = _fmt(seq.imu.nominal_rate_hz, 0) if seq.imu is not None and seq.imu.nominal_rate_hz else "-"
        measured = _fmt(seq.imu.rate_hz, 1) if seq.imu is not None else "-"
        print(f"{name:<4} {len(seq):>6} {seq.duration_s:>10.1f} {_fmt(seq.path_length_m):>8} {imu:>6} {measured:>8} {size:>11}  "
              f"{seq.source.kind}")
        for n in seq.notices:
            print(f"     note: {n}")
    return 0


def _data_verify(args: argparse.Namespace) -> int:
    from viobench.data import cache, embedded
    from viobench.data.odometry import load_sequence

    embedded_root = args.root is None
    prepared = tuple(n for n in embedded.SEQUENCES
                     if embedded_root and cache.manifest_path(cache.default_root(), n).exists())
    root, names = _data_names(args, prepared)
    if not names:
        print(f"{root}: nothing to verify (no prepared sequence)")
        return 1
    bad = 0
    for name in names:
        if cache.manifest_path(root, name).exists() or embedded_root:
            res = cache.verify_sequence(root, name, progress=not args.quiet)
            problems = res.problems
        else:
            problems = []
            try:
                seq = load_sequence(root, name, raw_root=args.raw_root)
                for cam in seq.cameras:
                    for k in range(len(seq)):
                        seq.image(k, cam)
            except (ValueError, OSError) as e:
                problems = [str(e)]
        bad += bool(problems)
        print(f"{name}: {'ok' if not problems else 'FAILED'}")
        for p in problems[:20]:
            print(f"  {p}")
        if len(problems) > 20:
            print(f"  ... and {len(problems) - 20} more")
    return 1 if bad else 0


PLUGGED_COMMANDS = ("viobench.cli_corruptions", "viobench.cli_run", "viobench.cli_report", "viobench.cli_score",
                    "viobench.cli_leaderboard", "viobench.cli_train", "viobench.cli_vocab")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="viobench", description="Visual-inertial odometry under sensor degradation, on KITTI.")
    ap.add_argument("--version", action="version", version=f"viobench {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="prepare, describe and verify datasets")
    dsub = data.add_subparsers(dest="data_command", required=True)
    root_help = "a KITTI odometry root (default: the embedded dataset's cache, $VIOBENCH_DATA or ~/.cache/viobench/kitti)"

    p = dsub.add_parser("prepare", help="render embedded sequences into the cache (resumable)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--sequences", help="comma-separated names, e.g. 04,07,10 (default: the test split)")
    g.add_argument("--split", choices=["train", "test", "all"], help="the paper's split")
    p.add_argument("--root", help="where to write the rendered root (default: the user cache)")
    p.add_argument("--jobs", type=int, default=0, help="render processes (default: one per CPU, at most 8)")
    p.add_argument("--world", type=int, default=0,
                   help="0: the benchmark's world (default); N >= 1: an extra training world along the same poses, "
                        "camera 0 only, into <root>/worlds/N (for `viobench train --worlds`)")
    p.add_argument("--force", action="store_true", help="re-render even if the cache is complete")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_data_prepare)

    for cmd, func, hlp in (("info", _data_info, "frames, duration, path length, IMU rate and source per sequence"),
                           ("verify", _data_verify, "check checksums and that every file reads")):
        p = dsub.add_parser(cmd, help=hlp)
        p.add_argument("--root", help=root_help)
        p.add_argument("--raw-root", help="a KITTI raw root for IMU (<raw>/2011_09_30/..._extract/oxts/)")
        p.add_argument("--sequences", help="comma-separated names: the embedded dataset's 00..10, or with --root "
                       f"the root's own, e.g. 11 (default: every {'prepared ' if cmd == 'verify' else ''}sequence)")
        if cmd == "verify":
            p.add_argument("--quiet", action="store_true", help="no progress bar")
        p.set_defaults(func=func)

    import importlib

    for module in PLUGGED_COMMANDS:  # each area adds its own subcommands
        importlib.import_module(module).add_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    keep_freed_memory()  # viobench's own process: image-sized buffers are reused, not re-faulted (viobench.malloc)
    try:
        return int(args.func(args) or 0)
    except (ValueError, KeyError, OSError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"viobench: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("viobench: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
