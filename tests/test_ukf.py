"""The generic UKF (viobench.ukf) against oracles: filterpy, a closed-form Kalman filter, scipy."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viobench.ukf import SigmaPoints, UKFNumericalError, UnscentedKalmanFilter
from viobench.ukf_ops import (
    RotationStateOps,
    angle_residual,
    make_angle_mean,
    make_angle_residual,
    rotation_mean,
    wrap_angle,
)

DT = 0.1
# Constant-velocity model, state [px, vx, py, vy]; position measurements.
F = np.array([[1, DT, 0, 0], [0, 1, 0, 0], [0, 0, 1, DT], [0, 0, 0, 1.0]])
H = np.array([[1, 0, 0, 0], [0, 0, 1, 0.0]])
Q_CV = 0.5 * np.kron(np.eye(2), np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]]))
R_POS = 0.3 * np.eye(2)


def fx_cv(x, u=None):
    return F @ x


def hx_pos(x):
    return H @ x


def random_spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T + 0.1 * np.eye(n)


def simulate_cv(rng, steps, x0, meas_fn, meas_sigma):
    """Ground-truth CV states with process noise, and noisy measurements."""
    L = np.linalg.cholesky(Q_CV)
    t = np.array(x0, dtype=float)
    zs = []
    for _ in range(steps):
        t = F @ t + L @ rng.normal(size=4)
        zs.append(meas_fn(t) + meas_sigma * rng.normal(size=len(meas_sigma)))
    return zs


def kf_step(x, P, z, Q=Q_CV, R=R_POS):
    """Closed-form linear Kalman filter predict + update."""
    x = F @ x
    P = F @ P @ F.T + Q
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x = x + K @ (z - H @ x)
    P = P - K @ S @ K.T
    return x, P, K


def make_cv_ukf(alpha, beta=2.0, gamma=1.0, x0=(0.0, 1.0, 0.0, -1.0)):
    return UnscentedKalmanFilter(
        4, 2, fx_cv, hx_pos, SigmaPoints(4, alpha, beta, gamma), np.array(x0), np.eye(4), Q_CV, R_POS
    )


# ---- 1. sigma points and weights ---------------------------------------------------------------


@pytest.mark.parametrize(
    "n,alpha,beta,gamma",
    [(1, 1e-3, 2.0, 1.0), (3, 0.1, 2.0, 0.0), (4, 0.5, 2.0, 1.0), (6, 1.0, 0.0, -2.5), (9, 1e-3, 2.0, 1.0)],
)
def test_sigma_points_and_weights_match_filterpy(n, alpha, beta, gamma):
    fk = pytest.importorskip("filterpy.kalman")
    rng = np.random.default_rng(n)
    ref = fk.MerweScaledSigmaPoints(n, alpha, beta, kappa=gamma)
    ours = SigmaPoints(n, alpha, beta, gamma)
    Wm, Wc = ours.weights()
    np.testing.assert_allclose(Wm, ref.Wm, rtol=1e-12, atol=0)
    np.testing.assert_allclose(Wc, ref.Wc, rtol=1e-12, atol=0)
    assert ours.num_sigmas == ref.num_sigmas() == 2 * n + 1
    assert ours.kappa == pytest.approx(alpha**2 * (n + gamma) - n, rel=1e-14, abs=1e-14)
    for _ in range(3):
        P = random_spd(rng, n)
        x = rng.normal(size=n)
        np.testing.assert_allclose(ours.sigma_points(x, P), ref.sigma_points(x, P), rtol=0, atol=1e-12)


def test_sigma_points_reproduce_mean_and_covariance():
    rng = np.random.default_rng(1)
    pts = SigmaPoints(5, alpha=0.3, beta=2.0, gamma=1.0)
    P = random_spd(rng, 5)
    x = rng.normal(size=5)
    X = pts.sigma_points(x, P)
    Wm, Wc = pts.weights()
    assert Wm.sum() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(Wm @ X, x, atol=1e-12)
    d = X - x
    np.testing.assert_allclose((d.T * Wc) @ d, P, atol=1e-12)


# ---- 2. linear model: UKF == Kalman filter == filterpy's UKF -----------------------------------


@pytest.mark.parametrize("alpha", [0.1, 0.5, 1.0])
def test_linear_model_equals_closed_form_kf_and_filterpy(alpha):
    fk = pytest.importorskip("filterpy.kalman")
    rng = np.random.default_rng(2)
    x0 = np.array([0.0, 1.0, 0.0, -1.0])
    zs = simulate_cv(rng, 50, x0, hx_pos, np.array([0.5, 0.5]))

    ukf = make_cv_ukf(alpha)
    ref_points = fk.MerweScaledSigmaPoints(4, alpha, 2.0, 1.0)
    ref = fk.UnscentedKalmanFilter(4, 2, DT, hx_pos, lambda x, dt: F @ x, ref_points)
    ref.x, ref.P, ref.Q, ref.R = x0.copy(), np.eye(4), Q_CV.copy(), R_POS.copy()
    x, P = x0.copy(), np.eye(4)
    for z in zs:
        ukf.predict()
        ref.predict()
        np.testing.assert_allclose(ukf.x_prior, ref.x_prior, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ukf.P_prior, ref.P_prior, rtol=0, atol=1e-9)
        ukf.update(z)
        ref.update(z)
        x, P, K = kf_step(x, P, z)
        for a, b in [(ukf.x, x), (ukf.P, P), (ukf.K, K), (ukf.x, ref.x), (ukf.P, ref.P), (ukf.K, ref.K)]:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ukf.y, ref.y, atol=1e-9)
        np.testing.assert_allclose(ukf.S, ref.S, atol=1e-9)
        assert ukf.log_likelihood == pytest.approx(ref.log_likelihood, abs=1e-9)
        np.testing.assert_array_equal(ukf.P, ukf.P.T)
    assert ukf.step == 50


def test_vectorized_models_equal_filterpy_and_the_per_point_filter():
    """`vectorized=True`: fx / hx map all sigma points (rows) at once; the filter is otherwise the same."""
    fk = pytest.importorskip("filterpy.kalman")
    rng = np.random.default_rng(12)
    x0 = np.array([0.0, 1.0, 0.0, -1.0])
    zs = simulate_cv(rng, 30, x0, hx_pos, np.array([0.5, 0.5]))
    vec = UnscentedKalmanFilter(4, 2, lambda X, u=None: X @ F.T, lambda X: X @ H.T, SigmaPoints(4, 0.5), x0,
                                np.eye(4), Q_CV, R_POS, residual_x=lambda a, b: a - b, vectorized=True)
    one = make_cv_ukf(0.5)
    ref = fk.UnscentedKalmanFilter(4, 2, DT, hx_pos, lambda x, dt: F @ x, fk.MerweScaledSigmaPoints(4, 0.5, 2.0, 1.0))
    ref.x, ref.P, ref.Q, ref.R = x0.copy(), np.eye(4), Q_CV.copy(), R_POS.copy()
    for z in zs:
        for f in (vec, one, ref):
            f.predict()
            f.update(z)
        np.testing.assert_allclose(vec.x, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(vec.P, ref.P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(vec.x, one.x, rtol=0, atol=1e-12)
    bad = UnscentedKalmanFilter(4, 2, lambda X, u=None: X[0], lambda X: X @ H.T, SigmaPoints(4, 0.5), x0,
                                np.eye(4), Q_CV, R_POS, vectorized=True)
    with pytest.raises(UKFNumericalError, match="vectorized fx returned shape"):
        bad.predict()


def test_linear_model_small_alpha_matches_kf():
    """The paper's small alpha (1e-3, W0 ~ -1e6): the mean is summed about X0, so still exact."""
    rng = np.random.default_rng(3)
    x0 = np.array([0.0, 1.0, 0.0, -1.0])
    zs = simulate_cv(rng, 50, x0, hx_pos, np.array([0.5, 0.5]))
    ukf = make_cv_ukf(1e-3)
    x, P = x0.copy(), np.eye(4)
    for z in zs:
        ukf.predict()
        ukf.update(z)
        x, P, _ = kf_step(x, P, z)
    np.testing.assert_allclose(ukf.x, x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ukf.P, P, rtol=0, atol=1e-9)


