"""Report tables from a store of synthetic records: every number is checked against the stored values."""

from __future__ import annotations

import hashlib
import io
import re
import statistics

import numpy as np
import pandas as pd
import pytest

from viobench.results import ResultRecord
from viobench.scoring import METRIC_KEYS
from viobench.store import ResultStore
from viobench.tables import DAGGER, TABLE_METRICS

MODELS = ("imu-only", "stereo-vo", "ukf-vio")
CONDITIONS = ("none", "occlusion", "blur", "frame_omission", "imu_noise", "imu_dropout", "all")
SEQUENCES = ("04", "07", "10")
SEEDS = (0, 1)
HEAD = TABLE_METRICS  # ATE-trans, ATE-rot, ATE-rot origin, RPE-trans, RPE-rot
NH = len(HEAD)
RATIO = {"04": 0.0019356, "07": 0.837, "10": 0.2124}  # s2/s1 of the ground truth (04: nearly a line)
FAILED = ("ukf-vio", "blur", "07", 1)  # the one failed run
REASON = "filter diverged at frame 120 (covariance not positive definite)"


def value(model, corruption, sequence, seed, metric, severity=None):
    """A known, distinct metric value for every run."""
    base = {"imu-only": 5.0, "stereo-vo": 1.0, "ukf-vio": 0.5}.get(model, 2.0)
    scale = {"ate_trans_m": 1.0, "ate_rot_deg": 0.7, "ate_rot_origin_deg": 0.05, "rpe_trans_m": 0.01,
             "rpe_rot_deg": 0.003}.get(metric, 0.1)
    c = CONDITIONS.index(corruption) if corruption in CONDITIONS else 3
    lv = 0 if severity in (None, "paper") else int(severity)
    q = SEQUENCES.index(sequence)
    return base * scale * ((1 + 0.1 * c + 0.07 * lv) * (1 + 0.2 * q) * (1 + 0.03 * seed) + 0.013 * c * q + 0.011 * seed)


def conditioning(sequence: str, alignment: str) -> dict:
    """A record's `alignment_conditioning` as `viobench.alignment.conditioning` writes it."""
    r = RATIO.get(sequence, 0.5)
    return {"alignment": alignment, "singular_values_m": [1000.0, 1000.0 * r, 1.0], "ratio": r, "threshold": 0.01,
            "ill_conditioned": alignment in ("se3", "sim3") and r < 0.01}


def make_record(model, corruption, sequence, seed, *, severity=None, dataset="embedded-rendered", alignment="se3",
                failed=None, root="/nonexistent", frames=(0, 271), kitti=None, metrics=None) -> ResultRecord:
    key = f"{model}|{corruption}|{severity}|{sequence}|{seed}|{dataset}|{alignment}"
    h = hashlib.sha256(key.encode()).hexdigest()
    if failed is None:
        vals = {k: value(model, corruption, sequence, seed, k, severity) for k in METRIC_KEYS}
        vals.update(metrics or {})
        m = {**vals, "alignment": alignment, "averaging": "per sequence", "units": {}, "detail": {},
             "alignment_conditioning": conditioning(sequence, alignment)}
        status = {"state": "ok", "reason": None, "frame": None, "error_type": None}
    else:
        m = None
        status = {"state": "failed", "reason": failed, "frame": 120, "error_type": "LinAlgError"}
    stem = re.sub(r"[^A-Za-z0-9_.-]", "-", f"{model}_{corruption}_{severity}_{sequence}_{seed}_{h[:10]}")
    return ResultRecord(
        cell_hash=h, cell_id=stem, cell={"key": key},
        model={"name": model, "config": {}, "config_hash": "0" * 64, "requires": [], "source": "test"},
        corruption={"spec": corruption, "severity": severity, "params": {}, "seed": seed, "applied": None},
        dataset={"source": dataset, "sequence": sequence, "checksum": "x", "root": root, "frames": list(frames),
                 "n_frames": frames[1] - frames[0]},
        env={"stereo": True, "image_size": None, "imu_window": 11}, metrics=m, alignment=alignment,
        timing={"ms_per_frame": 1.0, "env_ms_per_frame": 1.0, "wall_s": 1.0, "peak_mem_mb": 1.0},
        status=status, versions={"viobench": "0", "git_commit": "unknown", "python": "3", "numpy": "1"},
        files={"kitti": kitti, "tum": None, "plot": None})


def grid_records():
    recs = []
    for model in MODELS:
        for corr in CONDITIONS:
            for seq in SEQUENCES:
                for seed in SEEDS:
                    bad = (model, corr, seq, seed) == FAILED
                    recs.append(make_record(model, corr, seq, seed, failed=REASON if bad else None))
    return recs


