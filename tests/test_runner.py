"""The runner: cells and their hash, one cell end to end, failures, the grid, resuming, and the CLI."""

from __future__ import annotations

import dataclasses
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from viobench import registry
from viobench.registry import Estimate, SequenceInfo, register_model, unregister_model
from viobench.provenance import blas_core
from viobench.results import read_record
from viobench.grid import LocalExecutor, run_grid
from viobench.runner import Cell, dataset_checksum, expand_corruptions, make_cells, parse_frames, run_cell
from viobench.store import ResultStore
from viobench.trajectory_io import read_kitti, read_tum

DATA = Path(__file__).parent / "data"
MINI = DATA / "kitti_mini"
OBS_KEYS = {"image", "image_valid", "imu", "imu_mask", "imu_t", "t", "index"}
SPY_DIR = "VIOBENCH_TEST_SPY_DIR"  # where Spy, in the model's worker process, writes what it was given


def _spy_log(tag: str, item) -> None:
    with open(Path(os.environ[SPY_DIR]) / f"{tag}.pkl", "ab") as f:
        pickle.dump(item, f)


def seen(tag: str = "spy") -> list:
    """What the Spy models tagged `tag` were given, in order, across worker processes."""
    path = Path(os.environ[SPY_DIR]) / f"{tag}.pkl"
    out = []
    if path.exists():
        with open(path, "rb") as f:
            while True:
                try:
                    out.append(pickle.load(f))
                except EOFError:
                    break
    return out


def _arc(dt: float = 0.1) -> np.ndarray:
    """A relative pose along a gentle left arc at 10 m/s (never degenerate for alignment)."""
    return np.array([0.0, 0.0, 10.0 * dt, 0.0, 0.01, 0.0])


class Spy:
    """Records what it is given; moves along an arc."""

    def __init__(self, tag: str = "spy"):
        self.tag = tag

    def reset(self, info, seed):
        _spy_log(self.tag, ("reset", info, seed))

    def step(self, obs):
        _spy_log(self.tag, ("step", dict(obs)))
        return Estimate(_arc(), np.eye(6) * 0.01)


class FailAt5:
    def reset(self, info, seed):
        pass

    def step(self, obs):
        if int(obs["index"]) == 5:
            raise RuntimeError("boom at five")
        return _arc()


class NaNAt3:
    def reset(self, info, seed):
        pass

    def step(self, obs):
        return np.full(6, np.nan) if int(obs["index"]) == 3 else _arc()


class Exit:
    """Kills its worker process (a crash the executor must survive)."""

    def reset(self, info, seed):
        pass

    def step(self, obs):
        os._exit(3)


@pytest.fixture(autouse=True)
def models(tmp_path_factory, monkeypatch):
    monkeypatch.setenv(SPY_DIR, str(tmp_path_factory.mktemp("spy")))
    registry.list_models()  # built-ins first
    names = {"t-spy": Spy, "t-fail": FailAt5, "t-nan": NaNAt3, "t-exit": Exit}
    for n, cls in names.items():
        register_model(n, override=True)(cls)
    register_model("t-stereo", requires=("stereo",), override=True)(Spy)
    register_model("t-imu", requires=("imu",), override=True)(Spy)
    yield
    for n in [*names, "t-stereo", "t-imu"]:
        unregister_model(n)


def mini_cell(model: str = "t-spy", **kw) -> Cell:
    kw.setdefault("frames", (0, 12))
    return make_cells([model], [kw.pop("corruption", "none")], sequences=["06"], dataset="kitti", root=MINI,
                      progress=False, **kw)[0]


