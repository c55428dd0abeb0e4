"""The learned peers' runtime model (`deepvo`, `selectfusion-soft`, `selectfusion-hard`): trained weights, the
last frames and IMU windows, one pose a frame. The networks and their configs are `learned_peers`'."""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from viobench.baselines.learned_peers import PEER_MODELS, _PeerBase


class PeerVio:
    """Runtime model of a learned peer: keeps the last `seq_len` frames (and IMU windows), runs the network
    over them from a zero LSTM state and reports the last pair's pose (no covariance).

    Config: `weights` (path; default: the weights lookup of `viobench.baselines.training.find_weights`),
    `device` ("cpu"), `threads` (torch threads, default 1 as for `proposed`; 0 leaves torch's setting),
    `train_seed` (None: the installed or shipped weights; K: `<model>.seed<K>.pt`)."""

    def __init__(self, model: str = "deepvo", weights: str | None = None, device: str = "cpu",
                 threads: int | None = 1, train_seed: int | None = None):
        from viobench.baselines.learned import find_weights

        if model not in PEER_MODELS:
            raise ValueError(f"unknown peer {model!r}; one of {sorted(PEER_MODELS)}")
        self.model_name = model
        self.weights_path = find_weights(model, weights, None if train_seed is None else int(train_seed))
        self.device, self.threads = device, threads
        self.net: _PeerBase | None = None

    def reset(self, info, seed: int) -> None:
        from viobench.baselines.learned import load_weights, prepare_image

        if self.threads:
            torch.set_num_threads(int(self.threads))
        if self.net is None:
            self.net, self.meta = load_weights(self.weights_path, self.model_name, device=self.device)
            self.net.eval()
        cfg = self.net.config
        if cfg.uses_imu and not info.has_imu:
            raise ValueError(f"{self.model_name} needs IMU, which sequence {info.name} does not have")
        self._prep = prepare_image
        self.size = (cfg.image_width, cfg.image_height)
        self.frames: deque = deque(maxlen=cfg.seq_len + 1)
        self.imus: deque = deque(maxlen=cfg.seq_len)
        torch.manual_seed(int(seed))

    @torch.no_grad()
    def step(self, obs: dict):
        from viobench.baselines.proposed_loss import prediction_to_pose_vec

        from viobench.model_api import Estimate

        img = self._prep(obs["image"], self.size)
        self.frames.append(img)
        first = len(self.frames) == 1
        if first:
            return Estimate(np.zeros(6), None)
        self.imus.append((np.asarray(obs["imu"], np.float32), np.asarray(obs["imu_mask"], np.float32)))
        dev = self.device
        images = torch.from_numpy(np.stack(self.frames))[None].to(dev)
        imu = torch.from_numpy(np.stack([a for a, _ in self.imus]))[None].to(dev)
        mask = torch.from_numpy(np.stack([m for _, m in self.imus]))[None].to(dev)
        out = self.net(images, imu, mask)
        pose = prediction_to_pose_vec(out["translation"][0, -1].double(), out["rotation"][0, -1].double(),
                                      self.net.config.euler_seq)
        return Estimate(pose.cpu().numpy(), None)

    def diagnostics(self) -> dict:
        """The weights this episode used (stored in the record's `diagnostics`)."""
        from viobench.baselines.learned import weights_provenance

        return weights_provenance(self.meta) if self.net is not None else {}
