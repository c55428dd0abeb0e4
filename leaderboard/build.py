"""The leaderboard model: one board per protocol (and per dataset group for the other records), from records.

    build_boards(records, reference_model="stereo-vo") -> [Board]
    build_board(records, reference_model, protocol=None) -> Board

Boards: one per named protocol (`viobench.protocols.PROTOCOLS`) that has records, smallest first; a record can
be a cell of several (`full` contains `paper`), and a protocol whose records are all cells of a smaller one
already shown (`full` while every record is at the paper's setting) gets no board of its own. Records of no
protocol go to one board per (dataset, alignment) group (`viobench.tables.dataset_label`), whose grid is what
its records hold. Rows are models, measured and submitted alike (a submitted row is marked); columns:

- rank, model, cells (n of the grid's m);
- clean ATE-trans and RPE-trans; ATE-trans under each corruption (the mean over its severities);
- the mean ATE-trans over corruptions, and the p value of the paired test against the ranked row above;
- relative degradation ``(E_c - E_clean) / E_clean``, its mean and worst over corruptions;
- mCE and relative mCE (ImageNet-C) against the reference model, on ATE-trans and on KITTI t_rel; on a
  protocol with `family_columns` (extended) also per corruption family (image, temporal, inertial, calibration);
- KITTI t_rel and r_rel (clean); ms/frame (mean over the model's runs) and the parameter count.

Every figure is the mean over (sequence, seed) units with its 95 % percentile-bootstrap interval (a cluster
bootstrap over the sequences, `leaderboard.stats`), over the seeds the row has on every sequence for every condition the figure needs
("-" where there is none); a failed cell among them makes it "failed" (the reasons are listed under the
board). Only rows with every cell of the grid are ranked, by the mean ATE-trans over corruptions; a row not
significantly different from the ranked row above (two-sided Wilcoxon signed-rank test on the per-unit
differences, level `stats.ALPHA`) shares its rank, shown "=k"; complete rows with a failed cell rank after the
others, together. Markdown: `leaderboard.markdown`.
"""

from __future__ import annotations

import math
import unicodedata
from dataclasses import dataclass, field
from typing import Any, Iterable
from urllib.parse import urlsplit

import numpy as np
import pandas as pd

from viobench.labels import model_label
from viobench.protocols import PROTOCOLS, Protocol
from viobench.tables import DAGGER, METRIC_LABELS, aggregate, records_frame

from viobench.leaderboard.records import is_submitted
from viobench.leaderboard.rowfigures import Figures, columns, family_columns
from viobench.leaderboard.stats import ALPHA, fmt_p, paired_p
from viobench.leaderboard.units import model_cells, observed_grid, protocol_coords, protocol_grid, record_coords
from viobench.leaderboard.values import FAILED, MISSING, OK, Column, Value, failed, num

METRICS = ("ate_trans_m", "ate_rot_deg", "ate_rot_origin_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct",
           "r_rel_deg_per_100m")
DEFAULT_REFERENCE = "stereo-vo"
_SHORT = {"ate_trans_m": "ATE-trans", "t_rel_pct": "t_rel"}


@dataclass
class Row:
    model: str
    provenance: str          # "measured" or "submitted"
    values: dict[str, Value]
    rank: int | None = None  # None: not ranked (cells missing)
    info: str = ""           # e.g. the submission's authors and url
    cells: int = 0           # cells of the grid the row has (failed ones included)
    tied: bool = False       # shares the rank of the row above (their difference is not significant)
    p_above: float | None = None


@dataclass
class Board:
    dataset: str
    source: str
    alignment: str
    sequences: list[str]
    conditions: list[str]
    seeds: list[Any]
    reference_model: str | None
    columns: list[Column]
    rows: list[Row]
    notes: list[str] = field(default_factory=list)
    records: pd.DataFrame = field(default_factory=pd.DataFrame)   # one row per record (the "all runs" table)
    cells: pd.DataFrame = field(default_factory=pd.DataFrame)     # tables.aggregate of the board's records
    protocol: Protocol | None = None
    corruptions: list[str] = field(default_factory=list)
    cells_per_model: int = 0
    left_out: dict[str, list[str]] = field(default_factory=dict)  # relative mCE: corruptions left out, per metric
    ref_failed: list[str] = field(default_factory=list)  # corruptions every mCE leaves out: the reference failed

    @property
    def title(self) -> str:
        base = f"{self.dataset}, {self.alignment} alignment"
        return f"Protocol {self.protocol.name}: {base}" if self.protocol else base

    @property
    def slug(self) -> str:
        text = f"{self.protocol.name}_" if self.protocol else ""
        return "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in f"{text}{self.dataset}_{self.alignment}")

    def caption(self) -> list[str]:
        from viobench.leaderboard.captions import board_caption

        return board_caption(self)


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


