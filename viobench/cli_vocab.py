"""`viobench vocab build` (a DBoW2 ORB vocabulary for ORB-SLAM3, built from training frames, never downloaded)
and `viobench vocab info` (its manifest). See `viobench.baselines.orb_vocab` and `orb_vocab_build`.

    viobench vocab build [--split train | --sequences 00,06] [--root DIR] [--stride N] [--k 10] [--levels 5]
                         [--max-descriptors N] [--seed 0] [--features N] [--iterations N] [--out PATH]
                         [--force] [--quiet]
    viobench vocab info [PATH]

Test-split sequences (04, 07, 10) are refused. Bad input exits 2 (through `viobench.cli.main`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _build(args: argparse.Namespace) -> int:
    from viobench.baselines import orb_vocab_build as B

    given = {"stride": args.stride, "k": args.k, "L": args.levels, "seed": args.seed, "iterations": args.iterations,
             "n_features": args.features, "max_descriptors": args.max_descriptors}
    cfg = B.resolve_config(args.sequences, args.split, args.root, **{k: v for k, v in given.items() if v is not None})
    r = B.build(cfg, args.out, force=args.force, progress=not args.quiet)
    m = r.manifest
    print(f"vocabulary: {r.path}" + (" (already built; --force rebuilds)" if r.reused else ""))
    print(f"manifest: {r.manifest_path}")
    frames = ", ".join(f"{s}: {n}" for s, n in m["frames"].items())
    print(f"frames: {m['images']} ({frames}; stride {m['stride']}) from "
          f"{'the embedded dataset' if m['root'] is None else m['root']}")
    print(f"descriptors: {m['descriptors_used']} clustered of {m['descriptors']} extracted")
    print(f"words: {r.words} ({r.nodes} nodes, k={m['k']}, L={m['L']}), {m['size_bytes'] / 1e6:.1f} MB")
    sec = m["seconds"]
    print(f"seconds: {r.seconds:.1f} (frames {sec['frames_total']:.1f}: world {sec['world']:.1f}, images "
          f"{sec['images']:.1f}, ORB {sec['orb']:.1f}; k-means + weights {sec['kmeans_and_weights']:.1f}; "
          f"write {sec['write']:.1f})")
    return 0


def _info(args: argparse.Namespace) -> int:
    from viobench.baselines import orb_vocab_build as B
    from viobench.data.cache import sha256_file

    if args.path is None:
        cfg = B.default_config()
        path = B.vocab_dir() / f"{cfg.name}.txt"
        if not path.is_file():
            print(f"viobench: no default vocabulary yet ({path}); build it with `viobench vocab build`",
                  file=sys.stderr)
            return 1
    else:
        path = Path(args.path).expanduser()
        if path.suffix == ".json":
            path = path.with_suffix(".txt")
    mpath = B.manifest_path(path)
    if not mpath.is_file():
        raise FileNotFoundError(f"{mpath}: no such manifest (was {path} built by `viobench vocab build`?)")
    m = B.read_manifest(mpath)
    if m is None:
        raise ValueError(f"{mpath}: not a viobench vocabulary manifest (unreadable JSON)")
    print(f"vocabulary: {path}")
    for key in sorted(m):
        v = m[key]
        print(f"{key}: {v if isinstance(v, (str, int, float)) else json.dumps(v)}")
    if not path.is_file():
        print(f"check: {path} is missing")
        return 1
    ok = sha256_file(path) == m.get("sha256")
    print("check: the file's sha256 matches the manifest" if ok else
          "check: the file's sha256 DIFFERS from the manifest (rebuild with `viobench vocab build --force`)")
    return 0 if ok else 1


def add_parser(subparsers) -> None:
    """Add `vocab build` and `vocab info` to the `viobench` command's subparsers (defaults: orb_vocab's)."""
    vocab = subparsers.add_parser("vocab", help="build and describe the DBoW2 ORB vocabulary ORB-SLAM3 loads")
    vsub = vocab.add_subparsers(dest="vocab_command", required=True)

    b = vsub.add_parser("build", help="build a vocabulary from training frames (k-means in Hamming space, TF-IDF)")
    g = b.add_mutually_exclusive_group()
    g.add_argument("--split", default=None, help="the paper's split to use: only 'train' (the default) is allowed")
    g.add_argument("--sequences", default=None,
                   help="comma-separated training sequences, e.g. 00,06 (test sequences 04,07,10 are refused)")
    b.add_argument("--root", default=None,
                   help="a KITTI odometry root: read its sequences/NN/image_0/*.png (default: render the embedded dataset)")
    b.add_argument("--stride", type=int, default=None,
                   help="use every N-th left frame (default 20: 997 frames of the train split)")
    b.add_argument("--k", type=int, default=None, help="branching factor, 1..20 (default 10)")
    b.add_argument("--levels", type=int, default=None, help="depth L of the tree, 1..10 (default 5)")
    b.add_argument("--max-descriptors", type=int, default=None,
                   help="cluster at most N descriptors, a seeded sample (default 300000; 0: all)")
    b.add_argument("--seed", type=int, default=None, help="seed of the sample and of k-means++ (default 0)")
    b.add_argument("--features", type=int, default=None, help="ORB features per frame (default 1000)")
    b.add_argument("--iterations", type=int, default=None, help="k-means rounds per node at most (default 10)")
    b.add_argument("--out", default=None,
                   help="write the vocabulary here (a .txt; its manifest goes beside it as .json; "
                        "default: <cache>/vocab/<name>.txt, <cache> = $VIOBENCH_CACHE or ~/.cache/viobench)")
    b.add_argument("--force", action="store_true", help="rebuild even if a current vocabulary exists")
    b.add_argument("--quiet", action="store_true", help="no progress bars")
    b.set_defaults(func=_build)

    i = vsub.add_parser("info", help="print a vocabulary's manifest and check the file against it")
    i.add_argument("path", nargs="?", default=None,
                   help="the vocabulary .txt (or its .json manifest; default: the default vocabulary)")
    i.set_defaults(func=_info)
