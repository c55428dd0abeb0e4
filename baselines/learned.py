"""Learned-model plumbing shared by training and the runtime models: the trainable names, configs and
networks, image preparation, where weights are looked up (`find_weights`, `preflight`), and saving and
loading weights and their JSON sidecars with clear errors. Torch is imported only inside functions.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from viobench.atomic import write_bytes as _atomic_write_bytes
from viobench.data.cache import sha256_file as _sha256

FORMAT = "viobench-weights/1"
CKPT_FORMAT = "viobench-checkpoint/1"

# registered name -> (family, variant): family "proposed" (variant: an ABLATION_VARIANTS key) or "peer"
LEARNED_MODELS: dict[str, tuple[str, str]] = {
    "proposed": ("proposed", "all"),
    "proposed-standard-fusion": ("proposed", "standard_fusion"),
    "proposed-adaptive-fusion": ("proposed", "adaptive_fusion"),
    "proposed-uncertainty-loss": ("proposed", "uncertainty_loss"),
    "proposed-vision-only": ("proposed", "vision_only"),
    "deepvo": ("peer", "deepvo"),
    "selectfusion-soft": ("peer", "selectfusion-soft"),
    "selectfusion-hard": ("peer", "selectfusion-hard"),
}
ABLATION_MODELS = ("proposed-standard-fusion", "proposed-adaptive-fusion", "proposed-uncertainty-loss",
                   "proposed-vision-only", "proposed")
PACKAGE_WEIGHTS = Path(__file__).resolve().parent / "weights"


class WeightsNotFound(FileNotFoundError):
    """No trained weights for a learned model; the message names the command that trains them."""


class CheckpointError(ValueError):
    """A corrupt, incomplete or mismatched checkpoint / weights file (the message names file and mismatch)."""


def _check_model(model: str) -> tuple[str, str]:
    if model not in LEARNED_MODELS:
        raise ValueError(f"unknown learned model {model!r}; trainable: {', '.join(LEARNED_MODELS)}")
    return LEARNED_MODELS[model]


# ===================================================================== weights lookup
def weights_dir() -> Path:
    """Where trained weights are installed and looked up: $VIOBENCH_WEIGHTS or ~/.cache/viobench/weights."""
    env = os.environ.get("VIOBENCH_WEIGHTS")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "viobench" / "weights"


def train_command(model: str) -> str:
    return f"viobench train --model {model}"


def weights_name(model: str, train_seed: int | None = None) -> str:
    """The file name of `model`'s weights: `<model>.pt`, or `<model>.seed<k>.pt` for training seed k (the
    ablation's runs, `viobench ablation`)."""
    if train_seed is None:
        return f"{model}.pt"
    if isinstance(train_seed, bool) or not isinstance(train_seed, int) or train_seed < 0:
        raise ValueError(f"train_seed must be a non-negative integer, got {train_seed!r}")
    return f"{model}.seed{train_seed}.pt"


def weights_candidates(model: str, train_seed: int | None = None) -> list[Path]:
    name = weights_name(model, train_seed)
    return [weights_dir() / name, PACKAGE_WEIGHTS / name]


def find_weights(model: str, weights: str | os.PathLike | None = None, train_seed: int | None = None) -> Path:
    """The weights file of `model`: `weights` if given, else the first of the weights directory
    ($VIOBENCH_WEIGHTS or ~/.cache/viobench/weights) and the package (`viobench/baselines/weights/`), named by
    `weights_name(model, train_seed)`. Raises `WeightsNotFound` naming the places looked at and the training
    command."""
    _check_model(model)
    if weights is not None and train_seed is not None:
        raise ValueError("give weights=PATH or train_seed=K, not both")
    if weights is not None:
        p = Path(weights).expanduser()
        if not p.is_file():
            raise WeightsNotFound(f"weights file {p} for model {model!r} does not exist; train it with "
                                  f"`{train_command(model)} --out DIR` (writes DIR/{model}.pt)")
        return p
    candidates = weights_candidates(model, train_seed)
    for p in candidates:
        if p.is_file():
            return p
    looked = ", ".join(str(p) for p in candidates)
    installs = weights_dir() / weights_name(model, train_seed)
    if train_seed is not None:
        raise WeightsNotFound(f"model {model!r} has no weights of training seed {train_seed}: none at {looked}. "
                              f"Train them with `viobench ablation --seeds {train_seed}` (installs {installs})")
    raise WeightsNotFound(f"model {model!r} is not trained: no weights at {looked}. Train it with "
                          f"`{train_command(model)}` (installs {installs}), "
                          "or pass weights=PATH (viobench run --config weights=PATH)")


