"""Result tables from stored records: one row per record, aggregation over seeds, and the table model.

    records_frame(records) -> DataFrame      one row per record (grid coordinates, status, metrics, files)
    aggregate(df) -> DataFrame               one row per cell (dataset, alignment, model, condition, sequence):
                                             mean and sample std (ddof=1) over seeds, failures and reasons
    Table                                    a rendered table: caption, two-level header, rows of cells,
                                             footnotes, and a tidy DataFrame for CSV
    to_markdown(t), to_tex(t), to_csv(t)     the writers

A cell is "failed" when any of its seeds failed (the reasons go to a numbered footnote); it never shows a
number then. A cell with no record shows "-" (not run). Relative degradation is
``(corrupted - clean) / clean`` of the seed means, per sequence and for the mean over sequences. An ATE-rot
value under an ill-conditioned positional alignment (`metrics["alignment_conditioning"]`, see
`viobench.alignment.conditioning`) carries a dagger and the table a note saying why.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np
import pandas as pd

HEADLINE = ("ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg")  # the paper's four (and its figures)
# the report's tables: the paper's four, and beside ATE-rot the rotation error after origin alignment
TABLE_METRICS = ("ate_trans_m", "ate_rot_deg", "ate_rot_origin_deg", "rpe_trans_m", "rpe_rot_deg")
CONDITIONED = ("ate_rot_deg",)  # the metrics an ill-conditioned positional alignment makes an artefact
DAGGER = "\u2020"
METRIC_LABELS = {"ate_trans_m": "ATE-trans (m)", "ate_rot_deg": "ATE-rot (deg)",
                 "ate_rot_origin_deg": "ATE-rot origin (deg)",
                 "rpe_trans_m": "RPE-trans (m)", "rpe_rot_deg": "RPE-rot (deg)",
                 "t_rel_pct": "t_rel (%)", "r_rel_deg_per_100m": "r_rel (deg/100m)"}
CLEAN = "none"
# the paper's degradations in its order (Table 2), then anything else alphabetically
CONDITION_ORDER = ("none", "occlusion", "blur", "frame_omission", "imu_noise", "imu_dropout", "all")
PAPER_NAMES = {"none": "Standard Condition", "occlusion": "Occlusion", "blur": "Image Blurring",
               "frame_omission": "Frame Omission", "imu_noise": "IMU Noise", "imu_dropout": "IMU Missing",
               "all": "All Degradation"}
GROUP_KEYS = ("dataset", "alignment")
CELL_KEYS = ("dataset", "alignment", "model", "condition", "corruption", "severity", "sequence")
MEAN = "mean"  # the column group of the mean over sequences


# ------------------------------------------------------------------ records -> rows
def severity_label(corruption: str, severity: Any) -> str:
    """'' for the clean run, 'paper' for the default (None or 'paper'), else the level as text."""
    if corruption == CLEAN:
        return ""
    return "paper" if severity in (None, "paper") else str(severity)


def condition_label(corruption: str, severity: Any) -> str:
    sev = severity_label(corruption, severity)
    return corruption if sev in ("", "paper") else f"{corruption}@{sev}"


def dataset_label(record: Any) -> str:
    """The dataset source, plus the frame slice for runs on part of a sequence (`--frames`): a table
    never averages a slice with whole sequences or with another slice."""
    source = record.dataset.get("source") or "unknown"
    frames = (record.cell or {}).get("frames")
    return source if not frames else f"{source}, frames {frames[0]}:{frames[1]}"


# what a model's `diagnostics()` may report that the tables show (the ORB-SLAM3 models report all four)
DIAGNOSTIC_KEYS = ("tracked_ok_fraction", "maps", "imu_init_s", "realtime_factor")


def records_frame(records: Iterable[Any]) -> pd.DataFrame:
    """One row per ResultRecord: grid coordinates (`model` is `labels.model_label`: the name, plus `.seed<K>`
    for a training seed; `base_model` the name, `train_seed` K or None), dataset source, alignment, status,
    metrics, files, and the alignment's conditioning (`conditioning_ratio` s2/s1, NaN when not recorded; `ill_conditioned`)."""
    from viobench.labels import model_label, train_seed_of
    from viobench.scoring import METRIC_KEYS, ate_rot_ill_conditioned

    rows = []
    for r in records:
        corr = r.corruption["spec"]
        frames = r.dataset.get("frames") or [None, None]
        row = {"dataset": dataset_label(r), "source": r.dataset.get("source") or "unknown", "alignment": r.alignment,
               "model": model_label(r.model), "base_model": r.model["name"], "train_seed": train_seed_of(r.model),
               "corruption": corr,
               "severity": severity_label(corr, r.corruption.get("severity")),
               "condition": condition_label(corr, r.corruption.get("severity")),
               "sequence": r.dataset["sequence"], "seed": r.corruption.get("seed"),
               "status": r.status["state"], "reason": r.status.get("reason"),
               "cell_id": r.cell_id, "root": r.dataset.get("root"),
               "frame_start": frames[0] if frames else None, "n_frames": r.dataset.get("n_frames"),
               "kitti_file": (r.files or {}).get("kitti"), "tum_file": (r.files or {}).get("tum")}
        for k in METRIC_KEYS:
            v = r.metric(k) if r.ok else None
            row[k] = np.nan if v is None else float(v)
        cond = r.metric("alignment_conditioning") if r.ok else None
        row["conditioning_ratio"] = float(cond["ratio"]) if isinstance(cond, dict) else np.nan
        row["ill_conditioned"] = r.ok and ate_rot_ill_conditioned(r.metrics)
        diag = getattr(r, "diagnostics", None) or {}
        for k in DIAGNOSTIC_KEYS:
            v = diag.get(k)
            row[k] = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else np.nan
        rows.append(row)
    cols = ["dataset", "source", "alignment", "model", "base_model", "train_seed", "corruption", "severity", "condition", "sequence", "seed",
            "status",
            "reason", "cell_id", "root", "frame_start", "n_frames", "kitti_file", "tum_file", *METRIC_KEYS,
            "conditioning_ratio", "ill_conditioned", *DIAGNOSTIC_KEYS]
    return pd.DataFrame(rows, columns=cols)


