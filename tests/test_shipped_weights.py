"""The package's shipped `proposed` weights load and run a whole test sequence under every degradation."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from viobench.baselines import learned as L
from viobench.geometry import invert
from viobench.runner import make_cells, run_cell

SHIPPED = L.PACKAGE_WEIGHTS / "proposed.pt"


def test_the_package_ships_proposed_weights():
    assert SHIPPED.is_file(), f"{SHIPPED} is missing: the quickstart's main job needs it"
    meta = json.loads(L.sidecar_path(SHIPPED).read_text())
    assert meta["model"] == "proposed" and meta["dtype"] == "float16"
    assert meta["recipe"]["sequences"] == ["00", "01", "02", "05", "06", "08", "09"]  # never the test split
    net, _ = L.load_weights(SHIPPED, "proposed")  # checksum, config and every tensor checked
    assert sum(p.numel() for p in net.parameters()) == 6_894_865


def test_shipped_weights_are_found_without_training(tmp_path, monkeypatch):
    monkeypatch.setenv("VIOBENCH_WEIGHTS", str(tmp_path / "empty"))
    assert L.find_weights("proposed") == SHIPPED
    assert L.preflight(["proposed"]) == []


@pytest.mark.slow
def test_shipped_weights_run_sequence_04_under_all(prepared_04, tmp_path, monkeypatch):
    monkeypatch.setenv("VIOBENCH_WEIGHTS", str(tmp_path / "empty"))
    cell = make_cells(["proposed"], ["all"], sequences=["04"], root=str(prepared_04), progress=False)[0]
    rec = run_cell(cell)
    assert rec.status["state"] == "ok", rec.status
    assert rec.timing["frames"] == 271
    from viobench.data import open_sequence

    P = np.asarray(open_sequence("04", root=prepared_04).poses)
    steps = np.linalg.norm((invert(P[:-1]) @ P[1:])[:, :3, 3], axis=1)
    # oracle: a model that predicts no motion has an RPE-trans of the mean step length (1.46 m on 04)
    assert rec.metrics["rpe_trans_m"] < 0.5 * steps.mean(), rec.metrics
    assert rec.metrics["t_rel_pct"] < 50.0, rec.metrics
    assert np.isfinite(rec.metrics["nees_mean"])  # the filter reports a covariance
