"""The leaderboard as one self-contained static HTML file (inline CSS and vanilla JS, PNGs as data: URLs).

    to_html(boards, reference, figures, ..., profiles=None) -> str

It opens from disk, needs no server and loads nothing. The one thing it links to is each model's robustness
profile, `profiles/<model>_<protocol>.png` next to it (`leaderboard.site` writes them): a small "profile"
link under the model's name in its row of each board (a line of its own, so the compact view keeps its
width). Every board table is sortable: a header is a button;
clicking sorts by that column (numbers numerically, "failed" after every number, "-" last in both
directions) and sets `aria-sort` on the header. Every numeric cell carries its full-precision value in
`data-sort` (what the tests read back), and a figure's 95 % interval follows it in a `span.ci` (its bounds in
`data-lo`, `data-hi`). A board shows its main columns by default (`COMPACT`: rank, model, cells, the clean and
the mean corrupted ATE, the test against the row above, mCE and relative mCE, t_rel, ms/frame), so that it
fits a 1366 px window; a button above it shows all its columns (the first two stay sticky when it scrolls).
The paper's reported figures are a separate section, not sortable and not ranked.
"""

from __future__ import annotations

import base64
from html import escape

from viobench.leaderboard.build import RUN_COLUMNS, Board, Column, Value, run_rows
from viobench.leaderboard.reference import METRIC_NAMES, REFERENCE_LABEL, RefTable, cell_text

CSS = """
:root { --fg: #1d2327; --muted: #59636e; --line: #d0d7de; --head: #f3f5f7; --sub: #fff8e1; --fail: #b3261e; }
* { box-sizing: border-box; }
body { font: 13px/1.4 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: var(--fg); margin: 0; }
main { max-width: 1500px; margin: 0 auto; padding: 1rem 1.5rem 3rem; }
h1 { font-size: 1.6rem; margin: 0.4rem 0; } h2 { font-size: 1.25rem; margin-top: 2.2rem; }
h3 { font-size: 1.05rem; margin-top: 1.6rem; }
p.caption { color: var(--muted); margin: 0.2rem 0; font-size: 0.92rem; }
.scroll { overflow-x: auto; margin: 0.6rem 0; }
table { border-collapse: collapse; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid var(--line); padding: 0.25rem 0.5rem; }
td.num { text-align: right; white-space: nowrap; } td.text { text-align: left; }
thead th { background: var(--head); vertical-align: bottom; font-weight: 600; }
thead th button { all: unset; cursor: pointer; display: block; width: 100%; }
thead th button:focus-visible { outline: 2px solid #0969da; }
thead th button::after { content: " \\2195"; color: var(--muted); font-size: 0.8em; }
thead th[aria-sort="ascending"] button::after { content: " \\25B2"; color: var(--fg); }
thead th[aria-sort="descending"] button::after { content: " \\25BC"; color: var(--fg); }
tr.submitted td, tr.submitted th { background: var(--sub); }
table.leaderboard tbody th { position: sticky; left: 0; background: #fff; z-index: 1; text-align: left;
                             white-space: nowrap; }
table.leaderboard thead th:nth-child(2) { position: sticky; left: 0; z-index: 2; }
thead th { max-width: 9em; }
td.failed { color: var(--fail); font-weight: 600; }
table.compact .x { display: none; }
button.columns { font: inherit; margin: 0.4rem 0 0; padding: 0.15rem 0.6rem; cursor: pointer; }
span.ci { display: block; color: var(--muted); font-size: 0.85em; }
tr.unranked th, tr.unranked td { color: var(--muted); }
a.profile { display: block; font-size: 0.8em; font-weight: normal; color: #0969da; }
.badge { display: inline-block; font-size: 0.75em; padding: 0 0.35em; border-radius: 0.3em; margin-left: 0.3em;
         background: #ffe08a; color: #4d3800; }
figure { margin: 1rem 0; } figure img { max-width: 100%; height: auto; border: 1px solid var(--line); }
figcaption { color: var(--muted); font-size: 0.9rem; }
section.reference { border-top: 3px double var(--line); margin-top: 3rem; }
section.reference table td, section.reference table th { background: #f6f8fa; }
.notice { border-left: 4px solid #d4a72c; background: #fff8c5; padding: 0.5rem 0.8rem; }
details { margin: 0.8rem 0; } summary { cursor: pointer; }
"""

