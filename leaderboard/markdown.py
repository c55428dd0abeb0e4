"""The leaderboard as Markdown: every text from records escaped, every figure with its interval.

    to_markdown(boards, reference, images, sources, problems) -> str
    board_markdown(board, images) -> str
    md_escape(text) -> str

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


def md_table(columns: list[Column], rows: list[dict[str, Value]]) -> list[str]:
    out = ["| " + " | ".join(md_escape(c.label) for c in columns) + " |",
           "|" + "|".join(":---" if c.kind == "text" else "---:" for c in columns) + "|"]
    for r in rows:
        out.append("| " + " | ".join(md_escape(r[c.key].shown if c.key in r else "-") for c in columns) + " |")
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
        out += ["", "Notes (failed runs and other remarks):", ""] + [f"- {md_escape(n)}" for n in b.notes]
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
           + ". One board per named protocol (and per dataset and alignment for records of none); boards are "
             "never mixed. The paper's own figures follow "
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
