"""Synthetic result records (made-up numbers, clearly marked) for tests and for trying the leaderboard out.

    synthetic_records(models, conditions, sequences, seeds) -> [ResultRecord]   a grid, made-up numbers
    synthetic_record(model, corruption, sequence, seed, metrics) -> ResultRecord   one, with given numbers
    toy_records({(model, corruption, severity, sequence, seed): metrics}) -> [ResultRecord]

Each record is a valid ResultRecord of schema v1, built the way the runner builds one (`cells.Cell`,
`cell_record.failed_record`), with `dataset.checksum = "synthetic"` and deterministic metrics, so tests can
compare what the leaderboard shows with what is stored. Never publish them.
"""

from __future__ import annotations

from typing import Iterable

from viobench.results import METRIC_KEYS, ResultRecord

CONDITIONS = ("none", "occlusion", "blur", "frame_omission", "imu_noise", "imu_dropout", "all")


def synthetic_record(model: str, corruption: str, sequence: str, seed: int = 0,
                     metrics: dict[str, float] | None = None, *, severity: int | None = None,
                     source: str = "embedded-rendered", alignment: str = "se3", ms_per_frame: float = 1.0,
                     fail: str | None = None) -> ResultRecord:
    """One record with the given metric values (keys of `METRIC_KEYS` left out are None); `fail`: failed, this
    reason."""
    from viobench.cell_record import failed_record
    from viobench.cells import Cell

    cell = Cell(model=model, sequence=sequence, corruption=corruption, severity=severity, seed=seed,
                dataset="embedded", checksum="synthetic", alignment=alignment)
    if fail is not None:
        rec = failed_record(cell, fail, "Synthetic")
        rec.dataset["source"] = source
        return rec
    rec = failed_record(cell, "x")
    rec.metrics = {**{k: None for k in METRIC_KEYS}, **(metrics or {}), "alignment": alignment,
                   "averaging": "per sequence", "units": {}, "detail": None}
    rec.status = {"state": "ok", "reason": None, "frame": None, "error_type": None}
    rec.dataset.update(source=source, frames=[0, 100], n_frames=100)
    rec.timing.update(ms_per_frame=ms_per_frame, frames=100)
    rec.model["source"] = "viobench"
    return rec


def synthetic_records(models: Iterable[str] = ("stereo-vo", "ukf-vio", "imu-only"),
                      conditions: Iterable[str] = CONDITIONS, sequences: Iterable[str] = ("04", "07", "10"),
                      seeds: Iterable[int] = (0,), source: str = "embedded-rendered", alignment: str = "se3",
                      fail: Iterable[tuple[str, str, str]] = ()) -> list[ResultRecord]:
    """Records of every model x condition x sequence x seed; `fail` lists (model, condition, sequence) to fail."""
    fail = set(fail)
    out = []
    for i, m in enumerate(models):
        for j, c in enumerate(conditions):
            for k, q in enumerate(sequences):
                for s in seeds:
                    if (m, c, q) in fail:
                        out.append(synthetic_record(m, c, q, s, alignment=alignment,
                                                    fail=f"synthetic failure of {m} on {c}"))
                        continue
                    base = (1.0 + i) * (1.0 + 0.25 * j * (i + 1)) * (1.0 + 0.5 * k) * (1.0 + 0.01 * s)
                    vals = {key: base * (n + 1) / 7.0 for n, key in enumerate(METRIC_KEYS)}
                    out.append(synthetic_record(m, c, q, s, vals, source=source, alignment=alignment,
                                                ms_per_frame=1.5 * (i + 1) + 0.1 * k))
    return out


def toy_records(errors: dict[tuple[str, str, int | None, str, int], dict[str, float]],
                **kw: object) -> list[ResultRecord]:
    """One record per (model, corruption, severity, sequence, seed) -> metric values (`synthetic_record`'s
    keywords apply to all)."""
    return [synthetic_record(m, c, q, s, metrics, severity=sev, **kw)  # type: ignore[arg-type]
            for (m, c, sev, q, s), metrics in errors.items()]
