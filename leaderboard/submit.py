"""Submissions: a third party's estimated trajectories, validated, scored like any run and stored as records.

    plan = check_submission(name, trajectories, meta, store=None, root=None)   # everything checked, nothing written
    records = submit(name, trajectories, meta, store, root=None, replace=False, force=False)

Layout (see docs/SUBMITTING.md): `<trajectories>/<corruption>/<sequence>.txt`, one KITTI pose file (12 numbers
a row, one row per frame of the whole sequence) per corruption condition and sequence; with several seeds,
`<trajectories>/<corruption>/seed<k>/<sequence>.txt`. `<corruption>` is a corruption string as
`viobench run --corruption` takes it (`none`, `occlusion`, `blur@2`, `all`, ...).

Checks, all of them before anything is written (every problem is reported, each naming the file and, for
pose files, the line): the metadata against `viobench.leaderboard.meta.META_SCHEMA` (with its length
limits); the folder layout (known corruption strings, known sequences of the named dataset, the same
sequences under every condition, nothing else in the folders, no symbolic links, no pose file over
`MAX_TRAJECTORY_BYTES`, checked on its size before it is read); every pose file: its row count (the ground
truth's), 12 finite numbers a row, each rotation orthonormal within `viobench.trajectory_io.ORTHONORMAL_TOL`
with det +1 (`check_kitti`); the model name (not a registered model's, not a name of measured records in
the store, not a name stored by other authors unless `force`, not a cell already stored unless `replace`).
A `force`d takeover is recorded in every new record's `model.submission.replaced` (the previous authors,
their newest record's time, the time of the takeover), and that history is carried on by later
submissions of the name. Only when everything passes are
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
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from viobench import atomic
from viobench.leaderboard.meta import NAME_RULE, read_meta, same_authors, valid_name
from viobench.leaderboard.records import clip
from viobench.results import now_iso

DATASETS = {"embedded-rendered": "embedded", "kitti": "kitti"}
SEED_DIR = re.compile(r"seed(\d+)")
MAX_TRAJECTORY_BYTES = 64 << 20   # a pose file: 64 MiB (KITTI's longest sequence, 00, is about 1 MB)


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
    replaced: list[dict[str, Any]] = field(default_factory=list)   # model.submission.replaced of the records
    warnings: list[str] = field(default_factory=list)               # e.g. unreadable records in the store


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


def _link_problem(p: Path) -> str | None:
    """A problem where `p` is a symbolic link: links are never followed (their target would be read and copied)."""
    if not p.is_symlink():
        return None
    try:
        target = os.readlink(p)
    except OSError:
        target = "?"
    return (f"{p}: a symbolic link (to {target}); put the file or folder itself in the submission "
            "(links are not followed)")


def _file_problem(p: Path) -> str | None:
    """A problem of a pose file found by its name, before anything is read: a link, not a file, too large."""
    bad = _link_problem(p)
    if bad:
        return bad
    st = p.stat()
    if not stat.S_ISREG(st.st_mode):
        return f"{p}: not a regular file (expected a KITTI pose file)"
    if st.st_size > MAX_TRAJECTORY_BYTES:
        return (f"{p}: {st.st_size} bytes (expected a KITTI pose file of at most {MAX_TRAJECTORY_BYTES} bytes, "
                f"{MAX_TRAJECTORY_BYTES >> 20} MiB; not read)")
    return None


def read_trajectory(p: Path) -> bytes:
    """The bytes of a pose file: never through a link, never more than MAX_TRAJECTORY_BYTES."""
    fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_TRAJECTORY_BYTES:
            raise ValueError(f"{p}: not a regular file of at most {MAX_TRAJECTORY_BYTES} bytes")
        data = f.read(MAX_TRAJECTORY_BYTES + 1)
    if len(data) > MAX_TRAJECTORY_BYTES:
        raise ValueError(f"{p}: grew past {MAX_TRAJECTORY_BYTES} bytes while read")
    return data


@dataclass
class _Layout:
    found: dict[tuple[str, int], dict[str, Path]] = field(default_factory=dict)
    severities: dict[str, int | None] = field(default_factory=dict)
    refused: set[Path] = field(default_factory=set)     # pose files not to read (links, too large)


def _seed_dirs(d: Path, seeds: list[int], problems: list[str]) -> list[tuple[int, Path]]:
    if len(seeds) == 1:
        return [(seeds[0], d)]
    out = []
    for s in seeds:
        sd = d / f"seed{s}"
        bad = _link_problem(sd)
        if bad:
            problems.append(bad)
        elif not sd.is_dir():
            problems.append(f"{sd}: missing (meta.json lists seeds {seeds}: one folder seed<k> per seed)")
        else:
            out.append((s, sd))
    for x in sorted(d.iterdir()):
        m = SEED_DIR.fullmatch(x.name)
        if not (x.is_dir() and m and int(m.group(1)) in seeds) and not x.name.startswith("."):
            problems.append(f"{x}: unexpected; with several seeds a corruption folder holds only "
                            f"seed<k>/ folders for the seeds {seeds}")
    return out


def _layout(traj: Path, dataset: str, known: list[str], wanted: list[str] | None, seeds: list[int],
            sev_meta: int | None, problems: list[str]) -> _Layout:
    """The pose files of `<traj>/<corruption>[/seed<k>]/<sequence>.txt`; layout problems go to `problems`."""
    out = _Layout()
    for d in sorted(traj.iterdir()):
        if d.name.startswith("."):
            continue
        bad = _link_problem(d)
        if bad:
            problems.append(bad)
            continue
        if not d.is_dir():
            problems.append(f"{d}: unexpected file; expected a folder per corruption (<corruption>/<sequence>.txt)")
            continue
        bad = _corruption_problem(d.name, sev_meta)
        if bad:
            problems.append(f"{d}: {bad}")
            continue
        out.severities[d.name] = _paper_severity(d.name, sev_meta)
        for s, sd in _seed_dirs(d, seeds, problems):
            files: dict[str, Path] = {}
            for f in sorted(sd.iterdir()):
                if f.name.startswith("."):
                    continue
                if f.suffix != ".txt" or not (f.is_symlink() or f.is_file()):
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
                bad = _file_problem(f)
                if bad:
                    problems.append(bad)
                    out.refused.add(f)
            out.found[(d.name, s)] = files
    if not out.found and not problems:
        problems.append(f"{traj}: no corruption folders (expected e.g. {traj}/none/04.txt)")
    return out


# ------------------------------------------------------------------ the store: who owns a name
def _stored(store: str | Path | None) -> tuple[list[dict[str, Any]], list[str]]:
    """What the store holds (cell hash, model name, provenance, authors, created, replaced) and unreadable files."""
    if store is None:
        return [], []
    out, warnings = [], []
    for p in sorted((Path(store) / "records").glob("*.json")):
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
            model = d["model"]
            sub = model.get("submission") or {}
            authors = sub.get("authors")
            out.append({"hash": d["cell_hash"], "name": model["name"], "created": str(d.get("created") or ""),
                        "submitted": "submitted" in (model.get("source"), (d.get("status") or {}).get("provenance")),
                        "authors": [str(a) for a in authors] if isinstance(authors, list) else [str(authors)],
                        "replaced": list(sub.get("replaced") or [])})
        except Exception as e:  # noqa: BLE001 - named, never hidden
            warnings.append(clip(f"{p}: unreadable record, not checked against this submission "
                                 f"({type(e).__name__}: {e})"))
    return out, warnings


def _ownership(plan: Plan, store: str | Path | None, replace: bool, force: bool, alignment: str) -> list[str]:
    """Problems of storing `plan` in `store`: a name of measured records, of other authors, cells already stored.

    Fills `plan.replaced` (the history carried on, plus a note when `force` takes the name from other authors)
    and `plan.warnings`."""
    stored, plan.warnings = _stored(store)
    name, authors = plan.name, plan.meta["authors"]
    mine = [r for r in stored if r["name"] == name]
    if any(not r["submitted"] for r in mine):
        return [f"{store}: {name!r} names records measured by viobench in this store; a submission needs its own name"]
    others: list[list[str]] = []
    for r in mine:
        if not same_authors(r["authors"], authors) and r["authors"] not in others:
            others.append(r["authors"])
    problems = []
    if others and not force:
        problems.append(clip(f"{store}: {name!r} is stored with authors {others[0]}"
                             + (f" (and {len(others) - 1} other author list(s))" if len(others) > 1 else "")
                             + f", not {authors}; only the same authors may add to or --replace it "
                               "(--force takes it over, recorded in the records as `replaced`)", 1000))
    history = {json.dumps(n, sort_keys=True): n for r in mine for n in r["replaced"] if isinstance(n, dict)}
    plan.replaced = sorted(history.values(), key=lambda n: str(n.get("replaced_at")))
    if others and force:
        plan.replaced.append({"previous_authors": others[:32], "replaced_at": now_iso(), "forced": True,
                              "previous_created": max(r["created"] for r in mine
                                                      if not same_authors(r["authors"], authors)) or None})
        plan.warnings.append(clip(f"--force: {name!r} was stored by {others}; the new records say so in "
                                  "model.submission.replaced"))
    plan.replaced = plan.replaced[-32:]
    if not replace:
        hashes = {r["hash"] for r in stored}
        for it in plan.items:
            if cell_for(plan, it, alignment).hash in hashes:
                problems.append(f"{it.path}: {name} {it.corruption} seed {it.seed} sequence {it.sequence} is "
                                f"already stored in {store}; pass --replace to overwrite it")
    return problems


def check_submission(name: str | None, trajectories: str | Path, meta_path: str | Path,
                     store: str | Path | None = None, root: str | Path | None = None, alignment: str = "se3",
                     replace: bool = False, force: bool = False) -> Plan:
    """Check everything; return the plan, or raise SubmissionError listing every problem. Writes nothing."""
    from viobench.registry import list_models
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
    if not valid_name(name):
        problems.append(clip(f"--name {name!r}: expected {NAME_RULE}"))
    elif meta["name"] != name:
        problems.append(f"{meta_path}: name is {meta['name']!r} but --name is {name!r}; they must agree")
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
    for s in wanted or []:
        if s not in known:
            problems.append(f"{meta_path}: sequences lists {s!r}, which {dataset} has no ground truth for "
                            f"(known: {', '.join(known) or 'none'})")
    lay = _layout(traj, dataset, known, wanted, seeds, sev_meta, problems)
    # the same sequences under every condition and seed
    all_seqs = set(wanted or []) | {s for files in lay.found.values() for s in files}
    for (corr, s), files in sorted(lay.found.items()):
        base = traj / corr if len(seeds) == 1 else traj / corr / f"seed{s}"
        for q in sorted(all_seqs - set(files)):
            problems.append(f"{base / (q + '.txt')}: missing (every condition needs the same sequences: "
                            f"{', '.join(sorted(all_seqs))})")
    # every pose file, line by line
    n_rows: dict[str, int] = {}
    items = []
    for (corr, s), files in sorted(lay.found.items()):
        for q, f in sorted(files.items()):
            if q not in n_rows:
                try:
                    n_rows[q] = len(ground_truth(dataset, q, root))
                except Exception as e:  # noqa: BLE001 - a bad ground truth is a problem to report
                    problems.append(f"ground truth of sequence {q}: {e}")
                    n_rows[q] = -1
            if n_rows[q] < 0 or f in lay.refused:
                continue
            problems += check_kitti(f, expected_rows=n_rows[q])
            items.append(Item(corr, lay.severities[corr], s, q, f))
    plan = Plan(name, meta, dataset, items, None if root is None else str(root))
    if not problems:
        problems += _ownership(plan, store, replace, force, alignment)
    if problems:
        raise SubmissionError(problems)
    return plan


# ------------------------------------------------------------------ scoring and records
def cell_for(plan: Plan, it: Item, alignment: str):
    from viobench.cells import Cell

    return Cell(model=plan.name, sequence=it.sequence, corruption=it.corruption, severity=it.severity, seed=it.seed,
                model_config={"provenance": "submitted"}, dataset=DATASETS[plan.dataset], root=plan.root,
                checksum=dataset_checksum(plan.dataset, it.sequence, plan.root), alignment=alignment)


def score_item(plan: Plan, it: Item, alignment: str = "se3"):
    """The record of one checked pose file (not stored)."""
    from viobench.cell_record import failed_record
    from viobench.geometry import invert
    from viobench.scoring import score
    from viobench.trajectory_io import read_kitti

    P = ground_truth(plan.dataset, it.sequence, plan.root)
    gt = invert(P[0]) @ P
    data = read_trajectory(it.path)
    est = read_kitti(it.path, expected_rows=len(P))
    metrics = score(gt, est, alignment, None)  # degenerate positions: scored with `origin`, said in the record
    cell = cell_for(plan, it, alignment)
    rec = failed_record(cell, "not scored")
    meta = plan.meta
    sub = {**meta, "name": plan.name, **({"replaced": plan.replaced} if plan.replaced else {})}
    rec.model.update(source="submitted", requires=list(meta.get("requires") or []), submission=sub)
    rec.dataset.update(source=plan.dataset, frames=[0, len(P)], n_frames=len(P))
    rec.metrics = metrics
    rec.timing.update(ms_per_frame=meta.get("ms_per_frame"), frames=len(P))
    rec.status = {"state": "ok", "reason": None, "frame": None, "error_type": None, "provenance": "submitted"}
    rel = f"trajectories/{cell.cell_id}.kitti.txt"
    rec.files = {"kitti": rel, "tum": None, "plot": None, "kitti_sha256": hashlib.sha256(data).hexdigest()}
    rec.artifacts[rel] = data
    return rec


def submit(name: str | None, trajectories: str | Path, meta_path: str | Path, store: str | Path,
           root: str | Path | None = None, alignment: str = "se3", replace: bool = False,
           force: bool = False) -> list:
    """Check, score and store a submission; SubmissionError (nothing written) on any problem."""
    return store_plan(check_submission(name, trajectories, meta_path, store, root, alignment, replace, force),
                      store, alignment)


def store_plan(plan: Plan, store: str | Path, alignment: str = "se3") -> list:
    """Score a checked plan and store its records (rolled back on a failure while writing)."""
    from viobench.leaderboard.records import validate_schema
    from viobench.store import ResultStore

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
                atomic.write_bytes(p, old)
        db.reconcile()
        raise
    finally:
        db.close()
    return records
