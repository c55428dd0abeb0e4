"""A model's `diagnostics()` reaches its record, through the worker or in process; a failing one fails no cell."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from viobench import registry
from viobench.grid import make_cells, run_grid
from viobench.registry import register_model, unregister_model
from viobench.results import ResultRecord
from viobench.runner import run_cell

MINI = Path(__file__).parent / "data" / "kitti_mini"
STEP = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


class Counting:
    def reset(self, info, seed):
        self.n, self.valid = 0, 0

    def step(self, obs):
        self.n += 1
        self.valid += int(obs["image_valid"])
        return STEP

    def diagnostics(self):
        return {"steps": self.n, "valid": np.int64(self.valid), "fraction": np.float64(self.valid / self.n),
                "states": {"OK": self.n}, "tracked_ok_fraction": 0.75, "maps": 2, "realtime_factor": 1.5}


class Broken(Counting):
    def diagnostics(self):
        raise RuntimeError("no figures today")


class Silent(Counting):
    diagnostics = None


class Dies(Counting):
    def step(self, obs):
        if int(obs["index"]) == 3:
            import os
            import signal

            os.kill(os.getpid(), signal.SIGKILL)
        return super().step(obs)


@pytest.fixture(autouse=True)
def models():
    registry.list_models()
    for n, cls in {"t-count": Counting, "t-broken": Broken, "t-silent": Silent, "t-dies": Dies}.items():
        register_model(n, override=True)(cls)
    yield
    for n in ("t-count", "t-broken", "t-silent", "t-dies"):
        unregister_model(n)


def cells(models, corruption="none"):
    return make_cells(models, [corruption], sequences=["06"], dataset="kitti", root=MINI, frames=(0, 10),
                      progress=False)


@pytest.mark.parametrize("isolation", ["process", "none"])
def test_diagnostics_reach_the_record_as_plain_json(isolation):
    rec = run_cell(cells(["t-count"], "frame_omission")[0], isolation=isolation)
    assert rec.ok
    d = rec.diagnostics
    assert d["steps"] == 10 and 0 < d["valid"] <= 10 and d["states"] == {"OK": 10}
    assert type(d["valid"]) is int and type(d["fraction"]) is float  # numpy scalars made JSON-ready
    back = ResultRecord.from_json(rec.to_json())
    assert back.diagnostics == d


def test_a_failing_diagnostics_fails_no_cell_and_models_without_them_write_none(tmp_path):
    s = run_grid(cells(["t-broken", "t-silent"]), tmp_path, progress=False)
    by = {r.model["name"]: r for r in s.records}
    assert by["t-broken"].ok and "no figures today" in by["t-broken"].diagnostics["error"]
    assert by["t-silent"].ok and by["t-silent"].diagnostics is None
    (path,) = (tmp_path / "records").glob("t-silent_*.json")
    assert "diagnostics" not in json.loads(path.read_text())  # records of other models are unchanged


def test_a_record_with_diagnostics_that_are_not_an_object_is_refused():
    from viobench.results import RecordError

    rec = run_cell(cells(["t-count"])[0])
    d = json.loads(rec.to_json())
    d["diagnostics"] = [1, 2]
    with pytest.raises(RecordError, match="diagnostics"):
        ResultRecord.from_dict(d, "x.json")


def test_viobench_report_shows_the_tracking_figures(tmp_path):
    from viobench.report import write_report

    run_grid(cells(["t-count", "t-silent"]), tmp_path, progress=False)
    rep = write_report(tmp_path)
    text = (tmp_path / "report" / "README.md").read_text()
    assert "Tracking of t-count" in text and "Tracking of t-silent" not in text
    row = next(line for line in text.splitlines() if line.startswith("| none"))
    assert row.split("|")[2:5] == [" 75.0 ", " 2 ", " 1.50 "], row  # OK %, maps, real-time factor
    assert any(f.name.startswith("tracking_t-count") for f in rep.files)


def test_the_leaderboard_runs_table_shows_tracking_next_to_the_errors(tmp_path, capsys):
    from viobench.cli import main

    run_grid(cells(["t-count", "t-silent"]), tmp_path / "r", progress=False)
    assert main(["leaderboard", "--results", str(tmp_path / "r"), "--out", str(tmp_path / "lb"), "--no-plots",
                 "--reference-model", "none"]) == 0
    md = (tmp_path / "lb" / "LEADERBOARD.md").read_text()
    head = next(line for line in md.splitlines() if "Tracked OK %" in line).split("|")
    rows = {line.split("|")[1].strip(): line.split("|") for line in md.splitlines()
            if line.startswith("| t-count") or line.startswith("| t-silent")}
    i = [h.strip() for h in head].index("Tracked OK %")
    assert rows["t-count"][i].strip() == "75.0" and rows["t-count"][i + 1].strip() == "2"
    assert rows["t-silent"][i].strip() in ("-", "")


def test_a_worker_that_died_mid_cell_gives_no_diagnostics_and_the_grid_goes_on(tmp_path):
    s = run_grid(cells(["t-dies", "t-count"]), tmp_path, progress=False)
    by = {r.model["name"]: r for r in s.records}
    assert by["t-dies"].status["error_type"] == "WorkerCrashed" and by["t-dies"].diagnostics is None
    assert by["t-count"].ok and by["t-count"].diagnostics["steps"] == 10
