"""The plugin policy, shared by the model and the corruption registries: a plugin (an entry point) that fails
to load, or that registers a name already taken, is skipped with a `PluginWarning` naming its entry point and
distribution; everything else works, the first registration of a name is kept, and asking for the skipped
plugin's name raises a `PluginError` (a KeyError) naming the plugin, with the original exception as its cause.
"""

from __future__ import annotations

import importlib.metadata
import warnings
from collections.abc import Container
from dataclasses import dataclass
from typing import Any, Callable


class PluginWarning(UserWarning):
    """A plugin (an entry point) failed to load or clashed with a registered name, and was skipped."""


class PluginError(KeyError):
    """A name was asked for whose plugin failed to load; the message names the plugin and why."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class _PluginClash(ValueError):
    """A plugin registered a name that was taken already (the message says by whom)."""


@dataclass(frozen=True)
class PluginFailure:
    """Why one entry point was skipped: its description, the reason, and the original exception."""

    plugin: str
    reason: str
    error: BaseException

    def lookup_error(self, kind: str, name: str) -> PluginError:
        """The error of asking for `name`, which only this plugin provides (raise it `from self.error`)."""
        return PluginError(f"{kind} {name!r} comes from the {kind} plugin {self.plugin}, which was skipped: "
                           f"{self.reason}")


def plugin_distribution(ep: importlib.metadata.EntryPoint) -> str:
    """The distribution declaring entry point `ep`, or its module when it has none (e.g. a stub)."""
    return getattr(getattr(ep, "dist", None), "name", None) or ep.value.split(":")[0]


def describe_plugin(ep: importlib.metadata.EntryPoint) -> str:
    """`ep` as a warning names it: `entry point NAME = VALUE of distribution DIST`."""
    dist = getattr(getattr(ep, "dist", None), "name", None)
    owner = f"distribution {dist!r}" if dist else f"module {ep.value.split(':')[0]!r} (no distribution)"
    return f"entry point {ep.name} = {ep.value} of {owner}"


def entry_points(group: str) -> list[importlib.metadata.EntryPoint]:
    """The installed entry points of `group`."""
    return list(importlib.metadata.entry_points(group=group))


_current_source = "viobench"  # ModelEntry.source of what registers now: the distribution of a plugin being loaded
_current_plugin: str | None = None  # `describe_plugin` of the plugin being loaded, for clash messages


def clash_error(kind: str, name: str, registered_by: str, hint: str) -> ValueError:
    """The error of registering `name` twice: inside a plugin's load, a clash of that plugin."""
    if _current_plugin is not None:
        return _PluginClash(f"it registers {kind} {name!r}, which is already registered (by {registered_by}); "
                            "that one is kept")
    return ValueError(f"{kind} {name!r} is already registered (by {registered_by}); {hint}")


def load_plugin(ep: importlib.metadata.EntryPoint, kind: str, load: Callable[[Any], None],
                failures: dict[str, PluginFailure], registered: Container[str]) -> bool:
    """Run `load(ep)` as plugin `ep`; a failure or clash warns, is kept in `failures` and gives False.

    `registered` holds the names registered so far, to say whether asking for `ep.name` will fail."""
    global _current_source, _current_plugin
    saved = _current_source, _current_plugin
    _current_source, _current_plugin = plugin_distribution(ep), describe_plugin(ep)
    try:
        load(ep)
    except Exception as e:
        reason = str(e) if isinstance(e, _PluginClash) else f"it failed to load: {type(e).__name__}: {e}"
        failures[ep.name] = failure = PluginFailure(describe_plugin(ep), reason, e)
        then = f"; asking for {kind} {ep.name!r} raises this error" if ep.name not in registered else ""
        warnings.warn(f"viobench: skipped the {kind} plugin {failure.plugin}: {reason}{then}; everything else "
                      "works", PluginWarning, stacklevel=3)
        return False
    finally:
        _current_source, _current_plugin = saved
    failures.pop(ep.name, None)
    return True


def failures_note(failures: dict[str, PluginFailure]) -> str:
    """A sentence for 'unknown name' errors listing the plugins that were skipped ('' when none)."""
    if not failures:
        return ""
    return " (skipped plugins: " + "; ".join(f"{f.plugin}: {f.reason}" for f in failures.values()) + ")"


def current_source() -> str:
    """What registers now: the distribution of the plugin being loaded, else "viobench"."""
    return _current_source
