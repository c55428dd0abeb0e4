"""The Ray executor: a local Ray instance (2 CPUs) runs a small grid whose records equal the local
executor's; a worker that dies is retried; an interrupted driver leaves the store consistent and a rerun
submits only the missing cells. Skipped without Ray (`pip install 'viobench[ray]'`), except the test of the
message that says how to install it."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from viobench import registry
from viobench.registry import Estimate, register_model, unregister_model
from viobench.cell_record import comparable_record
from viobench.grid import make_cells, run_grid
from viobench.store import ResultStore

MINI = Path(__file__).parent / "data" / "kitti_mini"
GRID = ["--corruption", "none,blur", "--dataset", "kitti", "--root", str(MINI), "--sequences", "06",
        "--frames", "0:8", "--quiet"]


class Arc:
    """A gentle arc with a covariance."""

    def reset(self, info, seed):
        self.k = 0

    def step(self, obs):
        self.k += 1
        return Estimate(np.array([0.0, 0.0, 1.0, 0.0, 0.01 + 1e-4 * self.k, 0.0]), np.eye(6) * 0.01)


class ImageSpeed:
    """Speed from the image's mean level (integer sums: exact), heading from the gyro."""

    def reset(self, info, seed):
        self.seed = seed

    def step(self, obs):
        level = int(obs["image"].astype(np.int64).sum()) / obs["image"].size
        ok = obs["imu_mask"] == 1
        gyro = obs["imu"][ok, 3:].astype(np.float64).mean(axis=0) if ok.any() else np.zeros(3)
        return np.array([0.0, 0.0, 0.5 + level / 255.0, *(0.1 * gyro)])


def kill_the_runner() -> None:
    """Kill the process that runs the cell (the Ray worker: the model's worker process's parent), as an
    out-of-memory kill of a Ray worker would; the model's own process then dies with it."""
    os.kill(os.getppid(), signal.SIGKILL)
    time.sleep(30)


class DiesOnce:
    """Kills its cell's Ray worker on the first attempt (a marker file remembers), then runs like Arc."""

    def __init__(self, marker: str = ""):
        self.marker = marker

    def reset(self, info, seed):
        self.k = 0

    def step(self, obs):
        if self.marker and not os.path.exists(self.marker):
            Path(self.marker).write_text("died once\n")
            kill_the_runner()
        self.k += 1
        return np.array([0.0, 0.0, 1.0, 0.0, 0.01, 0.0])


class AlwaysDies:
    def reset(self, info, seed):
        pass

    def step(self, obs):
        kill_the_runner()


class Exits:
    """Ends its own (model) process: the cell's failure, which no Ray retry repeats."""

    def reset(self, info, seed):
        pass

    def step(self, obs):
        os._exit(1)


class Batched(ImageSpeed):
    def reset_batch(self, infos, seeds):
        self.slots = [ImageSpeed() for _ in infos]
        for m, i, s in zip(self.slots, infos, seeds):
            m.reset(i, s)

    def step_batch(self, observations):
        return [None if o is None else m.step(o) for m, o in zip(self.slots, observations)]


MODELS = {"r-arc": Arc, "r-image": ImageSpeed, "r-dies-once": DiesOnce, "r-always-dies": AlwaysDies,
          "r-exits": Exits, "r-batched": Batched}


