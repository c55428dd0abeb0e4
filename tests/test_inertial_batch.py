"""The IMU-state filter's batched models (all sigma points at once) against scipy and against its per-row models.

The batched forms exist for speed only: they must give the per-row results to the bit, so that a published
record stays reproducible, and the per-row forms must agree with scipy's `Rotation`."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viobench.baselines.imu_state import DR, N, ImuStateFilter
from viobench.baselines.inertial import (
    CameraImuFrames,
    integrate,
    integrate_batch,
    pieces,
    so3_exp,
    so3_exp_batch,
    so3_log,
    so3_log_batch,
)
from viobench.geometry import vec_to_pose
from viobench.ukf import SigmaPoints
from viobench.ukf_ops import RotationStateOps


def _rotvecs(k: int = 400, seed: int = 0) -> np.ndarray:
    """Rotation vectors from 1e-9 rad (the small-angle branch) to just below pi (the fallback branch)."""
    rng = np.random.default_rng(seed)
    axes = rng.standard_normal((k, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-9, 1e-7, 1e-5, np.pi - 1e-5], rng.uniform(0.0, np.pi - 1e-3, k - 5)])
    return axes * angles[:, None]


def test_so3_exp_and_log_agree_with_scipy_and_their_batches_with_them_to_the_bit():
    w = _rotvecs()
    E = so3_exp_batch(w)
    np.testing.assert_allclose(E, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    assert all(np.array_equal(E[i], so3_exp(w[i])) for i in range(len(w)))
    L = so3_log_batch(E)
    np.testing.assert_allclose(L, w, atol=1e-6)  # arccos loses digits near 0 and pi
    np.testing.assert_allclose(L[5:], w[5:], atol=1e-9)
    assert all(np.array_equal(L[i], so3_log(E[i])) for i in range(len(w)))


def _imu_segments(seed: int = 1):
    rng = np.random.default_rng(seed)
    ts = np.sort(rng.uniform(0.0, 0.1, 10))
    acc = rng.normal([0.3, 0.0, 9.81], 0.5, (10, 3))
    gyro = rng.normal(0.0, 0.2, (10, 3))
    return pieces(0.0, 0.1, ts, acc, gyro)


def test_integrate_batch_gives_each_rows_integrate_to_the_bit():
    rng = np.random.default_rng(2)
    v, g, bg, ba = (rng.normal(0.0, s, (37, 3)) for s in (5.0, 9.81, 0.01, 0.1))
    for segs in (_imu_segments(), []):
        R, p, v1, g1 = integrate_batch(segs, v, g, bg, ba)
        for i in range(len(v)):
            ref = integrate(segs, v[i], g[i], bg[i], ba[i])
            assert all(np.array_equal(a, b) for a, b in zip(ref, (R[i], p[i], v1[i], g1[i])))


def _filter() -> ImuStateFilter:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [-90.0, 1.0, -90.0], degrees=True).as_matrix()
    T[:3, 3] = [0.3, -0.7, 1.1]
    return ImuStateFilter(CameraImuFrames(T), SigmaPoints(N, 1e-3, 2.0, 1.0))


@pytest.mark.parametrize("compose", [False, True])
def test_the_batched_process_and_measurement_models_give_the_per_row_ones_to_the_bit(compose):
    f = _filter()
    rng = np.random.default_rng(3)
    X = rng.normal(0.0, 0.3, (37, N))
    X[:, 9:12] += [0.0, 0.0, -9.81]
    segs = _imu_segments()
    Fb, Hb = f._fx_batch(X, segs, compose=compose), f._hx_batch(X)
    assert all(np.array_equal(Fb[i], f._fx(X[i], segs, compose=compose)) for i in range(len(X)))
    assert all(np.array_equal(Hb[i], f._hx(X[i])) for i in range(len(X)))


def test_a_stacked_rotation_residual_is_each_rows_residual():
    ops = RotationStateOps(7, rotvec_blocks=[3], angle_indices=[6])
    rng = np.random.default_rng(4)
    A, b = rng.normal(0.0, 1.0, (37, 7)), rng.normal(0.0, 1.0, 7)
    D = ops.residual(A, b)
    assert all(np.array_equal(D[i], ops.residual(A[i], b)) for i in range(len(A)))


def _window(k: int, rng) -> dict:
    t = 0.1 * k + np.linspace(0.0, 0.1, 11)
    imu = np.column_stack([rng.normal([0.3, 0.0, 9.81], 0.3, (11, 3)), rng.normal([0.0, 0.0, 0.1], 0.02, (11, 3))])
    return {"imu_t": t, "imu": imu, "imu_mask": (rng.uniform(size=11) > 0.2).astype(float)}


def test_the_vectorized_filter_runs_the_per_sigma_point_filter_to_the_bit():
    """Thirty frames of the IMU-state UKF, vectorized (as shipped) and one model call per sigma point: predict,
    composed clones, output (also since an anchor), updates and skips."""
    rng = np.random.default_rng(5)
    runs = {True: _filter(), False: _filter()}
    runs[False].vectorized = False
    outs = {True: [], False: []}
    since = None
    for k in range(30):
        obs = _window(k, rng)
        compose = k % 4 in (1, 2)
        z = np.concatenate([rng.normal([0.0, 0.0, 1.0], 0.05), rng.normal(0.0, 0.01, 3)])
        for vec, f in runs.items():
            f.predict(obs, 0.1 * k, 0.1 * (k + 1), compose=compose)
            outs[vec].append(f.output(since if compose else None))
            f.skip() if k % 5 == 4 else f.update(z, np.eye(6) * 1e-3)
            outs[vec].append(f.output())
        since = vec_to_pose(outs[True][-1][0])
    assert runs[True].ukf.vectorized and not runs[False].ukf.vectorized
    for (ma, Ca), (mb, Cb) in zip(outs[True], outs[False]):
        assert np.array_equal(ma, mb) and np.array_equal(Ca, Cb)
    assert np.array_equal(runs[True].ukf.P, runs[False].ukf.P) and abs(runs[True].ukf.x[DR]).max() > 0.0