# ------------------------------------------------------------------ cells
def test_cell_hash_is_stable_and_covers_the_configuration():
    c = mini_cell()
    assert c.hash == mini_cell().hash and len(c.hash) == 64
    assert c.cell_id.startswith("t-spy_none_paper_06_f0-12_s0_")
    key = c.key()
    assert set(key) == {"v", "model", "corruption", "sequence", "seed", "dataset", "frames", "env", "alignment"}
    assert key["dataset"]["checksum"].startswith("fingerprint:")  # kitti_mini has no manifest
    changed = [dataclasses.replace(c, seed=1), dataclasses.replace(c, corruption="blur"),
               dataclasses.replace(c, severity=4), dataclasses.replace(c, frames=(0, 13)),
               dataclasses.replace(c, model_config={"x": 1}), dataclasses.replace(c, checksum="other"),
               dataclasses.replace(c, stereo=True), dataclasses.replace(c, alignment="sim3"),
               dataclasses.replace(c, corruption_params={"blur": {"sigma": 2.0}}),
               dataclasses.replace(c, model="t-fail")]
    assert len({x.hash for x in changed} | {c.hash}) == len(changed) + 1
    assert dataclasses.replace(c, root="/elsewhere").hash == c.hash  # the checksum names the data, not the path
    assert {c: 1}[mini_cell()] == 1


def test_model_defaults_enter_the_config_hash():
    register_model("t-defaults", override=True, speed=3.0)(Spy)
    try:
        c = mini_cell("t-defaults")
        assert c.model_config == {"speed": 3.0}
        assert mini_cell("t-defaults", model_config={"speed": 4.0}).hash != c.hash
    finally:
        unregister_model("t-defaults")


def test_grid_expansion():
    assert expand_corruptions(["every"]) == ["none", "frame_omission", "occlusion", "blur", "imu_noise",
                                             "imu_dropout", "all"]
    assert expand_corruptions(["none", "all", "blur"]) == ["none", "all", "blur"]
    with pytest.raises(KeyError, match="fogg"):
        expand_corruptions(["fogg"])
    cells = make_cells(["t-spy"], ["none", "blur"], ["1", "3", "paper"], ["06"], [0, 1], dataset="kitti",
                       root=MINI, progress=False)
    # 'none' once per seed whatever the severities; blur@3 is the paper's setting
    assert len(cells) == 2 + 2 * 2
    assert sorted({(c.corruption, c.severity) for c in cells}, key=str) == [("blur", 1), ("blur", None), ("none", None)]
    assert parse_frames("10:") == (10, None) and parse_frames(":20") == (0, 20) and parse_frames(None) is None
    for bad in ("5", "a:b", "3:4", "-1:5"):
        with pytest.raises(ValueError):
            parse_frames(bad)
    with pytest.raises(ValueError, match="needs --root"):
        make_cells(["t-spy"], dataset="kitti", progress=False)
    with pytest.raises(ValueError, match="no sequence 99"):
        make_cells(["t-spy"], sequences=["99"], dataset="kitti", root=MINI, progress=False)
    with pytest.raises(KeyError, match="unknown model"):
        make_cells(["no-such-model"], sequences=["06"], dataset="kitti", root=MINI, progress=False)
    assert mini_cell("t-stereo").stereo is True


# ------------------------------------------------------------------ one cell
def test_run_cell_scores_without_showing_ground_truth(tmp_path):
    cell = mini_cell(corruption="all")
    rec = run_cell(cell, tmp_path)
    assert rec.ok, rec.status
    calls = seen()
    kind, info, seed = calls[0]
    assert kind == "reset" and seed == 0 and isinstance(info, SequenceInfo)
    names = {f.name for f in dataclasses.fields(info)}
    assert not any("pose" in n or "gt" in n or "truth" in n for n in names)
    assert info.num_frames == 51 and info.has_imu and not info.stereo and info.T_cam0_imu is None
    steps = [c[1] for c in calls[1:]]
    assert len(steps) == 12
    for obs in steps:
        assert set(obs) == OBS_KEYS  # nothing else, ground truth least of all
    assert [int(o["index"]) for o in steps] == list(range(12))

    assert rec.dataset["source"] == "kitti" and rec.dataset["frames"] == [0, 12]
    assert rec.corruption["applied"]["corruption"] == "frame_omission+occlusion+blur+imu_noise+imu_dropout"
    m = rec.metrics
    assert m["alignment"] == "se3" and m["units"]["ate_trans_m"] == "m" and m["ate_trans_m"] > 0
    assert m["nees_mean"] is not None  # covariances were given
    assert rec.timing["frames"] == 12 and rec.timing["ms_per_frame"] >= 0 and rec.timing["env_ms_per_frame"] > 0
    assert rec.timing["peak_mem_mb"] > 0 and rec.timing["peak_mem_method"] in ("VmHWM", "ru_maxrss")
    assert rec.versions["git_commit"] and rec.versions["numpy"] == np.__version__
    assert rec.versions["blas_core"] == blas_core()
    P = read_kitti(tmp_path / rec.files["kitti"], expected_rows=12)
    assert np.allclose(P[0], np.eye(4)) and P[-1][2, 3] > 10
    t, Q = read_tum(tmp_path / rec.files["tum"])
    assert len(t) == 12 and np.allclose(Q[:, :3, 3], P[:, :3, 3], atol=1e-5)
    assert rec.artifacts == {}


