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
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import cv2
import numpy as np

from viobench.data import raw_calib
from viobench.data.drives import raw_drive
from viobench.data.errors import DataError, Notice
from viobench.data.imu_mat import read_imu_mat
from viobench.data.oxts import load_raw_imu
from viobench.data.records import CAMERAS, Calibration, Sequence, SourceInfo
from viobench.data.text import read_key_values, read_rows
from viobench.geometry import kitti_rows_to_poses

ORTHONORMAL_TOL = 1e-4  # KITTI poses are printed with 7 significant digits (errors ~2e-7)
TR_AGREE_TOL = 1e-6
_FRAME = re.compile(r"^(\d{6})\.png$")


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
    kv = read_key_values(path)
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

    def __call__(self, k: int, camera: int) -> np.ndarray:
        if camera in self.npys:
            if camera not in self._mm:
                self._mm[camera] = _open_npy(self.npys[camera])
            return np.array(self._mm[camera][k])
        path = self.pngs[camera][k]
        img = read_png(path, camera)
        if img.shape != self.shape[camera]:
            raise DataError(path, f"image shape {img.shape} differs from the first frame's {self.shape[camera]}")
        return img


def scan_images(seq_dir: Path, count: int, notices: list[Notice]
                ) -> tuple[ImageLoader | None, tuple[int, int] | None, tuple[int, ...]]:
    """Find image_K folders / image_K.npy caches; returns the loader, (width, height) and the cameras."""
    pngs: dict[int, list[Path]] = {}
    npys: dict[int, Path] = {}
    shape: dict[int, tuple[int, ...]] = {}
    for cam in CAMERAS:
        folder, npy = seq_dir / f"image_{cam}", seq_dir / f"image_{cam}.npy"
        want_ndim = 2 if cam in (0, 1) else 3
        if folder.is_dir():
            pngs[cam] = list_frames(folder, count)
            shape[cam] = read_png(pngs[cam][0], cam).shape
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
    if not shape:
        return None, None, ()
    sizes = {cam: (s[1], s[0]) for cam, s in shape.items()}
    size = next(iter(sizes.values()))
    if any(s != size for s in sizes.values()):
        raise DataError(seq_dir, f"cameras differ in image size: {sizes}", expected="one (width, height)")
    return ImageLoader(pngs, npys, shape), size, tuple(sorted(shape))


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
    calib = read_calib(seq_dir / "calib.txt")

    poses = None
    pose_file = root / "poses" / f"{name}.txt"
    if pose_file.is_file():
        poses = read_poses(pose_file)
        if poses.shape[0] != n:
            raise DataError(pose_file, f"{poses.shape[0]} poses for {n} timestamps in {seq_dir / 'times.txt'}",
                            expected=f"{n} rows")

    loader, size, cameras = scan_images(seq_dir, n, notices)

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
