"""The embedded dataset's cache: render the real poses into a KITTI-layout root, once, resumably.

Layout written under the root (the same layout real KITTI uses, read by the same reader):
`poses/XX.txt`, `imus/XX.mat`, `sequences/XX/{times.txt, calib.txt, calib_imu.txt, image_0/, image_1/}`,
plus, beside the canonical PNGs, a decoded uint8 cache `sequences/XX/image_K.npy` (memory-mapped on
read) and `sequences/XX/manifest.json`, written last, whose checksums mark the sequence complete.
Every file is written to a temporary name and renamed; an interrupted prepare resumes where it stopped.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from viobench import atomic
from viobench.data import embedded
from viobench.geometry import kitti_rows_to_poses

FORMAT_VERSION = 1
WORLD_SEED = 20261214  # the world of sequence XX is built with seed WORLD_SEED + int(XX)
WORLD_STRIDE = 1000  # extra world w of sequence XX: seed WORLD_SEED + int(XX) + WORLD_STRIDE * w
RENDERED_CAMERAS = (0, 1)  # gray left and right; the colour cameras 2 and 3 are not rendered
EXTRA_WORLD_CAMERAS = (0,)  # extra worlds are training data for monocular-pair models: camera 0 only
IMAGE_SIZE = {"00": (1241, 376), "01": (1241, 376), "02": (1241, 376), "03": (1242, 375)} | {
    s: (1226, 370) for s in ("04", "05", "06", "07", "08", "09", "10")}
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 3]
CHUNK = 16  # frames a worker renders per task


def default_root() -> Path:
    """The embedded cache root: $VIOBENCH_DATA, else $XDG_CACHE_HOME/viobench/kitti, else ~/.cache/viobench/kitti."""
    env = os.environ.get("VIOBENCH_DATA")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or "~/.cache"
    return Path(base).expanduser() / "viobench" / "kitti"


def check_world(world: int) -> int:
    """`world` as an int; a clear error for a negative one."""
    if int(world) < 0:
        raise ValueError(f"world must be >= 0, got {world}")
    return int(world)


def world_seed(name: str, world: int = 0) -> int:
    """The seed of a sequence's procedural world: world 0 is the benchmark's; w >= 1 are training-only extras."""
    return WORLD_SEED + int(name) + WORLD_STRIDE * check_world(world)


def world_root(world: int = 0, base: Path | None = None) -> Path:
    """Where world `world` is rendered: the cache root for 0, a KITTI-layout root `<root>/worlds/<w>` for the
    extras (inside the cache, so removing the cache removes them)."""
    world = check_world(world)
    base = Path(base) if base is not None else default_root()
    return base if world == 0 else base / "worlds" / str(world)


def world_cameras(world: int = 0) -> tuple[int, ...]:
    """The cameras a world renders: both gray ones for world 0, camera 0 for the extras."""
    return RENDERED_CAMERAS if int(world) == 0 else EXTRA_WORLD_CAMERAS


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_array(a: np.ndarray) -> str:
    """sha256 of an array's raw bytes, frame by frame (works on memory maps without loading them)."""
    h = hashlib.sha256()
    for k in range(a.shape[0]):
        h.update(np.ascontiguousarray(a[k]).data)
    return h.hexdigest()


write_atomic = atomic.write_bytes


def _renderer_version() -> str:
    """The version of the rendered pixels: caches of another version are re-rendered."""
    from viobench.data.render import RENDER_VERSION

    return RENDER_VERSION


