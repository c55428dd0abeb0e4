"""Building an ORB vocabulary from training frames, and its cache (`viobench vocab build`).

Frames: every `stride`-th left image (camera 0) of the chosen sequences. For the embedded dataset they are
rendered directly (cached PNGs are read where the sequence is prepared, `cache.is_prepared`); the default
stride 20 gives 997 frames over the train split (19827 frames). With a KITTI root, its
`sequences/NN/image_0/*.png` are read.

Cache: `<cache>/vocab/<name>.txt` and its manifest `<name>.json` (written last), `<cache>` being
`$VIOBENCH_CACHE`, else `$XDG_CACHE_HOME/viobench`, else `~/.cache/viobench` (the directory of
`viobench.data.fingerprint`). A vocabulary is reused while its manifest holds the same parameters (builder
and renderer versions included) and the file's sha256; `default_vocabulary()` builds the default one
(embedded train split, k=10, L=5) when it is missing or stale.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from viobench import atomic
from viobench.baselines.orb_vocab import (BUILDER_VERSION, DEFAULT_FEATURES, DEFAULT_ITERATIONS, DEFAULT_K, DEFAULT_L,
                                          DEFAULT_MAX_DESCRIPTORS, DEFAULT_SEED, _check_kl, build_vocabulary,
                                          orb_descriptors)

__all__ = ["BuildResult", "VocabConfig", "build", "default_config", "default_vocabulary", "read_manifest",
           "resolve_config", "training_frames", "vocab_dir"]

DEFAULT_STRIDE = 20  # every 20th frame: 997 of the train split's 19827 frames
FORMAT_VERSION = 1  # the manifest's layout
_FRAME = re.compile(r"^(\d{6})\.png$")


# ---------------------------------------------------------------------------------------------- frames

@dataclass(frozen=True)
class VocabConfig:
    """What a vocabulary is built from and how; its `params()` are what a cached manifest must match."""

    sequences: tuple[str, ...]
    split: str | None = "train"  # the split the sequences came from, None when named one by one
    root: str | None = None  # a KITTI odometry root (absolute), None for the embedded dataset
    stride: int = DEFAULT_STRIDE
    k: int = DEFAULT_K
    L: int = DEFAULT_L
    seed: int = DEFAULT_SEED
    iterations: int = DEFAULT_ITERATIONS
    n_features: int = DEFAULT_FEATURES
    max_descriptors: int = DEFAULT_MAX_DESCRIPTORS  # 0: no cap

    @property
    def source(self) -> str:
        """'embedded' (rendered) or 'kitti' (a root's PNGs)."""
        return "embedded" if self.root is None else "kitti"

    def params(self) -> dict:
        """The parameters a reusable vocabulary's manifest must hold (with the builder and renderer versions)."""
        from viobench.data import cache

        return {"format": FORMAT_VERSION, "builder": BUILDER_VERSION, "source": self.source, "root": self.root,
                "split": self.split, "sequences": list(self.sequences), "stride": self.stride, "k": self.k,
                "L": self.L, "seed": self.seed, "iterations": self.iterations, "n_features": self.n_features,
                "max_descriptors": self.max_descriptors,
                "renderer": cache._renderer_version() if self.root is None else None}

    @property
    def name(self) -> str:
        """The cache file stem: source, split or sequences, k, L and a digest of the other parameters."""
        what = self.split or "seq" + "-".join(self.sequences)
        source = self.source if self.root is None else "kitti-" + hashlib.sha256(self.root.encode()).hexdigest()[:8]
        rest = {k: v for k, v in asdict(self).items() if k not in ("k", "L", "root", "split", "sequences")}
        digest = hashlib.sha256(json.dumps(rest, sort_keys=True).encode()).hexdigest()[:8]
        return f"orb-{source}-{what}-k{self.k}-L{self.L}-{digest}"


def _sequence_names(sequences: str | Sequence[str] | None, split: str | None) -> tuple[list[str], str | None]:
    """(names, split) from '00,6' or a split name; ValueError for the test split or unknown splits."""
    from viobench.data.embedded import SPLITS

    test = SPLITS["test"]
    if sequences and split:
        raise ValueError("give either sequences or a split, not both")
    if not sequences:
        split = split or "train"
        if split in ("test", "all"):
            raise ValueError(f"split {split!r} holds the test sequences ({', '.join(test)}): test frames never go into "
                             "a vocabulary; use the 'train' split")
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; vocabularies are built from the 'train' split")
        names = list(SPLITS[split])
    else:
        toks = sequences.split(",") if isinstance(sequences, str) else list(sequences)
        names = []
        for tok in (t.strip() for t in toks):
            if not tok:
                continue
            if tok.isdigit() and len(tok) <= 2:
                tok = f"{int(tok):02d}"
            if tok not in names:
                names.append(tok)
        if not names:
            raise ValueError("no sequences given")
        split = None
    bad = [n for n in names if n in test]
    if bad:
        raise ValueError(f"sequence(s) {', '.join(bad)} belong to the test split ({', '.join(test)}): test frames "
                         "never go into a vocabulary; use the train split "
                         f"({', '.join(SPLITS['train'])}) or some of its sequences")
    return names, split


def resolve_config(sequences: str | Sequence[str] | None = None, split: str | None = None,
                   root: str | Path | None = None, *, stride: int = DEFAULT_STRIDE, k: int = DEFAULT_K,
                   L: int = DEFAULT_L, seed: int = DEFAULT_SEED, iterations: int = DEFAULT_ITERATIONS,
                   n_features: int = DEFAULT_FEATURES, max_descriptors: int = DEFAULT_MAX_DESCRIPTORS) -> VocabConfig:
    """A checked `VocabConfig`: test-split sequences, bad ranges, unknown sequences and missing roots refused."""
    from viobench.data import embedded

    _check_kl(k, L)
    for what, v, low in (("stride", stride, 1), ("iterations", iterations, 1), ("n_features", n_features, 1),
                         ("max_descriptors", max_descriptors, 0)):
        if int(v) != v or v < low:
            raise ValueError(f"{what}={v}: expected an integer >= {low}")
    names, split = _sequence_names(sequences, split)
    if root is None:
        for n in names:
            if n not in embedded.SEQUENCES:
                raise ValueError(f"unknown sequence {n!r}; embedded sequences are {', '.join(embedded.SEQUENCES)} "
                                 "(or give a KITTI root)")
            if not embedded.info(n).renderable:
                raise ValueError(f"sequence {n}: the embedded dataset has no calibration for it, so it cannot be rendered")
        root_s = None
    else:
        r = Path(root).expanduser()
        if not r.is_dir():
            raise FileNotFoundError(f"KITTI root {root}: no such directory")
        for n in names:
            if not (r / "sequences" / n / "image_0").is_dir():
                raise FileNotFoundError(f"{r / 'sequences' / n / 'image_0'}: no such directory (sequence {n} of the "
                                        "KITTI root has no left images)")
        root_s = str(r.resolve())
    return VocabConfig(tuple(names), split, root_s, int(stride), int(k), int(L), int(seed), int(iterations),
                       int(n_features), int(max_descriptors))


@dataclass
class FrameStats:
    """Frames read per sequence and where the time went."""

    frames: dict[str, int] = field(default_factory=dict)
    rendered: int = 0
    reused: int = 0
    world_s: float = 0.0  # building the embedded worlds
    image_s: float = 0.0  # rendering or reading images
    orb_s: float = 0.0  # ORB extraction


def _frame_plan(cfg: VocabConfig) -> list[tuple[str, list[int], list[Path] | None]]:
    """(sequence, frame indices, PNG paths or None to render) of every sequence."""
    from viobench.data import cache, embedded

    plan = []
    for name in cfg.sequences:
        if cfg.root is None:
            ks = list(range(0, embedded.info(name).frames, cfg.stride))
            if cache.is_prepared(cache.default_root(), name):
                folder = cache.default_root() / "sequences" / name / "image_0"
                plan.append((name, ks, [folder / f"{k:06d}.png" for k in ks]))
            else:
                plan.append((name, ks, None))
        else:
            folder = Path(cfg.root) / "sequences" / name / "image_0"
            files = sorted(p for p in folder.iterdir() if _FRAME.match(p.name))
            if not files:
                raise ValueError(f"{folder}: no NNNNNN.png images")
            files = files[::cfg.stride]
            plan.append((name, [int(p.stem) for p in files], files))
    return plan


def training_frames(cfg: VocabConfig, stats: FrameStats | None = None, progress: bool = False
                    ) -> Iterator[tuple[str, int, np.ndarray]]:
    """(sequence, frame index, gray left image) of every `stride`-th training frame of `cfg`."""
    from tqdm import tqdm

    from viobench.data import cache
    from viobench.data.errors import DataError

    stats = stats if stats is not None else FrameStats()
    plan = _frame_plan(cfg)
    verb = "render+ORB" if any(files is None for _, _, files in plan) else "read+ORB"
    bar = tqdm(total=sum(len(ks) for _, ks, _ in plan), desc=f"vocab frames ({verb})", unit="frame",
               disable=not progress)
    try:
        for name, ks, files in plan:
            renderer = poses = None
            if files is None:
                from viobench.data.render import Renderer
                from viobench.data.world import build_world

                t = time.perf_counter()
                poses, P0, _ = cache._pose_and_calib(name)
                w, h = cache.IMAGE_SIZE[name]
                renderer = Renderer(build_world(poses, cache.WORLD_SEED + int(name)), P0[:, :3], w, h)
                stats.world_s += time.perf_counter() - t
            stats.frames[name] = 0
            for j, k in enumerate(ks):
                t = time.perf_counter()
                if renderer is not None:
                    img = renderer.render(poses[k])
                    stats.rendered += 1
                else:
                    img = cv2.imread(str(files[j]), cv2.IMREAD_GRAYSCALE)
                    if img is None:
                        raise DataError(files[j], "unreadable", expected="a gray PNG image")
                    stats.reused += 1
                stats.image_s += time.perf_counter() - t
                stats.frames[name] += 1
                bar.update(1)
                yield name, k, img
            del renderer
    finally:
        bar.close()


def collect_descriptors(cfg: VocabConfig, progress: bool = False) -> tuple[list[np.ndarray], FrameStats]:
    """ORB descriptors of each training frame of `cfg` (one array per image) and the frame statistics."""
    stats = FrameStats()
    out = []
    for _, _, img in training_frames(cfg, stats, progress):
        t = time.perf_counter()
        out.append(orb_descriptors([img], cfg.n_features))
        stats.orb_s += time.perf_counter() - t
    return out, stats


# ---------------------------------------------------------------------------------------------- cache

def vocab_dir() -> Path:
    """`<cache>/vocab`: $VIOBENCH_CACHE, else $XDG_CACHE_HOME/viobench, else ~/.cache/viobench (as fingerprints)."""
    from viobench.data import fingerprint

    return fingerprint.cache_path().parent / "vocab"


def manifest_path(path: str | Path) -> Path:
    """The manifest beside a vocabulary file: `<name>.json`."""
    return Path(path).with_suffix(".json")


def read_manifest(path: str | Path) -> dict | None:
    """The manifest of a vocabulary file (or the manifest itself), None where there is none or it is unreadable."""
    p = Path(path)
    p = p if p.suffix == ".json" else manifest_path(p)
    try:
        m = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) else None


