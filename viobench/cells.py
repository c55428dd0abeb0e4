"""Grid cells: a `Cell` (model x corruption x severity x sequence x seed, plus dataset and env settings), its
canonical key and sha256 hash, and `make_cells`, which expands a grid and prepares its data.

Cells are identified by `Cell.hash`: sha256 of the canonical JSON (sorted keys, no spaces) of the model
name and full configuration (registry defaults included), the corruption string, severity and parameter
overrides, the sequence, the seed, the dataset source and checksum, the frame range, the env settings
(stereo, image size, IMU window) and the alignment. The data root is not part of it: the checksum is.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from viobench.results import jsonable

CELL_HASH_VERSION = 1
DATASETS = ("embedded", "kitti")
EVERY = "every"  # --corruption every: none, each single built-in corruption, all



# ===================================================================== cells
def canonical_json(obj: Any) -> str:
    return json.dumps(jsonable(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def sha256_hex(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj).encode("utf-8")).hexdigest()


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+@-]+", "-", str(text)).strip("-") or "x"


@dataclass(frozen=True, eq=False)
class Cell:
    """One point of the grid. `model_config` is the full configuration (registry defaults included)."""

    model: str
    sequence: str
    corruption: str = "none"
    severity: int | None = None  # 1..5; None = the paper's setting
    seed: int = 0
    model_config: dict[str, Any] = field(default_factory=dict)
    corruption_params: dict[str, dict[str, Any]] | None = None
    dataset: str = "embedded"  # "embedded" or "kitti"
    root: str | None = None  # data root (None: the embedded cache); not hashed
    raw_root: str | None = None  # KITTI raw root for IMU; not hashed
    checksum: str = ""  # the dataset's checksum (manifest) or fingerprint, see dataset_checksum
    frames: tuple[int, int | None] | None = None  # (start, stop); None = the whole sequence
    stereo: bool = False
    image_size: tuple[int, int] | None = None
    imu_window: int = 11
    alignment: str = "se3"

    def key(self) -> dict[str, Any]:
        """The canonical configuration the cell hash is taken over (plain JSON)."""
        return jsonable({
            "v": CELL_HASH_VERSION,
            "model": {"name": self.model, "config": self.model_config},
            "corruption": {"spec": self.corruption, "severity": self.severity, "params": self.corruption_params},
            "sequence": self.sequence, "seed": int(self.seed),
            "dataset": {"source": self.dataset, "checksum": self.checksum},
            "frames": None if self.frames is None else list(self.frames),
            "env": {"stereo": bool(self.stereo), "image_size": None if self.image_size is None else list(self.image_size),
                    "imu_window": int(self.imu_window)},
            "alignment": self.alignment,
        })

    @property
    def hash(self) -> str:
        h = self.__dict__.get("_hash")
        if h is None:
            h = sha256_hex(self.key())
            object.__setattr__(self, "_hash", h)
        return h

    @property
    def model_config_hash(self) -> str:
        return sha256_hex({"name": self.model, "config": self.model_config})

    @property
    def cell_id(self) -> str:
        sev = "paper" if self.severity is None else f"sev{self.severity}"
        fr = "" if self.frames is None else f"_f{self.frames[0]}-{'' if self.frames[1] is None else self.frames[1]}"
        return (f"{_slug(self.model)}_{_slug(self.corruption)}_{sev}_{_slug(self.sequence)}{fr}_"
                f"s{self.seed}_{self.hash[:10]}")

    def label(self) -> str:
        sev = "" if self.severity is None else f"@{self.severity}"
        return f"{self.model} {self.corruption}{sev} {self.sequence} seed {self.seed}"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Cell) and other.hash == self.hash

    def __hash__(self) -> int:
        return hash(self.hash)


def parse_frames(text: str | None) -> tuple[int, int | None] | None:
    """'START:STOP' (either may be empty) -> (start, stop or None); None or '' or ':' -> None."""
    if text is None or text.strip() in ("", ":"):
        return None
    a, sep, b = text.strip().partition(":")
    if not sep:
        raise ValueError(f"--frames must be START:STOP (e.g. 0:100, 100:), got {text!r}")
    try:
        start = int(a) if a.strip() else 0
        stop = int(b) if b.strip() else None
    except ValueError:
        raise ValueError(f"--frames must be START:STOP with integers, got {text!r}") from None
    if start < 0 or (stop is not None and stop <= start + 1):
        raise ValueError(f"--frames {text!r}: need 0 <= START and STOP > START + 1 (at least 2 frames)")
    return start, stop


def expand_corruptions(specs: Iterable[str]) -> list[str]:
    """Corruption strings of the grid: each is validated; 'every' expands to none, each built-in, all."""
    from viobench.corruptions import ALL_ORDER, parse_corruption

    out: list[str] = []
    for s in specs:
        s = s.strip()
        if not s:
            continue
        names = ["none", *ALL_ORDER, "all"] if s == EVERY else [s]
        for n in names:
            parse_corruption(n)  # a clear error for unknown names
            if n not in out:
                out.append(n)
    return out or ["none"]


def parse_severity(v: int | str | None) -> int | None:
    if v is None or v == "" or v == "paper":
        return None
    try:
        s = int(v)
    except (TypeError, ValueError):
        raise ValueError(f"severity must be 1..5 or 'paper', got {v!r}") from None
    if s not in (1, 2, 3, 4, 5):
        raise ValueError(f"severity must be 1..5 or 'paper', got {v!r}")
    return s


def dataset_checksum(dataset: str, root: str | Path | None, sequence: str) -> str:
    """The checksum of a sequence's data: the manifest's when it has one (the embedded dataset always does),
    else `fingerprint:<sha256>` over times.txt, calib files, the pose file, the IMU .mat and the contents of
    the image files (`viobench.data.fingerprint`: each file is read once, its digest cached)."""
    from viobench.data import cache
    from viobench.data.fingerprint import sequence_fingerprint
    from viobench.data.odometry import read_manifest

    root = Path(cache.default_root() if root is None else root).expanduser()
    _, checksum = read_manifest(root / "sequences" / sequence / "manifest.json")
    return checksum or sequence_fingerprint(root, sequence)


def resolve_sequences(dataset: str, root: str | None, sequences: list[str]) -> list[str]:
    """The grid's sequence names, checked against the dataset (nothing is rendered)."""
    from viobench.data import embedded
    from viobench.data.odometry import list_sequences

    if dataset == "embedded":
        return embedded.resolve_names(",".join(sequences)) if sequences else list(embedded.SPLITS["test"])
    if dataset == "kitti":
        if not root:
            raise ValueError("--dataset kitti needs --root (a KITTI odometry root)")
        have = list_sequences(root)
        names = [f"{int(s):02d}" if s.isdigit() and len(s) <= 2 else s for s in sequences] or have
        missing = [n for n in names if n not in have]
        if missing:
            raise ValueError(f"{root}: no sequence {', '.join(missing)}; found {', '.join(have) or 'none'}")
        return names
    raise ValueError(f"unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")


