"""Training samples for the learned models: windows read through the env, the split, the epoch's index
(evenly spaced or speed-balanced), batches, the mirror and photometric augmentations and a one-batch-ahead
prefetch (docs/TRAINING.md, "Data and split").

Windows are read exactly as a model sees them at test time (`make_kitti_env(..., reveal_ground_truth=True)`,
native images, optionally corrupted), then resized with `resize_gray` (the runtime models' `prepare_image`).
Clean frames and clean IMU intervals are cached in memory per frame, so a clean window is assembled
without the env once its frames were read; a window under an IMU-only corruption (`imu_noise`, ...) is
read through the env and its images, the clean ones by construction, are kept for later clean windows.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
from viobench.baselines.learned import resize_gray

from viobench.corruptions.registry import sequence_id
from viobench.kitti_metrics import trajectory_distances

# IMU frame x forward, y left, z up: mirroring left-right negates a_y, and the axial gyro's w_x and w_z
IMU_MIRROR = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0], np.float32)
# camera 0 x right, y down, z forward: mirroring negates t_x, and the rotation vector's r_y and r_z
POSE_MIRROR = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
# the photometric augmentation's ranges: gain uniform in PHOTO_GAIN, log(gamma) uniform in +-PHOTO_LOG_GAMMA
PHOTO_GAIN = (0.7, 1.3)
PHOTO_LOG_GAMMA = 0.3
# the speed-balanced sample's histogram: bins of this width (m per frame interval) of a window's mean speed
SPEED_BIN = 0.25


def world_key(name: str, world: int) -> str:
    """The training data's key of sequence `name` in extra world `world` (world 0 keeps the plain name)."""
    return name if not world else f"{name}.w{int(world)}"


def imu_only(corruption: str) -> bool:
    """True when every part of a corruption string acts on the IMU alone (its images stay clean)."""
    from viobench.corruptions.compose import parse_corruption
    from viobench.corruptions.registry import get_corruption

    parts = parse_corruption(corruption)
    return bool(parts) and all(getattr(get_corruption(name).cls, "kind", None) == "imu" for name, _ in parts)


class TrainingData:
    """Windows of `seq_len` consecutive frame pairs from the training sequences, through the env.

    `window(name, k, corruption, seed)` -> dict images (L+1, h, w) uint8 (frames k-L .. k; `collate`
    makes them float32 in [0, 1]), imu (L, K, 6) float32, imu_mask (L, K) float32, target (L, 6) float64
    (gt relative poses: translation, rotation vector), valid (L+1,).

    `worlds` > 1 (embedded only) adds extra procedural worlds along the same poses (`world_key(name, w)`,
    `viobench.data.cache.world_root`): training windows come from every world, validation (`val_names`)
    from world 0 only."""

    def __init__(self, sequences: Iterable[str], size: tuple[int, int], seq_len: int = 1,
                 dataset: str = "embedded", root: str | None = None, cache: bool = True, worlds: int = 1):
        from viobench.data import open_sequence

        self.size, self.L = (int(size[0]), int(size[1])), int(seq_len)
        self.root = None if dataset == "embedded" else root
        if dataset == "kitti" and root is None:
            raise ValueError("--dataset kitti needs --root")
        if int(worlds) < 1:
            raise ValueError(f"worlds must be >= 1, got {worlds}")
        if int(worlds) > 1 and dataset != "embedded":
            raise ValueError(f"worlds={worlds}: extra rendered worlds exist only for the embedded dataset, "
                             "not for a KITTI root (use worlds=1)")
        sequences = list(sequences)
        self.val_names = sequences
        self.seqs = {n: open_sequence(n, root=self.root, progress=True) for n in sequences}
        for w in range(1, int(worlds)):
            self.seqs.update({world_key(n, w): open_sequence(n, progress=True, world=w) for n in sequences})
        for n, s in self.seqs.items():
            if s.poses is None:
                raise ValueError(f"training sequence {n} has no ground-truth poses")
        self._envs: dict = {}
        self.cache = cache
        self._frames: dict[tuple[str, int], np.ndarray] = {}  # clean resized frames
        self._steps: dict[tuple[str, int], tuple] = {}  # clean (imu, mask, target) of the interval ending at k
        self._imu_only: dict[str, bool] = {}

    def __len__(self) -> int:
        return len(self.seqs)

    def length(self, name: str) -> int:
        return len(self.seqs[name])

    def _env(self, name: str, corruption: str):
        from viobench.env import make_kitti_env

        key = (name, corruption)
        if key not in self._envs:
            self._envs[key] = make_kitti_env(self.seqs[name], corruption=corruption, reveal_ground_truth=True)
        return self._envs[key]

    def _read(self, name: str, k: int, L: int, corruption: str, seed: int) -> dict:
        env = self._env(name, corruption)
        obs, info = env.reset(seed=int(seed), options={"start": k - L, "stop": k + 1})
        imgs, valid, imu, mask, target = [resize_gray(obs["image"], self.size)], [int(obs["image_valid"])], [], [], []
        for _ in range(L):
            obs, _, _, _, info = env.step(np.zeros(6))
            imgs.append(resize_gray(obs["image"], self.size))
            valid.append(int(obs["image_valid"]))
            imu.append(np.asarray(obs["imu"], np.float32))
            mask.append(np.asarray(obs["imu_mask"], np.float32))
            target.append(np.asarray(info["gt_relative"], np.float64))
        return {"images": np.stack(imgs), "imu": np.stack(imu), "imu_mask": np.stack(mask),
                "target": np.stack(target), "valid": np.asarray(valid)}

    def _cached(self, name: str, k: int, L: int) -> bool:
        return (all((name, j) in self._frames for j in range(k - L, k + 1))
                and all((name, j) in self._steps for j in range(k - L + 1, k + 1)))

    def _store(self, name: str, k: int, L: int, w: dict, steps: bool = True) -> None:
        for i, j in enumerate(range(k - L, k + 1)):
            self._frames.setdefault((name, j), w["images"][i])
            if steps and i:
                self._steps.setdefault((name, j), (w["imu"][i - 1], w["imu_mask"][i - 1], w["target"][i - 1]))

    def window(self, name: str, k: int, corruption: str = "none", seed: int = 0, length: int | None = None) -> dict:
        L = self.L if length is None else int(length)
        k = int(k)
        if corruption == "none":
            if self.cache and self._cached(name, k, L):
                steps = [self._steps[(name, j)] for j in range(k - L + 1, k + 1)]
                return {"images": np.stack([self._frames[(name, j)] for j in range(k - L, k + 1)]),
                        "imu": np.stack([s[0] for s in steps]), "imu_mask": np.stack([s[1] for s in steps]),
                        "target": np.stack([s[2] for s in steps]), "valid": np.ones(L + 1, dtype=np.int64)}
            w = self._read(name, k, L, corruption, seed)
            if self.cache:
                self._store(name, k, L, w)
            return w
        w = self._read(name, k, L, corruption, seed)
        if self.cache:
            if corruption not in self._imu_only:
                self._imu_only[corruption] = imu_only(corruption)
            if self._imu_only[corruption]:  # its frames are the clean ones: keep them for clean windows
                self._store(name, k, L, w, steps=False)
        return w


