"""The proposed model's network (Alaba and Motai, "Uncertainty-Aware Adaptive Sensor Fusion"), in torch.

Parts, following the paper's Method section (docs/models/proposed.md gives every choice the paper leaves
open, and why):

- `MultiscaleCNN`: the visual branch, FlowNet-inspired, on two stacked consecutive gray frames: nine
  stages, kernels 7x7 -> 5x5 -> 3x3, stride 2 on the first six; stages are plain convs, `MultiscaleBlock`s
  (parallel 7x7 / 5x5 / 3x3 depthwise-separable convolutions, concatenated) or `ResidualBlock`s (two 3x3
  conv + ReLU with a skip connection);
- `ImuViT`: the inertial branch, a ViT over the IMU window between the frames: sample tokens, a class
  token, learned positions, pre-norm encoder blocks with multi-head scaled dot-product attention written
  out as the paper's Eq. 1 (`MultiHeadSelfAttention`), padding / dropped samples masked out of the keys;
- `PoseHead`: relative translation (3), rotation as Euler angles (3) and the scalar log-variances s_t, s_r
  the uncertainty-aware loss needs (aleatoric uncertainty); per-branch copies give the branch
  uncertainties s_imu, s_visual;
- `ConcreteGate` / `AdaptiveFusion`: a per-feature Concrete (relaxed Bernoulli) mask w in [0, 1], its
  logits from both features plus an uncertainty term k (s_visual - s_imu), temperature annealed during
  training, and f = w * f_imu + (1 - w) * f_visual;
- `ProposedNet(config)`: the whole network; `mc_predict` adds the epistemic uncertainty (MC dropout).

Only this module (and proposed_loss) imports torch; `viobench.baselines` itself never does.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from viobench.baselines.proposed_config import ProposedConfig

__all__ = ["DepthwiseSeparableConv", "MultiscaleBlock", "ResidualBlock", "MultiscaleCNN",
           "MultiHeadSelfAttention", "ImuViT", "PoseHead", "ConcreteGate", "AdaptiveFusion", "ProposedNet",
           "count_parameters"]


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _conv(cin: int, cout: int, k: int, stride: int, bn: bool, groups: int = 1) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=not bn)]
    if bn:
        layers.append(nn.BatchNorm2d(cout))
    layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


# ------------------------------------------------------------------------------ visual branch
class DepthwiseSeparableConv(nn.Module):
    """A k x k depthwise convolution (stride s) then a 1 x 1 pointwise one, each + BN + ReLU."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, bn: bool = True):
        super().__init__()
        self.depthwise = _conv(cin, cin, kernel, stride, bn, groups=cin)
        self.pointwise = _conv(cin, cout, 1, 1, bn)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pointwise(self.depthwise(x))


