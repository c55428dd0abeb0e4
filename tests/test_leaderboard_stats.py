"""The leaderboard's statistics: mCE and relative mCE as ImageNet-C defines them (against hand computations and
an independent loop over the records), deterministic and order-free bootstrap intervals, ranks only for rows
with every cell, shared ranks by the paired test, and how percentages are written."""

from __future__ import annotations

import math
import random
import re

import numpy as np
import pytest

from viobench.leaderboard.build import build_boards, run_rows
from viobench.leaderboard.demo import CONDITIONS, synthetic_record, synthetic_records, toy_records
from viobench.leaderboard.stats import RESAMPLES, fmt_pct, mean_estimate, paired_p
from viobench.protocols import PROTOCOLS

SEV = (1, 2, 3, 4, 5)


def toy_store() -> list:
    """2 models x (clean + 2 corruptions x 5 severities) x sequences 04, 07, seed 0, on dataset kitti (no
    protocol: the board's grid is what the records hold). t_rel: 2 x ATE for `mine`, = ATE for stereo-vo."""
    errs: dict = {}
    for q, clean in (("04", 1.0), ("07", 3.0)):
        errs[("mine", "none", None, q, 0)] = clean
        errs[("stereo-vo", "none", None, q, 0)] = 2.0
        for s in SEV:
            errs[("mine", "blur", s, q, 0)] = 2.0 + s
            errs[("stereo-vo", "blur", s, q, 0)] = 2.0 + 2.0 * s
            errs[("mine", "imu_noise", s, q, 0)] = 4.0 * s
            errs[("stereo-vo", "imu_noise", s, q, 0)] = 2.0 + s
    return toy_records({k: {"ate_trans_m": e, "rpe_trans_m": e / 10, "t_rel_pct": e * (2.0 if k[0] == "mine" else 1.0)}
                        for k, e in errs.items()}, source="kitti")


def rows_of(board) -> dict:
    return {r.model: r for r in board.rows}


def test_mce_and_relative_mce_equal_a_hand_computation():
    (b,) = build_boards(toy_store())
    assert b.protocol is None and b.corruptions == ["blur", "imu_noise"] and b.cells_per_model == 22
    mine, ref = rows_of(b)["mine"].values, rows_of(b)["stereo-vo"].values
    # by hand: E = the mean over the two units; CE_c = sum_s E_s,c / sum_s Eref_s,c
    # blur: sum_s (2 + s) = 25, ref sum_s (2 + 2 s) = 40 -> 0.625; imu_noise: sum_s 4 s = 60, ref sum_s (2 + s) = 25
    # -> 2.4; mCE = (0.625 + 2.4) / 2 = 1.5125
    assert mine["mce"].value == pytest.approx(1.5125, rel=1e-12)
    # relative: clean E = (1 + 3) / 2 = 2, ref 2. blur: sum_s (2 + s - 2) = 15 / sum_s (2 s) = 30 -> 0.5;
    # imu_noise: sum_s (4 s - 2) = 50 / sum_s s = 15 -> 10/3; relative mCE = (0.5 + 10/3) / 2 = 23/12
    assert mine["rmce"].value == pytest.approx(23 / 12, rel=1e-12)
    # t_rel (2 x ATE for mine): blur 50/40, imu_noise 120/25 -> 3.025; relative: 30/30 and 100/15 -> 23/6
    assert mine["mce_t_rel"].value == pytest.approx(3.025, rel=1e-12)
    assert mine["rmce_t_rel"].value == pytest.approx(23 / 6, rel=1e-12)
    # not the mean of per-severity ratios (which would give blur 0.645 and another mCE)
    per_severity = np.mean([np.mean([(2 + s) / (2 + 2 * s) for s in SEV]), np.mean([4 * s / (2 + s) for s in SEV])])
    assert not math.isclose(mine["mce"].value, per_severity, rel_tol=1e-3)
    for k in ("mce", "rmce", "mce_t_rel", "rmce_t_rel"):
        assert ref[k].value == pytest.approx(1.0) and ref[k].text == "100.0"
    assert (mine["mce"].text, mine["rmce"].text, mine["mce_t_rel"].text, mine["rmce_t_rel"].text) == \
        ("151.2", "191.7", "302.5", "383.3")
    # the intervals resample the sequences (here 2 sequences of one seed each, so the (sequence, seed) units):
    # mCE does not depend on the clean runs, whose units differ, so it has no spread; the relative mCE ranges
    # from both units = 04 (clean 1: (20/30 + 55/15) / 2 = 13/6) to both = 07 (clean 3: (10/30 + 45/15) / 2 =
    # 5/3), each drawn with probability 1/4
    assert (mine["mce"].lo, mine["mce"].hi) == pytest.approx((1.5125, 1.5125))
    assert (mine["rmce"].lo, mine["rmce"].hi) == pytest.approx((5 / 3, 13 / 6))
    assert mine["rmce"].interval == "[166.7, 216.7]"
    assert not any("one term" in line for line in b.caption())
    assert any("sum over c's severities" in line for line in b.caption())


