"""The cells of a board: its grid (conditions x sequences x seeds) and each model's cells on it, as arrays.

    protocol_grid(protocol) -> Grid, protocol_coords(protocol) -> coords   a named protocol's cells
    observed_grid(records) -> Grid, record_coords                          the union of what the records hold
    model_cells(records, grid, coords) -> {model: ModelCells}

A cell is (condition, sequence, seed); a unit is a (sequence, seed) pair, the thing the intervals resample.
Arrays are indexed (sequence, seed, condition) in the grid's order (sequences and seeds sorted, conditions
clean first in the paper's order), so nothing computed from them depends on the order of the records.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from viobench.labels import model_label
from viobench.protocols import Protocol
from viobench.tables import CLEAN, condition_label, order_conditions

Coords = Callable[[Any], "tuple[str, str, Any] | None"]   # a record -> (condition, sequence, seed) or None


@dataclass(frozen=True)
class Grid:
    """The cells every model of a board should have: conditions x sequences x seeds."""

    conditions: tuple[str, ...]          # condition labels (tables.condition_label), clean first
    sequences: tuple[str, ...]
    seeds: tuple[Any, ...]
    protocol: Protocol | None = None

    @property
    def cells_per_model(self) -> int:
        return len(self.conditions) * len(self.sequences) * len(self.seeds)

    @property
    def clean(self) -> int | None:
        """The index of the clean condition, None where the grid has none."""
        return self.conditions.index(CLEAN) if CLEAN in self.conditions else None

    @property
    def corruptions(self) -> dict[str, list[int]]:
        """Each corruption (the condition without its severity) -> the indices of its severities' conditions."""
        out: dict[str, list[int]] = {}
        for i, c in enumerate(self.conditions):
            if c != CLEAN:
                out.setdefault(c.partition("@")[0], []).append(i)
        return out


def _seed_key(s: Any) -> tuple:
    return (s is None, s if isinstance(s, (int, float)) else str(s))


def protocol_grid(p: Protocol) -> Grid:
    conds = order_conditions(condition_label(c, s) for c, s in p.conditions())
    return Grid(tuple(conds), tuple(sorted(p.sequences)), tuple(sorted(p.seeds)), p)


def protocol_coords(p: Protocol) -> Coords:
    """A record's cell of protocol `p` (its severity 3 is the paper's setting), or None."""
    def coords(r: Any) -> tuple[str, str, Any] | None:
        k = p.key({"corruption": r.corruption, "dataset": r.dataset, "alignment": r.alignment})
        return None if k is None else (condition_label(k[0], k[1]), k[2], k[3])
    return coords


def record_coords(r: Any) -> tuple[str, str, Any]:
    return (condition_label(r.corruption["spec"], r.corruption.get("severity")), r.dataset["sequence"],
            r.corruption.get("seed"))


def observed_grid(records: Iterable[Any]) -> Grid:
    cs = [record_coords(r) for r in records]
    return Grid(tuple(order_conditions(c for c, _, _ in cs)), tuple(sorted({q for _, q, _ in cs})),
                tuple(sorted({s for _, _, s in cs}, key=_seed_key)))


@dataclass
class ModelCells:
    """One model's cells on a grid: which are present and failed, and per metric the value of each ok cell."""

    model: str
    grid: Grid
    present: np.ndarray                  # bool (sequence, seed, condition): a record, ok or failed
    failed: np.ndarray                   # bool: a record of the cell failed
    values: dict[str, np.ndarray]        # metric -> float (sequence, seed, condition); NaN unless ok
    reasons: list[str] = field(default_factory=list)   # "condition, sequence q, seed s: reason" per failure
    repeated: int = 0                    # cells with more than one record (values averaged, failed if any did)

    @property
    def n_cells(self) -> int:
        return int(self.present.sum())

    @property
    def complete(self) -> bool:
        return bool(self.present.all())

    def seeds_with(self, conds: list[int]) -> list[int]:
        """Indices of the seeds the model has on every sequence for every condition of `conds`."""
        if not conds:
            return []
        return [j for j in range(len(self.grid.seeds)) if self.present[:, j][:, conds].all()]

    def any_failed(self, conds: list[int], seeds: list[int]) -> bool:
        return bool(self.failed[:, seeds][:, :, conds].any())

    def table(self, metric: str, conds: list[int], seeds: list[int]) -> np.ndarray:
        """(units, conds) values: one row per (sequence, seed) unit, sequence-major, seeds as given."""
        v = self.values[metric][:, seeds][:, :, conds]
        return v.reshape(-1, len(conds))


def model_cells(records: Iterable[Any], grid: Grid, coords: Coords, metrics: Iterable[str]) -> dict[str, ModelCells]:
    """Each model's ModelCells from its records (`coords` places a record; records it does not place are
    ignored)."""
    from viobench.plots import condition_name

    metrics = list(metrics)
    shape = (len(grid.sequences), len(grid.seeds), len(grid.conditions))
    qi = {q: i for i, q in enumerate(grid.sequences)}
    si = {s: i for i, s in enumerate(grid.seeds)}
    ci = {c: i for i, c in enumerate(grid.conditions)}
    acc: dict[str, dict[str, Any]] = {}
    for r in records:
        xyz = coords(r)
        if xyz is None or xyz[0] not in ci or xyz[1] not in qi or xyz[2] not in si:
            continue
        c, q, s = xyz
        m = model_label(r.model)
        a = acc.setdefault(m, {"n": np.zeros(shape, int), "failed": np.zeros(shape, bool), "reasons": [],
                               "sum": {k: np.zeros(shape) for k in metrics},
                               "count": {k: np.zeros(shape, int) for k in metrics}})
        at = (qi[q], si[s], ci[c])
        a["n"][at] += 1
        if not r.ok:
            a["failed"][at] = True
            a["reasons"].append(f"{condition_name(c)}, sequence {q}, seed {s}: {r.status.get('reason')}")
            continue
        for k in metrics:
            v = r.metric(k)
            if v is not None and np.isfinite(v):
                a["sum"][k][at] += float(v)
                a["count"][k][at] += 1
    out = {}
    for m in sorted(acc):
        a = acc[m]
        with np.errstate(invalid="ignore", divide="ignore"):
            values = {k: np.where(a["failed"] | (a["count"][k] == 0), np.nan, a["sum"][k] / a["count"][k])
                      for k in metrics}
        out[m] = ModelCells(m, grid, a["n"] > 0, a["failed"], values, sorted(a["reasons"]),
                            int((a["n"] > 1).sum()))
    return out