def _rank(rows: list[Row], key: dict[str, Value], units: dict[str, np.ndarray], complete: set[str]) -> list[Row]:
    """Rows in board order, ranks set: complete rows by the ranking figure `key` (ties by the paired test on
    their per-unit figures `units`), then complete rows with a failed cell (sharing one rank), then the rest
    unranked."""
    numeric = sorted((r for r in rows if r.model in units), key=lambda r: (key[r.model].value, r.model))
    for i, r in enumerate(numeric):
        if i == 0:
            r.rank = 1
            continue
        above = numeric[i - 1]
        r.p_above = paired_p(units[above.model], units[r.model])
        r.tied = r.p_above >= ALPHA
        r.rank = above.rank if r.tied else i + 1
    failing = sorted((r for r in rows if r.model in complete and key[r.model].state == FAILED),
                     key=lambda r: r.model)
    for r in failing:
        r.rank, r.tied = len(numeric) + 1, len(failing) > 1
    state = {OK: 0, FAILED: 1, MISSING: 2}
    rest = sorted((r for r in rows if r.rank is None),
                  key=lambda r: (-r.cells, state[key[r.model].state], key[r.model].value or 0.0, r.model))
    return numeric + failing + rest


def build_board(recs: list[Any], reference_model: str | None = DEFAULT_REFERENCE,
                protocol: Protocol | None = None) -> Board:
    """The board of `recs`: the cells of `protocol`, or (None) one group's records, all of one `dataset_label`
    and alignment, on the grid they hold."""
    recs = sorted(recs, key=lambda r: (model_label(r.model), *map(str, record_coords(r)), r.cell_hash))
    grid = protocol_grid(protocol) if protocol else observed_grid(recs)
    cells_of = model_cells(recs, grid, protocol_coords(protocol) if protocol else record_coords, METRICS)
    df = records_frame(recs)
    models = sorted(cells_of)
    by_model = {m: [r for r in recs if model_label(r.model) == m] for m in models}
    ref = reference_model if reference_model in cells_of else None
    fig = Figures(grid, cells_of.get(ref) if ref else None)
    ref = ref if fig.ref is not None else None
    notes: list[str] = []
    clean = [grid.clean] if grid.clean is not None else []
    rows: list[Row] = []
    ranking: dict[str, Value] = {}
    units: dict[str, np.ndarray] = {}
    for m in models:
        mc = cells_of[m]
        notes += [f"{m}, {n}" for n in mc.reasons]
        if mc.repeated:
            notes.append(f"{m}: {mc.repeated} cell(s) with more than one record (their values averaged)")
        v: dict[str, Value] = {"cells": Value(OK, float(mc.n_cells), f"{mc.n_cells} of {grid.cells_per_model}")}
        v["clean_ate"] = fig.condition(mc, clean) if clean else Value(MISSING)
        v["clean_rpe"] = fig.condition(mc, clean, "rpe_trans_m") if clean else Value(MISSING)
        for c, g in grid.corruptions.items():
            v[f"ate:{c}"] = fig.condition(mc, g)
        v["mean_corrupted"] = fig.mean_corrupted(mc) if fig.cols else Value(MISSING)
        v["rel_mean"], v["rel_worst"] = ((fig.degradation(mc, False), fig.degradation(mc, True)) if clean and fig.cols
                                         else (Value(MISSING), Value(MISSING)))
        for k, metric in (("mce", "ate_trans_m"), ("mce_t_rel", "t_rel_pct")):
            v[k] = fig.mce(mc, metric, relative=False)
            v[f"r{k}"] = fig.mce(mc, metric, relative=True)
        for fam in family_columns(grid):
            v[f"mce:{fam}"] = fig.mce(mc, "ate_trans_m", relative=False, family=fam)
            v[f"rmce:{fam}"] = fig.mce(mc, "ate_trans_m", relative=True, family=fam)
        v["t_rel"] = fig.condition(mc, clean, "t_rel_pct") if clean else Value(MISSING)
        v["r_rel"] = fig.condition(mc, clean, "r_rel_deg_per_100m") if clean else Value(MISSING)
        v["ms"] = _ms_per_frame(by_model[m])
        p = parameters_of(by_model[m])
        v["params"] = Value(MISSING) if p is None else Value(OK, float(p), _fmt_params(p))
        ranking[m] = v["mean_corrupted"] if fig.cols else v["clean_ate"]
        if mc.complete and ranking[m].state == OK:
            units[m] = fig.rank_units(mc)
        sub = any(is_submitted(r) for r in by_model[m])
        rows.append(Row(m, "submitted" if sub else "measured", v, info=submission_info(by_model[m]) if sub else "",
                        cells=mc.n_cells))
    rows = _rank(rows, ranking, units, {m for m, mc in cells_of.items() if mc.complete})
    for r in rows:
        r.values["rank"] = (Value(MISSING, None, "-") if r.rank is None else
                            Value(OK, float(r.rank), f"={r.rank}" if r.tied else str(r.rank)))
        r.values["p_above"] = Value(MISSING) if r.p_above is None else Value(OK, r.p_above, fmt_p(r.p_above))
        r.values["model"] = Value(OK, None, r.model + (" (submitted)" if r.provenance == "submitted" else ""))
    full = df.copy()
    full["provenance"] = ["submitted" if is_submitted(r) else "measured" for r in recs]
    full["ms_per_frame"] = [r.timing.get("ms_per_frame") for r in recs]
    if full["ill_conditioned"].any():   # tables.records_frame: scoring.ate_rot_ill_conditioned of each record
        notes.append(f"{int(full['ill_conditioned'].sum())} run(s) had an ill-conditioned positional alignment "
                     f"(metrics.alignment_conditioning): their ATE-rot, marked {DAGGER} in the runs table, is an "
                     "artefact of the alignment; see ATE-rot origin")
    names = list(grid.corruptions)
    left_out = ({_SHORT[m]: [c for c, k, d in zip(names, fig.keep[m], fig.dropped) if not k and not d]
                 for m in fig.keep} if ref else {})
    ref_failed = [c for c, d in zip(names, fig.dropped) if d] if ref else []
    return Board(df["dataset"].iloc[0] if not protocol else protocol.dataset, df["source"].iloc[0],
                 protocol.alignment if protocol else df["alignment"].iloc[0], list(grid.sequences),
                 list(grid.conditions), list(grid.seeds), ref, columns(grid, ref), rows, notes, full,
                 aggregate(df, METRICS), protocol, names, grid.cells_per_model, left_out, ref_failed)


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


