"""The leaderboard's statistics: bootstrap intervals over (sequence, seed) units, ImageNet-C's mCE and relative
mCE, the paired test behind shared ranks, and how percentages are written.

    mean_estimate(x, clusters) -> Estimate | None            mean over units with its 95 % interval
    bootstrap(stat, n, clusters) -> Estimate | None          any statistic of n units with its 95 % interval
    ce_estimate(model, ref, ..., clusters) -> Estimate | None  mCE (or relative mCE) over corruptions
    resample_indices(n, clusters) -> (RESAMPLES, n) indices  the cluster bootstrap's draws
    paired_p(a, b) -> float                          two-sided Wilcoxon signed-rank p of per-unit differences
    fmt_pct(ratio) -> str                            "12.3", "> 1000 %" past 10 x

A unit is one (sequence, seed) pair: every figure of a unit (its clean run and its corrupted runs, and the
reference model's runs of the same unit) moves together. Intervals are percentile bootstraps over sequence
clusters (a two-stage cluster bootstrap): the n units are `clusters` sequences of n / clusters seeds each,
sequence-major; a resample draws `clusters` sequences with replacement and, within each drawn sequence, as
many of its seeds with replacement, `RESAMPLES` times, from `numpy.random.default_rng(SEED)` (first the
(RESAMPLES, clusters) sequence draws, then the (RESAMPLES, clusters, seeds) seed draws); the interval is the
2.5th and 97.5th percentiles of the statistic over the resamples. Why clusters: the clean runs draw no random
number, so a sequence's seeds are identical copies of its clean run, and resampling (sequence, seed) units as
if they were independent would make every interval that involves a clean figure too narrow (and the seeds of
one sequence are correlated under corruption too). With `clusters = n` (one seed per sequence, or the default)
it is the plain bootstrap of the n units. The callers hand the units over in a fixed order (sorted by
sequence, then seed), so the same cells give the same interval whatever the records' order.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np

RESAMPLES = 2000
SEED = 0
LEVEL = 0.95
ALPHA = 0.05             # the paired test's level: p >= ALPHA shares the rank above
OUT_OF_RANGE = 10.0      # a ratio above 10 x is written "> 1000 %"
# a relative CE's denominator, sum_s (Eref_s - Eref_clean), counts as positive only above this fraction of
# sum_s Eref_clean: runs whose error equals the clean one but for the last bits (a model that reads no IMU,
# under an IMU fault) must not give a ratio to rounding noise
GROWTH_RTOL = 1e-9


def grows(degradation: np.ndarray, clean_sum: np.ndarray) -> np.ndarray:
    """Where a reference's summed degradation is positive beyond rounding (`GROWTH_RTOL`)."""
    return np.asarray(degradation) > GROWTH_RTOL * np.abs(np.asarray(clean_sum))


@dataclass(frozen=True)
class Estimate:
    """A point value over `n_units` units and its 95 % interval (None with fewer than 2 units, or `undefined`
    where the statistic is not defined in some resample)."""

    value: float
    lo: float | None = None
    hi: float | None = None
    n_units: int = 0
    undefined: bool = False


def _clusters(n: int, clusters: int | None) -> int:
    c = n if clusters is None else int(clusters)
    if c < 1 or n % c:
        raise ValueError(f"{n} units do not split into {clusters} equal sequence clusters")
    return c


def resample_indices(n: int, clusters: int | None = None, resamples: int = RESAMPLES,
                     seed: int = SEED) -> np.ndarray:
    """(resamples, n) unit indices of the cluster bootstrap, from numpy.random.default_rng(seed).

    The n units are `clusters` (default n) clusters of n // clusters consecutive units. Each resample draws
    `clusters` clusters with replacement, then within each drawn cluster n // clusters of its units with
    replacement: first the (resamples, clusters) cluster draws, then the (resamples, clusters, size) unit draws.
    With clusters = n this is the plain bootstrap (the same draws as `rng.integers(0, n, (resamples, n))`)."""
    c = _clusters(n, clusters)
    size = n // c
    rng = np.random.default_rng(seed)
    which = rng.integers(0, c, size=(resamples, c))
    within = rng.integers(0, size, size=(resamples, c, size))
    return (which[:, :, None] * size + within).reshape(resamples, n)


