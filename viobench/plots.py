"""Figures from stored records (matplotlib, Agg canvas; pyplot's global state is never touched).

    fig4(cells, model, metrics)                    the paper's Fig. 4: grouped bars of each metric per
                                                   degradation (x) and sequence (bars), std over seeds as
                                                   error bars, failed cells marked "failed", ATE-rot under
                                                   an ill-conditioned alignment hatched
    severity_curves(cells, model, metrics)         metric (mean over sequences) vs severity 1..5, one line per
                                                   corruption, the clean run dashed, points of an
                                                   ill-conditioned ATE-rot hollow; None without severities
    trajectory_overlay(gt, estimates)              top view (x-z) of ground truth and one line per condition
    error_over_distance(gt, estimates)             ATE translation error per frame vs distance travelled
    load_estimates(df, out, model, sequence)       ground truth and the aligned estimates of one model/sequence
    save_figure(fig, stem) -> [png, svg]           atomic writes (a temporary name, then a rename)
    report_plots(records, out, plot_dir, ...)      every figure of a report

`cells` is `viobench.tables.aggregate(...)` of one dataset source and alignment.
"""

from __future__ import annotations

import math
import os
import textwrap
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from viobench.labels import paper_level, slug
from viobench.scoring import ground_truth  # noqa: F401  (re-exported: the report's ground truth)
from viobench.tables import (CLEAN, CONDITIONED, HEADLINE, METRIC_LABELS, PAPER_NAMES, aggregate, order_conditions,
                             records_frame)

GT_STYLE = {"color": "black", "lw": 2.6, "label": "ground truth", "zorder": 1, "alpha": 0.8}
ILL_HATCH = "////"
ILL_LABEL = "ATE-rot under an ill-conditioned alignment (near-straight ground truth): an alignment artefact"
MAX_ASPECT = 4.0  # a top view longer than this ratio is drawn not to scale (e.g. sequence 04, a straight road)


def _figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def condition_name(condition: str) -> str:
    base, _, sev = condition.partition("@")
    name = PAPER_NAMES.get(base, base)
    return f"{name} @{sev}" if sev else name


def save_figure(fig: Figure, stem: str | Path, formats: Iterable[str] = ("png", "svg")) -> list[Path]:
    """`<stem>.png` and `<stem>.svg`, each written to a temporary name and renamed."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt in formats:
        p = stem.with_name(f"{stem.name}.{fmt}")
        tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
        try:
            fig.savefig(tmp, format=fmt)
            os.replace(tmp, p)
        finally:
            if tmp.exists():
                tmp.unlink()
        paths.append(p)
    return paths


def _ill(cell: Any, metric: str) -> bool:
    """Whether an aggregated cell's `metric` is an artefact of an ill-conditioned alignment."""
    return metric in CONDITIONED and cell is not None and not cell.failed and bool(cell.ill_conditioned)


def _grid(n: int) -> tuple[int, int]:
    return (1, n) if n <= 3 else (2, math.ceil(n / 2))


