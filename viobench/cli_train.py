"""`viobench train` (train one learned model) and `viobench ablation` (train the missing variants, run them
on the test split, write the ablation table). See docs/TRAINING.md.

    viobench train --model M [--recipe cpu|ablation|paper] [--epochs N] [--dataset embedded|kitti --root R]
                   [--device auto|cpu|cuda] [--resume] [--out DIR] [--train-corruption C[,C2...]]
                   [--sequences 00,01,...] [--max-steps N] [--threads N] [--seed S] [--worlds N] [--photometric P]
                   [--speed-balance B] [--image-size HxW] [--ema D] [--no-install] [--quiet]
    viobench ablation [--recipe cpu|ablation|paper] [--epochs N] [--dataset embedded|kitti --root R]
                      [--device auto|cpu|cuda] [--threads N] [--seeds 0,1,2] [--corruption none[,all]]
                      [--corruption-seeds 0[,1,2]] [--raw-root RAW] [--out DIR] [--train-out DIR]
                      [--sequences 04,07,10] [--frames START:STOP] [--jobs N] [--quiet]

torch is imported only when a command runs (building the parser stays light).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from viobench.cli_common import csv_list


def _recipe_choices() -> list[str]:
    from viobench.baselines.training import RECIPES

    return list(RECIPES)


def _train(args: argparse.Namespace) -> int:
    from viobench.baselines import training as T

    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
    summary = T.train(args.model, args.recipe, args.out, dataset=args.dataset, root=args.root, device=args.device,
                      resume=args.resume, epochs=args.epochs, train_corruption=args.train_corruption,
                      sequences=csv_list(args.sequences) or None, max_steps=args.max_steps, progress=not args.quiet,
                      install=not args.no_install, threads=args.threads or None, seed=args.seed,
                      worlds=args.worlds, photometric=args.photometric, speed_balance=args.speed_balance,
                      image_size=_image_size(args.image_size), ema=args.ema)
    if summary["history"]:
        m = summary["history"][-1]["val"]["mean"]
        print(f"{args.model}: epoch {summary['epoch']}, step {summary['step']}; validation ATE "
              f"{m['ate_trans_m']:.3f} m / {m['ate_rot_deg']:.3f} deg, RPE {m['rpe_trans_m']:.4f} m / "
              f"{m['rpe_rot_deg']:.4f} deg")
    if summary["weights"]:
        print(f"weights: {summary['weights']}" + (f" (installed: {summary['installed']})" if summary["installed"] else ""))
    print(f"checkpoint: {summary['checkpoint']} (resume with --resume --out {summary['out']})")
    return 0


def _image_size(text: str | None) -> tuple[int, int] | None:
    """'HxW' -> (H, W), each at least 32 pixels; None stays None."""
    if text is None:
        return None
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"--image-size wants HEIGHTxWIDTH in pixels (e.g. 128x416), got {text!r}")
    h, w = (int(p) for p in parts)
    if h < 32 or w < 32:
        raise ValueError(f"--image-size {text}: height and width must be at least 32 pixels")
    return h, w


def _ablation(args: argparse.Namespace) -> int:
    from viobench.baselines import training as T
    from viobench.baselines.learned import install_weights
    from viobench.grid import LocalExecutor, make_cells, run_grid
    from viobench.report import write_report
    from viobench.tables import to_markdown

    seeds = _int_list(args.seeds, "--seeds")
    corruption_seeds = _int_list(args.corruption_seeds, "--corruption-seeds")
    parent = Path(args.train_out).expanduser() if args.train_out else T.default_out("ablation").parent
    trained = []
    for k in seeds:
        for m in T.ABLATION_MODELS:
            try:
                print(f"{m} (training seed {k}): weights {T.find_weights(m, train_seed=k)} (skipping training)")
                continue
            except T.WeightsNotFound:
                pass
            out = parent / f"{m}.seed{k}"
            summary = T.train(m, args.recipe, out, dataset=args.dataset, root=args.root, device=args.device,
                              epochs=args.epochs, resume=(out / "checkpoint.pt").is_file(), progress=not args.quiet,
                              install=False, threads=args.threads or None, seed=k)
            install_weights(Path(summary["weights"]), m, train_seed=k)
            trained.append(f"{m}.seed{k}")
    seqs = csv_list(args.sequences or "04,07,10")
    cells = []
    for k in seeds:
        cells += make_cells(T.ABLATION_MODELS, csv_list(args.corruption), sequences=seqs, seeds=corruption_seeds,
                            dataset=args.dataset, root=args.root, raw_root=args.raw_root, frames=args.frames,
                            model_config={"train_seed": k},
                            progress=not args.quiet)
    summary = run_grid(cells, args.out, LocalExecutor(args.jobs), progress=not args.quiet)
    for r in summary.failed:
        print(f"failed: {r.cell_id}: {r.status['reason']}", file=sys.stderr)
    rep = write_report(args.out)
    for t in rep.tables:
        if t.name.startswith("ablation"):
            print(to_markdown(t))
    print(f"trained: {', '.join(trained) or 'none'}; report: {Path(args.out) / 'report'}")
    return 1 if summary.failed else 0


def _int_list(text: str, option: str) -> list[int]:
    try:
        out = [int(x) for x in csv_list(text)]
    except ValueError:
        raise ValueError(f"{option} takes comma-separated non-negative integers, got {text!r}") from None
    if not out or any(x < 0 for x in out):
        raise ValueError(f"{option} takes comma-separated non-negative integers, got {text!r}")
    return list(dict.fromkeys(out))


def _add_shared(p: argparse.ArgumentParser, training: str, recipe: str = "cpu") -> None:
    """The options `train` and `ablation` share; `training` says what they train (help text)."""
    p.add_argument("--recipe", choices=_recipe_choices(), default=recipe,
                   help=f"recipe for {training} (default {recipe}): cpu (reduced resolution and frame subsample, "
                        "< 1 h on a 2-core CPU), ablation (shorter, ~8 min a run on one core: the ablation's runs) "
                        "or paper (GPU scale)")
    p.add_argument("--epochs", type=int, default=None, help="override the recipe's epoch count")
    p.add_argument("--dataset", choices=["embedded", "kitti"], default="embedded",
                   help="the embedded rendered dataset (default) or a KITTI odometry root (--root)")
    p.add_argument("--root", default=None, help="KITTI odometry root (with --dataset kitti)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                   help=f"torch device for {training}: auto (cuda when torch sees one, else cpu; default), cpu "
                        "or cuda")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads (default 0: torch's default, every core; training runs one job at a time)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a learned model (proposed, its ablation variants, peers)")
    p.add_argument("--model", required=True,
                   help="proposed, proposed-standard-fusion, proposed-adaptive-fusion, proposed-uncertainty-loss, "
                        "proposed-vision-only, deepvo, selectfusion-soft or selectfusion-hard")
    _add_shared(p, "training the model")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    p.add_argument("--seed", type=int, default=None, help="training seed (default: the recipe's, 0)")
    p.add_argument("--sequences", default=None,
                   help="training sequences, comma-separated (default: the recipe's, the paper's training split "
                        "00,01,02,05,06,08,09); the test split is refused")
    p.add_argument("--max-steps", type=int, default=None,
                   help="stop once the run has made this many optimiser steps in all, a resumed run's earlier steps "
                        "included (a quick check)")
    p.add_argument("--out", default=None, help="run folder (default: ~/.cache/viobench/runs/<model>)")
    p.add_argument("--train-corruption", default=None,
                   help="comma-separated corruption strings, one drawn per training sample "
                        "(e.g. none,imu_noise,blur; default: the recipe's)")
    p.add_argument("--no-install", action="store_true",
                   help="do not copy the final weights into the weights directory")
    p.add_argument("--worlds", type=int, default=None,
                   help="procedural worlds per training sequence (embedded only; default: the recipe's: cpu and "
                        "ablation 2, paper 1): N > 1 also trains on N-1 extra renders of the training poses "
                        "(camera 0, rendered on first use, `viobench data prepare --split train --world K`); "
                        "validation stays on world 0")
    p.add_argument("--photometric", type=float, default=None, metavar="P",
                   help="probability that a training window gets a random gain (0.7-1.3) and gamma (0.74-1.35), "
                        "the same on every frame of the window (default: the recipe's, 0)")
    p.add_argument("--image-size", default=None, metavar="HxW",
                   help="the network's input resolution, e.g. 128x416 (default: the recipe's: cpu and ablation "
                        "96x320, paper 192x640); the runtime model reads it from the weights' config")
    p.add_argument("--speed-balance", type=float, default=None, metavar="B",
                   help="draw the epoch's windows with weight count^-B over 0.25 m/frame bins of their ground-truth "
                        "speed (0 to 1: 0 keeps the split's speeds, evenly spaced; 1 makes every speed bin equally "
                        "likely; default: the recipe's, 0)")
    p.add_argument("--ema", type=float, default=None, metavar="D",
                   help="validate, keep and ship the exponential moving average of the weights over the optimiser "
                        "steps with decay D in (0, 1), e.g. 0.999 (0: the trained weights; default: the recipe's, 0)")
    p.set_defaults(func=_train)

    a = subparsers.add_parser("ablation", help="train the missing ablation variants (every training seed), run "
                                               "them and write the ablation table")
    _add_shared(a, "training the variants without weights", recipe="ablation")
    a.add_argument("--seeds", default="0,1,2",
                   help="training seeds, comma-separated (default 0,1,2): each variant is trained once per seed "
                        "(weights <model>.seed<K>.pt) and the table gives mean ± std over them")
    a.add_argument("--corruption", default="none",
                   help="conditions to run, comma-separated (default none, the paper's Table 3; e.g. none,all)")
    a.add_argument("--corruption-seeds", default="0", help="corruption seeds of every cell (default 0; e.g. 0,1,2)")
    a.add_argument("--raw-root", default=None,
                   help="a KITTI raw root (IMU and its calibration) for the runs (with --dataset kitti)")
    a.add_argument("--out", default="results-ablation", help="results store + report (default ./results-ablation)")
    a.add_argument("--train-out", default=None, help="parent of the training run folders (default: the cache)")
    a.add_argument("--sequences", default=None, help="test sequences (default 04,07,10)")
    a.add_argument("--frames", default=None, help="START:STOP frame range of every cell (quick runs)")
    a.add_argument("--jobs", type=int, default=1, help="worker processes for the runs")
    a.set_defaults(func=_ablation)
