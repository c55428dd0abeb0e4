"""Trajectory metrics: ATE and RPE (evo's definitions), KITTI t_rel/r_rel, NEES/coverage; one result record.

Definitions (they match evo 1.x, the project's test oracle, to 1e-6 relative):

- alignment (see :mod:`viobench.alignment`): ``se3`` (default, Umeyama without scale), ``sim3``, ``origin``
  or ``none``, fitted once on the positions and applied to the estimate before ATE and RPE;
- ATE, per frame k: translation error ``||p_est_k - p_gt_k||`` (m) and rotation error, the angle of
  ``R_est_k^T R_gt_k`` (deg; evo's ``APE`` with ``rotation_angle_deg``); the statistic is the RMSE;
- ``ate_rot_origin_deg``: the same rotation error after ``origin`` alignment (first poses coincide), whatever
  the cell's alignment: the headline rotation error. A fit on positions (se3, sim3) leaves the rotation about
  the direction of travel to noise on a near-straight trajectory, and ``ate_rot_deg`` then measures that
  rotation; ``alignment_conditioning`` (:func:`viobench.alignment.conditioning`) says when;
- RPE between consecutive frames i, j = i + 1 (evo's ``RPE`` with delta 1 frame, pairs from the reference):
  ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with Q the reference and P the aligned estimate; translation error
  ``||t(E)||`` (m), rotation error the angle of ``R(E)`` (deg); RMSE. A rigid alignment cancels in RPE;
  Sim(3) changes it through the scale;
- rotation angles are the norm of the rotation vector of the matrix (``scipy Rotation.from_matrix``);
- KITTI t_rel (%) and r_rel (deg/100 m) by the devkit's rules, on the unaligned trajectories
  (:mod:`viobench.kitti_metrics`); NEES and coverage of 1/2-sigma bounds when covariances are given
  (:mod:`viobench.uncertainty`).

Every :class:`MetricResult` names its unit, statistic, alignment and averaging (``per sequence`` or
``pooled``); :func:`pool` combines sequences exactly (RMSE from summed squares, KITTI over all segments).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from viobench.alignment import ALIGNMENTS, align, conditioning
from viobench.geometry import kitti_rows_to_poses, relative, rotation_angle
from viobench.kitti_metrics import KittiResult, kitti_odometry, pool_kitti
from viobench.uncertainty import UncertaintyResult, pool_uncertainty, uncertainty_metrics

RELATIONS = ("translation", "rotation")
UNITS = {"ate_trans_m": "m", "ate_rot_deg": "deg", "ate_rot_origin_deg": "deg", "rpe_trans_m": "m",
         "rpe_rot_deg": "deg", "t_rel_pct": "%", "r_rel_deg_per_100m": "deg/100m", "nees_mean": "1 (chi2, 6 dof)",
         "coverage_1sigma": "fraction", "coverage_2sigma": "fraction"}


def check_poses(poses: np.ndarray, what: str = "estimate") -> np.ndarray:
    """`poses` ((N, 4, 4) or KITTI rows (N, 12)) as float (N, 4, 4); ValueError names the first non-finite frame."""
    poses = np.asarray(poses, dtype=float)
    if poses.ndim == 2 and poses.shape[1] == 12:
        poses = kitti_rows_to_poses(poses)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{what} poses must have shape (N, 4, 4), got {poses.shape}")
    bad = ~np.isfinite(poses).all(axis=(1, 2))
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{what} pose at frame {k} is not finite ({int(bad.sum())} non-finite frames in all)")
    return poses


def _check_pair(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt = check_poses(gt, "ground-truth")
    est = check_poses(est, "estimate")
    if len(gt) != len(est):
        raise ValueError(f"ground truth has {len(gt)} poses but the estimate has {len(est)}")
    if len(gt) < 2:
        raise ValueError("need at least 2 poses")
    return gt, est


def ate_errors(gt: np.ndarray, est_aligned: np.ndarray, relation: str = "translation") -> np.ndarray:
    """Per-frame absolute errors of an already aligned estimate: metres or degrees."""
    if relation == "translation":
        return np.linalg.norm(est_aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    if relation == "rotation":
        dR = np.einsum("nji,njk->nik", est_aligned[:, :3, :3], gt[:, :3, :3])
        return np.rad2deg(rotation_angle(dR))
    raise ValueError(f"unknown relation {relation!r}; one of {RELATIONS}")


def rpe_error_poses(gt: np.ndarray, est_aligned: np.ndarray) -> np.ndarray:
    """Relative error poses ``E_i = (Q_i^-1 Q_i+1)^-1 (P_i^-1 P_i+1)``, shape (N-1, 4, 4)."""
    q_rel = relative(gt[:-1], gt[1:])
    p_rel = relative(est_aligned[:-1], est_aligned[1:])
    return relative(q_rel, p_rel)


def rpe_errors(gt: np.ndarray, est_aligned: np.ndarray, relation: str = "translation") -> np.ndarray:
    """Per-pair relative errors between consecutive frames: metres or degrees."""
    E = rpe_error_poses(gt, est_aligned)
    if relation == "translation":
        return np.linalg.norm(E[:, :3, 3], axis=1)
    if relation == "rotation":
        return np.rad2deg(rotation_angle(E))
    raise ValueError(f"unknown relation {relation!r}; one of {RELATIONS}")


@dataclass
class MetricResult:
    """One metric's value with its unit, statistic, alignment and averaging; plain floats (JSON-ready).

    ``count``, ``total`` (sum of errors) and ``sse`` (sum of squared errors) make pooling exact; ``stats``
    holds evo's statistics (rmse, mean, median, std, min, max) where they are defined.
    """

    name: str
    value: float | None
    unit: str
    statistic: str
    alignment: str
    averaging: str = "per sequence"
    count: int = 0
    total: float = 0.0
    sse: float = 0.0
    stats: dict[str, float] = field(default_factory=dict)


def _error_result(name: str, err: np.ndarray, alignment: str) -> MetricResult:
    err = np.asarray(err, dtype=float)
    rmse = float(np.sqrt(np.mean(err ** 2)))
    stats = {"rmse": rmse, "mean": float(np.mean(err)), "median": float(np.median(err)),
             "std": float(np.std(err)), "min": float(np.min(err)), "max": float(np.max(err))}
    return MetricResult(name, rmse, UNITS[name], "rmse", alignment, "per sequence", int(err.size),
                        float(err.sum()), float(np.sum(err ** 2)), stats)


class _PoseErrorMetric:
    """Shared part of ATE and RPE: evo-style ``process_data`` / ``get_statistic`` / ``result``."""

    kind = ""

    def __init__(self, relation: str = "translation", alignment: str = "se3"):
        if relation not in RELATIONS:
            raise ValueError(f"unknown relation {relation!r}; one of {RELATIONS}")
        if alignment not in ALIGNMENTS:
            raise ValueError(f"unknown alignment {alignment!r}; one of {ALIGNMENTS}")
        self.relation = relation
        self.alignment = alignment
        self.error = np.array([])

    @property
    def name(self) -> str:
        return f"{self.kind}_{'trans_m' if self.relation == 'translation' else 'rot_deg'}"

    def _errors(self, gt: np.ndarray, est_aligned: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def process_data(self, data: tuple[np.ndarray, np.ndarray]) -> None:
        """Align the estimate to the reference as configured and compute the per-frame (or per-pair) errors."""
        gt, est = _check_pair(*data)
        est_aligned, _ = align(gt, est, self.alignment)
        self.error = self._errors(gt, est_aligned)

    def get_all_statistics(self) -> dict[str, float]:
        if self.error.size == 0:
            raise RuntimeError("call process_data first")
        return _error_result(self.name, self.error, self.alignment).stats

    def get_statistic(self, statistic: str = "rmse") -> float:
        """One of rmse, mean, median, std, min, max."""
        return self.get_all_statistics()[statistic]

    def result(self) -> MetricResult:
        if self.error.size == 0:
            raise RuntimeError("call process_data first")
        return _error_result(self.name, self.error, self.alignment)


class ATE(_PoseErrorMetric):
    """Absolute trajectory error after alignment; ``relation`` 'translation' (m) or 'rotation' (deg)."""

    kind = "ate"

    def _errors(self, gt, est_aligned):
        return ate_errors(gt, est_aligned, self.relation)


class RPE(_PoseErrorMetric):
    """Relative pose error between consecutive frames; 'translation' (m) or 'rotation' (deg)."""

    kind = "rpe"

    def _errors(self, gt, est_aligned):
        return rpe_errors(gt, est_aligned, self.relation)


def ate(gt_poses, est_poses, alignment: str = "se3", relation: str = "translation") -> float:
    """ATE RMSE: metres for 'translation', degrees for 'rotation'."""
    m = ATE(relation, alignment)
    m.process_data((gt_poses, est_poses))
    return m.get_statistic("rmse")


def rpe(gt_poses, est_poses, alignment: str = "se3", relation: str = "translation") -> float:
    """RPE RMSE between consecutive frames: metres for 'translation', degrees for 'rotation'."""
    m = RPE(relation, alignment)
    m.process_data((gt_poses, est_poses))
    return m.get_statistic("rmse")


@dataclass
class TrajectoryMetrics:
    """Every metric of one sequence (or of several, pooled), JSON-ready through :meth:`to_dict`."""

    alignment: str
    averaging: str
    n_poses: int
    ate_trans_m: MetricResult
    ate_rot_deg: MetricResult
    ate_rot_origin_deg: MetricResult
    rpe_trans_m: MetricResult
    rpe_rot_deg: MetricResult
    t_rel_pct: MetricResult
    r_rel_deg_per_100m: MetricResult
    kitti: KittiResult
    uncertainty: UncertaintyResult | None = None
    alignment_detail: list[dict] = field(default_factory=list)
    conditioning: list[dict] = field(default_factory=list)  # alignment.conditioning of each sequence
    units: dict[str, str] = field(default_factory=lambda: dict(UNITS))

    def values(self) -> dict[str, float | str | None]:
        """The flat numbers of a ResultRecord's ``metrics``: names as in DESIGN.md, plus ``alignment``."""
        out: dict[str, float | str | None] = {
            n: getattr(self, n).value for n in
            ("ate_trans_m", "ate_rot_deg", "ate_rot_origin_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct",
             "r_rel_deg_per_100m")}
        u = self.uncertainty
        out["nees_mean"] = u.nees_mean if u else None
        out["coverage_1sigma"] = u.coverage_1sigma if u else None
        out["coverage_2sigma"] = u.coverage_2sigma if u else None
        out["alignment"] = self.alignment
        out["averaging"] = self.averaging
        return out

    def to_dict(self) -> dict:
        return asdict(self)

    def record(self) -> dict:
        """A ResultRecord's ``metrics``: :meth:`values`, ``units``, ``alignment_conditioning`` (one sequence's
        dict, a list when pooled) and ``detail`` (:meth:`to_dict`)."""
        cond = self.conditioning[0] if len(self.conditioning) == 1 else list(self.conditioning)
        return {**self.values(), "units": dict(self.units), "alignment_conditioning": cond,
                "detail": self.to_dict()}


