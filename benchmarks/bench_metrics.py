"""Metric-suite speed: viobench.metrics vs evo for the same ATE/RPE numbers, on sequence 00 (4541 poses), one core.

Usage: python benchmarks/bench_metrics.py [--poses PATH] [--repeats 5] [--seed 0]

The ground truth is KITTI sequence 00 from the embedded dataset (or a KITTI pose file given by --poses); the
estimate is a perturbed copy (random-walk drift, noise, 3 % scale error, rigid offset). Timed, best of
--repeats:

- viobench: SE(3) Umeyama alignment, ATE translation/rotation RMSE, RPE translation/rotation RMSE
  (``evaluate_trajectory`` without the KITTI part), from (N, 4, 4) arrays;
- evo, for the same four numbers by its cheapest route: build the two ``PosePath3D`` from pose lists, align
  once (``align``), then ``APE``/``RPE`` (delta 1 frame, pairs from the reference) with ``translation_part``
  and ``rotation_angle_deg``;
- viobench's KITTI t_rel/r_rel and the full ``evaluate_trajectory`` (evo has no t_rel), reported alone.

Exits non-zero if any of the four numbers differs from evo's by more than 1e-6 relative.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine, one_core  # noqa: E402

one_core()

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from viobench import metrics as vm  # noqa: E402
from viobench.alignment import align  # noqa: E402
from viobench.geometry import kitti_rows_to_poses, make_pose, rotation_angle  # noqa: E402
from viobench.kitti_metrics import kitti_odometry  # noqa: E402


def perturb(gt: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = len(gt)
    est = gt.copy()
    rot = np.cumsum(rng.normal(0, 0.002, (n, 3)), axis=0) + rng.normal(0, 0.001, (n, 3))
    est[:, :3, :3] = gt[:, :3, :3] @ Rotation.from_rotvec(rot).as_matrix()
    est[:, :3, 3] = 1.03 * gt[:, :3, 3] + np.cumsum(rng.normal(0, 0.02, (n, 3)), axis=0)
    return make_pose(Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), [5.0, -3.0, 2.0]) @ est


def ours(gt: np.ndarray, est: np.ndarray) -> list[float]:
    aligned, _ = align(gt, est, "se3")
    E = vm.rpe_error_poses(gt, aligned)

    def rmse(e):
        return float(np.sqrt(np.mean(e ** 2)))
    return [rmse(vm.ate_errors(gt, aligned, "translation")), rmse(vm.ate_errors(gt, aligned, "rotation")),
            rmse(np.linalg.norm(E[:, :3, 3], axis=1)), rmse(np.rad2deg(rotation_angle(E)))]


def evo_numbers(gt: np.ndarray, est: np.ndarray) -> list[float]:
    from evo.core import metrics as em
    from evo.core.trajectory import PosePath3D

    ref = PosePath3D(poses_se3=list(gt))
    traj = PosePath3D(poses_se3=list(est))
    traj.align(ref, correct_scale=False)
    out = []
    for cls, rel in [(em.APE, em.PoseRelation.translation_part), (em.APE, em.PoseRelation.rotation_angle_deg),
                     (em.RPE, em.PoseRelation.translation_part), (em.RPE, em.PoseRelation.rotation_angle_deg)]:
        m = cls(rel) if cls is em.APE else cls(rel, 1, em.Unit.frames, pairs_from_reference=True)
        m.process_data((ref, traj))
        out.append(float(m.get_statistic(em.StatisticsType.rmse)))
    return out


def best_time(fn, repeats: int):
    best, value = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        value = fn()
        best = min(best, time.perf_counter() - t0)
    return best, value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", default=None, help="a KITTI pose file (default: embedded sequence 00)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.poses:
        rows, source = np.loadtxt(args.poses, ndmin=2), args.poses
    else:
        from viobench.data import embedded

        rows, source = embedded._table("poses/00.txt"), "embedded poses/00.txt"
    gt = kitti_rows_to_poses(rows)
    est = perturb(gt, args.seed)
    import evo

    print(f"machine: {machine()}; evo {evo.__version__}")
    print(f"ground truth: {source}, {len(gt)} poses; estimate: perturbed (seed {args.seed}); "
          f"best of {args.repeats}, one core")
    t_ours, v_ours = best_time(lambda: ours(gt, est), args.repeats)
    t_evo, v_evo = best_time(lambda: evo_numbers(gt, est), args.repeats)
    t_kitti, k = best_time(lambda: kitti_odometry(gt, est), args.repeats)
    t_full, full = best_time(lambda: vm.evaluate_trajectory(gt, est, "se3"), args.repeats)
    names = ["ATE trans (m)", "ATE rot (deg)", "RPE trans (m)", "RPE rot (deg)"]
    worst = 0.0
    print(f"{'metric':<16}{'viobench':>22}{'evo':>22}{'rel. diff':>12}")
    for n, a, b in zip(names, v_ours, v_evo):
        rel = abs(a - b) / abs(b)
        worst = max(worst, rel)
        print(f"{n:<16}{a:>22.15g}{b:>22.15g}{rel:>12.1e}")
    full_v = [full.ate_trans_m.value, full.ate_rot_deg.value, full.rpe_trans_m.value, full.rpe_rot_deg.value]
    worst = max(worst, max(abs(a - b) / abs(b) for a, b in zip(full_v, v_evo)))
    print(f"ATE+RPE (se3), viobench: {t_ours * 1e3:8.2f} ms")
    print(f"ATE+RPE (se3), evo:      {t_evo * 1e3:8.2f} ms")
    print(f"speed-up: {t_evo / t_ours:.1f}x")
    print(f"KITTI t_rel/r_rel alone (viobench; evo has none): {t_kitti * 1e3:.2f} ms, {k.n_segments} segments, "
          f"t_rel {k.t_rel_pct:.4f} %, r_rel {k.r_rel_deg_per_100m:.4f} deg/100m, too short: {k.too_short_m}")
    print(f"full suite (evaluate_trajectory: ATE, RPE, t_rel, r_rel): {t_full * 1e3:.2f} ms "
          f"({t_evo / t_full:.1f}x faster than evo's ATE+RPE alone)")
    print(f"largest relative difference from evo: {worst:.1e}")
    if worst > 1e-6:
        sys.exit("viobench and evo disagree by more than 1e-6 relative")


if __name__ == "__main__":
    main()
