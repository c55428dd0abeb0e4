"""NEES and coverage: a Monte Carlo case with known answers, and the error convention."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viobench import metrics as vm
from viobench.geometry import integrate_relative, make_pose
from viobench.uncertainty import (CHI2_1SIGMA, CHI2_2SIGMA, NEES, pool_uncertainty, relative_errors,
                                  uncertainty_from_relative, uncertainty_metrics)

M = 20000


def random_covariances(rng, m):
    """SPD 6x6 covariances: cm-level translation, mrad-level rotation, random correlations."""
    A = rng.normal(size=(m, 6, 6)) * np.array([0.02, 0.02, 0.02, 0.002, 0.002, 0.002])[:, None]
    return A @ np.swapaxes(A, 1, 2) + np.diag([1e-4] * 3 + [1e-6] * 3)


def random_steps(rng, m):
    return make_pose(Rotation.from_rotvec(rng.normal(0, 0.05, (m, 3))).as_matrix(),
                     rng.normal([1.0, 0, 0], 0.1, (m, 3)))


def perturb_steps(gt_rel, errors):
    """est = gt (+) e: t_est = t_gt + e_t, R_est = R_gt exp(e_r)."""
    est = gt_rel.copy()
    est[:, :3, 3] += errors[:, :3]
    est[:, :3, :3] = gt_rel[:, :3, :3] @ Rotation.from_rotvec(errors[:, 3:]).as_matrix()
    return est


@pytest.fixture(scope="module")
def mc():
    rng = np.random.default_rng(42)
    cov = random_covariances(rng, M)
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(M, 6)))
    gt_rel = random_steps(rng, M)
    return gt_rel, perturb_steps(gt_rel, e), cov, e


def test_error_convention_recovers_the_drawn_errors(mc):
    gt_rel, est_rel, _, e = mc
    np.testing.assert_allclose(relative_errors(gt_rel, est_rel), e, atol=1e-12)


def test_monte_carlo_consistent_model(mc):
    gt_rel, est_rel, cov, _ = mc
    r = uncertainty_from_relative(gt_rel, est_rel, cov)
    assert r.n_steps == M
    assert r.nees_mean == pytest.approx(6.0, abs=0.12)             # sd of the mean: sqrt(12 / M) = 0.024
    assert r.nees_median == pytest.approx(5.348, abs=0.1)          # chi2(6) median
    assert r.coverage_1sigma == pytest.approx(0.6827, abs=0.012)   # sd: 0.0033
    assert r.coverage_2sigma == pytest.approx(0.9545, abs=0.006)   # sd: 0.0015
    np.testing.assert_allclose(r.per_axis_coverage_1sigma, 0.6827, atol=0.012)
    np.testing.assert_allclose(r.per_axis_coverage_2sigma, 0.9545, atol=0.006)
    assert CHI2_1SIGMA == pytest.approx(7.03, abs=0.01) and CHI2_2SIGMA == pytest.approx(12.85, abs=0.01)


def test_monte_carlo_overconfident_model(mc):
    """Reporting a quarter of the true covariance (half the sigma) multiplies NEES by 4."""
    gt_rel, est_rel, cov, _ = mc
    r = uncertainty_from_relative(gt_rel, est_rel, cov / 4)
    assert r.nees_mean == pytest.approx(24.0, rel=0.03)
    assert r.coverage_2sigma < 0.5
    np.testing.assert_allclose(r.per_axis_coverage_1sigma, 0.3829, atol=0.012)    # P(|z| <= 1/2)


def test_from_absolute_trajectories_and_record():
    rng = np.random.default_rng(7)
    m = 2000
    cov = random_covariances(rng, m)
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(m, 6)))
    gt_rel = random_steps(rng, m)
    gt = integrate_relative(gt_rel)
    est = integrate_relative(perturb_steps(gt_rel, e))
    direct = uncertainty_from_relative(gt_rel, perturb_steps(gt_rel, e), cov)
    via_abs = uncertainty_metrics(gt, est, cov)
    assert via_abs.nees_mean == pytest.approx(direct.nees_mean, rel=1e-6)
    assert via_abs.coverage_1sigma == direct.coverage_1sigma
    padded = np.concatenate([np.eye(6)[None], cov])               # (N, 6, 6): row 0 ignored
    assert uncertainty_metrics(gt, est, padded).nees_mean == via_abs.nees_mean
    rec = vm.evaluate_trajectory(gt, est, covariances=cov)
    v = rec.values()
    assert v["nees_mean"] == via_abs.nees_mean and v["coverage_2sigma"] == via_abs.coverage_2sigma
    assert rec.to_dict()["uncertainty"]["dof"] == 6
    metric = NEES()
    metric.process_data((gt, est, cov))
    assert metric.get_statistic("coverage_1sigma") == via_abs.coverage_1sigma
    half = uncertainty_metrics(gt[:1001], est[:1001], cov[:1000])
    rest = uncertainty_metrics(gt[1000:], est[1000:], cov[1000:])
    p = pool_uncertainty([half, rest])
    assert p.n_steps == m and p.averaging == "pooled"
    assert p.nees_mean == pytest.approx(via_abs.nees_mean, rel=1e-9)
    assert p.coverage_1sigma == pytest.approx(via_abs.coverage_1sigma, rel=1e-12)


def test_bad_covariances_are_rejected():
    rng = np.random.default_rng(3)
    gt_rel = random_steps(rng, 10)
    cov = random_covariances(rng, 10)
    bad = cov.copy()
    bad[4] = -np.eye(6)
    with pytest.raises(ValueError, match="step 4"):
        uncertainty_from_relative(gt_rel, gt_rel, bad)
    bad[4] = np.nan
    with pytest.raises(ValueError, match="step 4"):
        uncertainty_from_relative(gt_rel, gt_rel, bad)
    with pytest.raises(ValueError, match="covariances"):
        uncertainty_from_relative(gt_rel, gt_rel, cov[:9])
