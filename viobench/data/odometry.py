"""Readers for the KITTI odometry layout, and `load_sequence` which assembles a Sequence.

Layout of a root:

    <root>/sequences/XX/times.txt          one timestamp [s] a line, strictly increasing
    <root>/sequences/XX/calib.txt          P0..P3 (12 floats each), optional Tr (12 floats)
    <root>/sequences/XX/image_K/NNNNNN.png K = 0, 1 (gray), 2, 3 (colour); optional
    <root>/poses/XX.txt                    ground truth, 12 floats a row; optional (none for 11-21)
    <root>/imus/XX.mat                     100 Hz IMU (see imu_mat); optional

viobench extensions (written by its cache / embedded dataset, all optional):

    <root>/sequences/XX/image_K.npy        decoded frames, uint8 (N, H, W) or (N, H, W, 3); used
                                           memory-mapped instead of the PNGs when its shape matches
    <root>/sequences/XX/calib_imu.txt      a line `T_cam0_imu: 12 floats` (row-major 3x4, IMU -> camera 0)
    <root>/sequences/XX/manifest.json      {"source": "kitti" | "embedded-rendered", "checksum": "..."}

IMU comes from imus/XX.mat, else from KITTI raw OXTS under `raw_root` (see oxts), else there is none.
T_cam0_imu comes from the raw calibration `<raw_root>/<date>/calib_*.txt`, else calib_imu.txt, else None.

Image size against the calibration: every camera's images must have one size (W, H), the same for all
cameras, with the principal point (cx, cy) of its P_k near the centre: |2 cx - W| <= CENTRE_TOL * W and
|2 cy - H| <= CENTRE_TOL * H (docs/DATA.md gives the real KITTI figures). Frame 0's size is read from its
PNG header at load time; every other frame's decoded size is checked when it is read.
"""

from __future__ import annotations

import dataclasses
import json
import re
import struct
from pathlib import Path

import cv2
import numpy as np

from viobench.data import raw_calib
from viobench.data.drives import raw_drive
from viobench.data.errors import DataError, Notice
from viobench.data.imu_mat import read_imu_mat
from viobench.data.oxts import load_raw_imu
from viobench.data.records import CAMERAS, Calibration, Sequence, SourceInfo
from viobench.data.text import KeyValues, read_key_values, read_rows
from viobench.geometry import kitti_rows_to_poses

ORTHONORMAL_TOL = 1e-4  # KITTI poses are printed with 7 significant digits (errors ~2e-7)
TR_AGREE_TOL = 1e-6
CENTRE_TOL = 0.25  # largest |2 cx - W| / W and |2 cy - H| / H accepted; real KITTI reaches 0.078 (03, cy)
_FRAME = re.compile(r"^(\d{6})\.png$")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def read_times(path: str | Path) -> np.ndarray:
    """Frame timestamps (N,) in seconds; strictly increasing, else DataError naming the line."""
    t, lines = read_rows(path, 1, what="number (a timestamp)")
    t = t[:, 0]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise DataError(path, f"timestamp {float(t[i])!r} is not after the previous one {float(t[i - 1])!r}",
                        line=int(lines[i]), expected="strictly increasing timestamps")
    return t


def _as_4x4(m34: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :] = m34
    return T


def read_calib(path: str | Path) -> Calibration:
    """P0..P3 (3x4) and the optional Tr (velodyne -> camera 0, as 4x4) from an odometry calib.txt."""
    return _calibration(read_key_values(path))


def _calibration(kv: KeyValues) -> Calibration:
    P = tuple(kv.matrix(f"P{i}", (3, 4)) for i in range(4))
    Tr = _as_4x4(kv.matrix("Tr", (3, 4))) if "Tr" in kv else None
    return Calibration(P=P, Tr=Tr)  # type: ignore[arg-type]


def read_calib_imu(path: str | Path) -> np.ndarray:
    """T_cam0_imu (4x4) from a viobench `calib_imu.txt` (`T_cam0_imu: 12 floats`)."""
    kv = read_key_values(path)
    T = _as_4x4(kv.matrix("T_cam0_imu", (3, 4)))
    _check_rotations(T[None], path, np.asarray([kv.entries["T_cam0_imu"][1]]))
    return T