def _kitti_results(k: KittiResult) -> tuple[MetricResult, MetricResult]:
    stat = "mean over segments (KITTI devkit)"
    t = MetricResult("t_rel_pct", k.t_rel_pct, UNITS["t_rel_pct"], stat, "none", k.averaging, k.n_segments,
                     k.t_sum)
    r = MetricResult("r_rel_deg_per_100m", k.r_rel_deg_per_100m, UNITS["r_rel_deg_per_100m"], stat, "none",
                     k.averaging, k.n_segments, k.r_sum)
    return t, r


def evaluate_trajectory(gt_poses, est_poses, alignment: str = "se3", covariances=None) -> TrajectoryMetrics:
    """All metrics of one sequence: ATE/RPE under `alignment`, KITTI t_rel/r_rel unaligned, and NEES/coverage
    when `covariances` ((N-1, 6, 6) per step, or (N, 6, 6) with row 0 ignored) are given."""
    if alignment not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {alignment!r}; one of {ALIGNMENTS}")
    gt, est = _check_pair(gt_poses, est_poses)
    est_aligned, a = align(gt, est, alignment)
    est_origin = est_aligned if alignment == "origin" else align(gt, est, "origin")[0]
    E = rpe_error_poses(gt, est_aligned)
    k = kitti_odometry(gt, est)
    t_rel, r_rel = _kitti_results(k)
    return TrajectoryMetrics(
        alignment=alignment, averaging="per sequence", n_poses=int(len(gt)),
        ate_trans_m=_error_result("ate_trans_m", ate_errors(gt, est_aligned, "translation"), alignment),
        ate_rot_deg=_error_result("ate_rot_deg", ate_errors(gt, est_aligned, "rotation"), alignment),
        ate_rot_origin_deg=_error_result("ate_rot_origin_deg", ate_errors(gt, est_origin, "rotation"), "origin"),
        rpe_trans_m=_error_result("rpe_trans_m", np.linalg.norm(E[:, :3, 3], axis=1), alignment),
        rpe_rot_deg=_error_result("rpe_rot_deg", np.rad2deg(rotation_angle(E)), alignment),
        t_rel_pct=t_rel, r_rel_deg_per_100m=r_rel, kitti=k,
        uncertainty=None if covariances is None else uncertainty_metrics(gt, est, covariances),
        alignment_detail=[a.describe()], conditioning=[conditioning(gt[:, :3, 3], alignment)])