# ---- 3. nonlinear: range-bearing with a bearing that wraps -------------------------------------


def hx_range_bearing(x):
    return np.array([np.hypot(x[0], x[2]), np.arctan2(x[2], x[0])])


def test_nonlinear_range_bearing_matches_filterpy_across_the_bearing_wrap():
    fk = pytest.importorskip("filterpy.kalman")
    rng = np.random.default_rng(4)
    # Target west of the sensor moving south: the bearing crosses +-pi.
    x0 = np.array([-50.0, 0.5, 8.0, -4.0])
    sig = np.array([0.5, np.deg2rad(1.0)])
    zs = simulate_cv(rng, 50, x0, hx_range_bearing, sig)
    zs = [np.array([z[0], wrap_angle(z[1])]) for z in zs]
    assert min(z[1] for z in zs) < -2.5 and max(z[1] for z in zs) > 2.5  # the wrap happens
    R = np.diag(sig**2)
    res_z = make_angle_residual([1])
    mean_z = make_angle_mean([1])
    alpha, beta, gamma = 0.5, 2.0, 1.0
    P0 = np.diag([4.0, 1.0, 4.0, 1.0])
    xinit = x0 + np.array([1.0, 0.3, -1.0, 0.2])

    ukf = UnscentedKalmanFilter(
        4, 2, fx_cv, hx_range_bearing, SigmaPoints(4, alpha, beta, gamma), xinit, P0, Q_CV, R,
        residual_z=res_z, mean_z=mean_z,
    )
    ref = fk.UnscentedKalmanFilter(
        4, 2, DT, hx_range_bearing, lambda x, dt: F @ x, fk.MerweScaledSigmaPoints(4, alpha, beta, gamma),
        residual_z=res_z, z_mean_fn=mean_z,
    )
    ref.x, ref.P, ref.Q, ref.R = xinit.copy(), P0.copy(), Q_CV.copy(), R.copy()
    worst = 0.0
    for z in zs:
        ukf.predict()
        ref.predict()
        ukf.update(z)
        ref.update(z)
        worst = max(worst, np.abs(ukf.x - ref.x).max(), np.abs(ukf.P - ref.P).max())
        np.testing.assert_allclose(ukf.x, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ukf.P, ref.P, rtol=0, atol=1e-9)
        assert abs(ukf.y[1]) < 0.2  # innovations are wrapped, never ~2 pi
        assert ukf.log_likelihood == pytest.approx(ref.log_likelihood, abs=1e-9)
    assert worst < 1e-9


