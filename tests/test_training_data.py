"""Training samples: the per-frame cache gives the env's own windows, an IMU-only corruption keeps the clean
images, the mirror augmentation is the reflection that scipy computes, the photometric one the gain-gamma
curve, prefetching changes no batch, the speed-balanced sample draws each speed bin by its weight."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viobench.baselines import training_data as D
from viobench.data.cache import T_cam0_imu

MINI = Path(__file__).parent / "data" / "kitti_mini"


@pytest.fixture(scope="module")
def data():
    return D.TrainingData(["06"], (96, 32), 1, dataset="kitti", root=str(MINI))


def _same(a: dict, b: dict) -> None:
    for key in ("images", "imu", "imu_mask", "target", "valid"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_cached_windows_equal_the_envs(data):
    fresh = D.TrainingData(["06"], (96, 32), 2, dataset="kitti", root=str(MINI), cache=False)
    first = {k: data.window("06", k) for k in (5, 6, 7)}  # reads through the env, fills the cache
    assert data._cached("06", 7, 2)  # frames 5..7 and intervals 6, 7 are cached: a 2-pair window needs no env
    _same(data.window("06", 7, length=2), fresh.window("06", 7))
    for k, w in first.items():
        _same(data.window("06", k), w)


def test_imu_only_corruption_keeps_clean_images_and_changes_the_imu(data):
    clean = data.window("06", 12)
    noisy = data.window("06", 12, corruption="imu_noise", seed=3)
    np.testing.assert_array_equal(noisy["images"], clean["images"])
    assert not np.array_equal(noisy["imu"], clean["imu"])
    blurred = data.window("06", 12, corruption="blur", seed=3)
    assert not np.array_equal(blurred["images"], clean["images"])
    assert D.imu_only("imu_noise+imu_dropout") and not D.imu_only("occlusion+imu_noise") and not D.imu_only("all")


def _mirror_matrix() -> np.ndarray:
    return np.diag([-1.0, 1.0, 1.0])  # camera 0: x right


def test_mirrored_target_is_the_reflected_pose():
    rng = np.random.default_rng(0)
    M = _mirror_matrix()
    for _ in range(20):
        t, r = rng.normal(size=3), rng.normal(size=3) * 0.3
        w = {"images": np.zeros((2, 4, 6), np.uint8), "imu": np.zeros((1, 11, 6), np.float32),
             "target": np.r_[t, r][None]}
        m = D.mirror(w)["target"][0]
        R = M @ Rotation.from_rotvec(r).as_matrix() @ M
        np.testing.assert_allclose(m[:3], M @ t, atol=1e-12)
        np.testing.assert_allclose(m[3:], Rotation.from_matrix(R).as_rotvec(), atol=1e-9)


def test_mirrored_imu_agrees_with_the_mirrored_camera_motion():
    """The reflected gyro, taken into camera 0 with the embedded T_cam0_imu, turns the camera as the reflected
    camera rotation does (to the calibration's misalignment from the pure axis swap), and the reflected
    specific force is the reflected camera-frame force."""
    R_ci = T_cam0_imu("04")[:3, :3]
    M = _mirror_matrix()
    rng = np.random.default_rng(1)
    for _ in range(20):
        imu = rng.normal(size=6).astype(np.float32) * np.array([2, 2, 2, 0.2, 0.2, 0.2], np.float32)
        w = D.mirror({"images": np.zeros((2, 4, 6), np.uint8), "imu": imu[None, None], "target": np.zeros((1, 6))})
        f, g = imu[:3].astype(float), imu[3:].astype(float)
        f2, g2 = w["imu"][0, 0, :3].astype(float), w["imu"][0, 0, 3:].astype(float)
        R_cam = R_ci @ Rotation.from_rotvec(g).as_matrix() @ R_ci.T
        R_cam2 = R_ci @ Rotation.from_rotvec(g2).as_matrix() @ R_ci.T
        err = Rotation.from_matrix((M @ R_cam @ M).T @ R_cam2).magnitude()
        assert err < 0.05 * np.linalg.norm(g) + 1e-6
        np.testing.assert_allclose(R_ci @ f2, M @ (R_ci @ f), atol=0.05 * np.linalg.norm(f))
    img = np.zeros((1, 3, 5), np.uint8)
    img[0, 1, 0] = 255
    assert D.mirror({"images": img, "imu": np.zeros((1, 1, 6), np.float32), "target": np.zeros((1, 6))})[
        "images"][0, 1, 4] == 255


def test_prefetched_batches_equal_the_direct_ones(data):
    specs = [[("06", 10 + b, "none" if b % 2 else "blur", 100 + b, b == 1), ("06", 30 - b, "imu_noise", b, False)]
             for b in range(4)]
    direct = list(D.EpochBatches(data, specs, prefetch=False))
    ahead = list(D.EpochBatches(data, specs, prefetch=True))
    late = list(D.EpochBatches(data, specs, start=2, prefetch=True))
    assert [b for b, _ in direct] == [0, 1, 2, 3] and [b for b, _ in late] == [2, 3]
    for (_, x), (_, y) in zip(direct, ahead):
        for key in x:
            np.testing.assert_array_equal(x[key], y[key])
    np.testing.assert_array_equal(late[0][1]["images"], direct[2][1]["images"])
    np.testing.assert_array_equal(direct[1][1]["images"][0], D.collate([D.mirror(data.window("06", 11))])["images"][0])
    assert np.array_equal(direct[1][1]["images"][0, :, :, ::-1], D.collate([data.window("06", 11)])["images"][0])


def test_extra_worlds_are_refused_where_they_do_not_exist():
    with pytest.raises(ValueError, match="only for the embedded dataset"):
        D.TrainingData(["06"], (96, 32), 1, dataset="kitti", root=str(MINI), worlds=2)
    with pytest.raises(ValueError, match="worlds must be >= 1"):
        D.TrainingData(["06"], (96, 32), 1, dataset="kitti", root=str(MINI), worlds=0)
    from viobench.baselines.training import RECIPES, Recipe

    with pytest.raises(ValueError, match="worlds must be an integer >= 1"):
        Recipe(worlds=0)
    assert "worlds" not in Recipe().to_dict()  # the default leaves old sidecars matching
    assert RECIPES["cpu"].to_dict()["worlds"] == RECIPES["ablation"].to_dict()["worlds"] == 2
    assert "worlds" not in RECIPES["paper"].to_dict()


@pytest.mark.slow
def test_a_second_world_doubles_the_scenery_not_the_motion(prepared_04):
    from viobench.baselines.training import RECIPES

    data = D.TrainingData(["04"], (96, 32), 1, worlds=2)
    assert list(data.seqs) == ["04", D.world_key("04", 1)] == ["04", "04.w1"] and data.val_names == ["04"]
    recipe = RECIPES["cpu"].replace(pairs_per_epoch=40, sequences=("04",))
    idx = D.training_index(data, recipe, 1)
    by_world = {key: [k for n, k in idx if n == key] for key in data.seqs}
    assert len(by_world["04"]) == len(by_world["04.w1"]) == 20  # the epoch's pairs shared by the worlds
    assert by_world["04"] != by_world["04.w1"]  # each world's subsample has its own phase
    a, b = data.window("04", 120), data.window("04.w1", 120)
    for key in ("imu", "imu_mask", "target", "valid"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert np.abs(a["images"].astype(int) - b["images"]).mean() > 10


def test_photometric_is_the_gain_and_gamma_curve_on_every_frame(data):
    import cv2

    w = data.window("06", 12)
    assert w["images"].dtype == np.uint8
    same = D.photometric(w, 1.0, 1.0)
    np.testing.assert_array_equal(same["images"], w["images"])
    bright = D.photometric(w, 1.25, 1.0)
    for f, g in zip(w["images"], bright["images"]):  # gamma 1: OpenCV's saturating scale is the oracle
        np.testing.assert_array_equal(g, cv2.convertScaleAbs(f, alpha=1.25))
    dark = D.photometric(w, 0.8, 1.3)
    x = w["images"].astype(np.float64) / 255.0
    want = np.clip(255.0 * 0.8 * x ** 1.3, 0, 255)
    assert np.abs(dark["images"] - want).max() <= 0.5 + 1e-9 and not np.array_equal(dark["images"], w["images"])
    for key in ("imu", "imu_mask", "target"):
        np.testing.assert_array_equal(dark[key], w[key])


def test_photometric_draws_are_seeded_and_in_range_and_none_when_off():
    rng = np.random.default_rng(5)
    assert D.photometric_draws(rng, 4, 0.0) == [None] * 4
    assert rng.random() == np.random.default_rng(5).random()  # p = 0 draws nothing: earlier batches stay
    a = D.photometric_draws(np.random.default_rng([0, 3]), 2000, 0.5)
    assert a == D.photometric_draws(np.random.default_rng([0, 3]), 2000, 0.5)
    on = [d for d in a if d is not None]
    assert 900 < len(on) < 1100
    g, c = np.array(on).T
    assert D.PHOTO_GAIN[0] <= g.min() and g.max() <= D.PHOTO_GAIN[1]
    assert np.all(np.abs(np.log(c)) <= D.PHOTO_LOG_GAMMA)
    from viobench.baselines.training import Recipe

    with pytest.raises(ValueError, match="photometric is a probability"):
        Recipe(photometric=1.5)
    assert "photometric" not in Recipe().to_dict() and Recipe(photometric=0.5).to_dict()["photometric"] == 0.5


def test_batches_apply_the_photometric_spec(data):
    specs = [[("06", 14, "none", 0, False, (0.8, 1.2)), ("06", 15, "none", 0, True, None)]]
    (_, batch), = list(D.EpochBatches(data, specs, prefetch=False))
    want = D.collate([D.photometric(data.window("06", 14), 0.8, 1.2)])["images"][0]
    np.testing.assert_array_equal(batch["images"][0], want)
    np.testing.assert_array_equal(batch["images"][1], D.collate([D.mirror(data.window("06", 15))])["images"][0])


class _Poses:
    """A stand-in for TrainingData: sequences with poses only (what `training_index` reads)."""

    def __init__(self, speeds: dict[str, np.ndarray]):
        self.seqs = {}
        for name, v in speeds.items():
            P = np.tile(np.eye(4), (len(v) + 1, 1, 1))
            P[1:, 2, 3] = np.cumsum(v)  # straight ahead at speed v[j] over frames j -> j + 1
            self.seqs[name] = type("S", (), {"poses": P})()

    def length(self, name: str) -> int:
        return len(self.seqs[name].poses)


def test_window_speeds_and_weights_match_a_direct_count():
    rng = np.random.default_rng(2)
    v = rng.uniform(0.0, 2.0, size=60)
    P = _Poses({"a": v}).seqs["a"].poses
    ends = np.arange(3, 61)
    want = [np.mean([np.linalg.norm(P[j + 1, :3, 3] - P[j, :3, 3]) for j in range(k - 3, k)]) for k in ends]
    np.testing.assert_allclose(D.window_speeds(P, ends, 3), want, rtol=1e-12)
    speeds = rng.uniform(0.0, 1.0, size=500)
    np.testing.assert_array_equal(D.speed_weights(speeds, 0.0), np.ones(500))
    w = D.speed_weights(speeds, 1.0)
    bins = np.floor(speeds / D.SPEED_BIN).astype(int)
    per_bin = [w[bins == b].sum() for b in np.unique(bins)]
    np.testing.assert_allclose(per_bin, 1.0)  # balance 1: every occupied bin weighs the same


def test_speed_balanced_index_oversamples_rare_speeds_and_is_seeded():
    from viobench.baselines.training import Recipe

    # 900 slow frames (0.6 m/frame) and 100 fast ones (2.6 m/frame); validation is the last 10 %
    data = _Poses({"s": np.r_[np.full(450, 0.6), np.full(100, 2.6), np.full(450, 0.6)]})
    recipe = Recipe(pairs_per_epoch=200, val_frames=None)

    def fast_share(r, epoch=0):
        idx = D.training_index(data, r, 1, epoch)
        assert len(idx) == 200 and all(1 <= k < 900 for _, k in idx)
        return np.mean([450 < k <= 550 for _, k in idx])

    assert abs(fast_share(recipe) - 100 / 899) < 0.01  # off: evenly spaced, the split's own share
    half, full = recipe.replace(speed_balance=0.5), recipe.replace(speed_balance=1.0)
    want_half = 100 * 100 ** -0.5 / (100 * 100 ** -0.5 + 799 * 799 ** -0.5)
    assert abs(fast_share(half) - want_half) < 0.01 and abs(fast_share(full) - 0.5) < 0.01
    assert D.training_index(data, half, 1, 1) == D.training_index(data, half, 1, 1)  # seeded
    assert D.training_index(data, half, 1, 0) != D.training_index(data, half, 1, 1)  # a new phase each epoch
    with pytest.raises(ValueError, match="speed_balance is an exponent"):
        Recipe(speed_balance=2.0)
    assert "speed_balance" not in Recipe().to_dict() and half.to_dict()["speed_balance"] == 0.5
