"""KITTI odometry metrics t_rel (%) and r_rel (deg/100 m), by the rules of the KITTI devkit.

The rules of ``evaluate_odometry.cpp`` (KITTI odometry development kit), restated and vectorised here:

- the trajectory distance of frame k is the cumulative sum of the ground-truth translation step norms,
  ``dist[0] = 0``, ``dist[k] = dist[k-1] + ||t_gt[k] - t_gt[k-1]||``;
- segment lengths are 100, 200, ..., 800 m and first frames are 0, 10, 20, ... (step size 10);
- the last frame of a segment is the first frame whose distance is strictly beyond ``dist[first] + length``;
  if there is none, that (first, length) pair is skipped;
- ``pose_delta_gt = inv(G_first) G_last``, ``pose_delta_result = inv(P_first) P_last``,
  ``pose_error = inv(pose_delta_result) pose_delta_gt``, with general 4x4 inverses as the devkit's
  ``Matrix::inv``;
- ``r_err = acos(clamp(0.5 (trace(R_error) - 1), -1, 1))`` (radians), ``t_err = ||t_error||`` (metres),
  each divided by the segment length;
- speed (recorded as the devkit does) = ``length / (0.1 (last - first + 1))`` at 10 Hz.

t_rel is the mean over all segments of ``t_err / length`` times 100 (%); r_rel is the mean over all segments
of ``r_err / length`` in rad/m converted to deg/100 m (times 180/pi times 100). Both are computed on the
unaligned trajectories (the rule is invariant to a rigid motion of either trajectory anyway). Means are
pooled over segments of every length, as the devkit does; per-length means are reported too, and lengths
for which the sequence is too short (no segment) are listed.

Precision: everything here is float64. The devkit keeps distances and per-segment errors in C ``float``
(float32), so its printed figures can differ from these in the last digits (``acos`` of a float32 near 1
resolves rotation errors only to about 3e-4 rad), and a segment whose end lands within float32 rounding of
``dist[first] + length`` may end one frame apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

LENGTHS_M: tuple[int, ...] = (100, 200, 300, 400, 500, 600, 700, 800)
STEP_SIZE = 10
DEG_PER_100M = 180.0 / np.pi * 100.0


def trajectory_distances(gt_poses: np.ndarray) -> np.ndarray:
    """Cumulative ground-truth path length at each frame (m), starting at 0."""
    steps = np.linalg.norm(np.diff(gt_poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def devkit_rotation_error(E: np.ndarray) -> np.ndarray:
    """The devkit's rotation error (rad) of error poses: ``acos(clamp(0.5 (trace - 1), -1, 1))``."""
    d = 0.5 * (E[..., 0, 0] + E[..., 1, 1] + E[..., 2, 2] - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


@dataclass
class KittiSegments:
    """Every evaluated segment: first and last frame, length (m), t_err/len (1), r_err/len (rad/m), speed."""

    first: np.ndarray
    last: np.ndarray
    length_m: np.ndarray
    t_err_per_m: np.ndarray
    r_err_rad_per_m: np.ndarray
    speed_m_s: np.ndarray


def kitti_segments(gt_poses: np.ndarray, est_poses: np.ndarray, lengths=LENGTHS_M,
                   step_size: int = STEP_SIZE, frame_rate_hz: float = 10.0) -> KittiSegments:
    """All (first frame, length) segments of the devkit rule and their errors (vectorised)."""
    gt_poses = np.asarray(gt_poses, dtype=float)
    est_poses = np.asarray(est_poses, dtype=float)
    if gt_poses.shape != est_poses.shape:
        raise ValueError(f"ground truth {gt_poses.shape} and estimate {est_poses.shape} differ in shape")
    dist = trajectory_distances(gt_poses)
    firsts = np.arange(0, len(gt_poses), step_size)
    lens = np.asarray(lengths, dtype=float)
    F = np.repeat(firsts, len(lens))                    # devkit order: first frame outer, length inner
    L = np.tile(lens, len(firsts))
    last = np.searchsorted(dist, dist[F] + L, side="right")   # first index with dist > dist[first] + len
    ok = last < len(dist)
    F, L, last = F[ok], L[ok], last[ok]
    # General 4x4 inverses, as the devkit's Matrix::inv (KITTI's rounded rotations are not exactly
    # orthonormal, and R^T instead of the inverse moves r_err by up to ~1e-3 relative on small errors).
    inv = np.linalg.inv
    delta_gt = inv(gt_poses[F]) @ gt_poses[last]
    delta_res = inv(est_poses[F]) @ est_poses[last]
    err = inv(delta_res) @ delta_gt
    t_err = np.linalg.norm(err[:, :3, 3], axis=1)
    r_err = devkit_rotation_error(err)
    speed = L / ((last - F + 1) / frame_rate_hz)
    return KittiSegments(F, last, L, t_err / L, r_err / L, speed)


@dataclass
class KittiLengthStat:
    """Per-length means: number of segments, t_rel (%) and r_rel (deg/100 m); None when too short.

    ``t_sum`` / ``r_sum``: sums of t_err/len (1) and r_err/len (rad/m) over this length's segments.
    """

    length_m: float
    n_segments: int
    t_rel_pct: float | None
    r_rel_deg_per_100m: float | None
    t_sum: float = 0.0
    r_sum: float = 0.0


@dataclass
class KittiResult:
    """t_rel (%) and r_rel (deg/100 m) pooled over segments, per-length means, and the too-short lengths.

    ``t_sum`` and ``r_sum`` (sums of t_err/len and r_err/len in rad/m) let results of several sequences be
    pooled exactly as the devkit pools them (see :func:`pool_kitti`).
    """

    t_rel_pct: float | None
    r_rel_deg_per_100m: float | None
    n_segments: int
    per_length: list[KittiLengthStat]
    too_short_m: list[float]
    t_sum: float = 0.0
    r_sum: float = 0.0
    lengths_m: list[float] = field(default_factory=lambda: [float(x) for x in LENGTHS_M])
    step_size: int = STEP_SIZE
    averaging: str = "per sequence"
    alignment: str = "none"


def _summarise(t_sum, r_sum, n, per_len, lengths, step_size, averaging) -> KittiResult:
    stats = []
    for L in lengths:
        k, ts, rs = per_len.get(float(L), (0, 0.0, 0.0))
        stats.append(KittiLengthStat(float(L), int(k), float(ts / k * 100.0) if k else None,
                                     float(rs / k * DEG_PER_100M) if k else None, float(ts), float(rs)))
    return KittiResult(
        t_rel_pct=float(t_sum / n * 100.0) if n else None,
        r_rel_deg_per_100m=float(r_sum / n * DEG_PER_100M) if n else None,
        n_segments=int(n), per_length=stats,
        too_short_m=[float(L) for L in lengths if per_len.get(float(L), (0,))[0] == 0],
        t_sum=float(t_sum), r_sum=float(r_sum), lengths_m=[float(L) for L in lengths],
        step_size=step_size, averaging=averaging)


def kitti_odometry(gt_poses: np.ndarray, est_poses: np.ndarray, lengths=LENGTHS_M,
                   step_size: int = STEP_SIZE) -> KittiResult:
    """t_rel / r_rel of one sequence (unaligned), with per-length means and the too-short lengths."""
    seg = kitti_segments(gt_poses, est_poses, lengths, step_size)
    per_len = {}
    for L in lengths:
        m = seg.length_m == float(L)
        per_len[float(L)] = (int(m.sum()), float(seg.t_err_per_m[m].sum()), float(seg.r_err_rad_per_m[m].sum()))
    return _summarise(seg.t_err_per_m.sum(), seg.r_err_rad_per_m.sum(), len(seg.first), per_len,
                      lengths, step_size, "per sequence")


def pool_kitti(results: list[KittiResult]) -> KittiResult:
    """Pool several sequences' results over all their segments (the devkit's overall figure)."""
    if not results:
        raise ValueError("nothing to pool")
    lengths = results[0].lengths_m
    per_len: dict[float, tuple[int, float, float]] = {}
    for r in results:
        if r.lengths_m != lengths or r.step_size != results[0].step_size:
            raise ValueError("cannot pool KITTI results computed with different lengths or step sizes")
        for s in r.per_length:
            k, ts, rs = per_len.get(s.length_m, (0, 0.0, 0.0))
            per_len[s.length_m] = (k + s.n_segments, ts + s.t_sum, rs + s.r_sum)
    return _summarise(sum(r.t_sum for r in results), sum(r.r_sum for r in results),
                      sum(r.n_segments for r in results), per_len, lengths, results[0].step_size, "pooled")


class KittiOdometry:
    """evo-style metric object: ``process_data((gt, est))`` then ``get_statistic('t_rel')`` / ``result()``."""

    def __init__(self, lengths=LENGTHS_M, step_size: int = STEP_SIZE):
        self.lengths = tuple(lengths)
        self.step_size = step_size
        self._result: KittiResult | None = None

    def process_data(self, data: tuple[np.ndarray, np.ndarray]) -> None:
        gt, est = data
        self._result = kitti_odometry(gt, est, self.lengths, self.step_size)

    def result(self) -> KittiResult:
        if self._result is None:
            raise RuntimeError("call process_data first")
        return self._result

    def get_statistic(self, name: str = "t_rel") -> float | None:
        """'t_rel' (%) or 'r_rel' (deg/100 m), pooled over segments."""
        r = self.result()
        if name == "t_rel":
            return r.t_rel_pct
        if name == "r_rel":
            return r.r_rel_deg_per_100m
        raise ValueError(f"unknown statistic {name!r}; 't_rel' or 'r_rel'")
