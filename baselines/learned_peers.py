"""Learned peers of the proposed model: `deepvo` and `selectfusion-soft` / `selectfusion-hard` (torch).

- `deepvo`: Wang et al., "DeepVO: Towards End-to-End Visual Odometry with Deep Recurrent Convolutional
  Neural Networks" (ICRA 2017), scaled down for CPUs: a CNN on two stacked consecutive frames, a
  two-layer LSTM over the frame pairs, a linear regressor to the relative pose (translation + Euler
  angles), loss ||p - p^||^2 + kappa ||e - e^||^2, DeepVO's form. Vision only. kappa = 1000 here, not
  DeepVO's 100: with 100 neither peer learned rotation at all on our data (train ||e - e^||^2 stayed at
  3.36e-4 rad^2, the targets' own mean square, for all 8 epochs of the CPU recipe, validation RPE-rot
  0.87 deg = zero rotation), because the rotation term was ~1 % of the loss; 1000 makes the two terms
  about equal at the start (mean ||p||^2 ~ 0.4 m^2 and ||e||^2 ~ 3.4e-4 rad^2 per pair).
- `selectfusion-soft` / `selectfusion-hard`: Chen et al., "Selective Sensor Fusion for Neural
  Visual-Inertial Odometry" (CVPR 2019): visual features (the same CNN) and inertial features (a two-layer
  bidirectional LSTM over the IMU window) are concatenated and masked, soft: a sigmoid mask
  m = sigmoid(W [a_v, a_i] + b); hard: a per-feature keep/drop mask drawn with the Gumbel-softmax trick
  (straight-through, temperature annealed; at evaluation the deterministic argmax), then the same LSTM
  and regressor and loss as DeepVO.

What is reused, and why (docs/TRAINING.md): both peers use the proposed model's visual encoder
(`viobench.baselines.proposed_model.MultiscaleCNN`, FlowNet-inspired like the FlowNetS encoders the two
papers use, but ~6x smaller) so that on this benchmark the peers differ from the proposed model in the
temporal / fusion part only, and so that they train on a CPU. SelectFusion's inertial encoder is its own
(the paper's bi-LSTM), not the proposed ViT. The LSTMs are 2 x 256 (DeepVO: 2 x 1000).

Temporal context: the networks run over windows of `seq_len` consecutive frame pairs from a zero LSTM
state, in training and at test time alike (`PeerVio` keeps the last `seq_len` pairs' features and reports
the window's last output), so a test sequence of any length sees exactly the training distribution.

The runtime models (`PeerVio`) report no covariance: neither paper predicts one. They have no filter and no
notion of an omitted frame: an omitted image reaches the network as the env gives it (all zeros).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from viobench.baselines.proposed_config import IMU_MEAN, IMU_STD, ProposedConfig
from viobench.baselines.proposed_model import MultiscaleCNN

__all__ = ["PEER_MODELS", "DeepVONet", "PeerConfig", "SelectFusionNet", "build_peer", "peer_loss"]

KINDS = ("deepvo", "selectfusion")
MASKS = ("none", "soft", "hard")
# registered name -> (kind, mask)
PEER_MODELS = {"deepvo": ("deepvo", "none"), "selectfusion-soft": ("selectfusion", "soft"),
               "selectfusion-hard": ("selectfusion", "hard")}


@dataclass(frozen=True)
class PeerConfig:
    kind: str = "deepvo"
    mask: str = "none"  # selectfusion: "soft" or "hard"
    image_height: int = 96
    image_width: int = 320
    image_mean: float = 0.35
    image_std: float = 0.30
    seq_len: int = 3  # frame pairs per window (training and inference)
    feature_dim: int = 256  # visual (and inertial) feature width
    imu_hidden: int = 64  # SelectFusion's bi-LSTM: 2 layers, 2 x 64 -> feature_dim
    imu_mean: tuple[float, ...] = IMU_MEAN  # standardisation as in ProposedConfig (training-split statistics)
    imu_std: tuple[float, ...] = IMU_STD
    lstm_hidden: int = 256
    lstm_layers: int = 2
    dropout: float = 0.2
    rot_weight: float = 1000.0  # DeepVO's kappa (its paper: 100; see the module docstring)
    euler_seq: str = "xyz"
    rotation_scale: float = 0.01  # rad per unit of the rotation output, as in ProposedConfig
    tau_start: float = 1.0  # hard mask: Gumbel-softmax temperature, annealed as in ProposedConfig
    tau_min: float = 0.5
    tau_anneal_rate: float = 1e-4
    name: str = "deepvo"

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.mask not in MASKS or (self.kind == "selectfusion") == (self.mask == "none"):
            raise ValueError(f"mask {self.mask!r} does not fit kind {self.kind!r} (deepvo: none; selectfusion: soft|hard)")
        if self.seq_len < 1:
            raise ValueError("seq_len must be >= 1")
        for f in ("imu_mean", "imu_std"):
            object.__setattr__(self, f, tuple(float(v) for v in getattr(self, f)))
        if len(self.imu_mean) != 6 or len(self.imu_std) != 6 or min(self.imu_std) <= 0:
            raise ValueError("imu_mean and imu_std need 6 values each, std > 0")

    @property
    def uses_imu(self) -> bool:
        return self.kind == "selectfusion"

    def temperature(self, step: int) -> float:
        return max(self.tau_min, self.tau_start * float(np.exp(-self.tau_anneal_rate * max(int(step), 0))))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PeerConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown PeerConfig field(s): {sorted(unknown)}")
        return cls(**d)

    @classmethod
    def for_model(cls, name: str, **overrides: Any) -> PeerConfig:
        kind, mask = PEER_MODELS[name]
        return cls(kind=kind, mask=mask, name=name, **overrides)


def _visual_encoder(cfg: PeerConfig) -> MultiscaleCNN:
    return MultiscaleCNN(ProposedConfig(image_height=cfg.image_height, image_width=cfg.image_width,
                                        feature_dim=cfg.feature_dim, dropout=cfg.dropout))


class _PeerBase(nn.Module):
    """images (B, L+1, H, W) in [0, 1] -> per pair: translation (B, L, 3), rotation (B, L, 3) Euler."""

    def __init__(self, cfg: PeerConfig, in_dim: int):
        super().__init__()
        self.config = cfg
        self.visual = _visual_encoder(cfg)
        self.lstm = nn.LSTM(in_dim, cfg.lstm_hidden, cfg.lstm_layers, batch_first=True,
                            dropout=cfg.dropout if cfg.lstm_layers > 1 else 0.0)
        self.drop = nn.Dropout(cfg.dropout)
        self.out = nn.Linear(cfg.lstm_hidden, 6)
        nn.init.normal_(self.out.weight, std=1e-3)
        nn.init.zeros_(self.out.bias)

    def anneal(self, step: int) -> float | None:
        return None

    def visual_features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, L+1, H, W) -> (B, L, feature_dim): the CNN on each consecutive pair."""
        if images.dim() != 4 or images.shape[1] < 2:
            raise ValueError(f"images must be (B, L+1, H, W) with L >= 1, got {tuple(images.shape)}")
        B, L1, H, W = images.shape
        x = (images - self.config.image_mean) / self.config.image_std
        pairs = torch.stack([x[:, :-1], x[:, 1:]], dim=2).reshape(B * (L1 - 1), 2, H, W)
        return self.visual(pairs).reshape(B, L1 - 1, -1)

    def features(self, images, imu=None, imu_mask=None) -> torch.Tensor:
        raise NotImplementedError

    def head(self, feats: torch.Tensor) -> dict[str, torch.Tensor]:
        h, _ = self.lstm(feats)
        y = self.out(self.drop(h))
        return {"translation": y[..., :3], "rotation": y[..., 3:] * self.config.rotation_scale}

    def forward(self, images, imu=None, imu_mask=None) -> dict[str, torch.Tensor]:
        return self.head(self.features(images, imu, imu_mask))


