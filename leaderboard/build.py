"""The leaderboard model: one board per dataset and protocol, built from result records.

    build_boards(records, reference_model="stereo-vo") -> [Board]
    to_markdown(boards, reference_tables) -> str

A board is one (dataset, alignment) group (`viobench.tables.dataset_label`: the dataset source, plus the
frame slice for runs on part of a sequence); two groups are never mixed. Rows are models, measured and
submitted alike (a submitted row is marked); columns:

- clean ATE-trans and RPE-trans (condition "none");
- ATE-trans under each corruption stored in the group;
- the mean over the corruptions (ATE-trans), the relative degradation versus the same model's clean
  ATE-trans, ``(E_c - E_clean) / E_clean``, as its mean and its worst (largest) value over corruptions;
- mCE (%): in the spirit of ImageNet-C's mean corruption error, each corruption's ATE-trans divided by the
  reference model's ATE-trans under the same corruption, averaged over corruptions (100 % = as robust as
  the reference; the reference model is stated on the board);
- KITTI t_rel (%) and r_rel (deg/100 m) on the clean run;
- ms/frame (the model's own time, mean over its runs in the group; self-reported for submissions) and the
  parameter count where the record states one.

Every figure is first the mean over seeds (per sequence), then the mean over the group's sequences; a value
needs every sequence of the group, otherwise it shows "-" (not run). A cell any of whose runs failed shows
"failed" (the reasons are listed under the board), sorts after every number, and makes the derived columns
(mean, degradation, mCE) "failed" too. Rows are ranked by the mean over corruptions (lower is better).

Every text of the Markdown that comes from records (model names, conditions, a submission's authors and url,
failure reasons, file names) goes through `md_escape`: HTML-escaped and with Markdown's link, image, emphasis,
code and table characters escaped, on one line. A submission's url is shown only where it is an http(s) URL
(`safe_url`).
"""

from __future__ import annotations

import html
import math
import re
import unicodedata
from dataclasses import dataclass, field
from typing import Any, Iterable
from urllib.parse import urlsplit

import numpy as np
import pandas as pd

from viobench.tables import CLEAN, METRIC_LABELS, aggregate, fmt_num, order_conditions, records_frame

from viobench.leaderboard.records import is_submitted

METRICS = ("ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct", "r_rel_deg_per_100m")
DEFAULT_REFERENCE = "stereo-vo"
OK, FAILED, MISSING = "ok", "failed", "missing"


@dataclass
class Value:
    """One cell: a number, 'failed' or missing; `text` is how it is shown, `sort` the key for sorting."""

    state: str
    value: float | None = None
    text: str = "-"

    @property
    def sort(self) -> str:
        if self.state == FAILED:
            return "Infinity"
        if self.state != OK or self.value is None:
            return ""
        return repr(float(self.value))


def num(v: float | None, fmt=fmt_num) -> Value:
    if v is None or not math.isfinite(v):
        return Value(MISSING)
    return Value(OK, float(v), fmt(float(v)))


def failed() -> Value:
    return Value(FAILED, None, "failed")


def fmt_pct(v: float) -> str:
    return f"{100.0 * v:.2f}"


@dataclass
class Column:
    key: str
    label: str
    kind: str = "num"       # "num" or "text"
    help: str = ""


@dataclass
class Row:
    model: str
    provenance: str          # "measured" or "submitted"
    values: dict[str, Value]
    rank: int | None = None
    info: str = ""           # e.g. the submission's authors and url


@dataclass
class Board:
    dataset: str
    source: str
    alignment: str
    sequences: list[str]
    conditions: list[str]
    seeds: list[int]
    reference_model: str | None
    columns: list[Column]
    rows: list[Row]
    notes: list[str] = field(default_factory=list)
    records: pd.DataFrame = field(default_factory=pd.DataFrame)   # one row per record (the "all runs" table)
    cells: pd.DataFrame = field(default_factory=pd.DataFrame)     # tables.aggregate of the group

    @property
    def title(self) -> str:
        return f"{self.dataset}, {self.alignment} alignment"

    @property
    def slug(self) -> str:
        return "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in f"{self.dataset}_{self.alignment}")

    def caption(self) -> list[str]:
        src = ("the embedded dataset: real KITTI poses, IMU and calibration with images rendered by viobench "
               "(not real KITTI images)" if self.source == "embedded-rendered" else
               "real KITTI odometry" if self.source == "kitti" else self.source)
        ref = (f"mCE: corruption errors (ATE-trans) normalised by {self.reference_model}'s, averaged over "
               "corruptions (100 = as robust as the reference)" if self.reference_model else
               "mCE: not computed (the reference model has no complete runs in this group)")
        return [f"Dataset: {src}. Protocol: ATE/RPE after {self.alignment} alignment; KITTI t_rel/r_rel unaligned.",
                f"Sequences {', '.join(self.sequences)}; seeds {', '.join(map(str, self.seeds)) or '-'}; every "
                "figure is the mean over seeds, then over sequences. ATE/RPE in m, t_rel in %, r_rel in deg/100 m.",
                f"{ref}. Ranked by the mean ATE-trans over corruptions (lower is better); "
                "'failed': a run failed (see the notes); '-': not run."]


