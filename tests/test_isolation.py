"""The runner against models that hang, crash, overflow, hog memory or go looking for ground truth: each is a
failed record naming what happened, the grid goes on, and the exit status says so."""

from __future__ import annotations

import gc
import inspect
import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from viobench import registry
from viobench.grid import LocalExecutor, make_cells, run_grid
from viobench.registry import register_model, unregister_model
from viobench.runner import run_cell
from viobench.store import ResultStore
from viobench.worker import Limits

MINI = Path(__file__).parent / "data" / "kitti_mini"
STEP = np.array([0.0, 0.0, 1.0, 0.0, 0.01, 0.0])
MARK_DIR = "VIOBENCH_TEST_MARK_DIR"


class Fine:
    def reset(self, info, seed):
        if os.environ.get(MARK_DIR):  # one file per model reset: how many times cells were computed
            Path(os.environ[MARK_DIR], f"{os.getpid()}-{time.monotonic_ns()}").touch()

    def step(self, obs):
        return STEP


class Sleeper(Fine):
    def step(self, obs):
        if int(obs["index"]) == 3:
            time.sleep(10**6)
        return STEP


class Segfault(Fine):
    def step(self, obs):
        if int(obs["index"]) == 2:
            os.kill(os.getpid(), signal.SIGSEGV)
        return STEP


class LoudSegfault(Fine):
    """Says something on stderr and in the worker's log file (as ORB-SLAM3's redirected std::cout), then dies."""

    def step(self, obs):
        if int(obs["index"]) == 2:
            sys.stderr.write("about to fail: stderr-marker\n")
            sys.stderr.flush()
            os.write(int(os.environ["VIOBENCH_WORKER_LOG_FD"]), b"native says: log-marker\n")
            os.kill(os.getpid(), signal.SIGABRT)
        return STEP


class CrashOnce(Fine):
    """Dies at frame 2 the first time it runs (a marker file remembers), then runs through."""

    def step(self, obs):
        mark = Path(os.environ[MARK_DIR], "crashed")
        if int(obs["index"]) == 2 and not mark.exists():
            mark.touch()
            os.kill(os.getpid(), signal.SIGSEGV)
        return STEP


class KillsItself(Fine):
    def step(self, obs):
        if int(obs["index"]) == 2:
            os.kill(os.getpid(), signal.SIGKILL)
        return STEP


class Huge(Fine):
    def step(self, obs):
        return np.array([0.0, 0.0, 1e308, 0.0, 0.0, 0.0])


class Straight(Fine):
    """An exactly straight path: a valid, if poor, trajectory whose positions leave the roll unconstrained."""

    def step(self, obs):
        return np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


class Still(Fine):
    def step(self, obs):
        return np.zeros(6)