def bootstrap(stat: Callable[[np.ndarray], np.ndarray], n: int, clusters: int | None = None) -> Estimate | None:
    """`stat` on all n units, with its percentile interval; `stat` maps (k, n) index rows to k values. The
    units are `clusters` sequences of n // clusters seeds each, sequence-major (default: n independent units);
    see `resample_indices`.

    None when the point value is not finite; no interval when n < 2 or a resample's value is not finite."""
    if n == 0:
        return None
    c = _clusters(n, clusters)
    with np.errstate(divide="ignore", invalid="ignore"):
        value = float(stat(np.arange(n)[None, :])[0])
        if not math.isfinite(value):
            return None
        if n < 2:
            return Estimate(value, None, None, n)
        samples = np.asarray(stat(resample_indices(n, c)), float)
    if not np.isfinite(samples).all():
        return Estimate(value, None, None, n, undefined=True)
    lo, hi = np.percentile(samples, [50.0 * (1.0 - LEVEL), 50.0 * (1.0 + LEVEL)])
    return Estimate(value, float(lo), float(hi), n)


def mean_estimate(x: np.ndarray, clusters: int | None = None) -> Estimate | None:
    """The mean of the per-unit values `x` (n_units,) with its interval (`clusters`: as in `bootstrap`)."""
    x = np.asarray(x, float)
    return bootstrap(lambda idx: x[idx].mean(axis=1), len(x), clusters)


def ce_estimate(model: np.ndarray, ref: np.ndarray, groups: list[list[int]], model_clean: np.ndarray | None = None,
                ref_clean: np.ndarray | None = None, keep: list[bool] | None = None,
                clusters: int | None = None) -> Estimate | None:
    """mCE of `model` against `ref`: errors (n_units, n_columns) on the same units; `groups` lists each
    corruption's columns (its severities).

    CE_c = sum_s E_s,c / sum_s Eref_s,c, each E the mean over the units; mCE = the mean of CE_c over the
    corruptions `keep` marks (default all). With `model_clean` and `ref_clean` (n_units,) it is the relative
    mCE: CE_c = sum_s (E_s,c - E_clean) / sum_s (Eref_s,c - Eref_clean). A corruption whose denominator is
    not positive (for the relative mCE: not above rounding, `grows`) makes the value undefined (None at the
    point; no interval where it happens in a resample).
    `clusters`: the units' sequence clusters, as in `bootstrap`."""
    model, ref = np.asarray(model, float), np.asarray(ref, float)
    keep_ = np.ones(len(groups), bool) if keep is None else np.asarray(keep, bool)
    if not keep_.any():
        return None
    sizes = np.array([len(g) for g in groups], float)
    relative = model_clean is not None and ref_clean is not None

    def stat(idx: np.ndarray) -> np.ndarray:
        m, r = model[idx].mean(axis=1), ref[idx].mean(axis=1)        # (k, n_columns): the unit means
        num = np.stack([m[:, g].sum(axis=1) for g in groups], axis=1)  # (k, n_corruptions): sums over severities
        den = np.stack([r[:, g].sum(axis=1) for g in groups], axis=1)
        pos = den > 0
        if relative:
            num = num - sizes * np.asarray(model_clean, float)[idx].mean(axis=1)[:, None]
            clean = sizes * np.asarray(ref_clean, float)[idx].mean(axis=1)[:, None]
            den = den - clean
            pos = grows(den, clean)
        ce = np.where(pos, num / np.where(pos, den, 1.0), np.nan)
        return ce[:, keep_].mean(axis=1)

    return bootstrap(stat, len(model), clusters)


def paired_p(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided p of the Wilcoxon signed-rank test on the per-unit differences b - a (zeros dropped; 1.0
    when every difference is zero)."""
    d = np.asarray(b, float) - np.asarray(a, float)
    if not np.any(d != 0):
        return 1.0
    from scipy.stats import wilcoxon

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = float(wilcoxon(d, zero_method="wilcox", alternative="two-sided").pvalue)
    return p if math.isfinite(p) else 1.0


# ------------------------------------------------------------------ formatting
def fmt_pct(ratio: float) -> str:
    """A ratio in percent with 1 decimal; past 10 x (either sign) "> 1000 %" or "< -1000 %"."""
    if ratio > OUT_OF_RANGE:
        return "> 1000 %"
    if ratio < -OUT_OF_RANGE:
        return "< -1000 %"
    return f"{100.0 * ratio:.1f}"


def fmt_p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def interval_text(e: Estimate, fmt: Callable[[float], str]) -> str:
    """"[lo, hi]" in `fmt`; "[undefined]" where a resample's value is not defined; "" with one unit."""
    if e.lo is None or e.hi is None:
        return "[undefined]" if e.undefined else ""
    return f"[{fmt(e.lo)}, {fmt(e.hi)}]"