def test_a_corruption_the_reference_failed_under_is_left_out_of_every_mce():
    """ImageNet-C's CE_c needs the reference's error under c: where the reference failed a run, CE_c is undefined,
    so the board's mCE is the mean over the other corruptions (for every row), named in the caption."""
    recs = toy_store()
    recs += [synthetic_record("mine", "fog", q, 0, {"ate_trans_m": 9.0, "t_rel_pct": 9.0}, severity=s,
                              source="kitti") for q in ("04", "07") for s in SEV]
    recs += [synthetic_record("stereo-vo", "fog", q, 0, {"ate_trans_m": 3.0, "t_rel_pct": 3.0}, severity=s,
                              source="kitti") for q in ("04", "07") for s in SEV if (q, s) != ("07", 4)]
    recs.append(synthetic_record("stereo-vo", "fog", "07", 0, severity=4, source="kitti", fail="lost track"))
    (b,) = build_boards(recs)
    assert sorted(b.corruptions) == ["blur", "fog", "imu_noise"] and b.ref_failed == ["fog"]
    mine, ref = rows_of(b)["mine"].values, rows_of(b)["stereo-vo"].values
    # as in the hand computation above, over blur and imu_noise only: fog (9 against 3, CE 3) would change it
    assert mine["mce"].value == pytest.approx(1.5125, rel=1e-12)
    assert mine["rmce"].value == pytest.approx(23 / 12, rel=1e-12)
    assert mine["mce_t_rel"].value == pytest.approx(3.025, rel=1e-12)
    assert ref["mce"].text == "100.0" and ref["rmce"].text == "100.0"
    assert any(line.startswith("Every mCE leaves out fog: stereo-vo failed") for line in b.caption())
    assert not any("Relative mCE leaves out" in line and "fog" in line for line in b.caption())
    # a reference that failed under every corruption leaves no mCE
    recs = [r for r in recs if not (r.model["name"] == "stereo-vo" and r.corruption["spec"] != "none"
                                    and r.cell["sequence"] == "07" and r.corruption["severity"] == 4)]
    recs += [synthetic_record("stereo-vo", c, "07", 0, severity=4, source="kitti", fail="lost track")
             for c in ("blur", "fog", "imu_noise")]
    (b,) = build_boards(recs)
    assert b.reference_model is None and rows_of(b)["mine"].values["mce"].text == "-"
    assert any(line.startswith("mCE: not computed") for line in b.caption())


def test_a_reference_at_its_clean_error_but_for_rounding_does_not_grow():
    """A reference whose error under a corruption equals its clean error but for the last bits (stereo-vo under
    an IMU fault) is left out of the relative mCE instead of dividing by rounding noise."""
    recs = [r for r in toy_store() if not (r.model["name"] == "stereo-vo" and r.corruption["spec"] == "imu_noise")]
    recs += [synthetic_record("stereo-vo", "imu_noise", q, 0, {"ate_trans_m": 2.0 * (1 + 2e-15), "t_rel_pct": 2.0},
                              severity=s, source="kitti") for q in ("04", "07") for s in SEV]
    (b,) = build_boards(recs)
    assert rows_of(b)["mine"].values["rmce"].value == pytest.approx(0.5, rel=1e-12)  # blur alone (see above)
    assert any(line.startswith("Relative mCE leaves out imu_noise (ATE-trans)") for line in b.caption())


def oracle_mce(records, model: str, ref: str, relative: bool) -> float:
    """ImageNet-C's (relative) mCE by a plain loop over the records of a complete grid."""
    mean: dict = {}
    for r in records:
        mean.setdefault((r.model["name"], r.corruption["spec"], r.corruption["severity"]), []).append(
            r.metrics["ate_trans_m"])
    mean = {k: float(np.mean(v)) for k, v in mean.items()}
    ces = []
    for c in sorted({k[1] for k in mean} - {"none"}):
        sevs = sorted({k[2] for k in mean if k[1] == c}, key=str)
        num = sum(mean[(model, c, s)] - (mean[(model, "none", None)] if relative else 0) for s in sevs)
        den = sum(mean[(ref, c, s)] - (mean[(ref, "none", None)] if relative else 0) for s in sevs)
        ces.append(num / den)
    return float(np.mean(ces))


