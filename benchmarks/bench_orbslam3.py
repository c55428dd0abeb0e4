"""ORB-SLAM3 speed: ms per frame and real-time factor of `orbslam3-stereo` and `orbslam3-stereo-inertial` on
one sequence, next to `stereo-vo` in the same run (needs the extra `viobench[orbslam3]`).

Usage: python benchmarks/bench_orbslam3.py [--sequence 04] [--frames 0] [--pace idle] [--vocabulary PATH]
          [--models stereo-vo,orbslam3-stereo,orbslam3-stereo-inertial]
ms/frame is the model's `step` (for ORB-SLAM3: the pacing wait included); track ms is ORB-SLAM3's
`track_stereo` alone; RT factor is sequence time / wall time (> 1: faster than the 10 Hz camera). ORB-SLAM3
runs its own threads, so this benchmark does not pin one core; it runs the models in this process with
VIOBENCH_WORKER=1, as a runner's worker does, so ORB-SLAM3's messages go to its log. `--frames 0`: the whole sequence.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine  # noqa: E402

import numpy as np  # noqa: E402

from viobench.baselines.episode import run_episode  # noqa: E402
from viobench.env import make_kitti_env  # noqa: E402
from viobench.geometry import invert  # noqa: E402
from viobench.registry import create_model  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sequence", default="04")
    ap.add_argument("--frames", type=int, default=0)
    ap.add_argument("--pace", default="idle")
    ap.add_argument("--vocabulary", default=None)
    ap.add_argument("--models", default="stereo-vo,orbslam3-stereo,orbslam3-stereo-inertial")
    args = ap.parse_args(argv)
    # as in a runner's worker: ORB-SLAM3's std::cout goes to its log (which the model reads for map events);
    # this table goes to the original stdout
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.environ["VIOBENCH_WORKER"] = "1"
    from viobench import scoring
    from viobench.baselines import orbslam3

    print(machine(), file=out)
    pace = args.pace if args.pace == "idle" else float(args.pace)
    print(f"{'model':<26} {'frames':>6} {'ms/frame':>9} {'track ms':>9} {'RT factor':>9} {'OK %':>6} {'maps':>4} "
          f"{'t_rel %':>7}", file=out)
    for name in args.models.split(","):
        cfg = {}
        if name.startswith("orbslam3"):
            if orbslam3.available():
                print(f"{name:<26} skipped: {orbslam3.available()}", file=out)
                continue
            cfg = {"pace": pace, "vocabulary": str(orbslam3.resolve_vocabulary(args.vocabulary, progress=True))}
        env = make_kitti_env(args.sequence, corruption="none", seed=0, stereo=True)
        n = len(env.unwrapped.sequence)
        stop = n if args.frames <= 0 else min(args.frames, n)
        model = create_model(name, **cfg)
        base, times = run_episode(model, env, 0, stop)
        P = np.asarray(base.sequence.poses)[:stop]
        m = scoring.score(invert(P[0]) @ P, base.estimated_poses(), "se3", None)
        span = float(base.sequence.timestamps[stop - 1] - base.sequence.timestamps[0])
        d = model.diagnostics() if hasattr(model, "diagnostics") else {}
        track = d.get("track_ms_mean")
        t_rel = m.get("t_rel_pct")
        ok = "-" if not d else f"{100 * d['tracked_ok_fraction']:.1f}"
        track_s = "-" if track is None else f"{track:.1f}"
        t_rel_s = "-" if t_rel is None else f"{t_rel:.2f}"
        print(f"{name:<26} {stop:>6} {times[1:].mean() * 1e3:>9.1f} {track_s:>9} {span / times.sum():>9.2f} "
              f"{ok:>6} {d.get('maps', '-'):>4} {t_rel_s:>7}", file=out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
