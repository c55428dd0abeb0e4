"""Reports from a results store: the paper's three tables and its figures, measured here.

    build_tables(records, model=None) -> (tables, messages)
    write_report(out, formats=("md", "csv", "tex"), model=None, metrics=HEADLINE, plots=True) -> Report

Tables (see `viobench.tables` for the cell rules), one of each per dataset source and alignment, never
mixing two sources or two alignments in one table:

- methods (paper Table 1): rows = models on the clean run (corruption "none"), columns = sequence x
  {ATE-trans, ATE-rot, ATE-rot origin, RPE-trans, RPE-rot} (`TABLE_METRICS`), plus the mean over sequences;
- degradation (Table 2): for one model (`model`, default every model), rows = the conditions stored at
  the paper's severity (clean first, then the paper's order), the same columns, and a companion table of
  the relative degradation versus the same model's clean run;
- severity: the same for the conditions stored at explicit severity levels (`blur@1` .. `blur@5`), when any;
- ablation (Table 3): rows = the ablation variants (ABLATION) on the clean run; until one of them is
  stored, a message says so instead of an empty table;
- ablation over training seeds (`viobench.ablation_table`): for the variants' runs whose config names a
  `train_seed` (what `viobench ablation` runs), one table per condition with mean ± std over training seeds
  and a mark where a variant's difference from the full model exceeds the seed-to-seed spread; these runs
  appear in no other table.

`write_report` builds everything in a temporary folder beside `<out>/report/` and swaps it in with renames,
so a reader never sees half a report: `<out>/report/tables/*.md|csv|tex`, `<out>/report/plots/*.png|svg`,
`<out>/report/README.md` (every table, as `viobench report` prints it).

An ATE-rot cell (and its relative degradation) whose alignment was ill-conditioned on any of its runs
(`viobench.scoring.ate_rot_ill_conditioned`) carries a dagger, explained in the table's dagger note.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd

from viobench.ablation_table import seeded_ablation_tables
from viobench.alignment import CONDITIONING_THRESHOLD
from viobench.labels import in_paper, paper_level, slug
from viobench.tables import (CLEAN, CONDITIONED, DIAGNOSTIC_KEYS, HEADLINE, MEAN, METRIC_LABELS, TABLE_METRICS, Cell,
                             Table,
                             aggregate, fmt_mean_std, fmt_num, fmt_rel, order_conditions, records_frame,
                             seed_means_over_sequences, to_csv, to_markdown, to_tex)

ABLATION = ("proposed-standard-fusion", "proposed-adaptive-fusion", "proposed-uncertainty-loss",
            "proposed-vision-only", "proposed")
FORMATS = ("md", "csv", "tex")
REPORT_DIR = "report"


def _caption(dataset: str, alignment: str, seeds: list[int], sequences: list[str]) -> list[str]:
    seeds_txt = (f"mean ± sample std (ddof=1) over seeds {', '.join(map(str, seeds))}" if len(seeds) > 1
                 else f"seed {seeds[0]}" if seeds else "no seed recorded")
    return [f"Measured on {dataset} (dataset source; tables of other sources are separate).",
            f"ATE and RPE (consecutive frames): RMSE per sequence after {alignment} alignment of the estimate "
            f"onto ground truth; translation in m, rotation in deg; 'ATE-rot origin': the rotation error after "
            f"origin alignment (first poses coincide) instead.",
            f"Cells: {seeds_txt}; '{MEAN}': mean over sequences {', '.join(sequences)}; "
            "'failed': a run of the cell failed (see the notes); '-': not run."]


class _Builder:
    """Cells of one (dataset, alignment) group."""

    def __init__(self, df: pd.DataFrame, metrics: Iterable[str]):
        self.df = df
        self.metrics = list(metrics)
        self.cells = aggregate(df, self.metrics)
        self._index = {(r.model, r.condition, r.sequence): r for r in self.cells.itertuples(index=False)}

    def cell(self, model: str, condition: str, sequence: str):
        return self._index.get((model, condition, sequence))

    def sequences(self, rows: list[tuple[str, str, str]]) -> list[str]:
        have = {s for (_, m, c) in rows for (m2, c2, s) in self._index if (m2, c2) == (m, c)}
        return sorted(have)

    def _dagger(self, t: Table, metric: str, cells: list, alignment: str) -> bool:
        """Whether `metric` of these cells is an alignment artefact; sets the table's dagger note if so."""
        ill = [c for c in cells if c is not None and not c.failed and c.ill_conditioned]
        if metric not in CONDITIONED or not ill:
            return False
        seqs = {c.sequence: c.conditioning_ratio for c in self.cells.itertuples(index=False) if c.ill_conditioned}
        where = ", ".join(f"{q} (s2/s1 = {fmt_num(r)})" for q, r in sorted(seqs.items()))
        t.dagger_note = (f"ATE-rot after {alignment} alignment is an alignment artefact here: the ground-truth "
                         f"positions of sequence {where} lie nearly on a line (s2/s1 below "
                         f"{CONDITIONING_THRESHOLD:g}), so the alignment's rotation about the direction of travel "
                         "is fitted to noise and ATE-rot measures that rotation. ATE-rot origin is the rotation "
                         "error (docs/REPORTS.md).")
        return True

    def _fail_note(self, t: Table, c) -> int:
        return t.note(f"{c.model}, {c.condition}, sequence {c.sequence}: " + "; ".join(c.reasons))

    def _values(self, model: str, condition: str, sequences: list[str]) -> dict[str, Any]:
        """Per group (sequence or MEAN): {"state": ok|failed|missing, metric: (mean, std), "cells": [...]}"""
        out: dict[str, Any] = {}
        cs = []
        for s in sequences:
            c = self.cell(model, condition, s)
            cs.append(c)
            if c is None:
                out[s] = {"state": "missing", "cells": []}
            elif c.failed:
                out[s] = {"state": "failed", "cells": [c]}
            else:
                out[s] = {"state": "ok", "cells": [c],
                          **{m: (getattr(c, m), getattr(c, f"{m}_std")) for m in self.metrics}}
        failed = [c for c in cs if c is not None and c.failed]
        if failed:
            out[MEAN] = {"state": "failed", "cells": failed}
        elif any(c is None for c in cs):
            out[MEAN] = {"state": "missing", "cells": []}
        else:
            sub = self.df[(self.df["model"] == model) & (self.df["condition"] == condition)
                          & (self.df["status"] == "ok")]
            out[MEAN] = {"state": "ok", "cells": cs,
                         **{m: seed_means_over_sequences(sub, m, sequences) for m in self.metrics}}
        return out

    def table(self, name: str, title: str, row_header: str, rows: list[tuple[str, str, str]],
              dataset: str, alignment: str, relative: bool = False) -> Table:
        """rows: (label, model, condition). With `relative`, a companion table of the relative degradation
        versus the row model's clean run, and rel_<metric> columns in the CSV data."""
        seqs = self.sequences(rows)
        groups = [*seqs, MEAN]
        seeds = sorted({int(s) for s in self.df["seed"].dropna()})
        subcols = [METRIC_LABELS[m] for m in self.metrics]
        t = Table(name, title, _caption(dataset, alignment, seeds, seqs), row_header, groups, subcols, [])
        rel = Table(name + "_relative", title + ": relative degradation versus the clean run",
                    [f"Measured on {dataset}, {alignment} alignment.",
                     "(corrupted - clean) / clean of the seed means, in %, versus the same model's clean "
                     "run (corruption none); 'failed': either run failed; '-': either was not run."],
                    row_header, groups, [METRIC_LABELS[m].split(" (")[0] + " (%)" for m in self.metrics], [])
        data = []
        coords = {(r.model, r.condition): (r.corruption, r.severity) for r in self.cells.itertuples(index=False)}
        for label, model, cond in rows:
            vals = self._values(model, cond, seqs)
            clean = self._values(model, CLEAN, seqs) if relative else None
            cells, rcells = [], []
            for g in groups:
                v = vals[g]
                corr, sev = coords.get((model, cond), (cond, ""))
                rec = {"dataset": dataset, "alignment": alignment, "model": model, "condition": cond,
                       "corruption": corr, "severity": sev, "sequence": g,
                       "status": {"missing": "not run"}.get(v["state"], v["state"])}
                cs = v["cells"]
                rec["n_seeds"] = max((c.n_seeds for c in cs), default=0)
                rec["reason"] = " | ".join(f"{c.sequence}: " + "; ".join(c.reasons) for c in cs if c.failed) \
                    or None
                for m in self.metrics:
                    mean, std = v[m] if v["state"] == "ok" else (np.nan, np.nan)
                    rec[m], rec[f"{m}_std"] = mean, std
                    if v["state"] == "failed":
                        cells.append(Cell("failed", sorted({self._fail_note(t, c) for c in cs if c.failed})))
                    elif v["state"] == "missing":
                        cells.append(Cell("-"))
                    else:
                        cells.append(Cell(fmt_mean_std(mean, std), dagger=self._dagger(t, m, cs, alignment)))
                    if m in CONDITIONED:
                        rec[f"{m}_ill_conditioned"] = v["state"] == "ok" and cells[-1].dagger
                    if relative and cond != CLEAN:
                        cv = clean[g]
                        if "failed" in (v["state"], cv["state"]):
                            bad = [c for c in v["cells"] + cv["cells"] if c.failed]
                            rcells.append(Cell("failed", sorted({self._fail_note(rel, c) for c in bad})))
                            r = np.nan
                        elif "missing" in (v["state"], cv["state"]):
                            rcells.append(Cell("-"))
                            r = np.nan
                        else:
                            c0 = cv[m][0]
                            r = (mean - c0) / c0 if c0 else np.nan
                            rcells.append(Cell(fmt_rel(r), dagger=self._dagger(rel, m, cs + cv["cells"], alignment)))
                        rec[f"rel_{m}"] = r
                    elif relative:
                        rec[f"rel_{m}"] = 0.0 if v["state"] == "ok" else np.nan
                data.append(rec)
            t.rows.append((label, cells))
            if relative and cond != CLEAN:
                rel.rows.append((label, rcells))
        t.data = pd.DataFrame(data)
        if relative and rel.rows:
            t.extra.append(rel)
        return t


