"""The figures of a board's rows: which cells each needs, how it is reduced and estimated, and the columns.

    Figures(grid, reference_cells)        .condition, .mean_corrupted, .degradation, .mce, .rank_units
    columns(grid, reference_model) -> [Column]

A figure of a row uses the seeds the row has on every sequence for every condition it needs (`ModelCells.
seeds_with`); a failed cell among them makes it "failed", no such seed makes it "-". mCE (and relative mCE)
further needs the reference model's cells on the same units. A corruption under which the reference failed
a run (on the seeds it has for every corrupted condition) has no CE_c, so every row's mCE leaves it out
(`Figures.dropped`); the relative mCE also leaves out the corruptions under which the reference's error
does not grow (its denominator would be <= 0), per metric.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from viobench.tables import fmt_num

from viobench.leaderboard.stats import Estimate, bootstrap, ce_estimate, fmt_pct, grows, mean_estimate
from viobench.leaderboard.units import Grid, ModelCells
from viobench.leaderboard.values import MISSING, Column, Value, estimated, failed


def _label(cond: str) -> str:
    from viobench.plots import condition_name

    return condition_name(cond)


class Figures:
    """The estimators of one board: which conditions a figure needs and how it reduces a unit table."""

    def __init__(self, grid: Grid, ref: ModelCells | None):
        self.grid, self.ref = grid, ref
        self.clusters = len(grid.sequences)   # a unit table is sequence-major: the bootstrap's clusters
        self.groups = list(grid.corruptions.values())                 # condition indices per corruption
        self.cols = [i for g in self.groups for i in g]               # every corrupted condition, grouped
        pos, self.pos = 0, []
        for g in self.groups:                                         # each group's columns within `cols`
            self.pos.append(list(range(pos, pos + len(g))))
            pos += len(g)
        # per corruption: did the reference fail a run of it? Then CE_c is undefined and mCE leaves it out
        seeds = ref.seeds_with(self.cols) if ref is not None else []
        self.dropped = [bool(seeds) and ref.any_failed(self._cols(p), seeds) for p in self.pos]
        self.kept = [c for p, d in zip(self.pos, self.dropped) if not d for c in self._cols(p)]
        if ref is not None and not (self.kept and self._ref_seeds(self.kept)):   # no seed with the kept runs all ok
            self.ref = None
        self.keep: dict[str, list[bool]] = {m: self._degrades(m) for m in ("ate_trans_m", "t_rel_pct")}

    def value(self, mc: ModelCells, conds: list[int], metric: str,
              estimate: Callable[[np.ndarray], Estimate | None], fmt: Callable[[float], str] = fmt_num) -> Value:
        seeds = mc.seeds_with(conds)
        if not seeds:
            return Value(MISSING)
        if mc.any_failed(conds, seeds):
            return failed()
        return estimated(estimate(mc.table(metric, conds, seeds)), fmt)

    def _cols(self, positions: list[int]) -> list[int]:
        return [self.cols[i] for i in positions]

    def corr_means(self, x: np.ndarray) -> np.ndarray:
        """(..., len(cols)) -> (..., n_corruptions): the mean over each corruption's severities."""
        return np.stack([x[..., p].mean(axis=-1) for p in self.pos], axis=-1)

    def condition(self, mc: ModelCells, conds: list[int], metric: str = "ate_trans_m") -> Value:
        return self.value(mc, conds, metric, lambda x: mean_estimate(x.mean(axis=1), self.clusters))

    def mean_corrupted(self, mc: ModelCells) -> Value:
        return self.value(mc, self.cols, "ate_trans_m",
                          lambda x: mean_estimate(self.corr_means(x).mean(axis=1), self.clusters))

    def degradation(self, mc: ModelCells, worst: bool) -> Value:
        clean = self.grid.clean

        def est(x: np.ndarray) -> Estimate | None:
            def stat(idx: np.ndarray) -> np.ndarray:
                e = x[idx].mean(axis=1)                       # (k, 1 + len(cols)): unit means
                c = e[:, :1]
                rel = np.where(c > 0, (self.corr_means(e[:, 1:]) - c) / np.where(c > 0, c, 1.0), np.nan)
                return rel.max(axis=1) if worst else rel.mean(axis=1)
            return bootstrap(stat, len(x), self.clusters)

        return self.value(mc, [clean, *self.cols], "ate_trans_m", est, fmt_pct)

    def _ref_seeds(self, conds: list[int]) -> list[int]:
        r = self.ref
        return [] if r is None else [j for j in r.seeds_with(conds) if not r.any_failed(conds, [j])]

    def _degrades(self, metric: str) -> list[bool]:
        """Per corruption: does the reference's error grow under it (the relative CE's denominator > 0)?"""
        if self.ref is None or self.grid.clean is None:
            return [False] * len(self.groups)
        seeds = self._ref_seeds([self.grid.clean, *self.kept])
        if not seeds:
            return [False] * len(self.groups)
        e = self.ref.table(metric, [self.grid.clean, *self.cols], seeds).mean(axis=0)   # nan where dropped
        return [not d and bool(grows(e[1:][p].sum() - len(p) * e[0], len(p) * e[0]))
                for p, d in zip(self.pos, self.dropped)]

    def family_keep(self, family: str | None) -> list[bool]:
        """Per corruption: is it of `family` (every corruption when None)?"""
        from viobench.protocols import family_of

        return [family is None or family_of(c) == family for c in self.grid.corruptions]

    def mce(self, mc: ModelCells, metric: str, relative: bool, family: str | None = None) -> Value:
        """mCE (or relative mCE) over every corruption, or over those of one `family`."""
        use = [f and not d for f, d in zip(self.family_keep(family), self.dropped)]   # the corruptions it averages
        if self.ref is None or not self.cols or (relative and self.grid.clean is None) or not any(use):
            return Value(MISSING)
        groups, cols, n = [], [], 0
        for p, u in zip(self.pos, use):
            if u:
                groups.append(list(range(n, n + len(p))))
                cols += self._cols(p)
                n += len(p)
        conds = [self.grid.clean, *cols] if relative else cols
        seeds = mc.seeds_with(conds)
        if seeds and mc.any_failed(conds, seeds):
            return failed()
        seeds = [j for j in seeds if j in self._ref_seeds(conds)]
        if not seeds:
            return Value(MISSING)
        x, y = mc.table(metric, conds, seeds), self.ref.table(metric, conds, seeds)
        if relative:
            keep = [k for k, u in zip(self.keep[metric], use) if u]
            e = ce_estimate(x[:, 1:], y[:, 1:], groups, x[:, 0], y[:, 0], keep, self.clusters)
        else:
            e = ce_estimate(x, y, groups, clusters=self.clusters)
        return estimated(e, fmt_pct)

    def rank_units(self, mc: ModelCells) -> np.ndarray:
        """Per (sequence, seed) unit of a complete row: the ranking statistic (mean ATE-trans over corruptions,
        or the clean ATE-trans where the grid has no corruption)."""
        seeds = list(range(len(self.grid.seeds)))
        if self.cols:
            return self.corr_means(mc.table("ate_trans_m", self.cols, seeds)).mean(axis=1)
        return mc.table("ate_trans_m", [self.grid.clean], seeds)[:, 0]