class MultiscaleBlock(nn.Module):
    """Parallel depthwise-separable convolutions (7x7, 5x5, 3x3 by default), outputs concatenated.

    The `cout` channels are split over the branches (the remainder to the first)."""

    def __init__(self, cin: int, cout: int, stride: int = 1, kernels: tuple[int, ...] = (7, 5, 3),
                 bn: bool = True):
        super().__init__()
        n = len(kernels)
        if cout < n:
            raise ValueError(f"a multiscale block needs at least {n} output channels, got {cout}")
        widths = [cout // n + (1 if i < cout % n else 0) for i in range(n)]
        self.branches = nn.ModuleList(DepthwiseSeparableConv(cin, w, k, stride, bn)
                                      for w, k in zip(widths, kernels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([b(x) for b in self.branches], dim=1)


class ResidualBlock(nn.Module):
    """Two k x k convolutions (3x3 by default), each + BN + ReLU, plus the input (skip connection).

    With a stride or a change of width the skip is a 1x1 projection (+ BN)."""

    def __init__(self, cin: int, cout: int, stride: int = 1, kernel: int = 3, bn: bool = True):
        super().__init__()
        self.conv1 = _conv(cin, cout, kernel, stride, bn)
        self.conv2 = _conv(cout, cout, kernel, 1, bn)
        if stride == 1 and cin == cout:
            self.skip: nn.Module = nn.Identity()
        else:
            layers: list[nn.Module] = [nn.Conv2d(cin, cout, 1, stride, bias=not bn)]
            if bn:
                layers.append(nn.BatchNorm2d(cout))
            self.skip = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(self.conv1(x)) + self.skip(x)


class MultiscaleCNN(nn.Module):
    """The visual branch: (B, 2, H, W) normalised frame pair -> (B, feature_dim) feature (`coord_channels`:
    the pixel coordinates enter as two more channels, so the trunk can tell where in the image a motion is)."""

    def __init__(self, cfg: ProposedConfig):
        super().__init__()
        stages: list[nn.Module] = []
        self.coords = bool(getattr(cfg, "coord_channels", False))
        cin = 4 if self.coords else 2
        for cout, k, s, kind in zip(cfg.cnn_channels, cfg.cnn_kernels, cfg.cnn_strides, cfg.cnn_blocks):
            if kind == "conv":
                stages.append(_conv(cin, cout, k, s, cfg.batch_norm))
            elif kind == "multiscale":
                stages.append(MultiscaleBlock(cin, cout, s, cfg.multiscale_kernels, cfg.batch_norm))
            else:
                stages.append(ResidualBlock(cin, cout, s, k, cfg.batch_norm))
            cin = cout
        self.stages = nn.Sequential(*stages)
        self.pool = nn.AdaptiveAvgPool2d(cfg.visual_pool)
        self.project = nn.Sequential(nn.Flatten(), nn.Linear(cin * cfg.visual_pool[0] * cfg.visual_pool[1],
                                                             cfg.feature_dim),
                                     nn.ReLU(inplace=True), nn.Dropout(cfg.dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.coords:  # CoordConv: each pixel's column and row in [-1, 1] as two more input channels
            B, _, H, W = x.shape
            gy, gx = torch.meshgrid(torch.linspace(-1.0, 1.0, H, device=x.device, dtype=x.dtype),
                                    torch.linspace(-1.0, 1.0, W, device=x.device, dtype=x.dtype), indexing="ij")
            x = torch.cat([x, torch.stack([gx, gy]).expand(B, 2, H, W)], dim=1)
        return self.project(self.pool(self.stages(x)))


# ----------------------------------------------------------------------------- inertial branch
class MultiHeadSelfAttention(nn.Module):
    """Eq. 1 per head, softmax(Q_i K_i^T / sqrt(d_k)) V_i, heads concatenated then projected.

    `key_mask` (B, T) bool: True for tokens that may be attended to."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads, self.d_k = heads, dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        B, T, D = x.shape
        q, k, v = self.qkv(x).reshape(B, T, 3, self.heads, self.d_k).permute(2, 0, 3, 1, 4)
        scores = torch.matmul(q, k.transpose(-2, -1)) / math.sqrt(self.d_k)  # (B, h, T, T)
        if key_mask is not None:
            scores = scores.masked_fill(~key_mask[:, None, None, :], float("-inf"))
        attn = torch.softmax(scores, dim=-1)
        out = torch.matmul(attn, v).transpose(1, 2).reshape(B, T, D)  # concatenate the heads
        return self.proj(out)


class _EncoderBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = MultiHeadSelfAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(round(dim * mlp_ratio))
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        x = x + self.drop(self.attn(self.norm1(x), key_mask))
        return x + self.drop(self.mlp(self.norm2(x)))


class ImuViT(nn.Module):
    """The inertial branch: IMU window (B, K, 6) + mask (B, K) -> (B, feature_dim) feature.

    Each token embeds `imu_patch` consecutive samples (scaled accel, gyro) and their validity flags, so
    a dropped sample is told apart from a true zero; tokens without a valid sample are masked out of
    the attention keys; the class token (always valid) carries the window's feature."""

    def __init__(self, cfg: ProposedConfig):
        super().__init__()
        self.cfg = cfg
        c, p, d = cfg.imu_channels, cfg.imu_patch, cfg.vit_dim
        self.register_buffer("mean", torch.tensor(cfg.imu_mean, dtype=torch.float32), persistent=False)
        self.register_buffer("scale", 1.0 / torch.tensor(cfg.imu_std, dtype=torch.float32), persistent=False)
        self.embed = nn.Linear(p * (c + 1), d)
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        self.pos = nn.Parameter(torch.zeros(1, cfg.imu_tokens + 1, d))
        nn.init.trunc_normal_(self.pos, std=0.02)
        nn.init.trunc_normal_(self.cls, std=0.02)
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(_EncoderBlock(d, cfg.vit_heads, cfg.vit_mlp_ratio, cfg.dropout)
                                    for _ in range(cfg.vit_depth))
        self.norm = nn.LayerNorm(d)
        self.project = nn.Sequential(nn.Linear(d, cfg.feature_dim), nn.ReLU(inplace=True), nn.Dropout(cfg.dropout))

    def forward(self, imu: torch.Tensor, imu_mask: torch.Tensor | None = None) -> torch.Tensor:
        B, K, C = imu.shape
        p, T = self.cfg.imu_patch, self.cfg.imu_tokens
        mask = torch.ones(B, K, dtype=imu.dtype, device=imu.device) if imu_mask is None else imu_mask.to(imu.dtype)
        x = (imu - self.mean) * self.scale * mask[..., None]  # standardised; dropped / padded samples exactly zero
        x = torch.cat([x, mask[..., None]], dim=-1)
        if T * p > K:
            x = F.pad(x, (0, 0, 0, T * p - K))
            mask = F.pad(mask, (0, T * p - K))
        tokens = self.embed(x.reshape(B, T, p * (C + 1)))
        key_mask = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=imu.device),
                              mask.reshape(B, T, p).amax(-1) > 0], dim=1)
        h = self.drop(torch.cat([self.cls.expand(B, -1, -1), tokens], dim=1) + self.pos)
        for blk in self.blocks:
            h = blk(h, key_mask)
        return self.project(self.norm(h[:, 0]))


# ------------------------------------------------------------------------------- pose heads
class PoseHead(nn.Module):
    """Feature -> translation (B, 3), rotation (B, 3) Euler angles, log-variances s_t, s_r (B, 1).

    Two MLPs (translation and rotation), each giving its 3 values and one log-variance. The
    log-variances are softly bounded, s = b tanh(raw / b). The rotation MLP's output is in units of
    `rotation_scale` rad. The last layers start small, so a fresh network predicts ~zero motion with s ~ 0."""

    def __init__(self, in_dim: int, hidden: int, dropout: float, logvar_bound: float = 10.0,
                 rotation_scale: float = 1.0):
        super().__init__()
        self.bound, self.rotation_scale = float(logvar_bound), float(rotation_scale)
        self.trans = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                   nn.Linear(hidden, 4))
        self.rot = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(hidden, 4))
        for head in (self.trans, self.rot):
            nn.init.normal_(head[-1].weight, std=1e-3)
            nn.init.zeros_(head[-1].bias)

    def _s(self, raw: torch.Tensor) -> torch.Tensor:
        return self.bound * torch.tanh(raw / self.bound)

    def forward(self, f: torch.Tensor) -> dict[str, torch.Tensor]:
        t, r = self.trans(f), self.rot(f)
        return {"translation": t[:, :3], "rotation": r[:, :3] * self.rotation_scale, "s_t": self._s(t[:, 3:]),
                "s_r": self._s(r[:, 3:])}