def split_frames(n: int, val_fraction: float, seq_len: int, val_frames: int | None):
    """(training window ends, validation frame range) of a sequence of n frames: validation = the last
    ceil(val_fraction * n) frames (at most `val_frames` of them, from its start); a training window
    (frames k-L .. k) lies entirely before it."""
    n_val = max(2, int(math.ceil(val_fraction * n)))
    v0 = n - n_val
    v1 = n if val_frames is None else min(n, v0 + max(2, int(val_frames)))
    train_ends = np.arange(seq_len, v0)
    return train_ends, (v0, v1)


def training_index(data: TrainingData, recipe, seq_len: int, epoch: int = 0) -> list[tuple[str, int]]:
    """The list of (sequence, window end) trained on in `epoch` (the same every epoch unless `resample`)."""
    pools = {n: split_frames(data.length(n), recipe.val_fraction, seq_len, recipe.val_frames)[0] for n in data.seqs}
    total = sum(len(p) for p in pools.values())
    if total == 0:
        raise ValueError("no training pairs: the sequences are too short for the validation split")
    windows = None if recipe.pairs_per_epoch is None else max(1, math.ceil(recipe.pairs_per_epoch / seq_len))
    if windows is not None and windows < total and recipe.speed_balance:
        return _balanced_index(data, pools, windows, recipe, seq_len, epoch)
    out: list[tuple[str, int]] = []
    for n, pool in pools.items():
        if windows is None or windows >= total:
            pick = pool
        else:
            m = max(1, int(round(windows * len(pool) / total)))
            step = len(pool) / m
            phase = 0.0
            if recipe.resample:
                phase = np.random.default_rng([recipe.seed, epoch, sequence_id(n)]).random() * step
            pick = pool[np.minimum(len(pool) - 1, (phase + step * np.arange(m)).astype(int))]
        out += [(n, int(k)) for k in np.unique(pick)]
    return out


def window_speeds(poses: np.ndarray, ends: np.ndarray, seq_len: int) -> np.ndarray:
    """Each window's mean ground-truth speed, m per frame interval, over its `seq_len` intervals."""
    csum = trajectory_distances(np.asarray(poses))  # path length at each frame
    ends = np.asarray(ends, dtype=int)
    return (csum[ends] - csum[ends - seq_len]) / seq_len


