"""Submissions: a third party's estimated trajectories, validated, scored like any run and stored as records.

    plan = check_submission(name, trajectories, meta, store=None, root=None)   # everything checked, nothing written
    records = submit(name, trajectories, meta, store, root=None, replace=False)

Layout (see docs/SUBMITTING.md): `<trajectories>/<corruption>/<sequence>.txt`, one KITTI pose file (12 numbers
a row, one row per frame of the whole sequence) per corruption condition and sequence; with several seeds,
`<trajectories>/<corruption>/seed<k>/<sequence>.txt`. `<corruption>` is a corruption string as
`viobench run --corruption` takes it (`none`, `occlusion`, `blur@2`, `all`, ...).

Checks, all of them before anything is written (every problem is reported, each naming the file and, for
pose files, the line): the metadata against `META_SCHEMA`; the folder layout (known corruption strings,
known sequences of the named dataset, the same sequences under every condition, nothing else in the
folders); every pose file: its row count (the ground truth's), 12 finite numbers a row, each rotation
orthonormal within `viobench.trajectory_io.ORTHONORMAL_TOL` with det +1 (`check_kitti`); the model name
(not a registered model's, not a cell already stored unless `replace`). Only when everything passes are
the trajectories scored (`viobench.metrics.evaluate_trajectory`, the runner's metrics, against the
dataset's ground truth made relative to its first pose, as the runner does) and stored: each trajectory
under `trajectories/`, then its record. A bad submission leaves the store exactly as it was (it is not
even opened); a failure while writing rolls back what this submission wrote.

A submitted record is a normal `ResultRecord` with `model.source = "submitted"`, `model.submission` (the
metadata), `status.provenance = "submitted"`, `timing.ms_per_frame` as the submitter reports it (or null),
and `files.kitti_sha256` (the submitted file's sha256). Its cell hash covers the model name, the
provenance, the corruption, severity, seed, sequence, dataset and checksum, and the alignment.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

DATASETS = {"embedded-rendered": "embedded", "kitti": "kitti"}
NAME_RE = r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,63}$"
SEED_DIR = re.compile(r"^seed(\d+)$")

META_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "viobench submission metadata (meta.json)",
    "type": "object",
    "required": ["name", "authors", "description", "dataset", "corruption"],
    "additionalProperties": False,
    "properties": {
        "name": {"type": "string", "pattern": NAME_RE},
        "authors": {"type": "array", "items": {"type": "string", "minLength": 1}, "minItems": 1},
        "url": {"type": ["string", "null"]},
        "description": {"type": "string", "minLength": 1},
        "dataset": {"enum": list(DATASETS)},
        "sequences": {"type": "array", "items": {"type": "string", "minLength": 1}, "minItems": 1},
        "corruption": {
            "type": "object", "required": ["seeds"], "additionalProperties": False,
            "properties": {
                "seeds": {"type": "array", "items": {"type": "integer", "minimum": 0}, "minItems": 1,
                          "uniqueItems": True},
                "severity": {"oneOf": [{"const": "paper"}, {"type": "integer", "minimum": 1, "maximum": 5},
                                       {"type": "null"}]},
            },
        },
        "parameters": {"type": ["integer", "null"], "minimum": 0},
        "ms_per_frame": {"type": ["number", "null"], "exclusiveMinimum": 0},
        "hardware": {"type": ["string", "null"]},
        "license": {"type": ["string", "null"]},
        "requires": {"type": "array", "items": {"enum": ["mono", "stereo", "imu"]}},
    },
}


class SubmissionError(ValueError):
    """A submission is invalid: `problems` lists every problem found, each naming its file (and line)."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        head = f"submission rejected ({len(problems)} problem(s)); nothing was written:"
        super().__init__("\n".join([head] + [f"  {p}" for p in problems]))


@dataclass
class Item:
    corruption: str
    severity: int | None
    seed: int
    sequence: str
    path: Path


@dataclass
class Plan:
    """A checked submission: what will be stored."""

    name: str
    meta: dict[str, Any]
    dataset: str                       # "embedded-rendered" or "kitti"
    items: list[Item] = field(default_factory=list)
    root: str | None = None