def _label(cond: str) -> str:
    from viobench.plots import condition_name

    return condition_name(cond)


def _mean_over_sequences(cells: pd.DataFrame, model: str, cond: str, metric: str,
                         sequences: list[str], notes: list[str]) -> Value:
    c = cells[(cells["model"] == model) & (cells["condition"] == cond)]
    if c.empty:
        return Value(MISSING)
    if c["failed"].any():
        for r in c[c["failed"]].itertuples(index=False):
            for reason in r.reasons:
                n = f"{model}, {_label(cond)}, sequence {r.sequence}, {reason}"
                if n not in notes:
                    notes.append(n)
        return failed()
    per = c.groupby("sequence")[metric].mean()
    if set(per.index) != set(sequences) or per.isna().any():
        return Value(MISSING)
    return num(float(per.reindex(sequences).mean()))


def _ms_per_frame(recs: list[Any]) -> Value:
    vals = [r.timing.get("ms_per_frame") for r in recs if r.ok]
    vals = [float(v) for v in vals if isinstance(v, (int, float)) and math.isfinite(v)]
    return num(float(np.mean(vals)), lambda v: f"{v:.1f}") if vals else Value(MISSING)


def parameters_of(recs: list[Any]) -> int | None:
    for r in recs:
        sub = r.model.get("submission") or {}
        for v in (sub.get("parameters"), (r.model.get("config") or {}).get("n_parameters"),
                  r.model.get("parameters")):
            if isinstance(v, int) and not isinstance(v, bool):
                return v
    return None


def _fmt_params(n: float) -> str:
    n = int(n)
    return f"{n / 1e6:.3f} M" if n >= 1_000_000 else (f"{n / 1e3:.1f} k" if n >= 1000 else str(n))


def safe_url(url: Any) -> str:
    """`url` where it is an absolute http(s) URL without spaces or control characters, else ""."""
    if not isinstance(url, str) or not url or len(url) > 2048:
        return ""
    if any(ch.isspace() or unicodedata.category(ch) == "Cc" for ch in url):
        return ""
    try:
        parts = urlsplit(url)
    except ValueError:
        return ""
    return url if parts.scheme.lower() in ("http", "https") and parts.netloc else ""


def submission_info(recs: list[Any]) -> str:
    """The authors and (http(s) only) url of the newest submission among `recs`, as plain text."""
    subs = [(str(r.created), r.model.get("submission")) for r in recs if isinstance(r.model.get("submission"), dict)]
    if not subs:
        return ""
    s = max(subs, key=lambda x: x[0])[1]
    authors = s.get("authors") if isinstance(s.get("authors"), list) else []
    text = ", ".join(str(a) for a in authors)
    return ", ".join(x for x in (text, safe_url(s.get("url"))) if x)


def _rank_key(row: Row) -> tuple:
    v = row.values["mean_corrupted"]
    return (0, v.value, row.model) if v.state == OK else (1 if v.state == FAILED else 2, 0.0, row.model)


