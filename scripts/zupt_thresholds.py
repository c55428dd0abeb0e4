"""How well the zero-motion update's stillness rule finds stops: the figures behind `Stationarity`'s thresholds.

    python scripts/zupt_thresholds.py [--sequences 00,01,02,05,06,08,09] [--acc-std 0.03] [--gyro-max 0.005]
                                      [--min-samples 5] [--standing 0.03]

Each sequence is replayed clean through `viobench/KITTI-v0`, and every frame's IMU window (the samples the
model gets, as `baselines.inertial.window_samples` reads them) is tested with `baselines.imu_state.stationary`.
Ground truth is read only here, to score the rule: an interval counts as standing when the true camera moved
less than `--standing` metres over it. Printed per sequence: intervals, standing ones, standing ones found,
moving ones taken as still, and the largest true motion among the intervals taken as still. The defaults
are the training split; the test split (04, 07, 10) was not used to choose the thresholds.
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

from viobench.baselines.imu_state import Stationarity, stationary
from viobench.baselines.inertial import window_samples
from viobench.env import make_kitti_env


def score(name: str, rule: Stationarity, standing_m: float) -> tuple[int, int, int, int, float]:
    """(intervals, standing, standing found, moving taken as still, largest motion taken as still) of one sequence."""
    env = make_kitti_env(name)
    seq = env.unwrapped.sequence
    if seq.imu is None or seq.poses is None:
        raise SystemExit(f"sequence {name} has no IMU or no ground truth")
    moved = np.linalg.norm(np.diff(np.asarray(seq.poses)[:, :3, 3], axis=0), axis=1)
    still = np.zeros(len(moved), dtype=bool)
    action = {"pose": np.zeros(6), "covariance": np.eye(6)}
    obs, _ = env.reset()
    for k in tqdm(range(1, len(seq)), desc=name, leave=False, unit="frame"):
        obs, _, terminated, truncated, _ = env.step(action)
        _, acc, gyro = window_samples(obs)
        still[k - 1] = stationary(acc, gyro, rule)
        if terminated or truncated:
            break
    env.close()
    standing = moved < standing_m
    wrong = still & ~standing
    return (len(moved), int(standing.sum()), int((still & standing).sum()), int(wrong.sum()),
            float(moved[still].max()) if still.any() else 0.0)


def main() -> None:
    d = Stationarity()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequences", default="00,01,02,05,06,08,09")
    ap.add_argument("--acc-std", type=float, default=d.acc_std, help="m/s^2, summed per-axis std (default %(default)s)")
    ap.add_argument("--gyro-max", type=float, default=d.gyro_max, help="rad/s (default %(default)s)")
    ap.add_argument("--min-samples", type=int, default=d.min_samples, help="(default %(default)s)")
    ap.add_argument("--standing", type=float, default=0.03, help="m of true motion below which an interval stands")
    a = ap.parse_args()
    if a.acc_std <= 0 or a.gyro_max <= 0 or a.min_samples < 1 or a.standing <= 0:
        ap.error("thresholds must be positive (and --min-samples >= 1)")
    rule = Stationarity(acc_std=a.acc_std, gyro_max=a.gyro_max, min_samples=a.min_samples)
    print(f"rule: acc std sum < {a.acc_std} m/s^2, |gyro| < {a.gyro_max} rad/s, >= {a.min_samples} samples; "
          f"standing: < {a.standing} m")
    print("seq  intervals  standing  found  moving-as-still  max motion as still (m)")
    tot = np.zeros(4, dtype=int)
    worst = 0.0
    for name in [s.strip() for s in a.sequences.split(",") if s.strip()]:
        n, st, hit, wrong, mx = score(name, rule, a.standing)
        tot += (n, st, hit, wrong)
        worst = max(worst, mx)
        print(f"{name}   {n:9d}  {st:8d}  {hit:5d}  {wrong:15d}  {mx:23.3f}")
    print(f"all  {tot[0]:9d}  {tot[1]:8d}  {tot[2]:5d}  {tot[3]:15d}  {worst:23.3f}")


if __name__ == "__main__":
    main()