@pytest.fixture(autouse=True)
def models():
    registry.list_models()
    for n, cls in MODELS.items():
        register_model(n, override=True)(cls)
    register_model("r-gpu", override=True, resources={"num_cpus": 1, "num_gpus": 0.25})(Arc)
    yield
    for n in [*MODELS, "r-gpu"]:
        unregister_model(n)


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray instance for the module (2 CPUs); the test models travel by value to the workers."""
    ray = pytest.importorskip("ray")
    from ray import cloudpickle

    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 1024 * 1024,
             log_to_driver=False)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    ray.shutdown()


def _records(out: Path) -> dict:
    with ResultStore(out) as store:
        return {r.cell_hash: r for r in store.records()}


def test_ray_grid_equals_local_bit_for_bit(ray_local, tmp_path, capsys):
    """The acceptance grid: 2 models x 2 conditions x 1 sequence slice, through `--executor ray`."""
    from viobench.cli_run import main

    argv = ["run", "--model", "r-arc,r-image", *GRID]
    assert main(argv + ["--out", str(tmp_path / "ray"), "--executor", "ray"]) == 0
    assert "ran 4, skipped 0, failed 0" in capsys.readouterr().out
    assert ray_local.is_initialized()  # a Ray the caller started is left running
    assert main(argv + ["--out", str(tmp_path / "local")]) == 0
    ray_recs, local_recs = _records(tmp_path / "ray"), _records(tmp_path / "local")
    assert len(ray_recs) == 4 and ray_recs.keys() == local_recs.keys()
    for h, r in ray_recs.items():
        assert r.ok and r.timing["executor"] == "ray" and "executor" not in local_recs[h].timing
        assert comparable_record(r) == comparable_record(local_recs[h])
        for key in ("kitti", "tum"):
            assert (tmp_path / "ray" / r.files[key]).read_bytes() == (tmp_path / "local" / r.files[key]).read_bytes()
    assert main(argv + ["--out", str(tmp_path / "ray"), "--executor", "ray"]) == 0
    assert "ran 0, skipped 4" in capsys.readouterr().out


def test_a_worker_death_is_retried_and_the_grid_completes(ray_local, tmp_path):
    from viobench.ray_executor import RayExecutor

    marker = tmp_path / "died"
    cells = make_cells(["r-dies-once"], ["none"], sequences=["06"], dataset="kitti", root=MINI, frames=(0, 6),
                       model_config={"marker": str(marker)}, progress=False)
    cells += make_cells(["r-always-dies", "r-arc", "r-exits"], ["none"], sequences=["06"], dataset="kitti",
                        root=MINI, frames=(0, 6), progress=False)
    s = run_grid(cells, tmp_path / "out", RayExecutor(max_retries=1), progress=False)
    by = {r.model["name"]: r for r in s.records}
    assert marker.read_text() == "died once\n"  # the first attempt did die
    assert by["r-dies-once"].ok and by["r-dies-once"].timing["frames"] == 6
    assert by["r-arc"].ok
    dead = by["r-always-dies"]
    assert not dead.ok and dead.status["error_type"] == "WorkerDied" and "died 2 times" in dead.reason
    exited = by["r-exits"]
    assert exited.status["error_type"] == "WorkerExited" and "exited with status 1" in exited.reason
    assert len(_records(tmp_path / "out")) == 4


def test_interrupted_driver_leaves_a_consistent_store_and_rerun_runs_only_missing(ray_local, tmp_path):
    from viobench.ray_executor import RayExecutor

    cells = make_cells(["r-arc", "r-image"], ["none", "blur", "imu_noise"], sequences=["06"], dataset="kitti",
                       root=MINI, frames=(0, 6), progress=False)
    seen = []

    def interrupt(rec):
        seen.append(rec.cell_hash)
        if len(seen) == 2:
            raise KeyboardInterrupt  # Ctrl-C in the middle of the record stream

    with pytest.raises(KeyboardInterrupt):
        run_grid(cells, tmp_path, RayExecutor(max_in_flight=2), progress=False, on_record=interrupt)
    with ResultStore(tmp_path) as store:
        assert set(store.hashes()) == set(seen) and not store.problems
        assert len(list((tmp_path / "records").glob("*.json"))) == 2
    s = run_grid(cells, tmp_path, RayExecutor(), progress=False)
    assert len(s.skipped) == 2 and len(s.records) == len(cells) - 2
    assert not {r.cell_hash for r in s.records} & set(seen)
    assert set(_records(tmp_path)) == {c.hash for c in cells}


def test_batched_tasks_on_ray_equal_local_batch_one(ray_local, tmp_path):
    from viobench.ray_executor import RayExecutor

    cells = make_cells(["r-batched"], ["none", "imu_noise"], sequences=["06"], seeds=[0, 1], dataset="kitti",
                       root=MINI, frames=(0, 6), progress=False)
    a = run_grid(cells, tmp_path / "ray", RayExecutor(), progress=False, batch=4)
    b = {r.cell_hash: r for r in run_grid(cells, tmp_path / "one", progress=False).records}
    assert len(a.records) == 4
    for r in a.records:
        assert comparable_record(r) == comparable_record(b[r.cell_hash])


def test_model_resources(ray_local):
    from viobench.ray_executor import RayExecutor

    ex = RayExecutor()
    entry = registry.get_model_entry("r-gpu")
    assert entry.resources == {"num_cpus": 1.0, "num_gpus": 0.25}
    assert ex.task_resources(entry) == {"num_cpus": 1.0, "num_gpus": 0.25}
    with pytest.warns(RuntimeWarning, match="no GPU"):
        assert ex.task_resources(entry, ray_local) == {"num_cpus": 1.0}  # this cluster has no GPU
    assert ex.task_resources(registry.get_model_entry("r-arc")) == {"num_cpus": 1.0}
    with pytest.raises(ValueError, match="resources"):
        register_model("r-bad", resources={"gpus": 1})(Arc)


def test_without_ray_the_executor_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    from viobench.cli_run import main

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    assert main(["run", "--model", "r-arc", *GRID, "--out", str(tmp_path), "--executor", "ray"]) == 2
    assert "install it with: pip install 'viobench[ray]'" in capsys.readouterr().err
    assert not (tmp_path / "results.sqlite").exists()