def test_model_exception_fails_the_cell_with_reason_and_frame(tmp_path):
    rec = run_cell(mini_cell("t-fail"), tmp_path)
    assert not rec.ok and rec.status["frame"] == 5 and rec.status["error_type"] == "RuntimeError"
    assert "boom at five" in rec.reason and "frame 5" in rec.reason
    assert rec.metrics is None and rec.timing["frames"] == 5
    assert len(read_kitti(tmp_path / rec.files["kitti"])) == 5  # the partial trajectory, for a look


def test_non_finite_estimate_fails_the_cell(tmp_path):
    rec = run_cell(mini_cell("t-nan"), tmp_path)
    assert not rec.ok and rec.status["error_type"] == "NonFiniteEstimate" and rec.status["frame"] == 3
    assert "non-finite estimate at frame 3" in rec.reason


def test_missing_requirements_are_refused_clearly(tmp_path):
    rec = run_cell(mini_cell("t-stereo"))
    assert not rec.ok and "requires stereo" in rec.reason and "image_1" in rec.reason
    assert not seen()  # refused before the model was built
    no_imu = tmp_path / "no_imu"
    (no_imu / "sequences").mkdir(parents=True)
    (no_imu / "sequences" / "06").symlink_to(MINI / "sequences" / "06")
    (no_imu / "poses").symlink_to(MINI / "poses")
    rec = run_cell(make_cells(["t-imu"], sequences=["06"], dataset="kitti", root=no_imu, frames=(0, 5),
                              progress=False)[0])
    assert not rec.ok and "requires IMU" in rec.reason and rec.status["error_type"] == "MissingRequirement"


def test_bad_frame_range_is_a_failed_record():
    rec = run_cell(mini_cell(frames=(40, 80)))
    assert not rec.ok and "do not fit sequence 06 with 51 frames" in rec.reason


