"""Checks of a grid that can be made before any cell runs: each is a usage error (`viobench run` exits 2 and
writes nothing), not a failed record that every rerun would then skip.

- a `--config` key that no model of the grid takes (its registry defaults and its factory's parameters);
- a `--frames` range that does not fit a sequence of the grid;
- a model that `requires` IMU or stereo on a dataset that does not have it.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any, Iterable


def config_keys(entry) -> set[str] | None:
    """The configuration keys a model takes, or None when its factory takes any (**kwargs)."""
    keys = set(entry.defaults)
    target = entry.factory
    try:
        sig = inspect.signature(target)
    except (TypeError, ValueError):
        return None
    for p in sig.parameters.values():
        if p.kind is p.VAR_KEYWORD:
            return None
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
            keys.add(p.name)
    return keys


def check_config(models: Iterable[str], config: dict[str, Any]) -> list[str]:
    """Problems with configuration keys that a model of the grid does not take."""
    from viobench.registry import get_model_entry

    problems = []
    for m in models:
        keys = config_keys(get_model_entry(m))
        if keys is None:
            continue
        bad = sorted(set(config) - keys)
        if bad:
            problems.append(f"--config {', '.join(bad)}: model {m!r} has no such configuration key "
                            f"(its keys: {', '.join(sorted(keys)) or 'none'})")
    return problems


def sequence_length(dataset: str, root: str | None, name: str) -> int:
    """The number of frames of a sequence, from the embedded assets or the root's times.txt (no images)."""
    if dataset == "embedded":
        from viobench.data import embedded

        return embedded.info(name).frames
    path = Path(root) / "sequences" / name / "times.txt"
    with open(path, "rb") as f:
        return sum(1 for line in f if line.strip())


def check_frames(frames: tuple[int, int | None] | None, dataset: str, root: str | None,
                 names: Iterable[str]) -> list[str]:
    """Problems with a frame range that does not fit a sequence."""
    from viobench.cell_record import CellFailure
    from viobench.runner import frame_range

    if frames is None:
        return []
    problems = []
    for n in names:
        length = sequence_length(dataset, root, n)
        try:
            frame_range(frames, n, length)
        except CellFailure as f:
            problems.append(f"--frames {frames[0]}:{'' if frames[1] is None else frames[1]}: {f.reason}")
    return problems


def check_requirements(models: Iterable[str], dataset: str, root: str | None, raw_root: str | None,
                       names: Iterable[str]) -> list[str]:
    """Problems with models that need IMU or stereo that a sequence of the dataset lacks."""
    from viobench.cell_record import CellFailure
    from viobench.registry import get_model_entry
    from viobench.runner import check_requirements as check

    entries = [e for e in (get_model_entry(m) for m in models) if e.requires]
    if not entries:
        return []
    problems = []
    for n in names:
        if dataset == "embedded":
            from viobench.data import embedded

            if not embedded.info(n).has_imu:
                problems += [f"model {e.name!r} requires IMU, which embedded sequence {n} does not have"
                             for e in entries if "imu" in e.requires]
            continue
        from viobench.data.odometry import load_sequence

        seq = load_sequence(root, n, raw_root=raw_root)
        for e in entries:
            try:
                check(e.requires, seq, e.name)
            except CellFailure as f:
                problems.append(f.reason)
    return problems


def check_grid(models: list[str], config: dict[str, Any], frames, dataset: str, root: str | None,
               raw_root: str | None, sequences: list[str]) -> list[str]:
    """Every usage problem of a grid (empty: it may run)."""
    from viobench.cells import parse_frames, resolve_sequences

    if isinstance(frames, str):
        frames = parse_frames(frames)
    root_s = None if root is None else str(Path(root).expanduser().resolve())
    names = resolve_sequences(dataset, root_s, sequences)
    return (check_config(models, config) + check_frames(frames, dataset, root_s, names)
            + check_requirements(models, dataset, root_s, raw_root, names))