def test_angle_helpers():
    assert wrap_angle(np.pi + 0.1) == pytest.approx(-np.pi + 0.1)
    assert wrap_angle(-np.pi - 0.1) == pytest.approx(np.pi - 0.1)
    d = angle_residual(np.array([5.0, 3.1]), np.array([1.0, -3.1]), [1])
    np.testing.assert_allclose(d, [4.0, 6.2 - 2 * np.pi])
    m = make_angle_mean([0])(np.array([[np.pi - 0.1], [-np.pi + 0.1]]), np.array([0.5, 0.5]))
    assert abs(abs(m[0]) - np.pi) < 1e-12


# ---- 4. adaptive noise --------------------------------------------------------------------------


def test_per_step_R_override_changes_gain_as_the_kf_formula_says():
    base = make_cv_ukf(0.5)
    base.predict()
    P_prior = base.P.copy()
    gains = []
    for scale in [0.1, 1.0, 10.0, 100.0]:
        f = copy.deepcopy(base)
        Rk = scale * R_POS
        f.update(np.array([0.2, -0.1]), R=Rk)
        K_kf = P_prior @ H.T @ np.linalg.inv(H @ P_prior @ H.T + Rk)
        np.testing.assert_allclose(f.K, K_kf, rtol=0, atol=1e-12)
        np.testing.assert_allclose(f.R, R_POS)  # the override is for that call only
        gains.append(f.K)
    for small, large in zip(gains, gains[1:]):
        assert np.linalg.norm(large) < np.linalg.norm(small)
        assert large[0, 0] < small[0, 0] and large[2, 1] < small[2, 1]
    # Diagonal and scalar forms are accepted too.
    f1, f2 = copy.deepcopy(base), copy.deepcopy(base)
    f1.update(np.array([0.2, -0.1]), R=np.array([0.3, 0.3]))
    f2.update(np.array([0.2, -0.1]), R=0.3)
    np.testing.assert_allclose(f1.K, f2.K, atol=1e-15)


def test_per_step_Q_override():
    ukf = make_cv_ukf(0.5)
    Q2 = 7.0 * Q_CV
    ukf.predict(Q=Q2)
    np.testing.assert_allclose(ukf.P_prior, F @ np.eye(4) @ F.T + Q2, atol=1e-12)
    np.testing.assert_allclose(ukf.Q, Q_CV)


