"""`viobench leaderboard`: Markdown and HTML whose numbers are the stored records', schema validation on load,
boards per dataset/protocol, the reference section apart and unranked."""

from __future__ import annotations

import html as _html
import json
import math
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from viobench.leaderboard.build import build_boards
from viobench.leaderboard.demo import CONDITIONS, synthetic_records
from viobench.leaderboard.entries_archive import entries_dir
from viobench.leaderboard.records import SCHEMA_PATH, load_sources, read_validated, schema
from viobench.leaderboard.reference import load_reference
from viobench.results import RecordError
from viobench.store import ResultStore

MODELS = ("stereo-vo", "ukf-vio", "imu-only")
SEQS = ("04", "07", "10")
CORRS = [c for c in CONDITIONS if c != "none"]


def run_cli(argv: list[str]) -> int:
    import viobench.cli as cli

    if "viobench.cli_leaderboard" not in cli.PLUGGED_COMMANDS:
        cli.PLUGGED_COMMANDS = tuple(cli.PLUGGED_COMMANDS) + ("viobench.cli_leaderboard",)
    return cli.main(argv)


def make_store(path: Path, records) -> Path:
    with ResultStore(path) as st:
        for r in records:
            st.add(r)
    return path


def expected(records, model: str, cond: str, metric: str = "ate_trans_m") -> float:
    vals = {}
    for r in records:
        if r.model["name"] == model and r.corruption["spec"] == cond and r.ok:
            vals.setdefault(r.dataset["sequence"], []).append(r.metrics[metric])
    return float(np.mean([np.mean(v) for _, v in sorted(vals.items())]))


class _Tables(HTMLParser):
    """Rows of every <table>: (table class, row attrs, {data-key: (data-sort, text)})."""

    def __init__(self):
        super().__init__()
        self.tables: list[tuple[str, list]] = []
        self._row = None
        self._cell = None
        self.sections: list[dict] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self.sections.append(a)
        if tag == "table":
            self.tables.append((a.get("class", ""), []))
        elif tag == "tr" and self.tables:
            self._row = (a, {})
            self.tables[-1][1].append(self._row)
        elif tag in ("td", "th") and self._row is not None and "data-sort" in a:
            self._cell = [a["data-key"], a.get("data-sort"), ""]

    def handle_data(self, data):
        if self._cell is not None:
            self._cell[2] += data

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            k, s, t = self._cell
            self._row[1][k] = (s, t)
            self._cell = None


def html_rows(path: Path, cls: str) -> list[tuple[dict, dict]]:
    p = _Tables()
    p.feed(path.read_text(encoding="utf-8"))
    return [row for c, rows in p.tables if cls in c.split() for row in rows if row[1]]


def md_text(s: str) -> str:
    """What a Markdown reader sees of escaped inline text: backslash escapes and HTML entities resolved."""
    return _html.unescape(re.sub(r"\\(.)", r"\1", s))


def md_board(text: str) -> tuple[list[str], list[list[str]]]:
    """The header and rows of the first leaderboard table (the one whose header starts with Rank)."""
    lines = text.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("| Rank |"))
    head = [md_text(c.strip()) for c in lines[i].strip("|").split(" | ")]
    rows = []
    for ln in lines[i + 2:]:
        if not ln.startswith("|"):
            break
        rows.append([md_text(c.strip()) for c in ln.strip().strip("|").split(" | ")])
    return head, rows


def close_to_text(text: str, value: float) -> bool:
    """`text` is fmt_num(value) (4 decimals from 0.1 up, else 4 significant digits), then its interval."""
    v = float(text.split(" [")[0])
    return math.isclose(v, value, rel_tol=6e-4, abs_tol=6e-5 if abs(value) >= 0.1 else 0.0)


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lb")
    recs = synthetic_records(MODELS, CONDITIONS, SEQS, seeds=(0, 1, 2))   # every cell of protocol `paper`
    store = make_store(tmp / "store", recs)
    out = tmp / "out"
    assert run_cli(["leaderboard", "--results", str(store), "--out", str(out)]) == 0
    return recs, out