def condition_sort_key(condition: str) -> tuple:
    base, _, sev = condition.partition("@")
    i = CONDITION_ORDER.index(base) if base in CONDITION_ORDER else len(CONDITION_ORDER)
    return (i, base, -1 if not sev else (int(sev) if sev.isdigit() else 99), sev)


def order_conditions(conditions: Iterable[str]) -> list[str]:
    return sorted(set(conditions), key=condition_sort_key)


def aggregate(df: pd.DataFrame, metrics: Iterable[str] = HEADLINE) -> pd.DataFrame:
    """One row per cell: `<metric>` (mean over ok seeds), `<metric>_std` (ddof=1; NaN with one seed), `n_seeds`,
    `n_failed`, `seeds`, `reasons` (a list of 'seed s: reason'), `failed` (any seed failed), `ill_conditioned`
    (any ok seed's alignment was) and `conditioning_ratio` (the smallest)."""
    metrics = list(metrics)
    out = []
    for key, g in df.groupby(list(CELL_KEYS), sort=False, dropna=False):
        row = dict(zip(CELL_KEYS, key))
        ok = g[g["status"] == "ok"]
        bad = g[g["status"] != "ok"]
        for m in metrics:
            vals = ok[m].dropna().to_numpy(float)
            row[m] = float(vals.mean()) if vals.size else np.nan
            row[f"{m}_std"] = float(vals.std(ddof=1)) if vals.size > 1 else np.nan
        row["n_seeds"] = int(len(g))
        row["n_failed"] = int(len(bad))
        row["seeds"] = sorted(int(s) for s in g["seed"].dropna())
        row["reasons"] = [f"seed {s}: {r}" for s, r in zip(bad["seed"], bad["reason"])]
        row["failed"] = bool(len(bad))
        row["ill_conditioned"] = bool(ok["ill_conditioned"].any())
        row["conditioning_ratio"] = float(ok["conditioning_ratio"].min()) if len(ok) else np.nan
        out.append(row)
    cols = [*CELL_KEYS, *[c for m in metrics for c in (m, f"{m}_std")], "n_seeds", "n_failed", "seeds",
            "reasons", "failed", "ill_conditioned", "conditioning_ratio"]
    return pd.DataFrame(out, columns=cols)


def seed_means_over_sequences(df: pd.DataFrame, metric: str, sequences: list[str]) -> tuple[float, float]:
    """(mean, std over seeds) of the per-seed mean over `sequences`; std is NaN unless every seed covers every
    sequence and there are at least two seeds."""
    piv = df.pivot_table(index="seed", columns="sequence", values=metric, aggfunc="mean")
    per_seq = piv.mean(axis=0)
    mean = float(per_seq.reindex(sequences).mean())
    complete = piv.reindex(columns=sequences).dropna()
    if len(complete) == len(piv) and len(piv) > 1:
        return mean, float(complete.mean(axis=1).std(ddof=1))
    return mean, float("nan")


# ------------------------------------------------------------------ formatting
def fmt_num(v: float | None) -> str:
    """4 decimals from 0.1 up (the paper's style), 4 significant digits below."""
    if v is None or not math.isfinite(v):
        return "-"
    if v == 0:
        return "0"
    return f"{v:.4f}" if abs(v) >= 0.1 else f"{v:.4g}"


def fmt_mean_std(mean: float, std: float) -> str:
    if not math.isfinite(mean):
        return "-"
    if not math.isfinite(std):
        return fmt_num(mean)
    if std <= 1e-9 * abs(mean):  # identical seeds up to float rounding
        std = 0.0
    return f"{fmt_num(mean)} ± {fmt_num(std)}"