def test_u_and_kwargs_reach_the_models():
    seen = {}

    def fx(x, u, scale=1.0):
        seen["u"], seen["scale"] = u, scale
        return F @ x + u

    def hx(x, offset=0.0):
        seen["offset"] = offset
        return H @ x + offset

    ukf = UnscentedKalmanFilter(4, 2, fx, hx, SigmaPoints(4, 0.5), np.zeros(4), np.eye(4), Q_CV, R_POS)
    ukf.predict(u=np.array([1.0, 0, 0, 0]), scale=2.0)
    np.testing.assert_allclose(ukf.x, [1.0, 0, 0, 0], atol=1e-12)
    ukf.update(np.array([1.0, 0.0]), offset=0.5)
    assert seen == {"u": pytest.approx(np.array([1.0, 0, 0, 0])), "scale": 2.0, "offset": 0.5}
    x_before = ukf.x.copy()
    ukf.update(None)  # a dropped measurement leaves the state alone
    np.testing.assert_array_equal(ukf.x, x_before)


# ---- 5. rotations -------------------------------------------------------------------------------


def test_rotation_mean_equals_scipy_for_non_negative_weights():
    rng = np.random.default_rng(5)
    for spread in [0.01, 0.05]:
        c = Rotation.from_rotvec([0.4, -2.6, 1.2])  # |phi| ~ 2.9: rotation vectors near the pi wrap
        rv = (c * Rotation.from_rotvec(spread * rng.normal(size=(12, 3)))).as_rotvec()
        w = rng.random(12)
        ref = Rotation.from_rotvec(rv).mean(weights=w)
        chordal = Rotation.from_rotvec(rotation_mean(rv, w, method="chordal"))
        assert (ref.inv() * chordal).magnitude() < 1e-12
        # The tangent (geodesic) mean differs from scipy's chordal mean at third order in the spread.
        tangent = Rotation.from_rotvec(rotation_mean(rv, w))
        assert (ref.inv() * tangent).magnitude() < 5 * spread**3
    # Sets symmetric about a rotation (as sigma points are): identical.
    d = 0.1 * rng.normal(size=(4, 3))
    rv = (c * Rotation.from_rotvec(np.vstack([np.zeros(3), d, -d]))).as_rotvec()
    w = rng.random(9)
    w[1:5] = w[5:]
    ref = Rotation.from_rotvec(rv).mean(weights=w)
    assert (ref.inv() * Rotation.from_rotvec(rotation_mean(rv, w))).magnitude() < 1e-12


@pytest.mark.parametrize("alpha,tol", [(1e-3, 1e-9), (0.5, 1e-13)])
def test_rotation_mean_with_negative_weights(alpha, tol):
    """Sigma points about a rotation average back to it (with alpha = 1e-3, W0 ~ -1e6, rounding in
    placing the points is amplified by the weights, hence the looser tolerance)."""
    rng = np.random.default_rng(6)
    pts = SigmaPoints(3, alpha=alpha)
    Wm, _ = pts.weights()
    assert Wm[0] < 0
    ops = RotationStateOps(3, rotvec_blocks=[0])
    center = np.array([0.3, 2.8, -0.9])  # near the pi wrap
    X = pts.sigma_points(center, np.diag([0.01, 0.02, 0.005]), add=ops.add)
    m = rotation_mean(X, Wm)
    assert (Rotation.from_rotvec(center).inv() * Rotation.from_rotvec(m)).magnitude() < tol
    with pytest.raises(ValueError):
        Rotation.from_rotvec(X).mean(weights=Wm)  # why rotation_mean exists
    # Arbitrary affine weights: the result satisfies sum_i w_i Log(mu^-1 R_i) = 0.
    rv = (Rotation.from_rotvec(center) * Rotation.from_rotvec(0.05 * rng.normal(size=(7, 3)))).as_rotvec()
    w = rng.normal(size=7)
    w[0] = -0.5
    w /= w.sum()
    mu = Rotation.from_rotvec(rotation_mean(rv, w))
    stationarity = w @ (mu.inv() * Rotation.from_rotvec(rv)).as_rotvec()
    assert np.linalg.norm(stationarity) < 1e-12


