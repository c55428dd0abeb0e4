"""Tests of the procedural street world and its renderer: determinism, clearance, geometry, trackability."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viobench.data.render import Renderer
from viobench.data.world import CAMERA_HEIGHT, build_world
from viobench.geometry import invert, kitti_rows_to_poses, make_pose, rotation_angle

K04 = np.array([[707.0912, 0, 601.8873], [0, 707.0912, 183.1104], [0, 0, 1.0]])
W04, H04 = 1226, 370
BASELINE = 0.537150653  # -P1[0,3] / P1[0,0] of sequence 04
DATA = Path(__file__).parent / "data"


def synthetic_drive(n: int = 260) -> np.ndarray:
    """Level drive at constant height: 120 m straight, a 60-degree right curve (1.5 deg/frame), straight.

    Camera y is 0 everywhere, so the road surface is the plane y = CAMERA_HEIGHT.
    """
    yaw, x, z = 0.0, 0.0, 0.0
    out = []
    for k in range(n):
        yaw += np.deg2rad(1.5) if 120 <= k < 160 else 0.0
        x += np.sin(yaw)
        z += np.cos(yaw)
        R = Rotation.from_euler("y", yaw).as_matrix()
        out.append(make_pose(R, [x, 0.0, z]))
    return np.array(out)


@pytest.fixture(scope="module")
def drive():
    return synthetic_drive()


@pytest.fixture(scope="module")
def world(drive):
    return build_world(drive, seed=7)


@pytest.fixture(scope="module")
def renderer(world):
    return Renderer(world, K04, W04, H04)


def right_of(T: np.ndarray, b: float = BASELINE) -> np.ndarray:
    S = np.eye(4)
    S[0, 3] = b
    return T @ S


def test_output_type_and_determinism(renderer, drive):
    a = renderer.render(drive[50])
    b = renderer.render(drive[50])
    assert a.dtype == np.uint8 and a.shape == (H04, W04)
    assert np.array_equal(a, b)
    c = renderer.render(drive[51])
    assert np.mean(a != c) > 0.2
    img, depth = renderer.render(drive[50], return_depth=True)
    assert np.array_equal(img, a)
    assert depth.dtype == np.float32 and depth.shape == (H04, W04)
    assert np.isinf(depth[0]).any() and np.isfinite(depth[-1]).all()
    assert 40 < a.mean() < 220 and a.std() > 20


def test_byte_identical_in_another_process(renderer, drive):
    T = drive[130]
    here = hashlib.sha256(renderer.render(T).tobytes()).hexdigest()
    code = (
        "import sys, hashlib, numpy as np\n"
        "sys.path.insert(0, %r)\n"
        "from test_render import synthetic_drive, K04, W04, H04\n"
        "from viobench.data.world import build_world\n"
        "from viobench.data.render import Renderer\n"
        "d = synthetic_drive()\n"
        "r = Renderer(build_world(d, seed=7), K04, W04, H04)\n"
        "print(hashlib.sha256(r.render(d[130]).tobytes()).hexdigest())\n"
    ) % str(Path(__file__).parent)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == here


def test_build_world_deterministic_and_seeded(drive, world):
    again = build_world(drive, seed=7)
    for name in ("seg_p0", "seg_p1", "seg_height", "seg_mat", "circ_c", "circ_r", "height", "road_da"):
        assert np.array_equal(getattr(world, name), getattr(again, name)), name
    for ta, tb in zip(world.textures, again.textures):
        assert np.array_equal(ta.image, tb.image)
    other = build_world(drive, seed=8)
    assert other.seg_p0.shape != world.seg_p0.shape or not np.allclose(other.seg_p0, world.seg_p0)
    assert not np.array_equal(other.textures[5].image, world.textures[5].image)


def test_world_has_content_and_keeps_clear_of_path(drive, world):
    assert world.n_buildings >= 10 and world.n_trees >= 10 and world.n_poles >= 5
    assert world.seg_height.min() >= 6.0 and world.seg_height.max() <= 20.0
    cams = drive[:, [0, 2], 3]
    assert world.segments_min_distance(cams) >= world.clearance - 1e-6
    assert world.segments_min_distance(world.path_xz) >= world.clearance - 1e-6


def test_clearance_on_a_crossing_loop():
    # a figure-eight-like path that crosses itself: nothing may stand on either pass
    t = np.linspace(0, 2 * np.pi, 500)
    x, z = 60 * np.sin(t), 40 * np.sin(2 * t)
    yaw = np.arctan2(np.gradient(x), np.gradient(z))
    poses = np.array([make_pose(Rotation.from_euler("y", a).as_matrix(), [xi, 0, zi])
                      for a, xi, zi in zip(yaw, x, z)])
    w = build_world(poses, seed=3)
    assert w.segments_min_distance(poses[:, [0, 2], 3]) >= w.clearance - 1e-6
    img = Renderer(w, K04, W04, H04).render(poses[100])
    assert img.std() > 15


def test_bottom_centre_depth_is_road_distance(renderer, drive):
    for k in (10, 140, 200):
        T = drive[k]
        _, depth = renderer.render(T, return_depth=True)
        for v in (H04 - 1, H04 - 40, 300):
            u = int(round(K04[0, 2]))
            ray = T[:3, :3] @ np.linalg.solve(K04, [u, v, 1.0])
            expect = CAMERA_HEIGHT / ray[1]  # camera z of the road point (ray has z = 1 in the camera)
            assert depth[v, u] == pytest.approx(expect, rel=0.03), (k, v)


def test_depth_is_multi_view_consistent(renderer, drive):
    # back-project frame A's depth, project into frame B (3 m ahead, rotated): B's depth agrees
    TA, TB = drive[135], drive[138]
    _, dA = renderer.render(TA, return_depth=True)
    _, dB = renderer.render(TB, return_depth=True)
    vs, us = np.mgrid[0:H04:7, 0:W04:7]
    z = dA[vs, us]
    ok = np.isfinite(z) & (z < 60)
    pts = np.linalg.solve(K04, np.stack([us[ok], vs[ok], np.ones(ok.sum())])) * z[ok]
    PB = (invert(TB) @ TA @ np.vstack([pts, np.ones(pts.shape[1])]))[:3]
    inb = PB[2] > 1
    uv = (K04 @ PB[:, inb]) / PB[2, inb]
    ub, vb = np.round(uv[0]).astype(int), np.round(uv[1]).astype(int)
    ins = (ub >= 0) & (ub < W04) & (vb >= 0) & (vb < H04)
    pred = PB[2, inb][ins]
    got = dB[vb[ins], ub[ins]]
    rel = np.abs(got - pred) / pred
    assert ins.sum() > 3000
    assert np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.85


def _rotation_error_deg(img0, img1, T0, T1):
    p0 = cv2.goodFeaturesToTrack(img0, maxCorners=2000, qualityLevel=0.01, minDistance=7)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(img0, img1, p0, None, winSize=(21, 21), maxLevel=3)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(img1, img0, p1, None, winSize=(21, 21), maxLevel=3)
    good = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - p0, axis=2).ravel() < 0.5)
    a, b = p0[good].reshape(-1, 2), p1[good].reshape(-1, 2)
    assert len(a) > 200
    E, mask = cv2.findEssentialMat(a, b, K04, method=cv2.RANSAC, prob=0.999, threshold=0.5)
    _, R, _, _ = cv2.recoverPose(E, a, b, K04, mask=mask)
    R_gt = (invert(T1) @ T0)[:3, :3]  # maps camera-0 coordinates to camera-1 coordinates, like recoverPose
    return float(np.rad2deg(rotation_angle(R.T @ R_gt)))


def test_feature_tracking_recovers_rotation(renderer, drive):
    for k in (60, 125, 150):  # straight, curve, curve
        T0, T1 = drive[k], drive[k + 1]
        err = _rotation_error_deg(renderer.render(T0), renderer.render(T1), T0, T1)
        assert err < 0.5, (k, err)


def test_feature_tracking_on_real_kitti_04_poses():
    poses = kitti_rows_to_poses(np.loadtxt(DATA / "kitti_04" / "poses" / "04.txt"))
    r = Renderer(build_world(poses, seed=0), K04, W04, H04)
    k = 150
    err = _rotation_error_deg(r.render(poses[k]), r.render(poses[k + 1]), poses[k], poses[k + 1])
    assert err < 0.5


def test_stereo_disparity_matches_depth(renderer, drive):
    T = drive[70]
    left, depth = renderer.render(T, return_depth=True)
    right = renderer.render(right_of(T))
    nd = 96
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=nd, blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = sgbm.compute(left, right).astype(np.float32) / 16.0
    f = K04[0, 0]
    region = np.isfinite(depth) & (depth > f * BASELINE / (nd - 2)) & (depth < 60)
    region[:, :nd] = False  # SGBM has no disparities at the left border
    valid = region & (disp > 0.5)
    assert valid.sum() / region.sum() > 0.5
    zd = f * BASELINE / disp[valid]
    rel = np.abs(zd - depth[valid]) / depth[valid]
    assert np.median(rel) < 0.05


def test_texture_everywhere(renderer, drive):
    for k in (20, 140):
        img = renderer.render(drive[k])
        pts = cv2.goodFeaturesToTrack(img, maxCorners=3000, qualityLevel=0.01, minDistance=5).reshape(-1, 2)
        assert len(pts) >= 300
        gx = np.minimum((pts[:, 0] / W04 * 4).astype(int), 3)
        gy = np.minimum((pts[:, 1] / H04 * 3).astype(int), 2)
        counts = np.bincount(gy * 4 + gx, minlength=12)
        assert (counts >= 5).sum() >= 9, counts
        assert (counts[8:] >= 5).all(), counts  # the whole bottom (road) row is trackable


def test_right_image_differs_by_parallax(renderer, drive):
    T = drive[30]
    left = renderer.render(T)
    right = renderer.render(right_of(T))
    assert not np.array_equal(left, right)
    # the far sky is the same in both (rotation-free shift; infinity has zero disparity)
    assert abs(float(left[:20].mean()) - float(right[:20].mean())) < 5
