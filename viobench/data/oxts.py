"""Reader for KITTI raw OXTS IMU data, in its 10 Hz synced and ~100 Hz extract variants.

Layout: `<drive>_{sync,extract}/oxts/timestamps.txt` (one `YYYY-MM-DD HH:MM:SS.fffffffff` a line) and
`oxts/data/NNNNNNNNNN.txt` (one row of 30 fields; ax ay az are fields 11-13, wx wy wz fields 17-19, 0-based).
Timestamps are parsed to integer nanoseconds, so no precision is lost before the clock shift.

Clock: raw time is mapped to the odometry sequence clock by subtracting the raw camera-0 timestamp of
raw frame `start` (the sequence's first frame) and adding times[0]. That camera timestamp comes from
`image_00/timestamps.txt` of the sync folder (whose frame numbering the odometry sequences use), else
of the extract folder; for the synced variant without either, from its own OXTS row `start`.
Samples keep their own rate and timestamps (no resampling); those within
[times[0] - 0.1 s, times[-1] + 0.1 s] are kept.
"""

from __future__ import annotations

import datetime as _dt
import re
from pathlib import Path

import numpy as np

from viobench.data.drives import RawDrive, raw_drive
from viobench.data.errors import DataError, Notice
from viobench.data.records import ImuStream
from viobench.data.text import read_table, read_text

NUM_FIELDS = 30
ACC_FIELDS = slice(11, 14)  # ax ay az
GYRO_FIELDS = slice(17, 20)  # wx wy wz
MARGIN_S = 0.1
_STAMP = re.compile(r"^(\d{4})-(\d{2})-(\d{2}) (\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?$")
_EPOCH = _dt.date(1970, 1, 1).toordinal()


def parse_stamp(text: str) -> int:
    """`2011-09-30 12:55:28.541478204` as integer nanoseconds since 1970-01-01 (ValueError if malformed)."""
    m = _STAMP.match(text.strip())
    if not m:
        raise ValueError(text)
    y, mo, d, h, mi, s = (int(g) for g in m.groups()[:6])
    frac = (m.group(7) or "").ljust(9, "0")
    days = _dt.date(y, mo, d).toordinal() - _EPOCH
    if h > 23 or mi > 59 or s > 60:
        raise ValueError(text)
    return ((days * 86400 + h * 3600 + mi * 60 + s) * 1_000_000_000) + int(frac)


