"""The replay environment: a `gymnasium.Env` that replays one KITTI `Sequence`, one camera frame a step.

Episode: `reset(options={"start": i, "stop": j})` (default: the whole sequence) returns the observation of
frame i. Each `step(action)` takes the model's estimate for the frame it last observed, the relative
camera-0 pose from the previous frame to that one, and returns the next frame; the step that takes the
action of frame j-1 is `terminated` and returns frame j-1's observation again. So an episode of n frames
has n steps; the action of the episode's first frame is recorded but unused (the estimated trajectory
starts at the identity there) and earns reward 0.

Observation (a `Dict`, every array new on every call):
  image        uint8 (H, W)       left gray camera (camera 0), native size unless `image_size=(w, h)`
  image_right  uint8 (H, W)       right gray camera (camera 1), only with `stereo=True`
  image_valid  Discrete(2)        0 when the frame's image was omitted (then the image is all zeros)
  imu          float32 (K, 6)     accel [m/s^2] then gyro [rad/s], IMU frame, the samples from the previous
                                  frame's time to this frame's, both ends included; K = imu_window (11: 100 Hz
                                  IMU between 10 Hz frames); zero padded; the episode's first frame of a
                                  sequence (frame 0) has none
  imu_mask     uint8 (K,)         1 for a real sample, 0 for padding or a dropped sample
  imu_t        float64 (K,)       sample times [s] on the sequence clock (0 for padding)
  t            float64 ()         the frame time [s]
  index        Discrete(N)        the frame number in the sequence

Action: `{"pose": (6,), "covariance": (6, 6)}`, or just the 6-vector: translation [m] then rotation vector
[rad] of T_prev_cur (camera 0 of the previous frame to camera 0 of this one); the covariance (same order) is
optional. The env composes the actions into `estimated_poses()`.

Reward: minus the translational error [m] of that step's relative pose (0 without ground truth). It is a
convenience for training; benchmark scores are computed on whole trajectories. Ground truth reaches `info`
(`gt_pose`: 4x4 pose of the frame in the episode's first camera-0 frame; `gt_relative`: the true action)
only with `reveal_ground_truth=True`; never by default.

Registration: importing this module registers `viobench/KITTI-v0` (entry point `make_kitti_env`).
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from collections.abc import Mapping
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from viobench.data.records import Sequence
from viobench.geometry import consecutive_relative, integrate_relative, invert, pose_to_vec, vec_to_pose

ENV_ID = "viobench/KITTI-v0"
IMU_WINDOW = 11  # 100 Hz IMU between 10 Hz frames, end points shared
_T_BOUND = 1e9  # seconds
_IMU_BOUND = 1e6  # m/s^2, rad/s


def _seq_id(name: str) -> int:
    from viobench.corruptions.registry import sequence_id

    return sequence_id(name)


class ReplayEnv(gym.Env):
    """Replays a `Sequence` frame by frame (see the module docstring for spaces, action and reward)."""

    metadata = {"render_modes": [], "render_fps": 10}

    def __init__(self, sequence: Sequence, *, stereo: bool = False, image_size: tuple[int, int] | None = None,
                 reveal_ground_truth: bool = False, imu_window: int = IMU_WINDOW, seed: int = 0,
                 render_mode: str | None = None):
        if render_mode is not None:
            raise ValueError(f"ReplayEnv has no render modes (got render_mode={render_mode!r}); "
                             "use `viobench corruptions preview` for pictures")
        if not isinstance(sequence, Sequence):
            raise TypeError(f"sequence must be a viobench.data.Sequence, got {type(sequence).__name__}")
        if sequence.image_size is None or 0 not in sequence.cameras:
            raise ValueError(f"sequence {sequence.name} has no camera-0 images to replay")
        if stereo and 1 not in sequence.cameras:
            raise ValueError(f"sequence {sequence.name} has no right camera (image_1) for stereo=True")
        if len(sequence) < 1:
            raise ValueError(f"sequence {sequence.name} has no frames")
        self.sequence = sequence
        self.seq_id = _seq_id(sequence.name)
        self.episode_seed = self._check_seed(seed)
        self.stereo = bool(stereo)
        self.reveal_ground_truth = bool(reveal_ground_truth)
        self.native_size = (int(sequence.image_size[0]), int(sequence.image_size[1]))
        self.image_size = self.native_size if image_size is None else (int(image_size[0]), int(image_size[1]))
        if min(self.image_size) < 1:
            raise ValueError(f"image_size must be positive (w, h), got {image_size}")
        self._resize = self.image_size != self.native_size
        self.image_keys = ("image", "image_right") if self.stereo else ("image",)
        self.K = int(imu_window)
        if self.K < 1:
            raise ValueError(f"imu_window must be >= 1, got {imu_window}")
        n = len(sequence)
        self._ts = np.asarray(sequence.timestamps, dtype=np.float64)

        w, h = self.image_size
        img = spaces.Box(0, 255, shape=(h, w), dtype=np.uint8)
        obs = {"image": img, "image_valid": spaces.Discrete(2),
               "imu": spaces.Box(-_IMU_BOUND, _IMU_BOUND, shape=(self.K, 6), dtype=np.float32),
               "imu_mask": spaces.Box(0, 1, shape=(self.K,), dtype=np.uint8),
               "imu_t": spaces.Box(-_T_BOUND, _T_BOUND, shape=(self.K,), dtype=np.float64),
               "t": spaces.Box(-_T_BOUND, _T_BOUND, shape=(), dtype=np.float64),
               "index": spaces.Discrete(n)}
        if self.stereo:
            obs["image_right"] = spaces.Box(0, 255, shape=(h, w), dtype=np.uint8)
        self.observation_space = spaces.Dict(obs)
        lim = np.array([100.0] * 3 + [np.pi] * 3)
        self.action_space = spaces.Dict({
            "pose": spaces.Box(-lim, lim, dtype=np.float64),
            "covariance": spaces.Box(-1e6, 1e6, shape=(6, 6), dtype=np.float64),
        })

        self._build_imu_windows()
        if sequence.poses is not None:
            P = np.asarray(sequence.poses, dtype=np.float64)
            self._gt_rel = np.zeros((n, 6))
            if n > 1:
                self._gt_rel[1:] = pose_to_vec(consecutive_relative(P))
        else:
            self._gt_rel = None
        self.start, self.stop, self._k = 0, n, 0
        self._done = True
        self._n_actions = 0

    # ---------------------------------------------------------------- setup
    @staticmethod
    def _check_seed(seed) -> int:
        if seed is None:
            return 0
        if isinstance(seed, (bool, float)) or int(seed) != seed or int(seed) < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        return int(seed)

    def _build_imu_windows(self) -> None:
        """Every frame's IMU window, once: sample indices (N, K) (-1 = padding), values, mask and times."""
        n, K = len(self.sequence), self.K
        imu = self.sequence.imu
        self.window_index = np.full((n, K), -1, dtype=np.int64)
        self.imu_truncated_windows = 0
        if imu is None or len(imu) == 0 or n < 2:
            self.sample_owner = np.zeros(0, dtype=np.int64)
            self.owned_start = np.zeros(n + 1, dtype=np.int64)
        else:
            t = np.asarray(imu.t, dtype=np.float64)
            lo = np.searchsorted(t, self._ts[:-1], side="left")
            hi = np.searchsorted(t, self._ts[1:], side="right")
            count = hi - lo
            self.imu_truncated_windows = int((count > K).sum())
            if self.imu_truncated_windows:
                warnings.warn(f"sequence {self.sequence.name}: {self.imu_truncated_windows} frame intervals hold more "
                              f"than imu_window={K} IMU samples (up to {int(count.max())}); only the {K} samples "
                              f"nearest each frame are observed. Pass imu_window={int(count.max())} to keep them all.",
                              stacklevel=3)
            lo = np.where(count > K, hi - K, lo)  # keep the K samples nearest the frame
            count = np.minimum(count, K)
            j = np.arange(K)
            self.window_index[1:] = np.where(j < count[:, None], lo[:, None] + j, -1)
            self.sample_owner = np.clip(np.searchsorted(self._ts, t, side="left"), 0, n - 1)
            self.owned_start = np.searchsorted(self.sample_owner, np.arange(n + 1), side="left")
        valid = self.window_index >= 0
        safe = np.where(valid, self.window_index, 0)
        self._imu_mask = valid.astype(np.uint8)
        if imu is None or len(imu) == 0:
            self._imu = np.zeros((n, K, 6), dtype=np.float32)
            self._imu_t = np.zeros((n, K), dtype=np.float64)
        else:
            vals = np.concatenate([np.asarray(imu.acc, np.float64), np.asarray(imu.gyro, np.float64)], axis=1)
            self._imu = np.where(valid[..., None], vals[safe], 0.0).astype(np.float32)
            self._imu_t = np.where(valid, np.asarray(imu.t, np.float64)[safe], 0.0)

    # ---------------------------------------------------------------- observations
    def _image(self, k: int, camera: int) -> np.ndarray:
        img = self.sequence.image(k, camera)
        if self._resize:
            return cv2.resize(img, self.image_size, interpolation=cv2.INTER_AREA)
        return np.array(img, dtype=np.uint8, copy=True, order="C")

    def _obs(self, k: int) -> dict[str, Any]:
        obs = {"image": self._image(k, 0)}
        if self.stereo:
            obs["image_right"] = self._image(k, 1)
        obs["image_valid"] = np.int64(1)
        obs["imu"] = self._imu[k].copy()
        obs["imu_mask"] = self._imu_mask[k].copy()
        obs["imu_t"] = self._imu_t[k].copy()
        obs["t"] = np.array(self._ts[k], dtype=np.float64)
        obs["index"] = np.int64(k)
        return obs

    def _info(self, k: int) -> dict[str, Any]:
        info: dict[str, Any] = {"frame": int(k), "t": float(self._ts[k])}
        if self.reveal_ground_truth and self.sequence.poses is not None:
            info["gt_pose"] = self._T0_inv @ np.asarray(self.sequence.poses[k], dtype=np.float64)
            info["gt_relative"] = self._gt_rel[k].copy() if k > self.start else np.zeros(6)
        return info

    # ---------------------------------------------------------------- gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.episode_seed = self._check_seed(seed)
        n = len(self.sequence)
        options = dict(options or {})
        start = int(options.get("start", 0) if options.get("start") is not None else 0)
        stop = int(options.get("stop", n) if options.get("stop") is not None else n)
        if not 0 <= start < stop <= n:
            raise ValueError(f"sequence {self.sequence.name}: need 0 <= start < stop <= {n}, got {start}, {stop}")
        self.start, self.stop, self._k = start, stop, start
        m = stop - start
        self._rel_est = np.zeros((m, 6))
        self._cov_est = np.full((m, 6, 6), np.nan)
        self._n_actions = 0
        self._done = False
        if self.sequence.poses is not None:
            self._T0_inv = invert(np.asarray(self.sequence.poses[start], dtype=np.float64))
        info = self._info(start)
        info.update({"sequence": self.sequence.name, "start": start, "stop": stop, "seed": self.episode_seed,
                     "source": self.sequence.source.kind, "image_size": list(self.image_size),
                     "imu_truncated_windows": self.imu_truncated_windows, "corruptions": []})
        return self._obs(start), info

    @staticmethod
    def _parse_action(action) -> tuple[np.ndarray, np.ndarray | None]:
        if isinstance(action, Mapping):
            pose, cov = action["pose"], action.get("covariance")
        else:
            pose, cov = action, None
        pose = np.asarray(pose, dtype=np.float64).reshape(-1)
        if pose.shape != (6,):
            raise ValueError(f"action pose must have 6 numbers (translation, rotation vector), got {pose.shape}")
        if cov is not None:
            cov = np.asarray(cov, dtype=np.float64)
            if cov.shape != (6, 6):
                raise ValueError(f"action covariance must be 6x6, got {cov.shape}")
        return pose, cov

    def step(self, action):
        if self._done:
            raise RuntimeError("episode is over (or was never started): call reset() first")
        pose, cov = self._parse_action(action)
        k, i = self._k, self._k - self.start
        self._rel_est[i] = pose
        if cov is not None:
            self._cov_est[i] = cov
        self._n_actions = i + 1
        reward = 0.0
        if i > 0 and self._gt_rel is not None:
            with np.errstate(over="ignore", invalid="ignore"):  # a model's absurd estimate is its score's concern
                reward = -float(np.linalg.norm(pose[:3] - self._gt_rel[k, :3]))
        terminated = k == self.stop - 1
        if terminated:
            self._done = True
        else:
            self._k = k = k + 1
        return self._obs(k), reward, terminated, False, self._info(k)

    # ---------------------------------------------------------------- the estimate
    def estimated_frames(self) -> np.ndarray:
        """Frame numbers of the actions received so far this episode."""
        return np.arange(self.start, self.start + self._n_actions)

    def estimated_relative(self) -> np.ndarray:
        """The received actions' poses (n, 6); row 0 (the episode's first frame) is unused."""
        return self._rel_est[: self._n_actions].copy()

    def estimated_poses(self) -> np.ndarray:
        """The composed trajectory (n, 4, 4): identity at the episode's first frame, then T_0_k."""
        n = self._n_actions
        if n == 0:
            return np.zeros((0, 4, 4))
        return integrate_relative(vec_to_pose(self._rel_est[1:n]).reshape(-1, 4, 4))

    def estimated_covariances(self) -> np.ndarray:
        """The received covariances (n, 6, 6), NaN where an action had none."""
        return self._cov_est[: self._n_actions].copy()

    def estimated_times(self) -> np.ndarray:
        return self._ts[self.start:self.start + self._n_actions].copy()


