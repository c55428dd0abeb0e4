"""Build viobench/data/assets/kitti_odometry.tar.xz from the real KITTI pieces in ../shared/data/kitti.

Run from the repository root: `python scripts/build_embedded_assets.py [--src ../shared/data/kitti]`.
Text files (poses, times, calibration) go in byte for byte. The 100 Hz IMU goes in as float32
(`imu/XX.npy`): its rounding error (<= 5e-7 m/s^2, <= 3e-8 rad/s) is four orders of magnitude below the
sensor's noise (accel 0.01 m/s^2, gyro 1.75e-4 rad/s), and it halves the package.
"""

from __future__ import annotations

import argparse
import io
import json
import tarfile
from pathlib import Path

import numpy as np
import scipy.io

SEQUENCES = [f"{i:02d}" for i in range(11)]
OUT = Path("viobench/data/assets/kitti_odometry.tar.xz")


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mtime = 0  # reproducible archive
    info.mode = 0o644
    tar.addfile(info, io.BytesIO(data))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", default="../shared/data/kitti")
    args = ap.parse_args()
    src = Path(args.src)
    report: dict[str, dict] = {}
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:xz", preset=9) as tar:
        for s in SEQUENCES:
            entry: dict = {}
            for rel in (f"poses/{s}.txt", f"sequences/{s}/times.txt", f"sequences/{s}/calib.txt"):
                p = src / "odometry" / rel
                if p.exists():
                    _add_bytes(tar, rel, p.read_bytes())
                    entry[rel] = "copied"
            mat = src / "imu_100hz" / f"{s}.mat"
            if mat.exists():
                a = scipy.io.loadmat(mat)["imu_data_interp"]
                a32 = a.astype(np.float32)
                err = np.abs(a32.astype(np.float64) - a).max(axis=0)
                npy = io.BytesIO()
                np.save(npy, a32)
                _add_bytes(tar, f"imu/{s}.npy", npy.getvalue())
                entry["imu_max_abs_rounding"] = {"acc": float(err[:3].max()), "gyro": float(err[3:].max())}
            report[s] = entry
        raw = src / "raw" / "2011_09_30" / "calib_imu_to_velo.txt"
        _add_bytes(tar, "raw/2011_09_30/calib_imu_to_velo.txt", raw.read_bytes())
        _add_bytes(tar, "BUILD.json", json.dumps(report, indent=1, sort_keys=True).encode())
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_bytes(buf.getvalue())
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e6:.2f} MB)")
    print(json.dumps({s: e.get("imu_max_abs_rounding") for s, e in report.items()}, indent=1))


if __name__ == "__main__":
    main()
