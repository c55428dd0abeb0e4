"""`ResultRecord`: what one grid cell (model x corruption x severity x sequence x seed) produced, as JSON.

A record is self-describing: it names the model and its configuration, the corruption as applied
(`viobench.corruptions.describe(env)`) and its seed, the dataset and its checksum, the metrics with their
alignment and units, the timings, the status, the versions of the code and the trajectory files.

Schema (version 1; every key but `diagnostics` is always present, `null` where there is nothing):

    schema_version   1
    kind             "viobench.result"
    cell_hash        sha256 (hex) of the cell's canonical configuration (`viobench.runner.Cell.hash`)
    cell_id          a readable file stem: model_corruption_severity_sequence_seed_<hash[:10]>
    cell             the canonical configuration the hash is taken over (plain JSON)
    model            {name, config, config_hash, requires: [...], source}
    corruption       {spec, severity, params, seed, applied: describe(env) or null}
    dataset          {source, sequence, checksum, root, frames: [start, stop], n_frames}
    env              {stereo, image_size, imu_window}
    metrics          TrajectoryMetrics.values() (ate_trans_m, ate_rot_deg, rpe_trans_m, rpe_rot_deg, t_rel_pct,
                     r_rel_deg_per_100m, nees_mean, coverage_1sigma, coverage_2sigma, alignment, averaging)
                     plus units {metric: unit} and detail (TrajectoryMetrics.to_dict()); null when failed
    alignment        the alignment of ATE/RPE ("se3", ...)
    timing           {ms_per_frame (model.step only), env_ms_per_frame (env.step incl. corruptions),
                      reset_ms (model.reset), score_s, wall_s (the whole cell), frames (steps run),
                      peak_mem_mb, peak_mem_method}
    status           {state: "ok" | "failed", reason, frame, error_type}; after retried native crashes
                     (`--retry-crashes`) also attempts and earlier_failures
    versions         {viobench, git_commit ("unknown" outside a git checkout), python, numpy, blas_core (numpy's
                     OpenBLAS kernel, since 2026-12-24: the last bits of LAPACK's results depend on it)}
    files            {kitti, tum, plot}: paths relative to the output folder, null when not written
    created          UTC time, ISO 8601
    diagnostics      only for models that report them (`model.diagnostics()`): what the model says of the
                     episode, e.g. ORB-SLAM3's tracked fraction and maps; absent otherwise

`to_json()` / `from_json(text)` / `read_record(path)`; anything that is not a valid record of a known
schema version raises `RecordError` (a ValueError) naming the file and the field.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
KIND = "viobench.result"
STATES = ("ok", "failed")
METRIC_KEYS = ("ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct", "r_rel_deg_per_100m",
               "nees_mean", "coverage_1sigma", "coverage_2sigma")


class RecordError(ValueError):
    """A result record file or text is malformed, foreign, or of an unknown schema version."""

    def __init__(self, where: str | Path | None, problem: str):
        self.where = None if where is None else str(where)
        self.problem = problem
        super().__init__(f"{where}: {problem}" if where is not None else problem)


def jsonable(obj: Any) -> Any:
    """`obj` as plain JSON types: numpy scalars and arrays to Python, tuples to lists, nan/inf to None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot store a {type(obj).__name__} in a result record: {obj!r}")


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# the keys each section must have, and the type of the section
_SECTIONS: dict[str, tuple[type, tuple[str, ...]]] = {
    "cell": (dict, ()),
    "model": (dict, ("name", "config", "config_hash")),
    "corruption": (dict, ("spec", "severity", "params", "seed", "applied")),
    "dataset": (dict, ("source", "sequence", "checksum", "root", "frames")),
    "env": (dict, ("stereo", "image_size", "imu_window")),
    "timing": (dict, ("ms_per_frame", "env_ms_per_frame", "wall_s", "peak_mem_mb")),
    "status": (dict, ("state", "reason", "frame")),
    "versions": (dict, ("viobench", "git_commit", "python", "numpy")),
    "files": (dict, ("kitti", "tum")),
}