JS = r"""
(function () {
  "use strict";
  function sortValue(td, numeric) {
    var v = td.getAttribute("data-sort");
    if (v === null || v === "") { return null; }
    return numeric ? parseFloat(v) : v.toLowerCase();
  }
  function sortTable(table, index, th) {
    var numeric = th.getAttribute("data-type") === "num";
    var ascending = th.getAttribute("aria-sort") !== "ascending";
    var heads = table.tHead.rows[0].cells;
    for (var h = 0; h < heads.length; h++) {
      if (heads[h].hasAttribute("aria-sort")) { heads[h].setAttribute("aria-sort", "none"); }
    }
    th.setAttribute("aria-sort", ascending ? "ascending" : "descending");
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    var keyed = rows.map(function (row, i) { return [sortValue(row.cells[index], numeric), i, row]; });
    keyed.sort(function (a, b) {
      if (a[0] === null || b[0] === null) {  // missing values last, whatever the direction
        if (a[0] === null && b[0] === null) { return a[1] - b[1]; }
        return a[0] === null ? 1 : -1;
      }
      var c;
      if (numeric) { c = a[0] === b[0] ? 0 : (a[0] < b[0] ? -1 : 1); }
      else { c = a[0].localeCompare(b[0]); }
      if (c === 0) { return a[1] - b[1]; }
      return ascending ? c : -c;
    });
    keyed.forEach(function (k) { body.appendChild(k[2]); });
  }
  var toggles = document.querySelectorAll("button.columns");
  Array.prototype.forEach.call(toggles, function (button) {
    button.addEventListener("click", function () {
      var table = document.getElementById(button.getAttribute("aria-controls"));
      var full = table.classList.toggle("compact") === false;
      button.setAttribute("aria-pressed", full ? "true" : "false");
      button.textContent = full ? button.getAttribute("data-less") : button.getAttribute("data-more");
    });
  });
  var tables = document.querySelectorAll("table.sortable");
  Array.prototype.forEach.call(tables, function (table) {
    var heads = table.tHead.rows[0].cells;
    Array.prototype.forEach.call(heads, function (th, index) {
      var button = th.querySelector("button");
      if (button) { button.addEventListener("click", function () { sortTable(table, index, th); }); }
    });
  });
}());
"""


# the columns a board shows by default, so that it fits a 1366 px window; the others behind a toggle
COMPACT = ("rank", "model", "cells", "clean_ate", "mean_corrupted", "p_above", "mce", "rmce", "t_rel", "ms")


def _extra(c: Column, compact: tuple[str, ...] | None) -> bool:
    return compact is not None and c.key not in compact


def _cell(c: Column, v: Value | None, compact: tuple[str, ...] | None = None) -> str:
    v = v or Value("missing")
    cls = (["num" if c.kind == "num" else "text"] + (["failed"] if v.state == "failed" else [])
           + (["x"] if _extra(c, compact) else []))
    sort = v.sort if c.kind == "num" else v.text
    ci = ""
    if v.interval:
        bounds = "".join(f' data-{k}="{x!r}"' for k, x in (("lo", v.lo), ("hi", v.hi)) if x is not None)
        ci = f' <span class="ci"{bounds}>{escape(v.interval)}</span>'
    return (f'<td class="{" ".join(cls)}" data-key="{escape(c.key)}" data-sort="{escape(sort)}">'
            f"{escape(v.text)}{ci}</td>")


