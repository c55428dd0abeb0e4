"""Frames per second of a batch-capable model's inference at batch sizes 1, 8, 32 (`viobench.tasks`).

Usage: python benchmarks/bench_batched_inference.py [--model NAME] [--batches 1,8,32] [--frames 0:20]
                                                    [--device cpu|cuda] [--root R --sequence S]

Runs any registered model that supports batching (`reset_batch`/`step_batch`, see `viobench.registry`):
B cells (seeds 0..B-1 of `--corruption`, default none, on one sequence slice) through
`viobench.runner.run_cells`, i.e. the runner's own batched path (B envs stepped in lockstep, one
`step_batch` call a frame in the model's worker process). Reports model frames/s (frames / time inside
`step_batch`) and end-to-end frames/s (frames / wall time of the batch: the worker's start, env and scoring
included). At batch 1 the model's plain `step` is called, as for any single cell.

Without `--model` it runs `bench-batch-cnn`, registered here: a small torch CNN (two strided convolutions
and a linear head on the 4x-downsampled image) whose batched call is one forward pass, on `--device`
(torch's CPU build here; `cuda` on a GPU box). When the proposed model registers with batching, pass
`--model proposed`. Data: `tests/data/kitti_mini` sequence 06 by default (51 frames of 1226x370).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine  # noqa: E402

import numpy as np  # noqa: E402

from viobench.registry import get_model_entry, register_model  # noqa: E402
from viobench.runner import make_cells, run_cells  # noqa: E402
from viobench.tasks import supports_batching  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MINI = ROOT / "tests" / "data" / "kitti_mini"


@register_model("bench-batch-cnn", override=True, device="cpu")
class BatchCNN:
    """A small torch CNN on the downsampled image (benchmark model; untrained)."""

    def __init__(self, device: str = "cpu"):
        import torch

        torch.manual_seed(0)
        self.torch, self.device = torch, torch.device(device)
        nn = torch.nn
        self.net = nn.Sequential(nn.Conv2d(2, 16, 5, stride=2), nn.ReLU(), nn.Conv2d(16, 32, 5, stride=2), nn.ReLU(),
                                 nn.AdaptiveAvgPool2d((4, 8)), nn.Flatten(), nn.Linear(32 * 32, 6)).to(self.device).eval()

    def reset_batch(self, infos, seeds):
        self.prev = [None] * len(infos)

    def step_batch(self, observations):
        torch = self.torch
        act = [i for i, o in enumerate(observations) if o is not None]
        imgs = np.stack([observations[i]["image"][::4, ::4] for i in act]).astype(np.float32) / 255.0
        prev = np.stack([imgs[j] if self.prev[i] is None else self.prev[i] for j, i in enumerate(act)])
        for j, i in enumerate(act):
            self.prev[i] = imgs[j]
        x = torch.from_numpy(np.stack([prev, imgs], axis=1)).to(self.device)
        with torch.inference_mode():
            y = (self.net(x) * 0.01).double().cpu().numpy()
        out: list = [None] * len(observations)
        for j, i in enumerate(act):
            out[i] = y[j] + np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        return out

    def reset(self, info, seed):
        self.reset_batch([info], [seed])

    def step(self, obs):
        return self.step_batch([obs])[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="bench-batch-cnn")
    ap.add_argument("--batches", default="1,8,32")
    ap.add_argument("--frames", default="0:20")
    ap.add_argument("--corruption", default="none")
    ap.add_argument("--device", default=None, help="passed as the model's `device` config when given")
    ap.add_argument("--root", default=None, help="a KITTI root (default: tests/data/kitti_mini)")
    ap.add_argument("--sequence", default="06")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    args = ap.parse_args()
    try:
        import torch

        torch.set_num_threads(args.threads)
    except ImportError:
        pass
    entry = get_model_entry(args.model)
    if not supports_batching(entry.factory):
        sys.exit(f"model {args.model!r} does not support batching (no reset_batch/step_batch)")
    cfg = {} if args.device is None else {"device": args.device}
    print(f"# {machine()}")
    print(f"# model {args.model} {cfg or ''}; sequence {args.sequence} frames {args.frames}; corruption {args.corruption}")
    print(f"{'batch':>5} {'frames':>7} {'model_fps':>10} {'e2e_fps':>9} {'ms/frame':>9}")
    for b in [int(x) for x in args.batches.split(",")]:
        cells = make_cells([args.model], [args.corruption], sequences=[args.sequence], seeds=list(range(b)),
                           dataset="kitti", root=args.root or MINI, frames=args.frames, model_config=cfg,
                           progress=False)
        run_cells(cells[:1])  # warm-up (imports, first reads)
        t0 = time.perf_counter()
        recs = run_cells(cells)
        wall = time.perf_counter() - t0
        bad = [r.reason for r in recs if not r.ok]
        if bad:
            sys.exit(f"batch {b}: {bad[0]}")
        frames = sum(r.timing["frames"] for r in recs)
        model_s = sum(r.timing["ms_per_frame"] * r.timing["frames"] for r in recs) / 1e3
        print(f"{b:>5} {frames:>7} {frames / model_s:>10.1f} {frames / wall:>9.1f} {model_s / frames * 1e3:>9.2f}")


if __name__ == "__main__":
    main()
