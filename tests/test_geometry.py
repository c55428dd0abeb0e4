"""viobench.geometry against scipy Rotation / Slerp directly and against plain matrix algebra."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from viobench import geometry as g

RNG = np.random.default_rng(1234)


def random_poses(n: int) -> np.ndarray:
    R = Rotation.random(n, random_state=RNG).as_matrix()
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = RNG.normal(scale=10.0, size=(n, 3))
    T[:, 3, 3] = 1.0
    return T


def test_make_pose_from_matrix_and_rotation():
    rot = Rotation.random(5, random_state=RNG)
    t = RNG.normal(size=(5, 3))
    for R in (rot, rot.as_matrix()):
        T = g.make_pose(R, t)
        assert T.shape == (5, 4, 4)
        np.testing.assert_array_equal(T[:, :3, :3], rot.as_matrix())
        np.testing.assert_array_equal(T[:, :3, 3], t)
        np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (5, 1)))
    assert g.make_pose(np.eye(3), np.zeros(3)).shape == (4, 4)


def test_invert_matches_linalg_inv_and_scipy():
    T = random_poses(20)
    inv = g.invert(T)
    np.testing.assert_allclose(inv, np.linalg.inv(T), atol=1e-12)
    np.testing.assert_allclose(inv @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    rot = Rotation.from_matrix(T[:, :3, :3])
    np.testing.assert_allclose(inv[:, :3, :3], rot.inv().as_matrix(), atol=1e-12)
    np.testing.assert_allclose(inv[:, :3, 3], -rot.inv().apply(T[:, :3, 3]), atol=1e-12)
    np.testing.assert_allclose(g.invert(T[0]), np.linalg.inv(T[0]), atol=1e-12)


def test_compose_is_left_to_right_and_acts_on_points():
    A, B, C = random_poses(3)
    np.testing.assert_allclose(g.compose(A, B, C), A @ B @ C, atol=1e-12)
    ra, rb = Rotation.from_matrix(A[:3, :3]), Rotation.from_matrix(B[:3, :3])
    p = RNG.normal(size=3)
    # T_a_b maps points of frame b into frame a: (A B) p = A (B p)
    expected = ra.apply(rb.apply(p) + B[:3, 3]) + A[:3, 3]
    np.testing.assert_allclose((g.compose(A, B) @ np.append(p, 1))[:3], expected, atol=1e-10)
    np.testing.assert_allclose(g.compose(A, B)[:3, :3], (ra * rb).as_matrix(), atol=1e-12)
    stack = random_poses(4)
    np.testing.assert_allclose(g.compose(stack, A), stack @ A, atol=1e-12)


def test_relative_and_consecutive():
    T = random_poses(10)
    rel = g.relative(T[:-1], T[1:])
    np.testing.assert_allclose(rel, np.linalg.inv(T[:-1]) @ T[1:], atol=1e-10)
    np.testing.assert_allclose(g.consecutive_relative(T), rel, atol=1e-12)
    np.testing.assert_allclose(T[:-1] @ rel, T[1:], atol=1e-10)
    back = g.integrate_relative(rel, start=T[0])
    np.testing.assert_allclose(back, T, atol=1e-9)
    np.testing.assert_allclose(g.integrate_relative(rel)[0], np.eye(4))


def test_pose_vec_roundtrip_and_rotation_angle():
    T = random_poses(8)
    v = g.pose_to_vec(T)
    assert v.shape == (8, 6)
    np.testing.assert_allclose(v[:, 3:], Rotation.from_matrix(T[:, :3, :3]).as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(g.vec_to_pose(v), T, atol=1e-10)
    angle = g.rotation_angle(T)
    np.testing.assert_allclose(angle, Rotation.from_matrix(T[:, :3, :3]).magnitude(), atol=1e-12)
    # the trace formula: cos(angle) = (tr R - 1) / 2
    tr = np.trace(T[:, :3, :3], axis1=1, axis2=2)
    np.testing.assert_allclose(np.cos(angle), (tr - 1) / 2, atol=1e-10)
    assert g.rotation_angle(np.eye(4)) == pytest.approx(0.0)


def test_kitti_rows_roundtrip():
    T = random_poses(6)
    rows = g.poses_to_kitti_rows(T)
    assert rows.shape == (6, 12)
    np.testing.assert_array_equal(rows[:, :4], T[:, 0, :])  # row-major [R|t]
    np.testing.assert_array_equal(rows[:, 3::4], T[:, :3, 3])
    np.testing.assert_array_equal(g.kitti_rows_to_poses(rows), T)


def test_interpolate_poses_against_slerp():
    times = np.array([0.0, 0.1, 0.25, 0.4])
    T = random_poses(4)
    q = np.array([0.0, 0.05, 0.1, 0.2, 0.33, 0.4])
    out = g.interpolate_poses(times, T, q)
    slerp = Slerp(times, Rotation.from_matrix(T[:, :3, :3]))
    np.testing.assert_allclose(out[:, :3, :3], slerp(q).as_matrix(), atol=1e-12)
    for i in range(3):
        np.testing.assert_allclose(out[:, i, 3], np.interp(q, times, T[:, i, 3]), atol=1e-12)
    np.testing.assert_allclose(out[[0, 2, 5]], T[[0, 1, 3]], atol=1e-12)  # at the knots
    # halfway between knots: the rotation is the half-angle of the relative rotation
    mid = g.interpolate_poses(times, T, np.array([0.05]))[0]
    rel = Rotation.from_matrix(T[0, :3, :3]).inv() * Rotation.from_matrix(T[1, :3, :3])
    half = Rotation.from_matrix(T[0, :3, :3]) * Rotation.from_rotvec(rel.as_rotvec() / 2)
    np.testing.assert_allclose(mid[:3, :3], half.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(mid[:3, 3], (T[0, :3, 3] + T[1, :3, 3]) / 2, atol=1e-12)


def test_interpolate_refuses_extrapolation():
    times = np.array([0.0, 1.0])
    T = random_poses(2)
    with pytest.raises(ValueError, match="no extrapolation"):
        g.interpolate_poses(times, T, np.array([1.5]))
    with pytest.raises(ValueError, match="no extrapolation"):
        g.interpolate_poses(times, T, np.array([-0.01]))
