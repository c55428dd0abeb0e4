"""The replay environment: spaces, episodes, actions, reward, ground-truth gating, registration, batching."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import viobench.env  # noqa: F401  (registers viobench/KITTI-v0)
from viobench.env import ENV_ID, ReplayEnv, make_kitti_env
from viobench.geometry import invert, pose_to_vec
from synthetic import make_sequence


@pytest.fixture(scope="module")
def seq():
    return make_sequence(25, size=(320, 192))


def _quiet_check(env):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)


def test_observation_layout(seq):
    env = ReplayEnv(seq)
    obs, info = env.reset()
    assert obs in env.observation_space
    assert obs["image"].shape == (192, 320) and obs["image"].dtype == np.uint8
    assert np.array_equal(obs["image"], seq.image(0, 0))
    assert "image_right" not in obs
    assert int(obs["image_valid"]) == 1 and int(obs["index"]) == 0 and float(obs["t"]) == 0.0
    assert obs["imu"].shape == (11, 6) and obs["imu"].dtype == np.float32
    assert obs["imu_mask"].sum() == 0  # frame 0 has no previous frame
    obs, *_ = env.step(np.zeros(6))
    assert int(obs["index"]) == 1
    assert obs["imu_mask"].tolist() == [1] * 11  # 100 Hz between 10 Hz frames, end points shared
    assert obs["imu_t"][0] == seq.timestamps[0] and obs["imu_t"][-1] == seq.timestamps[1]
    np.testing.assert_allclose(obs["imu"][:, :3], seq.imu.acc[0:11], rtol=1e-6)
    np.testing.assert_allclose(obs["imu"][:, 3:], seq.imu.gyro[0:11], rtol=1e-6, atol=1e-8)


def test_stereo_and_resize(seq):
    env = ReplayEnv(seq, stereo=True, image_size=(160, 96))
    obs, _ = env.reset()
    assert obs["image"].shape == (96, 160) and obs["image_right"].shape == (96, 160)
    assert obs in env.observation_space
    assert not np.array_equal(obs["image"], obs["image_right"])


def test_episode_slice_and_termination(seq):
    env = ReplayEnv(seq)
    obs, info = env.reset(options={"start": 5, "stop": 9})
    assert int(obs["index"]) == 5 and info["start"] == 5 and info["stop"] == 9
    seen, terminated, steps = [], False, 0
    while not terminated:
        obs, r, terminated, truncated, info = env.step(np.zeros(6))
        seen.append(int(obs["index"]))
        steps += 1
        assert truncated is False
    assert steps == 4 and seen == [6, 7, 8, 8]
    with pytest.raises(RuntimeError):
        env.step(np.zeros(6))
    with pytest.raises(ValueError):
        env.reset(options={"start": 9, "stop": 9})


def test_actions_compose_into_trajectory_and_reward(seq):
    env = ReplayEnv(seq, reveal_ground_truth=True)
    obs, info = env.reset(options={"start": 3})
    rewards, terminated = [], False
    cov = np.eye(6) * 0.01
    while not terminated:
        k = int(obs["index"])
        true = info["gt_relative"]
        obs, r, terminated, _, info = env.step({"pose": true + np.array([0.1, 0, 0, 0, 0, 0]) * (k % 2), "covariance": cov})
        rewards.append(r)
    assert rewards[0] == 0.0  # the first frame's action is unused
    np.testing.assert_allclose(rewards[1:], [-0.1 * (k % 2) for k in range(4, len(seq))], atol=1e-9)
    est = env.estimated_poses()
    assert est.shape == (len(seq) - 3, 4, 4)
    np.testing.assert_allclose(env.estimated_covariances()[2], cov)
    # exact actions would give the ground truth relative to the episode's first frame
    env.reset(options={"start": 3})
    for k in range(3, len(seq)):
        gt = env._info(k)["gt_relative"]  # noqa: SLF001 (the env's own truth)
        env.step(gt)
    P = seq.poses
    np.testing.assert_allclose(env.estimated_poses(), invert(P[3]) @ P[3:], atol=1e-9)
    assert np.isnan(env.estimated_covariances()).all()
    np.testing.assert_allclose(env.estimated_relative()[1:], pose_to_vec(invert(P[3:-1]) @ P[4:]), atol=1e-12)


def test_bad_actions(seq):
    env = ReplayEnv(seq)
    env.reset()
    with pytest.raises(ValueError):
        env.step(np.zeros(5))
    with pytest.raises(ValueError):
        env.step({"pose": np.zeros(6), "covariance": np.zeros((3, 3))})


def test_ground_truth_only_when_revealed(seq):
    for env in (ReplayEnv(seq), gym.make(ENV_ID, sequence=seq, corruption="all")):
        obs, info = env.reset(seed=1)
        _, _, _, _, info2 = env.step(np.zeros(6))
        for d in (info, info2):
            assert not any(k.startswith("gt") for k in d)
        assert set(obs) == {"image", "image_valid", "imu", "imu_mask", "imu_t", "t", "index"}
    env = ReplayEnv(seq, reveal_ground_truth=True)
    _, info = env.reset()
    np.testing.assert_allclose(info["gt_pose"], np.eye(4), atol=1e-12)


def test_sequence_without_imu_or_poses():
    s = make_sequence(6, imu=False, poses=False)
    env = gym.make(ENV_ID, sequence=s, corruption="imu_noise+imu_dropout")
    obs, info = env.reset()
    assert obs["imu_mask"].sum() == 0 and not obs["imu"].any()
    assert [c["episode"]["applied"] for c in info["corruptions"]] == [False, False]
    obs, r, *_ = env.step(np.zeros(6))
    obs, r, *_ = env.step(np.ones(6))
    assert r == 0.0 and obs["imu_mask"].sum() == 0
    _quiet_check(env)


@pytest.mark.parametrize("corruption", ["none", "occlusion", "blur", "frame_omission", "imu_noise",
                                        "imu_dropout", "all", "occlusion+imu_noise"])
def test_check_env_as_made(seq, corruption):
    env = gym.make(ENV_ID, sequence=seq, corruption=corruption)
    _quiet_check(env)
    # the spec rebuilds the same wrapper chain
    again = env.spec.make()
    assert [w.name for w in again.spec.additional_wrappers] == [w.name for w in env.spec.additional_wrappers]


def test_check_env_stereo_resized(seq):
    _quiet_check(gym.make(ENV_ID, sequence=seq, corruption="all", stereo=True, image_size=(160, 96),
                          reveal_ground_truth=True))


def test_sync_vector_env_steps_to_the_end(seq):
    vec = gym.vector.SyncVectorEnv([lambda: gym.make(ENV_ID, sequence=seq, corruption="all") for _ in range(4)])
    obs, info = vec.reset(seed=7, options={"start": 10, "stop": 20})
    assert obs["image"].shape == (4, 192, 320)
    done = np.zeros(4, dtype=bool)
    steps = 0
    while not done.all():
        obs, r, term, trunc, info = vec.step({"pose": np.zeros((4, 6)), "covariance": np.zeros((4, 6, 6))})
        done |= term
        steps += 1
    assert steps == 10 and term.all()
    vec.close()


def test_factory_direct_and_seed_validation(seq):
    env = make_kitti_env(seq, corruption="blur", seed=5)
    _, info = env.reset()
    assert info["seed"] == 5
    with pytest.raises(ValueError):
        make_kitti_env(seq, seed=-1)
    with pytest.raises(KeyError):
        make_kitti_env(seq, corruption="nonsense")


@pytest.mark.slow
def test_make_on_embedded_dataset_with_no_other_argument(prepared_04):
    env = gym.make(ENV_ID, sequence="04", corruption="all")
    obs, info = env.reset()
    assert obs["image"].shape == (370, 1226) and info["sequence"] == "04"
    assert info["source"] == "embedded-rendered"
    for _ in range(3):
        obs, *_ = env.step(np.zeros(6))
    assert obs in env.observation_space
    _quiet_check(env)
