"""The model registry: `@register_model`, `create_model`, `list_models`, and the `viobench.models` entry points.

A model is any object with

    reset(info: SequenceInfo, seed: int) -> None      # a new episode; `info` holds no ground truth
    step(observation: dict) -> Estimate | array        # the relative camera-0 pose prev -> this frame

run only through the environment (`viobench.env`). `step` may return an `Estimate` or a bare 6-vector
(translation [m] then rotation vector [rad]).

Optional, for batched inference (`viobench run --batch N`, `viobench.batching`): a model class that also has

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
"""

from __future__ import annotations

import importlib.metadata
import inspect
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

ENTRY_POINT_GROUP = "viobench.models"
REQUIREMENTS = ("imu", "stereo")


@dataclass(frozen=True, eq=False)
class SequenceInfo:
    """What a model may know about a sequence before it starts: calibration and sensor layout, no ground truth."""

    name: str
    num_frames: int
    image_size: tuple[int, int]  # (width, height) of the images the model receives
    K: np.ndarray  # 3x3 intrinsics of camera 0 at that image size
    baseline_m: float  # stereo baseline (camera 1 sits at +baseline along camera 0's x)
    T_cam0_imu: np.ndarray | None  # IMU -> camera 0, None when unknown
    has_imu: bool
    stereo: bool  # whether observations carry `image_right`
    imu_window: int  # IMU samples per observation (padded)
    imu_rate_hz: float | None = None


@dataclass
class Estimate:
    """A model's output for one frame: relative pose (6,) and an optional 6x6 covariance (same order)."""

    pose: np.ndarray
    covariance: np.ndarray | None = None

    def as_action(self) -> dict[str, np.ndarray] | np.ndarray:
        pose = np.asarray(self.pose, dtype=np.float64).reshape(6)
        if self.covariance is None:
            return pose
        return {"pose": pose, "covariance": np.asarray(self.covariance, dtype=np.float64).reshape(6, 6)}


@runtime_checkable
class Model(Protocol):
    def reset(self, info: SequenceInfo, seed: int) -> None: ...

    def step(self, observation: dict[str, Any]) -> Estimate | np.ndarray: ...


@dataclass(frozen=True)
class ModelEntry:
    """One registered model: its factory and what it needs from the data."""

    name: str
    factory: Callable[..., Model]
    description: str = ""
    requires: tuple[str, ...] = ()
    source: str = "viobench"  # "viobench", or the distribution that registered it via an entry point
    defaults: dict[str, Any] = field(default_factory=dict)
    resources: dict[str, float] | None = None  # per cell, for distributed executors: num_cpus, num_gpus, memory


RESOURCE_KEYS = ("num_cpus", "num_gpus", "memory")


_REGISTRY: dict[str, ModelEntry] = {}
_ENTRY_POINTS_LOADED = False
_BUILTINS_LOADED = False


def register_model(name: str, *, description: str = "", requires: tuple[str, ...] | list[str] = (),
                   override: bool = False, resources: dict[str, float] | None = None, **defaults: Any) -> Callable:
    """Decorator registering a model class or factory under `name`.

    `requires` lists what the model needs: "imu" and/or "stereo"; the runner refuses clearly when a
    sequence lacks it. `resources` ({"num_cpus": 1, "num_gpus": 0.25, "memory": bytes}) is what one cell
    needs from a distributed executor; it is not part of the configuration. Keyword `defaults` are passed to
    the factory unless `create_model` overrides them.
    """
    bad = [r for r in requires if r not in REQUIREMENTS]
    if bad:
        raise ValueError(f"model {name!r}: unknown requirement(s) {bad}; choose from {list(REQUIREMENTS)}")
    if not name or not isinstance(name, str):
        raise ValueError(f"a model name must be a non-empty string, got {name!r}")
    if resources is not None:
        bad = [k for k in resources if k not in RESOURCE_KEYS]
        if bad or any(not isinstance(v, (int, float)) or v < 0 for v in resources.values()):
            raise ValueError(f"model {name!r}: resources must map {list(RESOURCE_KEYS)} to non-negative numbers, "
                             f"got {resources!r}")
        resources = {k: float(v) for k, v in resources.items()}

    def decorate(factory: Callable[..., Model]) -> Callable[..., Model]:
        if name in _REGISTRY and not override and _REGISTRY[name].factory is not factory:
            raise ValueError(f"model {name!r} is already registered (by {_REGISTRY[name].source}); "
                             "pass override=True to replace it")
        doc = description or (inspect.getdoc(factory) or "").split("\n", 1)[0]
        _REGISTRY[name] = ModelEntry(name, factory, doc, tuple(requires), _current_source, dict(defaults),
                                     resources)
        return factory

    return decorate


