"""The ablation table over training seeds: cells against numpy, the spread mark against scipy's exact
Mann-Whitney test, and its place in the report (the seeded runs stay out of every other table)."""

from __future__ import annotations


import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from tests.test_report import SEQUENCES, make_record, md_table, parse_cell
from viobench.ablation_table import MARK, exceeds_spread
from viobench.labels import model_label
from viobench.report import ABLATION, build_tables
from viobench.tables import to_markdown

VARIANT_OFFSET = {"proposed": 0.0, "proposed-vision-only": 0.5, "proposed-standard-fusion": 0.004}


def seeded(model: str, corruption: str, seq: str, seed: int, k: int):
    """A record of training seed `k` with a known ATE-trans: 1 + variant offset + 0.01 k + 0.1 seq index."""
    ate = 1.0 + VARIANT_OFFSET[model] + 0.01 * k + 0.1 * SEQUENCES.index(seq) + 0.001 * seed
    r = make_record(f"{model}", corruption, seq, seed, metrics={"ate_trans_m": ate})
    r.model["config"] = {"train_seed": k}
    r.cell_hash = f"{r.cell_hash[:-4]}{k:04d}"
    return r


def seeded_records(conditions=("none",), cseeds=(0,)):
    return [seeded(m, c, q, s, k) for m in VARIANT_OFFSET for c in conditions for q in SEQUENCES for s in cseeds
            for k in range(3)]


def test_label_names_the_training_seed():
    assert model_label({"name": "proposed", "config": {}}) == "proposed"
    assert model_label({"name": "proposed", "config": {"train_seed": 2}}) == "proposed.seed2"


def test_exceeds_spread_is_the_exact_mann_whitney_level():
    """For 3 vs 3 distinct values, disjoint ranges are exactly the two-sided exact U-test's p <= 0.1."""
    rng = np.random.default_rng(0)
    for _ in range(300):
        a, b = rng.normal(0, 1, 3), rng.normal(rng.uniform(0, 3), 1, 3)
        p = mannwhitneyu(a, b, alternative="two-sided", method="exact").pvalue
        assert exceeds_spread(a, b) == (p <= 0.1 + 1e-12)
    assert not exceeds_spread([1.0], [2.0, 3.0])  # one seed: no spread to compare with


def test_seeded_table_cells_and_marks():
    tables, _ = build_tables(seeded_records(("none", "all"), (0, 1)))
    names = [t.name for t in tables]
    assert [n for n in names if n.startswith("ablation-seeds")] == [
        "ablation-seeds_none_embedded-rendered_se3", "ablation-seeds_all_embedded-rendered_se3"]
    assert not any(n.startswith(("methods", "degradation")) for n in names)  # the seeded runs stay out
    t = tables[names.index("ablation-seeds_none_embedded-rendered_se3")]
    heads, rows, _ = md_table(to_markdown(t), "Ablation over training seeds (clean")
    assert list(rows) == [v for v in ABLATION if v in VARIANT_OFFSET]
    col = heads.index("mean ATE-trans (m)") - 1
    for v, off in VARIANT_OFFSET.items():
        per_seed = [np.mean([1 + off + 0.01 * k + 0.1 * i + 0.0005 for i in range(len(SEQUENCES))]) for k in range(3)]
        mean, std = parse_cell(rows[v][col].replace(MARK, "").strip())
        assert mean == pytest.approx(np.mean(per_seed), rel=1e-4)
        assert std == pytest.approx(np.std(per_seed, ddof=1), rel=1e-3)
    # vision-only is 0.5 m worse at every seed: marked; standard fusion's 4 mm lies inside the 1 cm seed spread
    assert rows["proposed-vision-only"][col].endswith(MARK)
    assert not rows["proposed-standard-fusion"][col].endswith(MARK)
    assert not rows["proposed"][col].endswith(MARK)
    data = t.data.set_index(["variant", "sequence"])
    assert bool(data.loc[("proposed-vision-only", "mean"), "ate_trans_m_exceeds_spread"])
    assert data.loc[("proposed", "04"), "n_train_seeds"] == 3


def test_seeded_runs_beside_other_models_and_a_missing_seed():
    recs = [r for r in seeded_records() if not (r.model["name"] == "proposed-vision-only"
                                                and r.model["config"]["train_seed"] == 2 and r.dataset["sequence"] == "07")]
    recs += [make_record(m, "none", q, 0) for m in ("proposed", "stereo-vo") for q in SEQUENCES]
    tables, _ = build_tables(recs)
    methods = next(t for t in tables if t.name.startswith("methods"))
    assert [r[0] for r in methods.rows] == ["proposed", "stereo-vo"]  # shipped proposed, not its seeds
    t = next(t for t in tables if t.name.startswith("ablation-seeds"))
    heads, rows, _ = md_table(to_markdown(t), "Ablation over training seeds")
    assert rows["proposed-vision-only"][heads.index("07 ATE-trans (m)") - 1].endswith("(n=2) *")
    assert "(n=2)" in rows["proposed-vision-only"][heads.index("mean ATE-trans (m)") - 1]