def build_board(recs: list[Any], reference_model: str | None = DEFAULT_REFERENCE) -> Board:
    """The board of one group's records (all of the same `dataset_label` and alignment)."""
    df = records_frame(recs)
    cells = aggregate(df, METRICS)
    dataset, alignment = df["dataset"].iloc[0], df["alignment"].iloc[0]
    sequences = sorted(set(df["sequence"]))
    conditions = order_conditions(df["condition"])
    corruptions = [c for c in conditions if c != CLEAN]
    notes: list[str] = []
    models = sorted(set(df["model"]))
    by_model = {m: [r for r in recs if r.model["name"] == m] for m in models}

    def ate(m: str, cond: str) -> Value:
        return _mean_over_sequences(cells, m, cond, "ate_trans_m", sequences, notes)

    ref = reference_model if reference_model in models else None
    ref_ate = {c: ate(ref, c) for c in corruptions} if ref else {}
    if ref and not all(v.state == OK and v.value > 0 for v in ref_ate.values()):
        ref = None
    columns = [Column("rank", "Rank", help="by the mean ATE-trans over corruptions"),
               Column("model", "Model", "text"),
               Column("clean_ate", "Clean ATE-trans (m)", help="ATE-trans, condition none"),
               Column("clean_rpe", "Clean RPE-trans (m)", help="RPE-trans, condition none")]
    columns += [Column(f"ate:{c}", f"{_label(c)} ATE-trans (m)", help=f"ATE-trans under {c}") for c in corruptions]
    columns += [Column("mean_corrupted", "Mean over corruptions ATE-trans (m)"),
                Column("rel_mean", "Rel. degradation mean (%)", help="mean of (E_c - E_clean) / E_clean"),
                Column("rel_worst", "Rel. degradation worst (%)", help="max of (E_c - E_clean) / E_clean"),
                Column("mce", f"mCE vs {ref} (%)" if ref else "mCE (%)",
                       help="mean over corruptions of E_c / E_c(reference), ATE-trans"),
                Column("t_rel", "KITTI t_rel (%)", help="clean run"),
                Column("r_rel", "KITTI r_rel (deg/100m)", help="clean run"),
                Column("ms", "ms/frame"),
                Column("params", "Parameters")]
    rows = []
    for m in models:
        v: dict[str, Value] = {}
        clean = ate(m, CLEAN)
        v["clean_ate"] = clean
        v["clean_rpe"] = _mean_over_sequences(cells, m, CLEAN, "rpe_trans_m", sequences, notes)
        per = {c: ate(m, c) for c in corruptions}
        for c in corruptions:
            v[f"ate:{c}"] = per[c]
        states = {x.state for x in per.values()}
        if not corruptions or MISSING in states:
            v["mean_corrupted"] = v["rel_mean"] = v["rel_worst"] = v["mce"] = Value(MISSING)
        elif FAILED in states:
            v["mean_corrupted"] = v["rel_mean"] = v["rel_worst"] = v["mce"] = failed()
        else:
            e = np.array([per[c].value for c in corruptions])
            v["mean_corrupted"] = num(float(e.mean()))
            if clean.state == OK and clean.value > 0:
                rel = (e - clean.value) / clean.value
                v["rel_mean"], v["rel_worst"] = num(float(rel.mean()), fmt_pct), num(float(rel.max()), fmt_pct)
            else:
                v["rel_mean"] = v["rel_worst"] = failed() if clean.state == FAILED else Value(MISSING)
            if ref:
                ce = e / np.array([ref_ate[c].value for c in corruptions])
                v["mce"] = num(float(ce.mean()), fmt_pct)
            else:
                v["mce"] = Value(MISSING)
        v["t_rel"] = _mean_over_sequences(cells, m, CLEAN, "t_rel_pct", sequences, notes)
        v["r_rel"] = _mean_over_sequences(cells, m, CLEAN, "r_rel_deg_per_100m", sequences, notes)
        v["ms"] = _ms_per_frame(by_model[m])
        p = parameters_of(by_model[m])
        v["params"] = Value(MISSING) if p is None else Value(OK, float(p), _fmt_params(p))
        sub = any(is_submitted(r) for r in by_model[m])
        info = submission_info(by_model[m]) if sub else ""
        rows.append(Row(m, "submitted" if sub else "measured", v, info=info))
    rows.sort(key=_rank_key)
    for i, r in enumerate(rows, 1):
        r.rank = i
        r.values["rank"] = Value(OK, float(i), str(i))
        r.values["model"] = Value(OK, None, r.model + (" (submitted)" if r.provenance == "submitted" else ""))
    seeds = sorted({int(s) for s in df["seed"].dropna()})
    full = df.copy()
    full["provenance"] = ["submitted" if is_submitted(r) else "measured" for r in recs]
    full["ms_per_frame"] = [r.timing.get("ms_per_frame") for r in recs]
    return Board(dataset, df["source"].iloc[0], alignment, sequences, conditions, seeds, ref, columns, rows, notes,
                 full, cells)


def _normalise(r: Any) -> Any:
    """A record of the embedded dataset that failed before its sequence opened (e.g. its worker died) still
    names the cell's dataset ("embedded"); it belongs with the "embedded-rendered" records."""
    import dataclasses

    if (r.dataset or {}).get("source") == "embedded":
        return dataclasses.replace(r, dataset={**r.dataset, "source": "embedded-rendered"})
    return r


def group_records(records: Iterable[Any]) -> dict[tuple[str, str], list[Any]]:
    from viobench.tables import dataset_label

    groups: dict[tuple[str, str], list[Any]] = {}
    for r in map(_normalise, records):
        groups.setdefault((dataset_label(r), r.alignment), []).append(r)
    return dict(sorted(groups.items()))