# ------------------------------------------------------------------ Fig. 4
def fig4(cells: pd.DataFrame, model: str, metrics: Iterable[str] = HEADLINE, title: str | None = None) -> Figure:
    """Grouped bars: x = the conditions of `model` (clean first), one bar per sequence, one panel per metric."""
    metrics = list(metrics)
    c = cells[cells["model"] == model]
    conds = order_conditions(c["condition"])
    if any("@" not in cd for cd in conds):  # the paper's settings; the levels go to severity_curves
        conds = [cd for cd in conds if "@" not in cd]
    seqs = sorted(set(c["sequence"]))
    nr, nc = _grid(len(metrics))
    fig = _figure(4.6 * nc + 0.4, 3.6 * nr + 0.6)
    axes = np.atleast_1d(fig.subplots(nr, nc)).ravel()
    width = 0.8 / max(len(seqs), 1)
    x = np.arange(len(conds))
    idx = {(r.condition, r.sequence): r for r in c.itertuples(index=False)}
    hatched = False
    for ax, m in zip(axes, metrics):
        top = 0.0
        for j, s in enumerate(seqs):
            xs = x - 0.4 + width * (j + 0.5)
            vals = [idx.get((cd, s)) for cd in conds]
            h = [getattr(v, m) if v is not None and not v.failed else np.nan for v in vals]
            e = [getattr(v, f"{m}_std") if v is not None and not v.failed else np.nan for v in vals]
            e = np.nan_to_num(np.asarray(e, float))
            bars = ax.bar(xs, h, width, yerr=e if e.any() else None, capsize=2, label=f"seq {s}", color=f"C{j}",
                          edgecolor="black", linewidth=0.4)
            for bar, v in zip(bars.patches, vals):
                if _ill(v, m):
                    bar.set_hatch(ILL_HATCH)
                    hatched = True
            top = max(top, np.nanmax(np.asarray(h, float) + e, initial=0.0))
            for xi, v in zip(xs, vals):
                if v is not None and v.failed:
                    ax.text(xi, 0, " failed", rotation=90, ha="center", va="bottom", fontsize=8, color="red",
                            fontweight="bold")
        ax.set_xticks(x, [condition_name(cd) for cd in conds], rotation=35, ha="right", fontsize=8)
        ax.set_ylabel(METRIC_LABELS.get(m, m))
        ax.set_ylim(0, top * 1.12 if top > 0 else 1)
        ax.grid(axis="y", alpha=0.3)
    for ax in axes[len(metrics):]:
        ax.set_visible(False)
    handles, labels = axes[0].get_legend_handles_labels()
    if hatched:
        from matplotlib.patches import Patch

        handles.append(Patch(facecolor="white", edgecolor="black", hatch=ILL_HATCH))
        labels.append("hatched: " + ILL_LABEL)
    fig.legend(handles, labels, loc="outside lower center", ncols=len(seqs) + hatched, fontsize=8)
    fig.suptitle(title or f"{model}: errors per degradation and sequence", fontsize=11)
    return fig


# ------------------------------------------------------------------ severity
def _levels(cells: pd.DataFrame, model: str) -> tuple[pd.DataFrame, list[str], pd.DataFrame] | None:
    """A model's runs at numbered levels (the paper's setting counted as its level), on the sequences that every
    (corruption, level) ran, and its clean runs there (empty unless every one of them is ok); None: no levels."""
    c = cells[cells["model"] == model]
    lv = c[c["severity"].astype(str).str.isdigit()].copy()
    if lv.empty:
        return None
    lv["level"] = lv["severity"].astype(int)
    # the paper's setting is a level of the ladder (3 for the built-ins); the runner stores it once, unlevelled
    paper = c[(c["severity"] == "paper") & c["corruption"].isin(set(lv["corruption"]))].copy()
    paper["level"] = [paper_level(x) for x in paper["corruption"]]
    paper = paper[paper["level"].notna()]
    have = set(zip(lv["corruption"], lv["level"]))
    paper = paper[np.array([(x, lv_) not in have for x, lv_ in zip(paper["corruption"], paper["level"])], dtype=bool)]
    lv = pd.concat([lv, paper.astype({"level": int})], ignore_index=True)
    seq_sets = [set(gs["sequence"]) for _, gs in lv.groupby(["corruption", "level"])]
    common = sorted(set.intersection(*seq_sets))
    lv = lv[lv["sequence"].isin(common)]
    clean = c[(c["condition"] == CLEAN) & ~c["failed"] & c["sequence"].isin(common)]
    if len(set(clean["sequence"])) != len(common):
        clean = clean.iloc[0:0]
    return lv, common, clean


