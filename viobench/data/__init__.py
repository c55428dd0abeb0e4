"""The KITTI data layer: records, readers, the embedded dataset and its cache."""

from __future__ import annotations

from pathlib import Path

from viobench.data.errors import DataError, MissingImuError, Notice
from viobench.data.records import Calibration, ImuStream, Sequence, SourceInfo

__all__ = ["Calibration", "DataError", "ImuStream", "MissingImuError", "Notice", "Sequence", "SourceInfo",
           "open_sequence"]


def open_sequence(name: str, root: str | Path | None = None, raw_root: str | Path | None = None,
                  progress: bool = True, world: int = 0) -> Sequence:
    """Open a sequence: from a KITTI root when `root` is given, else from the embedded dataset.

    The embedded dataset is rendered into the user cache (`viobench.data.cache.default_root()`) on first
    use, with a progress bar; later calls read the cache. `world` >= 1 opens an extra training world
    (`viobench.data.cache.world_root`), rendered the same way on first use.
    """
    from viobench.data import cache, embedded
    from viobench.data.odometry import load_sequence

    if root is None:
        name = embedded.resolve_names(name)[0]
        root = cache.world_root(world)
        if not cache.is_prepared(root, name, world):
            result = cache.prepare_sequence(name, root, progress=progress, world=world)
            if result.status == "skipped":
                raise DataError(root, result.message)
    elif world:
        raise ValueError(f"world {world}: extra worlds exist only for the embedded dataset (no root)")
    return load_sequence(root, name, raw_root=raw_root)