class Hog(Fine):
    def step(self, obs):
        if int(obs["index"]) == 2:
            self.block = np.ones(800 * 2**20 // 8)  # 800 MB, touched
            time.sleep(5)
        return STEP


class Snoop(Fine):
    """Looks for the runner's objects in its own process: ground truth, the env, the sequence."""

    def reset(self, info, seed):
        from viobench.data.records import Sequence

        found = []
        for obj in gc.get_objects():
            if isinstance(obj, Sequence):
                found.append(f"a Sequence ({obj.name}) with {'poses' if obj.poses is not None else 'no poses'}")
            elif type(obj).__name__ in ("ReplayEnv", "CellRun", "ResultStore"):
                found.append(type(obj).__name__)
            elif isinstance(obj, np.ndarray) and obj.ndim == 3 and obj.shape[1:] == (4, 4) and len(obj) > 20:
                found.append(f"an array of {len(obj)} poses")
        for frame in inspect.stack():
            names = set(frame.frame.f_locals) & {"seq", "env", "run", "runs", "gt", "poses"}
            if names:
                found.append(f"locals {sorted(names)} in {frame.function}")
        if found:
            raise RuntimeError("found " + "; ".join(sorted(set(found))[:5]))


NAMES = {"t-straight": Straight, "t-still": Still, "t-fine": Fine, "t-sleep": Sleeper, "t-segv": Segfault,
         "t-loud": LoudSegfault, "t-once": CrashOnce, "t-kill": KillsItself,
         "t-huge": Huge, "t-hog": Hog, "t-snoop": Snoop}


@pytest.fixture(autouse=True)
def models():
    registry.list_models()
    for n, cls in NAMES.items():
        register_model(n, override=True)(cls)
    yield
    for n in NAMES:
        unregister_model(n)


def grid(models, corruptions=("none",), frames=(0, 8)):
    return make_cells(list(models), list(corruptions), sequences=["06"], dataset="kitti", root=MINI, frames=frames,
                      progress=False)


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_hanging_model_is_a_time_limit_record_and_the_grid_goes_on(tmp_path, jobs):
    cells = grid(["t-sleep", "t-fine"], ["none", "blur"])
    t0 = time.monotonic()
    s = run_grid(cells, tmp_path, LocalExecutor(jobs), progress=False, limits=Limits(time_s=None, step_time_s=3))
    assert time.monotonic() - t0 < 60  # the limit, not the sleep, ended it
    by = {(r.model["name"], r.corruption["spec"]): r for r in s.records}
    assert len(by) == 4
    for c in ("none", "blur"):
        hung = by[("t-sleep", c)]
        assert not hung.ok and hung.status["error_type"] == "TimeLimit" and hung.status["frame"] == 3
        assert hung.reason.startswith("time limit: model.step took longer than 3 s") and "at frame 3" in hung.reason
        assert by[("t-fine", c)].ok


def test_the_cell_wall_time_limit(tmp_path):
    rec = run_cell(grid(["t-sleep"])[0], limits=Limits(time_s=2, step_time_s=None))
    assert rec.status["error_type"] == "TimeLimit" and "wall-time limit of 2 s" in rec.reason


def test_segfault_and_overflow_are_failures_and_the_grid_goes_on(tmp_path):
    cells = grid(["t-segv", "t-huge", "t-fine"])
    s = run_grid(cells, tmp_path, progress=False)  # jobs 1: the cells run in this very process
    by = {r.model["name"]: r for r in s.records}
    assert by["t-segv"].status["error_type"] == "WorkerCrashed" and by["t-segv"].status["frame"] == 2
    assert "killed by SIGSEGV" in by["t-segv"].reason
    huge = by["t-huge"]
    assert huge.status["error_type"] == "ImplausibleTrajectory" and huge.status["frame"] == 1
    assert huge.reason == "the composed trajectory leaves +-1e+09 m at frame 1"
    assert (tmp_path / huge.files["kitti"]).read_text().count("\n") == 1  # the plausible part, for a look
    assert by["t-fine"].ok


def test_a_crash_names_the_workers_last_output(tmp_path, capfd):
    (rec,) = run_grid(grid(["t-loud"]), tmp_path, progress=False).records
    assert rec.status["error_type"] == "WorkerCrashed" and rec.status["frame"] == 2
    assert rec.reason.startswith("the model's worker process was killed by SIGABRT during model.step at frame 2; ")
    assert "stderr: about to fail: stderr-marker" in rec.reason and "log: native says: log-marker" in rec.reason
    assert "stderr-marker" in capfd.readouterr().err  # the worker's stderr still reaches the runner's
    leftovers = [p for p in Path(tempfile.gettempdir()).glob("viobench-worker-log-*")]
    assert leftovers == []  # the log file is unlinked from the start


def test_retry_crashes_reruns_a_crashed_cell_and_says_so(tmp_path, monkeypatch):
    monkeypatch.setenv(MARK_DIR, str(tmp_path))
    (rec,) = run_grid(grid(["t-once"]), tmp_path / "a", progress=False, retry_crashes=1).records
    assert rec.ok and rec.status["attempts"] == 2
    assert len(rec.status["earlier_failures"]) == 1 and "killed by SIGSEGV" in rec.status["earlier_failures"][0]
    (rec,) = run_grid(grid(["t-segv"]), tmp_path / "b", progress=False, retry_crashes=2).records
    assert not rec.ok and rec.status["attempts"] == 3 and len(rec.status["earlier_failures"]) == 2
    (rec,) = run_grid(grid(["t-fine"]), tmp_path / "c", progress=False, retry_crashes=2).records
    assert rec.ok and "attempts" not in rec.status  # nothing to retry, nothing said
    (rec,) = run_grid(grid(["t-huge"]), tmp_path / "d", progress=False, retry_crashes=2).records
    assert not rec.ok and "attempts" not in rec.status  # only a crash is retried, not a bad trajectory
    (rec,) = run_grid(grid(["t-kill"]), tmp_path / "e", progress=False, retry_crashes=2).records
    assert "killed by SIGKILL" in rec.reason and "attempts" not in rec.status  # the OOM killer's signal: not retried
    from viobench.results import read_record

    stored = read_record(next((tmp_path / "b" / "records").glob("*.json")))
    assert stored.status["attempts"] == 3  # and it survives the store


@pytest.mark.parametrize("model", ["t-straight", "t-still"])
def test_degenerate_geometry_is_scored_not_failed(model):
    from viobench.metrics import evaluate_trajectory

    rec = run_cell(grid([model])[0])
    assert rec.ok, rec.reason
    m = rec.metrics
    assert m["alignment"] == "origin" and m["alignment_fallback"]["requested"] == "se3"
    assert "degenerate point set" in m["alignment_fallback"]["reason"]
    from viobench.data.odometry import load_sequence
    from viobench.geometry import invert

    P = load_sequence(MINI, "06").poses[:8]
    est = np.tile(np.eye(4), (8, 1, 1))
    step = np.eye(4)
    step[2, 3] = 1.0 if model == "t-straight" else 0.0
    for k in range(1, 8):
        est[k] = est[k - 1] @ step
    oracle = evaluate_trajectory(invert(P[0]) @ P, est, alignment="origin")
    assert m["ate_trans_m"] == pytest.approx(oracle.ate_trans_m.value, rel=1e-12)


def test_memory_limit(tmp_path):
    rec = run_cell(grid(["t-hog"])[0], limits=Limits(memory_mb=400))
    if rec.ok:
        pytest.skip("this OS does not report another process's resident memory")
    assert rec.status["error_type"] == "MemoryLimit" and rec.status["frame"] == 2
    assert "over the limit of 400 MB" in rec.reason


def test_the_model_process_holds_none_of_the_runners_objects():
    cell = grid(["t-snoop"])[0]
    rec = run_cell(cell)
    assert rec.ok, rec.reason
    assert rec.timing["isolation"] == "process"
    control = run_cell(cell, isolation="none")  # in the runner's process, the same model finds them
    assert not control.ok and "found" in control.reason and "Sequence (06) with poses" in control.reason


@pytest.mark.slow
@pytest.mark.parametrize("model", ["stereo-vo", "imu-only", "ukf-vio"])
def test_records_equal_the_in_process_runner(prepared_04, model):
    """The classical baselines give the same record (but for timing) and the same trajectory files, byte for
    byte, in their worker process and in the runner's process."""
    from viobench.cell_record import comparable_record

    cell = make_cells([model], ["all"], sequences=["04"], frames=(0, 60), progress=False)[0]
    a, b = run_cell(cell), run_cell(cell, isolation="none")
    assert a.ok and b.ok, (a.reason, b.reason)
    assert a.timing["isolation"] == "process" and b.timing["isolation"] == "none"
    assert comparable_record(a) == comparable_record(b)
    assert a.artifacts and a.artifacts == b.artifacts


# ------------------------------------------------------------------ the command
def run_cli(*argv: str) -> int:
    from viobench.cli import main

    return main(list(argv))


def test_exit_status(tmp_path, capsys):
    base = ["run", "--dataset", "kitti", "--root", str(MINI), "--sequences", "06", "--frames", "0:6", "--quiet"]
    out = str(tmp_path / "a")
    assert run_cli(*base, "--model", "t-fine,t-huge", "--results", out) == 1
    err = capsys.readouterr().err
    assert "1 of 2 cell(s) failed" in err
    assert run_cli(*base, "--model", "t-fine", "--results", out) == 0  # a clean rerun: stored, skipped
    assert run_cli(*base, "--model", "t-fine", "--results", str(tmp_path / "b")) == 0


@pytest.mark.parametrize("extra, message", [
    (["--config", "foo=1"], "--config foo: model 't-fine' has no such configuration key"),
    (["--frames", "0:100000"], "--frames 0:100000: frames 0:100000 do not fit sequence 06 with 51 frames"),
    (["--model", "stereo-vo"], "requires stereo images"),
])
def test_usage_errors_exit_2_before_any_cell(tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    argv = ["run", "--model", "t-fine", "--dataset", "kitti", "--root", str(MINI), "--sequences", "06", "--quiet",
            "--results", str(out), *extra]
    assert run_cli(*argv) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()  # nothing written


def test_a_corrupt_record_is_rerun(tmp_path):
    cells = grid(["t-fine"])
    (rec,) = run_grid(cells, tmp_path, progress=False).records
    path = tmp_path / "records" / f"{rec.cell_id}.json"
    path.write_text(path.read_text()[:100])  # truncated
    again = run_grid(cells, tmp_path, progress=False)
    assert [r.cell_hash for r in again.records] == [rec.cell_hash] and not again.skipped
    assert json.loads(path.read_text())["cell_hash"] == rec.cell_hash


_CONCURRENT = """
import sys
from viobench.grid import make_cells, run_grid
sys.path.insert(0, sys.argv[3])
import test_isolation  # registers the test models
cells = make_cells(["t-slowfine"], ["none", "blur", "imu_noise"], sequences=["06"], dataset="kitti",
                   root=sys.argv[2], frames=(0, 20), progress=False)
s = run_grid(cells, sys.argv[1], progress=False)
print(len(s.records), len(s.skipped))
"""


class SlowFine(Fine):
    def step(self, obs):
        time.sleep(0.02)
        return STEP


register_model("t-slowfine", override=True)(SlowFine)


@pytest.mark.slow
def test_two_concurrent_runs_compute_each_cell_once(tmp_path):
    script = tmp_path / "driver.py"
    script.write_text(textwrap.dedent(_CONCURRENT))
    marks = tmp_path / "marks"
    marks.mkdir()
    env = dict(os.environ, **{MARK_DIR: str(marks)})
    argv = [sys.executable, str(script), str(tmp_path / "out"), str(MINI), str(Path(__file__).parent)]
    procs = [subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    counts = sorted(tuple(map(int, o[0].split())) for o in outs)
    assert counts == [(0, 3), (3, 0)]  # one run computed all three, the other waited and skipped them
    assert len(list(marks.iterdir())) == 3
    with ResultStore(tmp_path / "out") as store:
        assert len(store) == 3