def preflight(models: Iterable[str], model_config: dict | None = None) -> list[str]:
    """Problems that would make every cell of these models fail (missing weights), one message each."""
    problems = []
    for m in models:
        if m in LEARNED_MODELS:
            try:
                find_weights(m, (model_config or {}).get("weights"), (model_config or {}).get("train_seed"))
            except WeightsNotFound as e:
                problems.append(str(e))
    return problems


# ===================================================================== images
def resize_gray(img, size: tuple[int, int]) -> np.ndarray:
    """A gray uint8 image resized to `size` = (w, h) with cv2.INTER_AREA (as the env resizes), uint8."""
    import cv2

    a = np.asarray(img)
    if a.ndim == 3:
        a = a[..., 0]
    if (a.shape[1], a.shape[0]) != tuple(size):
        a = cv2.resize(a, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(a, dtype=np.uint8)


def prepare_image(img, size: tuple[int, int]) -> np.ndarray:
    """A gray uint8 image -> float32 (h, w) in [0, 1] at `size` = (w, h) (`resize_gray`, then / 255)."""
    return resize_gray(img, size).astype(np.float32) * (1.0 / 255.0)


# ===================================================================== configs and networks
def default_config(model: str) -> dict[str, Any]:
    family, variant = _check_model(model)
    if family == "proposed":
        from viobench.baselines.proposed_config import ProposedConfig

        return ProposedConfig().variant(variant).to_dict()
    from viobench.baselines.learned_peers import PeerConfig

    return PeerConfig.for_model(variant).to_dict()


def make_config(model: str, config: dict[str, Any] | None = None):
    """The config object of `model`: its default (the variant applied) updated by `config`."""
    family, variant = _check_model(model)
    d = {**default_config(model), **(config or {})}
    if family == "proposed":
        from viobench.baselines.proposed_config import ABLATION_VARIANTS, ProposedConfig

        cfg = ProposedConfig.from_dict(d)
        want = ABLATION_VARIANTS[variant]
        bad = {k: getattr(cfg, k) for k, v in want.items() if getattr(cfg, k) != v}
        if bad:
            raise ValueError(f"model {model!r} is the {variant} variant ({want}); config overrides {bad} contradict it")
        return cfg
    from viobench.baselines.learned_peers import PEER_MODELS, PeerConfig

    cfg = PeerConfig.from_dict(d)
    if (cfg.kind, cfg.mask) != PEER_MODELS[variant]:
        raise ValueError(f"model {model!r} needs kind/mask {PEER_MODELS[variant]}, config gives {(cfg.kind, cfg.mask)}")
    return cfg


def build_network(model: str, config: dict[str, Any] | None = None):
    family, _ = _check_model(model)
    cfg = make_config(model, config)
    if family == "proposed":
        from viobench.baselines.proposed_model import ProposedNet

        return ProposedNet(cfg)
    from viobench.baselines.learned_peers import build_peer

    return build_peer(cfg)


def seq_len_of(cfg) -> int:
    return int(getattr(cfg, "seq_len", 1))



# ===================================================================== files
def _atomic_torch_save(obj, path: Path) -> None:
    import io

    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    _atomic_write_bytes(path, buf.getvalue())


def _atomic_json(obj, path: Path) -> None:
    _atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def sidecar_path(path: Path) -> Path:
    return Path(path).with_suffix(".json")


def _read_sidecar(path: Path, fmt: str) -> dict:
    side = sidecar_path(path)
    if not side.is_file():
        raise CheckpointError(f"{path}: its JSON sidecar {side} is missing (it holds the config and recipe); "
                              "the file is incomplete or not a viobench checkpoint")
    try:
        meta = json.loads(side.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{side}: not valid JSON ({e}); the checkpoint is corrupt") from None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        raise CheckpointError(f"{side}: format {meta.get('format') if isinstance(meta, dict) else None!r}, "
                              f"expected {fmt!r}")
    got = _sha256(path)
    if meta.get("sha256") != got:
        raise CheckpointError(f"{path}: checksum mismatch (sha256 {got[:12]}..., the sidecar {side.name} says "
                              f"{str(meta.get('sha256'))[:12]}...): the file is corrupt or was replaced")
    return meta


def read_sidecar(path: str | Path) -> dict:
    """The checked sidecar of a weights file written by `save_weights` (its model, config, recipe, sha256)."""
    return _read_sidecar(Path(path), FORMAT)


def _torch_load(path: Path, device="cpu"):
    import torch

    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path}: cannot be read as a weights-only torch file ({type(e).__name__}: {e})") from None