# ------------------------------------------------------------------ metadata
def _schema_problems(obj: Any, schema: dict, where: str) -> list[str]:
    try:
        import jsonschema
    except ImportError:  # a minimal check of the required keys
        if not isinstance(obj, dict):
            return [f"{where}: expected a JSON object"]
        return [f"{where}: missing {k!r}" for k in schema["required"] if k not in obj]
    v = jsonschema.Draft202012Validator(schema)
    out = []
    for e in sorted(v.iter_errors(obj), key=lambda e: list(map(str, e.absolute_path))):
        at = "/".join(map(str, e.absolute_path)) or "(top level)"
        out.append(f"{where}: {at}: {e.message}")
    return out


def read_meta(path: str | Path) -> tuple[dict[str, Any] | None, list[str]]:
    p = Path(path)
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None, [f"{p}: file not found (the submission's metadata, see docs/SUBMITTING.md)"]
    except (OSError, UnicodeDecodeError) as e:
        return None, [f"{p}: cannot read ({e})"]
    except json.JSONDecodeError as e:
        return None, [f"{p}, line {e.lineno}: not valid JSON (column {e.colno}: {e.msg})"]
    problems = _schema_problems(obj, META_SCHEMA, str(p))
    return (obj if not problems else None), problems


# ------------------------------------------------------------------ ground truth
def _embedded_poses(sequence: str) -> np.ndarray | None:
    from viobench.data import embedded
    from viobench.geometry import kitti_rows_to_poses

    data = embedded.member(f"poses/{sequence}.txt")
    if data is None:
        return None
    return kitti_rows_to_poses(np.loadtxt(io.BytesIO(data), ndmin=2))


def known_sequences(dataset: str, root: str | Path | None) -> list[str]:
    if dataset == "embedded-rendered":
        from viobench.data import embedded

        return [s for s in embedded.SEQUENCES if embedded.member(f"poses/{s}.txt") is not None]
    if root is None:
        return []
    return sorted(p.stem for p in (Path(root) / "poses").glob("*.txt"))


def ground_truth(dataset: str, sequence: str, root: str | Path | None = None) -> np.ndarray:
    """The ground-truth poses (N, 4, 4) of a sequence: the embedded dataset's shipped poses, or `<root>/poses/`."""
    if dataset == "embedded-rendered":
        P = _embedded_poses(sequence)
        if P is None:
            raise ValueError(f"the embedded dataset has no ground truth for sequence {sequence!r}")
        return P
    from viobench.data.odometry import read_poses

    return read_poses(Path(root) / "poses" / f"{sequence}.txt")


def dataset_checksum(dataset: str, sequence: str, root: str | Path | None) -> str:
    """The checksum naming the data a submission is scored on: the ground truth file's sha256 for the
    embedded dataset (the rendered images follow from it and the renderer version); the runner's checksum
    of a KITTI root."""
    if dataset == "embedded-rendered":
        from viobench.data import embedded

        return "gt-sha256:" + hashlib.sha256(embedded.member(f"poses/{sequence}.txt")).hexdigest()
    from viobench.runner import dataset_checksum as runner_checksum

    return runner_checksum("kitti", root, sequence)


# ------------------------------------------------------------------ layout
def _corruption_problem(spec: str, severity: int | None) -> str | None:
    try:
        from viobench.corruptions import build_configs

        build_configs(spec, severity)
    except (KeyError, ValueError) as e:
        msg = e.args[0] if e.args else str(e)
        return f"not a corruption string ({msg}); use names from `viobench list corruptions`, e.g. none, blur, all"
    return None


def _paper_severity(spec: str, severity: int | None) -> int | None:
    """None where `severity` gives the paper's setting (as the runner does), so that rows group together."""
    if spec == "none" or severity is None:
        return None
    from viobench.corruptions import build_configs

    return None if build_configs(spec, severity) == build_configs(spec, None) else severity


def _stored_hashes(store: str | Path | None) -> set[str]:
    if store is None:
        return set()
    out = set()
    for p in sorted((Path(store) / "records").glob("*.json")):
        try:
            h = json.loads(p.read_text(encoding="utf-8")).get("cell_hash")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(h, str):
            out.add(h)
    return out


