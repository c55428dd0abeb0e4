"""Scoring one cell's trajectory: check that the composed trajectory is plausible, then ATE/RPE, t_rel/r_rel
and NEES against ground truth (read by the runner, never by the model).

A trajectory whose composed poses stop being finite, or leave +-`MAX_POSITION_M`, fails the cell at the
first such frame (the model's failure: its estimates were finite one by one, their sum was not). Positions
that leave the alignment undetermined (a stationary estimate; all positions on one line) are scored with the
`origin` alignment instead, recorded in `metrics["alignment_fallback"]`; the cell stays ok. Any other error
while scoring fails the cell as the scorer's (`error_type` "ScoringError", `stage` "scoring"), not the
model's.
"""

from __future__ import annotations

import numpy as np

from viobench.cell_record import CellFailure, error_text

MAX_POSITION_M = 1e9  # a composed position beyond this (a million km) is no trajectory
METRIC_KEYS = ("ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct", "r_rel_deg_per_100m",
               "nees_mean", "coverage_1sigma", "coverage_2sigma")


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
    metrics = {**m.values(), "units": dict(m.units), "detail": m.to_dict()}
    if fallback is not None:
        metrics["alignment_fallback"] = fallback
    return metrics


def unscored(alignment: str, note: str) -> dict:
    """The `metrics` of a trajectory that has no ground truth to be scored against."""
    return {**{k: None for k in METRIC_KEYS}, "alignment": alignment, "averaging": "per sequence", "units": {},
            "detail": None, "note": note}


def scoring_failure(e: BaseException) -> dict:
    """The record's `status` when scoring itself failed (not the model)."""
    return {"state": "failed", "reason": f"scoring failed: {error_text(e)}", "frame": None,
            "error_type": "ScoringError", "stage": "scoring"}
