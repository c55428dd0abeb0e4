"""Batched inference: cells stepped together through `step_batch` give the records of batch size 1."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from viobench import registry
from viobench.cell_record import comparable_record
from viobench.grid import LocalExecutor, make_cells, run_grid
from viobench.registry import Estimate, register_model, unregister_model
from viobench.runner import run_cell, run_cells
from viobench.tasks import BatchTask, CellTask, make_tasks, supports_batching
from viobench.store import ResultStore

MINI = Path(__file__).parent / "data" / "kitti_mini"
CALLS: list[list] = []  # the slots of each step_batch call, seen in this process (isolation "none")


class Batcher:
    """Deterministic and stateful per slot; batch-invariant (integer image sums, per-slot float work)."""

    def __init__(self, cov: str = "all", nan_seed: int = -1):
        self.cov, self.nan_seed = cov, nan_seed

    def _new(self, info, seed):
        return {"seed": int(seed), "prev": None, "n": 0, "f": info.K[0, 0]}

    def _one(self, s, obs, level):
        k = int(obs["index"])
        s["n"] += 1
        if s["seed"] == self.nan_seed and s["n"] == 4:
            return np.full(6, np.nan)
        d = 0.0 if s["prev"] is None else (level - s["prev"]) / 255.0
        s["prev"] = level
        ok = obs["imu_mask"] == 1
        gyro = obs["imu"][ok, 3:].astype(np.float64).sum(axis=0) if ok.any() else np.zeros(3)
        pose = np.array([1e-3 * d, 0.0, 1.0 + 0.01 * s["seed"] + 1e-4 * d, *(1e-3 * gyro + [0.0, 0.01, 0.0])])
        if self.cov == "none" or (self.cov == "some" and k % 2):
            return pose
        return Estimate(pose, np.eye(6) * (0.01 + 1e-5 * (k % 7)))

    # single
    def reset(self, info, seed):
        self.slots = [self._new(info, seed)]

    def step(self, obs):
        level = int(obs["image"].astype(np.int64).sum()) / obs["image"].size
        return self._one(self.slots[0], obs, level)

    # batched
    def reset_batch(self, infos, seeds):
        self.slots = [self._new(i, s) for i, s in zip(infos, seeds)]

    def step_batch(self, observations):
        CALLS.append([o is not None for o in observations])
        act = [i for i, o in enumerate(observations) if o is not None]
        imgs = np.stack([observations[i]["image"] for i in act]).astype(np.int64)  # one batched computation
        levels = imgs.sum(axis=(1, 2)) / imgs[0].size
        out: list = [None] * len(observations)
        for j, i in enumerate(act):
            out[i] = self._one(self.slots[i], observations[i], int(imgs[j].sum()) / imgs[j].size)
            assert levels[j] == int(imgs[j].sum()) / imgs[j].size
        return out


class Single:
    def reset(self, info, seed):
        pass

    def step(self, obs):
        return np.array([0.0, 0.0, 1.0, 0.0, 0.01, 0.0])


@pytest.fixture(autouse=True)
def models():
    registry.list_models()
    register_model("t-batch", override=True)(Batcher)
    register_model("t-batch-some", override=True, cov="some")(Batcher)
    register_model("t-batch-nan", override=True, nan_seed=1)(Batcher)
    register_model("t-single", override=True)(Single)
    CALLS.clear()
    yield
    for n in ("t-batch", "t-batch-some", "t-batch-nan", "t-single"):
        unregister_model(n)


def cells(model="t-batch", corruptions=("none", "blur", "imu_noise"), seeds=(0, 1), frames=(0, 10)):
    return make_cells([model], list(corruptions), sequences=["06"], seeds=list(seeds), dataset="kitti", root=MINI,
                      frames=frames, progress=False)


def same(a, b):
    assert comparable_record(a) == comparable_record(b)
    assert a.artifacts.keys() == b.artifacts.keys() and a.artifacts
    for k in a.artifacts:
        assert a.artifacts[k] == b.artifacts[k], k  # trajectory files, byte for byte


def test_tasks_group_batch_capable_models():
    assert supports_batching(Batcher) and not supports_batching(Single)
    cs = cells(seeds=(0, 1)) + cells("t-single", corruptions=("none",), seeds=(0,))
    tasks = make_tasks(cs, 4)
    assert [type(t) for t in tasks] == [BatchTask, BatchTask, CellTask]
    assert [len(t.cells) for t in tasks] == [4, 2, 1]
    assert [c for t in tasks for c in t.cells] == cs
    assert all(isinstance(t, CellTask) for t in make_tasks(cs, 1))
    with pytest.raises(ValueError):
        make_tasks(cs, 0)


def test_different_lengths_and_covariances_equal_batch_one():
    """Cells of different lengths in one batch: a finished cell's slot is None, never fed a new episode; the
    records equal batch size 1, in the runner's process and in the model's worker process alike."""
    cs = [cells("t-batch-some", ("none",), (0,), (0, 6))[0], cells("t-batch-some", ("blur",), (1,), (3, 15))[0],
          cells("t-batch-some", ("frame_omission",), (2,), (0, 9))[0]]
    batched = run_cells(cs, isolation="none")
    assert [sum(c) for c in CALLS] == [3] * 6 + [2] * 3 + [1] * 3  # lockstep, finished slots masked out
    in_worker = run_cells(cs)
    for cell, rec, rec_w in zip(cs, batched, in_worker):
        assert rec.ok and rec.timing["frames"] == (cell.frames[1] - cell.frames[0])
        assert rec.timing["isolation"] == "none" and rec_w.timing["isolation"] == "process"
        same(rec, run_cell(cell))
        same(rec_w, rec)
    assert batched[0].metrics.get("note", "").startswith("covariances given for some frames only")


def test_grid_records_equal_batch_one_and_a_bad_estimate_fails_only_its_cell(tmp_path):
    cs = cells("t-batch-nan", seeds=(0, 1)) + cells("t-single", ("none",), (0,))
    one = run_grid(cs, tmp_path / "b1", progress=False)
    assert [len(t.cells) for t in make_tasks(cs, 4)] == [4, 2, 1]
    four = run_grid(cs, tmp_path / "b4", LocalExecutor(2), progress=False, batch=4)  # batches in worker processes
    by = {r.cell_hash: r for r in one.records}
    assert len(four.records) == len(cs) == len(by)
    for r in four.records:
        assert comparable_record(r) == comparable_record(by[r.cell_hash])
    failed = [r for r in four.records if not r.ok]
    assert len(failed) == 3 and all(r.corruption["seed"] == 1 and r.status["frame"] == 3 for r in failed)
    assert all("non-finite estimate at frame 3" in r.reason for r in failed)
    for rel in [r.files["kitti"] for r in one.records] + [r.files["tum"] for r in one.records]:
        assert (tmp_path / "b1" / rel).read_bytes() == (tmp_path / "b4" / rel).read_bytes()
    with ResultStore(tmp_path / "b4") as store:
        assert len(store) == len(cs)
    again = run_grid(cs, tmp_path / "b4", progress=False, batch=4)
    assert not again.records and len(again.skipped) == len(cs)


def test_step_batch_exception_fails_the_running_cells():
    class Boom(Batcher):
        def step_batch(self, observations):
            if sum(o is not None for o in observations) and int(next(o for o in observations if o)["index"]) == 4:
                raise RuntimeError("batch boom")
            return super().step_batch(observations)

    register_model("t-boom", override=True)(Boom)
    try:
        recs = run_cells(cells("t-boom", ("none",), (0, 1)) + [cells("t-boom", ("none",), (2,), (40, 80))[0]])
    finally:
        unregister_model("t-boom")
    assert [r.status["frame"] for r in recs] == [4, 4, None]
    assert "model.step_batch raised RuntimeError: batch boom at frame 4" in recs[0].reason
    assert "do not fit" in recs[2].reason  # a setup failure leaves the batch before it starts


def test_cli_batch(tmp_path, capsys):
    from viobench.cli_run import main

    argv = ["run", "--model", "t-batch", "--corruption", "none,blur", "--seeds", "0,1", "--dataset", "kitti",
            "--root", str(MINI), "--sequences", "06", "--frames", "0:6", "--quiet", "--batch", "4"]
    assert main(argv + ["--results", str(tmp_path / "a"), "--isolation", "none"]) == 0
    assert "ran 4, skipped 0, failed 0" in capsys.readouterr().out
    assert CALLS and len(CALLS[0]) == 4
    assert main(argv + ["--results", str(tmp_path / "a")]) == 0
    assert "ran 0, skipped 4" in capsys.readouterr().out
    assert main(argv[:-1] + ["0", "--out", str(tmp_path / "b")]) == 2
    assert "--batch must be >= 1" in capsys.readouterr().err
