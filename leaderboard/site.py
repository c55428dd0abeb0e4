"""`write_leaderboard`: LEADERBOARD.md, index.html and the figures, from records.

    write_leaderboard(sources=None, out="leaderboard_out", reference_model="stereo-vo", plots=True) -> Site

Writes `<out>/LEADERBOARD.md` (Markdown; its images in `<out>/images/`), `<out>/index.html` (one
self-contained file: the same tables and the same figures inline) and, with the plots, each model's
robustness profile on each board as `<out>/profiles/<model>_<protocol>.png` (`leaderboard.profiles`), which
both files link from the model's row (the only files index.html refers to) — each file to a temporary name,
then renamed. A record file that does not read, parse or validate never stops the build: it is named in
`Site.problems` (and in both files, under "Skipped invalid record files"), and the other records are shown.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from viobench.leaderboard.build import DEFAULT_REFERENCE, Board, build_boards
from viobench.leaderboard.markdown import to_markdown
from viobench.leaderboard.records import load_sources
from viobench.leaderboard.reference import RefTable, load_reference

from viobench import atomic

DEFAULT_OUT = "leaderboard_out"


@dataclass
class Site:
    boards: list[Board]
    reference: list[RefTable]
    markdown: Path
    html: Path
    images: list[Path] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    n_records: int = 0
    profiles: list[Path] = field(default_factory=list)   # <out>/profiles/*.png, linked from the rows


def _write(path: Path, data: bytes) -> None:
    atomic.write_bytes(path, data)


def write_leaderboard(sources: Iterable[str | Path] | None = None, out: str | Path = DEFAULT_OUT,
                      reference_model: str | None = DEFAULT_REFERENCE, plots: bool = True) -> Site:
    from viobench.leaderboard.html import to_html

    out = Path(out)
    loaded = load_sources(sources, skip_invalid=True)
    boards = build_boards(loaded.records, reference_model)
    reference = load_reference()
    figures: dict[str, dict[str, tuple[str, bytes]]] = {}
    md_images: dict[str, dict[str, str]] = {}
    links: dict[str, dict[str, tuple[str, str]]] = {}   # board slug -> model -> (relative path, title)
    written, profiles = [], []
    if plots:
        from viobench.leaderboard.figures import board_figures, safe_name

        for b in boards:
            figs = board_figures(b)
            figures[b.slug] = figs
            md_images[b.slug] = {}
            for name, (title, png) in figs.items():
                rel = f"images/{b.slug}_{safe_name(name)}.png"
                _write(out / rel, png)
                written.append(out / rel)
                md_images[b.slug][title] = rel
        from viobench.leaderboard.profiles import FOLDER, board_profiles, profile_file

        used: set[str] = set()
        for b in boards:
            links[b.slug] = {}
            for model, (title, png) in board_profiles(b).items():
                rel = f"{FOLDER}/{profile_file(model, b, used)}"
                _write(out / rel, png)
                profiles.append(out / rel)
                links[b.slug][model] = (rel, title)
    stamp = f"Generated {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')} from " \
            f"{len(loaded.records)} record(s)."
    from viobench.leaderboard.entries_archive import is_published

    shown = ["leaderboard/entries, the project's published records" if is_published(s) else str(s)
             for s in loaded.sources]
    md = to_markdown(boards, reference, md_images, shown, loaded.problems, profiles=links)
    html = to_html(boards, reference, figures, shown, loaded.problems, stamp, profiles=links)
    _write(out / "LEADERBOARD.md", md.encode("utf-8"))
    _write(out / "index.html", html.encode("utf-8"))
    return Site(boards, reference, out / "LEADERBOARD.md", out / "index.html", written, loaded.problems,
                len(loaded.records), profiles)