def test_markdown_numbers_equal_the_records(grid):
    recs, out = grid
    md = (out / "LEADERBOARD.md").read_text(encoding="utf-8")
    head, rows = md_board(md)
    assert sorted(r[1] for r in rows) == sorted(MODELS)
    for r in rows:
        m = r[1]
        cell = dict(zip(head, r))
        assert close_to_text(cell["Clean ATE-trans (m)"], expected(recs, m, "none"))
        assert close_to_text(cell["Clean RPE-trans (m)"], expected(recs, m, "none", "rpe_trans_m"))
        assert close_to_text(cell["KITTI t_rel (%)"], expected(recs, m, "none", "t_rel_pct"))
        per = [expected(recs, m, c) for c in CORRS]
        labels = [h for h in head if h.endswith("ATE-trans (m)") and not h.startswith(("Clean", "Mean"))]
        assert len(labels) == len(CORRS) == 6
        for h, v in zip(labels, per):
            assert close_to_text(cell[h], v), (m, h)
        assert close_to_text(cell["Mean over corruptions ATE-trans (m)"], float(np.mean(per)))
    # the all-runs table: one row per stored record
    assert md.count("| measured |") == len(recs)


def test_html_numbers_equal_the_records(grid):
    recs, out = grid
    html = out / "index.html"
    rows = html_rows(html, "leaderboard")
    assert [a["data-model"] for a, _ in rows] == ["stereo-vo", "ukf-vio", "imu-only"]  # ranked by mean
    assert [c["rank"][1] for _, c in rows] == ["1", "2", "3"]  # every per-cell difference has one sign
    ref = {c: expected(recs, "stereo-vo", c) for c in CORRS}
    ref_clean = expected(recs, "stereo-vo", "none")
    for attrs, cells in rows:
        m = attrs["data-model"]
        clean = expected(recs, m, "none")
        assert math.isclose(float(cells["clean_ate"][0]), clean, rel_tol=1e-12)
        per = np.array([expected(recs, m, c) for c in CORRS])
        for c, v in zip(CORRS, per):
            assert math.isclose(float(cells[f"ate:{c}"][0]), v, rel_tol=1e-12)
        assert math.isclose(float(cells["mean_corrupted"][0]), per.mean(), rel_tol=1e-12)
        rel = (per - clean) / clean
        assert math.isclose(float(cells["rel_mean"][0]), rel.mean(), rel_tol=1e-9)
        assert math.isclose(float(cells["rel_worst"][0]), rel.max(), rel_tol=1e-9)
        mce = np.mean(per / np.array([ref[c] for c in CORRS]))   # one severity: each sum has one term
        assert math.isclose(float(cells["mce"][0]), mce, rel_tol=1e-9)
        rmce = np.mean([(v - clean) / (ref[c] - ref_clean) for c, v in zip(CORRS, per)])
        assert math.isclose(float(cells["rmce"][0]), rmce, rel_tol=1e-9)
        assert cells["cells"][1] == "63 of 63"
        assert re.fullmatch(r"-?\d+\.\d \[-?\d+\.\d, -?\d+\.\d\]|> 1000 % \[.*\]", cells["mce"][1])
        ms = np.mean([r.timing["ms_per_frame"] for r in recs if r.model["name"] == m])
        assert math.isclose(float(cells["ms"][0]), ms, rel_tol=1e-12)
    assert float(dict((a["data-model"], c) for a, c in rows)["stereo-vo"]["mce"][0]) == pytest.approx(1.0)
    # every stored number, run by run
    runs = html_rows(html, "runs")
    assert len(runs) == len(recs)
    stored = {(r.model["name"], r.corruption["spec"], r.dataset["sequence"], r.corruption["seed"]): r for r in recs}
    for _, cells in runs:
        r = stored[(cells["model"][1], cells["condition"][1], cells["sequence"][1], int(float(cells["seed"][0])))]
        for k in ("ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct", "r_rel_deg_per_100m"):
            assert float(cells[k][0]) == r.metrics[k]


def test_html_is_self_contained_with_figures(grid):
    _, out = grid
    text = (out / "index.html").read_text(encoding="utf-8")
    assert "<script>" in text and "aria-sort" in text
    assert not re.search(r"<script[^>]+src=|<link[^>]+href=|https?://[^\"' ]+\.(js|css)", text)
    assert text.count('src="data:image/png;base64,') == 1 + len(MODELS)  # bars + one Fig. 4 per model
    assert (out / "images").is_dir() and len(list((out / "images").glob("*.png"))) == 1 + len(MODELS)
    md = (out / "LEADERBOARD.md").read_text(encoding="utf-8")
    for img in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert (out / img).is_file()
    # the one kind of file either links to: each model's robustness profile (a PNG next to them)
    hrefs = re.findall(r'href="([^"#][^"]*)"', text)
    assert sorted(hrefs) == sorted(f"profiles/{m}_paper.png" for m in MODELS)
    assert all((out / h).is_file() for h in hrefs)
    assert sorted(re.findall(r"(?<!!)\[profile\]\(([^)]+)\)", md)) == sorted(hrefs)