@pytest.fixture(scope="module")
def store_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("store")
    with ResultStore(out) as st:
        for r in grid_records():
            st.add(r)
        # a second dataset source and a second alignment: must never share a table with the first
        for seq in SEQUENCES:
            st.add(make_record("stereo-vo", "none", seq, 0, dataset="kitti", metrics={"ate_trans_m": 99.0}))
            st.add(make_record("stereo-vo", "none", seq, 0, alignment="sim3", metrics={"ate_trans_m": 77.0}))
    return out


@pytest.fixture(scope="module")
def report(store_out):
    from viobench.report import write_report

    return write_report(store_out, plots=False)


def md_table(text: str, title_part: str) -> tuple[list[str], dict[str, list[str]], str]:
    """(header, {row label: cells}, the whole section) of the Markdown table whose title contains title_part."""
    sections = re.split(r"(?m)^### ", text)
    sec = next(s for s in sections if s.splitlines() and title_part in s.splitlines()[0])
    lines = [ln for ln in sec.splitlines() if ln.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {}
    for ln in lines[2:]:
        cells = [c.strip() for c in ln.strip().strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return header, rows, sec


def parse_cell(text: str) -> tuple[float, float | None]:
    parts = text.replace(DAGGER, "").split("±")
    return float(parts[0]), (float(parts[1]) if len(parts) > 1 else None)


def close(a, b, rel=6e-4):
    return a == pytest.approx(b, rel=rel, abs=1e-12)


def seed_stats(model, corr, seq, metric):
    v = [value(model, corr, seq, s, metric) for s in SEEDS]
    return statistics.mean(v), statistics.stdev(v)


def seq_mean_stats(model, corr, metric):
    per_seed = [statistics.mean(value(model, corr, q, s, metric) for q in SEQUENCES) for s in SEEDS]
    return statistics.mean(per_seed), statistics.stdev(per_seed)


def test_methods_table_numbers(report, store_out):
    md = (store_out / "report/tables/methods_embedded-rendered_se3.md").read_text()
    header, rows, sec = md_table(md, "Methods")
    assert header[0] == "Model" and header[1] == "04 ATE-trans (m)" and "mean RPE-rot (deg)" in header
    assert set(rows) == set(MODELS)
    assert "Measured on embedded-rendered" in sec and "se3 alignment" in sec
    for model in MODELS:
        cells = rows[model]
        for i, seq in enumerate([*SEQUENCES, "mean"]):
            for j, m in enumerate(HEAD):
                mean, std = parse_cell(cells[NH * i + j])
                em, es = seed_stats(model, "none", seq, m) if seq != "mean" else seq_mean_stats(model, "none", m)
                assert close(mean, em) and close(std, es, rel=6e-3), (model, seq, m)


def test_degradation_tables_numbers_and_relative(report, store_out):
    for model in MODELS:
        md = (store_out / f"report/tables/degradation_{model}_embedded-rendered_se3.md").read_text()
        header, rows, _ = md_table(md, f"Degradation of {model}")
        assert list(rows) == list(CONDITIONS)  # clean first, then the paper's order
        _, rel, _ = md_table(md, "relative degradation")
        assert list(rel) == list(CONDITIONS[1:])
        for corr in CONDITIONS:
            for i, seq in enumerate([*SEQUENCES, "mean"]):
                for j, m in enumerate(HEAD):
                    cell = rows[corr][NH * i + j]
                    failed = (model, corr) == FAILED[:2] and seq in (FAILED[2], "mean")
                    if failed:
                        assert cell.startswith("failed") and "±" not in cell
                        continue
                    mean, std = parse_cell(cell)
                    em, es = seed_stats(model, corr, seq, m) if seq != "mean" else seq_mean_stats(model, corr, m)
                    assert close(mean, em) and close(std, es, rel=6e-3)
                    if corr == "none":
                        continue
                    c0 = seed_stats(model, "none", seq, m)[0] if seq != "mean" else seq_mean_stats(model, "none", m)[0]
                    r = rel[corr][NH * i + j].replace(DAGGER, "").strip()
                    assert r.endswith("%")
                    assert float(r.rstrip(" %")) == pytest.approx(100 * (em - c0) / c0, abs=0.006)


def test_failed_cell_and_footnote(report, store_out):
    md = (store_out / "report/tables/degradation_ukf-vio_embedded-rendered_se3.md").read_text()
    _, rows, sec = md_table(md, "Degradation of ukf-vio")
    blur = rows["blur"]
    assert all(c.startswith("failed [1]") for c in blur[NH:2 * NH])  # sequence 07, every metric
    assert all(c.startswith("failed") for c in blur[3 * NH:4 * NH])  # the mean over sequences cannot be a number
    assert not blur[0].startswith("failed")  # sequence 04 is fine
    assert f"[1] ukf-vio, blur, sequence 07: seed 1: {REASON}" in sec
    _, rel, relsec = md_table(md, "relative degradation")
    assert rel["blur"][NH].startswith("failed") and REASON in relsec
    csv = pd.read_csv(store_out / "report/tables/degradation_ukf-vio_embedded-rendered_se3.csv",
                      dtype={"sequence": str})
    row = csv[(csv["condition"] == "blur") & (csv["sequence"] == "07")].iloc[0]
    assert row["status"] == "failed" and REASON in row["reason"] and pd.isna(row["ate_trans_m"])
    assert pd.isna(row["rel_ate_trans_m"])


def test_csv_numbers(report, store_out):
    csv = pd.read_csv(store_out / "report/tables/degradation_stereo-vo_embedded-rendered_se3.csv",
                      dtype={"sequence": str})
    assert len(csv) == len(CONDITIONS) * (len(SEQUENCES) + 1)
    assert set(csv["status"]) == {"ok"} and set(csv["n_seeds"]) == {2}
    for r in csv.itertuples(index=False):
        for m in HEAD:
            em, es = (seed_stats("stereo-vo", r.condition, r.sequence, m) if r.sequence != "mean"
                      else seq_mean_stats("stereo-vo", r.condition, m))
            assert getattr(r, m) == pytest.approx(em, rel=1e-9)
            assert getattr(r, f"{m}_std") == pytest.approx(es, rel=1e-8)
            c0 = (seed_stats("stereo-vo", "none", r.sequence, m)[0] if r.sequence != "mean"
                  else seq_mean_stats("stereo-vo", "none", m)[0])
            assert getattr(r, f"rel_{m}") == pytest.approx((em - c0) / c0, rel=1e-9, abs=1e-12)
    m = pd.read_csv(store_out / "report/tables/methods_embedded-rendered_se3.csv", dtype={"sequence": str})
    assert set(m["model"]) == set(MODELS) and set(m["dataset"]) == {"embedded-rendered"}


def test_datasets_and_alignments_never_mixed(report, store_out):
    tables = {p.name for p in (store_out / "report/tables").iterdir()}
    assert {"methods_kitti_se3.md", "methods_embedded-rendered_sim3.md", "methods_embedded-rendered_se3.md"} <= tables
    kitti = (store_out / "report/tables/methods_kitti_se3.md").read_text()
    _, rows, sec = md_table(kitti, "Methods")
    assert list(rows) == ["stereo-vo"] and rows["stereo-vo"][0] == "99.0000"  # one seed: no ±
    assert "Measured on kitti" in sec and "embedded" not in sec
    sim3 = (store_out / "report/tables/methods_embedded-rendered_sim3.csv").read_text()
    assert "77" in sim3 and "99" not in sim3
    main = (store_out / "report/tables/methods_embedded-rendered_se3.md").read_text()
    assert "99.0000" not in main and "77.0000" not in main


def test_ablation_message_until_variants_exist(report, store_out):
    assert any("no ablation variant is stored yet" in m for m in report.messages)
    assert "no ablation variant is stored yet" in report.markdown()
    assert not any(p.name.startswith("ablation") for p in (store_out / "report/tables").iterdir())


def test_ablation_table_with_variants():
    from viobench.report import build_tables
    from viobench.tables import to_markdown

    recs = [make_record(v, "none", s, 0) for v in ("proposed", "proposed-vision-only") for s in SEQUENCES]
    recs += [make_record("stereo-vo", "none", s, 0) for s in SEQUENCES]
    tables, messages = build_tables(recs)
    abl = next(t for t in tables if t.name.startswith("ablation"))
    _, rows, _ = md_table(to_markdown(abl), "Ablation")
    assert list(rows) == ["proposed-vision-only", "proposed"]
    methods = next(t for t in tables if t.name.startswith("methods"))
    assert [r[0] for r in methods.rows] == ["proposed", "stereo-vo"]  # variants stay out of Table 1
    assert not any("ablation" in m.lower() for m in messages)


def test_tex_is_well_formed(report, store_out):
    for p in (store_out / "report/tables").glob("*.tex"):
        tex = p.read_text()
        depth = 0
        for ch in re.sub(r"\\[{}%&_#$]", "", tex):
            depth += {"{": 1, "}": -1}.get(ch, 0)
            assert depth >= 0, p
        assert depth == 0, p
        assert tex.count(r"\begin{tabular}") == tex.count(r"\end{tabular}") >= 1
        assert tex.count(r"\begin{table*}") == tex.count(r"\end{table*}")
        for line in tex.splitlines():
            if line.endswith(r"\\") and not line.startswith(r"\multirow") and "&" in line:
                assert len(re.findall(r"(?<!\\)&", line)) == 4 * NH, (p, line)  # 3 sequences + mean, NH metrics
    tex = (store_out / "report/tables/degradation_ukf-vio_embedded-rendered_se3.tex").read_text()
    assert "failed$^{1}$" in tex and r"imu\_dropout" in tex and r"$\pm$" in tex


def test_stdout_and_cli(store_out, capsys):
    import argparse

    from viobench.cli_report import add_parser

    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers(dest="command"))
    args = ap.parse_args(["report", "--results", str(store_out), "--format", "md,csv", "--model", "ukf-vio",
                          "--no-plots"])
    assert args.func(args) == 0
    captured = capsys.readouterr()
    text = captured.out
    assert "warning" not in captured.err  # a healthy store: nothing to warn about
    assert "### Methods on the clean run" in text and "Degradation of ukf-vio" in text
    assert "Degradation of stereo-vo" not in text
    files = {p.suffix for p in (store_out / "report/tables").iterdir()}
    assert files == {".md", ".csv"}  # the report folder was replaced whole: no stale .tex
    assert not list(store_out.glob(".report*"))
    with pytest.raises(ValueError, match="unknown"):
        ap.parse_args(["report", "--results", str(store_out), "--format", "html"]).func(
            ap.parse_args(["report", "--results", str(store_out), "--format", "html"]))
    with pytest.raises(ValueError, match="no records of model"):
        from viobench.report import write_report
        write_report(store_out, model="nope", plots=False)


def test_missing_cells_and_single_seed():
    from viobench.report import build_tables
    from viobench.tables import to_markdown

    recs = [make_record("m", c, s, 0) for c in ("none", "blur") for s in ("04", "07")]
    recs.append(make_record("m", "none", "10", 0))  # blur on 10 not run
    tables, _ = build_tables(recs)
    deg = next(t for t in tables if t.name.startswith("degradation"))
    _, rows, _ = md_table(to_markdown(deg), "Degradation of m")
    assert rows["blur"][2 * NH] == "-" and rows["blur"][3 * NH] == "-"  # not run, and so no mean
    assert "±" not in rows["none"][0] and close(float(rows["none"][0]), value("m", "none", "04", 0, "ate_trans_m"))


def test_no_store(tmp_path):
    from viobench.report import write_report

    with pytest.raises(ValueError, match="no results store"):
        write_report(tmp_path / "empty")
    ResultStore(tmp_path / "fresh").close()
    rep = write_report(tmp_path / "fresh")
    assert rep.tables == [] and "No records" in rep.markdown()


def test_numbers_stay_numbers():
    from viobench.tables import fmt_num, fmt_rel

    assert fmt_num(0.0046123) == "0.004612" and fmt_num(10.39704) == "10.3970" and fmt_num(np.nan) == "-"
    assert fmt_rel(0.25) == "+25.00 %" and fmt_rel(-0.001) == "-0.10 %"


def test_frame_slices_get_their_own_tables():
    """A run on frames 0:60 is a different cell from the whole sequence: it never averages with it."""
    from viobench.report import build_tables

    whole = make_record("m", "none", "04", 0)
    part = make_record("m", "none", "04", 0, frames=(0, 60), metrics={"ate_trans_m": 123.0})
    part.cell = {"key": "slice", "frames": [0, 60]}
    part.cell_hash = hashlib.sha256(b"slice").hexdigest()
    tables, _ = build_tables([whole, part])
    methods = [t for t in tables if t.name.startswith("methods")]
    assert len(methods) == 2
    from viobench.tables import to_markdown

    texts = {("frames 0:60" in to_markdown(t)): to_markdown(t) for t in methods}
    assert "123" in texts[True] and "123" not in texts[False]


def _parser():
    import argparse

    from viobench.cli_report import add_parser

    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers(dest="command"))
    return ap


