"""The embedded dataset's real KITTI assets: poses, times, calibration and 100 Hz IMU of 00-10.

The assets live in one xz tarball inside the package (see assets/LICENSE-DATA). Images are not shipped;
`viobench.data.cache` renders them from these poses into a KITTI-layout root.
"""

from __future__ import annotations

import io
import tarfile
from dataclasses import dataclass
from functools import lru_cache
from importlib.resources import files

import numpy as np

from viobench.geometry import kitti_rows_to_poses

ASSET = "kitti_odometry.tar.xz"
SEQUENCES = tuple(f"{i:02d}" for i in range(11))
SPLITS = {
    "train": ("00", "01", "02", "05", "06", "08", "09"),  # the paper's training split
    "test": ("04", "07", "10"),  # the paper's test split
    "all": SEQUENCES,
}
# Raw drive behind each sequence (from the KITTI devkit's mapping); its date picks the raw calibration.
RAW_DATE = {"00": "2011_10_03", "01": "2011_10_03", "02": "2011_10_03", "03": "2011_09_26"} | {
    s: "2011_09_30" for s in ("04", "05", "06", "07", "08", "09", "10")}


def asset_path() -> str:
    return str(files("viobench.data") / "assets" / ASSET)


@lru_cache(maxsize=1)
def _members() -> dict[str, bytes]:
    with tarfile.open(asset_path(), mode="r:xz") as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers() if m.isfile()}


def member(name: str) -> bytes | None:
    """The bytes of one asset file (e.g. 'poses/04.txt'), or None if it is not shipped."""
    return _members().get(name)


def imu_rows(name: str) -> np.ndarray | None:
    """The (10*(N-1)+1, 6) IMU rows of a sequence as float64, or None where KITTI has no IMU (03)."""
    data = member(f"imu/{name}.npy")
    return None if data is None else np.load(io.BytesIO(data)).astype(np.float64)


def T_velo_imu() -> np.ndarray:
    """IMU -> velodyne from the raw calib_imu_to_velo.txt (2011_09_30; the 2011_10_03 file holds the same values)."""
    kv = _key_values(member("raw/2011_09_30/calib_imu_to_velo.txt"))
    T = np.eye(4)
    T[:3, :3] = kv["R"].reshape(3, 3)
    T[:3, 3] = kv["T"]
    return T


def _key_values(data: bytes) -> dict[str, np.ndarray]:
    """'key: numbers' lines of a shipped (trusted) calibration file; non-numeric lines are skipped."""
    out = {}
    for line in data.decode().splitlines():
        key, _, rest = line.partition(":")
        try:
            out[key.strip()] = np.array(rest.split(), dtype=float)
        except ValueError:
            continue
    return out


def _table(name: str) -> np.ndarray:
    return np.loadtxt(io.BytesIO(member(name)), ndmin=2)


@dataclass(frozen=True)
class EmbeddedInfo:
    """What the assets say about one sequence, before any rendering."""

    name: str
    frames: int
    duration_s: float
    path_length_m: float
    has_calib: bool
    has_imu: bool

    @property
    def renderable(self) -> bool:
        return self.has_calib


def info(name: str) -> EmbeddedInfo:
    """Frames, duration and path length of an embedded sequence, from its real poses and times."""
    if name not in SEQUENCES:
        raise KeyError(f"no embedded sequence {name!r}; embedded sequences are {', '.join(SEQUENCES)}")
    times = _table(f"sequences/{name}/times.txt")[:, 0]
    poses = kitti_rows_to_poses(_table(f"poses/{name}.txt"))
    length = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())
    return EmbeddedInfo(name, len(times), float(times[-1] - times[0]), length,
                        member(f"sequences/{name}/calib.txt") is not None, member(f"imu/{name}.npy") is not None)


def resolve_names(sequences: str | None = None, split: str | None = None) -> list[str]:
    """Sequence names from '04,07,10' or a split name ('train', 'test', 'all'); a clear error otherwise."""
    if sequences and split:
        raise ValueError("give either --sequences or --split, not both")
    if split:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
        return list(SPLITS[split])
    if not sequences:
        return list(SPLITS["test"])
    names = []
    for tok in sequences.split(","):
        tok = tok.strip()
        if not tok:
            continue
        if tok.isdigit() and len(tok) <= 2:
            tok = f"{int(tok):02d}"
        if tok not in SEQUENCES:
            raise ValueError(f"unknown sequence {tok!r}; embedded sequences are {', '.join(SEQUENCES)}")
        names.append(tok)
    return names
