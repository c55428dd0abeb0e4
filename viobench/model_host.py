"""Calling a model: build it, reset it and step it for one or several slots, turning what it returns into
plain arrays and what it raises into `ModelCallError`.

`ModelCaller` is the one place where a model's methods are called. The worker process runs it
(`viobench.worker_main`); `InProcessHost` runs it in the runner's own process (`--isolation none`, for
debugging and for the benchmarks' baseline). The runner drives either through the same interface:

    host.start()                       -> whether the model batches
    host.reset(infos, seeds)           -> seconds
    host.step(observations)            -> StepResult (observations[i] None: slot i is over)
    host.diagnostics()                 -> what the model reports of each slot's episode (or None each)
    host.close()                       -> the model process's memory figures (or {})

A model may define `diagnostics() -> dict` (one slot) or `diagnostics_batch() -> list[dict]`: numbers and
short strings about the episode just run (tracking rate, maps, ...), stored in the record's `diagnostics`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np


class ModelCallError(Exception):
    """A call into the model raised: which call, the exception's type name and its 'Type: message' text."""

    def __init__(self, call: str, error_type: str, text: str):
        super().__init__(f"{call} raised {text}")
        self.call, self.error_type, self.text = call, error_type, text


@dataclass
class StepResult:
    """One step of every slot: poses (B, 6), covariances (B, 6, 6) (NaN: none given), a per-slot error of
    turning the model's output into an estimate ((type, text) or None), and the model's own seconds."""

    poses: np.ndarray
    covariances: np.ndarray
    has_cov: np.ndarray
    slot_errors: list
    seconds: float


def _text(e: BaseException) -> str:
    return f"{type(e).__name__}: {str(e) or repr(e)}"


def build_model(entry, config: dict[str, Any]):
    """The model of a registry entry with its full configuration (a clear TypeError for a bad one)."""
    try:
        model = entry.factory(**config)
    except TypeError as e:
        raise TypeError(f"model {entry.name!r} does not accept configuration {sorted(config)}: {e}") from e
    for method in ("reset", "step"):
        if not callable(getattr(model, method, None)):
            raise TypeError(f"model {entry.name!r} built by {entry.factory!r} has no {method}() method")
    return model


def supports_batching(model_or_factory: Any) -> bool:
    """Whether a model (or its registered class) has both `reset_batch` and `step_batch`."""
    return all(callable(getattr(model_or_factory, m, None)) for m in ("reset_batch", "step_batch"))


class ModelCaller:
    """Calls one model for `slots` slots: `step`/`reset` with one slot, `step_batch`/`reset_batch` with more."""

    def __init__(self, model: Any, slots: int):
        self.model, self.slots = model, int(slots)
        self.batched = self.slots > 1
        if self.batched and not supports_batching(model):
            raise TypeError(f"{type(model).__name__} has no reset_batch/step_batch for {self.slots} slots")

    def reset(self, infos: list, seeds: list[int]) -> float:
        t0 = time.perf_counter()
        try:
            if self.batched:
                self.model.reset_batch(list(infos), list(seeds))
            else:
                self.model.reset(infos[0], seeds[0])
        except Exception as e:
            raise ModelCallError("model.reset_batch" if self.batched else "model.reset", type(e).__name__,
                                 _text(e)) from e
        return time.perf_counter() - t0

    def step(self, observations: list) -> StepResult:
        from viobench.model_api import as_estimate

        B = self.slots
        call = "model.step_batch" if self.batched else "model.step"
        perf = time.perf_counter
        try:
            t0 = perf()
            if self.batched:
                outs = list(self.model.step_batch(observations))
                dt = perf() - t0
                if len(outs) != B:
                    raise ValueError(f"step_batch returned {len(outs)} estimates for {B} observations")
            else:
                outs = [self.model.step(observations[0])]
                dt = perf() - t0
        except Exception as e:
            raise ModelCallError(call, type(e).__name__, _text(e)) from e
        poses = np.zeros((B, 6))
        covs = np.full((B, 6, 6), np.nan)
        has_cov = np.zeros(B, dtype=bool)
        errors: list = [None] * B
        for i, out in enumerate(outs):
            if observations[i] is None:
                continue
            try:
                est = as_estimate(out)
            except Exception as e:
                errors[i] = (type(e).__name__, _text(e))
                continue
            poses[i] = est.pose
            if est.covariance is not None:
                covs[i] = est.covariance
                has_cov[i] = True
        return StepResult(poses, covs, has_cov, errors, dt)

    def diagnostics(self) -> list:
        """Each slot's `diagnostics()` (JSON-ready), None where the model has none; raises ModelCallError."""
        name = "diagnostics_batch" if self.batched else "diagnostics"
        fn = getattr(self.model, name, None)
        if not callable(fn):
            return [None] * self.slots
        try:
            out = fn()
            out = list(out) if self.batched else [out]
            if len(out) != self.slots:
                raise ValueError(f"{name} returned {len(out)} entries for {self.slots} slots")
            from viobench.results import jsonable

            return [None if d is None else jsonable(dict(d)) for d in out]
        except Exception as e:
            raise ModelCallError(f"model.{name}", type(e).__name__, _text(e)) from e


class InProcessHost:
    """A model in the runner's own process (`isolation="none"`): no isolation, no limits, nothing copied."""

    isolation = "none"

    def __init__(self, entry, config: dict[str, Any], slots: int = 1, factory=None):
        self.entry, self.config, self.slots, self.factory = entry, dict(config), int(slots), factory
        self.caller: ModelCaller | None = None
        self.batching = False

    def start(self) -> bool:
        model = self.factory() if self.factory is not None else build_model(self.entry, self.config)
        self.batching = supports_batching(model)
        if self.slots > 1 and not self.batching:
            return False
        self.caller = ModelCaller(model, self.slots)
        return True

    def reset(self, infos: list, seeds: list[int]) -> float:
        return self.caller.reset(infos, seeds)

    def step(self, observations: list) -> StepResult:
        return self.caller.step(observations)

    def diagnostics(self) -> list:
        return self.caller.diagnostics()

    def close(self) -> dict:
        self.caller = None
        return {}