def _level_rows(model: str, conds: list[str], levels: list[str]) -> list[tuple[str, str, str]]:
    """Rows of a severity table: the clean run, then each corruption's levels, its paper-setting run (stored
    without a level) shown at the paper's level."""
    rows = [(CLEAN, model, CLEAN)] if CLEAN in conds else []
    by: dict[str, list[tuple[int, str, str]]] = {}
    for c in levels:
        base, _, lv = c.partition("@")
        by.setdefault(base, []).append((int(lv) if lv.isdigit() else 99, c, c))
    for base, items in by.items():
        pl = paper_level(base)
        if base in conds and pl is not None and all(i[0] != pl for i in items):
            items.append((pl, f"{base}@{pl} ({'paper' if in_paper(base) else 'default'})", base))
        rows += [(label, model, cond) for _, label, cond in sorted(items)]
    return rows


def _groups(df: pd.DataFrame):
    for (ds, al), g in df.groupby(["dataset", "alignment"], sort=True):
        yield str(ds), str(al), g


def build_tables(records: Iterable[Any], model: str | None = None,
                 metrics: Iterable[str] = TABLE_METRICS) -> tuple[list[Table], list[str]]:
    """The methods, degradation and ablation tables of `records` (one per dataset source and alignment), and
    messages (e.g. that no ablation variant is stored yet)."""
    df = records_frame(records)
    tables: list[Table] = []
    messages: list[str] = []
    if df.empty:
        return tables, ["No records stored yet: run `viobench run` first."]
    if model is not None and model not in set(df["model"]):
        raise ValueError(f"no records of model {model!r}; stored models: {', '.join(sorted(set(df['model'])))}")
    for ds, al, g in _groups(df):
        seeded = g[g["train_seed"].notna() & g["base_model"].isin(ABLATION)]
        g = g.drop(seeded.index)  # the ablation's training-seed runs have their own tables only
        if g.empty:
            tables += seeded_ablation_tables(seeded, ds, al, metrics, ABLATION, ABLATION[-1])
            continue
        b = _Builder(g, metrics)
        suffix = (ds, al)
        where = f"{ds}, {al} alignment"
        models = sorted(set(g["model"]))
        main = [m for m in models if m not in ABLATION or m == "proposed"]
        if any(b.cell(m, CLEAN, s) is not None for m in main for s in set(g["sequence"])):
            rows = [(m, m, CLEAN) for m in main]
            tables.append(b.table(slug("methods", *suffix), f"Methods on the clean run ({where})", "Model",
                                  rows, ds, al))
        else:
            messages.append(f"Methods table ({where}): no clean run (corruption none) stored.")
        for m in ([model] if model else models):
            if m not in models:
                continue
            conds = order_conditions(g.loc[g["model"] == m, "condition"])
            paper = [c for c in conds if "@" not in c]
            levels = [c for c in conds if "@" in c]
            if paper == [CLEAN] and not levels:
                messages.append(f"Degradation table of {m} ({where}): only the clean run is stored.")
            elif len(paper) > 1 or paper != [CLEAN]:
                tables.append(b.table(slug("degradation", m, *suffix), f"Degradation of {m} ({where})",
                                      "Degradation", [(c, m, c) for c in paper], ds, al, relative=True))
            if levels:
                rows = _level_rows(m, conds, levels)
                tables.append(b.table(slug("severity", m, *suffix), f"Severity levels of {m} ({where})",
                                      "Degradation@level", rows, ds, al, relative=True))
        for m in ([model] if model else models):
            if m in models:
                t = tracking_table(g, m, ds, al)
                if t is not None:
                    tables.append(t)
        variants = [v for v in ABLATION if v in models]
        if any(v in models for v in ABLATION[:-1]):
            rows = [(v, v, CLEAN) for v in variants]
            tables.append(b.table(slug("ablation", *suffix), f"Ablation ({where})", "Variant", rows, ds, al))
        if not seeded.empty:
            tables += seeded_ablation_tables(seeded, ds, al, metrics, ABLATION, ABLATION[-1])
    if not any(t.name.startswith("ablation") for t in tables):
        messages.append("Ablation table (paper Table 3): no ablation variant is stored yet (expected models: "
                        + ", ".join(ABLATION[:-1]) + ", and proposed); nothing to show.")
    return tables, messages


