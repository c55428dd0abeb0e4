"""Losses of the proposed model and the rotation conversions they need (torch).

- `uncertainty_loss`: the paper's L_total,
      L_total = 1/N sum_i [ exp(-s_t,i) ||p_i - p^_i||^2 + exp(-s_r,i) ||e_i - e^_i||^2 + s_t,i + s_r,i ]
  with p the relative translation, e the relative rotation as Euler angles, s_t / s_r the predicted
  (scalar, per sample) log-variances;
- `mse_loss`: the paper's L_pose = 1/N sum ||p - p^||^2 + 1/N sum ||e - e^||^2 (the "MSE" ablation);
- `ProposedLoss`: picks one by `ProposedConfig.loss` and adds the per-branch auxiliary terms.

Euler angles follow scipy.spatial.transform.Rotation's convention exactly (lowercase sequence =
extrinsic, uppercase = intrinsic, angles returned in sequence order, radians); the tests use scipy as
the oracle. Only Tait-Bryan sequences (three distinct axes) are supported. Relative rotations between
10 Hz frames are far from the gimbal lock (middle angle +-90 deg), where scipy and we pick different
(equally valid) angle triples.
"""

from __future__ import annotations

import torch
from torch import nn
from viobench.baselines.proposed_config import EULER_SEQS, ProposedConfig

_AXIS = {"x": 0, "y": 1, "z": 2}


def _parse_seq(seq: str) -> tuple[tuple[int, int, int], bool]:
    if seq not in EULER_SEQS:
        raise ValueError(f"unsupported Euler sequence {seq!r}; Tait-Bryan only: {EULER_SEQS}")
    return tuple(_AXIS[c] for c in seq.lower()), seq.islower()


def _elementary(axis: int, angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == 1:
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def euler_to_matrix(euler: torch.Tensor, seq: str = "xyz") -> torch.Tensor:
    """(..., 3) Euler angles [rad] -> (..., 3, 3) rotation matrices (scipy `from_euler(seq)`)."""
    axes, extrinsic = _parse_seq(seq)
    R = [_elementary(ax, euler[..., n]) for n, ax in enumerate(axes)]
    # extrinsic: R = R3 R2 R1 (first rotation applied first, about fixed axes); intrinsic: R = R1 R2 R3
    return R[2] @ R[1] @ R[0] if extrinsic else R[0] @ R[1] @ R[2]


def matrix_to_euler(R: torch.Tensor, seq: str = "xyz") -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 3) Euler angles [rad] (scipy `as_euler(seq)`)."""
    axes, extrinsic = _parse_seq(seq)
    if not extrinsic:  # intrinsic IJK == extrinsic kji with the angles reversed
        return matrix_to_euler(R, seq[::-1].lower()).flip(-1)
    i, j, k = axes
    sign = 1.0 if (j - i) % 3 == 1 else -1.0  # cyclic (xyz, yzx, zxy) or not
    b = torch.asin(torch.clamp(-sign * R[..., k, i], -1.0, 1.0))
    a = torch.atan2(sign * R[..., k, j], R[..., k, k])
    c = torch.atan2(sign * R[..., j, i], R[..., i, i])
    return torch.stack([a, b, c], dim=-1)


def rotvec_to_matrix(rv: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors [rad] -> (..., 3, 3) (Rodrigues; smooth at zero)."""
    th2 = (rv * rv).sum(-1)
    small = th2 < 1e-8
    th = torch.sqrt(torch.clamp(th2, min=1e-12))
    A = torch.where(small, 1.0 - th2 / 6.0, torch.sin(th) / th)
    B = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(th)) / (th * th))
    x, y, z = rv.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1),
                     torch.stack([-y, x, zero], -1)], dim=-2)
    eye = torch.eye(3, dtype=rv.dtype, device=rv.device).expand(K.shape)
    return eye + A[..., None, None] * K + B[..., None, None] * (K @ K)


