"""The optional per-cell trajectory plot (`viobench run --trajectory-plot`): top view of truth and estimate."""

from __future__ import annotations

import io

import numpy as np


def trajectory_png(title: str, gt: np.ndarray | None, est: np.ndarray, est_label: str) -> bytes:
    """PNG bytes of the x-z top view of `gt` (may be None) and `est` (both (N, 4, 4))."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 6), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    if gt is not None and len(gt):
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], color="0.3", lw=2, label="ground truth")
        ax.plot(gt[0, 0, 3], gt[0, 2, 3], "ko", ms=5)
    if len(est):
        ax.plot(est[:, 0, 3], est[:, 2, 3], color="tab:red", lw=1.2, label=est_label)
    ax.set_xlabel("x [m] (right)")
    ax.set_ylabel("z [m] (forward)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