def full_store(models=("stereo-vo", "mine")) -> list:
    """Every cell of protocol `full` (severity 3 stored as None, as the runner stores it), made-up errors."""
    errs = {}
    p = PROTOCOLS["full"]
    for mi, m in enumerate(models):
        for ci, (c, sev) in enumerate(p.conditions()):
            for qi, q in enumerate(p.sequences):
                for s in p.seeds:
                    e = (1 + qi) * (1 + 0.1 * s + 0.03 * mi * s) * (1 + 0.1 * ci * (1 + mi)) * (1 + 0.5 * mi)
                    errs[(m, c, sev, q, s)] = {"ate_trans_m": e, "t_rel_pct": e / 2, "rpe_trans_m": e / 10}
    return toy_records(errs)


def test_full_protocol_mce_sums_five_severities_and_paper_has_its_own_board():
    recs = full_store()
    boards = build_boards(recs)
    assert [b.protocol.name for b in boards] == ["paper", "full"]  # a record at the paper's level is in both
    paper, full = boards
    assert full.cells_per_model == 279 and paper.cells_per_model == 63
    mine = rows_of(full)["mine"].values
    assert mine["cells"].text == "279 of 279" and rows_of(paper)["mine"].values["cells"].text == "63 of 63"
    assert mine["mce"].value == pytest.approx(oracle_mce(recs, "mine", "stereo-vo", False), rel=1e-12)
    assert mine["rmce"].value == pytest.approx(oracle_mce(recs, "mine", "stereo-vo", True), rel=1e-12)
    paper_recs = [r for r in recs if r.corruption["severity"] is None]
    assert rows_of(paper)["mine"].values["mce"].value == pytest.approx(
        oracle_mce(paper_recs, "mine", "stereo-vo", False), rel=1e-12)
    assert any("each sum has one term" in line for line in paper.caption())
    assert not any("each sum has one term" in line for line in full.caption())
    assert "mean over its 5 severities" in next(c.help for c in full.columns if c.key == "ate:blur")


def test_only_paper_records_make_no_full_board():
    boards = build_boards(synthetic_records(("stereo-vo",), CONDITIONS, ("04", "07", "10"), seeds=(0, 1, 2)))
    assert [b.protocol.name for b in boards] == ["paper"]


def board_numbers(boards) -> list:
    return [(b.title, [(r.model, r.rank, r.tied, r.p_above,
                        {k: (v.state, v.value, v.lo, v.hi, v.text, v.interval) for k, v in r.values.items()})
                       for r in b.rows], b.notes) for b in boards]


def test_bootstrap_intervals_are_deterministic_and_reorder_invariant():
    recs = synthetic_records(("stereo-vo", "ukf-vio"), CONDITIONS, ("04", "07", "10"), seeds=(0, 1, 2))
    first = board_numbers(build_boards(recs))
    assert board_numbers(build_boards(recs)) == first
    shuffled = list(recs)
    random.Random(7).shuffle(shuffled)   # a fixed, arbitrary order
    assert board_numbers(build_boards(shuffled)) == first
    assert board_numbers(build_boards(list(reversed(recs)))) == first
    # the interval is the documented one, computed here by a plain loop: from default_rng(0), first the
    # (2000, 3) sequence draws, then the (2000, 3, 3) seed draws within each drawn sequence; each resample's
    # figure is the mean of its 9 (sequence, seed) values; the 2.5th and 97.5th percentiles of the 2000
    (b,) = build_boards(recs)
    v = rows_of(b)["ukf-vio"].values["clean_ate"]
    seqs, seeds = ("04", "07", "10"), (0, 1, 2)
    value = {(q, s): next(r.metrics["ate_trans_m"] for r in recs if r.model["name"] == "ukf-vio"
                          and r.corruption["spec"] == "none" and r.dataset["sequence"] == q
                          and r.corruption["seed"] == s) for q in seqs for s in seeds}
    rng = np.random.default_rng(0)
    seq_draws = rng.integers(0, 3, size=(RESAMPLES, 3))
    seed_draws = rng.integers(0, 3, size=(RESAMPLES, 3, 3))
    figures = []
    for k in range(RESAMPLES):
        drawn = [value[(seqs[seq_draws[k, i]], seeds[seed_draws[k, i, j]])] for i in range(3) for j in range(3)]
        figures.append(sum(drawn) / len(drawn))
    lo, hi = np.percentile(figures, [2.5, 97.5])
    units = np.array([value[(q, s)] for q in seqs for s in seeds])
    assert v.value == pytest.approx(units.mean(), rel=1e-12)
    assert (v.lo, v.hi) == pytest.approx((lo, hi), rel=1e-12)
    assert lo < v.value < hi
    e = mean_estimate(units, clusters=3)
    assert (e.lo, e.hi, e.n_units) == (v.lo, v.hi, 9)
    # without clusters: the plain bootstrap of the 9 units as independent draws (the documented default)
    plain = units[np.random.default_rng(0).integers(0, 9, size=(RESAMPLES, 9))].mean(axis=1)
    e = mean_estimate(units)
    assert (e.lo, e.hi) == pytest.approx(tuple(np.percentile(plain, [2.5, 97.5])), rel=1e-12)