def matrix_to_rotvec(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors with angle in [0, pi] (scipy `as_rotvec`)."""
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # four candidate quaternions (x, y, z, w) scaled by 4*|component|; take the best conditioned one
    cands = torch.stack([
        torch.stack([1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0],
                     R[..., 2, 1] - R[..., 1, 2]], -1),
        torch.stack([R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1],
                     R[..., 0, 2] - R[..., 2, 0]], -1),
        torch.stack([R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22,
                     R[..., 1, 0] - R[..., 0, 1]], -1),
        torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1],
                     1 + tr], -1),
    ], dim=-2)  # (..., 4, 4)
    choice = torch.stack([m00, m11, m22, tr], -1).argmax(-1)
    q = torch.gather(cands, -2, choice[..., None, None].expand(*choice.shape, 1, 4)).squeeze(-2)
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    q = torch.where(q[..., 3:4] < 0, -q, q)  # w >= 0 -> angle in [0, pi]
    v, w = q[..., :3], q[..., 3]
    s = torch.linalg.norm(v, dim=-1)
    angle = 2.0 * torch.atan2(s, w)
    scale = torch.where(s < 1e-7, 2.0 / torch.clamp(w, min=1e-12), angle / torch.clamp(s, min=1e-12))
    return v * scale[..., None]


def rotvec_to_euler(rv: torch.Tensor, seq: str = "xyz") -> torch.Tensor:
    return matrix_to_euler(rotvec_to_matrix(rv), seq)


def euler_to_rotvec(euler: torch.Tensor, seq: str = "xyz") -> torch.Tensor:
    return matrix_to_rotvec(euler_to_matrix(euler, seq))


def pose_vec_to_target(pose: torch.Tensor, seq: str = "xyz") -> tuple[torch.Tensor, torch.Tensor]:
    """An env relative pose (..., 6) = translation [m] + rotation vector [rad] -> (translation, Euler)."""
    return pose[..., :3], rotvec_to_euler(pose[..., 3:6], seq)


def prediction_to_pose_vec(translation: torch.Tensor, euler: torch.Tensor, seq: str = "xyz") -> torch.Tensor:
    """The model's (translation, Euler) -> the env's 6-vector (translation + rotation vector)."""
    return torch.cat([translation, euler_to_rotvec(euler, seq)], dim=-1)


def _per_sample(x: torch.Tensor, n: int, what: str) -> torch.Tensor:
    if x.numel() != n:
        raise ValueError(f"{what} must hold one value a sample (shape (B,) or (B, 1)), got {tuple(x.shape)}")
    return x.reshape(n)


def pose_errors(t_pred, r_pred, t_true, r_true) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample squared errors ||p - p^||^2 and ||e - e^||^2, each (B,)."""
    return ((t_pred - t_true) ** 2).sum(-1), ((r_pred - r_true) ** 2).sum(-1)


def mse_loss(t_pred, r_pred, t_true, r_true) -> torch.Tensor:
    """The paper's L_pose = L_pose,trans + L_pose,rot (means over samples of squared L2 norms)."""
    lt, lr = pose_errors(t_pred, r_pred, t_true, r_true)
    return lt.mean() + lr.mean()


def uncertainty_loss(t_pred, r_pred, s_t, s_r, t_true, r_true) -> torch.Tensor:
    """The paper's L_total (see the module docstring); s_t, s_r: (B,) or (B, 1) log-variances."""
    lt, lr = pose_errors(t_pred, r_pred, t_true, r_true)
    n = lt.shape[0]
    s_t, s_r = _per_sample(s_t, n, "s_t"), _per_sample(s_r, n, "s_r")
    return (torch.exp(-s_t) * lt + torch.exp(-s_r) * lr + s_t + s_r).mean()


class ProposedLoss(nn.Module):
    """The training loss of a `ProposedNet` configured by `ProposedConfig`.

    forward(outputs, translation, euler) -> (loss, parts): `outputs` is `ProposedNet.forward`'s dict,
    the targets are (B, 3) translations [m] and (B, 3) Euler angles [rad] in `config.euler_seq`.
    loss = main + branch_loss_weight * (imu + visual) where main is L_total ("uncertainty") or L_pose
    ("mse") on the fused prediction and the branch terms (adaptive fusion only) are L_total on each
    branch's auxiliary head, whatever `config.loss` is: they are what gives the branch log-variances
    that guide the gate their meaning (with "mse" the ablation changes the fused output's loss only).
    `parts` holds detached scalars for logging.
    """

    def __init__(self, config: ProposedConfig | None = None):
        super().__init__()
        self.config = config or ProposedConfig()

    def _one(self, out: dict, t_true, r_true, kind: str | None = None) -> torch.Tensor:
        if (kind or self.config.loss) == "mse":
            return mse_loss(out["translation"], out["rotation"], t_true, r_true)
        return uncertainty_loss(out["translation"], out["rotation"], out["s_t"], out["s_r"], t_true, r_true)

    def forward(self, outputs: dict, translation: torch.Tensor, euler: torch.Tensor):
        main = self._one(outputs, translation, euler)
        lt, lr = pose_errors(outputs["translation"], outputs["rotation"], translation, euler)
        parts = {"main": main.detach(), "trans_sq": lt.mean().detach(), "rot_sq": lr.mean().detach()}
        loss = main
        w = self.config.branch_loss_weight
        for name, out in (outputs.get("branches") or {}).items():
            term = self._one(out, translation, euler, "uncertainty")
            parts[f"branch_{name}"] = term.detach()
            if w:
                loss = loss + w * term
        parts["total"] = loss.detach()
        return loss, parts
