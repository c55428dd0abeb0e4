"""The leaderboard as Markdown: every text from records escaped, every figure with its interval.

    to_markdown(boards, reference, images, sources, problems, profiles=None) -> str
    board_markdown(board, images, profiles=None) -> str
    md_escape(text) -> str

With `profiles` (board slug -> model -> (relative path, title), what `leaderboard.site` writes under
`profiles/`), a board's table has a "Profile" column after "Model": a `[profile](profiles/...png)` link to the
model's robustness profile on that board, "-" where it has none. The path is the site's own file name (ASCII
letters, digits, "-", "_", "." only), never a submitter's text.

Every text of the Markdown that comes from records (model names, conditions, a submission's authors and url,
failure reasons, file names) goes through `md_escape`: HTML-escaped and with Markdown's link, image, emphasis,
code and table characters escaped, on one line. A submission's url is shown only where it is an http(s) URL
(`leaderboard.build.safe_url`).
"""

from __future__ import annotations

import html
import re
import unicodedata
from typing import Any

from viobench.leaderboard.build import RUN_COLUMNS, Board, run_rows
from viobench.leaderboard.values import Column, Value

_MD_PUNCT = re.compile(r"([\\`*_\[\](){}!|])")   # backslash-escaped: CommonMark and Python-Markdown agree


def md_escape(text: Any) -> str:
    """`text` as literal Markdown inline text: one line, HTML-escaped, no link, image, emphasis, code or cell break."""
    one_line = "".join(" " if unicodedata.category(ch) in ("Cc", "Zl", "Zp") else ch for ch in str(text))
    return html.escape(_MD_PUNCT.sub(r"\\\1", one_line), quote=True).replace("~", "&#126;")


_RAW = "raw"   # a column whose cells are Markdown the site wrote itself (not escaped); never a record's text


def md_table(columns: list[Column], rows: list[dict[str, Value]]) -> list[str]:
    out = ["| " + " | ".join(md_escape(c.label) for c in columns) + " |",
           "|" + "|".join(":---" if c.kind in ("text", _RAW) else "---:" for c in columns) + "|"]
    for r in rows:
        out.append("| " + " | ".join((r[c.key].text if c.kind == _RAW else md_escape(r[c.key].shown))
                                     if c.key in r else "-" for c in columns) + " |")
    return out


def _profile_link(rel: str) -> str:
    """`[profile](rel)`; `rel` is a path the site made (profiles/<safe name>.png), checked to stay so."""
    if not re.fullmatch(r"[A-Za-z0-9._/-]+", rel) or rel.startswith("/") or ".." in rel.split("/"):
        raise ValueError(f"not a site-made relative path: {rel!r}")
    return f"[profile]({rel})"


def board_markdown(b: Board, images: dict[str, str] | None = None,
                   profiles: dict[str, tuple[str, str]] | None = None) -> str:
    out = [f"## {md_escape(b.title)}", ""]
    out += [f"_{md_escape(line)}_  " for line in b.caption()]
    out[-1] = out[-1].rstrip()
    out.append("")
    columns, rows = list(b.columns), [r.values for r in b.rows]
    if profiles:
        at = next((i + 1 for i, c in enumerate(columns) if c.key == "model"), len(columns))
        columns.insert(at, Column("profile", "Profile", _RAW))
        rows = [{**r.values, "profile": Value("ok", None, _profile_link(profiles[r.model][0]))}
                if r.model in profiles else r.values for r in b.rows]
    out += md_table(columns, rows)
    if profiles:
        out += ["", "Profile: the model's robustness profile on this board, a heatmap of the relative degradation "
                "of ATE-trans, (E - E_clean) / E_clean in %, per corruption and severity (the mean over sequences "
                "of the mean over seeds; the paper's setting is level 3)."]
    subs = [r for r in b.rows if r.provenance == "submitted"]
    if subs:
        out += ["", "Submitted rows (trajectories from their authors, scored by viobench with the same metrics): "
                + "; ".join(md_escape(r.model + (f" ({r.info})" if r.info else "")) for r in subs) + "."]
    if b.notes:
        out += ["", "Notes (failed runs and other remarks):", ""] + [f"- {md_escape(n)}" for n in b.notes]
    for label, path in (images or {}).items():
        out += ["", f"![{md_escape(label)}]({path})"]
    out += ["", f"<details><summary>All {len(b.records)} runs of this board</summary>", ""]
    out += md_table(RUN_COLUMNS, run_rows(b))
    out += ["", "</details>", ""]
    return "\n".join(out) + "\n"


def to_markdown(boards: list[Board], reference: list[Any], images: dict[str, dict[str, str]] | None = None,
                sources: list[str] | None = None, problems: list[str] | None = None,
                profiles: dict[str, dict[str, tuple[str, str]]] | None = None) -> str:
    from viobench.leaderboard.reference import reference_markdown

    out = ["# viobench leaderboard", "",
           "Measured by viobench from result records"
           + (f" ({md_escape(', '.join(sources))})" if sources else "")
           + ". One board per named protocol (and per dataset and alignment for records of none); boards are "
             "never mixed. The paper's own figures follow "
             "in a separate section: they were reported on real KITTI and are not re-run here, so they are "
             "never ranked with the measured rows.", ""]
    if not boards:
        out += ["_No records._", ""]
    for b in boards:
        out.append(board_markdown(b, (images or {}).get(b.slug), (profiles or {}).get(b.slug)))
    if problems:
        out += ["Skipped invalid record files:", ""] + [f"- {md_escape(p)}" for p in problems] + [""]
    out.append(reference_markdown(reference))
    return "\n".join(out)