def protocol_records(records: Iterable[Any]) -> tuple[dict[str, list[Any]], list[Any]]:
    """The records of each protocol that gets a board (smallest protocol first), and the records of none."""
    records = [_normalise(r) for r in records]
    members = {name: [r for r in records if protocol_coords(p)(r) is not None]
               for name, p in sorted(PROTOCOLS.items(), key=lambda kv: kv[1].cells_per_model)}
    shown: dict[str, list[Any]] = {}
    for name, recs in members.items():
        ids = {id(r) for r in recs}
        if recs and not any(ids <= {id(r) for r in other} for other in shown.values()):
            shown[name] = recs
    inside = {id(r) for recs in members.values() for r in recs}
    return shown, [r for r in records if id(r) not in inside]


def build_boards(records: Iterable[Any], reference_model: str | None = DEFAULT_REFERENCE) -> list[Board]:
    shown, rest = protocol_records(records)
    boards = [build_board(recs, reference_model, PROTOCOLS[name]) for name, recs in shown.items()]
    return boards + [build_board(recs, reference_model) for recs in group_records(rest).values()]


# ------------------------------------------------------------------ the all-runs table
RUN_COLUMNS = [Column("model", "Model", "text"), Column("provenance", "Provenance", "text"),
               Column("condition", "Condition", "text"), Column("sequence", "Sequence", "text"),
               Column("seed", "Seed"), Column("status", "Status", "text")] + \
              [Column(m, METRIC_LABELS[m]) for m in METRICS] + \
              [Column("tracked_ok", "Tracked OK %"), Column("maps", "Maps"), Column("ms_per_frame", "ms/frame")]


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
        if r.ill_conditioned and row["ate_rot_deg"].state == OK:
            row["ate_rot_deg"].text += f" {DAGGER}"
        # what a model reported of its tracking (`diagnostics`; the ORB-SLAM3 models), next to the errors
        row["tracked_ok"] = num(r.tracked_ok_fraction * 100, lambda v: f"{v:.1f}")
        row["maps"] = num(r.maps, lambda v: f"{v:g}")
        ms = r.ms_per_frame
        row["ms_per_frame"] = num(ms, lambda v: f"{v:.2f}") if ms is not None else Value(MISSING)
        out.append(row)
    return out

