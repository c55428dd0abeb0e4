"""`orbslam3-stereo` and `orbslam3-stereo-inertial`: ORB-SLAM3 (Campos et al. 2021) through `pyorbslam3`.

Installed by the extra `pip install 'viobench[orbslam3]'` (pyorbslam3 is GPL-3.0-only; it carries ORB-SLAM3
and its own OpenCV). Without it both models are listed and refuse to run with a one-line message.

Per step the model outputs the relative pose between ORB-SLAM3's *online* poses of the previous and the
current frame, as they are when the frame is tracked: later loop closures and bundle adjustment cannot
rewrite what was output, and the final trajectory file is never read.

- A frame tracked OK: T_prev_cur = inv(what was output since the anchor) . inv(T_w_anchor) . T_w_cur, where
  the anchor is the last frame whose pose was used (so fallbacks are corrected on the next OK frame).
- A frame not tracked OK (RECENTLY_LOST, LOST, not initialised), an omitted frame (not fed to ORB-SLAM3),
  or the first frame of a new map: the fallback, the last tracked motion scaled to the frame interval
  (constant velocity); in the inertial mode, ORB-SLAM3's own IMU prediction when it gives a pose while
  RECENTLY_LOST. Its covariance is the nominal one times `fallback_inflation`.
- A new map (ORB-SLAM3 resets or starts a map after losing track) or a move of the world frame (a big map
  change, `map_changed()`: loop closure, merge, global BA; in the inertial mode each map's IMU
  initialisation and the two inertial bundle adjustments that re-align gravity, "VIBA 1/2", read from
  ORB-SLAM3's log in a worker) outputs the fallback for the frames during the change and re-anchors on the
  next quiet tracked frame: the trajectory is bridged, never restarted from the identity.

ORB-SLAM3 reports no covariance: OK frames carry a nominal one (`sigma_t` m + `sigma_t_rel` of the step,
`sigma_r` rad), so NEES and coverage of these models are not meaningful and say so in docs/BASELINES.md.

Pacing: ORB-SLAM3 is built for a real-time stream; its local mapping runs in its own thread on the time
left between frames, and a stream fed faster than local mapping keeps up can lose track (measured here
only with a poor 11,085-word probe vocabulary; the losses on 04 there came from the vocabulary, see
docs/BASELINES.md).
`pace="idle"` (default) feeds the next frame once ORB-SLAM3's own threads have been idle for
`idle_ms` (their CPU time, read from the process, grows by less than a tenth of a core), at most
`max_wait_s` after the last frame: the pace the system needs on whatever machine runs it. `pace=1.0` feeds no faster than the
sequence's frame rate (ORB-SLAM3's own examples), `pace=2.0` twice as fast, `pace=0` as fast as tracking
goes.

`diagnostics()` records per cell: frames tracked OK (fraction of the frames fed), maps started, the IMU
initialisation time, the tracking time per frame and the real-time factor.
"""

from __future__ import annotations

import os
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from viobench.geometry import invert, pose_to_vec, vec_to_pose
from viobench.model_api import Estimate, SequenceInfo, register_model

__all__ = ["EXTRA_HINT", "OrbSlam3", "available", "preflight", "resolve_vocabulary"]

EXTRA_HINT = "pip install 'viobench[orbslam3]'"
MODELS = ("orbslam3-stereo", "orbslam3-stereo-inertial")
_OK = ("OK", "OK_KLT")


def available() -> str | None:
    """None when pyorbslam3 imports, else the one-line reason."""
    try:
        import pyorbslam3  # noqa: F401
    except ImportError as e:
        return f"ORB-SLAM3 is an optional extra: {EXTRA_HINT} (pyorbslam3 does not import: {e})"
    return None


def resolve_vocabulary(path: str | None = None, *, build: bool = True, progress: bool = False) -> Path:
    """The vocabulary to load: `path`, else $PYORBSLAM3_VOCAB, else viobench's own (built when missing)."""
    given = path or os.environ.get("PYORBSLAM3_VOCAB")
    if given:
        p = Path(given).expanduser()
        if not p.is_file():
            src = "vocabulary=" if path else "PYORBSLAM3_VOCAB="
            raise FileNotFoundError(f"ORB vocabulary {src}{given}: no such file")
        return p
    from viobench.baselines.orb_vocab_build import default_vocabulary

    return default_vocabulary(progress=progress, build=build)