def build_boards(records: Iterable[Any], reference_model: str | None = DEFAULT_REFERENCE) -> list[Board]:
    return [build_board(recs, reference_model) for recs in group_records(records).values()]


# ------------------------------------------------------------------ the all-runs table
RUN_COLUMNS = [Column("model", "Model", "text"), Column("provenance", "Provenance", "text"),
               Column("condition", "Condition", "text"), Column("sequence", "Sequence", "text"),
               Column("seed", "Seed"), Column("status", "Status", "text")] + \
              [Column(m, METRIC_LABELS[m]) for m in METRICS] + [Column("ms_per_frame", "ms/frame")]


def run_rows(board: Board) -> list[dict[str, Value]]:
    """One row per record of the board: the stored numbers themselves."""
    out = []
    df = board.records.sort_values(["model", "condition", "sequence", "seed"], key=lambda s: s.astype(str))
    for r in df.itertuples(index=False):
        row = {"model": Value(OK, None, r.model), "provenance": Value(OK, None, r.provenance),
               "condition": Value(OK, None, r.condition), "sequence": Value(OK, None, str(r.sequence)),
               "seed": num(r.seed, lambda v: str(int(v))) if r.seed is not None else Value(MISSING),
               "status": Value(OK, None, r.status)}
        for m in METRICS:
            row[m] = failed() if r.status != "ok" else num(getattr(r, m))
        ms = r.ms_per_frame
        row["ms_per_frame"] = num(ms, lambda v: f"{v:.2f}") if ms is not None else Value(MISSING)
        out.append(row)
    return out


# ------------------------------------------------------------------ Markdown
_MD_PUNCT = re.compile(r"([\\`*_\[\](){}!|])")   # backslash-escaped: CommonMark and Python-Markdown agree


def md_escape(text: Any) -> str:
    """`text` as literal Markdown inline text: one line, HTML-escaped, no link, image, emphasis, code or cell break."""
    one_line = "".join(" " if unicodedata.category(ch) in ("Cc", "Zl", "Zp") else ch for ch in str(text))
    return html.escape(_MD_PUNCT.sub(r"\\\1", one_line), quote=True).replace("~", "&#126;")


def md_table(columns: list[Column], rows: list[dict[str, Value]]) -> list[str]:
    out = ["| " + " | ".join(md_escape(c.label) for c in columns) + " |",
           "|" + "|".join(":---" if c.kind == "text" else "---:" for c in columns) + "|"]
    for r in rows:
        out.append("| " + " | ".join(md_escape(r[c.key].text if c.key in r else "-") for c in columns) + " |")
    return out


def board_markdown(b: Board, images: dict[str, str] | None = None) -> str:
    out = [f"## {md_escape(b.title)}", ""]
    out += [f"_{md_escape(line)}_  " for line in b.caption()]
    out[-1] = out[-1].rstrip()
    out.append("")
    out += md_table(b.columns, [r.values for r in b.rows])
    subs = [r for r in b.rows if r.provenance == "submitted"]
    if subs:
        out += ["", "Submitted rows (trajectories from their authors, scored by viobench with the same metrics): "
                + "; ".join(md_escape(r.model + (f" ({r.info})" if r.info else "")) for r in subs) + "."]
    if b.notes:
        out += ["", "Failures:", ""] + [f"- {md_escape(n)}" for n in b.notes]
    for label, path in (images or {}).items():
        out += ["", f"![{md_escape(label)}]({path})"]
    out += ["", f"<details><summary>All {len(b.records)} runs of this board</summary>", ""]
    out += md_table(RUN_COLUMNS, run_rows(b))
    out += ["", "</details>", ""]
    return "\n".join(out) + "\n"


def to_markdown(boards: list[Board], reference: list[Any], images: dict[str, dict[str, str]] | None = None,
                sources: list[str] | None = None, problems: list[str] | None = None) -> str:
    from viobench.leaderboard.reference import reference_markdown

    out = ["# viobench leaderboard", "",
           "Measured by viobench from result records"
           + (f" ({md_escape(', '.join(sources))})" if sources else "")
           + ". One board per dataset and protocol; boards are never mixed. The paper's own figures follow "
             "in a separate section: they were reported on real KITTI and are not re-run here, so they are "
             "never ranked with the measured rows.", ""]
    if not boards:
        out += ["_No records._", ""]
    for b in boards:
        out.append(board_markdown(b, (images or {}).get(b.slug)))
    if problems:
        out += ["Skipped invalid record files:", ""] + [f"- {md_escape(p)}" for p in problems] + [""]
    out.append(reference_markdown(reference))
    return "\n".join(out)
