"""Scoring one cell's trajectory: check that the composed trajectory is plausible, then ATE/RPE, t_rel/r_rel
and NEES against ground truth (read by the runner, never by the model).

A trajectory whose composed poses stop being finite, or leave +-`MAX_POSITION_M`, fails the cell at the
first such frame (the model's failure: its estimates were finite one by one, their sum was not). Positions
that leave the alignment undetermined (a stationary estimate; all positions on one line) are scored with the
`origin` alignment instead, recorded in `metrics["alignment_fallback"]`; the cell stays ok. Any other error
while scoring fails the cell as the scorer's (`error_type` "ScoringError", `stage` "scoring"), not the
model's.

Every scored record carries `metrics["alignment_conditioning"]` (`viobench.alignment.conditioning` of the
ground truth under the alignment used); `ate_rot_ill_conditioned(metrics)` is the test the report (and the
leaderboard) mark ATE-rot by. `record_ground_truth(record)` gives the ground truth a record was scored
against, for rescoring its trajectory files (`viobench score`).
"""

from __future__ import annotations

import numpy as np

from viobench.cell_record import CellFailure, error_text

MAX_POSITION_M = 1e9  # a composed position beyond this (a million km) is no trajectory
METRIC_KEYS = ("ate_trans_m", "ate_rot_deg", "ate_rot_origin_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct",
               "r_rel_deg_per_100m", "nees_mean", "coverage_1sigma", "coverage_2sigma")


def first_implausible(poses: np.ndarray, frames: np.ndarray) -> CellFailure | None:
    """A CellFailure at the first composed pose that is not finite or too far out, else None."""
    if not len(poses):
        return None
    flat = poses.reshape(len(poses), -1)
    finite = np.isfinite(flat).all(axis=1)
    with np.errstate(invalid="ignore"):
        far = np.abs(np.where(finite[:, None], poses[:, :3, 3], 0.0)).max(axis=1) > MAX_POSITION_M
    bad = ~finite | far
    if not bad.any():
        return None
    k = int(np.argmax(bad))
    frame = int(frames[k])
    if not finite[k]:
        return CellFailure(f"the composed trajectory is not finite from frame {frame} on (the estimates were "
                           "finite one by one; their composition overflowed)", frame, "NonFiniteTrajectory")
    return CellFailure(f"the composed trajectory leaves +-{MAX_POSITION_M:.0e} m at frame {frame}", frame,
                       "ImplausibleTrajectory")


def score(gt: np.ndarray, est: np.ndarray, alignment: str, covariances: np.ndarray | None) -> dict:
    """The record's `metrics` (with the alignment fallback when the positions are degenerate)."""
    from viobench.alignment import DegenerateAlignment
    from viobench.metrics import evaluate_trajectory

    fallback = None
    try:
        m = evaluate_trajectory(gt, est, alignment=alignment, covariances=covariances)
    except DegenerateAlignment as e:
        m = evaluate_trajectory(gt, est, alignment="origin", covariances=covariances)
        fallback = {"requested": alignment, "used": "origin", "reason": str(e)}
    metrics = m.record()
    if fallback is not None:
        metrics["alignment_fallback"] = fallback
    return metrics


def unscored(alignment: str, note: str) -> dict:
    """The `metrics` of a trajectory that has no ground truth to be scored against."""
    return {**{k: None for k in METRIC_KEYS}, "alignment": alignment, "averaging": "per sequence", "units": {},
            "alignment_conditioning": None, "detail": None, "note": note}


def scoring_failure(e: BaseException) -> dict:
    """The record's `status` when scoring itself failed (not the model)."""
    return {"state": "failed", "reason": f"scoring failed: {error_text(e)}", "frame": None,
            "error_type": "ScoringError", "stage": "scoring"}


def ate_rot_ill_conditioned(metrics: dict | None) -> bool:
    """Whether a record's `ate_rot_deg` is under a positional alignment the ground truth leaves ill-conditioned."""
    cond = (metrics or {}).get("alignment_conditioning")
    return isinstance(cond, dict) and bool(cond.get("ill_conditioned"))


def ground_truth(root: str | None, dataset: str, sequence: str) -> np.ndarray:
    """Ground-truth poses of a record's dataset: `<root>/poses/<seq>.txt`; with no root (the embedded dataset's
    cache), the cache's copy, else the shipped assets (the poses the renderer used). ValueError if none."""
    import io
    from pathlib import Path

    from viobench.data import cache, embedded
    from viobench.data.odometry import read_poses
    from viobench.geometry import kitti_rows_to_poses

    if root is None and dataset == "embedded-rendered":
        p = Path(cache.default_root()) / "poses" / f"{sequence}.txt"
        if p.is_file():
            return read_poses(p)
        data = embedded.member(f"poses/{sequence}.txt")
        if data is None:
            raise ValueError(f"no ground truth for embedded sequence {sequence}")
        return kitti_rows_to_poses(np.loadtxt(io.BytesIO(data), ndmin=2))
    if root is None:
        raise ValueError(f"the {dataset} record of sequence {sequence} names no data root")
    try:
        return read_poses(Path(root) / "poses" / f"{sequence}.txt")
    except (OSError, ValueError) as e:
        raise ValueError(f"no ground truth for sequence {sequence} under {root}: {e}") from e


def record_ground_truth(record) -> np.ndarray:
    """The ground truth a ResultRecord was scored against: its frames `dataset.frames` [start, stop) of the
    sequence, re-based so that the first is the identity (as the runner scores)."""
    from viobench.geometry import invert

    d = record.dataset
    P = ground_truth(d.get("root"), str(d.get("source")), str(d["sequence"]))
    start, stop = d.get("frames") or (0, len(P))
    if not 0 <= start < stop <= len(P):
        raise ValueError(f"frames {start}:{stop} of sequence {d['sequence']} are not in its {len(P)} poses")
    P = np.asarray(P, dtype=np.float64)[start:stop]
    return invert(P[0]) @ P