def preflight(models, config: dict | None = None) -> list[str]:
    """Problems that would fail every cell of an ORB-SLAM3 model: the extra or a given vocabulary missing."""
    problems = []
    if any(m in MODELS for m in models):
        reason = available()
        if reason:
            problems.append(reason)
        vocab = (config or {}).get("vocabulary") or os.environ.get("PYORBSLAM3_VOCAB")
        if vocab and not Path(vocab).expanduser().is_file():
            problems.append(f"ORB vocabulary {vocab}: no such file")
    return problems


def prepare(models, config: dict | None = None) -> None:
    """Before a grid: build viobench's default vocabulary in the driver (with progress) if a model needs it."""
    if any(m in MODELS for m in models) and not ((config or {}).get("vocabulary") or os.environ.get("PYORBSLAM3_VOCAB")):
        resolve_vocabulary(None, build=True, progress=True)


class OrbSlam3:
    """ORB-SLAM3 stereo or stereo-inertial as a causal viobench model (see the module docstring)."""

    def __init__(self, inertial: bool = False, vocabulary: str | None = None, pace: float | str = "idle",
                 idle_ms: float = 10.0, max_wait_s: float = 2.0,
                 n_features: int = 1200, th_depth: float = 35.0, noise_gyro: float = 0.003,
                 noise_acc: float = 0.2, gyro_walk: float = 1e-5, acc_walk: float = 1e-3,
                 sigma_t: float = 0.02, sigma_t_rel: float = 0.02, sigma_r: float = 0.002,
                 fallback_inflation: float = 100.0, quiet: bool = True):
        reason = available()
        if reason:
            raise ImportError(reason)
        if pace != "idle" and (isinstance(pace, str) or not pace >= 0):
            raise ValueError(f"pace must be 'idle' or a number >= 0 (0: no pacing), got {pace!r}")
        from viobench.baselines.orbslam3_settings import OrbSettings

        self.inertial = bool(inertial)
        self.vocabulary = vocabulary
        self.pace = pace if pace == "idle" else float(pace)
        self.idle_s, self.max_wait_s = float(idle_ms) / 1e3, float(max_wait_s)
        self.opts = OrbSettings(n_features=int(n_features), th_depth=float(th_depth), noise_gyro=float(noise_gyro),
                                noise_acc=float(noise_acc), gyro_walk=float(gyro_walk), acc_walk=float(acc_walk))
        self.sigma_t, self.sigma_t_rel, self.sigma_r = float(sigma_t), float(sigma_t_rel), float(sigma_r)
        self.fallback_inflation = float(fallback_inflation)
        self.quiet = bool(quiet)
        self.slam = None
        self._log = None

    # ------------------------------------------------------------ episode
    def reset(self, info: SequenceInfo, seed: int) -> None:
        self._shutdown()
        self.info = info
        self._log = None
        self.in_viba = False
        work = tempfile.TemporaryDirectory(prefix="viobench-orbslam3-")
        if self.quiet and os.environ.get("VIOBENCH_WORKER") == "1":
            # ORB-SLAM3 prints its map events on std::cout; in a worker (whose stdout is the terminal) they go
            # to a log that is read after every frame (`_events`), so IMU re-alignments and resets are seen
            self._log = _stdout_to_log(Path(work.name) / "orbslam3.log")
        elif self.inertial:
            warnings.warn("orbslam3-stereo-inertial outside a worker process (--isolation none, quiet=False) cannot "
                          "read ORB-SLAM3's log: the gravity re-alignments 5 and 15 s after the IMU initialisation "
                          "are not bridged", stacklevel=2)
        try:
            t0 = time.perf_counter()
            self.slam = self._open_slam(info, Path(work.name))
            self.load_s = time.perf_counter() - t0
        finally:
            work.cleanup()  # ORB-SLAM3 has read its settings; the open log stays readable without its name
        self.maps_logged = 0
        if self._log is not None:
            self._events()  # start-up messages: the first map's creation
        self.anchor: np.ndarray | None = None  # T_w_cam of the last frame whose pose was used
        self.t_anchor: float | None = None
        self.since_anchor = np.eye(4)  # composition of what was output since the anchor frame
        self.velocity: np.ndarray | None = None  # (6,) per second, of the last tracked motion
        self.prev_state: str | None = None
        self.imu_was_init = False
        self.t_prev: float | None = None
        self.t_first_fed: float | None = None
        self.t_last_fed: float | None = None
        self.wall_last_fed: float | None = None
        self.wall_first_fed: float | None = None
        self.imu_t_sent = -np.inf
        self.pending_imu: list[np.ndarray] = []
        self.n_steps = self.n_fed = self.n_ok = self.n_omitted = 0
        self.maps = 0
        self.bridged = 0  # tracked frames output as the fallback: a new map, or the world frame moved
        self.states: dict[str, int] = {}
        self.track_s: list[float] = []
        self.wait_s = 0.0
        self.imu_init_s: float | None = None

    def _open_slam(self, info: SequenceInfo, work: Path):
        """ORB-SLAM3 with settings written from `info` into `work` (tests replace this with a scripted fake)."""
        import pyorbslam3

        from viobench.baselines.orbslam3_settings import write_settings

        settings = write_settings(work / "settings.yaml", info, self.inertial, self.opts)
        vocab = resolve_vocabulary(self.vocabulary, build=True, progress=False)
        self.vocabulary_path = str(vocab)
        sensor = pyorbslam3.Sensor.IMU_STEREO if self.inertial else pyorbslam3.Sensor.STEREO
        return pyorbslam3.Slam(str(vocab), str(settings), sensor)

    def step(self, obs: dict[str, Any]) -> Estimate:
        t = float(obs["t"])
        dt = 0.0 if self.t_prev is None else t - self.t_prev
        self.n_steps += 1
        if self.inertial:
            self._queue_imu(obs, t)
        first = self.t_prev is None
        self.t_prev = t
        if not int(obs["image_valid"]):
            self.n_omitted += 1
            return self._fallback(dt, None)
        res = self._track(obs, t)
        state = res.state.name
        self.states[state] = self.states.get(state, 0) + 1
        ok = state in _OK and res.pose_valid
        reset_logged = self._events()
        new_map = ok and (self.prev_state not in (*_OK, "RECENTLY_LOST") or reset_logged)
        self.prev_state = state
        changed = bool(self.slam.map_changed()) or self.world_moved or reset_logged
        init = self.inertial and bool(self.slam.imu_initialized())
        if init and not self.imu_was_init:  # each map's IMU initialisation turns that map to gravity
            changed = True
            if self.imu_init_s is None:
                self.imu_init_s = t - self.t_first_fed
        self.imu_was_init = init
        if ok:
            self.n_ok += 1
            if new_map:
                self.maps += 1
        if changed and not first:
            # T may already be in the moved frame, or not yet: use neither; re-anchor on a later quiet frame
            self.anchor = None
            if ok:
                self.bridged += 1
            return self._fallback(dt, None)
        if not ok:
            pred = np.asarray(res.pose_wc, dtype=np.float64) if (self.inertial and res.pose_valid
                                                                  and self.anchor is not None) else None
            return self._fallback(dt, pred)
        T = np.asarray(res.pose_wc, dtype=np.float64)
        if first:
            self.anchor, self.since_anchor, self.t_anchor = T, np.eye(4), t
            return self._estimate(np.zeros(6), fallback=False)
        if new_map or self.anchor is None:
            self.bridged += 1
            out = self._fallback(dt, None)  # bridge: the new map's (or moved world's) frame is unrelated to the old
            self.anchor, self.since_anchor, self.t_anchor = T, np.eye(4), t
            return out
        rel = invert(self.anchor) @ T  # anchor -> current, in the current map
        out_T = invert(self.since_anchor) @ rel
        span = t - self.t_anchor
        if span > 0:
            self.velocity = pose_to_vec(rel) / span
        self.anchor, self.since_anchor, self.t_anchor = T, np.eye(4), t
        return self._estimate(pose_to_vec(out_T), fallback=False)

    # ------------------------------------------------------------ pieces
    def _queue_imu(self, obs: dict[str, Any], t: float) -> None:
        """Keep the IMU samples in (last sample sent, t]; an omitted frame's samples go with the next frame."""
        mask = np.asarray(obs["imu_mask"]).astype(bool)
        ts = np.asarray(obs["imu_t"], dtype=np.float64)
        keep = mask & (ts > self.imu_t_sent) & (ts <= t)
        if keep.any():
            imu = np.asarray(obs["imu"], dtype=np.float64)[keep]
            rows = np.column_stack([ts[keep], imu[:, 3:6], imu[:, 0:3]])  # pyorbslam3: t, gyro, accel
            self.pending_imu.append(rows)
            self.imu_t_sent = float(ts[keep].max())

    def _events(self) -> bool:
        """Read ORB-SLAM3's log since the last frame (only in a worker): sets `world_moved` while an inertial
        bundle adjustment re-aligns gravity (between "start VIBA" and "end VIBA", 5 and 15 s after the IMU
        initialisation) or a loop or merge moves the map, counts the maps started, and returns whether the
        active map was reset or a new one started."""
        self.world_moved = False
        if self._log is None:
            return False
        text = self._log.read().decode("utf-8", "replace")
        reset = False
        for line in text.splitlines():
            if "start VIBA" in line:
                self.in_viba = True
            elif "end VIBA" in line:
                self.in_viba = False
                self.world_moved = True
            if any(m in line for m in _MAP_STARTS):
                reset = True
                self.maps_logged += "Creation of new map with id" in line
            elif any(m in line for m in _WORLD_MOVES):
                self.world_moved = True
        self.world_moved = self.world_moved or self.in_viba
        return reset

    def _wait(self, t: float) -> None:
        """Hold the next frame back as `pace` says (see the module docstring)."""
        if self.wall_last_fed is None:
            return
        t0 = time.perf_counter()
        if self.pace == "idle":
            deadline = self.wall_last_fed + self.max_wait_s
            others = time.process_time() - time.thread_time()  # CPU time of ORB-SLAM3's own threads
            quiet_since = prev = t0
            while True:
                time.sleep(self.idle_s / 4)
                now = time.perf_counter()
                o = time.process_time() - time.thread_time()
                if o - others > 0.1 * (now - prev):  # they used more than a tenth of a core in that slice
                    quiet_since = now
                others, prev = o, now
                if now - quiet_since >= self.idle_s or now >= deadline:
                    break
        elif self.pace > 0:
            wait = self.wall_last_fed + (t - self.t_last_fed) / self.pace - t0
            if wait > 0:
                time.sleep(wait)
        self.wait_s += time.perf_counter() - t0

    def _track(self, obs: dict[str, Any], t: float):
        self._wait(t)
        imu = None
        if self.inertial:
            imu = np.concatenate(self.pending_imu) if self.pending_imu else np.empty((0, 7))
            self.pending_imu = []
        left = np.ascontiguousarray(obs["image"], dtype=np.uint8)
        right = np.ascontiguousarray(obs["image_right"], dtype=np.uint8)
        t0 = time.perf_counter()
        if not self.inertial:
            res = self.slam.track_stereo(left, right, t)
        else:
            with warnings.catch_warnings():  # the first frame, or all samples dropped: ORB-SLAM3 copes
                warnings.filterwarnings("ignore", message="inertial sensor mode but no IMU measurements")
                res = self.slam.track_stereo(left, right, t, imu=imu)
        t1 = time.perf_counter()
        self.track_s.append(t1 - t0)
        self.n_fed += 1
        self.t_last_fed, self.wall_last_fed = t, t0
        if self.wall_first_fed is None:
            self.wall_first_fed, self.t_first_fed = t0, t
        return res

    def _fallback(self, dt: float, predicted: np.ndarray | None) -> Estimate:
        """Constant velocity (or ORB-SLAM3's IMU prediction) for a frame without a tracked pose."""
        if predicted is not None:
            rel = invert(self.anchor) @ predicted
            vec = pose_to_vec(invert(self.since_anchor) @ rel)
        elif self.velocity is not None and dt > 0:
            vec = self.velocity * dt
        else:
            vec = np.zeros(6)
        self.since_anchor = self.since_anchor @ vec_to_pose(vec)
        return self._estimate(vec, fallback=True)

    def _estimate(self, vec: np.ndarray, fallback: bool) -> Estimate:
        st = self.sigma_t + self.sigma_t_rel * float(np.linalg.norm(vec[:3]))
        var = np.array([st * st] * 3 + [self.sigma_r ** 2] * 3)
        if fallback:
            var = var * self.fallback_inflation
        return Estimate(np.asarray(vec, dtype=np.float64), np.diag(var))

    def diagnostics(self) -> dict[str, Any]:
        """What ORB-SLAM3 did in this episode (stored in the record's `diagnostics`)."""
        track = np.asarray(self.track_s) if self.track_s else np.zeros(1)
        span = (self.t_last_fed - self.t_first_fed) if self.t_last_fed is not None else 0.0
        wall = (self.wall_last_fed + track[-1] - self.wall_first_fed) if self.n_fed > 1 else 0.0
        d = {"system": "ORB-SLAM3 (pyorbslam3)", "mode": "stereo-inertial" if self.inertial else "stereo",
             "frames": self.n_steps, "frames_fed": self.n_fed, "frames_omitted": self.n_omitted,
             "tracked_ok": self.n_ok, "tracked_ok_fraction": self.n_ok / self.n_fed if self.n_fed else None,
             "maps": self.maps, "maps_logged": self.maps_logged if self._log is not None else None,
             "bridged_frames": self.bridged, "states": dict(sorted(self.states.items())),
             "track_ms_mean": float(track.mean() * 1e3), "track_ms_p95": float(np.percentile(track, 95) * 1e3),
             "pace": self.pace, "wait_s": self.wait_s,
             "realtime_factor": float(span / wall) if wall > 0 and span > 0 else None,
             "tracking_realtime_factor": span / float(track.sum()) if track.sum() > 0 and span > 0 else None,
             "vocabulary": Path(self.vocabulary_path).name, "vocabulary_load_s": self.load_s}
        if self.inertial:
            d["imu_initialised"] = self.imu_init_s is not None
            d["imu_init_s"] = self.imu_init_s
        return d

    def _shutdown(self) -> None:
        if self.slam is not None:
            try:
                self.slam.shutdown()
            except Exception:
                pass
            self.slam = None
        if self._log is not None:
            self._log.close()
            self._log = None