def robustness_profile(cells: pd.DataFrame, model: str, metric: str = "ate_trans_m",
                       title: str | None = None) -> Figure | None:
    """Heatmap corruption x severity 1-5 of the relative degradation (E - E_clean) / E_clean in %, means over
    the sequences where every level ran; the clean value in the title. None without levels or clean runs."""
    levels = _levels(cells, model)
    if levels is None or levels[2].empty or not np.isfinite(levels[2][metric]).any():
        return None
    lv, common, clean = levels
    e0 = float(clean[metric].mean())
    corrs = order_conditions(lv["corruption"])
    grid = np.full((len(corrs), 5), np.nan)
    failed = np.zeros_like(grid, dtype=bool)
    for i, corr in enumerate(corrs):
        for level, gl in lv[lv["corruption"] == corr].groupby("level"):
            if 1 <= int(level) <= 5:
                failed[i, int(level) - 1] = bool(gl["failed"].any())
                if not failed[i, int(level) - 1] and e0 > 0:
                    grid[i, int(level) - 1] = (float(gl[metric].mean()) - e0) / e0 * 100.0
    fig = _figure(6.4, 0.55 * len(corrs) + 1.8)
    ax = fig.subplots()
    from matplotlib.colors import SymLogNorm

    # a symmetric log scale: 10 % and 1000 % both readable; beyond +-1000 % the colour saturates
    im = ax.imshow(np.clip(grid, -1000.0, 1000.0), cmap="RdBu_r", aspect="auto",
                   norm=SymLogNorm(linthresh=10.0, vmin=-1000.0, vmax=1000.0))
    for i in range(len(corrs)):
        for j in range(5):
            text = "failed" if failed[i, j] else ("" if np.isnan(grid[i, j]) else
                                                  ("> 1000" if grid[i, j] > 1000 else f"{grid[i, j]:.0f}"))
            dark = np.isfinite(grid[i, j]) and abs(grid[i, j]) > 150
            ax.text(j, i, text, ha="center", va="center", fontsize=8, color="white" if dark else "black")
    ax.set_xticks(range(5), [str(k) for k in range(1, 6)])
    ax.set_yticks(range(len(corrs)), [condition_name(c) for c in corrs])
    ax.set_xlabel("severity level")
    fig.colorbar(im, ax=ax, label=f"{METRIC_LABELS.get(metric, metric)}: change vs clean (%)")
    fig.suptitle((title or f"{model}: robustness profile") + f"\nclean {METRIC_LABELS.get(metric, metric)} "
                 f"{e0:.4g}, mean over sequences {', '.join(common)}", fontsize=10)
    return fig


def severity_curves(cells: pd.DataFrame, model: str, metrics: Iterable[str] = HEADLINE,
                    title: str | None = None) -> Figure | None:
    """Metric (mean over the sequences where every level ran) vs severity, per corruption; None if no levels.
    A run at the paper's setting (severity None / "paper") counts as the corruption's paper level."""
    metrics = list(metrics)
    levels = _levels(cells, model)
    if levels is None:
        return None
    lv, common, clean = levels
    nr, nc = _grid(len(metrics))
    fig = _figure(4.6 * nc + 0.4, 3.4 * nr + 0.6)
    axes = np.atleast_1d(fig.subplots(nr, nc)).ravel()
    hollow = False
    for ax, m in zip(axes, metrics):
        for j, corr in enumerate(order_conditions(lv["corruption"])):
            g = lv[lv["corruption"] == corr]
            pts = []
            for level, gl in sorted(g.groupby("level")):
                if gl["failed"].any():
                    ax.plot([level], [np.nan])
                    ax.annotate("failed", (level, 0), xycoords=("data", "axes fraction"), color=f"C{j}",
                                fontsize=7, rotation=90, va="bottom", ha="center")
                    continue
                pts.append((level, float(gl[m].mean()), any(_ill(r, m) for r in gl.itertuples(index=False))))
            if pts:
                xs, ys, ill = zip(*pts)
                ax.plot(xs, ys, "o-", color=f"C{j}", label=condition_name(corr))
                if any(ill):
                    hollow = True
                    ax.plot([x for x, i in zip(xs, ill) if i], [y for y, i in zip(ys, ill) if i], "o",
                            color=f"C{j}", mfc="white", zorder=3)
        if not clean.empty and np.isfinite(clean[m]).any():
            ax.axhline(float(clean[m].mean()), color="gray", ls="--", lw=1, label="clean")
        ax.set_xticks(range(1, 6))
        ax.set_xlabel("severity level")
        ax.set_ylabel(METRIC_LABELS.get(m, m))
        ax.grid(alpha=0.3)
    for ax in axes[len(metrics):]:
        ax.set_visible(False)
    handles, labels = axes[0].get_legend_handles_labels()
    if hollow:
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], ls="none", marker="o", mfc="white", color="gray"))
        labels.append(textwrap.fill("hollow: " + ILL_LABEL, 30))
    fig.legend(handles, labels, loc="outside right upper", fontsize=8)
    fig.suptitle((title or f"{model}: error vs severity") + f"\nmean over sequences {', '.join(common)}",
                 fontsize=11)
    return fig