def check_submission(name: str | None, trajectories: str | Path, meta_path: str | Path,
                     store: str | Path | None = None, root: str | Path | None = None, alignment: str = "se3",
                     replace: bool = False) -> Plan:
    """Check everything; return the plan, or raise SubmissionError listing every problem. Writes nothing."""
    from viobench.trajectory_io import check_kitti

    problems: list[str] = []
    meta, mp = read_meta(meta_path)
    problems += mp
    traj = Path(trajectories)
    if not traj.is_dir():
        problems.append(f"{traj}: not a folder (expected <corruption>/<sequence>.txt pose files)")
    if meta is None or problems:
        raise SubmissionError(problems)
    if name is None:
        name = meta["name"]
    if not re.match(NAME_RE, name or ""):
        problems.append(f"--name {name!r}: expected letters, digits and . _ + - (at most 64, starting with a "
                        "letter or digit)")
    elif meta["name"] != name:
        problems.append(f"{meta_path}: name is {meta['name']!r} but --name is {name!r}; they must agree")
    from viobench.registry import list_models

    if name in list_models():
        problems.append(f"--name {name!r} is a model registered in viobench; a submission needs its own name")
    dataset = meta["dataset"]
    if dataset == "kitti" and root is None:
        problems.append(f"{meta_path}: dataset is 'kitti': pass --root, a KITTI odometry root with poses/")
        raise SubmissionError(problems)
    sev_meta = meta["corruption"].get("severity")
    sev_meta = None if sev_meta in (None, "paper") else int(sev_meta)
    seeds = list(meta["corruption"]["seeds"])
    known = known_sequences(dataset, root)
    wanted = meta.get("sequences")
    if wanted:
        for s in wanted:
            if s not in known:
                problems.append(f"{meta_path}: sequences lists {s!r}, which {dataset} has no ground truth for "
                                f"(known: {', '.join(known) or 'none'})")
    found: dict[tuple[str, int], dict[str, Path]] = {}
    severities: dict[str, int | None] = {}
    if traj.is_dir():
        dirs = sorted(traj.iterdir())
        for d in dirs:
            if d.name.startswith("."):
                continue
            if not d.is_dir():
                problems.append(f"{d}: unexpected file; expected a folder per corruption "
                                "(<corruption>/<sequence>.txt)")
                continue
            bad = _corruption_problem(d.name, sev_meta)
            if bad:
                problems.append(f"{d}: {bad}")
                continue
            severities[d.name] = _paper_severity(d.name, sev_meta)
            if len(seeds) == 1:
                seed_dirs = [(seeds[0], d)]
            else:
                seed_dirs = []
                for s in seeds:
                    sd = d / f"seed{s}"
                    if not sd.is_dir():
                        problems.append(f"{sd}: missing (meta.json lists seeds {seeds}: one folder seed<k> per seed)")
                    else:
                        seed_dirs.append((s, sd))
                for x in sorted(d.iterdir()):
                    m = SEED_DIR.match(x.name)
                    if not (x.is_dir() and m and int(m.group(1)) in seeds) and not x.name.startswith("."):
                        problems.append(f"{x}: unexpected; with several seeds a corruption folder holds only "
                                        f"seed<k>/ folders for the seeds {seeds}")
            for s, sd in seed_dirs:
                files: dict[str, Path] = {}
                for f in sorted(sd.iterdir()):
                    if f.name.startswith("."):
                        continue
                    if not f.is_file() or f.suffix != ".txt":
                        problems.append(f"{f}: unexpected; expected <sequence>.txt KITTI pose files only")
                        continue
                    if f.stem not in known:
                        problems.append(f"{f}: {f.stem!r} is not a sequence of {dataset} with ground truth "
                                        f"(known: {', '.join(known) or 'none'})")
                        continue
                    if wanted and f.stem not in wanted:
                        problems.append(f"{f}: sequence {f.stem} is not in meta.json's sequences {wanted}")
                        continue
                    files[f.stem] = f
                found[(d.name, s)] = files
        if not found and not problems:
            problems.append(f"{traj}: no corruption folders (expected e.g. {traj}/none/04.txt)")
    # the same sequences under every condition and seed
    all_seqs = set(wanted or []) | {s for files in found.values() for s in files}
    for (corr, s), files in sorted(found.items()):
        base = traj / corr if len(seeds) == 1 else traj / corr / f"seed{s}"
        for q in sorted(all_seqs - set(files)):
            problems.append(f"{base / (q + '.txt')}: missing (every condition needs the same sequences: "
                            f"{', '.join(sorted(all_seqs))})")
    # every pose file, line by line
    n_rows: dict[str, int] = {}
    items = []
    for (corr, s), files in sorted(found.items()):
        for q, f in sorted(files.items()):
            if q not in n_rows:
                try:
                    n_rows[q] = len(ground_truth(dataset, q, root))
                except Exception as e:  # noqa: BLE001 - a bad ground truth is a problem to report
                    problems.append(f"ground truth of sequence {q}: {e}")
                    n_rows[q] = -1
            if n_rows[q] < 0:
                continue
            problems += check_kitti(f, expected_rows=n_rows[q])
            items.append(Item(corr, severities[corr], s, q, f))
    plan = Plan(name, meta, dataset, items, None if root is None else str(root))
    if not problems:
        stored = _stored_hashes(store)
        if not replace:
            for it in items:
                if cell_for(plan, it, alignment).hash in stored:
                    problems.append(f"{it.path}: {name} {it.corruption} seed {it.seed} sequence {it.sequence} is "
                                    f"already stored in {store}; pass --replace to overwrite it")
    if problems:
        raise SubmissionError(problems)
    return plan