def _cli(argv):
    args = _parser().parse_args(argv)
    return args, args.func(args)


def test_out_is_a_deprecated_spelling_of_results(tmp_path, capsys):
    ap = _parser()
    assert ap.parse_args(["report"]).results == "results"
    assert "deprecated" not in capsys.readouterr().err
    args = ap.parse_args(["report", "--out", str(tmp_path)])
    assert args.results == str(tmp_path)
    assert "--out is deprecated here, use --results" in capsys.readouterr().err


def test_unreadable_records_are_named_on_stderr_every_time(tmp_path, capsys):
    with ResultStore(tmp_path) as st:
        for seq in SEQUENCES:
            st.add(make_record("m", "none", seq, 0))
    bad = {seq: tmp_path / "records" / f"{make_record('m', 'none', seq, 0).cell_id}.json" for seq in ("07", "10")}
    bad["07"].write_text(bad["07"].read_text()[:100])                      # truncated
    bad["10"].write_text(bad["10"].read_text().replace('"schema_version": 1', '"schema_version": 7'))
    for run in (1, 2):  # the first report drops their rows; the second still finds and names the files
        _, rc = _cli(["report", "--results", str(tmp_path), "--no-plots", "--format", "md"])
        out, err = capsys.readouterr()
        assert rc == 0, run
        for seq, p in bad.items():
            assert err.count(str(p)) == 1, (run, seq, err)
        assert f"{bad['07']}: not valid JSON" in err and f"{bad['10']}: schema_version 7 is newer" in err
        assert "2 record file(s) could not be read and are not in the report" in err
        assert err.count("viobench: warning: unreadable record") == 2
        header, rows, _ = md_table(out, "Methods")
        assert {h.split()[0] for h in header[1:]} == {"04", "mean"}  # 07 and 10: not in the report
        assert close(float(rows["m"][0]), value("m", "none", "04", 0, "ate_trans_m"))
        readme = (tmp_path / "report" / "README.md").read_text()
        assert str(bad["07"]) in readme and str(bad["10"]) in readme