def test_clean_seeds_that_are_copies_do_not_narrow_the_interval():
    """A clean run draws no random number, so its 3 seeds are one run three times: they carry no more
    information than one, and the interval of a clean figure must be that of its 3 sequences."""
    errs = {}
    for c, _ in PROTOCOLS["paper"].conditions():
        for q, clean in (("04", 1.0), ("07", 2.0), ("10", 4.0)):
            for s in (0, 1, 2):
                e = clean if c == "none" else clean * (2.0 + 0.1 * s)   # corrupted runs differ by seed
                errs[("m", c, None, q, s)] = {"ate_trans_m": e, "t_rel_pct": e, "rpe_trans_m": e / 10}
    (b,) = build_boards(toy_records(errs))
    v = rows_of(b)["m"].values["clean_ate"]
    assert v.value == pytest.approx(7 / 3)
    # by hand: a resample draws 3 sequences; all three are the same one with probability 1/27 = 3.7 % > 2.5 %,
    # so the 2.5th and 97.5th percentiles are the smallest and the largest sequence's clean error, 1 and 4
    assert (v.lo, v.hi) == (1.0, 4.0) and v.interval == "[1.0000, 4.0000]"
    # the same as a bootstrap over the 3 sequences alone; the 9 copies as independent units would be narrower
    three = mean_estimate(np.array([1.0, 2.0, 4.0]))
    assert (three.lo, three.hi) == (v.lo, v.hi)
    copies = np.repeat([1.0, 2.0, 4.0], 3)
    lo9, hi9 = np.percentile(copies[np.random.default_rng(0).integers(0, 9, size=(RESAMPLES, 9))].mean(axis=1),
                             [2.5, 97.5])
    assert v.lo < lo9 and hi9 < v.hi


def test_a_model_with_half_its_cells_missing_is_listed_unranked_with_n_of_m(tmp_path):
    from viobench.leaderboard.site import write_leaderboard
    from viobench.store import ResultStore

    recs = synthetic_records(("stereo-vo", "ukf-vio", "imu-only"), CONDITIONS, ("04", "07", "10"), seeds=(0, 1, 2))
    half = [r for r in recs if r.model["name"] == "ukf-vio"][::2]   # 32 of its 63 cells
    keep = [r for r in recs if r.model["name"] != "ukf-vio"] + half
    (b,) = build_boards(keep)
    row = rows_of(b)["ukf-vio"]
    assert row.rank is None and row.values["rank"].text == "-" and row.values["cells"].text == "32 of 63"
    assert [(r.model, r.rank) for r in b.rows] == [("stereo-vo", 1), ("imu-only", 2), ("ukf-vio", None)]
    assert rows_of(b)["imu-only"].p_above is not None   # tested against stereo-vo, not against ukf-vio
    with ResultStore(tmp_path / "store") as st:
        for r in keep:
            st.add(r)
    site = write_leaderboard([tmp_path / "store"], tmp_path / "out", plots=False)
    md = site.markdown.read_text(encoding="utf-8")
    assert re.search(r"^\| - \| ukf-vio \| 32 of 63 \|", md, re.M)
    page = site.html.read_text(encoding="utf-8")
    assert re.search(r'<tr class="measured unranked" data-model="ukf-vio"[^>]*>.*?>32 of 63<', page)


def paired_store(scale: dict[str, float], wobble: dict[str, float] | None = None) -> list:
    """Every `paper` cell for each model; a model's error is its scale times a per-cell pattern, times
    (1 +- its wobble), the sign alternating over the 9 (sequence, seed) units."""
    errs = {}
    for c, _ in PROTOCOLS["paper"].conditions():
        for qi, q in enumerate(("04", "07", "10")):
            for s in (0, 1, 2):
                base = (1 + qi) * (1 + 0.2 * s) * (1 + 0.1 * CONDITIONS.index(c))
                for m, k in scale.items():
                    e = k * base * (1 + (wobble or {}).get(m, 0.0) * (-1) ** (3 * qi + s))
                    errs[(m, c, None, q, s)] = {"ate_trans_m": e, "t_rel_pct": e, "rpe_trans_m": e / 10}
    return toy_records(errs)


