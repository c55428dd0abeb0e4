"""The leaderboard's robustness profiles: one PNG per model and board (`viobench.plots.robustness_profile`),
written under `<out>/profiles/`, linked from the model's row in index.html and in LEADERBOARD.md; their numbers
are the board's runs; deterministic bytes; submitters' names escaped and never a file name as given."""

from __future__ import annotations

import html as _html
import re
from pathlib import Path

import pytest

from viobench.leaderboard.build import build_boards
from viobench.leaderboard.demo import toy_records
from viobench.leaderboard.profiles import FOLDER, profile_figure, profile_file
from viobench.leaderboard.site import write_leaderboard
from viobench.protocols import CORRUPTED, PROTOCOLS

SEQS = ("04", "07", "10")
K = {c: k + 1 for k, c in enumerate(CORRUPTED)}   # corruption c at level s: error x (1 + 0.1 s K[c])


def full_errors(model: str, severities=(1, 2, 3, 4, 5), fail=()) -> dict:
    """Every `full` cell of `model` at `severities` (level 3 stored as None, as the runner stores it): clean error
    (1 + i) on the i-th sequence, x (1 + 0.1 s K[c]) under corruption c at level s, the same for every seed."""
    errs = {}
    for c, sev in PROTOCOLS["full"].conditions():
        level = 3 if (c != "none" and sev is None) else sev
        if c != "none" and level not in severities:
            continue
        for i, q in enumerate(SEQS):
            for s in (0, 1, 2):
                e = (1.0 + i) * (1.0 if c == "none" else 1.0 + 0.1 * level * K[c])
                errs[(model, c, sev, q, s)] = {"ate_trans_m": e, "t_rel_pct": e, "rpe_trans_m": e / 10}
    return errs


def records(fail: tuple = ()):
    """stereo-vo with all 279 cells of `full`; `paper-only` with its 63 cells of `paper`."""
    recs = toy_records({**full_errors("stereo-vo"), **full_errors("paper-only", severities=(3,))})
    for r in recs:
        key = (r.model["name"], r.corruption["spec"], r.corruption["severity"], r.dataset["sequence"])
        if key in fail:
            r.status = {"state": "failed", "reason": "synthetic failure", "frame": 3, "error_type": "RuntimeError"}
    return recs


def heat_texts(fig) -> dict[tuple[int, int], str]:
    """The heatmap's cell texts by (row, severity column), from the figure's first axes."""
    return {(round(t.get_position()[1]), round(t.get_position()[0])): t.get_text() for t in fig.axes[0].texts}


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    return write_leaderboard_dir(tmp_path_factory.mktemp("profiles") / "out", records())


def write_leaderboard_dir(out: Path, recs):
    from viobench.store import ResultStore

    with ResultStore(out.parent / "store") as st:
        for r in recs:
            st.add(r)
    return write_leaderboard([out.parent / "store"], out)


def test_every_model_of_every_board_links_its_profile_and_the_links_resolve(site):
    out = site.html.parent
    names = sorted(p.name for p in site.profiles)
    assert names == ["paper-only_full.png", "paper-only_paper.png", "stereo-vo_full.png", "stereo-vo_paper.png"]
    assert sorted(p.name for p in (out / FOLDER).iterdir()) == names
    page = site.html.read_text(encoding="utf-8")
    for b in site.boards:
        sec = page[page.index(f'id="board-{b.slug}"'):]
        sec = sec[:sec.index("</section>")]
        for r in b.rows:
            row = re.search(rf'<tr [^>]*data-model="{re.escape(r.model)}"[^>]*>(.*?)</tr>', sec).group(1)
            (href,) = re.findall(r'<a class="profile" href="([^"]+)"', row)
            assert href == f"{FOLDER}/{r.model}_{b.protocol.name}.png" and (out / href).is_file()
    hrefs = re.findall(r'href="([^"#][^"]*)"', page)   # the only files index.html refers to
    assert len(hrefs) == 4 and all((out / _html.unescape(h)).is_file() for h in hrefs)
    md = site.markdown.read_text(encoding="utf-8")
    links = re.findall(r"(?<!!)\[profile\]\(([^)]+)\)", md)
    assert sorted(links) == sorted(hrefs) and all((out / x).is_file() for x in links)
    # the Markdown's Profile column, right after Model, in each board's table
    for ln in md.splitlines():
        if ln.startswith("| Rank |"):
            assert ln.startswith("| Rank | Model | Profile | Cells |")
    assert re.search(r"^\| 1 \| stereo-vo \| \[profile\]\(profiles/stereo-vo_full\.png\) \| 279 of 279 \|", md, re.M)
    for p in site.profiles:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_profile_shows_the_boards_relative_degradation_per_corruption_and_level():
    recs = records(fail={("stereo-vo", "blur", 1, "07")})
    paper, full = build_boards(recs)
    title, fig = profile_figure(full, "stereo-vo")
    assert "corruption x severity" in title and "Protocol full" in title
    assert "clean ATE-trans (m) 2, mean over sequences 04, 07, 10" in fig.get_suptitle()
    texts = heat_texts(fig)
    rows = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert len(rows) == len(CORRUPTED)
    # by hand: E = mean over sequences of (1 + i)(1 + 0.1 s K) = 2 (1 + 0.1 s K), clean 2: 10 s K %
    from viobench.plots import condition_name
    from viobench.tables import order_conditions

    for i, c in enumerate(order_conditions(CORRUPTED)):
        assert rows[i] == condition_name(c)
        for s in range(1, 6):
            want = "failed" if (c, s) == ("blur", 1) else f"{10 * s * K[c]:.0f}"
            assert texts[(i, s - 1)] == want, (c, s)
    # the paper's setting is level 3: under `full`, stereo-vo's severity-3 runs (stored as None) fill column 3
    assert all(texts[(i, 2)] == f"{30 * K[c]:.0f}" for i, c in enumerate(order_conditions(CORRUPTED)))
    # a model with its paper cells only, on either board: one column, level 3, the others empty
    for b in (paper, full):
        title, fig = profile_figure(b, "paper-only")
        assert "the paper's setting (level 3) only" in title
        texts = heat_texts(fig)
        for i, c in enumerate(order_conditions(CORRUPTED)):
            assert texts[(i, 2)] == f"{30 * K[c]:.0f}"
            assert all(texts[(i, j)] == "" for j in (0, 1, 3, 4))
    # stereo-vo on the paper board: its level-3 runs only
    texts = heat_texts(profile_figure(paper, "stereo-vo")[1])
    assert all(texts[(i, j)] == "" for i in range(len(CORRUPTED)) for j in (0, 1, 3, 4))