def _config_diff(a: dict, b: dict) -> list[str]:
    keys = sorted(set(a) | set(b))
    return [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


def _load_state(net, state: dict, path: Path) -> None:
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} vs {tuple(v.shape)}" for k, v in own.items()
              if k in state and tuple(state[k].shape) != tuple(v.shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
        if shapes:
            parts.append(f"shape mismatch (file vs network) {shapes[:5]}")
        raise CheckpointError(f"{path}: the weights do not fit the network: " + "; ".join(parts))
    net.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()})


def save_weights(net, path: str | Path, model: str, recipe: dict | None = None, metrics: dict | None = None,
                 fp16: bool = False, extra: dict | None = None) -> Path:
    """The network's state dict at `path` (fp16 floats with `fp16`) and its JSON sidecar."""
    import torch

    path = Path(path)
    sd = {k: (v.half() if fp16 and v.is_floating_point() else v).detach().cpu().contiguous()
          for k, v in net.state_dict().items()}
    _atomic_torch_save(sd, path)
    meta = {"format": FORMAT, "model": model, "config": net.config.to_dict(), "recipe": recipe,
            "metrics": metrics, "dtype": "float16" if fp16 else "float32", "sha256": _sha256(path),
            "torch": torch.__version__, **(extra or {})}
    _atomic_json(meta, sidecar_path(path))
    return path


def load_weights(path: str | Path, model: str | None = None, config: dict | None = None, device: str = "cpu"):
    """(network, sidecar) from weights written by `save_weights`. Checks, each with a clear error naming the
    file: the sidecar exists and parses, the checksum, the model name (`model`), the config (`config`, when
    given, must equal the sidecar's), and that every tensor fits the network built from the sidecar."""
    path = Path(path)
    if not path.is_file():
        raise WeightsNotFound(f"weights file {path} does not exist")
    meta = _read_sidecar(path, FORMAT)
    name = meta.get("model")
    if model is not None and name != model:
        raise CheckpointError(f"{path}: holds weights of model {name!r}, not {model!r}")
    if name not in LEARNED_MODELS:
        raise CheckpointError(f"{path}: unknown model {name!r} in the sidecar")
    if config is not None:
        want = make_config(name, config).to_dict()
        diff = _config_diff(meta.get("config") or {}, want)
        if diff:
            raise CheckpointError(f"{path}: config mismatch (file vs requested): " + "; ".join(diff))
    try:
        net = build_network(name, meta.get("config"))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: the sidecar's config does not build model {name!r}: {e}") from None
    state = _torch_load(path, device)
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: expected a state dict, found {type(state).__name__}")
    _load_state(net, state, path)
    return net.to(device), meta


def weights_provenance(meta: dict) -> dict[str, Any]:
    """What a record's diagnostics say of the weights a run used: their sha256 and the recipe and training
    seed that made them (from the sidecar)."""
    recipe = meta.get("recipe") or {}
    return {"weights_sha256": meta.get("sha256"), "weights_recipe": recipe.get("name"),
            "weights_train_seed": recipe.get("seed")}


def current_weights_sha256(model: str, config: dict | None = None) -> str | None:
    """The sha256 (from the sidecar) of the weights a run of `model` with `config` would load now; None for a
    model that is not learned or has no weights (its run fails and says so)."""
    if model not in LEARNED_MODELS:
        return None
    config = config or {}
    seed = config.get("train_seed")
    try:
        path = find_weights(model, config.get("weights"), None if seed is None else int(seed))
        return _read_sidecar(path, FORMAT).get("sha256")
    except (WeightsNotFound, CheckpointError, ValueError):
        return None


def install_weights(src: Path, model: str, dest_dir: Path | None = None, train_seed: int | None = None) -> Path:
    """Copy `src` and its sidecar into `dest_dir` (default the weights directory) as `weights_name(...)`."""
    dest_dir = Path(dest_dir) if dest_dir is not None else weights_dir()
    dest_dir.mkdir(parents=True, exist_ok=True)
    dst = dest_dir / weights_name(model, train_seed)
    _atomic_write_bytes(dst, Path(src).read_bytes())
    _atomic_write_bytes(sidecar_path(dst), sidecar_path(src).read_bytes())
    return dst


def export_fp16(src: Path, dst: Path) -> Path:
    """Re-save weights as fp16 (the package's shipped copy), sidecar kept (recipe, metrics)."""
    net, meta = load_weights(src)
    keep = {k: v for k, v in meta.items() if k not in ("format", "model", "config", "recipe", "metrics", "dtype",
                                                        "sha256", "torch")}
    return save_weights(net, dst, meta["model"], meta.get("recipe"), meta.get("metrics"), fp16=True,
                        extra={**keep, "exported_from": Path(src).name})


