"""Training of viobench's learned models: data, loop, validation, checkpoints, weights (docs/TRAINING.md).

Models (`LEARNED_MODELS`): `proposed` and its ablation variants `proposed-standard-fusion`,
`proposed-adaptive-fusion`, `proposed-uncertainty-loss`, `proposed-vision-only` (`ProposedNet`,
`ProposedLoss`), and the peers `deepvo`, `selectfusion-soft`, `selectfusion-hard` (`learned_peers`).

Data: the paper's split (`viobench.data.embedded.SPLITS`): training sequences 00, 01, 02, 05, 06, 08, 09,
test 04, 07, 10 (never opened here). Validation is the last `val_fraction` (10 %) of the frames of each
training sequence (its first `val_frames` frames with the CPU recipe), training pairs come from the rest.
Samples are read through the data layer and the environment (`viobench.env.make_kitti_env`, native
images, `reveal_ground_truth=True` for the targets, optionally corrupted: `train_corruption`), then
resized with `prepare_image` (cv2.INTER_AREA, the same function the runtime models use).

Checkpoints: `<out>/checkpoint.pt` (a dict of state dicts and tensors, loaded with
`torch.load(weights_only=True)`) and its JSON sidecar `<out>/checkpoint.json` (model, config, recipe,
step, epoch, history, numpy generator state, the .pt's sha256). Final weights: `<out>/<model>.pt` (the
network's state dict) + `<out>/<model>.json`; installed into the weights directory. Every file is written
to a temporary name and renamed (atomic).

This module imports torch only inside functions, so `viobench.baselines.proposed` (torch-free) can use
its weights lookup.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from viobench.baselines.learned import (  # noqa: F401  (re-exported: the training API)
    ABLATION_MODELS,
    CKPT_FORMAT,
    FORMAT,
    LEARNED_MODELS,
    PACKAGE_WEIGHTS,
    CheckpointError,
    WeightsNotFound,
    _atomic_json,
    _atomic_torch_save,
    _check_model,
    _config_diff,
    _load_state,
    _read_sidecar,
    _torch_load,
    build_network,
    default_config,
    export_fp16,
    find_weights,
    install_weights,
    load_weights,
    make_config,
    preflight,
    prepare_image,
    resize_gray,
    save_weights,
    seq_len_of,
    sidecar_path,
    train_command,
    weights_candidates,
    weights_dir,
)

from viobench.baselines.training_data import (  # noqa: F401  (re-exported)
    EpochBatches,
    TrainingData,
    collate,
    photometric_draws,
    split_frames,
    training_index,
)

from viobench.data.cache import sha256_file as _sha256

_collate = collate


# ===================================================================== recipes
@dataclass(frozen=True)
class Recipe:
    """How a model is trained.

    `pairs_per_epoch`: frame pairs per epoch (a model that reads windows of L pairs gets pairs/L windows,
    so every model sees the same number of pairs); None = every window every epoch. The subsample is
    evenly spaced over each sequence (shares by length); `resample` shifts it by a seeded random phase
    each epoch, so successive epochs see different frames. `keep`: "best" ships the epoch with the lowest
    mean validation RPE-trans, "last" the final epoch. `ema`: 0 validates and ships the trained weights; a
    decay d in (0, 1) validates and ships their exponential moving average over the optimiser steps
    (`torch.optim.swa_utils.AveragedModel`, BatchNorm statistics averaged too), W <- d W + (1 - d) W_step."""

    name: str = "cpu"
    epochs: int = 8
    batch_size: int = 16
    lr: float = 3e-4
    weight_decay: float = 1e-4
    grad_clip: float = 5.0
    pairs_per_epoch: int | None = 4000
    resample: bool = True
    keep: str = "best"
    val_fraction: float = 0.1
    val_frames: int | None = 100  # per sequence (the first frames of its validation tail); None = all
    # comma-separated corruption strings, one drawn per sample (repeats weight a condition)
    train_corruption: str = "none,none,occlusion,blur,imu_noise,imu_dropout"
    image_height: int | None = None  # None: the model config's (96 x 320 by default)
    image_width: int | None = None
    seed: int = 0
    checkpoint_every: int = 100  # optimiser steps between mid-epoch checkpoints
    mirror: float = 0.0  # probability that a training window is mirrored left-right (`training_data.mirror`)
    worlds: int = 1  # procedural worlds per training sequence (embedded only; > 1 adds extra rendered worlds)
    photometric: float = 0.0  # probability that a window gets a random gain and gamma (`training_data.photometric`)
    speed_balance: float = 0.0  # 0: evenly spaced windows; b > 0: weights count(speed bin)^-b (`speed_weights`)
    ema: float = 0.0  # 0: no weight average; d in (0, 1): validate and ship the EMA of the weights (decay d)
    sequences: tuple[str, ...] = ("00", "01", "02", "05", "06", "08", "09")

    def __post_init__(self):
        if self.keep not in ("best", "last"):
            raise ValueError(f"recipe keep must be 'best' or 'last', got {self.keep!r}")
        if not 0.0 <= self.mirror <= 1.0:
            raise ValueError(f"recipe mirror is a probability in [0, 1], got {self.mirror!r}")
        if not 0.0 <= self.photometric <= 1.0:
            raise ValueError(f"recipe photometric is a probability in [0, 1], got {self.photometric!r}")
        if not 0.0 <= self.speed_balance <= 1.0:
            raise ValueError(f"recipe speed_balance is an exponent in [0, 1], got {self.speed_balance!r}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"recipe ema is a decay in [0, 1) (0: off), got {self.ema!r}")
        if not isinstance(self.worlds, int) or self.worlds < 1:
            raise ValueError(f"recipe worlds must be an integer >= 1, got {self.worlds!r}")

    def replace(self, **kw) -> Recipe:
        kw = {k: v for k, v in kw.items() if v is not None}
        if "sequences" in kw:
            kw["sequences"] = tuple(kw["sequences"])
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["sequences"] = list(self.sequences)
        if d["worlds"] == 1:  # the default: kept out, so checkpoints and sidecars from before it still match
            del d["worlds"]
        if not d["photometric"]:  # likewise
            del d["photometric"]
        if not d["speed_balance"]:  # likewise
            del d["speed_balance"]
        if not d["ema"]:  # likewise
            del d["ema"]
        return d


RECIPES = {
    # the CPU recipe: 10 x 7200 pairs (4500 steps of 16) at 96 x 320 from 2 worlds per training sequence,
    # < 1 h on one core (docs/TRAINING.md)
    "cpu": Recipe(epochs=10, pairs_per_epoch=7200, mirror=0.5, worlds=2),
    # the ablation recipe (Table 3 variants x 3 training seeds): 5 x 3200 pairs (1000 steps) from 2 worlds, as
    # the cpu recipe; ~8 min a run on one core beside a second run (docs/TRAINING.md)
    "ablation": Recipe(name="ablation", epochs=5, pairs_per_epoch=3200, mirror=0.5, worlds=2),
    # paper scale, for a GPU: every pair every epoch, the paper's added-noise training, native-ish size
    "paper": Recipe(name="paper", epochs=60, batch_size=32, lr=1e-4, pairs_per_epoch=None, val_frames=None,
                    train_corruption="none,imu_noise,blur,occlusion,frame_omission,imu_dropout",
                    image_height=192, image_width=640, checkpoint_every=1000, mirror=0.5),
}


# ===================================================================== model adapters
class _Adapter:
    """What differs between the proposed network and the peers: inputs, loss, point prediction."""

    def __init__(self, model: str, net):
        self.model, self.net = model, net
        self.family = LEARNED_MODELS[model][0]
        self.cfg = net.config
        if self.family == "proposed":
            from viobench.baselines.proposed_loss import ProposedLoss

            self.loss_fn = ProposedLoss(self.cfg)

    def tensors(self, batch: dict, device):
        import torch

        images = torch.from_numpy(batch["images"]).to(device)
        imu = torch.from_numpy(batch["imu"]).to(device)
        mask = torch.from_numpy(batch["imu_mask"]).to(device)
        target = torch.from_numpy(batch["target"]).to(device, torch.float32)
        return images, imu, mask, target

    def loss(self, batch: dict, device, step: int):
        from viobench.baselines.proposed_loss import pose_vec_to_target

        images, imu, mask, target = self.tensors(batch, device)
        self.net.anneal(step)
        t, e = pose_vec_to_target(target, self.cfg.euler_seq)
        if self.family == "proposed":
            out = self.net(images[:, -2:], imu[:, -1], mask[:, -1])
            return self.loss_fn(out, t[:, -1], e[:, -1])
        from viobench.baselines.learned_peers import peer_loss

        return peer_loss(self.net(images, imu, mask), t, e, self.cfg.rot_weight)

    def predict(self, batch: dict, device) -> np.ndarray:
        """(B, 6) relative pose (translation, rotation vector) of each window's last pair, eval mode."""
        import torch
        from viobench.baselines.proposed_loss import prediction_to_pose_vec

        images, imu, mask, _ = self.tensors(batch, device)
        with torch.no_grad():
            if self.family == "proposed":
                out = self.net(images[:, -2:], imu[:, -1], mask[:, -1])
                t, r = out["translation"], out["rotation"]
            else:
                out = self.net(images, imu, mask)
                t, r = out["translation"][:, -1], out["rotation"][:, -1]
            return prediction_to_pose_vec(t.double(), r.double(), self.cfg.euler_seq).cpu().numpy()


