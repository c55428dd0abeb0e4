"""Cached-frame read speed: decoded uint8 memory map vs PNG decoding, at native resolution, one core.

Usage: python benchmarks/bench_read.py [--sequence 04] [--root R] [--repeats 3]
Prepares the embedded sequence first if the cache lacks it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine, one_core  # noqa: E402

one_core()

import cv2  # noqa: E402

from viobench.data import cache, open_sequence  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", default="04")
    ap.add_argument("--root", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    root = Path(args.root) if args.root else cache.default_root()
    if not cache.is_prepared(root, args.sequence):
        cache.prepare_sequence(args.sequence, root)
    seq = open_sequence(args.sequence, root=root)
    n = len(seq)
    pngs = [str(root / "sequences" / args.sequence / "image_0" / f"{k:06d}.png") for k in range(n)]
    print(f"machine: {machine()}")
    print(f"sequence {args.sequence}: {n} frames, {seq.image_size[0]}x{seq.image_size[1]}")
    best_mm = best_png = 0.0
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        acc = 0
        for k in range(n):
            acc += int(seq.image(k, 0)[0, 0])
        best_mm = max(best_mm, n / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        for p in pngs:
            acc += int(cv2.imread(p, cv2.IMREAD_GRAYSCALE)[0, 0])
        best_png = max(best_png, n / (time.perf_counter() - t0))
    print(f"cached-frame read (Sequence.image, decoded memmap): {best_mm:.0f} frames/s")
    print(f"PNG decode (cv2.imread, same frames):                {best_png:.0f} frames/s")
    print(f"ratio: {best_mm / best_png:.1f}x")


if __name__ == "__main__":
    main()