def _pose_and_calib(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground-truth poses (N,4,4), P0 and P1 (3x4) of an embedded sequence, from the shipped files."""
    poses = kitti_rows_to_poses(embedded._table(f"poses/{name}.txt"))
    kv = embedded._key_values(embedded.member(f"sequences/{name}/calib.txt"))
    return poses, kv["P0"].reshape(3, 4), kv["P1"].reshape(3, 4)


def T_cam0_imu(name: str) -> np.ndarray:
    """IMU -> camera 0 of an embedded sequence: [Tr; 0 0 0 1] @ T_velo_imu (the shared README's rule)."""
    kv = embedded._key_values(embedded.member(f"sequences/{name}/calib.txt"))
    Tr = np.eye(4)
    Tr[:3, :] = kv["Tr"].reshape(3, 4)
    return Tr @ embedded.T_velo_imu()


@dataclass
class PrepareResult:
    name: str
    root: Path
    status: str  # "prepared", "already prepared", "skipped"
    frames: int = 0
    rendered: int = 0
    reused: int = 0
    seconds: float = 0.0
    message: str = ""


@dataclass
class VerifyResult:
    name: str
    ok: bool
    problems: list[str] = field(default_factory=list)


def manifest_path(root: Path, name: str) -> Path:
    return Path(root) / "sequences" / name / "manifest.json"


def read_manifest(root: Path, name: str) -> dict | None:
    p = manifest_path(root, name)
    if not p.exists():
        return None
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        from viobench.data.errors import DataError

        raise DataError(p, f"not valid JSON ({e})", expected="a viobench manifest") from e


def is_prepared(root: Path, name: str, world: int | None = None) -> bool:
    """Quick check: a complete manifest of the current format (and of `world`, when given) whose files all
    exist with their sizes."""
    try:
        m = read_manifest(root, name)
    except ValueError:
        return False
    if not m or m.get("format") != FORMAT_VERSION or m.get("renderer") != _renderer_version():
        return False
    if world is not None and m.get("world_seed") != world_seed(name, world):
        return False
    root = Path(root)
    return all((root / rel).exists() and (root / rel).stat().st_size == size for rel, size in m["sizes"].items())


def _text_files(name: str) -> dict[str, bytes]:
    """The small files of a sequence's KITTI layout, relative path -> bytes."""
    T = T_cam0_imu(name)
    calib_imu = ("# viobench extension: IMU -> camera 0, = [Tr; 0 0 0 1] @ T_velo_imu "
                 "(raw calib_imu_to_velo.txt)\nT_cam0_imu: " + " ".join(f"{v:.12e}" for v in T[:3, :].ravel()) + "\n")
    return {
        f"poses/{name}.txt": embedded.member(f"poses/{name}.txt"),
        f"sequences/{name}/times.txt": embedded.member(f"sequences/{name}/times.txt"),
        f"sequences/{name}/calib.txt": embedded.member(f"sequences/{name}/calib.txt"),
        f"sequences/{name}/calib_imu.txt": calib_imu.encode(),
    }


def _write_imu(root: Path, name: str) -> str | None:
    rows = embedded.imu_rows(name)
    if rows is None:
        return None
    rel = f"imus/{name}.mat"
    buf = io.BytesIO()
    scipy.io.savemat(buf, {"imu_data_interp": rows}, format="5", do_compression=False)
    data = bytearray(buf.getvalue())
    # The MAT v5 header's 116 text bytes carry a creation time; fix them so the file is reproducible.
    data[:116] = b"MATLAB 5.0 MAT-file, written by viobench from the embedded KITTI IMU".ljust(116)
    write_atomic(root / rel, bytes(data))
    return rel


def write_layout(name: str, root: Path) -> tuple[dict[str, bytes], str | None]:
    """Write a sequence's poses, times, calibration and IMU (no images) into a KITTI-layout root."""
    files = _text_files(name)
    for rel, data in files.items():
        write_atomic(Path(root) / rel, data)
    return files, _write_imu(Path(root), name)


_WORKER: dict = {}


def _worker_renderer(name: str, world: int = 0):
    """One renderer per process and (sequence, world): the world is built once per process."""
    if _WORKER.get("key") != (name, world):
        from viobench.data.render import Renderer
        from viobench.data.world import build_world

        poses, P0, _ = _pose_and_calib(name)
        w, h = IMAGE_SIZE[name]
        _WORKER.clear()
        _WORKER.update(key=(name, world), poses=poses,
                       renderer=Renderer(build_world(poses, world_seed(name, world)), P0[:, :3], w, h))
    return _WORKER


def _render_chunk(root: str, name: str, k0: int, k1: int, world: int = 0) -> tuple[int, int]:
    """Render (or reuse) frames k0..k1-1 of the world's cameras into PNGs and the partial decoded caches."""
    root_p = Path(root)
    seq_dir = root_p / "sequences" / name
    cameras = world_cameras(world)
    maps = {c: np.load(seq_dir / f".image_{c}.npy.partial", mmap_mode="r+") for c in cameras}
    _, P0, P1 = _pose_and_calib(name)
    offset = {0: np.eye(4), 1: np.eye(4)}
    offset[1][0, 3] = -P1[0, 3] / P1[0, 0]  # the right camera sits at +baseline along camera-0's x
    rendered = reused = 0
    state = None
    for k in range(k0, k1):
        for c in cameras:
            png = seq_dir / f"image_{c}" / f"{k:06d}.png"
            img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE) if png.exists() else None
            if img is None or img.shape != maps[c].shape[1:]:
                state = state or _worker_renderer(name, world)
                img = state["renderer"].render(state["poses"][k] @ offset[c])
                ok, buf = cv2.imencode(".png", img, PNG_PARAMS)
                write_atomic(png, buf.tobytes())
                rendered += 1
            else:
                reused += 1
            maps[c][k] = img
    for m in maps.values():
        m.flush()
    return rendered, reused


def prepare_sequence(name: str, root: Path | None = None, jobs: int = 0, progress: bool = True,
                     force: bool = False, world: int = 0) -> PrepareResult:
    """Render one embedded sequence into `root` (default: `world_root(world)`); resumes after interruption.

    `world` 0 is the benchmark's world (both gray cameras); w >= 1 renders extra training worlds along the
    same poses (camera 0 only), for `Recipe.worlds`."""

    world = check_world(world)
    root = Path(root) if root is not None else world_root(world)
    info = embedded.info(name)
    if not info.renderable:
        return PrepareResult(name, root, "skipped", message=f"sequence {name}: KITTI publishes no calibration "
                             "or IMU for it here, so it cannot be rendered (poses and times are shipped)")
    if not force and is_prepared(root, name, world):
        return PrepareResult(name, root, "already prepared", frames=info.frames)
    seq_dir = root / "sequences" / name
    seq_dir.mkdir(parents=True, exist_ok=True)
    with _exclusive(seq_dir / ".prepare.lock"):  # another process may be preparing the same sequence
        if not force and is_prepared(root, name, world):
            return PrepareResult(name, root, "already prepared", frames=info.frames)
        return _prepare_locked(name, root, info, jobs, progress, force, world)


@contextlib.contextmanager
def _exclusive(lock_path: Path):
    """An exclusive advisory lock (fcntl) held for the block; a no-op where fcntl does not exist."""
    try:
        import fcntl
    except ImportError:  # not POSIX: concurrent prepares of one sequence are the user's to avoid
        yield
        return
    with open(lock_path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _prepare_locked(name: str, root: Path, info: embedded.EmbeddedInfo, jobs: int, progress: bool,
                    force: bool, world: int = 0) -> PrepareResult:
    from tqdm import tqdm

    t0 = time.perf_counter()
    seq_dir = root / "sequences" / name
    marker = seq_dir / ".prepare.json"
    cameras = world_cameras(world)
    state = {"format": FORMAT_VERSION, "renderer": _renderer_version(), "world_seed": world_seed(name, world)}
    if force or not marker.exists() or json.loads(marker.read_text() or "{}") != state:
        for c in RENDERED_CAMERAS:  # PNGs of another renderer or world must not be reused
            for old in (seq_dir / f"image_{c}").glob("*.png"):
                old.unlink()
        manifest_path(root, name).unlink(missing_ok=True)
        write_atomic(marker, json.dumps(state).encode())
    files, imu_rel = write_layout(name, root)
    w, h = IMAGE_SIZE[name]
    n = info.frames
    for c in cameras:
        (seq_dir / f"image_{c}").mkdir(exist_ok=True)
        np.lib.format.open_memmap(seq_dir / f".image_{c}.npy.partial", mode="w+", dtype=np.uint8, shape=(n, h, w)).flush()
    chunks = [(k, min(k + CHUNK, n)) for k in range(0, n, CHUNK)]
    jobs = jobs or min(os.cpu_count() or 1, 8)
    rendered = reused = 0
    bar = tqdm(total=n, desc=f"render {name}" + (f" (world {world})" if world else ""), unit="frame",
               disable=not progress)
    if jobs == 1:
        for k0, k1 in chunks:
            r, u = _render_chunk(str(root), name, k0, k1, world)
            rendered, reused = rendered + r, reused + u
            bar.update(k1 - k0)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(_render_chunk, str(root), name, k0, k1, world): (k0, k1) for k0, k1 in chunks}
            for fut in as_completed(futures):
                r, u = fut.result()
                rendered, reused = rendered + r, reused + u
                k0, k1 = futures[fut]
                bar.update(k1 - k0)
    bar.close()
    image_sums = {}
    for c in cameras:
        part = seq_dir / f".image_{c}.npy.partial"
        image_sums[f"image_{c}"] = sha256_array(np.load(part, mmap_mode="r"))
        os.replace(part, seq_dir / f"image_{c}.npy")
    rels = list(files) + ([imu_rel] if imu_rel else []) + [f"sequences/{name}/image_{c}.npy" for c in cameras]
    sums = {rel: sha256_file(root / rel) for rel in rels if not rel.endswith(".npy")}
    checksum = hashlib.sha256(json.dumps([sums, image_sums], sort_keys=True).encode()).hexdigest()
    from viobench import __version__

    manifest = {
        "source": "embedded-rendered", "format": FORMAT_VERSION, "renderer": _renderer_version(),
        "world_seed": world_seed(name, world), "sequence": name, "frames": n,
        "image_size": [w, h], "cameras": list(cameras), "files": sums, "images": image_sums,
        "sizes": {rel: (root / rel).stat().st_size for rel in rels}, "checksum": checksum,
        **({"world": int(world)} if world else {}),
        "viobench_version": __version__, "licence": "KITTI data, CC BY-NC-SA 3.0 (see viobench/data/assets/LICENSE-DATA)",
    }
    write_atomic(manifest_path(root, name), json.dumps(manifest, indent=1, sort_keys=True).encode())
    marker.unlink(missing_ok=True)
    return PrepareResult(name, root, "prepared", frames=n, rendered=rendered, reused=reused,
                         seconds=time.perf_counter() - t0)


def verify_sequence(root: Path, name: str, progress: bool = True) -> VerifyResult:
    """Recompute an embedded sequence's checksums, check every PNG decodes to its cached frame, then load it."""
    from tqdm import tqdm

    root = Path(root)
    res = VerifyResult(name, True)
    try:
        m = read_manifest(root, name)
    except ValueError as e:
        return VerifyResult(name, False, [str(e)])
    if m is None:
        return VerifyResult(name, False, [f"{manifest_path(root, name)}: missing (not prepared, or interrupted: "
                                          f"rerun `viobench data prepare --sequences {name}`)"])
    if not isinstance(m, dict) or not isinstance(m.get("files"), dict) or not isinstance(m.get("images"), dict):
        return VerifyResult(name, False, [f"{manifest_path(root, name)}: not a viobench cache manifest "
                                          "(expected 'files' and 'images' checksum tables)"])
    for rel, want in m["files"].items():
        p = root / rel
        if not p.exists():
            res.problems.append(f"{p}: missing")
        elif sha256_file(p) != want:
            res.problems.append(f"{p}: checksum differs from the manifest")
    seq_dir = root / "sequences" / name
    for cam, want in m["images"].items():
        p = seq_dir / f"{cam}.npy"
        if not p.exists():
            res.problems.append(f"{p}: missing")
            continue
        arr = np.load(p, mmap_mode="r")
        if sha256_array(arr) != want:
            res.problems.append(f"{p}: checksum differs from the manifest")
        for k in tqdm(range(arr.shape[0]), desc=f"verify {name} {cam}", unit="frame", disable=not progress):
            png = seq_dir / cam / f"{k:06d}.png"
            img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
            if img is None:
                res.problems.append(f"{png}: missing or unreadable")
            elif img.shape != arr.shape[1:] or not np.array_equal(img, arr[k]):
                res.problems.append(f"{png}: differs from frame {k} of {p.name}")
    if not res.problems:  # the reader's own checks (image size against the calibration, ...)
        from viobench.data.odometry import load_sequence

        try:
            load_sequence(root, name)
        except ValueError as e:
            res.problems.append(str(e))
    res.ok = not res.problems
    return res
