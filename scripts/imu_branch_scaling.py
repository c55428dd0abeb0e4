"""The inertial branch alone (ImuViT + a rotation head) on IMU windows -> inter-frame rotation: the first
release's input scaling against the standardised input with rotation outputs in 0.01 rad, and linear least
squares on the same windows as a reference (the figures in docs/models/proposed.md, "Inertial branch").

    python scripts/imu_branch_scaling.py --steps 2000 --mode scaled     # accel * 0.1, gyro * 2, rad out
    python scripts/imu_branch_scaling.py --steps 2000 --mode standardised
    python scripts/imu_branch_scaling.py --mode lstsq
Data: the embedded sequences 05 and 06 (training split), every frame; first 80 % train, last 20 % test.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from viobench.baselines.proposed_config import ProposedConfig
from viobench.baselines.proposed_model import ImuViT, PoseHead
from viobench.data import open_sequence
from viobench.env import make_kitti_env


def windows(names=("05", "06")):
    """IMU windows, masks and ground-truth rotation vectors of every frame of `names`, through the env."""
    X, M, Y = [], [], []
    for n in names:
        env = make_kitti_env(open_sequence(n), reveal_ground_truth=True)
        env.reset(seed=0)
        while True:
            obs, _, term, trunc, info = env.step(np.zeros(6))
            X.append(np.asarray(obs["imu"], np.float32))
            M.append(np.asarray(obs["imu_mask"], np.float32))
            Y.append(info["gt_relative"][3:])
            if term or trunc:
                break
    return torch.tensor(np.array(X)), torch.tensor(np.array(M)), torch.tensor(np.array(Y), dtype=torch.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("scaled", "standardised", "lstsq"), default="standardised")
    ap.add_argument("--steps", type=int, default=2000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    X, M, Y = windows()
    n = len(X)
    tr, te = np.arange(int(0.8 * n)), np.arange(int(0.8 * n), n)
    if args.mode == "lstsq":
        A = np.c_[(X * M[..., None]).reshape(n, -1).numpy(), np.ones(n)]
        W, *_ = np.linalg.lstsq(A[tr], Y[tr].numpy(), rcond=None)
        err = float(((A[te] @ W - Y[te].numpy()) ** 2).sum(1).mean())
    else:
        torch.manual_seed(0)
        cfg = ProposedConfig()
        vit = ImuViT(cfg)
        head = PoseHead(256, 256, 0.2, rotation_scale=cfg.rotation_scale if args.mode == "standardised" else 1.0)
        if args.mode == "scaled":  # the first release: no centring, accel * 0.1, gyro * 2
            vit.mean.zero_()
            vit.scale.copy_(torch.tensor([0.1] * 3 + [2.0] * 3))
        params = list(vit.parameters()) + list(head.parameters())
        opt = torch.optim.AdamW(params, 3e-4, weight_decay=1e-4)
        t0 = time.perf_counter()
        for step in range(args.steps):
            vit.train(), head.train()
            idx = torch.tensor(np.random.default_rng(step).choice(tr, 64))
            loss = ((head(vit(X[idx], M[idx]))["rotation"] - Y[idx]) ** 2).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        vit.eval(), head.eval()
        with torch.no_grad():
            t = torch.tensor(te)
            err = float(((head(vit(X[t], M[t]))["rotation"] - Y[t]) ** 2).sum(1).mean())
        print(f"# {args.steps} steps, batch 64, AdamW 3e-4, {time.perf_counter() - t0:.0f} s")
    print(f"{args.mode}: {n} windows, test rotation MSE {err:.3g} rad^2 (rms {np.degrees(np.sqrt(err)):.4f} deg)")


if __name__ == "__main__":
    main()