_SEQUENCES: OrderedDict[tuple, Sequence] = OrderedDict()


def _open(name: str, root, raw_root) -> Sequence:
    key = (str(name), None if root is None else str(root), None if raw_root is None else str(raw_root))
    if key in _SEQUENCES:
        _SEQUENCES.move_to_end(key)
        return _SEQUENCES[key]
    from viobench.data import open_sequence  # lazily: the data layer is heavier than this module

    seq = open_sequence(str(name), root=root, raw_root=raw_root)
    _SEQUENCES[key] = seq
    while len(_SEQUENCES) > 8:
        _SEQUENCES.popitem(last=False)
    return seq


def make_kitti_env(sequence: str | Sequence = "04", root: str | None = None, corruption="none",
                   severity: int | str | None = None, seed: int = 0, *, raw_root: str | None = None,
                   stereo: bool = False, image_size: tuple[int, int] | None = None,
                   reveal_ground_truth: bool = False, imu_window: int = IMU_WINDOW,
                   corruption_params: dict[str, dict[str, Any]] | None = None,
                   render_mode: str | None = None) -> gym.Env:
    """The `viobench/KITTI-v0` entry point: a ReplayEnv over `sequence` wrapped by its corruptions.

    `sequence` is a name (opened with `viobench.data.open_sequence(sequence, root, raw_root)`, the embedded
    dataset when root is None; opened sequences are kept for reuse in this process) or a `Sequence`.
    `corruption` is a string such as "none", "all", "blur", "occlusion+imu_noise", "blur@5" (or configs);
    `severity` 1..5 or "paper" (default: the paper's setting); `seed` the corruption seed (`reset(seed=s)`
    replaces it); `corruption_params` maps a corruption name to parameter overrides.
    """
    from viobench.corruptions import apply_corruptions

    seq = sequence if isinstance(sequence, Sequence) else _open(sequence, root, raw_root)
    env = ReplayEnv(seq, stereo=stereo, image_size=image_size, reveal_ground_truth=reveal_ground_truth,
                    imu_window=imu_window, seed=seed, render_mode=render_mode)
    return apply_corruptions(env, corruption, severity=severity, params=corruption_params)


def register_envs() -> None:
    """Register `viobench/KITTI-v0` with Gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="viobench.env:make_kitti_env", nondeterministic=False)


register_envs()
