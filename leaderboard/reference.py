"""The paper's reported figures (`leaderboard/reference/table*.csv`): shown apart, never ranked with measured rows.

    load_reference(folder=REFERENCE_DIR) -> [RefTable]
    reference_markdown(tables) -> str

Each CSV is the paper's table transcribed as reported on real KITTI (not re-run), in the paper's units
(see `reference/README.md`). `#` lines are comments (the first one is the table's title). A table is shown
wide: one row per method / degradation / variant (in the paper's order), one column per sequence x metric.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

from viobench.leaderboard.records import REFERENCE_DIR

REFERENCE_LABEL = "reported on real KITTI, not re-run"
METRIC_NAMES = {"ate_trans": "ATE-trans", "ate_rot": "ATE-rot", "rpe_trans": "RPE-trans", "rpe_rot": "RPE-rot"}
COMBINED_FLAG = "ate_trans_is_combined"


@dataclass
class RefTable:
    name: str                   # file stem
    title: str
    comments: list[str]
    row_header: str             # "method", "degradation", "variant"
    sequences: list[str]
    metrics: list[str]          # CSV column names, e.g. ate_trans
    rows: list[tuple[str, dict[tuple[str, str], str]]]   # label -> (sequence, metric) -> text as reported
    marked: set[tuple[str, str]] = field(default_factory=set)  # (label, sequence) whose ATE is "combined" (*)

    def value(self, label: str, sequence: str, metric: str) -> float | None:
        for lab, vals in self.rows:
            if lab == label:
                t = vals.get((sequence, metric), "")
                return float(t) if t else None
        raise KeyError(label)


def read_reference_csv(path: str | Path) -> RefTable:
    p = Path(path)
    text = p.read_text(encoding="utf-8")
    comments = [ln[1:].strip() for ln in text.splitlines() if ln.startswith("#")]
    body = "\n".join(ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#"))
    reader = csv.DictReader(io.StringIO(body))
    head = reader.fieldnames or []
    if len(head) < 3 or head[1] != "sequence":
        raise ValueError(f"{p}: expected a header 'label,sequence,metric...', got {head}")
    label_col = head[0]
    metrics = [h for h in head[2:] if h in METRIC_NAMES]
    order: list[str] = []
    seqs: list[str] = []
    vals: dict[str, dict[tuple[str, str], str]] = {}
    marked = set()
    for i, row in enumerate(reader, start=2):
        lab, seq = row[label_col].strip(), row["sequence"].strip()
        if lab not in vals:
            order.append(lab)
            vals[lab] = {}
        if seq not in seqs:
            seqs.append(seq)
        for m in metrics:
            t = (row.get(m) or "").strip()
            if t:
                v = float(t)
                if not math.isfinite(v):
                    raise ValueError(f"{p}: data row {i}: {m} is {t!r}, expected a finite number")
            vals[lab][(seq, m)] = t
        if (row.get(COMBINED_FLAG) or "").strip() == "1":
            marked.add((lab, seq))
    title = comments[0] if comments else p.stem
    return RefTable(p.stem, title, comments[1:], label_col, seqs, metrics, [(lab, vals[lab]) for lab in order],
                    marked)


def load_reference(folder: str | Path = REFERENCE_DIR) -> list[RefTable]:
    return [read_reference_csv(p) for p in sorted(Path(folder).glob("table*.csv"))]


def cell_text(t: RefTable, label: str, seq: str, metric: str) -> str:
    v = dict(t.rows)[label].get((seq, metric), "")
    if not v:
        return "-"
    return v + ("*" if metric == "ate_trans" and (label, seq) in t.marked else "")


def reference_markdown(tables: list[RefTable]) -> str:
    out = [f"# The paper's reported figures ({REFERENCE_LABEL})", "",
           "Transcribed from the paper's Tables 1-3 (Alaba and Motai, \"Uncertainty-Aware Adaptive Sensor Fusion "
           "for Autonomous Navigation\"), in the paper's units, which it does not state (ATE-trans presumably "
           "in m). These numbers were not measured by viobench, are not comparable with the boards above "
           "(different data and protocol), and are not ranked.", ""]
    for t in tables:
        out += [f"### {t.title}", ""]
        out += [f"_{c}_  " for c in t.comments]
        if t.marked:
            out.append("_*: the paper's ATE covers translation and rotation together._  ")
        out.append("")
        head = [t.row_header] + [f"{s} {METRIC_NAMES[m]}" for s in t.sequences for m in t.metrics]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|")
        for lab, _ in t.rows:
            out.append("| " + " | ".join([lab] + [cell_text(t, lab, s, m) for s in t.sequences for m in t.metrics])
                       + " |")
        out.append("")
    return "\n".join(out) + "\n"
