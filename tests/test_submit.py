"""`viobench submit`: validation per file and line, zero error for the ground truth, atomicity of the store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from viobench.data import embedded
from viobench.leaderboard.records import is_submitted, load_sources, validate_schema
from viobench.leaderboard.submit import SubmissionError, check_submission, submit

SEQ = "04"
N04 = 271


def run_cli(argv):
    import viobench.cli as cli

    if "viobench.cli_leaderboard" not in cli.PLUGGED_COMMANDS:
        cli.PLUGGED_COMMANDS = tuple(cli.PLUGGED_COMMANDS) + ("viobench.cli_leaderboard",)
    return cli.main(argv)


def gt_lines(seq: str = SEQ) -> list[str]:
    return embedded.member(f"poses/{seq}.txt").decode().splitlines()


def meta(**over) -> dict:
    m = {"name": "gt-oracle", "authors": ["A. Tester"], "url": "https://example.org/oracle",
         "description": "the ground truth itself", "dataset": "embedded-rendered",
         "corruption": {"seeds": [0], "severity": "paper"}, "parameters": 0, "ms_per_frame": 0.5}
    m.update(over)
    return m


def make_submission(tmp: Path, conditions=("none", "blur"), seqs=(SEQ,), m: dict | None = None) -> tuple[Path, Path]:
    traj = tmp / "traj"
    for c in conditions:
        (traj / c).mkdir(parents=True, exist_ok=True)
        for s in seqs:
            (traj / c / f"{s}.txt").write_text("\n".join(gt_lines(s)) + "\n", encoding="utf-8")
    mp = tmp / "meta.json"
    mp.write_text(json.dumps(m or meta()), encoding="utf-8")
    return traj, mp


def snapshot(folder: Path) -> dict[str, bytes]:
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_ground_truth_scores_zero_and_is_stored_as_submitted(tmp_path):
    traj, mp = make_submission(tmp_path)
    store = tmp_path / "store"
    recs = submit("gt-oracle", traj, mp, store)
    assert len(recs) == 2
    for r in recs:
        for k in ("ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct", "r_rel_deg_per_100m"):
            assert r.metrics[k] == pytest.approx(0.0, abs=1e-6), k
        assert r.model["source"] == "submitted" and r.status["provenance"] == "submitted"
        assert r.model["submission"]["authors"] == ["A. Tester"]
        assert r.dataset["source"] == "embedded-rendered" and r.dataset["n_frames"] == N04
        assert r.timing["ms_per_frame"] == 0.5
        validate_schema(r.to_dict())
        assert (store / r.files["kitti"]).read_bytes() == (traj / r.corruption["spec"] / f"{SEQ}.txt").read_bytes()
    loaded = load_sources([store])
    assert len(loaded.records) == 2 and all(is_submitted(r) for r in loaded.records)
    # the same metrics as the runner: a perturbed trajectory scores its perturbation
    rows = np.array([[float(x) for x in ln.split()] for ln in gt_lines()])
    rows[:, 3] += 0.5  # a constant x offset: removed by se3 alignment
    d = tmp_path / "shifted"
    (d / "traj" / "none").mkdir(parents=True)
    np.savetxt(d / "traj" / "none" / f"{SEQ}.txt", rows, fmt="%.9e")
    (d / "meta.json").write_text(json.dumps(meta(name="shifted")), encoding="utf-8")
    (r,) = submit("shifted", d / "traj", d / "meta.json", store)
    assert r.metrics["ate_trans_m"] == pytest.approx(0.0, abs=1e-6)


def test_leaderboard_shows_a_submission_marked(tmp_path):
    from viobench.leaderboard.site import write_leaderboard

    traj, mp = make_submission(tmp_path)
    store = tmp_path / "store"
    submit(None, traj, mp, store)
    site = write_leaderboard([store], tmp_path / "out", plots=False)
    (b,) = site.boards
    (row,) = b.rows
    assert row.provenance == "submitted" and row.info.startswith("A. Tester")
    html = site.html.read_text(encoding="utf-8")
    assert 'data-provenance="submitted"' in html and "submitted</span>" in html
    assert "(submitted)" in site.markdown.read_text(encoding="utf-8")


def _bad(tmp_path, edit) -> tuple[SubmissionError, dict, dict]:
    """Submit a good submission, then a bad one into the same store; the error and the store before/after."""
    traj, mp = make_submission(tmp_path / "good")
    store = tmp_path / "store"
    submit("gt-oracle", traj, mp, store)
    before = snapshot(store)
    btraj, bmp = make_submission(tmp_path / "bad", m=meta(name="other"))
    edit(btraj, bmp)
    with pytest.raises(SubmissionError) as e:
        submit("other", btraj, bmp, store)
    return e.value, before, snapshot(store)


def _rewrite(path: Path, fn) -> None:
    lines = path.read_text(encoding="utf-8").splitlines()
    path.write_text("\n".join(fn(lines)) + "\n", encoding="utf-8")


def test_wrong_row_count_names_the_file_and_changes_nothing(tmp_path):
    err, before, after = _bad(tmp_path, lambda t, m: _rewrite(t / "blur" / f"{SEQ}.txt", lambda ls: ls[:-3]))
    assert after == before
    msg = str(err)
    assert str(Path("bad") / "traj" / "blur" / f"{SEQ}.txt") in msg
    assert f"268 poses (expected {N04} rows" in msg and "nothing was written" in msg


def test_nan_names_the_file_and_line(tmp_path):
    def edit(t, m):
        _rewrite(t / "none" / f"{SEQ}.txt", lambda ls: ls[:9] + [" ".join(["nan"] + ls[9].split()[1:])] + ls[10:])

    err, before, after = _bad(tmp_path, edit)
    assert after == before
    (p,) = err.problems
    assert p.startswith(str(tmp_path / "bad" / "traj" / "none" / f"{SEQ}.txt") + ", line 10:") and "non-finite" in p


def test_non_rotation_names_the_file_and_line(tmp_path):
    def edit(t, m):
        def scale(ls):
            v = [float(x) for x in ls[41].split()]
            v[0] *= 1.5  # R[0, 0]: no longer orthonormal
            return ls[:41] + [" ".join(f"{x:.9e}" for x in v)] + ls[42:]
        _rewrite(t / "blur" / f"{SEQ}.txt", scale)

    err, before, after = _bad(tmp_path, edit)
    assert after == before
    (p,) = err.problems
    assert f"blur/{SEQ}.txt, line 42:" in p and "not orthonormal" in p


def test_twelve_numbers_a_row(tmp_path):
    err, before, after = _bad(tmp_path, lambda t, m: _rewrite(t / "none" / f"{SEQ}.txt",
                                                               lambda ls: ls[:2] + [ls[2] + " 1.0"] + ls[3:]))
    assert after == before and "line 3: expected 12 numbers" in str(err)


def test_bad_layout_and_metadata_are_all_reported(tmp_path):
    traj, mp = make_submission(tmp_path, conditions=("none", "blur", "fog"))
    (traj / "blur" / f"{SEQ}.txt").unlink()
    (traj / "none" / "99.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n", encoding="utf-8")
    (traj / "none" / "notes.md").write_text("hi", encoding="utf-8")
    store = tmp_path / "store"
    with pytest.raises(SubmissionError) as e:
        check_submission("gt-oracle", traj, mp, store)
    msg = str(e.value)
    assert f"{traj / 'fog'}: not a corruption string" in msg
    assert f"{traj / 'none' / '99.txt'}: '99' is not a sequence" in msg
    assert f"{traj / 'none' / 'notes.md'}: unexpected" in msg
    assert f"{traj / 'blur' / (SEQ + '.txt')}: missing" in msg
    assert not store.exists()
    m = meta()
    del m["authors"]
    m["dataset"] = "mars"
    m["colour"] = "blue"
    mp.write_text(json.dumps(m), encoding="utf-8")
    with pytest.raises(SubmissionError) as e:
        check_submission("gt-oracle", traj, mp)
    msg = str(e.value)
    assert str(mp) in msg and "'authors' is a required property" in msg and "dataset" in msg and "colour" in msg
    mp.write_text("{\n  \"name\": oops\n}", encoding="utf-8")
    with pytest.raises(SubmissionError, match=r"meta.json, line 2: not valid JSON"):
        check_submission("gt-oracle", traj, mp)


def test_names_must_agree_and_not_shadow_a_model(tmp_path):
    traj, mp = make_submission(tmp_path)
    with pytest.raises(SubmissionError, match="they must agree"):
        check_submission("another", traj, mp)
    mp.write_text(json.dumps(meta(name="stereo-vo")), encoding="utf-8")
    with pytest.raises(SubmissionError, match="registered in viobench"):
        check_submission("stereo-vo", traj, mp)


def test_resubmission_needs_replace(tmp_path):
    traj, mp = make_submission(tmp_path)
    store = tmp_path / "store"
    submit("gt-oracle", traj, mp, store)
    before = snapshot(store)
    with pytest.raises(SubmissionError, match="already stored"):
        submit("gt-oracle", traj, mp, store)
    assert snapshot(store) == before
    recs = submit("gt-oracle", traj, mp, store, replace=True)
    assert len(load_sources([store]).records) == len(recs) == 2


def test_several_seeds_use_seed_folders(tmp_path):
    traj = tmp_path / "traj"
    for s in (0, 1):
        (traj / "none" / f"seed{s}").mkdir(parents=True)
        (traj / "none" / f"seed{s}" / f"{SEQ}.txt").write_text("\n".join(gt_lines()) + "\n", encoding="utf-8")
    mp = tmp_path / "meta.json"
    mp.write_text(json.dumps(meta(corruption={"seeds": [0, 1, 2]})), encoding="utf-8")
    with pytest.raises(SubmissionError, match=r"seed2: missing"):
        check_submission(None, traj, mp)
    mp.write_text(json.dumps(meta(corruption={"seeds": [0, 1]})), encoding="utf-8")
    plan = check_submission(None, traj, mp)
    assert sorted((i.seed, i.sequence) for i in plan.items) == [(0, SEQ), (1, SEQ)]


def test_cli_submit(tmp_path, capsys):
    traj, mp = make_submission(tmp_path)
    store = tmp_path / "store"
    assert run_cli(["submit", "--name", "gt-oracle", "--trajectories", str(traj), "--meta", str(mp),
                    "--store", str(store)]) == 0
    assert "stored 2 submitted record(s)" in capsys.readouterr().out
    _rewrite(traj / "none" / f"{SEQ}.txt", lambda ls: ls[:-1])
    before = snapshot(store)
    assert run_cli(["submit", "--name", "gt-oracle", "--trajectories", str(traj), "--meta", str(mp),
                    "--store", str(store), "--replace"]) == 2
    err = capsys.readouterr().err
    assert f"{traj / 'none' / (SEQ + '.txt')}: 270 poses" in err
    assert snapshot(store) == before