def validate(adapter: _Adapter, data: TrainingData, recipe: Recipe, device, batch_size: int = 16) -> dict:
    """The network alone (eval mode, no MC dropout, no filter) on each validation segment: relative poses
    composed into a trajectory, scored with `viobench.metrics.evaluate_trajectory` (SE(3) alignment)."""
    from viobench.geometry import integrate_relative, invert, vec_to_pose
    from viobench.metrics import evaluate_trajectory

    adapter.net.eval()
    L = seq_len_of(adapter.cfg)
    per_seq: dict[str, dict] = {}
    for name in data.val_names:
        n = data.length(name)
        _, (v0, v1) = split_frames(n, recipe.val_fraction, L, recipe.val_frames)
        ks = list(range(v0 + 1, v1))
        rel = np.zeros((len(ks), 6))
        for i in range(0, len(ks), batch_size):
            chunk = ks[i:i + batch_size]
            ws = {k: data.window(name, k, "none", 0, length=min(L, k - v0)) for k in chunk}
            for length in sorted({min(L, k - v0) for k in chunk}):  # the segment's first windows are shorter
                group = [k for k in chunk if min(L, k - v0) == length]
                pred = adapter.predict(_collate([ws[k] for k in group]), device)
                for k, r in zip(group, pred):
                    rel[k - v0 - 1] = r
        rel_sorted = rel
        est = integrate_relative(vec_to_pose(rel_sorted).reshape(-1, 4, 4))
        P = np.asarray(data.seqs[name].poses, dtype=np.float64)[v0:v1]
        gt = invert(P[0]) @ P
        m = evaluate_trajectory(gt, est).values()
        per_seq[name] = {k: m[k] for k in ("ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg")}
        per_seq[name]["frames"] = [v0, v1]
    mean = {k: float(np.mean([s[k] for s in per_seq.values()]))
            for k in ("ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg")}
    return {"mean": mean, "sequences": per_seq}