# ------------------------------------------------------------------ trajectories
def trajectory_overlay(gt: np.ndarray, estimates: dict[str, np.ndarray], title: str = "",
                       notes: Iterable[str] = ()) -> Figure:
    """Top view (x right, z forward; KITTI camera 0) of ground truth and each (aligned) estimate."""
    fig = _figure(7.0, 6.4)
    ax = fig.subplots()
    ax.plot(gt[:, 0, 3], gt[:, 2, 3], **GT_STYLE)
    for j, (name, P) in enumerate(estimates.items()):
        ax.plot(P[:, 0, 3], P[:, 2, 3], color=f"C{j}", lw=1.2, label=condition_name(name))
    ax.plot(gt[0, 0, 3], gt[0, 2, 3], "k^", ms=8, label="start")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    xs = np.concatenate([gt[:, 0, 3], *[P[:, 0, 3] for P in estimates.values()]])
    zs = np.concatenate([gt[:, 2, 3], *[P[:, 2, 3] for P in estimates.values()]])
    spans = sorted([float(np.ptp(xs)), float(np.ptp(zs))])
    if spans[0] > 0 and spans[1] / spans[0] <= MAX_ASPECT:
        ax.set_aspect("equal", adjustable="datalim")
    else:
        ax.set_xlabel("x (m), not to scale")
    ax.grid(alpha=0.3)
    _legend(ax, notes)
    ax.set_title(textwrap.fill(title, 70), fontsize=10)
    return fig


def _legend(ax, notes: Iterable[str]) -> None:
    """The legend, with a red cross entry for each condition that has no line (failed, no file)."""
    for n in notes:
        ax.plot([], [], ls="none", marker="x", color="red", label=n if len(n) < 90 else n[:87] + "...")
    ax.legend(fontsize=7.5, loc="best")


def error_over_distance(gt: np.ndarray, estimates: dict[str, np.ndarray], title: str = "",
                        notes: Iterable[str] = ()) -> Figure:
    """ATE translation error of each frame (after alignment) vs the ground-truth distance travelled."""
    from viobench.kitti_metrics import trajectory_distances
    from viobench.metrics import ate_errors

    d = trajectory_distances(gt)
    fig = _figure(7.4, 4.2)
    ax = fig.subplots()
    for j, (name, P) in enumerate(estimates.items()):
        ax.plot(d, ate_errors(gt, P, "translation"), color=f"C{j}", lw=1.2, label=condition_name(name))
    ax.set_xlabel("distance travelled (m)")
    ax.set_ylabel("ATE translation error (m)")
    ax.set_xlim(0, d[-1] if d[-1] > 0 else 1)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    _legend(ax, notes)
    ax.set_title(textwrap.fill(title, 70), fontsize=10)
    return fig


