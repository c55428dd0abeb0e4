"""Synthetic result records (made-up numbers, clearly marked) for tests and for trying the leaderboard out.

    synthetic_records(models, conditions, sequences, seeds) -> [ResultRecord]

Each record is a valid ResultRecord of schema v1, built the way the runner builds one (`cells.Cell`,
`cell_record.failed_record`), with `dataset.checksum = "synthetic"` and deterministic metrics, so tests can
compare what the leaderboard shows with what is stored. Never publish them.
"""

from __future__ import annotations

from typing import Iterable

from viobench.results import METRIC_KEYS, ResultRecord

CONDITIONS = ("none", "occlusion", "blur", "frame_omission", "imu_noise", "imu_dropout", "all")


def synthetic_records(models: Iterable[str] = ("stereo-vo", "ukf-vio", "imu-only"),
                      conditions: Iterable[str] = CONDITIONS, sequences: Iterable[str] = ("04", "07", "10"),
                      seeds: Iterable[int] = (0,), source: str = "embedded-rendered", alignment: str = "se3",
                      fail: Iterable[tuple[str, str, str]] = ()) -> list[ResultRecord]:
    """Records of every model x condition x sequence x seed; `fail` lists (model, condition, sequence) to fail."""
    from viobench.cell_record import failed_record
    from viobench.cells import Cell

    fail = set(fail)
    out = []
    for i, m in enumerate(models):
        for j, c in enumerate(conditions):
            for k, q in enumerate(sequences):
                for s in seeds:
                    cell = Cell(model=m, sequence=q, corruption=c, seed=s, dataset="embedded",
                                checksum="synthetic", alignment=alignment)
                    if (m, c, q) in fail:
                        out.append(failed_record(cell, f"synthetic failure of {m} on {c}", "Synthetic"))
                        continue
                    rec = failed_record(cell, "x")
                    base = (1.0 + i) * (1.0 + 0.25 * j * (i + 1)) * (1.0 + 0.5 * k) * (1.0 + 0.01 * s)
                    vals = {key: base * (n + 1) / 7.0 for n, key in enumerate(METRIC_KEYS)}
                    rec.metrics = {**vals, "alignment": alignment, "averaging": "per sequence",
                                   "units": {}, "detail": None}
                    rec.status = {"state": "ok", "reason": None, "frame": None, "error_type": None}
                    rec.dataset.update(source=source, frames=[0, 100], n_frames=100)
                    rec.timing.update(ms_per_frame=1.5 * (i + 1) + 0.1 * k, frames=100)
                    rec.model["source"] = "viobench"
                    out.append(rec)
    return out