def _branch_logvar(out: dict[str, torch.Tensor]) -> torch.Tensor:
    """One scalar log-variance for a branch: log of the mean of exp(s_t) and exp(s_r), (B, 1)."""
    return torch.logsumexp(torch.cat([out["s_t"], out["s_r"]], dim=1), dim=1, keepdim=True) - math.log(2.0)


# ----------------------------------------------------------------------------------- fusion
class ConcreteGate(nn.Module):
    """Concrete (Gumbel-softmax relaxed Bernoulli) mask from logits, with a temperature buffer.

    Sampling (training, or `noise_at_eval`): w = sigmoid((logit + log u - log(1 - u)) / tau), u ~ U(0, 1);
    otherwise the noise-free w = sigmoid(logit / tau). As tau -> 0 both tend to {0, 1}."""

    def __init__(self, tau: float = 1.0, noise_at_eval: bool = False, eps: float = 1e-6):
        super().__init__()
        self.register_buffer("temperature", torch.tensor(float(tau)))
        self.noise_at_eval, self.eps = noise_at_eval, eps

    def set_temperature(self, tau: float) -> None:
        if not tau > 0:
            raise ValueError(f"temperature must be positive, got {tau}")
        self.temperature.fill_(float(tau))

    def forward(self, logits: torch.Tensor, sample: bool | None = None) -> torch.Tensor:
        if sample is None:
            sample = self.training or self.noise_at_eval
        if sample:
            u = torch.rand_like(logits).clamp(self.eps, 1.0 - self.eps)
            logits = logits + torch.log(u) - torch.log1p(-u)
        return torch.sigmoid(logits / self.temperature)