_current_source = "viobench"


def unregister_model(name: str) -> None:
    """Remove a model (tests and interactive use)."""
    _REGISTRY.pop(name, None)


def _load_builtins() -> None:
    global _BUILTINS_LOADED
    if not _BUILTINS_LOADED:
        _BUILTINS_LOADED = True
        import viobench.baselines  # noqa: F401  (registers the built-in models)


def _load_entry_points() -> None:
    global _ENTRY_POINTS_LOADED, _current_source
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(getattr(ep, "dist", None), "name", None) or ep.value.split(":")[0]
        _current_source = dist
        try:
            obj = ep.load()
            if ep.name not in _REGISTRY:
                if inspect.isclass(obj):
                    register_model(ep.name)(obj)
                elif callable(obj) and not inspect.signature(obj).parameters:
                    obj()  # a hook that calls register_model itself
                    if ep.name not in _REGISTRY and not any(e.source == dist for e in _REGISTRY.values()):
                        raise ValueError(f"entry point {ep.name!r} = {ep.value} registered no model")
                elif callable(obj):
                    register_model(ep.name)(obj)
        except Exception as e:  # a broken plugin must not break viobench; say which one
            raise RuntimeError(f"could not load model entry point {ep.name!r} = {ep.value} "
                               f"from {dist}: {e}") from e
        finally:
            _current_source = "viobench"


def _ensure_loaded() -> None:
    _load_builtins()
    _load_entry_points()


def reload_entry_points() -> None:
    """Forget which entry points were loaded and load them again (after installing a plugin)."""
    global _ENTRY_POINTS_LOADED
    _ENTRY_POINTS_LOADED = False
    _load_entry_points()


def list_models() -> list[str]:
    """Names of all registered models, sorted."""
    _ensure_loaded()
    return sorted(_REGISTRY)


def get_model_entry(name: str) -> ModelEntry:
    """The registry entry of a model, or a KeyError listing the known names."""
    _ensure_loaded()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown model {name!r}; registered models: {', '.join(sorted(_REGISTRY)) or 'none'}") from None


def create_model(name: str, **cfg: Any) -> Model:
    """Build a registered model with its defaults updated by `cfg`."""
    entry = get_model_entry(name)
    kwargs = {**entry.defaults, **cfg}
    try:
        model = entry.factory(**kwargs)
    except TypeError as e:
        raise TypeError(f"model {name!r} does not accept configuration {sorted(cfg)}: {e}") from e
    for method in ("reset", "step"):
        if not callable(getattr(model, method, None)):
            raise TypeError(f"model {name!r} built by {entry.factory!r} has no {method}() method")
    return model


def as_estimate(out: Estimate | np.ndarray | tuple | dict) -> Estimate:
    """Normalise what a model's step returned into an `Estimate` (a clear error for anything else)."""
    if isinstance(out, Estimate):
        est = out
    elif isinstance(out, dict):
        est = Estimate(out["pose"], out.get("covariance"))
    elif isinstance(out, tuple) and len(out) == 2:
        est = Estimate(*out)
    else:
        est = Estimate(out)
    pose = np.asarray(est.pose, dtype=np.float64)
    if pose.shape != (6,):
        raise ValueError(f"a model's estimate must be 6 numbers (translation, rotation vector), got shape {pose.shape}")
    cov = None if est.covariance is None else np.asarray(est.covariance, dtype=np.float64)
    if cov is not None and cov.shape != (6, 6):
        raise ValueError(f"an estimate's covariance must be 6x6, got shape {cov.shape}")
    return Estimate(pose, cov)


def sequence_info(env) -> SequenceInfo:
    """The `SequenceInfo` a model gets for a (possibly wrapped) `ReplayEnv`: no poses, no ground truth."""
    base = env.unwrapped
    seq = base.sequence
    w, h = base.image_size
    nw, nh = base.native_size
    K = seq.calib.K
    K[0] *= w / nw  # intrinsics follow a resized image
    K[1] *= h / nh
    imu = seq.imu
    return SequenceInfo(name=seq.name, num_frames=len(seq), image_size=(w, h), K=K,
                        baseline_m=seq.calib.baseline_m, T_cam0_imu=seq.calib.T_cam0_imu,
                        has_imu=imu is not None, stereo=base.stereo, imu_window=base.K,
                        imu_rate_hz=None if imu is None else (imu.nominal_rate_hz or imu.rate_hz))