def test_reference_section_is_apart_and_unranked(grid):
    _, out = grid
    text = (out / "index.html").read_text(encoding="utf-8")
    assert "reported on real KITTI, not re-run" in text
    lb_models = {a["data-model"] for a, _ in html_rows(out / "index.html", "leaderboard")}
    assert "VISO2" not in lb_models and "Proposed-Adaptive" not in lb_models
    p = _Tables()
    p.feed(text)
    ref_tables = [rows for c, rows in p.tables if c == "reference"]
    assert len(ref_tables) == 3
    assert 'id="reference"' in text and text.index('id="reference"') > text.rindex('class="sortable leaderboard')
    assert 'class="sortable reference' not in text
    md = (out / "LEADERBOARD.md").read_text(encoding="utf-8")
    sec = md[md.index("# The paper's reported figures"):]
    assert "reported on real KITTI, not re-run" in sec and "| VISO2 |" in sec and "5.5588*" in sec
    assert "| VISO2 |" not in md[:md.index("# The paper's reported figures")]


def test_reference_csvs_are_the_papers():
    tables = load_reference()
    assert [t.name for t in tables] == ["table1_methods", "table2_degradation", "table3_ablation"]
    t1 = tables[0]
    assert t1.value("Proposed-Adaptive", "04", "ate_trans") == 0.8064
    assert t1.sequences == ["04", "07", "10"] and ("VISO2", "04") in t1.marked
    assert tables[1].value("All Degradation", "10", "rpe_rot") == 0.0184
    from viobench.leaderboard.records import REFERENCE_DIR

    assert "not re-run" in (REFERENCE_DIR / "README.md").read_text(encoding="utf-8")


def test_boards_never_mix_datasets_or_alignments(tmp_path):
    recs = (synthetic_records(MODELS[:2], ("none", "blur"), ("04",))
            + synthetic_records(MODELS[:2], ("none", "blur"), ("04",), source="kitti")
            + synthetic_records(MODELS[:1], ("none", "blur"), ("04",), alignment="sim3"))
    boards = build_boards(recs)
    assert [(b.protocol and b.protocol.name, b.dataset, b.alignment, len(b.rows)) for b in boards] == [
        ("paper", "embedded-rendered", "se3", 2), (None, "embedded-rendered", "sim3", 1), (None, "kitti", "se3", 2)]
    for b in boards:
        assert len(b.records) == 2 * len(b.rows)


def test_failed_cells_show_failed_and_sort_last(tmp_path):
    recs = synthetic_records(MODELS, CONDITIONS, SEQS, seeds=(0, 1, 2), fail=[("ukf-vio", "blur", "07")])
    (b,) = build_boards(recs)
    row = next(r for r in b.rows if r.model == "ukf-vio")
    assert row.values["ate:blur"].text == "failed" and row.values["ate:blur"].sort == "Infinity"
    assert row.values["mean_corrupted"].text == "failed" and row.values["mce"].text == "failed"
    assert row.values["clean_ate"].state == "ok"
    assert row.values["cells"].text == "63 of 63"  # a failed cell is a cell
    assert b.rows[-1].model == "ukf-vio" and row.rank == 3  # a failed row ranks after every complete one
    assert [r.rank for r in b.rows] == [1, 2, 3]
    assert any("synthetic failure" in n and "seed 2" in n for n in b.notes)


def test_missing_sequence_is_not_averaged(tmp_path):
    recs = [r for r in synthetic_records(MODELS[:2], ("none", "blur"), ("04", "07"))
            if not (r.model["name"] == "ukf-vio" and r.corruption["spec"] == "blur" and r.dataset["sequence"] == "07")]
    (b,) = build_boards(recs)
    row = next(r for r in b.rows if r.model == "ukf-vio")
    assert row.values["ate:blur"].text == "-" and row.values["ate:blur"].sort == ""