class AdaptiveFusion(nn.Module):
    """f = w * f_imu + (1 - w) * f_visual with w the Concrete gate's per-feature mask.

    Gate logits: an MLP of [f_imu, f_visual] plus k (s_visual - s_imu), k = softplus(raw) > 0: the more
    uncertain the visual branch relative to the inertial one, the more weight the IMU features get."""

    def __init__(self, cfg: ProposedConfig):
        super().__init__()
        D = cfg.feature_dim
        self.logits = nn.Sequential(nn.Linear(2 * D, cfg.gate_hidden), nn.ReLU(inplace=True),
                                    nn.Linear(cfg.gate_hidden, D))
        raw = math.log(math.expm1(cfg.gate_uncertainty_scale_init))
        if cfg.gate_uncertainty_learnable:
            self.raw_scale = nn.Parameter(torch.tensor(raw))
        else:
            self.register_buffer("raw_scale", torch.tensor(raw))
        self.detach_uncertainty = cfg.gate_detach_uncertainty
        self.gate = ConcreteGate(cfg.tau_start, cfg.gate_noise_at_eval)

    @property
    def uncertainty_scale(self) -> torch.Tensor:
        return F.softplus(self.raw_scale)

    def forward(self, f_imu, f_visual, s_imu, s_visual) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if self.detach_uncertainty:
            s_imu, s_visual = s_imu.detach(), s_visual.detach()
        logits = self.logits(torch.cat([f_imu, f_visual], dim=1)) + self.uncertainty_scale * (s_visual - s_imu)
        w = self.gate(logits)
        return w * f_imu + (1.0 - w) * f_visual, w, logits


