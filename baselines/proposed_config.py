"""Configuration of the proposed model (Alaba and Motai, "Uncertainty-Aware Adaptive Sensor Fusion").

`ProposedConfig` is a frozen dataclass holding every architectural and loss choice with its default.
Where the paper is silent the default is ours; docs/models/proposed.md gives each choice and its reason.
This module imports no torch, so configurations can be built, compared and serialised without it.

`ABLATION_VARIANTS` maps the paper's Table 3 rows (and our gate-free vision-only model) to the config
overrides that build them; `ProposedConfig.variant(name)` applies one.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

FUSIONS = ("adaptive", "concat", "vision_only")
LOSSES = ("uncertainty", "mse")
# Mean and standard deviation of the 100 Hz IMU over the training split (00, 01, 02, 05, 06, 08, 09; 198,207
# samples; accel x y z [m/s^2], gyro x y z [rad/s], IMU frame), the inputs' standardisation.
IMU_MEAN = (-0.0690, 0.0809, 9.7919, 0.0001, 0.0005, -0.0057)
IMU_STD = (1.0072, 1.1724, 0.3959, 0.0236, 0.0269, 0.1692)
BLOCKS = ("conv", "multiscale", "residual")
EULER_SEQS = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx", "XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


@dataclass(frozen=True)
class ProposedConfig:
    # ---- input -------------------------------------------------------------------------------
    # CPU recipe resolution (height, width): KITTI's ~3.3:1 aspect ratio; the runner resizes the
    # gray 1241x376 (or so) frames to it. The paper does not state its resolution.
    image_height: int = 96
    image_width: int = 320
    # images enter as float in [0, 1]; normalised as (x - mean) / std inside the model
    image_mean: float = 0.35
    image_std: float = 0.30

    # ---- visual branch: the multiscale CNN (FlowNet-inspired, nine stages) ---------------------
    # One entry per stage. kernels 7 -> 5 -> 3 and stride 2 on the first six (the paper); each
    # stage is a plain conv, a multiscale block or a residual block (ours).
    cnn_channels: tuple[int, ...] = (24, 64, 128, 160, 256, 256, 256, 256, 288)
    cnn_kernels: tuple[int, ...] = (7, 5, 5, 3, 3, 3, 3, 3, 3)
    cnn_strides: tuple[int, ...] = (2, 2, 2, 2, 2, 2, 1, 1, 1)
    cnn_blocks: tuple[str, ...] = ("conv", "multiscale", "multiscale", "conv", "conv", "conv",
                                   "residual", "residual", "residual")
    multiscale_kernels: tuple[int, ...] = (7, 5, 3)  # the paper's parallel 7x7, 5x5, 3x3
    batch_norm: bool = True
    visual_pool: tuple[int, int] = (2, 4)  # adaptive average pool before the projection (H, W)
    # CoordConv input (ours): the pixel column and row, in [-1, 1], as two more input channels. A ground
    # point's depth is fixed by its image row (camera height), so the same flow means another speed in
    # another row; a translation-equivariant trunk pooled to 2 x 4 sees the row only coarsely.
    coord_channels: bool = False

    # ---- inertial branch: the ViT over the IMU window ------------------------------------------
    imu_window: int = 11  # 100 Hz samples between 10 Hz frames, both ends (viobench.env.IMU_WINDOW)
    imu_channels: int = 6  # accel xyz [m/s^2], gyro xyz [rad/s], IMU frame
    imu_patch: int = 1  # samples per token; the window is zero padded up to a multiple
    # per-channel standardisation (x - mean) / std, the statistics of the training split's IMU
    imu_mean: tuple[float, ...] = IMU_MEAN
    imu_std: tuple[float, ...] = IMU_STD
    vit_dim: int = 128
    vit_depth: int = 4
    vit_heads: int = 4
    vit_mlp_ratio: float = 4.0

    # ---- features, uncertainty, fusion ----------------------------------------------------------
    feature_dim: int = 256  # both branches project to it: f = w * f_imu + (1 - w) * f_visual
    dropout: float = 0.2  # MC-dropout rate (branch projections, ViT, heads)
    mc_samples: int = 20  # default number of MC-dropout passes in mc_predict
    fusion: str = "adaptive"  # "adaptive" (Concrete gate), "concat" (standard), "vision_only"
    gate_hidden: int = 256
    # gate logit += k * (s_visual - s_imu), k = softplus(raw) > 0, raw learnable from k_init
    gate_uncertainty_scale_init: float = 1.0
    gate_uncertainty_learnable: bool = True
    gate_noise_at_eval: bool = False  # eval: noise-free sigmoid(logit / tau)
    gate_detach_uncertainty: bool = True  # the gate reads s_imu / s_visual but sends them no gradient
    # temperature annealing tau(step) = max(tau_min, tau_start * exp(-tau_anneal_rate * step))
    tau_start: float = 1.0
    tau_min: float = 0.1
    tau_anneal_rate: float = 1e-4

    # ---- pose heads ----------------------------------------------------------------------------
    head_hidden: int = 256
    branch_head_hidden: int = 128  # the per-branch auxiliary pose + log-variance heads (adaptive only)
    logvar_bound: float = 10.0  # s = bound * tanh(raw / bound): soft bound, never a dead gradient
    euler_seq: str = "xyz"  # scipy convention (lowercase extrinsic); rotation output and targets
    rotation_scale: float = 0.01  # rad per unit of the rotation heads' output (inter-frame rotations ~0.016 rad rms)

    # ---- loss ----------------------------------------------------------------------------------
    loss: str = "uncertainty"  # "uncertainty" (paper's L_total) or "mse" (paper's L_pose)
    branch_loss_weight: float = 0.5  # auxiliary per-branch pose losses (adaptive fusion only)

    # ---- bookkeeping -----------------------------------------------------------------------------
    name: str = "proposed"

    def __post_init__(self):
        for f in ("cnn_channels", "cnn_kernels", "cnn_strides", "cnn_blocks", "multiscale_kernels",
                  "visual_pool", "imu_mean", "imu_std"):
            v = getattr(self, f)
            if isinstance(v, list):
                object.__setattr__(self, f, tuple(v))
        n = len(self.cnn_channels)
        if not (len(self.cnn_kernels) == len(self.cnn_strides) == len(self.cnn_blocks) == n):
            raise ValueError("cnn_channels, cnn_kernels, cnn_strides and cnn_blocks must have one entry a stage")
        if bad := [b for b in self.cnn_blocks if b not in BLOCKS]:
            raise ValueError(f"unknown cnn block(s) {bad}; choose from {BLOCKS}")
        if self.cnn_blocks[0] != "conv":
            raise ValueError("the first stage must be a plain conv (it sees the 2-channel image pair)")
        if len(self.imu_mean) != self.imu_channels or len(self.imu_std) != self.imu_channels or min(self.imu_std) <= 0:
            raise ValueError(f"imu_mean and imu_std need {self.imu_channels} values each, std > 0")
        if self.rotation_scale <= 0:
            raise ValueError("rotation_scale must be positive")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.euler_seq not in EULER_SEQS:
            raise ValueError(f"euler_seq must be a Tait-Bryan sequence in scipy notation, got {self.euler_seq!r}")
        if self.vit_dim % self.vit_heads:
            raise ValueError("vit_dim must be divisible by vit_heads")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError("dropout must be in [0, 1)")
        if not (0 < self.tau_min <= self.tau_start) or self.tau_anneal_rate < 0:
            raise ValueError("need 0 < tau_min <= tau_start and tau_anneal_rate >= 0")
        if self.image_height < 1 or self.image_width < 1 or self.imu_patch < 1 or self.mc_samples < 1:
            raise ValueError("image size, imu_patch and mc_samples must be positive")

    @property
    def uses_imu(self) -> bool:
        return self.fusion != "vision_only"

    @property
    def imu_tokens(self) -> int:
        return math.ceil(self.imu_window / self.imu_patch)

    def temperature(self, step: int) -> float:
        """The Concrete gate's temperature after `step` optimiser steps (monotone non-increasing)."""
        return max(self.tau_min, self.tau_start * math.exp(-self.tau_anneal_rate * max(int(step), 0)))

    def replace(self, **changes: Any) -> "ProposedConfig":
        return dataclasses.replace(self, **changes)

    def variant(self, name: str) -> "ProposedConfig":
        """This config with one of the `ABLATION_VARIANTS` applied (its name set too)."""
        if name not in ABLATION_VARIANTS:
            raise KeyError(f"unknown variant {name!r}; choose from {sorted(ABLATION_VARIANTS)}")
        return self.replace(name=name, **ABLATION_VARIANTS[name])

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ProposedConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown ProposedConfig field(s): {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


# Table 3 of the paper. Its rows are cumulative descriptions; we read them as:
#   Standard Fusion        concatenated features, MSE pose loss
#   Adaptive Fusion        Concrete-gate fusion, MSE pose loss
#   Uncertainty-Aware Loss concatenated features, uncertainty-aware loss
#   Vision Only            no inertial branch (so no gate), uncertainty-aware loss
#   All                    gate fusion and uncertainty-aware loss (the full model, the default)
ABLATION_VARIANTS: dict[str, dict[str, Any]] = {
    "standard_fusion": {"fusion": "concat", "loss": "mse"},
    "adaptive_fusion": {"fusion": "adaptive", "loss": "mse"},
    "uncertainty_loss": {"fusion": "concat", "loss": "uncertainty"},
    "vision_only": {"fusion": "vision_only", "loss": "uncertainty"},
    "all": {"fusion": "adaptive", "loss": "uncertainty"},
}