def tracking_table(g: pd.DataFrame, model: str, ds: str, al: str) -> Table | None:
    """What the model said of its tracking (`diagnostics`): frames tracked OK, maps, IMU initialisation and
    real-time factor per condition and sequence, mean over seeds; None when it reports none."""
    c = g[(g["model"] == model) & g["tracked_ok_fraction"].notna()]
    if c.empty:
        return None
    inertial = c["imu_init_s"].notna().any() or c["model"].str.contains("inertial").any()
    subcols = ["OK %", "maps"] + (["IMU init s"] if inertial else []) + ["RT factor"]
    seqs = sorted(set(c["sequence"]))
    rows = []
    for cond in order_conditions(c["condition"]):
        cells = []
        for sq in seqs:
            x = c[(c["condition"] == cond) & (c["sequence"] == sq)]
            if x.empty:
                cells += [Cell("-") for _ in subcols]
                continue
            vals = [f"{100 * x['tracked_ok_fraction'].mean():.1f}", f"{x['maps'].mean():.3g}"]
            if inertial:
                v = x["imu_init_s"]
                vals.append("never" if v.isna().all() else f"{v.mean():.1f}")
            vals.append(f"{x['realtime_factor'].mean():.2f}" if x["realtime_factor"].notna().any() else "-")
            cells += [Cell(v) for v in vals]
        rows.append((cond, cells))
    caption = [f"Dataset: {ds}; seeds {', '.join(str(int(s)) for s in sorted(set(c['seed'].dropna())))} (mean).",
               "OK %: frames tracked OK of the frames fed (omitted frames are not fed); maps: maps started "
               "(1 = never lost); IMU init s: seconds until the IMU was initialised; RT factor: sequence time / "
               "wall time with pacing (> 1: faster than real time). From the records' `diagnostics`."]
    data = c[["condition", "sequence", "seed", *DIAGNOSTIC_KEYS]].reset_index(drop=True)
    return Table(slug("tracking", model, ds, al), f"Tracking of {model} ({ds})", caption, "Condition", seqs,
                 subcols, rows, data=data)