def _pool_errors(parts: list[MetricResult]) -> MetricResult:
    n = sum(p.count for p in parts)
    total = sum(p.total for p in parts)
    sse = sum(p.sse for p in parts)
    mean = total / n
    stats = {"rmse": float(np.sqrt(sse / n)), "mean": float(mean),
             "std": float(np.sqrt(max(sse / n - mean ** 2, 0.0))),
             "min": float(min(p.stats["min"] for p in parts)), "max": float(max(p.stats["max"] for p in parts))}
    p0 = parts[0]
    return MetricResult(p0.name, stats["rmse"], p0.unit, p0.statistic, p0.alignment, "pooled", n, float(total),
                        float(sse), stats)


def pool(results: list[TrajectoryMetrics]) -> TrajectoryMetrics:
    """Pool several sequences: RMSEs over all frames/pairs, KITTI over all segments, NEES over all steps.

    Uncertainty is pooled only when every sequence has it (else None). All must share one alignment.
    """
    if not results:
        raise ValueError("nothing to pool")
    alignments = {r.alignment for r in results}
    if len(alignments) != 1:
        raise ValueError(f"cannot pool results with different alignments: {sorted(alignments)}")
    k = pool_kitti([r.kitti for r in results])
    t_rel, r_rel = _kitti_results(k)
    unc = [r.uncertainty for r in results]
    return TrajectoryMetrics(
        alignment=results[0].alignment, averaging="pooled", n_poses=sum(r.n_poses for r in results),
        **{n: _pool_errors([getattr(r, n) for r in results])
           for n in ("ate_trans_m", "ate_rot_deg", "ate_rot_origin_deg", "rpe_trans_m", "rpe_rot_deg")},
        t_rel_pct=t_rel, r_rel_deg_per_100m=r_rel, kitti=k,
        uncertainty=pool_uncertainty(unc) if all(u is not None for u in unc) else None,
        alignment_detail=[d for r in results for d in r.alignment_detail],
        conditioning=[c for r in results for c in r.conditioning])