# ------------------------------------------------------------------ the grid
def test_grid_runs_skips_and_retries(tmp_path):
    cells = [mini_cell(corruption=c) for c in ("none", "blur", "imu_noise")] + [mini_cell("t-fail")]
    s = run_grid(cells, tmp_path, LocalExecutor(2), progress=False, plot=True)
    assert len(s.records) == 4 and len(s.failed) == 1 and not s.skipped
    assert (tmp_path / s.records[0].files["plot"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    s2 = run_grid(cells, tmp_path, LocalExecutor(2), progress=False)
    assert not s2.records and len(s2.skipped) == 4
    s3 = run_grid(cells, tmp_path, progress=False, retry_failed=True)
    assert [r.model["name"] for r in s3.records] == ["t-fail"] and len(s3.skipped) == 3
    with ResultStore(tmp_path) as store:
        assert len(store) == 4 and len(list((tmp_path / "records").glob("*.json"))) == 4
        assert {r.cell_hash for r in store.records()} == {c.hash for c in cells}
        assert len(store.records(status="failed")) == 1


def test_a_dying_worker_fails_only_its_cell(tmp_path):
    cells = [mini_cell(frames=(0, 6)), mini_cell("t-exit", frames=(0, 6)), mini_cell(corruption="blur", frames=(0, 6))]
    s = run_grid(cells, tmp_path, LocalExecutor(2), progress=False)
    by_model = {(r.model["name"], r.corruption["spec"]): r for r in s.records}
    assert len(by_model) == 3
    died = by_model[("t-exit", "none")]
    assert died.status["error_type"] == "WorkerExited" and "exited with status 3" in died.reason
    assert died.status["frame"] == 0
    assert by_model[("t-spy", "none")].ok and by_model[("t-spy", "blur")].ok


_DRIVER = """
import sys, time
import numpy as np
from viobench.registry import register_model
from viobench.grid import make_cells, run_grid, LocalExecutor

@register_model("t-slow")
class Slow:
    def reset(self, info, seed): pass
    def step(self, obs):
        time.sleep(0.03)
        return np.array([0.0, 0.0, 1.0, 0.0, 0.01, 0.0])

cells = make_cells(["t-slow"], ["none", "blur", "imu_noise", "imu_dropout"], sequences=["06"], dataset="kitti",
                   root=sys.argv[2], frames=(0, 20), progress=False)
run_grid(cells, sys.argv[1], LocalExecutor(1), progress=False)
"""


@pytest.mark.slow
def test_killed_grid_resumes_and_completes_each_cell_once(tmp_path):
    script = tmp_path / "driver.py"
    script.write_text(textwrap.dedent(_DRIVER))
    out = tmp_path / "out"
    argv = [sys.executable, str(script), str(out), str(MINI)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[1])] + sys.path))
    p = subprocess.Popen(argv, env=env, start_new_session=True)
    try:
        deadline = time.time() + 60
        while time.time() < deadline and p.poll() is None:
            if len(list((out / "records").glob("*.json"))) >= 1:
                break
            time.sleep(0.05)
        assert p.poll() is None, "the grid finished before it could be interrupted"
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    with ResultStore(out) as store:  # consistent: every indexed record reads, none half-written
        first = {r.cell_hash: r.created for r in store.records()}
        assert 1 <= len(first) < 4 and not store.problems
        assert len(store) == len(list((out / "records").glob("*.json")))
    done = subprocess.run(argv, env=env, timeout=120)
    assert done.returncode == 0
    with ResultStore(out) as store:
        recs = store.records()
        assert len(recs) == 4 and len({r.cell_hash for r in recs}) == 4 and all(r.ok for r in recs)
        assert {h: c for h, c in ((r.cell_hash, r.created) for r in recs) if h in first} == first  # not rerun
    assert len(list((out / "records").glob("*.json"))) == 4
    assert not list((out / "records").glob(".*.tmp"))


@pytest.mark.slow
def test_embedded_04_with_stereo(prepared_04, tmp_path):
    from viobench.data import cache

    cells = make_cells(["t-stereo"], ["none"], sequences=["04"], frames=(0, 20), progress=False)
    (rec,) = run_grid(cells, tmp_path, progress=False).records
    assert rec.ok, rec.status
    assert rec.dataset["source"] == "embedded-rendered" and rec.env["stereo"] is True
    assert rec.dataset["checksum"] == cache.read_manifest(prepared_04, "04")["checksum"]
    assert dataset_checksum("embedded", None, "04") == rec.dataset["checksum"]
    steps = [c[1] for c in seen()[1:]]
    assert set(steps[0]) == OBS_KEYS | {"image_right"}
    assert read_record(tmp_path / "records" / f"{rec.cell_id}.json").cell_hash == rec.cell_hash


# ------------------------------------------------------------------ CLI
def test_cli_run_every_and_list(tmp_path, capsys):
    from viobench.cli_run import main

    argv = ["run", "--model", "t-spy", "--corruption", "every", "--dataset", "kitti", "--root", str(MINI),
            "--sequences", "06", "--frames", "0:8", "--out", str(tmp_path), "--quiet", "--jobs", "2"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "ran 7, skipped 0, failed 0" in out
    with ResultStore(tmp_path) as store:
        assert sorted(r.corruption["spec"] for r in store.records()) == sorted(expand_corruptions(["every"]))
    assert main(argv) == 0
    assert "ran 0, skipped 7" in capsys.readouterr().out
    assert main(["run", "--model", "t-spy", "--dataset", "kitti", "--out", str(tmp_path)]) == 2
    assert "needs --root" in capsys.readouterr().err
    assert main(["list", "corruptions"]) == 0
    assert "every" in capsys.readouterr().out
    assert main(["list", "models"]) == 0
    assert "t-stereo" in capsys.readouterr().out
    assert main(["list", "sequences"]) == 0
    assert "04  test" in capsys.readouterr().out
