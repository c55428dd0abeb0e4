"""The classical baselines (`stereo-vo`, `imu-only`, `ukf-vio`) on slices of embedded sequence 04."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from viobench.geometry import consecutive_relative, pose_to_vec
from viobench.metrics import evaluate_trajectory
from viobench.registry import create_model, list_models, sequence_info

cv2.setNumThreads(1)

MODELS = ("stereo-vo", "imu-only", "ukf-vio")
STOP = 80


def _run(name, corruption="none", stop=STOP, seed=0, params=None, **cfg):
    from viobench.baselines.episode import run_episode
    from viobench.env import make_kitti_env

    env = make_kitti_env("04", stereo=True, corruption=corruption, seed=seed, corruption_params=params)
    model = create_model(name, **cfg)
    base, _ = run_episode(model, env, 0, stop, seed=seed)
    gt = np.asarray(base.sequence.poses, dtype=np.float64)[0:stop]
    return base.estimated_poses(), base.estimated_relative(), base.estimated_covariances(), gt, model


@pytest.fixture(scope="module")
def clean_runs(prepared_04):
    return {name: _run(name) for name in MODELS}


def _rel_trans_err(est_rel, gt):
    gt_rel = pose_to_vec(consecutive_relative(gt))
    return np.linalg.norm(est_rel[1:, :3] - gt_rel[:, :3], axis=1)


def test_registered():
    names = list_models()
    for name in MODELS:
        assert name in names


def test_stereo_vo_accurate(clean_runs):
    est, rel, cov, gt, model = clean_runs["stereo-vo"]
    assert est.shape == (STOP, 4, 4) and np.all(np.isfinite(est))
    err = _rel_trans_err(rel, gt)
    assert np.mean(err) < 0.05, np.mean(err)  # ~1.3 m per frame at 04's speed
    m = evaluate_trajectory(gt, est)
    assert m.ate_trans_m.value < 0.5
    assert model.n_failed == 0
    assert np.all(np.isfinite(cov[1:])) and np.all(np.linalg.eigvalsh(cov[1:]) > 0)


def test_imu_only_drifts_more(clean_runs):
    est_i, rel_i, _, gt, _ = clean_runs["imu-only"]
    est_v, rel_v, _, _, _ = clean_runs["stereo-vo"]
    assert np.all(np.isfinite(est_i))
    ate_i = evaluate_trajectory(gt, est_i).ate_trans_m.value
    ate_v = evaluate_trajectory(gt, est_v).ate_trans_m.value
    assert ate_i > ate_v
    # but it is a sensible dead reckoning: the right speed at the start, the right direction overall
    assert np.mean(_rel_trans_err(rel_i, gt)[:10]) < 0.3


def test_ukf_vio_runs(clean_runs):
    est, rel, cov, gt, model = clean_runs["ukf-vio"]
    assert np.all(np.isfinite(est)) and np.all(np.isfinite(cov[1:]))
    assert model.n_updates > STOP // 2
    assert evaluate_trajectory(gt, est).ate_trans_m.value < 1.0
    assert np.mean(_rel_trans_err(rel, gt)) < 0.05


def test_imu_time_offset_brings_the_gyro_onto_the_frames(clean_runs):
    """The embedded IMU lags the frames by ~55 ms (scripts/imu_time_offset.py); re-timing its samples lowers
    ukf-vio's relative rotation error against the ground truth."""
    from viobench.geometry import invert
    from scipy.spatial.transform import Rotation

    def rot_err(rel, gt):
        g = np.array([invert(a) @ b for a, b in zip(gt[:-1], gt[1:])])
        e = [Rotation.from_rotvec(r[3:]).inv() * Rotation.from_matrix(x[:3, :3]) for r, x in zip(rel[1:], g)]
        return float(np.mean([x.magnitude() for x in e]))

    _, rel0, _, gt, _ = clean_runs["ukf-vio"]
    _, rel1, _, _, model = _run("ukf-vio", imu_time_offset=0.055)
    assert model.filter.time_offset == 0.055
    assert rot_err(rel1, gt) < 0.8 * rot_err(rel0, gt)


def test_ukf_vio_exposes_sigma_point_parameters(prepared_04):
    model = create_model("ukf-vio", alpha=0.5, beta=2.0, gamma=0.0)
    from viobench.env import make_kitti_env

    model.reset(sequence_info(make_kitti_env("04", stereo=True)), 0)
    assert model.points.alpha == 0.5 and model.points.gamma == 0.0
    assert model.points.kappa == pytest.approx(0.25 * 18 - 18)


