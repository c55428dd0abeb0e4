"""Calibration faults: `extrinsic_error`, `intrinsic_error`, `baseline_error`.

They change what the model is TOLD about the rig (`SequenceInfo`, through `Corruption.sequence_info`),
never the data: `frame` leaves every observation untouched. The perturbation is drawn once per episode
from `frame_rng(seed, seq_id, EPISODE, corruption_id)`, so it depends on the seed and the sequence, not on
the slice. Its size is fixed by the level (only its direction or sign is random), and the reset info
records the true and the given values.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from viobench.corruptions.base import Corruption
from viobench.corruptions.registry import EPISODE, CorruptionConfig, register_corruption

EXTRINSIC_ERROR_LEVELS = {1: {"rotation_deg": 0.5, "translation_m": 0.01},
                          2: {"rotation_deg": 1.0, "translation_m": 0.02},
                          3: {"rotation_deg": 2.0, "translation_m": 0.05},
                          4: {"rotation_deg": 5.0, "translation_m": 0.10},
                          5: {"rotation_deg": 10.0, "translation_m": 0.20}}
INTRINSIC_ERROR_LEVELS = {s: {"focal_pct": v} for s, v in zip((1, 2, 3, 4, 5), (0.5, 1.0, 2.0, 5.0, 10.0))}
BASELINE_ERROR_LEVELS = {s: {"baseline_pct": v} for s, v in zip((1, 2, 3, 4, 5), (0.5, 1.0, 2.0, 5.0, 10.0))}


# _BLAS_FREE: what the model is told is computed without BLAS. `@` and np.linalg.norm go to OpenBLAS, whose
# kernel (chosen per CPU type, or by OPENBLAS_CORETYPE) can change the last bit, so the same seed would
# give other bytes in a process with another environment (tests/test_corruptions.py strips it).


def _unit(rng: np.random.Generator) -> np.ndarray:
    """A direction uniform on the sphere."""
    v = rng.standard_normal(3)
    return v / np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])  # not np.linalg.norm: see _BLAS_FREE


def _sign(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2)) * 2 - 1


def _true_K(env) -> np.ndarray:
    """Camera 0's intrinsics at the env's image size (as `viobench.model_api.sequence_info` computes them)."""
    K = env.sequence.calib.K
    (nw, nh), (w, h) = env.native_size, env.image_size
    K[0] *= w / nw
    K[1] *= h / nh
    return K


class CalibrationCorruption(Corruption):
    """A fault in what the model is told: `sequence_info` changes, the observations never do."""

    uses_fraction = False

    kind = "calibration"
    factor: float | None = None  # set by start_episode; None: nothing to change

    def frame(self, obs, k, env):
        return {}

    def _started(self) -> None:
        if not getattr(self, "started", False):
            raise RuntimeError(f"{self.corruption_name}: what the model is told is drawn at reset; "
                               "call env.reset() before sequence_info(env)")


@register_corruption("extrinsic_error", levels=EXTRINSIC_ERROR_LEVELS, paper_level=None, family="calibration",
                     source="Kalibr camera-IMU calibration is good to ~0.1 deg / a few mm (Furgale, Rehder and "
                            "Siegwart, IROS 2013); levels from a rough hand-eye calibration (1) to a remounted "
                            "sensor or CAD-only guess (5)")
class ExtrinsicError(CalibrationCorruption):
    """The T_cam0_imu the model is told is off by `rotation_deg` about a random axis and `translation_m`.

    R_given = R_err R and t_given = t + d in the camera-0 frame; the axis and the direction of d are random."""

    R_err: np.ndarray | None = None
    d: np.ndarray | None = None

    @classmethod
    def validate(cls, config: CorruptionConfig) -> None:
        p = config.p
        if not (0 <= float(p["rotation_deg"]) <= 180 and float(p["translation_m"]) >= 0):
            raise ValueError(f"extrinsic_error: need 0 <= rotation_deg <= 180 and translation_m >= 0, got {p}")

    def start_episode(self, env):
        self.started = True
        self.R_err = self.d = None
        rng = self.rng(env, EPISODE)
        axis, direction = _unit(rng), _unit(rng)  # drawn whether or not applied: the draws stay aligned
        T = env.sequence.calib.T_cam0_imu
        if T is None:
            return {"applied": False, "reason": "sequence has no T_cam0_imu (IMU -> camera 0) calibration"}
        self.R_err = Rotation.from_rotvec(axis * np.radians(float(self.p["rotation_deg"]))).as_matrix()
        self.d = direction * float(self.p["translation_m"])
        given = self.perturb(np.asarray(T, dtype=np.float64))
        return {"applied": True, "true_T_cam0_imu": np.asarray(T, dtype=np.float64).tolist(),
                "given_T_cam0_imu": given.tolist(), "rotation_deg": float(self.p["rotation_deg"]),
                "rotation_axis": axis.tolist(), "translation_m": float(self.p["translation_m"]),
                "translation_direction": direction.tolist(), "frame": "camera 0"}

    def perturb(self, T: np.ndarray) -> np.ndarray:
        """T_cam0_imu as told: the rotation error applied on the camera-0 side, the offset added."""
        out = np.array(T, dtype=np.float64, copy=True)
        out[:3, :3] = np.einsum("ij,jk->ik", self.R_err, out[:3, :3])  # not `@`: see _BLAS_FREE
        out[:3, 3] = out[:3, 3] + self.d
        return out

    def sequence_info(self, info, env):
        self._started()
        if self.R_err is None or info.T_cam0_imu is None:
            return info
        return dataclasses.replace(info, T_cam0_imu=self.perturb(info.T_cam0_imu))


@register_corruption("intrinsic_error", levels=INTRINSIC_ERROR_LEVELS, paper_level=None, family="calibration",
                     source="focal-length drift after a focus/zoom change or a temperature swing, and the "
                            "spread between calibration runs: fractions of a percent (level 1) to 10 % (level 5)")
class IntrinsicError(CalibrationCorruption):
    """The focal lengths fx and fy the model is told are both off by `focal_pct` % (sign random per episode).

    The principal point is unchanged."""

    @classmethod
    def validate(cls, config: CorruptionConfig) -> None:
        if not 0 <= float(config.p["focal_pct"]) < 100:
            raise ValueError(f"intrinsic_error: focal_pct must lie in [0, 100), got {config.p['focal_pct']}")

    def start_episode(self, env):
        self.started = True
        sign = _sign(self.rng(env, EPISODE))
        self.factor = 1.0 + sign * float(self.p["focal_pct"]) / 100
        K = _true_K(env)
        return {"applied": True, "sign": sign, "factor": self.factor,
                "true_fx": float(K[0, 0]), "true_fy": float(K[1, 1]),
                "given_fx": float(K[0, 0] * self.factor), "given_fy": float(K[1, 1] * self.factor),
                "principal_point": [float(K[0, 2]), float(K[1, 2])], "image_size": list(env.image_size)}

    def sequence_info(self, info, env):
        self._started()
        if self.factor is None:
            return info
        K = np.array(info.K, dtype=np.float64, copy=True)
        K[0, 0] *= self.factor
        K[1, 1] *= self.factor
        return dataclasses.replace(info, K=K)


@register_corruption("baseline_error", levels=BASELINE_ERROR_LEVELS, paper_level=None, family="calibration",
                     source="stereo baseline error after a rig flexes or is remounted: fractions of a percent "
                            "(level 1) to 10 % (level 5)")
class BaselineError(CalibrationCorruption):
    """The stereo baseline the model is told is off by `baseline_pct` % (sign random per episode)."""

    @classmethod
    def validate(cls, config: CorruptionConfig) -> None:
        if not 0 <= float(config.p["baseline_pct"]) < 100:
            raise ValueError(f"baseline_error: baseline_pct must lie in [0, 100), got {config.p['baseline_pct']}")

    def start_episode(self, env):
        self.started = True
        self.factor = None
        sign = _sign(self.rng(env, EPISODE))
        b = float(env.sequence.calib.baseline_m)
        if not (np.isfinite(b) and b > 0):
            return {"applied": False, "reason": f"sequence has no stereo baseline (baseline_m = {b})"}
        self.factor = 1.0 + sign * float(self.p["baseline_pct"]) / 100
        return {"applied": True, "sign": sign, "factor": self.factor, "true_baseline_m": b,
                "given_baseline_m": b * self.factor, "stereo": bool(env.stereo)}

    def sequence_info(self, info, env):
        self._started()
        if self.factor is None:
            return info
        return dataclasses.replace(info, baseline_m=float(info.baseline_m) * self.factor)