# ------------------------------------------------------------------------------ the network
class ProposedNet(nn.Module):
    """The proposed network. forward(images (B, 2, H, W) float in [0, 1], imu (B, K, 6), imu_mask (B, K))
    -> dict:

      translation (B, 3) [m], rotation (B, 3) Euler angles [rad] (`config.euler_seq`), s_t, s_r (B, 1)
      log-variances; features (B, F) the fused (or concatenated / visual) feature; f_visual, f_imu;
      gate, gate_logits (B, D) (adaptive only, else None); s_imu, s_visual (B, 1) branch log-variances
      and branches {"imu": ..., "visual": ...} their auxiliary head outputs (adaptive only).

    `config.fusion == "vision_only"` builds no inertial branch: imu and imu_mask are ignored (may be None).
    """

    def __init__(self, config: ProposedConfig | None = None):
        super().__init__()
        cfg = self.config = config or ProposedConfig()
        D = cfg.feature_dim
        self.visual = MultiscaleCNN(cfg)
        self.imu = ImuViT(cfg) if cfg.uses_imu else None
        self.fusion: AdaptiveFusion | None = None
        self.branch_heads: nn.ModuleDict | None = None
        if cfg.fusion == "adaptive":
            self.fusion = AdaptiveFusion(cfg)
            self.branch_heads = nn.ModuleDict({
                "imu": PoseHead(D, cfg.branch_head_hidden, cfg.dropout, cfg.logvar_bound, cfg.rotation_scale),
                "visual": PoseHead(D, cfg.branch_head_hidden, cfg.dropout, cfg.logvar_bound, cfg.rotation_scale)})
        in_dim = 2 * D if cfg.fusion == "concat" else D
        self.head = PoseHead(in_dim, cfg.head_hidden, cfg.dropout, cfg.logvar_bound, cfg.rotation_scale)

    # -- temperature ------------------------------------------------------------------------
    @property
    def temperature(self) -> float | None:
        return None if self.fusion is None else float(self.fusion.gate.temperature)

    def set_temperature(self, tau: float) -> None:
        if self.fusion is not None:
            self.fusion.gate.set_temperature(tau)

    def anneal(self, step: int) -> float:
        """Set the gate temperature for optimiser step `step` (`config.temperature`); returns it."""
        tau = self.config.temperature(step)
        self.set_temperature(tau)
        return tau

    # -- forward ----------------------------------------------------------------------------
    def forward(self, images: torch.Tensor, imu: torch.Tensor | None = None,
                imu_mask: torch.Tensor | None = None, repeat: int = 1) -> dict:
        """`repeat` > 1 (batched MC dropout): every output row is repeated `repeat` times (rows
        b * repeat ... b * repeat + repeat - 1 belong to input b). The visual trunk (conv stages + pooling,
        which hold no dropout) runs once per input and its pooled features are repeated, so in eval mode
        with dropout on this equals `repeat` independent passes at a fraction of the cost."""
        cfg = self.config
        if images.dim() != 4 or images.shape[1] != 2:
            raise ValueError(f"images must be (B, 2, H, W) (previous frame, current frame), got {tuple(images.shape)}")
        x = (images - cfg.image_mean) / cfg.image_std
        if repeat > 1:
            trunk = self.visual.pool(self.visual.stages(x)).repeat_interleave(repeat, dim=0)
            f_vis = self.visual.project(trunk)
            if imu is not None:
                imu = imu.repeat_interleave(repeat, dim=0)
            if imu_mask is not None:
                imu_mask = imu_mask.repeat_interleave(repeat, dim=0)
        else:
            f_vis = self.visual(x)
        out: dict = {"f_visual": f_vis, "f_imu": None, "gate": None, "gate_logits": None,
                     "s_imu": None, "s_visual": None, "branches": None}
        if self.imu is None:
            fused = f_vis
        else:
            if imu is None:
                raise ValueError(f"fusion={cfg.fusion!r} needs the IMU window (B, K, 6)")
            f_imu = self.imu(imu, imu_mask)
            out["f_imu"] = f_imu
            if self.fusion is None:
                fused = torch.cat([f_imu, f_vis], dim=1)
            else:
                branches = {"imu": self.branch_heads["imu"](f_imu), "visual": self.branch_heads["visual"](f_vis)}
                s_imu, s_vis = _branch_logvar(branches["imu"]), _branch_logvar(branches["visual"])
                fused, w, logits = self.fusion(f_imu, f_vis, s_imu, s_vis)
                out.update(gate=w, gate_logits=logits, s_imu=s_imu, s_visual=s_vis, branches=branches)
        out["features"] = fused
        out.update(self.head(fused))
        return out

    # -- epistemic uncertainty ----------------------------------------------------------------
    @staticmethod
    def _mean_var(xs: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.stack(xs)
        d = x - x[0]  # shifted: identical samples give a variance of exactly 0
        md = d.mean(0)
        return x[0] + md, ((d - md) ** 2).mean(0)

    @torch.no_grad()
    def mc_predict(self, images: torch.Tensor, imu: torch.Tensor | None = None,
                   imu_mask: torch.Tensor | None = None, samples: int | None = None,
                   dropout: bool = True) -> dict:
        """`samples` passes (default `config.mc_samples`) with dropout on (MC dropout) and BatchNorm in eval.

        Returns translation, rotation (B, 3) means; translation_var, rotation_var (B, 3) their epistemic
        variances; s_t, s_r (B, 1) mean log-variances and aleatoric_translation_var,
        aleatoric_rotation_var (B, 3) = mean exp(s) / 3 (s models the squared norm of the 3-vector error,
        so exp(s)/3 is each component's variance); gate (B, D) mean (adaptive only); s_imu, s_visual (B, 1)
        and epistemic_imu, epistemic_visual (B, 1): the mean variance of each branch head's 6 outputs
        (adaptive only). With `dropout=False` (or config.dropout = 0) every pass is identical and the
        epistemic variances are exactly 0. The module's train/eval modes are restored afterwards."""
        n = int(samples if samples is not None else self.config.mc_samples)
        if n < 1:
            raise ValueError("samples must be >= 1")
        modes = {m: m.training for m in self.modules()}
        try:
            self.eval()
            if dropout:
                for m in self.modules():
                    if isinstance(m, nn.Dropout):
                        m.train()
            outs = [self(images, imu, imu_mask) for _ in range(n)]
        finally:
            for m, mode in modes.items():
                m.training = mode
        res: dict = {"samples": n}
        for key in ("translation", "rotation"):
            res[key], res[f"{key}_var"] = self._mean_var([o[key] for o in outs])
        for key, name in (("s_t", "translation"), ("s_r", "rotation")):
            res[key] = torch.stack([o[key] for o in outs]).mean(0)
            res[f"aleatoric_{name}_var"] = (torch.stack([o[key] for o in outs]).exp().mean(0) / 3.0).expand(-1, 3)
        if outs[0]["gate"] is not None:
            res["gate"] = torch.stack([o["gate"] for o in outs]).mean(0)
            for b in ("imu", "visual"):
                res[f"s_{b}"] = torch.stack([o[f"s_{b}"] for o in outs]).mean(0)
                six = [torch.cat([o["branches"][b]["translation"], o["branches"][b]["rotation"]], 1) for o in outs]
                res[f"epistemic_{b}"] = self._mean_var(six)[1].mean(1, keepdim=True)
        else:
            res["gate"] = None
        return res
