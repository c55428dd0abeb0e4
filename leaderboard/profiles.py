"""Robustness profiles on the leaderboard: one PNG per model and board, `viobench.plots.robustness_profile`.

    profile_cells(board, model) -> DataFrame       the model's cells of the board, the paper's setting as its level
    profile_figure(board, model) -> (title, Figure) | None
    board_profiles(board) -> {model: (title, png bytes)}
    profile_file(model, board, used) -> str         the file's name under `<out>/profiles/`

The profile is the heatmap `viobench report --model M` draws: corruption x severity 1-5, each cell the relative
degradation (E - E_clean) / E_clean of ATE-trans in %, the mean over the sequences where every level ran (the
mean over seeds within each), the clean value in the title, "failed" where a run of the cell failed. Its cells
are `board.cells` (`viobench.tables.aggregate` of the board's records), so it shows the same runs as the board.

The paper's setting of a corruption (stored with severity None, "paper") is its level on the ladder (3 for the
six built-ins, `viobench.labels.paper_level`), here as in `robustness_profile`: so under `full` a model with
every level has a full row per corruption, and a model with only its `paper` cells (and every model of the
`paper` board) gets a single-severity profile, one column (level 3) filled, which still shows at a glance under
which corruption it degrades and how much; its title says "the paper's setting (level 3) only". A model with
no clean run that is ok on every sequence gets no profile (`robustness_profile` returns None).
"""

from __future__ import annotations

import hashlib
import string
import textwrap

import pandas as pd
from matplotlib.figure import Figure

from viobench.labels import paper_level
from viobench.protocols import PAPER_LEVEL

from viobench.leaderboard.build import Board
from viobench.leaderboard.figures import png_bytes, tex_safe, tex_safe_cells

FOLDER = "profiles"
_FILE_CHARS = set(string.ascii_letters + string.digits + "-_.")
_MAX_STEM = 64


def _paper_level(board: Board, corruption: str) -> int | None:
    """The level of a corruption's paper setting: a named protocol's (3, for every condition, `all` included),
    else the registered corruption's (`viobench.labels.paper_level`; None for `all` and unknown ones)."""
    return PAPER_LEVEL if board.protocol is not None else paper_level(corruption)


def profile_cells(board: Board, model: str) -> pd.DataFrame:
    """The model's aggregated cells of `board`, with a copy of each run at the paper's setting relabelled as its
    level (`blur` -> `blur@3`, severity "3") unless the model has that level stored explicitly. The runs at the
    paper's setting themselves stay (`robustness_profile` leaves out a paper run whose level is stored, which is
    now every one of them; it needs at least one, see `drawable`)."""
    c = board.cells[board.cells["model"] == model].copy()
    if c.empty:
        return c.reset_index(drop=True)
    c["severity"] = c["severity"].astype(str)
    have = {(corr, s) for corr, s in zip(c["corruption"], c["severity"]) if s.isdigit()}
    copies = []
    for i, (corr, s) in enumerate(zip(c["corruption"], c["severity"])):
        level = _paper_level(board, corr) if s == "paper" else None
        if level is not None and (corr, str(level)) not in have:
            row = c.iloc[i].copy()
            row["severity"], row["condition"] = str(level), f"{corr}@{level}"
            copies.append(row)
    if copies:
        c = pd.concat([c, pd.DataFrame(copies)], ignore_index=True)
    return tex_safe_cells(c).reset_index(drop=True)   # drawn as text: no "$" read as mathtext


def drawable(cells: pd.DataFrame) -> bool:
    """Whether `robustness_profile` can take `cells` (`profile_cells` of one model). It needs a run at some
    level; and its `viobench.plots._levels` fails (KeyError) where no run at the paper's setting of a corruption
    with a registered paper level is left to compare with the levels, e.g. a model whose only corruption is
    `all` (no registered paper level). Such a model gets no profile until viobench/plots.py handles that case."""
    sev = cells["severity"].astype(str)
    paper = [s == "paper" and paper_level(x) is not None for x, s in zip(cells["corruption"], sev)]
    return bool(sev.str.isdigit().any()) and any(paper)


def profile_figure(board: Board, model: str) -> tuple[str, Figure] | None:
    """(title, figure) of the model's robustness profile on `board`; None where there is none to draw."""
    from viobench.plots import robustness_profile

    cells = profile_cells(board, model)
    if cells.empty or not drawable(cells):
        return None
    levels = sorted({int(s) for s in cells["severity"].astype(str) if s.isdigit()})
    single = len(levels) == 1 and levels[0] in {_paper_level(board, x) for x in board.corruptions}
    what = f"the paper's setting (level {levels[0]}) only" if single else "corruption x severity"
    title = f"{model}: robustness profile, {what} ({board.title})"
    fig = robustness_profile(cells, tex_safe(model), "ate_trans_m",
                             textwrap.fill(tex_safe(title), 80, break_on_hyphens=False))
    return None if fig is None else (title, fig)


def board_profiles(board: Board) -> dict[str, tuple[str, bytes]]:
    """model -> (title, PNG bytes) for every row of `board` that has a profile, in the board's row order."""
    out: dict[str, tuple[str, bytes]] = {}
    for row in board.rows:
        got = profile_figure(board, row.model)
        if got is not None:
            out[row.model] = (got[0], png_bytes(got[1]))
    return out


def _digest(*parts: str) -> str:
    return hashlib.sha256("\0".join(parts).encode("utf-8")).hexdigest()[:10]


def profile_file(model: str, board: Board, used: set[str] | None = None) -> str:
    """`<model>_<protocol>.png` (boards of no protocol: `<model>_<board slug>.png`), ASCII letters, digits,
    "-", "_" and "." only. A model name that is not already such a name (or is longer than 64 characters, or
    starts with ".") is cut, its other characters made "-", and a digest of the name appended, so that two
    names never share a file; a name already in `used` (compared case-insensitively, for case-insensitive file
    systems) gets a digest of the model and board too. Adds the name to `used`."""
    stem = "".join(ch if ch in _FILE_CHARS else "-" for ch in model)
    if stem != model or len(stem) > _MAX_STEM or stem.startswith("."):
        stem = stem[:_MAX_STEM - 11].lstrip(".") + "-" + _digest(model)
    key = board.protocol.name if board.protocol is not None else board.slug
    name = f"{stem}_{key}.png"
    if used is not None:
        if name.casefold() in used:
            name = f"{stem}_{key}-{_digest(model, board.slug)}.png"
        used.add(name.casefold())
    return name