# ORB-SLAM3 0.1.1 (pyorbslam3)'s messages: a map (re)started, and the world frame of the map moved
_MAP_STARTS = ("Creation of new map with id", "Reseting", "reseting", "A new map is started")
_WORLD_MOVES = ("Loop detected", "Merge detected", "Updating map", "Map updated", "Change to map", "Timestamp jump",
                "bad imu")


def _stdout_to_log(path: Path):
    """Point this process's file descriptor 1 at a log (native code writes there directly); a reader of it.

    In a viobench worker the log is the host's (`viobench.worker_output`: `$VIOBENCH_WORKER_LOG_FD`), so the
    last lines before a native crash reach the failed record; elsewhere it is `path`."""
    import sys

    from viobench.worker_output import LOG_FD_ENV

    sys.stdout.flush()
    if os.environ.get(LOG_FD_ENV):
        fd = int(os.environ[LOG_FD_ENV])
        os.dup2(fd, 1)
        return open(f"/proc/self/fd/{fd}", "rb")  # a description of its own: its own read offset
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    os.dup2(fd, 1)
    os.close(fd)
    return open(path, "rb")


register_model("orbslam3-stereo", requires=("stereo",), resources={"num_cpus": 2}, inertial=False,
               description="ORB-SLAM3 stereo (pyorbslam3; the paper's ORB-SLAM2 row), online poses; "
                           "extra: orbslam3")(OrbSlam3)
register_model("orbslam3-stereo-inertial", requires=("stereo", "imu"), resources={"num_cpus": 2}, inertial=True,
               description="ORB-SLAM3 stereo-inertial (pyorbslam3), online poses; extra: orbslam3")(OrbSlam3)