def test_ill_conditioned_ate_rot_carries_a_dagger():
    """04 is nearly a line: its se3 ATE-rot (and every mean and relative figure it enters) is marked, nothing
    else is; the note says why and gives the ratio; origin-aligned records are never marked."""
    from viobench.tables import to_csv, to_tex

    tables, _ = build_tables_of(grid_records())
    deg = next(t for t in tables if t.name == "degradation_stereo-vo_embedded-rendered_se3")
    md = to_md(deg)
    header, rows, sec = md_table(md, "Degradation of stereo-vo")
    rot = HEAD.index("ate_rot_deg")
    for corr, cells in rows.items():
        for i, col in enumerate(header[1:]):
            marked = col.endswith(" ATE-rot (deg)") and col.split()[0] in ("04", "mean")
            assert (DAGGER in cells[i]) == marked, (corr, col, cells[i])
    assert f"{DAGGER} ATE-rot after se3 alignment is an alignment artefact" in sec
    assert "04 (s2/s1 = 0.001936)" in sec and "below 0.01" in sec and "07 (" not in sec
    _, rel, relsec = md_table(md, "relative degradation")
    assert DAGGER in rel["blur"][rot] and DAGGER not in rel["blur"][NH + rot] and DAGGER in relsec
    tex = to_tex(deg)
    assert r"$^\dagger$" in tex and DAGGER not in tex
    csv = pd.read_csv(io.StringIO(to_csv(deg)), dtype={"sequence": str})
    flagged = csv.groupby("sequence")["ate_rot_deg_ill_conditioned"].all()
    assert flagged.to_dict() == {"04": True, "07": False, "10": False, "mean": True}
    for al in ("origin", "none"):
        tables, _ = build_tables_of([make_record("m", "none", s, 0, alignment=al) for s in SEQUENCES])
        assert DAGGER not in to_md(tables[0]) and tables[0].dagger_note is None


def test_records_without_conditioning_are_not_marked():
    """Records stored before the conditioning was recorded: no dagger, no error."""
    recs = [make_record("m", "none", s, 0) for s in SEQUENCES]
    for r in recs:
        del r.metrics["alignment_conditioning"]
        del r.metrics["ate_rot_origin_deg"]
    tables, _ = build_tables_of(recs)
    text = to_md(tables[0])
    assert DAGGER not in text
    _, rows, _ = md_table(text, "Methods")
    assert rows["m"][HEAD.index("ate_rot_origin_deg")] == "-"


def build_tables_of(records):
    from viobench.report import build_tables

    return build_tables(records)


def to_md(table) -> str:
    from viobench.tables import to_markdown

    return to_markdown(table)
