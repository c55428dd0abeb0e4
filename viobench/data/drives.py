"""Which KITTI raw drive (and which of its frames) each odometry sequence 00-10 was cut from.

Odometry frame k of a sequence is raw frame `start + k` of its drive. Raw data live under
`<raw_root>/<date>/<date>_drive_NNNN_{sync,extract}/` with the day's calibration files in `<raw_root>/<date>/`.
Sequence 03's drive (2011_09_26_drive_0067) was never published as raw data.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RawDrive:
    """A raw drive and the inclusive frame range the odometry sequence uses."""

    date: str  # e.g. "2011_09_30"
    drive: str  # e.g. "0016"
    start: int
    end: int  # inclusive

    @property
    def name(self) -> str:
        return f"{self.date}_drive_{self.drive}"

    @property
    def num_frames(self) -> int:
        return self.end - self.start + 1

    def day_dir(self, raw_root: str | Path) -> Path:
        return Path(raw_root) / self.date

    def drive_dir(self, raw_root: str | Path, variant: str) -> Path:
        """The folder of one variant, "sync" or "extract"."""
        return self.day_dir(raw_root) / f"{self.name}_{variant}"


ODOMETRY_DRIVES: dict[str, RawDrive] = {
    "00": RawDrive("2011_10_03", "0027", 0, 4540),
    "01": RawDrive("2011_10_03", "0042", 0, 1100),
    "02": RawDrive("2011_10_03", "0034", 0, 4660),
    "03": RawDrive("2011_09_26", "0067", 0, 800),
    "04": RawDrive("2011_09_30", "0016", 0, 270),
    "05": RawDrive("2011_09_30", "0018", 0, 2760),
    "06": RawDrive("2011_09_30", "0020", 0, 1100),
    "07": RawDrive("2011_09_30", "0027", 0, 1100),
    "08": RawDrive("2011_09_30", "0028", 1100, 5170),
    "09": RawDrive("2011_09_30", "0033", 0, 1590),
    "10": RawDrive("2011_09_30", "0034", 0, 1200),
}


def raw_drive(sequence: str) -> RawDrive | None:
    """The raw drive behind an odometry sequence, or None (sequences 11-21, unknown names)."""
    return ODOMETRY_DRIVES.get(sequence)