def _check_rotations(T: np.ndarray, path: str | Path, lines: np.ndarray) -> None:
    R = T[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((err > ORTHONORMAL_TOL) | (det < 0))
    if bad.size:
        i = int(bad[0])
        raise DataError(path, f"rotation is not orthonormal (|R R^T - I| = {err[i]:.2e}, det = {det[i]:.6f})",
                        line=int(lines[i]), expected=f"a rotation within {ORTHONORMAL_TOL:g}")


def read_poses(path: str | Path) -> np.ndarray:
    """Ground-truth poses (N, 4, 4) from a KITTI pose file; non-orthonormal rotations raise DataError with line."""
    rows, lines = read_rows(path, 12, what="numbers (a 3x4 pose)")
    T = kitti_rows_to_poses(rows)
    _check_rotations(T, path, lines)
    return T


def list_frames(folder: str | Path, count: int) -> list[Path]:
    """The PNGs 000000.png .. of an image folder; DataError naming the folder and a missing or extra frame."""
    d = Path(folder)
    found: dict[int, Path] = {}
    for f in d.iterdir():
        m = _FRAME.match(f.name)
        if m:
            found[int(m.group(1))] = f
        elif f.suffix.lower() == ".png":
            raise DataError(d, f"unexpected image name {f.name!r}", expected="NNNNNN.png")
    missing = [k for k in range(count) if k not in found]
    extra = sorted(k for k in found if k >= count)
    if missing or extra:
        parts = [f"{len(found)} frames for {count} timestamps"]
        if missing:
            parts.append(f"frame {missing[0]:06d}.png is missing" + (f" (and {len(missing) - 1} more)"
                                                                     if len(missing) > 1 else ""))
        if extra:
            more = f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""
            parts.append(f"extra frame {extra[0]:06d}.png{more}")
        raise DataError(d, "; ".join(parts), expected=f"000000.png..{count - 1:06d}.png")
    return [found[k] for k in range(count)]


def read_png(path: Path, camera: int) -> np.ndarray:
    """One frame: gray (H, W) for cameras 0/1, BGR (H, W, 3) for 2/3; DataError if unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if camera in (0, 1) else cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(path, "cannot read or decode image", expected="a PNG")
    return img


def png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR header, without decoding; None when the file is not a PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise DataError(path, f"cannot read image ({e.strerror})", expected="a PNG") from None
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)


def image_shape(path: Path, camera: int) -> tuple[int, ...]:
    """The array shape `read_png` will give, from the PNG header (a full decode if it is not a PNG)."""
    size = png_size(path)
    if size is None:
        return read_png(path, camera).shape
    w, h = size
    return (h, w) if camera in (0, 1) else (h, w, 3)


def check_image_size(calib: Calibration, camera: int, size: tuple[int, int], image: Path, kv: KeyValues) -> None:
    """DataError naming `image` when its (width, height) puts P<camera>'s principal point off-centre (CENTRE_TOL)."""
    w, h = size
    cx, cy = calib.principal_point(camera)
    if abs(2 * cx - w) <= CENTRE_TOL * w and abs(2 * cy - h) <= CENTRE_TOL * h:
        return
    lo, hi = 2 / (1 + CENTRE_TOL), 2 / (1 - CENTRE_TOL)
    key = f"P{camera}"
    raise DataError(image, f"image is {w}x{h}, which contradicts {key} of {kv.path} (line {kv.entries[key][1]}): "
                    f"its principal point ({cx:.1f}, {cy:.1f}) is not near the image centre",
                    expected=f"an image of about {2 * cx:.0f}x{2 * cy:.0f}: width {np.ceil(lo * cx):.0f}.."
                    f"{np.floor(hi * cx):.0f}, height {np.ceil(lo * cy):.0f}..{np.floor(hi * cy):.0f}, so that "
                    f"|2 cx - W| <= {CENTRE_TOL:g} W and |2 cy - H| <= {CENTRE_TOL:g} H")


def _open_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DataError(path, f"cannot read decoded image cache ({e})", expected="a uint8 .npy array") from None


class ImageLoader:
    """Lazy frame access for the cameras of one sequence, from PNGs or a decoded .npy cache (picklable)."""

    def __init__(self, pngs: dict[int, list[Path]], npys: dict[int, Path], shape: dict[int, tuple[int, ...]]):
        self.pngs, self.npys, self.shape = pngs, npys, shape
        self._mm: dict[int, np.ndarray] = {}

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_mm": {}}

    def first_file(self, camera: int) -> Path:
        """The file a camera's size was read from: its frame-0 PNG, else its .npy cache."""
        return self.pngs[camera][0] if camera in self.pngs else self.npys[camera]

    @property
    def cameras(self) -> tuple[int, ...]:
        return tuple(sorted(self.shape))

    def __call__(self, k: int, camera: int) -> np.ndarray:
        if camera in self.npys:
            if camera not in self._mm:
                self._mm[camera] = _open_npy(self.npys[camera])
            return np.array(self._mm[camera][k])
        path = self.pngs[camera][k]
        img = read_png(path, camera)
        if img.shape != self.shape[camera]:
            h, w = self.shape[camera][:2]
            raise DataError(path, f"image is {img.shape[1]}x{img.shape[0]}, unlike {self.pngs[camera][0].name}",
                            expected=f"{w}x{h}, one size for every image of the sequence")
        return img


def check_image_sizes(loader: ImageLoader, calib: Calibration, kv: KeyValues) -> tuple[int, int]:
    """Check each camera's size against its P_k and against the other cameras; the common (width, height)."""
    sizes = {cam: (shape[1], shape[0]) for cam, shape in loader.shape.items()}
    for cam in loader.cameras:
        check_image_size(calib, cam, sizes[cam], loader.first_file(cam), kv)
    c0, (w0, h0) = loader.cameras[0], sizes[loader.cameras[0]]
    for cam in loader.cameras[1:]:
        if sizes[cam] != (w0, h0):
            w, h = sizes[cam]
            raise DataError(loader.first_file(cam), f"image_{cam} is {w}x{h} but image_{c0} is {w0}x{h0} "
                            f"({loader.first_file(c0)})", expected=f"{w0}x{h0}, one size for every camera")
    return w0, h0


def scan_images(seq_dir: Path, count: int, notices: list[Notice]) -> ImageLoader | None:
    """Find image_K folders / image_K.npy caches; the loader, or None when the sequence has no images."""
    pngs: dict[int, list[Path]] = {}
    npys: dict[int, Path] = {}
    shape: dict[int, tuple[int, ...]] = {}
    for cam in CAMERAS:
        folder, npy = seq_dir / f"image_{cam}", seq_dir / f"image_{cam}.npy"
        want_ndim = 2 if cam in (0, 1) else 3
        if folder.is_dir():
            pngs[cam] = list_frames(folder, count)
            shape[cam] = image_shape(pngs[cam][0], cam)
            if npy.is_file():
                arr = _open_npy(npy)
                if arr.shape == (count, *shape[cam]) and arr.dtype == np.uint8:
                    npys[cam] = npy
                else:
                    notices.append(Notice(str(npy), f"ignored: shape {arr.shape} {arr.dtype} does not match the "
                                          f"PNGs ({count}, {', '.join(map(str, shape[cam]))}) uint8"))
        elif npy.is_file():
            arr = _open_npy(npy)
            ok_shape = arr.ndim == want_ndim + 1 and (want_ndim == 2 or arr.shape[-1] == 3)
            if arr.dtype != np.uint8 or not ok_shape:
                raise DataError(npy, f"decoded image cache has shape {arr.shape} {arr.dtype}",
                                expected="uint8 (N, H, W)" + ("" if want_ndim == 2 else " x 3"))
            if arr.shape[0] != count:
                raise DataError(npy, f"decoded image cache has {arr.shape[0]} frames for {count} timestamps",
                                expected=f"{count} frames")
            npys[cam] = npy
            shape[cam] = tuple(arr.shape[1:])
    return ImageLoader(pngs, npys, shape) if shape else None


def read_manifest(path: Path) -> tuple[str, str]:
    """(`source`, `checksum`) from a manifest.json; ("kitti", "") when the file is absent."""
    if not path.is_file():
        return "kitti", ""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise DataError(path, f"malformed JSON ({e.msg})", line=e.lineno) from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read manifest ({e})") from None
    if not isinstance(doc, dict):
        raise DataError(path, f"top level is a {type(doc).__name__}", expected="a JSON object")
    source = doc.get("source", "kitti")
    if source not in ("kitti", "embedded-rendered"):
        raise DataError(path, f"unknown source {source!r}", expected="'kitti' or 'embedded-rendered'")
    checksum = doc.get("checksum", "")
    if not isinstance(checksum, str):
        raise DataError(path, f"checksum is a {type(checksum).__name__}", expected="a string")
    return source, checksum


def list_sequences(root: str | Path) -> list[str]:
    """Sorted names of the sequences (folders with a times.txt) under `<root>/sequences/`."""
    d = Path(root) / "sequences"
    if not d.is_dir():
        raise DataError(d, "folder not found", expected="a KITTI odometry root with a sequences/ folder")
    return sorted(p.name for p in d.iterdir() if (p / "times.txt").is_file())


def resolve_sequences(root: str | Path, sequences: str | None = None) -> list[str]:
    """The root's sequences named in '11,12' (all of them when None); '4' also finds '04'.

    A name the root does not have raises DataError listing the names it has.
    """
    have = list_sequences(root)
    if sequences is None:
        return have
    names = []
    for tok in filter(None, (t.strip() for t in sequences.split(","))):
        if tok not in have and tok.isdigit() and f"{int(tok):02d}" in have:
            tok = f"{int(tok):02d}"
        if tok not in have:
            raise DataError(Path(root) / "sequences", f"no sequence {tok!r}",
                            expected=f"one of {', '.join(have)}" if have else "a folder with a times.txt")
        names.append(tok)
    return names


def _imu_extrinsics(seq_dir: Path, name: str, raw_root: Path | None, calib: Calibration,
                    notices: list[Notice]) -> np.ndarray | None:
    drive = raw_drive(name)
    if raw_root is not None and drive is not None and raw_calib.has_raw_calibration(drive.day_dir(raw_root)):
        rc = raw_calib.read_raw_calibration(drive.day_dir(raw_root))
        if calib.Tr is not None and np.abs(rc.Tr - calib.Tr).max() > TR_AGREE_TOL:
            notices.append(Notice(str(drive.day_dir(raw_root)), f"Tr from the raw calibration differs from "
                                  f"calib.txt by {np.abs(rc.Tr - calib.Tr).max():.2e}"))
        return rc.T_cam0_imu
    if (seq_dir / "calib_imu.txt").is_file():
        return read_calib_imu(seq_dir / "calib_imu.txt")
    return None


def load_sequence(root: str | Path, name: str, raw_root: str | Path | None = None) -> Sequence:
    """Load one odometry sequence: times, calibration, optional poses, images and IMU (see module doc)."""
    root = Path(root).expanduser()
    raw = Path(raw_root).expanduser() if raw_root is not None else None
    seq_dir = root / "sequences" / name
    if not seq_dir.is_dir():
        have = list_sequences(root) if (root / "sequences").is_dir() else []
        raise DataError(seq_dir, "sequence folder not found", expected=f"one of {have}" if have else None)
    notices: list[Notice] = []
    times = read_times(seq_dir / "times.txt")
    n = int(times.shape[0])
    calib_kv = read_key_values(seq_dir / "calib.txt")
    calib = _calibration(calib_kv)

    poses = None
    pose_file = root / "poses" / f"{name}.txt"
    if pose_file.is_file():
        poses = read_poses(pose_file)
        if poses.shape[0] != n:
            raise DataError(pose_file, f"{poses.shape[0]} poses for {n} timestamps in {seq_dir / 'times.txt'}",
                            expected=f"{n} rows")

    loader = scan_images(seq_dir, n, notices)
    size = check_image_sizes(loader, calib, calib_kv) if loader is not None else None
    cameras = loader.cameras if loader is not None else ()

    imu = None
    mat = root / "imus" / f"{name}.mat"
    if mat.is_file():
        imu = read_imu_mat(mat, times)
    elif raw is not None:
        imu, more = load_raw_imu(raw, name, times)
        notices.extend(more)
    if imu is None:
        notices.append(Notice(str(seq_dir), f"no IMU for sequence {name}: vision-only models still run; "
                              "IMU models will refuse"))

    calib = dataclasses.replace(calib, T_cam0_imu=_imu_extrinsics(seq_dir, name, raw, calib, notices))
    source, checksum = read_manifest(seq_dir / "manifest.json")
    info = SourceInfo(kind=source, root=str(root), checksum=checksum,  # type: ignore[arg-type]
                      imu_source=imu.source if imu is not None else "")
    return Sequence(name=name, timestamps=times, calib=calib, image_size=size, cameras=cameras, poses=poses,
                    imu=imu, source=info, notices=notices, _load_image=loader)