def family_columns(grid: Grid) -> list[str]:
    """The families that get their own mCE columns: those of the grid's corruptions, on a protocol that asks."""
    from viobench.protocols import family_of

    if grid.protocol is None or not grid.protocol.family_columns:
        return []
    fams = dict.fromkeys(family_of(c) for c in grid.corruptions)
    return [f for f in fams if f not in ("composed", "scenario")]


def columns(grid: Grid, ref: str | None) -> list[Column]:
    sev = {c: len(g) for c, g in grid.corruptions.items()}
    vs = f" vs {ref}" if ref else ""
    cols = [Column("rank", "Rank", help="only rows with every cell; '=k': not significantly different from the row "
                                        "above"),
            Column("model", "Model", "text"),
            Column("cells", "Cells", help=f"cells of the board's grid the model has, of {grid.cells_per_model}"),
            Column("clean_ate", "Clean ATE-trans (m)", help="ATE-trans, condition none"),
            Column("clean_rpe", "Clean RPE-trans (m)", help="RPE-trans, condition none")]
    cols += [Column(f"ate:{c}", f"{_label(c)} ATE-trans (m)",
                    help=f"ATE-trans under {c}" + (f", mean over its {n} severities" if n > 1 else ""))
             for c, n in sev.items()]
    cols += [Column("mean_corrupted", "Mean over corruptions ATE-trans (m)", help="the ranking figure"),
             Column("p_above", "p vs above", help="two-sided Wilcoxon signed-rank test against the ranked row above, "
                                                   "on the per-(sequence, seed) differences of the ranking figure"),
             Column("rel_mean", "Rel. degradation mean (%)", help="mean of (E_c - E_clean) / E_clean"),
             Column("rel_worst", "Rel. degradation worst (%)", help="max of (E_c - E_clean) / E_clean"),
             Column("mce", f"mCE ATE-trans{vs} (%)", help="mean over corruptions of sum_s E / sum_s E(reference)"),
             Column("rmce", f"Rel. mCE ATE-trans{vs} (%)",
                    help="mean over corruptions of sum_s (E - E_clean) / sum_s (E - E_clean)(reference)"),
             Column("mce_t_rel", f"mCE t_rel{vs} (%)", help="mCE on KITTI t_rel"),
             Column("rmce_t_rel", f"Rel. mCE t_rel{vs} (%)", help="relative mCE on KITTI t_rel")]
    for fam in family_columns(grid):
        cols += [Column(f"mce:{fam}", f"mCE {fam} ATE-trans{vs} (%)", help=f"mCE over the {fam} corruptions"),
                 Column(f"rmce:{fam}", f"Rel. mCE {fam} ATE-trans{vs} (%)",
                        help=f"relative mCE over the {fam} corruptions")]
    cols += [Column("t_rel", "KITTI t_rel (%)", help="clean run"),
             Column("r_rel", "KITTI r_rel (deg/100m)", help="clean run"),
             Column("ms", "ms/frame", help="mean over the model's runs (no interval)"),
             Column("params", "Parameters")]
    return cols
