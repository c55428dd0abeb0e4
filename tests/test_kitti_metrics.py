"""KITTI t_rel / r_rel: hand-built trajectories with known error, and a second, loop-based devkit rule."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viobench import metrics as vm
from viobench.geometry import kitti_rows_to_poses, make_pose
from viobench.kitti_metrics import KittiOdometry, kitti_odometry, kitti_segments, pool_kitti

POSES_04 = Path(__file__).parent / "data" / "kitti_04" / "poses" / "04.txt"
LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)


def straight(n: int, step: float = 1.0) -> np.ndarray:
    """n poses along x, `step` metres apart, identity rotation."""
    t = np.zeros((n, 3))
    t[:, 0] = step * np.arange(n)
    return make_pose(np.broadcast_to(np.eye(3), (n, 3, 3)), t)


def devkit_reference(gt, est, lengths=LENGTHS, step_size=10):
    """A second, deliberately plain transcription of evaluate_odometry.cpp (loops, 4x4 inverses, no sharing)."""
    dist = [0.0]
    for i in range(1, len(gt)):
        dx = gt[i][:3, 3] - gt[i - 1][:3, 3]
        dist.append(dist[-1] + math.sqrt(float(dx @ dx)))
    segments = []
    for first in range(0, len(gt), step_size):
        for length in lengths:
            last = -1
            for i in range(first, len(dist)):             # lastFrameFromSegmentLength
                if dist[i] > dist[first] + length:
                    last = i
                    break
            if last == -1:
                continue
            delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            delta_res = np.linalg.inv(est[first]) @ est[last]
            err = np.linalg.inv(delta_res) @ delta_gt
            a, e, i_ = err[0, 0], err[1, 1], err[2, 2]
            r = math.acos(max(min(0.5 * (a + e + i_ - 1.0), 1.0), -1.0))
            t = math.sqrt(err[0, 3] ** 2 + err[1, 3] ** 2 + err[2, 3] ** 2)
            segments.append((first, length, r / length, t / length))
    return segments


def pooled(segments):
    t = sum(s[3] for s in segments) / len(segments) * 100
    r = sum(s[2] for s in segments) / len(segments) * 180 / math.pi * 100
    return t, r


def drifting(gt: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = len(gt)
    est = gt.copy()
    est[:, :3, :3] = gt[:, :3, :3] @ Rotation.from_rotvec(np.cumsum(rng.normal(0, 2e-3, (n, 3)), 0)).as_matrix()
    est[:, :3, 3] = 1.02 * gt[:, :3, 3] + np.cumsum(rng.normal(0, 0.05, (n, 3)), 0)
    return est


def test_scale_error_on_straight_line_known_value():
    """1 m steps, 1001 frames, estimate 1 % too long: each segment spans L+1 m (first frame strictly beyond)."""
    gt = straight(1001)
    est = straight(1001, 1.01)
    r = kitti_odometry(gt, est)
    per, total, count = {}, 0.0, 0
    for L in LENGTHS:
        n_first = len(range(0, 1001 - (L + 1), 10))      # first + L + 1 <= 1000
        per[L] = 0.01 * (L + 1) / L * 100
        total += n_first * per[L]
        count += n_first
    assert r.n_segments == count
    assert r.t_rel_pct == pytest.approx(total / count, rel=1e-9)
    assert r.r_rel_deg_per_100m == pytest.approx(0.0, abs=1e-9)
    for s in r.per_length:
        assert s.t_rel_pct == pytest.approx(per[int(s.length_m)], rel=1e-9)
    assert r.too_short_m == []


def test_heading_drift_on_straight_line_known_value():
    """Same positions, estimate turning by delta rad per frame about z: r_err of a segment = (L+1) delta."""
    delta = 1e-4
    gt = straight(1001)
    est = gt.copy()
    est[:, :3, :3] = Rotation.from_rotvec(np.outer(np.arange(1001) * delta, [0, 0, 1])).as_matrix()
    r = kitti_odometry(gt, est)
    total, count = 0.0, 0
    for L in LENGTHS:
        n_first = len(range(0, 1001 - (L + 1), 10))
        total += n_first * (L + 1) * delta / L
        count += n_first
    assert r.r_rel_deg_per_100m == pytest.approx(total / count * 180 / math.pi * 100, rel=1e-6)


def test_too_short_lengths_are_reported():
    r = kitti_odometry(straight(351), straight(351, 1.01))     # 350 m: 100-300 m segments only
    assert r.too_short_m == [400.0, 500.0, 600.0, 700.0, 800.0]
    assert [s.n_segments for s in r.per_length][3:] == [0] * 5
    assert all(s.t_rel_pct is None for s in r.per_length[3:])
    tiny = kitti_odometry(straight(60), straight(60, 1.01))    # 59 m: nothing at all
    assert tiny.t_rel_pct is None and tiny.r_rel_deg_per_100m is None and tiny.n_segments == 0
    assert tiny.too_short_m == [float(L) for L in LENGTHS]
    m = vm.evaluate_trajectory(straight(60), straight(60, 1.01), alignment="none")  # collinear: no Umeyama
    assert m.values()["t_rel_pct"] is None


def test_matches_independent_devkit_on_real_ground_truth():
    gt = kitti_rows_to_poses(np.loadtxt(POSES_04))
    est = drifting(gt, 0)
    ref = devkit_reference(list(gt), list(est))
    seg = kitti_segments(gt, est)
    assert [(int(f), int(L)) for f, L in zip(seg.first, seg.length_m)] == [(s[0], s[1]) for s in ref]
    np.testing.assert_allclose(seg.r_err_rad_per_m, [s[2] for s in ref], rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(seg.t_err_per_m, [s[3] for s in ref], rtol=1e-9)
    r = kitti_odometry(gt, est)
    t_ref, r_ref = pooled(ref)
    assert r.t_rel_pct == pytest.approx(t_ref, rel=1e-9)
    assert r.r_rel_deg_per_100m == pytest.approx(r_ref, rel=1e-9)


def test_matches_independent_devkit_on_long_curvy_path():
    """A 1200 m synthetic drive (all eight lengths present), with a random heading and varying speed."""
    rng = np.random.default_rng(1)
    n = 1300
    yaw = np.cumsum(rng.normal(0, 0.02, n))
    speed = rng.uniform(0.5, 1.4, n)
    pos = np.cumsum(np.stack([speed * np.cos(yaw), speed * np.sin(yaw), rng.normal(0, 0.01, n)], 1), 0)
    gt = make_pose(Rotation.from_euler("z", yaw[:, None]).as_matrix(), pos)
    est = drifting(gt, 2)
    ref = devkit_reference(list(gt), list(est))
    r = kitti_odometry(gt, est)
    assert r.too_short_m == []
    t_ref, r_ref = pooled(ref)
    assert r.n_segments == len(ref)
    assert r.t_rel_pct == pytest.approx(t_ref, rel=1e-9)
    assert r.r_rel_deg_per_100m == pytest.approx(r_ref, rel=1e-9)
    for s in r.per_length:
        sub = [x for x in ref if x[1] == s.length_m]
        assert s.n_segments == len(sub)
        assert s.t_rel_pct == pytest.approx(pooled(sub)[0], rel=1e-9)
    # Pooling two sequences = the mean over the union of their segments (the devkit's overall figure).
    gt2, est2 = gt[:500], est[:500]
    p = pool_kitti([r, kitti_odometry(gt2, est2)])
    t_all, r_all = pooled(ref + devkit_reference(list(gt2), list(est2)))
    assert p.t_rel_pct == pytest.approx(t_all, rel=1e-9)
    assert p.r_rel_deg_per_100m == pytest.approx(r_all, rel=1e-9)
    assert p.averaging == "pooled"


def test_unaligned_and_invariant_to_rigid_offset():
    gt = kitti_rows_to_poses(np.loadtxt(POSES_04))
    est = drifting(gt, 3)
    offset = make_pose(Rotation.from_rotvec([0.2, 0.5, -1.0]).as_matrix(), [100.0, -20.0, 3.0])
    a, b = kitti_odometry(gt, est), kitti_odometry(gt, offset @ est)
    assert b.t_rel_pct == pytest.approx(a.t_rel_pct, rel=1e-8)
    assert b.r_rel_deg_per_100m == pytest.approx(a.r_rel_deg_per_100m, rel=1e-8)
    m = KittiOdometry()
    m.process_data((gt, est))
    assert m.get_statistic("t_rel") == a.t_rel_pct and m.get_statistic("r_rel") == a.r_rel_deg_per_100m
    for alignment in ("se3", "sim3", "origin", "none"):    # the KITTI numbers ignore the ATE alignment
        assert vm.evaluate_trajectory(gt, est, alignment).t_rel_pct.value == a.t_rel_pct