def test_a_model_with_only_clean_runs_has_no_profile_and_no_link(tmp_path):
    errs = {k: v for k, v in full_errors("clean-only").items() if k[1] == "none"}
    site = write_leaderboard_dir(tmp_path / "out", toy_records({**errs, **full_errors("stereo-vo", (3,))}))
    assert [p.name for p in site.profiles] == ["stereo-vo_paper.png"]
    page = site.html.read_text(encoding="utf-8")
    row = re.search(r'<tr [^>]*data-model="clean-only"[^>]*>(.*?)</tr>', page).group(1)
    assert 'class="profile"' not in row
    md = site.markdown.read_text(encoding="utf-8")
    assert re.search(r"^\| - \| clean-only \| - \| 9 of 63 \|", md, re.M)


def test_profiles_are_byte_identical_across_builds(site, tmp_path):
    again = write_leaderboard_dir(tmp_path / "out", records())
    assert [p.name for p in again.profiles] == [p.name for p in site.profiles]
    for a, b in zip(site.profiles, again.profiles):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_no_plots_no_profiles(tmp_path):
    from viobench.store import ResultStore

    with ResultStore(tmp_path / "store") as st:
        for r in toy_records(full_errors("stereo-vo", (3,))):
            st.add(r)
    site = write_leaderboard([tmp_path / "store"], tmp_path / "out", plots=False)
    assert site.profiles == [] and not (tmp_path / "out" / FOLDER).exists()
    assert 'class="profile"' not in site.html.read_text(encoding="utf-8")
    assert "[profile](" not in site.markdown.read_text(encoding="utf-8")


HOSTILE = '<img src=x onerror=alert(1)> $\\frac{a}{$ [x](javascript:1) "q" ../../etc'


def test_submitters_names_are_escaped_and_never_a_file_name(tmp_path):
    errs = {}
    for name in (HOSTILE, "a b", "a-b", "A-B"):
        errs.update({(name, *k[1:]): v for k, v in full_errors("x", (3,)).items()})
    site = write_leaderboard_dir(tmp_path / "out", toy_records(errs))
    out = site.html.parent
    files = [p.name for p in site.profiles]
    assert len(files) == len({f.casefold() for f in files}) == 4          # no two names share a file
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+\.png", f) and not f.startswith(".") for f in files)
    assert all(p.parent == out / FOLDER for p in site.profiles)
    # a safe name is kept as it is, unless it differs from one already taken only in case ("A-B", "a-b": the
    # board's first keeps it, the other gets a digest); "a b" is not a file name: made "a-b", plus a digest
    assert "A-B_paper.png" in files and "a-b_paper.png" not in files
    assert sum(f.startswith("a-b_paper-") for f in files) == 1 and sum(f.startswith("a-b-") for f in files) == 1
    page = site.html.read_text(encoding="utf-8")
    assert "<img src=x" not in page and _html.escape(HOSTILE) in page
    for href in re.findall(r'<a class="profile" href="([^"]+)"', page):
        assert re.fullmatch(r"profiles/[A-Za-z0-9._-]+\.png", href) and (out / href).is_file()
    md = site.markdown.read_text(encoding="utf-8")
    assert "[x](javascript" not in md and "<img" not in md
    assert len(re.findall(r"(?<!!)\[profile\]\(profiles/[A-Za-z0-9._-]+\.png\)", md)) == 4
    # the name is drawn as text, "$" and all (no mathtext)
    (b,) = build_boards(toy_records(errs))
    title, fig = profile_figure(b, HOSTILE)
    assert title.startswith(HOSTILE)
    assert HOSTILE.replace("$", r"\$") in fig.get_suptitle().replace("\n", " ")
    from viobench.leaderboard.figures import png_bytes

    assert png_bytes(fig)[:4] == b"\x89PNG"   # drawn: a "$" pair would otherwise be parsed as mathtext
    used: set[str] = set()
    assert profile_file("m", b, used) == "m_paper.png" and profile_file("M", b, used) != "M_paper.png"