# ------------------------------------------------------------------ scoring and records
def cell_for(plan: Plan, it: Item, alignment: str):
    from viobench.runner import Cell

    return Cell(model=plan.name, sequence=it.sequence, corruption=it.corruption, severity=it.severity, seed=it.seed,
                model_config={"provenance": "submitted"}, dataset=DATASETS[plan.dataset], root=plan.root,
                checksum=dataset_checksum(plan.dataset, it.sequence, plan.root), alignment=alignment)


def score_item(plan: Plan, it: Item, alignment: str = "se3"):
    """The record of one checked pose file (not stored)."""
    from viobench.geometry import invert
    from viobench.metrics import evaluate_trajectory
    from viobench.runner import failed_record
    from viobench.trajectory_io import read_kitti

    P = ground_truth(plan.dataset, it.sequence, plan.root)
    gt = invert(P[0]) @ P
    data = it.path.read_bytes()
    est = read_kitti(it.path, expected_rows=len(P))
    m = evaluate_trajectory(gt, est, alignment=alignment)
    cell = cell_for(plan, it, alignment)
    rec = failed_record(cell, "not scored")
    meta = plan.meta
    rec.model.update(source="submitted", requires=list(meta.get("requires") or []),
                     submission={**meta, "name": plan.name})
    rec.dataset.update(source=plan.dataset, frames=[0, len(P)], n_frames=len(P))
    rec.metrics = {**m.values(), "units": dict(m.units), "detail": m.to_dict()}
    rec.timing.update(ms_per_frame=meta.get("ms_per_frame"), frames=len(P))
    rec.status = {"state": "ok", "reason": None, "frame": None, "error_type": None, "provenance": "submitted"}
    rel = f"trajectories/{cell.cell_id}.kitti.txt"
    rec.files = {"kitti": rel, "tum": None, "plot": None, "kitti_sha256": hashlib.sha256(data).hexdigest()}
    rec.artifacts[rel] = data
    return rec


def submit(name: str | None, trajectories: str | Path, meta_path: str | Path, store: str | Path,
           root: str | Path | None = None, alignment: str = "se3", replace: bool = False) -> list:
    """Check, score and store a submission; SubmissionError (nothing written) on any problem."""
    from viobench.leaderboard.records import validate_schema
    from viobench.store import ResultStore

    plan = check_submission(name, trajectories, meta_path, store, root, alignment, replace)
    records, problems = [], []
    for it in plan.items:
        try:
            rec = score_item(plan, it, alignment)
            if not all(rec.metrics[k] is None or math.isfinite(rec.metrics[k]) for k in ("ate_trans_m", "rpe_trans_m")):
                raise ValueError("non-finite metrics")
            validate_schema(rec.to_dict(), it.path)
            records.append(rec)
        except Exception as e:  # noqa: BLE001 - reported with the file, nothing written yet
            problems.append(f"{it.path}: cannot be scored ({type(e).__name__}: {e})")
    if problems:
        raise SubmissionError(problems)
    store = Path(store)
    backups: dict[Path, bytes | None] = {}
    added: list[str] = []
    db = ResultStore(store)
    try:
        for rec in records:
            for rel, data in rec.artifacts.items():
                p = store / rel
                backups.setdefault(p, p.read_bytes() if p.is_file() else None)
            jp = db.record_path(rec.cell_id)
            backups.setdefault(jp, jp.read_bytes() if jp.is_file() else None)
        for rec in records:
            from viobench.runner import write_artifacts

            write_artifacts(store, rec)
            db.add(rec)
            added.append(rec.cell_hash)
    except BaseException:
        for h in added:
            db.remove(h)
        for p, old in backups.items():
            if old is None:
                p.unlink(missing_ok=True)
            else:
                p.write_bytes(old)
        db.reconcile()
        raise
    finally:
        db.close()
    return records