def read_stamps(path: str | Path) -> np.ndarray:
    """Timestamps of a raw `timestamps.txt` as int64 nanoseconds; strictly increasing, else DataError with line."""
    p = Path(path)
    out: list[int] = []
    for i, line in enumerate(read_text(p).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            ns = parse_stamp(line)
        except ValueError:
            raise DataError(p, f"cannot parse timestamp {line.strip()[:40]!r}", line=i,
                            expected="'YYYY-MM-DD HH:MM:SS.fffffffff'") from None
        if out and ns <= out[-1]:
            raise DataError(p, f"timestamp {line.strip()} is not after the previous one "
                            f"({(ns - out[-1]) / 1e9:+.9f} s)", line=i, expected="strictly increasing timestamps")
        out.append(ns)
    if not out:
        raise DataError(p, "file is empty", expected="one timestamp a line")
    return np.asarray(out, dtype=np.int64)


def oxts_files(oxts_dir: Path, count: int) -> list[Path]:
    """`data/0000000000.txt ...` for `count` rows; missing or extra files raise DataError naming them."""
    data = oxts_dir / "data"
    if not data.is_dir():
        raise DataError(data, "folder not found", expected=f"{count} OXTS files matching timestamps.txt")
    present = {f.name for f in data.iterdir() if f.suffix == ".txt"}
    want = [f"{i:010d}.txt" for i in range(count)]
    missing = [n for n in want if n not in present]
    extra = sorted(present.difference(want))
    if missing or extra:
        raise DataError(data, f"{len(present)} OXTS files for {count} timestamps in {oxts_dir / 'timestamps.txt'}"
                        + (f"; missing {', '.join(missing[:3])}" if missing else "")
                        + (f"; extra {', '.join(extra[:3])}" if extra else ""),
                        expected=f"files 0000000000.txt..{count - 1:010d}.txt")
    return [data / n for n in want]


def read_oxts_row(path: Path) -> np.ndarray:
    """The 30 fields of one OXTS file (exactly one row)."""
    rows = read_table(path, NUM_FIELDS, what="OXTS fields")
    if rows.shape[0] != 1:
        raise DataError(path, f"{rows.shape[0]} rows", line=2, expected="exactly one row of 30 fields")
    return rows[0]


def _camera_stamp(files: list[Path], frame: int, times: np.ndarray, notices: list[Notice]) -> int | None:
    """Camera-0 timestamp of a raw frame from the first existing `image_00/timestamps.txt`.

    Adds a Notice when the camera timestamps of the sequence's frames disagree with times.txt by > 1 ms.
    """
    for f in files:
        if f.is_file():
            stamps = read_stamps(f)
            if frame >= stamps.shape[0]:
                raise DataError(f, f"has {stamps.shape[0]} timestamps, no raw frame {frame}",
                                expected=f"at least {frame + 1} lines")
            cam = (stamps[frame:frame + times.shape[0]] - stamps[frame]) / 1e9
            gap = float(np.abs(cam - (times[:cam.shape[0]] - times[0])).max())
            if gap > 1e-3:
                notices.append(Notice(str(f), f"camera timestamps differ from times.txt by up to {gap:.4f} s"))
            return int(stamps[frame])
    return None


def read_oxts_imu(oxts_dir: str | Path, times: np.ndarray, ref_ns: int, variant: str) -> ImuStream:
    """IMU samples of one OXTS folder on the sequence clock: t = (stamp - ref_ns) / 1e9 + times[0]."""
    d = Path(oxts_dir)
    times = np.asarray(times, dtype=np.float64)
    stamps = read_stamps(d / "timestamps.txt")
    files = oxts_files(d, stamps.shape[0])
    t_all = (stamps - np.int64(ref_ns)).astype(np.float64) / 1e9 + times[0]
    keep = np.flatnonzero((t_all >= times[0] - MARGIN_S) & (t_all <= times[-1] + MARGIN_S))
    if keep.size == 0:
        raise DataError(d / "timestamps.txt", f"no OXTS sample within {times[0] - MARGIN_S:.3f}.."
                        f"{times[-1] + MARGIN_S:.3f} s of the sequence clock (samples span "
                        f"{t_all[0]:.3f}..{t_all[-1]:.3f} s)")
    rows = np.stack([read_oxts_row(files[i]) for i in keep])
    return ImuStream(t=t_all[keep], acc=rows[:, ACC_FIELDS].copy(), gyro=rows[:, GYRO_FIELDS].copy(),
                     source=f"kitti-raw-oxts-{variant}:{d}",
                     nominal_rate_hz=100.0 if variant == "extract" else 10.0)


def load_raw_imu(raw_root: str | Path, sequence: str, times: np.ndarray,
                 drive: RawDrive | None = None) -> tuple[ImuStream | None, list[Notice]]:
    """The raw OXTS IMU of an odometry sequence (extract preferred over sync), or None if neither exists."""
    drive = drive or raw_drive(sequence)
    if drive is None:
        return None, []
    sync, ext = drive.drive_dir(raw_root, "sync"), drive.drive_dir(raw_root, "extract")
    cams = [sync / "image_00" / "timestamps.txt", ext / "image_00" / "timestamps.txt"]
    notices: list[Notice] = []
    t = np.asarray(times, dtype=np.float64)
    if (ext / "oxts").is_dir():
        variant, oxts = "extract", ext / "oxts"
        ref = _camera_stamp(cams, drive.start, t, notices)
        if ref is None:
            raise DataError(oxts, "the extract OXTS needs the raw camera timestamps to align clocks",
                            expected=f"{cams[0]} or {cams[1]}")
    elif (sync / "oxts").is_dir():
        variant, oxts = "sync", sync / "oxts"
        ref = _camera_stamp(cams, drive.start, t, notices)
        if ref is None:
            stamps = read_stamps(oxts / "timestamps.txt")
            if drive.start >= stamps.shape[0]:
                raise DataError(oxts / "timestamps.txt",
                                f"has {stamps.shape[0]} timestamps, no raw frame {drive.start}")
            ref = int(stamps[drive.start])
            notices.append(Notice(str(oxts), "no image_00/timestamps.txt: clock aligned on the OXTS timestamp "
                                  f"of raw frame {drive.start}"))
    else:
        return None, []
    imu = read_oxts_imu(oxts, t, ref, variant)
    if imu.t[0] > t[0] + MARGIN_S or imu.t[-1] < t[-1] - MARGIN_S:
        notices.append(Notice(str(oxts), f"IMU covers {imu.t[0]:.3f}..{imu.t[-1]:.3f} s only, "
                              f"the sequence {t[0]:.3f}..{t[-1]:.3f} s"))
    return imu, notices
