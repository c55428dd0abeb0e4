"""`proposed`'s runtime filter settings over several networks, with each network's outputs computed once.

    python scripts/filter_sweep.py --weights W1.pt,W2.pt '{}' '{"scale_state": true}' ...
                                   [--corruption none,all] [--cells 05:2484:2760,06:990:1100,09:1431:1590]
                                   [--cache DIR] [--jobs 2] [--oracle-scale K]

Each JSON argument is a filter setting (`--config` keys of `proposed`, over its registry defaults). Every
(weights, setting) pair runs the cells (default: the validation tails of 05, 06 and 09, never trained on)
through `viobench.runner.run_cell` as `viobench run --model M --config weights=W,...` does (M, `proposed` or a
Table 3 variant, is the model named in W's sidecar; the registry defaults are M's), except
that the network's MC-dropout outputs of each frame are stored the first time (`--cache`, default
~/.cache/viobench/filter-sweep) and reused for the other settings: the network is seeded per episode, so
they are the same outputs, and the default setting reproduces `viobench run`'s records. Printed per
setting: each network's t_rel (%) / RPE-trans (m) / RPE-rot (deg) / NEES / 2σ coverage per cell and its mean
t_rel / RPE-trans over the cells, then the mean ± std over networks of the five figures.

`--oracle-scale K` is a diagnostic that reads ground truth: the network is replaced by the true relative
pose with its translation x K plus 2 cm of noise, to see whether the filter can learn a known scale from
the real IMU. Never a model result.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
from multiprocessing import Pool
from pathlib import Path

import numpy as np

TAILS = "05:2484:2760,06:990:1100,09:1431:1590"
FIGURES = ("t_rel_pct", "rpe_trans_m", "rpe_rot_deg", "nees_mean", "coverage_2sigma")


def parse_cells(text: str) -> list[tuple[str, tuple[int, int] | None]]:
    """'05:2484:2760,07' -> [('05', (2484, 2760)), ('07', None)]."""
    out = []
    for part in text.split(","):
        bits = part.split(":")
        if len(bits) not in (1, 3):
            raise SystemExit(f"--cells: {part!r} is not SEQ or SEQ:START:STOP")
        out.append((bits[0], None if len(bits) == 1 else (int(bits[1]), int(bits[2]))))
    return out


def run_one(job: tuple) -> dict:
    """The figures of every (corruption, cell) for one weights file and one filter setting."""
    from viobench.baselines.learned import ABLATION_MODELS, read_sidecar
    from viobench.baselines.proposed import ProposedVio
    from viobench.cells import make_cells
    from viobench.geometry import invert, pose_to_vec
    from viobench.registry import get_model_entry
    from viobench.runner import run_cell

    weights, setting, cells, corruptions, cache_dir, oracle = job
    name = read_sidecar(Path(weights))["model"]
    if name not in ABLATION_MODELS:  # proposed and its Table 3 variants
        raise SystemExit(f"{weights} holds weights of {name!r}, not of proposed or one of its variants")
    digest = hashlib.sha256(Path(weights).read_bytes()).hexdigest()[:16]
    folder = Path(cache_dir) / f"{Path(weights).stem}-{digest}"  # one folder per weights file's content
    folder.mkdir(parents=True, exist_ok=True)

    class Stored(ProposedVio):
        """`proposed` whose network outputs are read from / written to a per-cell pickle."""

        def __init__(self, path: Path, poses, **cfg):
            super().__init__(**cfg)
            self.path, self.poses, self.dirty = path, poses, False
            self.store = pickle.loads(path.read_bytes()) if poses is None and path.exists() else {}
            self.rng = np.random.default_rng(0)

        def step(self, obs):
            self.index = int(obs["index"])
            return super().step(obs)

        def _network(self, pair, imu, mask, inertial_branch=True):
            if self.poses is not None:  # --oracle-scale: ground truth x K, a diagnostic only
                if pair is None:
                    return None, None
                z = pose_to_vec(invert(self.poses[self.index - 1]) @ self.poses[self.index])
                z[:3] = z[:3] * oracle + self.rng.normal(0.0, 0.02, 3)
                return (z, np.r_[[0.02 ** 2] * 3, [1e-6] * 3], np.zeros(6)), None
            key = (self.index, pair is None, bool(inertial_branch))
            if key not in self.store:
                self.store[key] = super()._network(pair, imu, mask, inertial_branch)
                self.dirty = True
            return self.store[key]

    config = {**get_model_entry(name).defaults, "model": name, "weights": weights, **setting}
    if oracle is not None:
        config.setdefault("r_scale", 1.0)  # the oracle's 2 cm is its true noise
    rows = {}
    for seq, frames in cells:
        poses = None
        if oracle is not None:
            from viobench.data import open_sequence

            poses = np.asarray(open_sequence(seq).poses)
        for c in corruptions:
            cell = make_cells([name], [c], sequences=[seq], frames=frames, progress=False,
                              model_config={"weights": weights})[0]
            made = {}

            mc = f"_mc{setting['mc_samples']}" if "mc_samples" in setting else ""  # other samples, other outputs

            def factory(path=folder / f"{seq}_{c}_{frames}{mc}.pkl", poses=poses):
                made["model"] = Stored(path, poses, **config)
                return made["model"]

            rec = run_cell(cell, isolation="none", model_factory=factory)
            model = made.get("model")
            if model is not None and model.dirty:
                tmp = model.path.with_suffix(".tmp")
                tmp.write_bytes(pickle.dumps(model.store))
                tmp.replace(model.path)
            if not rec.ok:
                print(f"{Path(weights).stem} {seq} {c} {json.dumps(setting)}: {rec.status['reason']}", flush=True)
            key = (c, seq, frames)  # a sequence may appear with several frame ranges
            rows[key] = None if not rec.ok else [rec.metrics[k] for k in FIGURES]
            if rec.ok and model.scale is not None:
                rows[key].append(float(model.diagnostics()["scale_final"]))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("settings", nargs="+", help="filter settings, each a JSON object of --config keys")
    ap.add_argument("--weights", required=True, help="comma-separated weights files (fp16 exports with sidecars)")
    ap.add_argument("--corruption", default="none,all")
    ap.add_argument("--cells", default=TAILS, help=f"SEQ[:START:STOP],... (default the validation tails {TAILS})")
    ap.add_argument("--cache", default=str(Path.home() / ".cache" / "viobench" / "filter-sweep"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--oracle-scale", type=float, default=None)
    a = ap.parse_args()
    settings = []
    for s in a.settings:
        try:
            settings.append(json.loads(s))
        except json.JSONDecodeError as e:
            raise SystemExit(f"setting {s!r} is not JSON: {e}") from None
    weights = [str(Path(w).resolve()) for w in a.weights.split(",")]
    for w in weights:
        if not Path(w).is_file():
            raise SystemExit(f"--weights: no file {w}")
    cells, corruptions = parse_cells(a.cells), a.corruption.split(",")
    jobs = [(w, s, cells, corruptions, a.cache, a.oracle_scale) for s in settings for w in weights]
    with Pool(max(1, a.jobs)) as pool:
        results = pool.map(run_one, jobs, chunksize=1)
    stems = [Path(w).stem for w in weights]
    labels = [f"{Path(w).parent.name}/{st}" if stems.count(st) > 1 else st for w, st in zip(weights, stems)]
    for i, s in enumerate(settings):
        print(json.dumps(s))
        means = {c: [] for c in corruptions}
        for j, w in enumerate(weights):
            rows = results[i * len(weights) + j]
            line, details = f"  {labels[j]}", []
            for c in corruptions:
                got = [rows[(c, q, f)] for q, f in cells]
                for (q, f), g in zip(cells, got):
                    span = f":{f[0]}:{f[1]}" if f else ""
                    shown = "FAILED" if g is None else " / ".join("n/a" if x is None else f"{x:.4g}" for x in g[:5])
                    details.append(f"    {q}{span} {c}: {shown}")
                if any(g is None or None in g[:5] for g in got):
                    line += f" | {c} FAILED or undefined (a cell too short for t_rel?)"
                    continue
                m = np.array([g[:5] for g in got]).mean(0)
                means[c].append(m)
                scales = " scale " + " ".join(f"{g[5]:.3f}" for g in got) if len(got[0]) > 5 else ""
                line += f" | {c} {m[0]:.2f} / {m[1]:.4f}{scales}"
            print("\n".join([line, *details]))
        for c in corruptions:
            if means[c]:
                a2 = np.array(means[c])
                sd = a2.std(0, ddof=1) if len(a2) > 1 else np.zeros(5)
                figures = zip(FIGURES, a2.mean(0), sd)
                print(f"  mean {c}: " + ", ".join(f"{k} {x:.4g} ± {y:.2g}" for k, x, y in figures))


if __name__ == "__main__":
    main()
