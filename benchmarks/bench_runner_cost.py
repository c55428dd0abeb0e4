"""The runner's own cost in a finished grid, from its records: wall time of the cells beyond the models' step time.

Usage: python benchmarks/bench_runner_cost.py --results DIR [--model M]
Per cell, `timing.wall_s` is the whole cell (worker start, data, env and corruptions, transport, model, scoring,
files) and `timing.ms_per_frame x frames` the model's `step` calls alone; the rest is the runner's. Prints the
totals, the runner's share, and its parts where the records carry them (worker start, env = data +
corruptions, transport, scoring; other = trajectory files, records, setup).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", required=True)
    ap.add_argument("--model", default=None)
    args = ap.parse_args(argv)
    tot = {"wall": 0.0, "model": 0.0, "worker_start": 0.0, "env": 0.0, "transport": 0.0, "score": 0.0, "reset": 0.0}
    n = 0
    for p in sorted(Path(args.results, "records").glob("*.json")):
        r = json.loads(p.read_text())
        if args.model and r["model"]["name"] != args.model:
            continue
        t = r["timing"]
        frames = t.get("frames") or 0
        if not t.get("wall_s") or not frames or t.get("ms_per_frame") is None:
            continue
        n += 1
        tot["wall"] += t["wall_s"]
        tot["model"] += t["ms_per_frame"] * frames / 1e3
        tot["reset"] += (t.get("reset_ms") or 0.0) / 1e3
        tot["worker_start"] += t.get("worker_start_s") or 0.0
        tot["env"] += (t.get("env_ms_per_frame") or 0.0) * frames / 1e3
        tot["transport"] += (t.get("ipc_ms_per_frame") or 0.0) * frames / 1e3
        tot["score"] += t.get("score_s") or 0.0
    if not n:
        print("no records with timings")
        return 1
    runner = tot["wall"] - tot["model"] - tot["reset"]
    print(f"cells {n}: wall {tot['wall']:.1f} s, model step {tot['model']:.1f} s, model reset {tot['reset']:.1f} s")
    print(f"runner {runner:.1f} s = {100 * runner / tot['wall']:.2f} % of the cells' wall time")
    tot["other"] = runner - sum(tot[k] for k in ("worker_start", "env", "transport", "score"))
    for k in ("worker_start", "env", "transport", "score", "other"):
        print(f"  {k:<12} {tot[k]:8.1f} s  {100 * tot[k] / tot['wall']:5.2f} %")
    print(f"runner without the env (the data and its corruptions, work the benchmark must do): "
          f"{100 * (runner - tot['env']) / tot['wall']:.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
