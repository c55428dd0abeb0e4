"""ORB-SLAM3 as a peer: settings from the sequence, the extra's one-line error, causal online output, tracking
diagnostics in the record, and a native crash that fails only its own cell."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest

from viobench import registry
from viobench.baselines import orbslam3
from viobench.baselines.orbslam3_settings import settings_values, write_settings
from viobench.geometry import invert, pose_to_vec
from viobench.model_api import SequenceInfo

MINI = Path(__file__).parent / "data" / "kitti_mini"
HAVE = orbslam3.available() is None
needs_orbslam3 = pytest.mark.skipif(not HAVE, reason="pyorbslam3 (the orbslam3 extra) is not installed")
FRAMES = (0, 40)


def info_04() -> SequenceInfo:
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]
    K = np.array([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]])
    return SequenceInfo(name="04", num_frames=271, image_size=(1226, 370), K=K, baseline_m=0.5371506, T_cam0_imu=T,
                        has_imu=True, stereo=True, imu_window=11, imu_rate_hz=100.0, frame_rate_hz=9.6)


def test_settings_come_from_the_sequence_and_keep_their_yaml_types(tmp_path):
    info = info_04()
    path = write_settings(tmp_path / "s.yaml", info, inertial=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)  # the reader ORB-SLAM3 uses
    assert fs.getNode("Camera.type").string() == "PinHole" and fs.getNode("File.version").empty()
    for key, value in settings_values(info, inertial=True).items():
        node = fs.getNode(key)
        if isinstance(value, str):
            assert node.isString() and node.string() == value, key
        elif isinstance(value, int):
            assert node.isInt() and int(node.real()) == value, key  # ORB-SLAM3 aborts on a real where an int goes
        elif isinstance(value, float):
            assert node.isReal() and node.real() == pytest.approx(value, rel=1e-9), key
    assert fs.getNode("Camera.fx").real() == pytest.approx(info.K[0, 0])
    assert fs.getNode("Camera.cy").real() == pytest.approx(info.K[1, 2])
    assert fs.getNode("Camera.bf").real() == pytest.approx(info.baseline_m * info.K[0, 0])
    assert fs.getNode("Camera.fps").real() == 10 and fs.getNode("Camera.width").real() == 1226
    T_b_c1 = fs.getNode("Tbc").mat()
    np.testing.assert_allclose(T_b_c1 @ info.T_cam0_imu, np.eye(4), atol=1e-6)
    assert fs.getNode("IMU.Frequency").isInt() and fs.getNode("IMU.Frequency").real() == 100
    assert "Tbc" not in settings_values(info, inertial=False)


def test_settings_refuse_a_sequence_without_what_the_mode_needs():
    import dataclasses

    with pytest.raises(ValueError, match="right camera"):
        settings_values(dataclasses.replace(info_04(), stereo=False), inertial=False)
    with pytest.raises(ValueError, match="IMU"):
        settings_values(dataclasses.replace(info_04(), has_imu=False, T_cam0_imu=None), inertial=True)


def test_both_models_are_listed_with_or_without_the_extra():
    names = registry.list_models()
    assert "orbslam3-stereo" in names and "orbslam3-stereo-inertial" in names
    assert registry.get_model_entry("orbslam3-stereo-inertial").requires == ("stereo", "imu")


def test_without_the_extra_running_one_is_a_one_line_error_naming_it(monkeypatch, tmp_path, capsys):
    from viobench.cli import main

    monkeypatch.setattr(orbslam3, "available", lambda: "ORB-SLAM3 is an optional extra: "
                        "pip install 'viobench[orbslam3]' (pyorbslam3 does not import: No module named 'pyorbslam3')")
    rc = main(["run", "--model", "orbslam3-stereo", "--sequences", "04", "--results", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "pip install 'viobench[orbslam3]'" in err[0]
    assert not (tmp_path / "r").exists()


def test_a_missing_vocabulary_file_is_refused_before_any_cell(tmp_path):
    problems = orbslam3.preflight(["orbslam3-stereo"], {"vocabulary": str(tmp_path / "nope.txt")})
    assert any("nope.txt: no such file" in p for p in problems)


# ------------------------------------------------------------------ with ORB-SLAM3
@pytest.fixture(scope="module")
def vocabulary(tmp_path_factory) -> Path:
    """A small vocabulary (k=8, L=3) from the 51 real KITTI frames of tests/data (training split, 06)."""
    from viobench.baselines.orb_vocab import build_vocabulary, orb_descriptors

    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
              for p in sorted((MINI / "sequences" / "06" / "image_0").glob("*.png"))]
    vocab = build_vocabulary([orb_descriptors([im]) for im in images], k=8, L=3, seed=0)
    path = tmp_path_factory.mktemp("vocab") / "small.txt"
    vocab.save_text(path)
    return path


class Recording(orbslam3.OrbSlam3):
    """ORB-SLAM3 stereo that keeps, per step, the online pose ORB-SLAM3 returned and what was output."""

    def reset(self, info, seed):
        super().reset(info, seed)
        self.log = []

    def _track(self, obs, t):
        res = super()._track(obs, t)
        self.log.append((int(obs["index"]), res.state.name, None if res.pose_wc is None else np.array(res.pose_wc)))
        return res

    def step(self, obs):
        est = super().step(obs)
        self.log[-1] = (*self.log[-1], np.array(est.pose))
        return est


class CrashesAtFrame12(orbslam3.OrbSlam3):
    def step(self, obs):
        if int(obs["index"]) == 12:
            os.kill(os.getpid(), signal.SIGSEGV)
        return super().step(obs)


@needs_orbslam3
@pytest.mark.slow
def test_online_poses_are_output_causally_and_never_rewritten(prepared_04, vocabulary):
    from viobench.data import open_sequence
    from viobench.env import make_kitti_env
    from viobench.model_api import sequence_info

    env = make_kitti_env(open_sequence("04", progress=False), stereo=True)
    obs, _ = env.reset(options={"start": FRAMES[0], "stop": FRAMES[1]})
    model = Recording(vocabulary=str(vocabulary), pace=0)
    model.reset(sequence_info(env), 0)
    k_snap, snapshot, done = 20, None, False
    while not done:
        est = model.step(obs)
        obs, _, done, _, _ = env.step(est.as_action())
        if len(model.log) == k_snap + 1:
            snapshot = env.unwrapped.estimated_poses().copy()
    final = env.unwrapped.estimated_poses()
    # what was output up to frame k is what it stays once the run has gone on past k
    np.testing.assert_array_equal(final[: len(snapshot)], snapshot)
    # each tracked step's output is the relative pose of ORB-SLAM3's online poses, as they were then
    checked = 0
    for (_, s0, T0, _), (_, s1, T1, out) in zip(model.log, model.log[1:]):
        if s0 == "OK" and s1 == "OK" and T0 is not None and T1 is not None:
            np.testing.assert_allclose(out, pose_to_vec(invert(T0) @ T1), atol=1e-9)
            checked += 1
    d = model.diagnostics()
    assert checked >= 30 and d["tracked_ok_fraction"] >= 0.9 and d["maps"] == 1, d
    # the trajectory moved forward like the car: 04 goes ~1 m a frame
    assert np.linalg.norm(final[-1][:3, 3]) > 20


@needs_orbslam3
@pytest.mark.slow
def test_viobench_run_records_the_tracking_diagnostics(prepared_04, vocabulary, tmp_path):
    from viobench.cli import main

    out = tmp_path / "r"
    rc = main(["run", "--model", "orbslam3-stereo", "--sequences", "04", "--frames", f"{FRAMES[0]}:{FRAMES[1]}",
               "--config", f"vocabulary={vocabulary}", "--config", "pace=0", "--results", str(out), "--quiet"])
    assert rc == 0
    (path,) = (out / "records").glob("orbslam3-stereo_*.json")
    rec = json.loads(path.read_text())
    d = rec["diagnostics"]
    assert rec["status"]["state"] == "ok" and d["mode"] == "stereo" and d["frames_fed"] == FRAMES[1] - FRAMES[0]
    assert 0.9 <= d["tracked_ok_fraction"] <= 1.0 and d["maps"] >= 1 and d["realtime_factor"] > 0
    assert rec["metrics"]["ate_trans_m"] is not None  # 40 m: shorter than the devkit's 100 m segments


@needs_orbslam3
@pytest.mark.slow
def test_a_segfault_in_orbslam3_fails_its_cell_and_the_others_complete(prepared_04, vocabulary, tmp_path):
    from viobench.grid import make_cells, run_grid

    registry.register_model("t-orb-crash", requires=("stereo",), override=True, inertial=False)(CrashesAtFrame12)
    try:
        cfg = {"vocabulary": str(vocabulary), "pace": 0}
        cells = make_cells(["t-orb-crash", "orbslam3-stereo"], ["none"], sequences=["04"], frames=(0, 20),
                           model_config=cfg, progress=False)
        s = run_grid(cells, tmp_path, progress=False)
    finally:
        registry.unregister_model("t-orb-crash")
    by = {r.model["name"]: r for r in s.records}
    crashed = by["t-orb-crash"]
    assert not crashed.ok and crashed.status["error_type"] == "WorkerCrashed" and crashed.status["frame"] == 12
    assert "killed by SIGSEGV" in crashed.reason
    assert by["orbslam3-stereo"].ok and by["orbslam3-stereo"].diagnostics["frames_fed"] == 20


# ------------------------------------------------------------------ the state machine, on a scripted ORB-SLAM3
class _State:
    def __init__(self, name):
        self.name = name


class _Res:
    def __init__(self, state, pose):
        self.state, self.pose_wc = _State(state), pose
        self.pose_valid = pose is not None


class FakeSlam:
    """Replays a script of (state, T_w_cam or None, map_changed, imu_initialised) per fed frame."""

    def __init__(self, script):
        self.script, self.k = list(script), -1

    def track_stereo(self, left, right, t, imu=None):
        self.k += 1
        state, pose, _, _ = self.script[self.k]
        return _Res(state, None if pose is None else np.array(pose))

    def map_changed(self):
        return self.script[self.k][2]

    def imu_initialized(self):
        return self.script[self.k][3]

    def shutdown(self):
        pass


class Scripted(orbslam3.OrbSlam3):
    script: list = []

    def _open_slam(self, info, work):
        self.vocabulary_path = "fake.txt"
        return FakeSlam(self.script)


def drive(monkeypatch, script, valid=None, inertial=False):
    """The composed trajectory (N, 4, 4) and the model, for a script; 1 m a frame along z, 0.1 s a frame."""
    from viobench.geometry import integrate_relative, vec_to_pose

    monkeypatch.setattr(orbslam3, "available", lambda: None)
    model = Scripted(inertial=inertial, pace=0)
    model.script = [s for s, v in zip(script, valid or [1] * len(script)) if v]
    with pytest.warns(UserWarning) if inertial else _nothing():
        model.reset(info_04(), 0)
    outs = []
    img = np.zeros((4, 4), np.uint8)
    for k, v in enumerate(valid or [1] * len(script)):
        obs = {"t": np.float64(0.1 * k), "image_valid": np.int64(v), "image": img, "image_right": img,
               "imu": np.zeros((11, 6), np.float32), "imu_mask": np.zeros(11, np.uint8), "imu_t": np.zeros(11)}
        outs.append(model.step(obs).pose)
    return integrate_relative(np.array([vec_to_pose(v) for v in outs[1:]])), model


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def at(z, yaw=0.0):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", yaw).as_matrix()
    T[2, 3] = z
    return T


def test_tracked_frames_compose_to_orbslam3s_online_trajectory(monkeypatch):
    traj, m = drive(monkeypatch, [("OK", at(k), False, False) for k in range(6)])
    np.testing.assert_allclose(traj[:, 2, 3], np.arange(6.0), atol=1e-12)
    d = m.diagnostics()
    assert d["tracked_ok_fraction"] == 1.0 and d["maps"] == 1 and d["bridged_frames"] == 0


def test_an_omitted_frame_is_constant_velocity_and_corrected_on_the_next_tracked_frame(monkeypatch):
    script = [("OK", at(k * (1 + 0.5 * (k >= 3))), False, False) for k in range(6)]  # speeds up at frame 3
    traj, m = drive(monkeypatch, script, valid=[1, 1, 1, 0, 1, 1])
    assert traj[3, 2, 3] == pytest.approx(3.0)  # the omitted frame: the last motion, 1 m
    np.testing.assert_allclose(traj[[4, 5], 2, 3], [6.0, 7.5], atol=1e-12)  # back on ORB-SLAM3's poses
    assert m.diagnostics()["frames_omitted"] == 1 and m.diagnostics()["frames_fed"] == 5


def test_a_new_map_after_a_loss_is_bridged_not_restarted(monkeypatch):
    script = [("OK", at(k), False, False) for k in range(4)] + [("RECENTLY_LOST", at(4), False, False),
                                                               ("LOST", None, False, False),
                                                               ("NOT_INITIALIZED", None, False, False)]
    script += [("OK", at(k - 7, yaw=0.0) @ np.eye(4), False, False) for k in range(7, 11)]  # new map, new origin
    traj, m = drive(monkeypatch, script)
    z = traj[:, 2, 3]
    np.testing.assert_allclose(np.diff(z), np.ones(10), atol=1e-12)  # 1 m a frame throughout: no jump, no restart
    d = m.diagnostics()
    assert d["maps"] == 2 and d["bridged_frames"] == 1 and d["tracked_ok"] == 8


def test_a_moved_world_frame_is_never_differenced_across(monkeypatch):
    turn = at(0.0, yaw=np.pi / 2)  # a loop correction or gravity alignment turns the world about its origin
    script = [("OK", at(k), False, False) for k in range(4)]
    script += [("OK", turn @ at(k), k == 4, False) for k in range(4, 9)]
    traj, m = drive(monkeypatch, script)
    np.testing.assert_allclose(np.diff(traj[:, 2, 3]), np.ones(8), atol=1e-9)
    np.testing.assert_allclose(traj[:, 0, 3], 0.0, atol=1e-9)
    assert m.diagnostics()["bridged_frames"] == 2  # the frame of the change and the re-anchoring one


def test_each_imu_initialisation_moves_the_world_in_the_inertial_mode(monkeypatch):
    turn = at(0.0, yaw=np.pi / 2)
    script = [("NOT_INITIALIZED", None, False, False)] + [("OK", at(k), False, False) for k in range(1, 4)]
    script += [("OK", turn @ at(k), False, True) for k in range(4, 8)]
    traj, m = drive(monkeypatch, script, inertial=True)
    assert np.all(np.abs(traj[:, 0, 3]) < 1e-9)  # never a sideways jump
    d = m.diagnostics()
    assert d["imu_initialised"] and d["imu_init_s"] == pytest.approx(0.4)  # frame 4: 0.4 s after the first fed one