def prepare_sequences(dataset: str, root: str | None, names: list[str], progress: bool) -> None:
    """Render the embedded sequences that are not in the cache yet (a KITTI root needs nothing)."""
    from viobench.data import cache
    from viobench.data.errors import DataError

    if dataset != "embedded":
        return
    r = Path(root).expanduser() if root else cache.default_root()
    for n in names:
        if not cache.is_prepared(r, n):
            res = cache.prepare_sequence(n, r, progress=progress)
            if res.status == "skipped":
                raise DataError(r, res.message)


def _severities(spec: str, sevs: list[int | None], params: dict | None) -> list[int | None]:
    """The distinct severities of one corruption string: a level that gives the same configs as the paper's
    setting is the paper's (None); 'none' has no severity."""
    from viobench.corruptions import build_configs

    if spec == "none":
        return [None]
    paper = build_configs(spec, None, params)
    out: list[int | None] = []
    for s in sevs:
        s = None if s is not None and build_configs(spec, s, params) == paper else s
        if s not in out:
            out.append(s)
    return out


def make_cells(models: Iterable[str], corruptions: Iterable[str] = ("none",), severities: Iterable = (None,),
               sequences: Iterable[str] = (), seeds: Iterable[int] = (0,), *, dataset: str = "embedded",
               root: str | Path | None = None, raw_root: str | Path | None = None,
               model_config: dict[str, Any] | None = None, corruption_params: dict | None = None,
               frames: tuple[int, int | None] | str | None = None, image_size: tuple[int, int] | None = None,
               imu_window: int = 11, alignment: str = "se3", progress: bool = True,
               announce: Callable[[int, list[str]], None] | None = None) -> list[Cell]:
    """The grid model x corruption x severity x sequence x seed, validated, with dataset checksums.

    Defaults: the paper's test split (04, 07, 10) of the embedded dataset (rendered now if needed), seed 0,
    the paper's severity. 'none' runs once whatever the severities, and a severity giving the same
    configuration as the paper's setting is recorded as the paper's (None). A model that `requires` stereo gets
    stereo observations. `announce(n_cells, sequences)` is called with the grid's size before any data is
    prepared (rendering the embedded dataset can take minutes).
    """
    from viobench.alignment import ALIGNMENTS
    from viobench.registry import get_model_entry

    if alignment not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {alignment!r}; one of {', '.join(ALIGNMENTS)}")
    entries = [get_model_entry(m) for m in models]
    if not entries:
        raise ValueError("no model given")
    corrs = expand_corruptions(corruptions)
    sevs = list(dict.fromkeys(parse_severity(s) for s in severities)) or [None]
    seed_list = [int(s) for s in seeds] or [0]
    if any(s < 0 for s in seed_list):
        raise ValueError(f"seeds must be non-negative, got {seed_list}")
    if isinstance(frames, str):
        frames = parse_frames(frames)
    root_s = None if root is None else str(Path(root).expanduser().resolve())
    names = resolve_sequences(dataset, root_s, list(sequences))
    if announce is not None:
        n = sum(len(_severities(c, sevs, corruption_params)) for c in corrs) * len(entries) * len(names) * len(seed_list)
        announce(n, names)
    prepare_sequences(dataset, root_s, names, progress)
    sums = {n: dataset_checksum(dataset, root_s, n) for n in names}
    cells: list[Cell] = []
    for e in entries:
        cfg = jsonable({**e.defaults, **(model_config or {})})
        for c in corrs:
            for sev in _severities(c, sevs, corruption_params):
                for n in names:
                    for seed in seed_list:
                        cell = Cell(model=e.name, sequence=n, corruption=c, severity=sev, seed=seed,
                                    model_config=cfg, corruption_params=corruption_params, dataset=dataset,
                                    root=root_s, raw_root=None if raw_root is None else str(raw_root),
                                    checksum=sums[n], frames=None if frames is None else tuple(frames),
                                    stereo="stereo" in e.requires,
                                    image_size=None if image_size is None else tuple(image_size),
                                    imu_window=int(imu_window), alignment=alignment)
                        if cell not in cells:
                            cells.append(cell)
    return cells


