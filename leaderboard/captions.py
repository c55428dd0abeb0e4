"""The caption of a board: dataset, protocol and grid, how figures, intervals, ranks and mCE are defined.

    board_caption(board) -> [line]      (what `Board.caption()` returns; the Markdown and the HTML show it)
"""

from __future__ import annotations

from typing import Any

from viobench.leaderboard.stats import ALPHA, LEVEL, OUT_OF_RANGE, RESAMPLES, SEED

INTERVAL = (f"{100 * LEVEL:.0f} % percentile-bootstrap interval ({RESAMPLES} cluster resamples: the sequences drawn "
            f"with replacement, and within each drawn sequence its seeds; numpy.random.default_rng({SEED}))")
TEST = f"two-sided Wilcoxon signed-rank test on the per-(sequence, seed) differences, level {ALPHA}"


def _grid_line(b: Any) -> str:
    seeds = ", ".join(map(str, b.seeds)) or "-"
    shape = (f"{len(b.conditions)} conditions x sequences {', '.join(b.sequences)} x seeds {seeds}: "
             f"{b.cells_per_model} cells a model")
    if b.protocol is not None:
        return f"Protocol {b.protocol.name}: {b.protocol.description}; {shape}."
    return f"No named protocol: the grid is what these records hold, {shape}."


def board_caption(b: Any) -> list[str]:
    """The caption lines of board `b` (a `leaderboard.build.Board`)."""
    src = ("the embedded dataset: real KITTI poses, IMU and calibration with images rendered by viobench "
           "(not real KITTI images)" if b.source == "embedded-rendered" else
           "real KITTI odometry" if b.source == "kitti" else b.source)
    several = any(c.partition("@")[2] for c in b.conditions)
    lines = [_grid_line(b),
             f"Dataset: {src}. ATE/RPE after {b.alignment} alignment; KITTI t_rel/r_rel unaligned. ATE/RPE in m, "
             "t_rel in %, r_rel in deg/100 m.",
             f"Every figure is the mean over (sequence, seed) cells, in brackets its {INTERVAL}; a row's figure uses "
             "the seeds it has on every sequence for every condition the figure needs"
             + ("; a corruption's column is the mean over its severities" if several else "")
             + ". '[undefined]': the statistic is undefined in some resample (a denominator <= 0); no brackets: one "
             "unit.",
             f"Ranked: only rows with all {b.cells_per_model} cells (a failed cell counts, and ranks its row after "
             "the others), by the mean ATE-trans over corruptions, lower is better; '=k': not significantly "
             f"different from the ranked row above ({TEST}; 'p vs above'), so it shares that rank. Rows that lack "
             "cells are listed unranked ('Cells': n of m)."]
    if b.reference_model:
        one = "" if several else (" Here each corruption has one severity (the paper's), so each sum has one "
                                  "term.")
        lines.append(f"mCE (ImageNet-C): CE_c = the sum over c's severities of the model's error / the same sum for "
                     f"{b.reference_model}; mCE = the mean of CE_c over corruptions; relative mCE: the same on the "
                     "degradation, error - clean error. On ATE-trans and on KITTI t_rel; 100 % = as robust as "
                     f"{b.reference_model}, lower is better; '> {100 * OUT_OF_RANGE:.0f} %': more than "
                     f"{OUT_OF_RANGE:g} x.{one}")
        if b.ref_failed:
            lines.append(f"Every mCE leaves out {', '.join(b.ref_failed)}: {b.reference_model} failed a run under "
                         "each (see the notes), so their CE_c is undefined.")
        gone = [f"{', '.join(cs)} ({m})" for m, cs in b.left_out.items() if cs]
        if gone:
            lines.append(f"Relative mCE leaves out {'; '.join(gone)}: {b.reference_model}'s error does not grow "
                         "under them.")
    else:
        lines.append("mCE: not computed (the reference model has no complete corrupted runs here, or failed "
                     "under every corruption).")
    lines.append("'failed': a run failed (see the notes); '-': not run, or too few runs for the figure.")
    return lines