def test_rotation_state_ops_add_and_residual_are_inverse():
    rng = np.random.default_rng(7)
    ops = RotationStateOps(8, rotvec_blocks=[slice(3, 6)], angle_indices=[7])
    x = np.concatenate([rng.normal(size=3), [2.0, -2.2, 0.5], [0.3, 3.1]])
    d = 0.2 * rng.normal(size=8)
    y = ops.add(x, d)
    np.testing.assert_allclose(ops.residual(y, x), d, atol=1e-12)
    assert -np.pi <= y[7] < np.pi
    with pytest.raises(ValueError):
        RotationStateOps(6, rotvec_blocks=[0, 2])


def test_filtering_a_constant_rotation_converges_to_the_truth():
    rng = np.random.default_rng(8)
    axis = np.array([-1.1, 2.5, 0.9]) / np.linalg.norm([-1.1, 2.5, 0.9])
    truth = Rotation.from_rotvec(3.1 * axis)  # |phi| = pi - 0.04: noisy rotation vectors wrap
    sigma = 0.05
    zs = (truth * Rotation.from_rotvec(sigma * rng.normal(size=(200, 3)))).as_rotvec()
    assert np.any(np.linalg.norm(zs - truth.as_rotvec(), axis=1) > 1.0)  # naive differences would fail
    ops = RotationStateOps(3, rotvec_blocks=[0])
    x0 = (truth * Rotation.from_rotvec([0.3, -0.2, 0.25])).as_rotvec()
    ukf = UnscentedKalmanFilter(
        3, 3, lambda x, u: x, lambda x: x, SigmaPoints(3, alpha=1e-3), x0, 0.3**2 * np.eye(3),
        1e-10 * np.eye(3), sigma**2 * np.eye(3),
        residual_x=ops.residual, mean_x=ops.mean, add_x=ops.add, residual_z=ops.residual, mean_z=ops.mean,
    )
    for z in zs:
        ukf.predict()
        ukf.update(z)
        assert np.linalg.norm(ukf.y) < 1.0  # innovations stay local (no 2 pi jumps)
    err = (truth.inv() * Rotation.from_rotvec(ukf.x)).magnitude()
    assert err < 0.02
    # The filter's own uncertainty is consistent with ~sigma / sqrt(N).
    assert np.sqrt(np.trace(ukf.P) / 3) == pytest.approx(sigma / np.sqrt(200), rel=0.1)


# ---- 6. bad input -------------------------------------------------------------------------------


def test_nan_measurement_raises_naming_the_step():
    ukf = make_cv_ukf(0.5)
    ukf.predict()
    ukf.update(np.array([0.0, 0.0]))
    ukf.predict()
    with pytest.raises(ValueError, match=r"step 2 update: measurement z contains non-finite"):
        ukf.update(np.array([np.nan, 1.0]))


def test_bad_shapes_and_covariances_raise():
    ukf = make_cv_ukf(0.5)
    ukf.predict()
    with pytest.raises(ValueError, match=r"shape \(3,\), expected \(2,\)"):
        ukf.update(np.zeros(3))
    with pytest.raises(ValueError, match="R has shape"):
        ukf.update(np.zeros(2), R=np.eye(3))
    with pytest.raises(ValueError, match="not positive semi-definite"):
        ukf.update(np.zeros(2), R=-np.eye(2))
    with pytest.raises(ValueError, match="non-finite"):
        ukf.predict(Q=np.full((4, 4), np.inf))
    with pytest.raises(ValueError, match="P0 is not positive semi-definite"):
        UnscentedKalmanFilter(4, 2, fx_cv, hx_pos, SigmaPoints(4, 0.5), np.zeros(4), -np.eye(4), Q_CV, R_POS)
    with pytest.raises(ValueError, match="points.n"):
        UnscentedKalmanFilter(4, 2, fx_cv, hx_pos, SigmaPoints(3), np.zeros(4), np.eye(4), Q_CV, R_POS)
    bad = UnscentedKalmanFilter(
        4, 2, lambda x, u: x * np.nan, hx_pos, SigmaPoints(4, 0.5), np.zeros(4), np.eye(4), Q_CV, R_POS
    )
    with pytest.raises(ValueError, match="step 1 predict: fx returned non-finite"):
        bad.predict()


def test_non_positive_definite_P_jitters_once_then_raises():
    ukf = make_cv_ukf(0.5)
    ukf.P = np.diag([1.0, 0.0, 1.0, 1.0])  # singular: one jitter retry suffices
    ukf.predict()
    assert ukf.n_jitter == 1
    assert np.all(np.isfinite(ukf.P))
    ukf.P = np.diag([1.0, -1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"step 2 predict: P: matrix is not positive definite"):
        ukf.predict()
