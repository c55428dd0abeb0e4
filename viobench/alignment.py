"""Trajectory alignment before absolute-error metrics: Umeyama SE(3)/Sim(3), origin, or none.

Poses are (N, 4, 4) stacks, `T_world_cam`. An alignment is a similarity `S = [s R | t]` applied on the left
of the estimate's positions and rotations, following the conventions of evo (the project's test oracle):

- ``"se3"`` (default): Umeyama least squares on the positions, rotation and translation, scale fixed to 1;
  ``p' = R p + t`` and ``R_est' = R R_est``.
- ``"sim3"``: the same with scale: ``p' = s R p + t``; rotations as for ``se3`` (scale acts on positions only).
- ``"origin"``: the rigid motion that puts the estimate's first pose onto the reference's first pose,
  ``A = G_0 P_0^-1``, applied as ``P_k' = A P_k``.
- ``"none"``: the estimate as it is.

Umeyama: S. Umeyama, "Least-squares estimation of transformation parameters between two point patterns",
IEEE PAMI 13(4), 1991 (eqs. 34-43).

Conditioning (`conditioning`): a fit on positions cannot see a rotation about the axis the positions lie
along. On a near-straight trajectory (KITTI 04) the se3/sim3 rotation about the direction of travel is then
picked by noise, and so is the ATE rotation error after it. The figure recorded for every alignment is the
singular values s1 >= s2 >= s3 of the (N, 3) matrix of centred ground-truth positions and the ratio s2/s1;
below `CONDITIONING_THRESHOLD` a positional alignment (se3, sim3) is ill-conditioned (docs/REPORTS.md gives
the values of 00-10 the threshold was chosen from).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from viobench.geometry import invert

ALIGNMENTS: tuple[str, ...] = ("se3", "sim3", "origin", "none")
POSITIONAL: tuple[str, ...] = ("se3", "sim3")  # the alignments fitted on positions (Umeyama)
# s2/s1 below this: the positions are too close to a line for a positional fit to fix the rotation about it.
# KITTI 00-10 ground truth: 04 0.0019; every other sequence 0.050 (01) or more (docs/REPORTS.md).
CONDITIONING_THRESHOLD = 0.01


@dataclass(frozen=True)
class Alignment:
    """The alignment that was applied: its method, rotation (3x3), translation (3) and scale."""

    method: str
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    def matrix(self) -> np.ndarray:
        """The similarity as a 4x4 matrix ``[s R | t]``."""
        S = np.eye(4)
        S[:3, :3] = self.scale * np.asarray(self.rotation)
        S[:3, 3] = self.translation
        return S

    def apply(self, poses: np.ndarray) -> np.ndarray:
        """The aligned copy of a pose stack: ``p' = s R p + t``, ``R' = R R_k``."""
        poses = np.asarray(poses, dtype=float)
        R = np.asarray(self.rotation, dtype=float)
        out = np.empty_like(poses)
        out[:, :3, :3] = np.einsum("ij,njk->nik", R, poses[:, :3, :3])
        out[:, :3, 3] = self.scale * (poses[:, :3, 3] @ R.T) + self.translation
        out[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
        return out

    def describe(self) -> dict:
        """A JSON-ready summary (plain floats and lists)."""
        return {"method": self.method, "scale": float(self.scale),
                "rotation": np.asarray(self.rotation, dtype=float).tolist(),
                "translation": np.asarray(self.translation, dtype=float).tolist()}


class DegenerateAlignment(ValueError):
    """The positions leave the alignment undetermined (all on one spot, or on one line for se3/sim3)."""


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R, t, s)`` minimising ``sum ||y_i - (s R x_i + t)||^2`` for point sets (N, 3).

    Raises DegenerateAlignment (a ValueError) when the points are degenerate (fewer than two non-zero singular values of the
    cross-covariance, e.g. all points on one spot).
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 2:
        raise ValueError(f"point sets must have the same (N, m) shape, got {x.shape} and {y.shape}")
    n, m = x.shape
    mean_x = x.mean(axis=0)
    mean_y = y.mean(axis=0)
    xc = x - mean_x
    yc = y - mean_y
    sigma_x = float(np.sum(xc * xc)) / n                     # eq. 36
    cov = yc.T @ xc / n                                      # eq. 38
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise DegenerateAlignment("degenerate point set: Umeyama alignment is not possible")
    S = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:           # keep a right-handed rotation
        S[m - 1, m - 1] = -1.0
    R = u @ S @ vt                                           # eq. 40
    s = float(np.trace(np.diag(d) @ S)) / sigma_x if with_scale else 1.0   # eq. 42
    t = mean_y - s * (R @ mean_x)                            # eq. 41
    return R, t, s


def fit_alignment(gt_poses: np.ndarray, est_poses: np.ndarray, method: str = "se3") -> Alignment:
    """The alignment of `est_poses` onto `gt_poses` (both (N, 4, 4)) by one of ALIGNMENTS."""
    if method not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {method!r}; choose one of {', '.join(ALIGNMENTS)}")
    if method == "none":
        return Alignment("none")
    if method == "origin":
        A = gt_poses[0] @ invert(est_poses[0])
        return Alignment("origin", A[:3, :3].copy(), A[:3, 3].copy(), 1.0)
    R, t, s = umeyama(est_poses[:, :3, 3], gt_poses[:, :3, 3], with_scale=(method == "sim3"))
    return Alignment(method, R, t, s)


def align(gt_poses: np.ndarray, est_poses: np.ndarray, method: str = "se3") -> tuple[np.ndarray, Alignment]:
    """The estimate aligned onto the reference, and the alignment used."""
    a = fit_alignment(gt_poses, est_poses, method)
    return (np.array(est_poses, dtype=float) if method == "none" else a.apply(est_poses)), a


def conditioning(gt_positions: np.ndarray, method: str) -> dict:
    """How well `method` is determined by ground-truth positions (N, 3): JSON-ready figures (module doc).

    ``singular_values_m``: s1 >= s2 >= s3 of the centred (N, 3) position matrix (m; the RMS extent along each
    principal axis is s_i / sqrt(N)); ``ratio``: s2 / s1 (0 when all positions coincide); ``threshold``;
    ``ill_conditioned``: `method` is fitted on positions (se3, sim3) and ratio < threshold.
    """
    if method not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {method!r}; choose one of {', '.join(ALIGNMENTS)}")
    x = np.asarray(gt_positions, dtype=float)
    sv = np.zeros(3)
    s = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    sv[: len(s)] = s
    ratio = float(sv[1] / sv[0]) if sv[0] > 0 else 0.0
    return {"alignment": method, "singular_values_m": [float(v) for v in sv], "ratio": ratio,
            "threshold": CONDITIONING_THRESHOLD,
            "ill_conditioned": bool(method in POSITIONAL and ratio < CONDITIONING_THRESHOLD)}
