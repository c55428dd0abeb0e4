"""The model registry: `@register_model`, `create_model`, `list_models`, and the `viobench.models` entry points.

A model is any object with

    reset(info: SequenceInfo, seed: int) -> None      # a new episode; `info` holds no ground truth
    step(observation: dict) -> Estimate | array        # the relative camera-0 pose prev -> this frame

run only through the environment (`viobench.env`). `step` may return an `Estimate` or a bare 6-vector
(translation [m] then rotation vector [rad]).

Optional, for batched inference (`viobench run --batch N`, `viobench.tasks`): a model class that also has

    reset_batch(infos: list[SequenceInfo], seeds: list[int]) -> None      # B episodes at once (slots 0..B-1)
    step_batch(observations: list[dict | None]) -> list[Estimate | array]  # one frame of every slot

is stepped over several cells (sequences, seeds, corruptions) together. `observations[i]` is None once slot
i's episode is over (a shorter sequence, or a failed cell): its output is ignored. Slot i's outputs must
equal what `reset(infos[i], seeds[i])` then `step` would give, so records equal batch size 1.

`register_model(..., resources={"num_cpus": 1, "num_gpus": 0.25})` declares what one cell of the model
needs from a distributed executor (`viobench.ray_executor`); the default is one CPU. A third-party package registers models without touching
viobench by declaring an entry point in the group `viobench.models` whose object is either a model class
or factory (registered under the entry point's name) or a zero-argument function that calls
`register_model` itself. See docs/ADDING_A_MODEL.md.

Plugin policy (models here and corruptions in `viobench.corruptions.registry`): a plugin that fails to load,
or that registers a name already taken, is skipped with a `PluginWarning` naming its entry point and
distribution; everything else works, the first registration of a name is kept, and asking for the skipped
plugin's name raises a `PluginError` (a KeyError) naming the plugin, with the original exception as its cause.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import inspect
from typing import Any, Callable

from viobench.model_api import (REQUIREMENTS, RESOURCE_KEYS, _REGISTRY, Estimate, Model, ModelEntry,  # noqa: F401
                                SequenceInfo, as_estimate, register_model, sequence_info, unregister_model)
from viobench.plugins import (PluginError, PluginFailure, PluginWarning, current_source, entry_points,  # noqa: F401
                              failures_note, load_plugin)

ENTRY_POINT_GROUP = "viobench.models"
_FAILURES: dict[str, PluginFailure] = {}  # entry point name -> why that model plugin was skipped
_ENTRY_POINTS_LOADED = False
_BUILTINS_LOADED = False


def _load_builtins() -> None:
    global _BUILTINS_LOADED
    if not _BUILTINS_LOADED:
        _BUILTINS_LOADED = True
        import viobench.baselines  # noqa: F401  (registers the built-in models)


def _takes_arguments(obj: Callable) -> bool:
    try:
        return bool(inspect.signature(obj).parameters)
    except (TypeError, ValueError):  # no signature (a builtin): treat it as a factory
        return True


def _load_model_plugin(ep: importlib.metadata.EntryPoint) -> None:
    """Register what entry point `ep` names (a class, a factory, or a function registering models)."""
    obj = ep.load()
    existing = _REGISTRY.get(ep.name)
    if existing is not None and existing.factory is obj:  # registered by its own decorator
        if existing.source == "viobench" and current_source() != "viobench":  # imported before: name the plugin
            _REGISTRY[ep.name] = dataclasses.replace(existing, source=current_source())
        return
    if inspect.isclass(obj) or (callable(obj) and _takes_arguments(obj)):
        register_model(ep.name)(obj)
    elif callable(obj):
        obj()  # a hook that calls register_model itself
        if ep.name not in _REGISTRY and not any(e.source == current_source() for e in _REGISTRY.values()):
            raise ValueError(f"entry point {ep.name!r} = {ep.value} registered no model")
    else:
        raise TypeError(f"entry point {ep.value} is a {type(obj).__name__}, not a model class, a factory or a "
                        "function registering models")


def _load_entry_points() -> None:
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    for ep in entry_points(ENTRY_POINT_GROUP):
        load_plugin(ep, "model", _load_model_plugin, _FAILURES, _REGISTRY)  # a broken plugin warns, nothing more


def _ensure_loaded() -> None:
    _load_builtins()
    _load_entry_points()


def reload_entry_points() -> None:
    """Forget which entry points were loaded and load them again (after installing a plugin)."""
    global _ENTRY_POINTS_LOADED
    _ENTRY_POINTS_LOADED = False
    _FAILURES.clear()
    _load_entry_points()


def list_models() -> list[str]:
    """Names of all registered models, sorted."""
    _ensure_loaded()
    return sorted(_REGISTRY)


def get_model_entry(name: str) -> ModelEntry:
    """The registry entry of a model; a KeyError listing the known names, or a PluginError if its plugin broke."""
    _ensure_loaded()
    if name in _REGISTRY:
        return _REGISTRY[name]
    if name in _FAILURES:
        raise _FAILURES[name].lookup_error("model", name) from _FAILURES[name].error
    raise KeyError(f"unknown model {name!r}; registered models: {', '.join(sorted(_REGISTRY)) or 'none'}"
                   + failures_note(_FAILURES)) from None


def create_model(name: str, **cfg: Any) -> Model:
    """Build a registered model with its defaults updated by `cfg`."""
    from viobench.model_host import build_model

    entry = get_model_entry(name)
    return build_model(entry, {**entry.defaults, **cfg})


def install_entries(entries) -> None:
    """Make this process's registry hold `entries` (a distributed worker takes its driver's)."""
    _ensure_loaded()
    for e in entries:
        _REGISTRY[e.name] = e
