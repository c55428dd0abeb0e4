"""The embedded IMU's lag behind the frames: per sequence, the shift of the gyro that best matches the
ground-truth rotation between frames (the figure behind `proposed`'s `imu_time_offset`).

    python scripts/imu_time_offset.py [--sequences 00,01,02,05,06,08,09] [--max-shift 0.1] [--step 0.005]

For each shift d the gyro (IMU frame, rotated into camera 0 with T_cam0_imu) is integrated over
[t_k + d, t_k+1 + d] (the trapezoid rule on the 100 Hz samples, linear interpolation between them) and
compared with the ground-truth relative rotation vector of frames k -> k+1 (small-angle: rotation vector
~ integrated rate); the script prints the RMS residual at d = 0 and the d that minimises it. A positive d
means that a sample stamped t was measured at t - d. The training sequences' median is the value shipped.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial.transform import Rotation

from viobench.data import embedded
from viobench.data.cache import T_cam0_imu, _pose_and_calib


def residual(name: str, shifts: np.ndarray) -> np.ndarray:
    """RMS (rad) of integrated gyro minus ground-truth inter-frame rotation, for each shift."""
    rows = embedded.imu_rows(name)
    if rows is None:
        raise SystemExit(f"sequence {name} has no embedded IMU")
    poses = _pose_and_calib(name)[0]
    n = len(poses) - 1
    R_ci = T_cam0_imu(name)[:3, :3]
    rot = Rotation.from_matrix(poses[:, :3, :3])
    gt = (rot[:-1].inv() * rot[1:]).as_rotvec()  # camera-0 frame of frame k
    w = rows[:, 3:6] @ R_ci.T  # gyro in camera-0 axes
    t = np.arange(len(w)) * 0.01
    cum = np.vstack([np.zeros(3), np.cumsum(0.5 * (w[1:] + w[:-1]) * 0.01, axis=0)])
    inner = slice(2, n - 2)  # frames whose shifted window stays inside the stream
    out = []
    for d in shifts:
        a = np.stack([np.interp(np.arange(n) * 0.1 + d, t, cum[:, i]) for i in range(3)], axis=1)
        b = np.stack([np.interp(np.arange(1, n + 1) * 0.1 + d, t, cum[:, i]) for i in range(3)], axis=1)
        e = (b - a - gt)[inner]
        out.append(float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))))
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequences", default="00,01,02,05,06,08,09")
    ap.add_argument("--max-shift", type=float, default=0.1)
    ap.add_argument("--step", type=float, default=0.005)
    a = ap.parse_args()
    shifts = np.round(np.arange(-a.max_shift, a.max_shift + a.step / 2, a.step), 6)
    best = []
    print("seq  rms(d=0) mrad  best d (s)  rms(best) mrad")
    for name in [s.strip() for s in a.sequences.split(",") if s.strip()]:
        r = residual(name, shifts)
        i0, ib = int(np.argmin(np.abs(shifts))), int(np.argmin(r))
        best.append(shifts[ib])
        print(f"{name}   {1e3 * r[i0]:12.3f}  {shifts[ib]:+10.3f}  {1e3 * r[ib]:14.3f}")
    print(f"median best shift: {np.median(best):+.3f} s")


if __name__ == "__main__":
    main()