def _is_current(path: Path, cfg: VocabConfig) -> bool:
    """The file exists, its manifest holds `cfg`'s parameters and the file's sha256."""
    from viobench.data.cache import sha256_file

    m = read_manifest(path)
    if not m or not path.is_file() or any(m.get(k) != v for k, v in cfg.params().items()):
        return False
    return m.get("size_bytes") == path.stat().st_size and m.get("sha256") == sha256_file(path)


@dataclass
class BuildResult:
    """A built (or reused) vocabulary: where, how big, how long."""

    path: Path
    manifest_path: Path
    reused: bool
    words: int
    nodes: int
    descriptors: int
    seconds: float
    manifest: dict


def _result(path: Path, reused: bool, m: dict) -> BuildResult:
    return BuildResult(path, manifest_path(path), reused, int(m["words"]), int(m["nodes"]),
                       int(m["descriptors_used"]), float(m["build_seconds"]), m)


def build(cfg: VocabConfig, out: str | Path | None = None, force: bool = False, progress: bool = True) -> BuildResult:
    """Build the vocabulary of `cfg` into `out` (default `<cache>/vocab/<name>.txt`), manifest last; reuse a current one."""
    from viobench.data.cache import _exclusive

    path = Path(out).expanduser() if out is not None else vocab_dir() / f"{cfg.name}.txt"
    if path.suffix != ".txt":
        raise ValueError(f"{path}: a vocabulary file must end in .txt (its manifest is written beside it as .json)")
    if not force and _is_current(path, cfg):
        return _result(path, True, read_manifest(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(path.parent / f".{path.name}.lock"):  # another process may be building the same file
        if not force and _is_current(path, cfg):
            return _result(path, True, read_manifest(path))
        return _build_locked(cfg, path, progress)


def _build_locked(cfg: VocabConfig, path: Path, progress: bool) -> BuildResult:
    from viobench import __version__
    from viobench.data.cache import sha256_file

    t0 = time.perf_counter()
    per_image, stats = collect_descriptors(cfg, progress)
    t1 = time.perf_counter()
    total = int(sum(len(d) for d in per_image))
    if not total:
        raise ValueError(f"no ORB descriptors in the {len(per_image)} frames of sequence(s) "
                         f"{', '.join(cfg.sequences)}: nothing to build a vocabulary from")
    voc = build_vocabulary(per_image, cfg.k, cfg.L, cfg.seed, cfg.iterations, cfg.max_descriptors or None, progress)
    t2 = time.perf_counter()
    manifest_path(path).unlink(missing_ok=True)  # a stale manifest must not describe the new file
    voc.save_text(path)
    t3 = time.perf_counter()
    m = cfg.params() | {
        "file": path.name, "sha256": sha256_file(path), "size_bytes": path.stat().st_size,
        "frames": stats.frames, "images": len(per_image), "descriptors": total,
        "descriptors_used": min(total, cfg.max_descriptors) if cfg.max_descriptors else total,
        "nodes": voc.n_nodes, "words": voc.n_words,
        "words_unseen": int((voc.image_hits == 0).sum()), "words_in_every_image": int((voc.image_hits == len(per_image)).sum()),
        "rendered_frames": stats.rendered, "read_frames": stats.reused,
        "build_seconds": round(t3 - t0, 3),
        "seconds": {"world": round(stats.world_s, 3), "images": round(stats.image_s, 3), "orb": round(stats.orb_s, 3),
                    "frames_total": round(t1 - t0, 3), "kmeans_and_weights": round(t2 - t1, 3),
                    "write": round(t3 - t2, 3)},
        "viobench_version": __version__, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "text_format": "DBoW2 text (ORB-SLAM3 loadFromTextFile), no trailing newline",
    }
    atomic.write_text(manifest_path(path), json.dumps(m, indent=1, sort_keys=True) + "\n")
    return _result(path, False, m)


_build = build  # `default_vocabulary`'s argument `build` hides the function


def default_config() -> VocabConfig:
    """The default vocabulary: embedded train split, every 20th frame, k=10, L=5, seed 0."""
    return resolve_config(split="train")


def default_vocabulary(progress: bool = True, build: bool = True) -> Path:
    """The cached default vocabulary, built when missing or stale (FileNotFoundError then if not `build`)."""
    cfg = default_config()
    path = vocab_dir() / f"{cfg.name}.txt"
    if _is_current(path, cfg):
        return path
    if not build:
        raise FileNotFoundError(f"viobench's ORB vocabulary {path} is missing or stale: build it with "
                                "`viobench vocab build`")
    return _build(cfg, path, progress=progress).path
