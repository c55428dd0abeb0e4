"""`viobench corruptions ...`: list the corruptions, and preview them on one frame as PNGs.

    viobench corruptions list
    viobench corruptions preview --sequence 04 --frame 100 --out DIR [--severity 3] [--seed 0]

`preview` writes one PNG per corruption (the camera-0 image, plus a strip of the IMU over the last 10 frame
intervals: accel x and gyro z, clean in gray, corrupted in colour, dropped samples in red) and `grid.png`.
Frame omission is forced on for its own panel (else frame 100 is omitted with probability 0.1 only).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

STRIP_H = 120
HISTORY = 10  # frame intervals of IMU shown


def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    tmp = path.with_name(path.name + ".partial.png")
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"{path}: could not write PNG")
    os.replace(tmp, path)


def _episode(seq, corruption, frame, seed, severity, params):
    from viobench.env import make_kitti_env

    env = make_kitti_env(seq, corruption=corruption, seed=seed, severity=severity, corruption_params=params)
    start = max(0, frame - HISTORY)
    obs, info = env.reset(seed=seed, options={"start": start, "stop": frame + 1})
    imu, mask = [], []
    while int(obs["index"]) < frame:
        obs, *_ = env.step(np.zeros(6))
        imu.append(obs["imu"][1:])
        mask.append(obs["imu_mask"][1:])
    z = np.zeros((0, 6), np.float32)
    return obs, info, (np.concatenate(imu) if imu else z), (np.concatenate(mask) if mask else np.zeros(0, np.uint8))


def _strip(width, clean, corr, mask):
    import cv2

    strip = np.full((STRIP_H, width, 3), 255, np.uint8)
    if len(clean) < 2:
        cv2.putText(strip, "no IMU", (10, 60), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 2)
        return strip
    x = np.linspace(10, width - 10, len(clean)).astype(np.int32)
    for ch, (top, colour, label) in {0: (0, (200, 80, 0), "acc x"), 5: (STRIP_H // 2, (0, 140, 0), "gyro z")}.items():
        vals = np.concatenate([clean[:, ch], corr[mask == 1, ch]]) if mask.any() else clean[:, ch]
        lo, hi = float(vals.min()), float(vals.max())
        span = hi - lo if hi > lo else 1.0

        def y(v, top=top, lo=lo, span=span):
            return (top + STRIP_H // 2 - 6 - (v - lo) / span * (STRIP_H // 2 - 12)).astype(np.int32)

        cv2.polylines(strip, [np.stack([x, y(clean[:, ch])], 1)], False, (170, 170, 170), 2)
        keep = mask == 1
        cv2.polylines(strip, [np.stack([x[keep], y(corr[keep, ch])], 1)], False, colour, 1)
        for xi in x[~keep]:
            cv2.line(strip, (int(xi), top + 2), (int(xi), top + 12), (0, 0, 255), 2)
        cv2.putText(strip, label, (12, top + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
    return strip


def _panel(obs, clean_imu, imu, mask, title):
    import cv2

    img = cv2.cvtColor(obs["image"], cv2.COLOR_GRAY2BGR)
    cv2.rectangle(img, (0, 0), (img.shape[1], 30), (255, 255, 255), -1)
    cv2.putText(img, title, (8, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([img, _strip(img.shape[1], clean_imu, imu, mask)])


def preview(seq, frame: int, out: Path, seed: int = 0, severity=None, names=None) -> list[Path]:
    """Write one PNG per corruption of `seq` at `frame`, and grid.png; return the paths."""
    import cv2

    from viobench.corruptions import ALL_ORDER

    if not 0 <= frame < len(seq):
        raise ValueError(f"sequence {seq.name}: frame {frame} out of range 0..{len(seq) - 1}")
    names = list(names or ("none",) + ALL_ORDER + ("all",))
    out.mkdir(parents=True, exist_ok=True)
    _, _, clean_imu, _ = _episode(seq, "none", frame, seed, None, None)
    panels, paths = [], []
    for name in names:
        params = {"frame_omission": {"fraction": 1.0}} if name == "frame_omission" else None
        obs, info, imu, mask = _episode(seq, name, frame, seed, severity, params)
        extra = " (forced on for the preview)" if params else ""
        cs = info["corruptions"]
        if name == "none" or not cs:
            title = "none: standard condition"
        elif len(cs) > 1:
            title = f"{name}: " + "+".join(c["name"] for c in cs)
        else:
            title = f"{name}: " + ", ".join([f"{k}={v}" for k, v in cs[0]["params"].items()
                                             if k not in ("method", "salt_vs_pepper")] + [f"fraction={cs[0]['fraction']:g}"])
        title += f" | seq {seq.name} frame {frame} seed {seed}" + extra
        if int(obs["image_valid"]) == 0 and not params:
            title += " | frame omitted"
        panel = _panel(obs, clean_imu, imu, mask, title)
        path = out / f"{name}.png"
        _write_png(path, panel)
        panels.append(panel)
        paths.append(path)
    cols = 2
    h, w = panels[0].shape[:2]
    blank = np.full_like(panels[0], 255)
    rows = [np.hstack(panels[i:i + cols] + [blank] * (cols - len(panels[i:i + cols])))
            for i in range(0, len(panels), cols)]
    grid = np.vstack(rows)
    grid = cv2.resize(grid, (grid.shape[1] // 2, grid.shape[0] // 2), interpolation=cv2.INTER_AREA)
    gpath = out / "grid.png"
    _write_png(gpath, grid)
    paths.append(gpath)
    return paths


def _preview(args: argparse.Namespace) -> int:
    from viobench.data import open_sequence

    seq = open_sequence(args.sequence, root=args.root, raw_root=args.raw_root)
    names = [n for n in args.corruptions.split(",") if n] if args.corruptions else None
    for p in preview(seq, args.frame, Path(args.out), seed=args.seed, severity=args.severity, names=names):
        print(p)
    return 0


def _list(args: argparse.Namespace) -> int:
    from viobench.corruptions import ALL_ORDER, get_corruption, list_corruptions, make_config

    for name in list_corruptions():
        spec = get_corruption(name)
        cfg = make_config(name)
        ps = ", ".join(f"{k}={v}" for k, v in cfg.params)
        paper = f"paper = level {spec.paper_level}" if spec.paper_level else "not in the paper"
        print(f"{name:<16} {spec.doc}\n{'':<16} default ({paper}): {ps}{', ' if ps else ''}fraction={cfg.fraction:g}")
    print(f"{'all':<16} {' + '.join(ALL_ORDER)}")
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add `corruptions list` and `corruptions preview` to the `viobench` command's subparsers."""
    p = subparsers.add_parser("corruptions", help="list and preview the sensor corruptions")
    sub = p.add_subparsers(dest="corruptions_command", required=True)
    ls = sub.add_parser("list", help="every registered corruption with its default parameters")
    ls.set_defaults(func=_list)
    pv = sub.add_parser("preview", help="write one PNG per corruption of one frame, and a grid")
    pv.add_argument("--sequence", default="04", help="the sequence to draw from (default: 04)")
    pv.add_argument("--frame", type=int, default=100, help="the frame to draw (default: 100)")
    pv.add_argument("--out", required=True, help="output folder")
    pv.add_argument("--root", default=None, help="KITTI odometry root (default: the embedded dataset)")
    pv.add_argument("--raw-root", default=None, help="a KITTI raw root for IMU (with --root)")
    pv.add_argument("--seed", type=int, default=0, help="the corruptions' seed (default: 0)")
    pv.add_argument("--severity", default=None, help="1..5 or 'paper' (default: the paper's setting)")
    pv.add_argument("--corruptions", default=None,
                    help="comma-separated corruption strings (default: none, each built-in, all)")
    pv.set_defaults(func=_preview)
    return p