def load_estimates(df: pd.DataFrame, out: str | Path, model: str, sequence: str,
                   conditions: Iterable[str] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray], list[str]]:
    """(ground truth, {condition: estimate aligned as its record says}, notes) for one model and sequence of
    one dataset source and alignment (`df`: `records_frame` rows). The lowest ok seed of each condition is
    used; failed or unreadable conditions become notes. `conditions` defaults to those at the paper's severity
    (the levels `blur@1` .. when nothing else is stored). ValueError when no ground truth can be read."""
    from viobench.alignment import align
    from viobench.trajectory_io import read_kitti, read_tum

    out = Path(out)
    g = df[(df["model"] == model) & (df["sequence"] == sequence)]
    if conditions is None:
        conds = order_conditions(g["condition"])
        if any("@" not in c for c in conds):  # the paper's settings, not every severity level
            conds = [c for c in conds if "@" not in c]
    else:
        conds = list(conditions)
    gt_all: dict[str | None, np.ndarray] = {}
    gt = None
    est: dict[str, np.ndarray] = {}
    notes: list[str] = []
    for cond in conds:
        rows = g[g["condition"] == cond].sort_values("seed")
        ok = rows[(rows["status"] == "ok") & (rows["kitti_file"].notna() | rows["tum_file"].notna())]
        if ok.empty:
            bad = rows[rows["status"] != "ok"]
            notes.append(f"{cond}: " + (f"failed ({bad['reason'].iloc[0]})" if len(bad) else "no trajectory file"))
            continue
        r = ok.iloc[0]
        try:
            P = read_kitti(out / r["kitti_file"]) if isinstance(r["kitti_file"], str) else \
                read_tum(out / r["tum_file"])[1]
        except (OSError, ValueError) as e:
            notes.append(f"{cond}: unreadable trajectory ({e})")
            continue
        root = r["root"] if isinstance(r["root"], str) else None
        if root not in gt_all:
            gt_all[root] = ground_truth(root, str(r["source"]), sequence)
        start = int(r["frame_start"]) if pd.notna(r["frame_start"]) else 0
        G = gt_all[root][start:start + len(P)]
        if len(G) != len(P) or (gt is not None and len(G) != len(gt)):
            notes.append(f"{cond}: {len(P)} poses from frame {start} do not match the ground truth")
            continue
        gt = G
        est[cond] = align(G, P, str(r["alignment"]))[0]
    if gt is None:
        raise ValueError(f"{model}, sequence {sequence}: no readable trajectory ({'; '.join(notes)})")
    return gt, est, notes


# ------------------------------------------------------------------ a report's figures
def report_plots(records: list[Any], out: str | Path, plot_dir: str | Path, metrics: Iterable[str] = HEADLINE,
                 model: str | None = None, messages: list[str] | None = None) -> list[Path]:
    """Every figure of a report, per dataset source and alignment and per model (`model`: only that one)."""
    messages = messages if messages is not None else []
    metrics = list(metrics)
    plot_dir = Path(plot_dir)
    df = records_frame(records)
    written: list[Path] = []
    for (ds, al), g in df.groupby(["dataset", "alignment"], sort=True):
        cells = aggregate(g, metrics)
        where = f"measured on {ds}, {al} alignment"
        for m in sorted(set(g["model"])) if model is None else [model]:
            gm = g[g["model"] == m]
            if gm.empty:
                continue
            if len(set(gm["condition"])) > 1:
                fig = fig4(cells, m, metrics, f"{m}: errors per degradation and sequence ({where})")
                written += save_figure(fig, plot_dir / slug("fig4", m, ds, al))
            fig = severity_curves(cells, m, metrics, f"{m}: error vs severity ({where})")
            if fig is not None:
                written += save_figure(fig, plot_dir / slug("severity", m, ds, al))
            fig = robustness_profile(cells, m, metrics[0] if metrics else "ate_trans_m",
                                     f"{m}: robustness profile ({where})")
            if fig is not None:
                written += save_figure(fig, plot_dir / slug("profile", m, ds, al))
            for s in sorted(set(gm["sequence"])):
                try:
                    gt, est, notes = load_estimates(g, out, m, s)
                except ValueError as e:
                    messages.append(f"no trajectory plots for {m}, sequence {s} ({ds}): {e}")
                    continue
                t = f"{m}, sequence {s}, lowest seed of each condition ({where})"
                written += save_figure(trajectory_overlay(gt, est, "Trajectories: " + t, notes),
                                       plot_dir / slug("trajectories", m, s, ds, al))
                written += save_figure(error_over_distance(gt, est, "ATE over distance: " + t, notes),
                                       plot_dir / slug("error_distance", m, s, ds, al))
    return written