def test_failed_seeded_run_is_a_footnote():
    recs = seeded_records()
    bad = make_record("proposed-vision-only", "none", "04", 0, failed="weights checksum mismatch")
    bad.model["config"] = {"train_seed": 1}
    recs = [r for r in recs if not (r.model["name"] == "proposed-vision-only" and r.model["config"]["train_seed"] == 1
                                    and r.dataset["sequence"] == "04")] + [bad]
    t = next(t for t in build_tables(recs)[0] if t.name.startswith("ablation-seeds"))
    text = to_markdown(t)
    assert "failed [1]" in text and "training seed 1, 04, seed 0: weights checksum mismatch" in text


def test_leaderboard_keeps_training_seeds_apart():
    from viobench.leaderboard.build import build_board

    board = build_board([r for r in seeded_records() if r.model["name"] == "proposed"])
    assert sorted(r.model for r in board.rows) == ["proposed.seed0", "proposed.seed1", "proposed.seed2"]


@pytest.mark.parametrize("text", ["", "a", "-1", "0,x"])
def test_ablation_seeds_option_refuses_bad_input(text):
    from viobench.cli_train import _int_list

    with pytest.raises(ValueError, match="--seeds takes comma-separated non-negative integers"):
        _int_list(text, "--seeds")


def test_train_seed_weights_lookup(tmp_path, monkeypatch):
    from viobench.baselines.learned import WeightsNotFound, find_weights, install_weights, weights_name

    monkeypatch.setenv("VIOBENCH_WEIGHTS", str(tmp_path / "w"))
    assert weights_name("proposed", 1) == "proposed.seed1.pt"
    with pytest.raises(ValueError, match="train_seed"):
        weights_name("proposed", -1)
    with pytest.raises(WeightsNotFound, match=r"viobench ablation --seeds 4"):
        find_weights("proposed", train_seed=4)
    src = tmp_path / "run" / "proposed.pt"
    src.parent.mkdir()
    src.write_bytes(b"w")
    (src.parent / "proposed.json").write_text("{}")
    dst = install_weights(src, "proposed", train_seed=4)
    assert dst.name == "proposed.seed4.pt" and (dst.parent / "proposed.seed4.json").is_file()
    assert find_weights("proposed", train_seed=4) == dst
    with pytest.raises(ValueError, match="not both"):
        find_weights("proposed", weights=str(dst), train_seed=4)


def test_ablation_command_runs_every_training_seed(tmp_path, monkeypatch):
    """`viobench ablation` on kitti_mini with installed weights of two training seeds: no training, every
    variant x seed run with its own weights, and the report's seeded table."""
    torch = pytest.importorskip("torch")
    from tests.test_proposed_runtime import MINI, RAW, TINY
    from viobench.baselines import training as T
    from viobench.cli import main
    from viobench.data.cache import sha256_file
    from viobench.store import ResultStore

    w = tmp_path / "weights"
    monkeypatch.setenv("VIOBENCH_WEIGHTS", str(w))
    w.mkdir()
    for k in (0, 1):
        for m in ABLATION:
            torch.manual_seed(k)
            T.save_weights(T.build_network(m, TINY), w / f"{m}.seed{k}.pt", m, {"name": "ablation", "seed": k})
    out = tmp_path / "res"
    rc = main(["ablation", "--seeds", "0,1", "--dataset", "kitti", "--root", str(MINI), "--raw-root", str(RAW),
               "--sequences", "06", "--frames", "0:8", "--out", str(out), "--quiet"])
    assert rc == 0
    recs = list(ResultStore(out).records())
    assert sorted((r.model["name"], r.model["config"]["train_seed"]) for r in recs) == sorted(
        (m, k) for m in ABLATION for k in (0, 1))
    for r in recs:
        assert r.diagnostics["weights_train_seed"] == r.model["config"]["train_seed"]
        assert r.diagnostics["weights_sha256"] == sha256_file(w / f"{r.model['name']}.seed{r.model['config']['train_seed']}.pt")
    text = (out / "report" / "README.md").read_text()
    assert "Ablation over training seeds (clean run" in text and "over training seeds 0, 1" in text