@pytest.mark.parametrize("name", ["imu-only", "ukf-vio"])
def test_needs_T_cam0_imu(prepared_04, name):
    from viobench.env import make_kitti_env

    info = dataclasses.replace(sequence_info(make_kitti_env("04", stereo=True)), T_cam0_imu=None)
    with pytest.raises(ValueError, match="T_cam0_imu"):
        create_model(name).reset(info, 0)


def test_stereo_vo_needs_stereo(prepared_04):
    from viobench.env import make_kitti_env

    info = sequence_info(make_kitti_env("04", stereo=False))
    with pytest.raises(ValueError, match="stereo"):
        create_model("stereo-vo").reset(info, 0)


def test_deterministic(prepared_04, clean_runs):
    _, rel, cov, _, _ = _run("stereo-vo")
    assert np.array_equal(rel, clean_runs["stereo-vo"][1])
    assert np.array_equal(cov, clean_runs["stereo-vo"][2], equal_nan=True)


@pytest.mark.slow
@pytest.mark.parametrize("name", MODELS)
def test_all_corruptions_complete(prepared_04, name):
    est, rel, cov, gt, _ = _run(name, corruption="all", stop=60, seed=1)
    assert np.all(np.isfinite(est)) and np.all(np.isfinite(rel)) and np.all(np.isfinite(cov[1:]))
    again = _run(name, corruption="all", stop=60, seed=1)
    assert np.array_equal(rel, again[1])  # same seed, same outputs


@pytest.mark.slow
def test_omitted_frames_reacquire(prepared_04):
    params = {"frame_omission": {"fraction": 0.3}}
    est, rel, cov, gt, model = _run("stereo-vo", corruption="frame_omission", params=params)
    assert model.n_failed > 10  # the omitted frames
    assert evaluate_trajectory(gt, est).ate_trans_m.value < 1.5
    est_u, *_ = _run("ukf-vio", corruption="frame_omission", params=params)
    assert evaluate_trajectory(gt, est_u).ate_trans_m.value < 1.5


def test_ukf_vio_holds_at_a_quarter_of_the_frame_rate(prepared_04):
    """2.5 Hz: each update spans 4 intervals, measured against the clone composed over them (it diverged
    when the match was taken as one interval's motion)."""
    params = {"frame_rate_drop": {"keep_every": 4}}
    est, rel, cov, gt, model = _run("ukf-vio", corruption="frame_rate_drop", params=params)
    d = model.diagnostics()
    assert d["spanning_updates"] >= 15 and d["spanning_updates"] == d["updates"], d
    # from the first keyframe's update on (before it, the start's motion is not seen: 2.6 m lost at once)
    k = 8
    assert evaluate_trajectory(gt[k:], est[k:]).ate_trans_m.value < 0.2
    assert np.mean(_rel_trans_err(rel, gt)[k:]) < 0.05  # ~1.3 m per frame at 04's speed
    with pytest.raises(ValueError, match="max_gap"):
        create_model("ukf-vio", max_gap=0)


def test_stereo_vo_tracks_at_a_quarter_of_the_frame_rate(prepared_04):
    """2.5 Hz: the constant velocity comes from the motion since the keyframe over the time since it (taken as
    one interval's, it was 4x too fast, every later match looked implausible and the model lost track)."""
    params = {"frame_rate_drop": {"keep_every": 4}}
    est, rel, cov, gt, model = _run("stereo-vo", corruption="frame_rate_drop", params=params)
    assert [r for _, r in model.reasons if r != "no keyframe yet"] == []  # only the blanked frames failed
    k = 8  # from the first match on
    assert evaluate_trajectory(gt[k:], est[k:]).ate_trans_m.value < 0.5
    assert np.median(_rel_trans_err(rel, gt)[k:]) < 0.05


def test_imu_only_takes_its_velocity_over_the_time_the_first_match_spans(prepared_04):
    """2.5 Hz: the first visual match spans 4 intervals; divided by one, the velocity was 4x too fast."""
    params = {"frame_rate_drop": {"keep_every": 4}}
    est, rel, cov, gt, model = _run("imu-only", corruption="frame_rate_drop", params=params)
    assert np.mean(_rel_trans_err(rel, gt)[8:]) < 0.3  # ~1.3 m per frame at 04's speed (4x: ~3.9 m off)


@pytest.mark.slow
def test_total_imu_dropout(prepared_04):
    params = {"imu_dropout": {"rate": 1.0}}
    for name in ("imu-only", "ukf-vio"):
        est, rel, cov, gt, model = _run(name, corruption="imu_dropout", params=params, stop=30)
        assert np.all(np.isfinite(est)) and np.all(np.isfinite(cov[1:]))
        assert model.n_no_imu == 29