def fmt_rel(rel: float | None) -> str:
    if rel is None or not math.isfinite(rel):
        return "-"
    return f"{100.0 * rel:+.2f} %"


# ------------------------------------------------------------------ the table model
@dataclass
class Cell:
    text: str                      # "-", "failed" or the formatted number(s)
    notes: list[int] = field(default_factory=list)  # footnote numbers (failed cells)
    dagger: bool = False           # an alignment artefact: see the table's `dagger_note`

    @property
    def failed(self) -> bool:
        return self.text == "failed"


@dataclass
class Table:
    """A table in the paper's layout: rows x (column group x sub-column), with captions and footnotes."""

    name: str                       # file stem, e.g. "methods_embedded-rendered_se3"
    title: str
    caption: list[str]              # lines: dataset source, alignment, averaging, units
    row_header: str
    groups: list[str]               # column groups, e.g. sequences then "mean"
    subcols: list[str]              # sub-columns of every group, e.g. the metric labels
    rows: list[tuple[str, list[Cell]]]
    notes: list[str] = field(default_factory=list)
    data: pd.DataFrame = field(default_factory=pd.DataFrame)  # the tidy numbers, for CSV
    extra: list["Table"] = field(default_factory=list)        # companion tables written in the same files
    dagger_note: str | None = None  # what a dagger on a cell means (ill-conditioned alignment)

    def note(self, text: str) -> int:
        """The footnote number of `text` (added once)."""
        if text not in self.notes:
            self.notes.append(text)
        return self.notes.index(text) + 1


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|")


def to_markdown(t: Table) -> str:
    out = [f"### {t.title}", ""]
    out += [f"_{line}_  " if i < len(t.caption) - 1 else f"_{line}_" for i, line in enumerate(t.caption)]
    out.append("")
    head = [t.row_header] + [f"{g} {s}" for g in t.groups for s in t.subcols]
    out.append("| " + " | ".join(_md_escape(h) for h in head) + " |")
    out.append("|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|")
    for label, cells in t.rows:
        texts = [c.text + (f" {DAGGER}" if c.dagger else "") + ("".join(f" [{n}]" for n in c.notes))
                 for c in cells]
        out.append("| " + " | ".join(_md_escape(x) for x in [label, *texts]) + " |")
    if t.notes or t.dagger_note:
        out.append("")
        out += [f"[{i}] {_md_escape(n)}  " for i, n in enumerate(t.notes, 1)]
        if t.dagger_note:
            out.append(f"{DAGGER} {_md_escape(t.dagger_note)}  ")
    text = "\n".join(out) + "\n"
    for e in t.extra:
        text += "\n" + to_markdown(e)
    return text


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{",
        "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def tex_escape(s: str) -> str:
    s = "".join(_TEX.get(ch, ch) for ch in str(s))
    return s.replace("±", r"$\pm$")


def to_tex(t: Table) -> str:
    """A `table*` environment in the paper's style (`tabular` with `\\multirow` and `\\resizebox`: the packages
    multirow and graphicx, as the paper's own tables)."""
    n = len(t.subcols)
    spec = "|l|" + "|".join("r" * n for _ in t.groups) + "|"
    lines = [r"\begin{table*}[!ht]", r"\centering", r"\caption{" + tex_escape(t.title) + ". "
             + tex_escape(" ".join(t.caption)) + "}", r"\label{tab:" + t.name.replace("_", "-") + "}",
             r"\resizebox{\textwidth}{!}{%", r"\begin{tabular}{" + spec + "}", r"\hline"]
    lines.append(r"\multirow{2}{*}{" + tex_escape(t.row_header) + "} & "
                 + " & ".join(r"\multicolumn{" + str(n) + "}{c|}{" + tex_escape(g) + "}" for g in t.groups)
                 + r" \\ \cline{2-" + str(1 + n * len(t.groups)) + "}")
    lines.append(" & " + " & ".join(tex_escape(s) for _ in t.groups for s in t.subcols) + r" \\ \hline")
    for label, cells in t.rows:
        texts = [tex_escape(c.text) + (r"$^\dagger$" if c.dagger else "")
                 + ("$^{" + ",".join(map(str, c.notes)) + "}$" if c.notes else "") for c in cells]
        lines.append(" & ".join([tex_escape(label), *texts]) + r" \\")
    lines += [r"\hline", r"\end{tabular}%", "}"]
    for i, note in enumerate(t.notes, 1):
        lines.append(r"\par{\footnotesize $^{" + str(i) + "}$ " + tex_escape(note) + "}")
    if t.dagger_note:
        lines.append(r"\par{\footnotesize $^\dagger$ " + tex_escape(t.dagger_note) + "}")
    lines.append(r"\end{table*}")
    text = "\n".join(lines) + "\n"
    for e in t.extra:
        text += "\n" + to_tex(e)
    return text


def to_csv(t: Table) -> str:
    buf = io.StringIO()
    t.data.to_csv(buf, index=False, float_format="%.10g")
    return buf.getvalue()
