"""Consistency of reported uncertainty: NEES and coverage of relative-pose covariances.

Convention. A model reports, for each step k (frame k-1 to frame k), a relative pose ``T_{k-1,k}`` and a
6x6 covariance ``Sigma_k`` over ``[tx, ty, tz, rx, ry, rz]`` (translation in metres, rotation vector in
radians, both in frame k-1). With the ground-truth relative pose ``G_{k-1,k}`` the error of the step is

    e_k = [ t_est - t_gt ,  rotvec(R_gt^T R_est) ]          (6,)

i.e. the translation error in frame k-1 and the rotation error as a right perturbation,
``R_est = R_gt exp(e_rot)``. Then

- NEES ``= e_k^T Sigma_k^-1 e_k`` (a chi-square variable with 6 degrees of freedom for a consistent model,
  mean 6), averaged over steps;
- coverage at 1 sigma / 2 sigma = the fraction of steps whose NEES is within ``chi2.ppf(0.6827, 6)`` /
  ``chi2.ppf(0.9545, 6)`` (the 6-dof regions holding the same probability as +-1 / +-2 sigma in 1-D), so a
  consistent model scores about 0.683 / 0.954;
- per-axis coverage = the fraction of steps with ``|e_i| <= k sqrt(Sigma_ii)`` for k = 1, 2.

The relative poses are taken from the estimate as the model reported it (no alignment: a rigid alignment
cancels in relative poses, and a Sim(3) scale would change the errors the covariance describes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from viobench.geometry import consecutive_relative

DOF = 6
P_1SIGMA = 0.6827
P_2SIGMA = 0.9545
CHI2_1SIGMA = float(chi2.ppf(P_1SIGMA, DOF))
CHI2_2SIGMA = float(chi2.ppf(P_2SIGMA, DOF))


def relative_errors(gt_rel: np.ndarray, est_rel: np.ndarray) -> np.ndarray:
    """Error vectors ``[t_est - t_gt, rotvec(R_gt^T R_est)]`` of relative poses, shape (M, 6)."""
    dR = np.einsum("nji,njk->nik", gt_rel[:, :3, :3], est_rel[:, :3, :3])
    return np.concatenate([est_rel[:, :3, 3] - gt_rel[:, :3, 3], Rotation.from_matrix(dR).as_rotvec()], axis=1)


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """``e^T Sigma^-1 e`` per step, (M,); ValueError naming the first covariance that is not positive definite."""
    covariances = np.asarray(covariances, dtype=float)
    try:
        L = np.linalg.cholesky(covariances)
    except np.linalg.LinAlgError:
        bad = next(k for k in range(len(covariances)) if np.any(np.linalg.eigvalsh(covariances[k]) <= 0))
        raise ValueError(f"covariance of step {bad} is not positive definite") from None
    z = np.linalg.solve(L, errors[..., None])[..., 0]
    return np.sum(z * z, axis=-1)


@dataclass
class UncertaintyResult:
    """NEES and coverage of one sequence (or pooled): values, the chi-square bounds and the sums for pooling.

    Units: NEES is dimensionless (mean 6 when consistent); coverages are fractions in [0, 1]; per-axis lists
    follow ``[tx, ty, tz, rx, ry, rz]``.
    """

    nees_mean: float
    nees_median: float | None
    coverage_1sigma: float
    coverage_2sigma: float
    per_axis_coverage_1sigma: list[float]
    per_axis_coverage_2sigma: list[float]
    n_steps: int
    dof: int = DOF
    chi2_1sigma: float = CHI2_1SIGMA
    chi2_2sigma: float = CHI2_2SIGMA
    error_convention: str = "e = [t_est - t_gt, rotvec(R_gt^T R_est)], order [tx,ty,tz,rx,ry,rz], frame k-1"
    averaging: str = "per sequence"
    alignment: str = "none"


def uncertainty_from_relative(gt_rel: np.ndarray, est_rel: np.ndarray, covariances: np.ndarray) -> UncertaintyResult:
    """NEES and coverage from relative poses (M, 4, 4) and their covariances (M, 6, 6)."""
    covariances = np.asarray(covariances, dtype=float)
    if covariances.shape != (len(est_rel), 6, 6) or len(gt_rel) != len(est_rel):
        raise ValueError(f"need {len(est_rel)} covariances of shape (6, 6) for {len(est_rel)} steps, "
                         f"got {covariances.shape} (ground truth has {len(gt_rel)} steps)")
    if len(est_rel) == 0:
        raise ValueError("no steps to evaluate")
    bad = ~np.isfinite(covariances).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"covariance of step {int(np.argmax(bad))} is not finite")
    e = relative_errors(gt_rel, est_rel)
    d2 = nees(e, covariances)
    sigma = np.sqrt(np.einsum("nii->ni", covariances))
    ratio = np.abs(e) / sigma
    return UncertaintyResult(
        nees_mean=float(d2.mean()), nees_median=float(np.median(d2)),
        coverage_1sigma=float(np.mean(d2 <= CHI2_1SIGMA)), coverage_2sigma=float(np.mean(d2 <= CHI2_2SIGMA)),
        per_axis_coverage_1sigma=[float(v) for v in np.mean(ratio <= 1.0, axis=0)],
        per_axis_coverage_2sigma=[float(v) for v in np.mean(ratio <= 2.0, axis=0)],
        n_steps=int(len(d2)))


def uncertainty_metrics(gt_poses: np.ndarray, est_poses: np.ndarray, covariances: np.ndarray) -> UncertaintyResult:
    """NEES and coverage of consecutive relative poses of absolute trajectories (N, 4, 4).

    `covariances` is (N-1, 6, 6), one per step k-1 -> k; an (N, 6, 6) array is accepted too, and its row 0
    (the first frame, which has no step before it) is ignored.
    """
    covariances = np.asarray(covariances, dtype=float)
    if covariances.ndim == 3 and len(covariances) == len(est_poses):
        covariances = covariances[1:]
    return uncertainty_from_relative(consecutive_relative(gt_poses), consecutive_relative(est_poses), covariances)


def pool_uncertainty(results: list[UncertaintyResult]) -> UncertaintyResult:
    """Pool several sequences, weighting by step count (the median is not poolable and is None)."""
    if not results:
        raise ValueError("nothing to pool")
    n = np.array([r.n_steps for r in results], dtype=float)

    def wmean(values) -> float:
        return float(np.sum(np.asarray(values, dtype=float) * n) / n.sum())

    def wmean_axes(rows) -> list[float]:
        return [float(v) for v in np.sum(np.asarray(rows, dtype=float) * n[:, None], axis=0) / n.sum()]

    return UncertaintyResult(
        nees_mean=wmean([r.nees_mean for r in results]), nees_median=None,
        coverage_1sigma=wmean([r.coverage_1sigma for r in results]),
        coverage_2sigma=wmean([r.coverage_2sigma for r in results]),
        per_axis_coverage_1sigma=wmean_axes([r.per_axis_coverage_1sigma for r in results]),
        per_axis_coverage_2sigma=wmean_axes([r.per_axis_coverage_2sigma for r in results]),
        n_steps=int(n.sum()), averaging="pooled")


class NEES:
    """evo-style metric object: ``process_data((gt_poses, est_poses, covariances))``, then
    ``get_statistic('mean' | 'median' | 'coverage_1sigma' | 'coverage_2sigma')`` or ``result()``."""

    def __init__(self) -> None:
        self._result: UncertaintyResult | None = None

    def process_data(self, data: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        gt, est, covs = data
        self._result = uncertainty_metrics(gt, est, covs)

    def result(self) -> UncertaintyResult:
        if self._result is None:
            raise RuntimeError("call process_data first")
        return self._result

    def get_statistic(self, name: str = "mean") -> float | None:
        r = self.result()
        table = {"mean": r.nees_mean, "median": r.nees_median,
                 "coverage_1sigma": r.coverage_1sigma, "coverage_2sigma": r.coverage_2sigma}
        if name not in table:
            raise ValueError(f"unknown statistic {name!r}; one of {', '.join(table)}")
        return table[name]