# ------------------------------------------------------------------ schema and entries
def test_schema_is_draft_2020_12_and_entries_validate():
    jsonschema = pytest.importorskip("jsonschema")
    s = schema()
    assert s["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(s)
    files = sorted(entries_dir().glob("*.json"))
    assert len(files) >= 21
    for f in files:
        rec = read_validated(f)
        assert rec.dataset["source"] == "embedded-rendered"
        # published as measured: a baseline's lost track, or a native crash of ORB-SLAM3 (a failed record)
        assert rec.ok or rec.reason.startswith(("model.step raised RuntimeError: lost track",
                                                "the model's worker process was killed by SIG")), rec.reason
    loaded = load_sources()  # the default: leaderboard/entries/
    assert len(loaded.records) == len(files)
    assert {r.model["name"] for r in loaded.records} >= {"stereo-vo", "ukf-vio", "imu-only"}


def test_synthetic_and_runner_records_match_the_schema(tmp_path):
    from viobench.leaderboard.records import validate_schema
    from viobench.cell_record import failed_record
    from viobench.cells import Cell

    for r in synthetic_records(MODELS[:1], ("none",), ("04",)):
        validate_schema(r.to_dict())
    validate_schema(failed_record(Cell(model="m", sequence="04"), "worker died").to_dict())


@pytest.mark.parametrize("mutate, where", [
    (lambda d: d.update(cell_hash="xyz"), "cell_hash"),
    (lambda d: d["metrics"].update(ate_trans_m="big"), "metrics.ate_trans_m"),
    (lambda d: d["status"].update(state="maybe"), "status.state"),
    (lambda d: d.pop("timing"), "timing"),
])
def test_invalid_record_is_refused_with_file_and_field(tmp_path, mutate, where):
    pytest.importorskip("jsonschema")
    rec = synthetic_records(MODELS[:1], ("none",), ("04",))[0]
    d = rec.to_dict()
    mutate(d)
    folder = tmp_path / "entries"
    folder.mkdir()
    bad = folder / "bad.json"
    bad.write_text(json.dumps(d), encoding="utf-8")
    with pytest.raises(RecordError) as e:
        load_sources([folder])
    msg = str(e.value)
    assert str(bad) in msg and "schema.json" in msg and (where in msg or where.split(".")[0] in msg)
    loaded = load_sources([folder], skip_invalid=True)
    assert loaded.records == [] and len(loaded.problems) == 1


def test_corrupt_records_are_named_and_the_build_goes_on(tmp_path, capsys):
    recs = synthetic_records(MODELS[:2], ("none", "blur"), ("04", "07"))
    store = make_store(tmp_path / "store", recs)
    files = sorted((store / "records").glob("*.json"))
    truncated, invalid = files[0], files[-1]
    truncated.write_text(truncated.read_text(encoding="utf-8")[:200], encoding="utf-8")  # cut mid-write
    d = json.loads(invalid.read_text(encoding="utf-8"))
    d["status"]["state"] = "maybe"
    invalid.write_text(json.dumps(d), encoding="utf-8")
    out = tmp_path / "o"
    assert run_cli(["leaderboard", "--results", str(store), "--out", str(out), "--no-plots"]) == 0
    err = capsys.readouterr().err
    assert f"warning: skipped {truncated}: not valid JSON" in err
    assert f"warning: skipped {invalid}: does not match leaderboard/schema.json at status.state" in err
    assert "2 record file(s) skipped" in err
    md = (out / "LEADERBOARD.md").read_text(encoding="utf-8")
    page = (out / "index.html").read_text(encoding="utf-8")
    for f in (truncated, invalid):  # named in both files, not dropped silently
        assert str(f) in md_text(md) and _html.escape(str(f)) in page
    # every other record is on the board
    assert md.count("| measured |") == len(recs) - 2
    assert {a["data-model"] for a, _ in html_rows(out / "index.html", "leaderboard")} == set(MODELS[:2])
    # --strict: the same files written, exit status 1; --store is the deprecated spelling of --results
    (out / "index.html").unlink()
    assert run_cli(["leaderboard", "--store", str(store), "--out", str(out), "--no-plots", "--strict"]) == 1
    err = capsys.readouterr().err
    assert "--store is deprecated here, use --results" in err and str(truncated) in err
    assert (out / "index.html").is_file()


def test_a_record_over_the_limits_is_skipped_with_a_short_warning(tmp_path):
    from viobench.leaderboard.site import write_leaderboard

    recs = synthetic_records(MODELS[:1], ("none",), ("04",))
    folder = tmp_path / "entries"
    folder.mkdir()
    d = recs[0].to_dict()
    d["model"].update(source="submitted", submission={"name": "big", "authors": ["x" * 5_000_000],
                                                      "description": "d", "dataset": "embedded-rendered"})
    (folder / "big.json").write_text(json.dumps(d), encoding="utf-8")
    (folder / "ok.json").write_text(json.dumps(synthetic_records(MODELS[1:2], ("none",), ("04",))[0].to_dict()),
                                    encoding="utf-8")
    site = write_leaderboard([folder], tmp_path / "out", plots=False)
    (p,) = site.problems
    assert p.startswith(str(folder / "big.json")) and "5000000 characters (expected at most 512)" in p
    assert len(p) < 1000
    assert [r.model for b in site.boards for r in b.rows] == [MODELS[1]]
    assert site.html.stat().st_size < 200_000 and site.markdown.stat().st_size < 100_000


def test_schema_file_is_in_the_package():
    assert SCHEMA_PATH.is_file() and SCHEMA_PATH.parent.name == "leaderboard"