# ------------------------------------------------------------------ writing
@dataclass
class Report:
    tables: list[Table]
    messages: list[str]
    problems: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)

    def markdown(self) -> str:
        parts = [to_markdown(t) for t in self.tables]
        if self.messages:
            parts.append("\n".join(f"Note: {m}" for m in self.messages) + "\n")
        if self.problems:
            parts.append("\n".join(f"Skipped: {p}" for p in self.problems) + "\n")
        return "\n".join(parts)


def load_records(out: str | Path) -> tuple[list[Any], list[str]]:
    """Every readable record of the store at `out`, and the store's problems (one per unreadable record)."""
    from viobench.store import ResultStore

    out = Path(out)
    if not (out / "records").is_dir() and not (out / "results.sqlite").exists():
        raise ValueError(f"{out}: no results store here (no records/ or results.sqlite); "
                         "pass the results folder of `viobench run` (viobench report --results DIR)")
    with ResultStore(out) as store:
        recs = store.records()
        return recs, list(store.problems)


def _swap_in(tmp: Path, final: Path) -> None:
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def write_report(out: str | Path, formats: Iterable[str] = FORMATS, model: str | None = None,
                 metrics: Iterable[str] = HEADLINE, plots: bool = True, records: list | None = None) -> Report:
    """Build the tables (and plots) of the store at `out` into `<out>/report/` (swapped in atomically)."""
    out = Path(out)
    formats = list(formats)
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise ValueError(f"unknown format(s) {bad}; choose from {', '.join(FORMATS)}")
    problems: list[str] = []
    if records is None:
        records, problems = load_records(out)
    tables, messages = build_tables(records, model=model)
    rep = Report(tables, messages, problems)
    final = out / REPORT_DIR
    tmp = out / f".{REPORT_DIR}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        (tmp / "tables").mkdir(parents=True)
        writers = {"md": to_markdown, "csv": to_csv, "tex": to_tex}
        names = []
        for t in tables:
            for f in formats:
                p = tmp / "tables" / f"{t.name}.{f}"
                p.write_text(writers[f](t), encoding="utf-8")
                names.append(p.relative_to(tmp))
        if plots:
            from viobench import plots as P

            pm = list(metrics)
            names += [p.relative_to(tmp) for p in P.report_plots(records, out, tmp / "plots", pm, model, messages)]
        (tmp / "README.md").write_text("# viobench report\n\n" + rep.markdown(), encoding="utf-8")
        _swap_in(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rep.files = [final / n for n in names] + [final / "README.md"]
    return rep
