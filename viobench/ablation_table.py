"""The ablation table over training seeds (paper Table 3, as `viobench ablation` writes it).

    seeded_ablation_tables(df, dataset, alignment, metrics, variants, full) -> [Table, ...]

`df` holds the records of one dataset source and alignment whose model config names a `train_seed` (see
`viobench.labels.model_label`). One table per stored condition (clean first): rows are the variants, in the
paper's order with the full model last; columns are the sequences and their mean, each with the metrics.

A cell is mean ± sample std (ddof=1) over training seeds of each training seed's value, which is the mean
over that seed's ok runs (its corruption seeds) of the sequence, or for the mean column the mean over
sequences of those (only for a training seed that has every sequence). A variant's cell carries `*` when its
difference from the full model exceeds the training seed-to-seed spread: every training seed of the variant
lies above every training seed of the full model, or every one below (the two ranges do not overlap; with 3
seeds against 3 that is the exact two-sided Mann-Whitney p = 0.1 level). With fewer than 2 training seeds on
either side no cell is marked.
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np
import pandas as pd

from viobench.labels import slug
from viobench.tables import CLEAN, MEAN, METRIC_LABELS, Cell, Table, fmt_mean_std, order_conditions

MARK = "*"


def seed_values(df: pd.DataFrame, metric: str, sequences: list[str]) -> dict[str, dict[int, float]]:
    """group (sequence or MEAN) -> {training seed: value} of one (variant, condition)'s ok runs."""
    ok = df[(df["status"] == "ok") & df[metric].notna()]
    per = ok.groupby(["train_seed", "sequence"])[metric].mean()
    out: dict[str, dict[int, float]] = {q: {} for q in [*sequences, MEAN]}
    for (k, q), v in per.items():
        out[str(q)][int(k)] = float(v)
    for k in sorted({int(x) for x in df["train_seed"].dropna()}):
        vals = [out[q].get(k) for q in sequences]
        if vals and all(v is not None for v in vals):
            out[MEAN][k] = float(np.mean(vals))
    return out


def exceeds_spread(a: Iterable[float], b: Iterable[float]) -> bool:
    """Whether the ranges of `a` and `b` (>= 2 values each) do not overlap."""
    a, b = list(a), list(b)
    if len(a) < 2 or len(b) < 2:
        return False
    return min(a) > max(b) or max(a) < min(b)


def _mean_std(vals: dict[int, float]) -> tuple[float, float]:
    x = np.array(list(vals.values()), float)
    if x.size == 0:
        return math.nan, math.nan
    return float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else math.nan


def seeded_ablation_tables(df: pd.DataFrame, dataset: str, alignment: str, metrics: Iterable[str],
                           variants: Iterable[str], full: str) -> list[Table]:
    """The ablation tables (one per condition) of these training-seed records; see the module docstring."""
    metrics = list(metrics)
    variants = [v for v in variants if v in set(df["base_model"])]
    sequences = sorted(set(df["sequence"]))
    groups = [*sequences, MEAN]
    tables = []
    for cond in order_conditions(df["condition"]):
        c = df[df["condition"] == cond]
        if c.empty:
            continue
        tseeds = sorted({int(k) for k in c["train_seed"].dropna()})
        cseeds = sorted({int(s) for s in c["seed"].dropna()})
        where = f"{dataset}, {alignment} alignment"
        title = f"Ablation over training seeds ({'clean run' if cond == CLEAN else cond}; {where})"
        caption = [f"Measured on {dataset}; ATE and RPE as in the methods table (translation m, rotation deg).",
                   f"Cells: mean ± sample std (ddof=1) over training seeds {', '.join(map(str, tseeds))} of each "
                   f"seed's value (its mean over corruption seeds {', '.join(map(str, cseeds))}); '{MEAN}': "
                   "each training seed's mean over the sequences.",
                   f"'{MARK}': the difference from {full} exceeds the training seed-to-seed spread (every "
                   f"training seed of the variant above every one of {full}, or every one below); "
                   "'failed': a run of the cell failed (see the notes); '-': not run."]
        t = Table(slug("ablation-seeds", cond, dataset, alignment), title, caption, "Variant", groups,
                  [METRIC_LABELS[m] for m in metrics], [])
        ref = {m: seed_values(c[c["base_model"] == full], m, sequences) for m in metrics}
        data = []
        for v in variants:
            rows = c[c["base_model"] == v]
            vals = {m: seed_values(rows, m, sequences) for m in metrics}
            bad = rows[rows["status"] != "ok"]
            cells = []
            for q in groups:
                failed = bad if q == MEAN else bad[bad["sequence"] == q]
                rec = {"dataset": dataset, "alignment": alignment, "variant": v, "condition": cond, "sequence": q}
                for m in metrics:
                    mean, std = _mean_std(vals[m][q])
                    mark = v != full and exceeds_spread(vals[m][q].values(), ref[m][q].values())
                    rec.update({m: mean, f"{m}_std": std, f"{m}_exceeds_spread": mark,
                                f"{m}_train_seeds": ";".join(f"{k}={x:.10g}" for k, x in sorted(vals[m][q].items()))})
                    if len(failed):
                        why = "; ".join(f"training seed {int(r.train_seed)}, {r.sequence}, seed {r.seed}: "
                                        f"{r.reason}" for r in failed.itertuples())
                        cells.append(Cell("failed", [t.note(f"{v}: {why}")]))
                    elif not vals[m][q]:
                        cells.append(Cell("-"))
                    else:
                        n = len(vals[m][q])
                        text = fmt_mean_std(mean, std) + (f" (n={n})" if n != len(tseeds) else "")
                        cells.append(Cell(text + (f" {MARK}" if mark else "")))
                rec["n_train_seeds"] = len(vals[metrics[0]][q]) if metrics else 0
                data.append(rec)
            t.rows.append((v, cells))
        t.data = pd.DataFrame(data)
        tables.append(t)
    return tables
