"""The leaderboard's figures, as PNG bytes: per-corruption bars per board, and the paper's Fig. 4 per model.

    corruption_bars(board) -> Figure       ATE-trans (the board's figure, with its 95 % interval as the error bar)
                                           per condition, one bar per model; and the relative degradation
                                           versus each model's clean run
    board_figures(board) -> {name: (title, png bytes)}

Fig. 4 is `viobench.plots.fig4` itself (one figure per model of the board). Every text from records that a
figure draws (model names, conditions, sequences, the board's title) has its "$" escaped (`tex_safe`), so that
matplotlib never parses it as mathtext (a name like "$\\frac{$" would otherwise stop the build).
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from viobench.tables import CLEAN

from viobench.leaderboard.build import FAILED, OK, Board

DPI = 80
LABELS = ("model", "condition", "corruption", "sequence")   # the columns of `cells` a figure draws as text


def tex_safe(text: Any) -> str:
    """`text` as matplotlib draws it literally: every "$" escaped (no mathtext)."""
    return str(text).replace("$", r"\$")


def tex_safe_cells(cells: pd.DataFrame) -> pd.DataFrame:
    """A copy of `cells` with `tex_safe` text in the LABELS columns (each value mapped the same way, so the
    groups are the same)."""
    out = cells.copy()
    for col in LABELS:
        if col in out.columns:
            out[col] = [tex_safe(x) for x in out[col]]
    return out


def png_bytes(fig: Figure, dpi: int = DPI) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def corruption_bars(board: Board) -> Figure:
    from viobench.plots import condition_name

    corrs = list(board.corruptions)   # a corruption's bar: the mean over its severities
    conds = [CLEAN] + corrs if CLEAN in board.conditions else corrs
    models = [r.model for r in board.rows]
    fig = Figure(figsize=(11.5, 4.2), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2, width_ratios=[len(conds), max(len(corrs), 1)])
    width = 0.8 / max(len(models), 1)
    for j, row in enumerate(board.rows):
        for ax, keys, scale in ((ax1, ["clean_ate" if c == CLEAN else f"ate:{c}" for c in conds], 1.0),
                                (ax2, [f"ate:{c}" for c in corrs], None)):
            xs = np.arange(len(keys)) - 0.4 + width * (j + 0.5)
            h, err = [], []
            for k in keys:
                v = row.values.get(k)
                if v is None or v.state != OK:
                    h.append(np.nan)
                elif scale is None:  # relative degradation vs this model's clean run, in %
                    c = row.values["clean_ate"]
                    h.append(100.0 * (v.value - c.value) / c.value if c.state == OK and c.value > 0 else np.nan)
                else:
                    h.append(v.value)
                ok = scale is not None and v is not None and v.state == OK and v.lo is not None
                err.append((v.value - v.lo, v.hi - v.value) if ok else (0.0, 0.0))
            yerr = np.array(err).T if any(e != (0.0, 0.0) for e in err) else None
            ax.bar(xs, h, width, yerr=yerr, capsize=2, error_kw={"lw": 0.6}, label=tex_safe(row.model), color=f"C{j}",
                   edgecolor="black", linewidth=0.4)
            for xi, k in zip(xs, keys):
                v = row.values.get(k)
                if v is not None and v.state == FAILED:
                    ax.text(xi, 0, " failed", rotation=90, ha="center", va="bottom", fontsize=7, color="red")
    ax1.set_xticks(np.arange(len(conds)), [tex_safe(condition_name(c)) for c in conds], rotation=30, ha="right",
                   fontsize=8)
    ax1.set_ylabel("ATE-trans (m), mean over cells")
    heights = [b.get_height() for b in ax1.patches if np.isfinite(b.get_height()) and b.get_height() > 0]
    if heights and max(heights) / min(heights) > 100:  # models orders of magnitude apart: a log axis shows all
        ax1.set_yscale("log")
        ax1.set_ylabel("ATE-trans (m, log scale), mean over cells")
    ax2.set_xticks(np.arange(len(corrs)), [tex_safe(condition_name(c)) for c in corrs], rotation=30, ha="right",
                   fontsize=8)
    ax2.set_ylabel("relative degradation vs clean (%)")
    ax2.axhline(0, color="black", lw=0.6)
    for ax in (ax1, ax2):
        ax.grid(axis="y", alpha=0.3)
    fig.legend(*ax1.get_legend_handles_labels(), loc="outside lower center", ncols=min(len(models), 6), fontsize=8)
    fig.suptitle(tex_safe(f"Per-corruption ATE-trans: {board.title} (whiskers: 95 % bootstrap interval)"),
                 fontsize=10)
    return fig


def board_figures(board: Board, fig4: bool = True) -> dict[str, tuple[str, bytes]]:
    """name -> (title, PNG bytes): `bars` and `fig4_<model>` for each model."""
    from viobench.plots import fig4 as paper_fig4
    from viobench.tables import HEADLINE

    out: dict[str, tuple[str, bytes]] = {}
    out["bars"] = (f"Per-corruption ATE-trans and relative degradation ({board.title})",
                   png_bytes(corruption_bars(board)))
    if fig4:
        cells = tex_safe_cells(board.cells)
        for row in board.rows:
            title = f"{row.model}: errors per degradation and sequence (Fig. 4 style; {board.title})"
            fig = paper_fig4(cells, tex_safe(row.model), HEADLINE, title=tex_safe(title))
            out[f"fig4_{row.model}"] = (title, png_bytes(fig))
    return out


def safe_name(text: Any) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in str(text))