class DeepVONet(_PeerBase):
    def __init__(self, cfg: PeerConfig):
        super().__init__(cfg, cfg.feature_dim)

    def features(self, images, imu=None, imu_mask=None):
        return self.visual_features(images)


class ImuBiLSTM(nn.Module):
    """SelectFusion's inertial encoder: (N, K, 6) + mask (N, K) -> (N, feature_dim), a 2-layer bi-LSTM."""

    def __init__(self, cfg: PeerConfig):
        super().__init__()
        self.register_buffer("mean", torch.tensor(cfg.imu_mean, dtype=torch.float32), persistent=False)
        self.register_buffer("scale", 1.0 / torch.tensor(cfg.imu_std, dtype=torch.float32), persistent=False)
        self.lstm = nn.LSTM(7, cfg.imu_hidden, 2, batch_first=True, bidirectional=True)
        self.project = nn.Sequential(nn.Linear(2 * cfg.imu_hidden, cfg.feature_dim), nn.ReLU(inplace=True),
                                     nn.Dropout(cfg.dropout))

    def forward(self, imu: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        m = mask.to(imu.dtype)[..., None]
        h, _ = self.lstm(torch.cat([(imu - self.mean) * self.scale * m, m], dim=-1))
        H = h.shape[-1] // 2
        return self.project(torch.cat([h[:, -1, :H], h[:, 0, H:]], dim=-1))  # forward end, backward end


class SelectFusionNet(_PeerBase):
    def __init__(self, cfg: PeerConfig):
        super().__init__(cfg, 2 * cfg.feature_dim)
        D = 2 * cfg.feature_dim
        self.imu = ImuBiLSTM(cfg)
        self.mask_logits = nn.Linear(D, D if cfg.mask == "soft" else 2 * D)
        self.register_buffer("temperature", torch.tensor(float(cfg.tau_start)))

    def anneal(self, step: int) -> float | None:
        if self.config.mask != "hard":
            return None
        tau = self.config.temperature(step)
        self.temperature.fill_(tau)
        return tau

    def mask(self, a: torch.Tensor) -> torch.Tensor:
        logits = self.mask_logits(a)
        if self.config.mask == "soft":
            return torch.sigmoid(logits)
        logits = logits.reshape(*a.shape, 2)  # (keep, drop) per feature
        if self.training:
            return F.gumbel_softmax(logits, tau=float(self.temperature), hard=True, dim=-1)[..., 0]
        return (logits[..., 0] >= logits[..., 1]).to(a.dtype)

    def features(self, images, imu=None, imu_mask=None):
        if imu is None:
            raise ValueError("selectfusion needs the IMU windows (B, L, K, 6)")
        a_v = self.visual_features(images)
        B, L = a_v.shape[:2]
        mask = torch.ones(imu.shape[:-1], dtype=imu.dtype, device=imu.device) if imu_mask is None else imu_mask
        a_i = self.imu(imu.reshape(B * L, *imu.shape[2:]), mask.reshape(B * L, -1)).reshape(B, L, -1)
        a = torch.cat([a_v, a_i], dim=-1)
        return a * self.mask(a)


def build_peer(cfg: PeerConfig) -> _PeerBase:
    return DeepVONet(cfg) if cfg.kind == "deepvo" else SelectFusionNet(cfg)


def peer_loss(out: dict, translation: torch.Tensor, euler: torch.Tensor, rot_weight: float):
    """DeepVO's loss, mean over samples and window steps: ||p - p^||^2 + kappa ||e - e^||^2."""
    lt = ((out["translation"] - translation) ** 2).sum(-1).mean()
    lr = ((out["rotation"] - euler) ** 2).sum(-1).mean()
    loss = lt + rot_weight * lr
    return loss, {"total": loss.detach(), "trans_sq": lt.detach(), "rot_sq": lr.detach()}
