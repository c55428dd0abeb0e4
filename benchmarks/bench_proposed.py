"""The proposed network's size and speed: parameters, MACs (ptflops) and CPU ms/frame on one thread.

Usage: python benchmarks/bench_proposed.py [--variant all] [--sizes 96x320,376x1241] [--repeats 5]
                                           [--batches 1,8] [--device cpu] [--json out.json]

- parameters: `count_parameters` (every trainable and frozen tensor of the module tree);
- MACs: ptflops 0.7 (`get_model_complexity_info`, pytorch backend; conv, linear, norm, activation,
  pooling and the attention matmuls), one frame pair + one 11-sample IMU window, per input size (H x W).
  ptflops counts multiply-accumulates; most papers, very likely this one too, quote that figure as
  "GFLOPs". We print both MACs and 2 x MACs;
- ms/frame: eval mode, no_grad, one forward pass (no MC dropout) on random inputs, the best of
  --repeats timed runs after two warm-ups, divided by the batch size; torch.set_num_threads(1) on CPU.
The paper's figures (6.983 M parameters, 1.587 GFLOPs, 6.432 ms/frame on an A100) are printed beside ours.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine, one_core  # noqa: E402

one_core()

import torch  # noqa: E402

from viobench.baselines.proposed_config import ProposedConfig  # noqa: E402
from viobench.baselines.proposed_model import ProposedNet, count_parameters  # noqa: E402

PAPER = {"params_M": 6.983, "GFLOPs": 1.587, "ms_per_frame_A100": 6.432}


class _Pose(torch.nn.Module):
    """ptflops wants one tensor out; the network's dict holds many."""

    def __init__(self, net: ProposedNet):
        super().__init__()
        self.net = net

    def forward(self, images, imu, imu_mask):
        return self.net(images, imu, imu_mask)["translation"]


def macs(net: ProposedNet, h: int, w: int) -> int:
    from ptflops import get_model_complexity_info

    def inputs(_res):
        return {"images": torch.rand(1, 2, h, w), "imu": torch.randn(1, 11, 6), "imu_mask": torch.ones(1, 11)}

    with contextlib.redirect_stdout(sys.stderr):  # ptflops prints a batch-size warning
        m, _ = get_model_complexity_info(_Pose(net), (2, h, w), as_strings=False, print_per_layer_stat=False,
                                         input_constructor=inputs, backend="pytorch", ost=sys.stderr)
    return int(m)


def ms_per_frame(net: ProposedNet, h: int, w: int, batch: int, repeats: int, device: str) -> float:
    images = torch.rand(batch, 2, h, w, device=device)
    imu = torch.randn(batch, 11, 6, device=device)
    mask = torch.ones(batch, 11, device=device)
    best = float("inf")
    with torch.no_grad():
        for k in range(repeats + 2):
            if device != "cpu":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            net(images, imu, mask)
            if device != "cpu":
                torch.cuda.synchronize()
            if k >= 2:
                best = min(best, time.perf_counter() - t0)
    return 1000.0 * best / batch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="all", help="an ABLATION_VARIANTS name (default: all, the full model)")
    ap.add_argument("--sizes", default="96x320,376x1241", help="input sizes HxW, comma separated")
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-timing", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.device == "cpu":
        torch.set_num_threads(1)
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")]
    batches = [int(b) for b in args.batches.split(",")]
    cfg = ProposedConfig().variant(args.variant)
    torch.manual_seed(0)
    net = ProposedNet(cfg).eval()
    n = count_parameters(net)
    print(f"# {machine()}; torch {torch.__version__}; threads {torch.get_num_threads()}; device {args.device}")
    print(f"variant {args.variant}: {n:,} parameters ({n / 1e6:.3f} M; paper {PAPER['params_M']} M, "
          f"{100 * (n / 1e6 - PAPER['params_M']) / PAPER['params_M']:+.1f} %)")
    record = {"variant": args.variant, "params": n, "paper": PAPER, "sizes": {}}
    for h, w in sizes:
        m = macs(net, h, w)
        row = {"GMACs": m / 1e9, "GFLOPs_2x": 2 * m / 1e9}
        line = (f"{h}x{w}: {m / 1e9:.3f} GMACs ({2 * m / 1e9:.3f} GFLOPs as 2 x MACs; paper 1.587 'GFLOPs', "
                f"MACs {100 * (m / 1e9 - PAPER['GFLOPs']) / PAPER['GFLOPs']:+.1f} %)")
        if not args.no_timing:
            dev_net = net.to(args.device)
            for b in batches:
                row[f"ms_per_frame_b{b}"] = ms_per_frame(dev_net, h, w, b, args.repeats, args.device)
                line += f"; batch {b}: {row[f'ms_per_frame_b{b}']:.2f} ms/frame"
            net = net.to("cpu")
        record["sizes"][f"{h}x{w}"] = row
        print(line, flush=True)
    if args.json:
        args.json.write_text(json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