def test_identical_models_share_a_rank_and_clearly_different_ones_do_not():
    (b,) = build_boards(paired_store({"a-model": 1.0, "b-model": 1.0, "c-model": 1.5}))
    got = [(r.model, r.rank, r.values["rank"].text, r.p_above) for r in b.rows]
    assert got == [("a-model", 1, "1", None), ("b-model", 1, "=1", 1.0), ("c-model", 3, "3", 2 / 512)]
    # 2 / 512: the exact two-sided Wilcoxon p of 9 differences of one sign, the smallest there is with 9 units
    assert rows_of(b)["c-model"].values["p_above"].text == "0.004"
    # 5 % higher in 5 units, 5 % lower in 4: its mean is higher, the difference is not significant
    (b,) = build_boards(paired_store({"a-model": 1.0, "d-model": 1.0}, wobble={"d-model": 0.05}))
    assert [(r.model, r.values["rank"].text) for r in b.rows] == [("a-model", "1"), ("d-model", "=1")]
    assert rows_of(b)["d-model"].p_above > 0.05


def test_paired_p_is_the_exact_wilcoxon():
    assert paired_p(np.zeros(9), np.arange(1, 10)) == pytest.approx(2 / 512)
    assert paired_p(np.ones(9), np.ones(9)) == 1.0
    # 1, -2, 3, -4, 5: W+ = 9 of 15; P(W+ >= 9) = 12/32 under H0, two-sided 0.8125 (enumerated by hand)
    assert paired_p(np.zeros(5), np.array([1.0, -2.0, 3.0, -4.0, 5.0])) == pytest.approx(0.8125)


def test_percentages_have_one_decimal_and_an_out_of_range_mark():
    assert [fmt_pct(x) for x in (0.12345, 1.0, 9.9994, 10.0, 10.0001, 1039.1125, -0.5, -10.5)] == \
        ["12.3", "100.0", "999.9", "1000.0", "> 1000 %", "> 1000 %", "-50.0", "< -1000 %"]
    # on a board: a model 1000 x the reference shows "> 1000 %", its full value still sorts
    (b,) = build_boards(paired_store({"stereo-vo": 1.0, "huge": 1000.0}))
    v = rows_of(b)["huge"].values["mce"]
    assert v.text == "> 1000 %" and v.value == pytest.approx(1000.0) and v.interval == "[> 1000 %, > 1000 %]"
    for r in b.rows:
        for k in ("mce", "rmce", "mce_t_rel", "rmce_t_rel", "rel_mean", "rel_worst"):
            assert re.fullmatch(r"-?\d+\.\d|> 1000 %|< -1000 %", r.values[k].text), (r.model, k, r.values[k].text)


def test_ill_conditioned_ate_rot_is_marked_and_old_records_are_not():
    a = synthetic_record("m", "none", "04", 0, {"ate_trans_m": 1.0, "ate_rot_deg": 2.0})
    b = synthetic_record("m", "none", "07", 0, {"ate_trans_m": 1.0, "ate_rot_deg": 3.0})
    a.metrics["alignment_conditioning"] = {"alignment": "se3", "singular_values_m": [10.0, 0.001, 0.0],
                                           "ratio": 1e-4, "threshold": 0.01, "ill_conditioned": True}
    (board,) = build_boards([a, b])
    rot = {row["sequence"].text: row["ate_rot_deg"].text for row in run_rows(board)}
    assert rot == {"04": "2.0000 \u2020", "07": "3.0000"}
    assert any("ill-conditioned" in n for n in board.notes)
    (board,) = build_boards([b])
    assert not any("ill-conditioned" in n for n in board.notes)


def test_published_entries_rank_only_complete_rows_and_write_readable_percentages():
    from viobench.leaderboard.records import load_sources

    boards = build_boards(load_sources().records)
    assert boards
    for b in boards:
        for r in b.rows:
            assert (r.rank is not None) <= (r.cells == b.cells_per_model), r.model
            assert r.values["cells"].text == f"{r.cells} of {b.cells_per_model}"
            for k in ("mce", "rmce", "mce_t_rel", "rmce_t_rel", "rel_mean", "rel_worst"):
                assert re.fullmatch(r"-?\d+\.\d|> 1000 %|< -1000 %|-|failed", r.values[k].text), (r.model, k)