def speed_weights(speeds: np.ndarray, balance: float) -> np.ndarray:
    """Sampling weights count(bin)^-balance over `SPEED_BIN` bins of the speeds: 0 keeps the split's speed
    distribution, 1 makes every occupied bin equally likely."""
    bins = np.floor(np.asarray(speeds) / SPEED_BIN).astype(int)
    _, inverse, counts = np.unique(bins, return_inverse=True, return_counts=True)
    return counts[inverse].astype(np.float64) ** -float(balance)


def _balanced_index(data: TrainingData, pools: dict, windows: int, recipe, seq_len: int,
                    epoch: int) -> list[tuple[str, int]]:
    """`windows` window ends drawn systematically (evenly spaced in cumulative weight, a seeded random phase
    each epoch) over every training window in order, weighted by `speed_weights`; a window whose weight
    exceeds the spacing can be drawn twice (its two copies get their own corruption and mirror draws)."""
    names = [n for n, p in pools.items() for _ in range(len(p))]
    ends = np.concatenate([p for p in pools.values()]).astype(int)
    speeds = np.concatenate([window_speeds(data.seqs[n].poses, p, seq_len) for n, p in pools.items()])
    cum = np.cumsum(speed_weights(speeds, recipe.speed_balance))
    step = cum[-1] / windows
    phase = np.random.default_rng([recipe.seed, epoch, 0x5EED]).random() * step if recipe.resample else 0.5 * step
    pick = np.minimum(np.searchsorted(cum, phase + step * np.arange(windows), side="right"), len(cum) - 1)
    return [(names[i], int(ends[i])) for i in pick]


def mirror(w: dict) -> dict:
    """The window seen in a left-right mirror: images flipped, IMU and target poses reflected to match."""
    return {**w, "images": np.ascontiguousarray(w["images"][..., ::-1]), "imu": w["imu"] * IMU_MIRROR,
            "target": w["target"] * POSE_MIRROR}


def photometric(w: dict, gain: float, gamma: float) -> dict:
    """The window under another exposure and tone curve: each pixel I -> 255 gain (I / 255)^gamma, rounded
    and clipped, the same curve on every frame of the window (brightness constancy holds within it)."""
    i = np.arange(256, dtype=np.float64)
    lut = np.clip(np.rint(gain * 255.0 ** (1.0 - gamma) * i ** gamma), 0, 255).astype(np.uint8)  # gamma 1: gain * I
    return {**w, "images": lut[w["images"]]}


def photometric_draws(rng: np.random.Generator, n: int, p: float) -> list[tuple[float, float] | None]:
    """Per window, (gain, gamma) with probability `p`, else None; draws nothing when p is 0."""
    if not p:
        return [None] * n
    on = rng.random(n) < p
    gains = rng.uniform(*PHOTO_GAIN, size=n)
    gammas = np.exp(rng.uniform(-PHOTO_LOG_GAMMA, PHOTO_LOG_GAMMA, size=n))
    return [(float(g), float(c)) if o else None for o, g, c in zip(on, gains, gammas)]


def collate(windows: list[dict]) -> dict[str, np.ndarray]:
    b = {k: np.stack([w[k] for w in windows]) for k in ("images", "imu", "imu_mask", "target")}
    b["images"] = b["images"].astype(np.float32) * (1.0 / 255.0)  # exactly prepare_image's values
    return b


class EpochBatches:
    """An epoch's batches in order, each built one batch ahead in a background thread (image decoding,
    corruptions and resizing release the GIL, so they overlap the optimiser step). `specs[b]` lists the
    (sequence, k, corruption, seed, mirrored[, (gain, gamma) or None]) of batch b. The batches do not
    depend on the timing."""

    def __init__(self, data: TrainingData, specs: list[list[tuple]], start: int = 0, prefetch: bool = True):
        self.data, self.specs, self.start = data, specs, start
        self.pool = ThreadPoolExecutor(1) if prefetch else None

    def _build(self, b: int) -> dict:
        ws = []
        for spec in self.specs[b]:
            name, k, corruption, seed, mirrored = spec[:5]
            w = self.data.window(name, k, corruption=corruption, seed=seed)
            if len(spec) > 5 and spec[5] is not None:
                w = photometric(w, *spec[5])
            ws.append(mirror(w) if mirrored else w)
        return collate(ws)

    def __iter__(self):
        n = len(self.specs)
        pending: Future | None = None
        try:
            for b in range(self.start, n):
                if self.pool is None:
                    batch = self._build(b)
                else:
                    batch = (pending or self.pool.submit(self._build, b)).result()
                    pending = self.pool.submit(self._build, b + 1) if b + 1 < n else None
                yield b, batch
        finally:
            if pending is not None:
                pending.cancel()
                try:
                    pending.result()
                except Exception:  # noqa: BLE001 (a cancelled or failed look-ahead is not this batch's error)
                    pass
            if self.pool is not None:
                self.pool.shutdown(wait=True)
