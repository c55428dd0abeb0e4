"""The model registry with third-party models defined here: the decorator, create_model, entry points
(through a stubbed `importlib.metadata.entry_points`) and the runner's refusal of unmet requirements."""

from __future__ import annotations

import importlib.metadata
import sys
import types

import numpy as np
import pytest

from viobench import registry
from viobench.registry import (Estimate, as_estimate, create_model, get_model_entry, list_models,
                               register_model, reload_entry_points, unregister_model)


MISSING = object()  # an entry point whose object the module lacks


class ThirdParty:
    """A third-party model: moves forward."""

    def __init__(self, speed: float = 1.0):
        self.speed = speed

    def reset(self, info, seed):
        self.seed = seed

    def step(self, obs):
        return np.array([0.0, 0.0, self.speed, 0.0, 0.0, 0.0])


@pytest.fixture
def entry_points(monkeypatch):
    """Serve the given entry points for the `viobench.models` group; restore the real ones afterwards."""
    list_models()  # the built-ins first
    real = importlib.metadata.entry_points
    served: list[importlib.metadata.EntryPoint] = []
    added: list[str] = []

    def fake(**params):
        if params.get("group") == registry.ENTRY_POINT_GROUP:
            return importlib.metadata.EntryPoints(served)
        return real(**params)

    monkeypatch.setattr(importlib.metadata, "entry_points", fake)

    def serve(module_name: str, **objects):
        mod = types.ModuleType(module_name)
        for k, v in objects.items():
            if v is not MISSING:
                setattr(mod, k, v)
        sys.modules[module_name] = mod
        served[:] = [importlib.metadata.EntryPoint(name=k.lower().replace("_", "-"), value=f"{module_name}:{k}",
                                                   group=registry.ENTRY_POINT_GROUP) for k in objects]
        added.extend(ep.name for ep in served)
        reload_entry_points()

    yield serve
    for n in added:
        unregister_model(n)
    for m in [m for m in sys.modules if m.startswith("tp_plugin")]:
        del sys.modules[m]
    monkeypatch.undo()
    reload_entry_points()


def test_decorator_create_and_list():
    register_model("tp-forward", requires=("imu",), speed=2.0)(ThirdParty)
    try:
        assert "tp-forward" in list_models()
        e = get_model_entry("tp-forward")
        assert e.requires == ("imu",) and e.defaults == {"speed": 2.0} and e.source == "viobench"
        assert e.description == "A third-party model: moves forward."
        assert create_model("tp-forward").speed == 2.0 and create_model("tp-forward", speed=5.0).speed == 5.0
        with pytest.raises(TypeError, match="does not accept configuration"):
            create_model("tp-forward", colour="red")
        with pytest.raises(ValueError, match="already registered"):
            register_model("tp-forward")(lambda: ThirdParty())
        register_model("tp-forward", override=True)(ThirdParty)
        assert get_model_entry("tp-forward").requires == ()
    finally:
        unregister_model("tp-forward")
    with pytest.raises(KeyError, match="unknown model 'tp-forward'"):
        get_model_entry("tp-forward")
    with pytest.raises(ValueError, match="unknown requirement"):
        register_model("tp-x", requires=("lidar",))


def test_create_model_checks_the_protocol():
    register_model("tp-broken")(lambda: object())
    try:
        with pytest.raises(TypeError, match="has no reset"):
            create_model("tp-broken")
    finally:
        unregister_model("tp-broken")


def test_as_estimate_normalises_outputs():
    assert as_estimate(np.zeros(6)).covariance is None
    assert as_estimate({"pose": np.zeros(6), "covariance": np.eye(6)}).covariance.shape == (6, 6)
    assert as_estimate((np.zeros(6), None)).pose.shape == (6,)
    assert isinstance(as_estimate(Estimate(np.ones(6))), Estimate)
    with pytest.raises(ValueError, match="6 numbers"):
        as_estimate(np.zeros(3))


def test_entry_point_class(entry_points):
    entry_points("tp_plugin_a", Third_Party=ThirdParty)
    e = get_model_entry("third-party")
    assert e.source == "tp_plugin_a" and e.factory is ThirdParty
    assert create_model("third-party").step({}).shape == (6,)


def test_entry_point_hook_registering_several(entry_points):
    def hook():
        register_model("tp-hook-1")(ThirdParty)
        register_model("tp-hook-2", speed=3.0)(ThirdParty)

    try:
        entry_points("tp_plugin_b", tp_hooks=hook)
        assert {"tp-hook-1", "tp-hook-2"} <= set(list_models())
        assert get_model_entry("tp-hook-2").source == "tp_plugin_b"
    finally:
        unregister_model("tp-hook-1")
        unregister_model("tp-hook-2")


def test_broken_entry_point_names_itself(entry_points):
    with pytest.raises(RuntimeError, match=r"could not load model entry point 'missing' = tp_plugin_c:Missing"):
        entry_points("tp_plugin_c", Missing=MISSING)


def test_third_party_model_runs_in_the_grid(entry_points, tmp_path):
    """A plugin model end to end on kitti_mini; a stereo requirement the data lacks is refused clearly."""
    from pathlib import Path

    from viobench.runner import make_cells, run_grid

    class Arc(ThirdParty):
        def step(self, obs):
            return np.array([0.0, 0.0, self.speed, 0.0, 0.02, 0.0])

    entry_points("tp_plugin_d", Arc=Arc)
    register_model("tp-stereo", requires=("stereo",))(Arc)
    try:
        mini = Path(__file__).parent / "data" / "kitti_mini"
        cells = make_cells(["arc", "tp-stereo"], sequences=["06"], dataset="kitti", root=mini, frames=(0, 10),
                           progress=False)
        s = run_grid(cells, tmp_path, progress=False)
        by = {r.model["name"]: r for r in s.records}
        assert by["arc"].ok and by["arc"].model["source"] == "tp_plugin_d"
        assert not by["tp-stereo"].ok and "requires stereo" in by["tp-stereo"].reason
    finally:
        unregister_model("tp-stereo")