@dataclass
class ResultRecord:
    """One grid cell's result (see the module docstring for every field)."""

    cell_hash: str
    cell_id: str
    cell: dict[str, Any]
    model: dict[str, Any]
    corruption: dict[str, Any]
    dataset: dict[str, Any]
    env: dict[str, Any]
    metrics: dict[str, Any] | None
    alignment: str
    timing: dict[str, Any]
    status: dict[str, Any]
    versions: dict[str, Any]
    files: dict[str, Any] = field(default_factory=lambda: {"kitti": None, "tum": None, "plot": None})
    created: str = field(default_factory=now_iso)
    diagnostics: dict[str, Any] | None = None
    schema_version: int = SCHEMA_VERSION
    kind: str = KIND
    # files a worker produced for the driver to write (relative path -> bytes); never serialised
    artifacts: dict[str, bytes] = field(default_factory=dict, repr=False, compare=False)

    # ------------------------------------------------------------ convenience
    @property
    def ok(self) -> bool:
        return self.status.get("state") == "ok"

    @property
    def reason(self) -> str | None:
        return self.status.get("reason")

    def metric(self, name: str) -> float | None:
        """One flat metric value (None when failed or not computed)."""
        if self.metrics is None:
            return None
        return self.metrics.get(name)

    def summary(self) -> dict[str, Any]:
        """A flat row for tables: the grid coordinates, the state and the headline metrics."""
        row = {"model": self.model["name"], "corruption": self.corruption["spec"],
               "severity": self.corruption["severity"], "sequence": self.dataset["sequence"],
               "seed": self.corruption["seed"], "status": self.status["state"]}
        for k in METRIC_KEYS:
            row[k] = self.metric(k)
        row["ms_per_frame"] = self.timing.get("ms_per_frame")
        row["reason"] = self.status.get("reason")
        return row

    # ------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "artifacts"}
        if d["diagnostics"] is None:
            del d["diagnostics"]  # records of models without diagnostics stay as they were
        order = ["schema_version", "kind", "cell_hash", "cell_id"]
        out = {k: d.pop(k) for k in order}
        out.update(d)
        return jsonable(out)

    def to_json(self, indent: int | None = 1) -> str:
        return json.dumps(self.to_dict(), indent=indent, sort_keys=False, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, d: Any, where: str | Path | None = None) -> "ResultRecord":
        validate(d, where)
        known = {f.name for f in fields(cls)} - {"artifacts"}
        return cls(**{k: v for k, v in d.items() if k in known})

    @classmethod
    def from_json(cls, text: str, where: str | Path | None = None) -> "ResultRecord":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise RecordError(where, f"not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
        return cls.from_dict(d, where)


def validate(d: Any, where: str | Path | None = None) -> None:
    """Raise RecordError unless `d` is a result record of a known schema version."""
    if not isinstance(d, dict):
        raise RecordError(where, f"top level is a JSON {type(d).__name__}, expected an object (a viobench result record)")
    if d.get("kind") != KIND:
        raise RecordError(where, f"not a viobench result record (kind is {d.get('kind')!r}, expected {KIND!r})")
    v = d.get("schema_version")
    if not isinstance(v, int) or isinstance(v, bool):
        raise RecordError(where, f"schema_version is {v!r}, expected an integer")
    if v > SCHEMA_VERSION:
        raise RecordError(where, f"schema_version {v} is newer than this viobench understands "
                                 f"({SCHEMA_VERSION}); upgrade viobench to read it")
    if v < 1:
        raise RecordError(where, f"schema_version {v} is not a known version")
    for key in ("cell_hash", "cell_id", "alignment", "created"):
        if not isinstance(d.get(key), str) or not d.get(key):
            raise RecordError(where, f"field {key!r} is {d.get(key)!r}, expected a non-empty string")
    if len(d["cell_hash"]) != 64 or any(c not in "0123456789abcdef" for c in d["cell_hash"]):
        raise RecordError(where, f"field 'cell_hash' is {d['cell_hash']!r}, expected 64 hex digits (sha256)")
    if d.get("diagnostics") is not None and not isinstance(d["diagnostics"], dict):
        raise RecordError(where, f"field 'diagnostics' is a JSON {type(d['diagnostics']).__name__}, expected an object")
    for key, (typ, need) in _SECTIONS.items():
        sec = d.get(key)
        if not isinstance(sec, typ):
            raise RecordError(where, f"field {key!r} is {type(sec).__name__ if key in d else 'missing'}, "
                                     f"expected a JSON object")
        missing = [k for k in need if k not in sec]
        if missing:
            raise RecordError(where, f"field {key!r} lacks {', '.join(repr(m) for m in missing)}")
    state = d["status"]["state"]
    if state not in STATES:
        raise RecordError(where, f"status.state is {state!r}, expected one of {list(STATES)}")
    m = d.get("metrics")
    if state == "ok":
        if not isinstance(m, dict):
            raise RecordError(where, "status is 'ok' but 'metrics' is not an object")
        for k in METRIC_KEYS:
            if k not in m:
                raise RecordError(where, f"metrics lacks {k!r}")
            if m[k] is not None and (not isinstance(m[k], (int, float)) or isinstance(m[k], bool)):
                raise RecordError(where, f"metrics.{k} is {m[k]!r}, expected a number or null")
    elif m is not None and not isinstance(m, dict):
        raise RecordError(where, "'metrics' must be an object or null")
    if state == "failed" and not d["status"].get("reason"):
        raise RecordError(where, "status is 'failed' without a reason")
    if not isinstance(d["model"].get("name"), str):
        raise RecordError(where, "model.name must be a string")
    if not isinstance(d["dataset"].get("sequence"), str):
        raise RecordError(where, "dataset.sequence must be a string")


def read_record(path: str | Path) -> ResultRecord:
    """A record from its JSON file; RecordError naming the file for anything unreadable or invalid."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RecordError(p, "file not found") from None
    except UnicodeDecodeError as e:
        raise RecordError(p, f"not a text file ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise RecordError(p, f"cannot read ({e.strerror})") from None
    return ResultRecord.from_json(text, where=p)


def record_asdict(rec: ResultRecord) -> dict[str, Any]:
    """`asdict` without the artifacts (for tests and debugging)."""
    d = asdict(rec)
    d.pop("artifacts", None)
    return d