def _head(columns: list[Column], sortable: bool = True, compact: tuple[str, ...] | None = None) -> str:
    out = []
    for c in columns:
        title = f' title="{escape(c.help)}"' if c.help else ""
        x = ' class="x"' if _extra(c, compact) else ""
        if sortable:
            out.append(f'<th scope="col"{x} data-key="{escape(c.key)}" data-type="{c.kind}" aria-sort="none"{title}>'
                       f'<button type="button">{escape(c.label)}</button></th>')
        else:
            out.append(f'<th scope="col"{title}>{escape(c.label)}</th>')
    return "<thead><tr>" + "".join(out) + "</tr></thead>"


def _img(title: str, png: bytes) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (f'<figure><img alt="{escape(title)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{escape(title)}</figcaption></figure>")


def _profile_link(model: str, link: tuple[str, str] | None) -> str:
    if not link:
        return ""
    rel, title = link
    return (f'<a class="profile" href="{escape(rel)}" title="{escape(title)} (PNG)" '
            f'aria-label="robustness profile of {escape(model)} (PNG)">profile</a>')


def board_html(b: Board, figures: dict[str, tuple[str, bytes]] | None = None,
               profiles: dict[str, tuple[str, str]] | None = None) -> str:
    """One board's section; `profiles`: model -> (relative path of its profile PNG, title), linked in its row."""
    out = [f'<section class="board" id="board-{escape(b.slug)}" data-dataset="{escape(b.dataset)}" '
           f'data-alignment="{escape(b.alignment)}" data-protocol="{escape(b.protocol.name if b.protocol else "")}">',
           f"<h2>{escape(b.title)}</h2>"]
    out += [f'<p class="caption">{escape(line)}</p>' for line in b.caption()]
    compact = COMPACT if any(c.key not in COMPACT for c in b.columns) else None
    if compact is not None:
        n = len(b.columns)
        out.append(f'<button type="button" class="columns" aria-controls="table-{escape(b.slug)}" aria-pressed="false" '
                   f'data-more="Show all {n} columns" data-less="Show the main columns only">Show all {n} columns'
                   "</button>")
    out.append(f'<div class="scroll"><table id="table-{escape(b.slug)}" class="sortable leaderboard'
               f'{" compact" if compact else ""}" data-board="{escape(b.slug)}">')
    out.append(_head(b.columns, compact=compact))
    out.append("<tbody>")
    for r in b.rows:
        cells = []
        for c in b.columns:
            if c.key == "model":
                badge = '<span class="badge">submitted</span>' if r.provenance == "submitted" else ""
                info = f' title="{escape(r.info)}"' if r.info else ""
                link = _profile_link(r.model, (profiles or {}).get(r.model))
                cells.append(f'<th scope="row" class="text" data-key="model" data-sort="{escape(r.model)}"{info}>'
                             f"{escape(r.model)}{badge}{link}</th>")
            else:
                cells.append(_cell(c, r.values.get(c.key), compact))
        cls = r.provenance + ("" if r.rank is not None else " unranked")
        out.append(f'<tr class="{cls}" data-model="{escape(r.model)}" data-provenance="{r.provenance}" '
                   f'data-cells="{r.cells}">' + "".join(cells) + "</tr>")
    out.append("</tbody></table></div>")
    subs = [r for r in b.rows if r.provenance == "submitted"]
    if subs:
        out.append('<p class="caption">Highlighted rows are submitted: trajectories from their authors, scored by '
                   "viobench with the same metrics (" + escape("; ".join(
                       r.model + (f" - {r.info}" if r.info else "") for r in subs)) + ").</p>")
    if profiles:
        out.append('<p class="caption">profile: the model\'s robustness profile on this board, a heatmap of the '
                   "relative degradation of ATE-trans, (E - E_clean) / E_clean in %, per corruption and severity "
                   "(the mean over sequences of the mean over seeds; the paper's setting is level 3), as a PNG "
                   "beside this page (profiles/).</p>")
    if b.notes:
        out.append("<h3>Notes (failed runs and other remarks)</h3><ul>"
                   + "".join(f"<li>{escape(n)}</li>" for n in b.notes) + "</ul>")
    for title, png in (figures or {}).values():
        out.append(_img(title, png))
    runs = run_rows(b)
    out.append(f"<details><summary>All {len(runs)} runs of this board (the stored numbers)</summary>"
               f'<div class="scroll"><table class="sortable runs" data-board="{escape(b.slug)}">')
    out.append(_head(RUN_COLUMNS))
    out.append("<tbody>")
    for row in runs:
        out.append("<tr>" + "".join(_cell(c, row.get(c.key)) for c in RUN_COLUMNS) + "</tr>")
    out.append("</tbody></table></div></details></section>")
    return "\n".join(out)


def reference_html(tables: list[RefTable]) -> str:
    out = ['<section class="reference" id="reference" aria-labelledby="reference-title">',
           f'<h2 id="reference-title">The paper\'s reported figures ({escape(REFERENCE_LABEL)})</h2>',
           '<p class="notice">Transcribed from Tables 1-3 of the paper (Alaba and Motai, "Uncertainty-Aware Adaptive '
           "Sensor Fusion for Autonomous Navigation\"), in the paper's units, which it does not state (ATE-trans "
           "presumably in m). Not measured by viobench, not comparable with the boards above, not ranked.</p>"]
    for t in tables:
        out.append(f'<h3>{escape(t.title)}</h3>')
        out += [f'<p class="caption">{escape(c)}</p>' for c in t.comments]
        if t.marked:
            out.append('<p class="caption">*: the paper\'s ATE covers translation and rotation together.</p>')
        cols = [Column("label", t.row_header, "text")] + [
            Column(f"{s}:{m}", f"{s} {METRIC_NAMES[m]}") for s in t.sequences for m in t.metrics]
        out.append(f'<div class="scroll"><table class="reference" data-table="{escape(t.name)}">')
        out.append(_head(cols, sortable=False))
        out.append("<tbody>")
        for lab, _ in t.rows:
            cells = [f'<th scope="row" class="text">{escape(lab)}</th>']
            cells += [f'<td class="num">{escape(cell_text(t, lab, s, m))}</td>' for s in t.sequences for m in t.metrics]
            out.append("<tr>" + "".join(cells) + "</tr>")
        out.append("</tbody></table></div>")
    out.append("</section>")
    return "\n".join(out)


def to_html(boards: list[Board], reference: list[RefTable], figures: dict[str, dict[str, tuple[str, bytes]]] | None = None,
            sources: list[str] | None = None, problems: list[str] | None = None, generated: str = "",
            profiles: dict[str, dict[str, tuple[str, str]]] | None = None) -> str:
    figures, profiles = figures or {}, profiles or {}
    nav = "".join(f'<li><a href="#board-{escape(b.slug)}">{escape(b.title)}</a> ({len(b.rows)} models, '
                  f"{sum(r.rank is not None for r in b.rows)} ranked)</li>" for b in boards)
    nav += "<li><a href=\"#reference\">The paper's reported figures (not re-run)</a></li>"
    body = ["<h1>viobench leaderboard</h1>",
            '<p>Visual-inertial odometry under sensor degradation, measured by viobench from result records'
            + (f" ({escape(', '.join(sources))})" if sources else "") + ". One board per named protocol "
            "(and per dataset and alignment for records of none); boards are never mixed. Every figure carries its "
            "95 % interval in brackets; only rows with every cell of the board are ranked. Click a column header "
            "to sort.</p>",
            f'<p class="caption">{escape(generated)}</p>' if generated else "",
            f"<nav><ul>{nav}</ul></nav>"]
    if not boards:
        body.append("<p>No records.</p>")
    body += [board_html(b, figures.get(b.slug), profiles.get(b.slug)) for b in boards]
    if problems:
        body.append("<h2>Skipped invalid record files</h2><ul>" + "".join(f"<li>{escape(p)}</li>" for p in problems)
                    + "</ul>")
    body.append(reference_html(reference))
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
            "<title>viobench leaderboard</title>\n<style>" + CSS + "</style>\n</head>\n<body>\n<main>\n"
            + "\n".join(x for x in body if x) + "\n</main>\n<script>" + JS + "</script>\n</body>\n</html>\n")
