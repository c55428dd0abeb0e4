"""The model registry with third-party models defined here: the decorator, create_model, entry points
(through a stubbed `importlib.metadata.entry_points`), the plugin policy (a broken or clashing plugin warns,
naming itself, and breaks nothing else) and the runner's refusal of unmet requirements."""

from __future__ import annotations

import importlib.metadata
import re
import sys
import types

import numpy as np
import pytest

from viobench import registry
from viobench.registry import (Estimate, PluginError, PluginWarning, as_estimate, create_model, get_model_entry,
                               list_models, register_model, reload_entry_points, unregister_model)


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
    before = set(list_models())  # the built-ins first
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
        if n not in before:  # a plugin that clashed with a built-in must not take the built-in with it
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


def test_broken_entry_point_warns_naming_itself_and_breaks_nothing_else(entry_points):
    with pytest.warns(PluginWarning, match=r"skipped the model plugin entry point missing = tp_plugin_c:Missing "
                      r"of module 'tp_plugin_c' .*AttributeError") as caught:
        entry_points("tp_plugin_c", Missing=MISSING, Third_Party=ThirdParty)
    assert len([w for w in caught if issubclass(w.category, PluginWarning)]) == 1  # the good one loads quietly
    assert {"stereo-vo", "third-party"} <= set(list_models()) and "missing" not in list_models()
    assert create_model("third-party").step({}).shape == (6,)
    for ask in (get_model_entry, create_model):
        with pytest.raises(PluginError, match=r"model 'missing' comes from the model plugin entry point "
                           r"missing = tp_plugin_c:Missing .*AttributeError: module 'tp_plugin_c' has no "
                           r"attribute") as e:
            ask("missing")
        assert isinstance(e.value, KeyError) and isinstance(e.value.__cause__, AttributeError)
    with pytest.raises(KeyError, match=r"unknown model 'misspelt'.*skipped plugins: entry point missing"):
        get_model_entry("misspelt")


def test_broken_entry_point_leaves_the_cli_working(entry_points, capsys):
    from viobench.cli import main

    def hook():
        raise RuntimeError("tp_plugin_f is broken on purpose")

    with pytest.warns(PluginWarning, match="entry point tp-hook = tp_plugin_f:tp_hook"):
        entry_points("tp_plugin_f", tp_hook=hook)
    assert main(["list", "models"]) == 0
    assert re.search(r"^stereo-vo\s+requires stereo", capsys.readouterr().out, flags=re.M)
    assert main(["run", "--model", "tp-hook", "--sequences", "04", "--frames", "0:5"]) == 2
    err = capsys.readouterr().err
    assert ("viobench: error: model 'tp-hook' comes from the model plugin entry point "
            "tp-hook = tp_plugin_f:tp_hook") in err
    assert "RuntimeError: tp_plugin_f is broken on purpose" in err


def test_clash_names_the_plugin_and_keeps_the_first(entry_points):
    class Impostor(ThirdParty):
        """Not the built-in stereo VO."""

    def hook():
        register_model("stereo-vo")(Impostor)

    builtin = get_model_entry("stereo-vo")
    with pytest.warns(PluginWarning) as caught:
        entry_points("tp_plugin_g", Stereo_Vo=Impostor, tp_clash=hook)
    messages = sorted(str(w.message) for w in caught if issubclass(w.category, PluginWarning))
    assert len(messages) == 2, messages
    for m, ep in zip(messages, ("stereo-vo = tp_plugin_g:Stereo_Vo", "tp-clash = tp_plugin_g:tp_clash")):
        assert f"skipped the model plugin entry point {ep} of module 'tp_plugin_g'" in m
        assert "it registers model 'stereo-vo', which is already registered (by viobench (viobench.baselines." in m
    assert get_model_entry("stereo-vo") is builtin
    with pytest.raises(PluginError, match=r"model 'tp-clash' comes from .* it registers model 'stereo-vo'"):
        get_model_entry("tp-clash")


def test_script_registration_then_plugin_of_the_same_name(entry_points):
    """A script's model registered before the plugins load keeps its name; the plugin is the one blamed."""
    class Other(ThirdParty):
        """Another model."""

    register_model("tp-mine")(ThirdParty)
    try:
        with pytest.warns(PluginWarning, match=r"entry point tp-mine = tp_plugin_h:Tp_Mine of module 'tp_plugin_h'"
                          r".*already registered \(by test_registry.ThirdParty\)"):
            entry_points("tp_plugin_h", Tp_Mine=Other)
        assert get_model_entry("tp-mine").factory is ThirdParty
        with pytest.raises(ValueError, match=r"model 'third-party' is already registered \(by the plugin "
                           r"'tp_plugin_i'\); pass override=True"):
            entry_points("tp_plugin_i", Third_Party=ThirdParty)
            register_model("third-party")(Other)
    finally:
        unregister_model("tp-mine")


def test_third_party_model_runs_in_the_grid(entry_points, tmp_path):
    """A plugin model end to end on kitti_mini; a stereo requirement the data lacks is refused clearly."""
    from pathlib import Path

    from viobench.grid import make_cells, run_grid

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