# ===================================================================== the loop
def _weight_average(net, decay: float):
    """torch's EMA of `net`'s parameters and buffers with this decay, or None for decay 0."""
    if not decay:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    return AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


def _sync_temperature(averaged_net, net) -> None:
    """Give the averaged network the trained one's gate temperature (a schedule, not a weight to average)."""
    tau = getattr(net, "temperature", None)
    if tau is not None:
        averaged_net.set_temperature(tau)


def resolve_device(device: str = "auto") -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device visible to torch (this torch build: "
                         f"{torch.__version__}); use --device cpu")
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu or cuda, got {device!r}")
    return device


def default_out(model: str) -> Path:
    return Path.home() / ".cache" / "viobench" / "runs" / model


def _log(msg: str, log_path: Path | None) -> None:
    print(msg, file=sys.stderr, flush=True)
    if log_path is not None:
        with open(log_path, "a") as f:
            f.write(msg + "\n")


def train(model: str, recipe: Recipe | str = "cpu", out: str | Path | None = None, *, config: dict | None = None,
          dataset: str = "embedded", root: str | None = None, device: str = "auto", resume: bool = False,
          epochs: int | None = None, train_corruption: str | None = None, max_steps: int | None = None,
          sequences: list[str] | None = None, progress: bool = True, install: bool = True,
          threads: int | None = 1, seed: int | None = None, prefetch: bool = True, worlds: int | None = None,
          photometric: float | None = None, speed_balance: float | None = None,
          image_size: tuple[int, int] | None = None, ema: float | None = None) -> dict:
    """Train `model` with `recipe`; returns a summary (paths, history). See the module docstring.

    `sequences` replaces the recipe's training sequences (e.g. the ones a KITTI root holds).
    `max_steps` stops after that many optimiser steps in total (tests; the checkpoint then allows resuming).
    `threads`: torch.set_num_threads (default 1; None leaves it). `seed` replaces the recipe's training seed.
    `prefetch` builds each batch in a background thread while the previous one trains (same batches).
    `worlds` replaces the recipe's number of procedural worlds per training sequence, `photometric` its
    probability of the photometric augmentation, `speed_balance` its speed-balancing exponent, `image_size`
    (height, width) its input resolution, `ema` its weight-average decay (0: off)."""
    import torch
    from tqdm import tqdm

    _check_model(model)
    if isinstance(recipe, str):
        if recipe not in RECIPES:
            raise ValueError(f"unknown recipe {recipe!r}; choose from {', '.join(RECIPES)}")
        recipe = RECIPES[recipe]
    if dataset != "embedded" and worlds is None and recipe.worlds > 1:
        worlds = 1  # a KITTI root has one world: the recipe's extra rendered worlds do not exist there
    recipe = recipe.replace(epochs=epochs, train_corruption=train_corruption, sequences=sequences, seed=seed,
                            worlds=worlds, photometric=photometric, speed_balance=speed_balance, ema=ema,
                            image_height=image_size[0] if image_size else None,
                            image_width=image_size[1] if image_size else None)
    from viobench.data.embedded import SPLITS

    leaked = sorted(set(recipe.sequences) & set(SPLITS["test"]))
    if leaked:
        raise ValueError(f"recipe trains on test sequence(s) {leaked}; the test split {SPLITS['test']} is never trained on")
    if threads:
        torch.set_num_threads(int(threads))
    dev = resolve_device(device)
    cfg_over = dict(config or {})
    if recipe.image_height:
        cfg_over.setdefault("image_height", recipe.image_height)
    if recipe.image_width:
        cfg_over.setdefault("image_width", recipe.image_width)
    torch.manual_seed(recipe.seed)
    net = build_network(model, cfg_over).to(dev)
    cfg = net.config
    cfg_dict = cfg.to_dict()
    out = Path(out) if out is not None else default_out(model)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_log.txt"
    ckpt = out / "checkpoint.pt"
    opt = torch.optim.AdamW(net.parameters(), lr=recipe.lr, weight_decay=recipe.weight_decay)
    averaged = _weight_average(net, recipe.ema)
    L = seq_len_of(cfg)
    data = TrainingData(recipe.sequences, (cfg.image_width, cfg.image_height), L, dataset=dataset, root=root,
                        cache=True, worlds=recipe.worlds)
    index = training_index(data, recipe, L)
    steps_per_epoch = math.ceil(len(index) / recipe.batch_size)
    total_steps = steps_per_epoch * recipe.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1.0 + math.cos(math.pi * min(s, total_steps) / max(total_steps, 1))) * 0.95 + 0.05)
    step, epoch, batch_in_epoch = 0, 0, 0
    history: list[dict] = []
    spent = 0.0  # training seconds before this process (a resumed run's), up to its last checkpoint
    corrs = [c.strip() for c in recipe.train_corruption.split(",") if c.strip()] or ["none"]

    if resume:
        if not ckpt.is_file():
            raise CheckpointError(f"--resume: no checkpoint at {ckpt}")
        meta = _read_sidecar(ckpt, CKPT_FORMAT)
        if meta.get("model") != model:
            raise CheckpointError(f"{ckpt}: checkpoint of model {meta.get('model')!r}, not {model!r}")
        diff = _config_diff(meta.get("config") or {}, cfg_dict)
        if diff:
            raise CheckpointError(f"{ckpt}: config mismatch (checkpoint vs this run): " + "; ".join(diff))
        rdiff = _config_diff(meta.get("recipe") or {}, recipe.to_dict())
        if rdiff:
            raise CheckpointError(f"{ckpt}: recipe mismatch (checkpoint vs this run): " + "; ".join(rdiff))
        state = _torch_load(ckpt)
        if not isinstance(state, dict) or not {"model", "optimizer", "scheduler", "torch_rng"} <= set(state):
            raise CheckpointError(f"{ckpt}: not a viobench training checkpoint (keys {sorted(state)[:6]})")
        if averaged is not None and "ema" not in state:
            raise CheckpointError(f"{ckpt}: the recipe averages the weights (ema {recipe.ema}) but the checkpoint "
                                  "holds no average")
        _load_state(net, state["model"], ckpt)
        if averaged is not None:
            averaged.load_state_dict(state["ema"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"].cpu())
        step, epoch, batch_in_epoch = int(meta["step"]), int(meta["epoch"]), int(meta["batch_in_epoch"])
        history = list(meta.get("history") or [])
        spent = float(meta.get("seconds") or (history[-1]["seconds"] if history else 0.0))
        _log(f"resumed {model} from {ckpt} at step {step} (epoch {epoch + 1}, batch {batch_in_epoch})", log_path)
    else:
        _log(f"training {model} ({recipe.name} recipe) on {', '.join(recipe.sequences)} -> {out}; "
             f"{len(index)} windows/epoch x {recipe.epochs} epochs, {recipe.worlds} world(s), "
             f"batch {recipe.batch_size}, {cfg.image_height}x{cfg.image_width}, device {dev}, "
             f"corruption {recipe.train_corruption}", log_path)

    def save_ckpt() -> None:
        state = {"model": net.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                 "torch_rng": torch.get_rng_state()}
        if averaged is not None:
            state["ema"] = averaged.state_dict()
        _atomic_torch_save(state, ckpt)
        _atomic_json({"format": CKPT_FORMAT, "model": model, "config": cfg_dict, "recipe": recipe.to_dict(),
                      "step": step, "epoch": epoch, "batch_in_epoch": batch_in_epoch, "history": history,
                      "seconds": round(time.time() - t_start, 1), "sha256": _sha256(ckpt),
                      "time": time.strftime("%Y-%m-%dT%H:%M:%S")}, sidecar_path(ckpt))

    t_start = time.time() - spent  # `seconds` in the history count the training time across resumes
    stopped = False
    adapter = _Adapter(model, net)
    shipped = net if averaged is None else averaged.module  # what is validated, kept and shipped
    judge = adapter if averaged is None else _Adapter(model, shipped)
    best = out / "best.pt"
    while epoch < recipe.epochs and not stopped:
        index = training_index(data, recipe, L, epoch)
        steps_per_epoch = math.ceil(len(index) / recipe.batch_size)
        rng = np.random.default_rng([recipe.seed, epoch])  # the epoch's order and corruption draws
        order = rng.permutation(len(index))
        draws = rng.integers(0, len(corrs), size=len(index))
        cseeds = rng.integers(0, 2 ** 31 - 1, size=len(index))
        mirrored = rng.random(len(index)) < recipe.mirror if recipe.mirror else np.zeros(len(index), bool)
        photo = photometric_draws(rng, len(index), recipe.photometric)  # drawn last: p = 0 keeps the batches
        specs = [[(*index[i], corrs[draws[i]], int(cseeds[i]), bool(mirrored[i]), photo[i])
                  for i in order[b * recipe.batch_size:(b + 1) * recipe.batch_size]] for b in range(steps_per_epoch)]
        net.train()
        bar = tqdm(total=steps_per_epoch, initial=batch_in_epoch, desc=f"{model} epoch {epoch + 1}/{recipe.epochs}",
                   disable=not progress, dynamic_ncols=True, file=sys.stderr)
        running = []
        for b, batch in EpochBatches(data, specs, batch_in_epoch, prefetch=prefetch):
            loss, parts = adapter.loss(batch, dev, step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if recipe.grad_clip:
                torch.nn.utils.clip_grad_norm_(net.parameters(), recipe.grad_clip)
            opt.step()
            sched.step()
            if averaged is not None:
                averaged.update_parameters(net)
            step += 1
            batch_in_epoch = b + 1
            running.append({k: float(v) for k, v in parts.items()})
            bar.set_postfix(loss=f"{float(parts['total']):.4f}", refresh=False)
            bar.update(1)
            if step % recipe.checkpoint_every == 0:
                save_ckpt()
            if max_steps is not None and step >= max_steps:
                stopped = True
                break
        bar.close()
        if stopped and batch_in_epoch < steps_per_epoch:
            save_ckpt()
            break
        if averaged is not None:
            _sync_temperature(shipped, net)
        val = validate(judge, data, recipe, dev)
        ep = {"epoch": epoch + 1, "step": step, "seconds": round(time.time() - t_start, 1),
              "train": {k: float(np.mean([r[k] for r in running])) for k in running[0]} if running else {},
              "val": val}
        prev = [h["val"]["mean"]["rpe_trans_m"] for h in history]
        ep["best"] = not prev or val["mean"]["rpe_trans_m"] < min(prev)
        if ep["best"]:
            _atomic_torch_save(shipped.state_dict(), best)
        history.append(ep)
        m = val["mean"]
        _log(f"epoch {epoch + 1}: train loss {ep['train'].get('total', float('nan')):.4f}, val ATE "
             f"{m['ate_trans_m']:.3f} m / {m['ate_rot_deg']:.3f} deg, RPE {m['rpe_trans_m']:.4f} m / "
             f"{m['rpe_rot_deg']:.4f} deg ({ep['seconds']} s)" + (" (best so far)" if ep["best"] else ""), log_path)
        epoch += 1
        batch_in_epoch = 0
        save_ckpt()
    done = epoch >= recipe.epochs
    summary = {"model": model, "out": str(out), "checkpoint": str(ckpt), "step": step, "epoch": epoch,
               "finished": done, "history": history, "weights": None, "installed": None}
    _atomic_json(history, out / "metrics.json")
    if done:
        final = out / f"{model}.pt"
        chosen = history[-1] if history else None
        if recipe.keep == "best" and history and best.is_file():
            chosen = [h for h in history if h.get("best")][-1]
            _load_state(shipped, _torch_load(best), best)
        save_weights(shipped, final, model, recipe.to_dict(), chosen["val"] if chosen else None,
                     extra={"history": history, "steps": step, "epoch": chosen["epoch"] if chosen else None})
        summary["weights"] = str(final)
        if install:
            summary["installed"] = str(install_weights(final, model))
        _log(f"{model}: finished, weights {final}" + (f", installed {summary['installed']}" if install else ""),
             log_path)
    return summary

