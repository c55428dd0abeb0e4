"""A DBoW2 ORB vocabulary for ORB-SLAM3, built locally from the training split (nothing is downloaded).

ORB-SLAM3 loads a DBoW2 vocabulary in text format. viobench builds its own from training frames only
(`viobench.data.embedded.SPLITS["train"]`; the test split 04, 07, 10 never goes into a vocabulary), so the
bag-of-words statistics fit the frames ORB-SLAM3 will see and no file is fetched from the net.

Features (`orb_descriptors`): OpenCV ORB with ORB-SLAM's settings (scale factor 1.2, 8 levels, FAST
threshold 20, falling back to 7 on an image where fewer than half of `n_features` keypoints are found;
ORB-SLAM3 falls back per grid cell, OpenCV per image). OpenCV's ORB uses the same 256-bit test pattern,
intensity-centroid orientation and Gaussian pre-blur as ORB-SLAM's extractor, so its descriptors live in
the same space; the spatial distribution differs (no quadtree), which matters little for a vocabulary.

Tree (`build_vocabulary`), as DBoW2's `HKmeansStep`, built level by level (node ids breadth first):
- a node with at most k descriptors gets one leaf child per *distinct* descriptor (DBoW2 makes one per
  descriptor, duplicates included, which only adds words no descriptor can reach);
- otherwise k-means in Hamming space: k-means++ seeding as DBoW2 does it (the first centre uniform, then
  each with probability proportional to D, the Hamming distance to the nearest centre; DBoW2 weighs by D
  where Arthur & Vassilvitskii use D^2; it stops early when every descriptor equals a centre), assignment
  to the nearest centre (the first on ties), centres as the bitwise majority vote of their members (a bit
  is set when at least ceil(n/2) members have it, DBoW2's `FORB::meanValue`), until the assignment no
  longer changes or `iterations` rounds have run (DBoW2 has no cap); empty clusters are dropped;
- a child whose descriptors are all equal, or at depth L, is a leaf (a word); every other node has at
  least one child (ORB-SLAM3's `transform` would loop forever on a childless non-leaf).

Weights (TF-IDF, DBoW2's `setNodeWeights`): idf_i = ln(N / n_i), N the number of training images (those
without descriptors included, as DBoW2 counts them) and n_i the number of images with at least one
descriptor quantised to word i by `Vocabulary.transform` (descending to the child of least Hamming
distance, the first on ties). A word no image reaches keeps weight 0, as in DBoW2. The clustering runs on
at most `max_descriptors` descriptors (a seeded sample); the weights count every descriptor of every image.

Text format (`Vocabulary.save_text`, read by ORB-SLAM3's `loadFromTextFile`): a line `k L 0 0` (scoring
L1_NORM = 0, weighting TF_IDF = 0), then one line per node but the root, in id order (1..n, each parent
before its children): `parent is_leaf d0 .. d31 weight`, the 32 descriptor bytes as decimal integers. The
loader reads `while (!f.eof()) getline(...)`, so a trailing newline would add an empty bogus node: the
file ends right after the last node's weight.

Building from frames, the cache and `default_vocabulary()`: `viobench.baselines.orb_vocab_build`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from viobench import atomic

__all__ = ["Vocabulary", "build_vocabulary", "hamming_distances", "majority_vote", "orb_descriptors",
           "set_tfidf_weights", "word_sets"]

DESCRIPTOR_BYTES = 32
K_RANGE = (1, 20)  # ORB-SLAM3's loader accepts 0 < k <= 20 ...
L_RANGE = (1, 10)  # ... and 1 <= L <= 10
SCORING_L1_NORM, WEIGHTING_TF_IDF = 0, 0
DEFAULT_K, DEFAULT_L, DEFAULT_SEED = 10, 5, 0
DEFAULT_FEATURES = 1000
DEFAULT_MAX_DESCRIPTORS = 300_000
DEFAULT_ITERATIONS = 10  # k-means rounds per node at most (DBoW2 iterates to convergence; most nodes converge sooner)
FAST_THRESHOLD, FAST_THRESHOLD_MIN = 20, 7  # ORB-SLAM's iniThFAST, minThFAST
MIN_FEATURE_FRACTION = 0.5  # below this fraction of n_features found, detect again with FAST_THRESHOLD_MIN
BUILDER_VERSION = 1  # the vocabulary built from given frames and parameters: bump when the algorithm changes
_CHUNK_BYTES = 1 << 24  # XOR temporaries of a distance computation are kept near this size
_SMALL_GROUPS = 8192  # up to this many descriptors, group majorities by one float32 matrix product (exact counts)

_HAS_BITWISE_COUNT = hasattr(np, "bitwise_count")  # numpy >= 2.0
_POPCOUNT8 = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


# ---------------------------------------------------------------------------------------------- Hamming space

def _popcount64(x: np.ndarray) -> np.ndarray:
    """Set bits of every uint64 of `x` (np.bitwise_count on numpy >= 2, else a byte lookup table)."""
    if _HAS_BITWISE_COUNT:
        return np.bitwise_count(x)
    x = np.ascontiguousarray(x)
    return _POPCOUNT8[x.view(np.uint8)].reshape(*x.shape, 8).sum(axis=-1, dtype=np.uint8)


def _as_descriptors(d: np.ndarray, what: str = "descriptors") -> np.ndarray:
    """`d` as a C-contiguous (N, 32) uint8 array, else ValueError."""
    d = np.asarray(d)
    if d.ndim != 2 or d.shape[1] != DESCRIPTOR_BYTES or d.dtype != np.uint8:
        raise ValueError(f"{what}: expected an (N, {DESCRIPTOR_BYTES}) uint8 array, got {d.shape} {d.dtype}")
    return np.ascontiguousarray(d)


def _pack(d: np.ndarray) -> np.ndarray:
    """(N, 32) uint8 descriptors as (N, 4) uint64 words."""
    return _as_descriptors(d).view(np.uint64)


def _distances_packed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) int32 Hamming distances between packed descriptors a (N, 4) and b (M, 4)."""
    n, m = len(a), len(b)
    out = np.empty((n, m), dtype=np.int32)
    step = max(1, _CHUNK_BYTES // max(1, m * 32))
    for s in range(0, n, step):
        c = _popcount64(a[s:s + step, None, :] ^ b[None, :, :])
        out[s:s + step] = c[..., 0].astype(np.int32) + c[..., 1] + c[..., 2] + c[..., 3]  # faster than sum(axis=2)
    return out


def hamming_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) Hamming distances between (N, 32) and (M, 32) uint8 ORB descriptors (XOR + popcount)."""
    return _distances_packed(_pack(a), _pack(b))


def _group_majority(d: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(labels present, sorted; their (G, 32) majority-vote centres) of descriptors `d` grouped by `labels`."""
    if len(d) <= _SMALL_GROUPS:  # one matrix product: one-hot groups x unpacked bits
        present, inv = np.unique(labels, return_inverse=True)
        onehot = np.zeros((len(present), len(d)), dtype=np.float32)
        onehot[inv, np.arange(len(d))] = 1.0
        ones = onehot @ np.unpackbits(d, axis=1).astype(np.float32)
        need = (onehot.sum(axis=1) + 1) // 2
        return present, np.packbits(ones >= need[:, None], axis=1)
    order = np.argsort(labels, kind="stable")
    present, starts = np.unique(labels[order], return_index=True)
    ends = np.append(starts[1:], len(d))
    ds = d[order]
    centres = np.zeros((len(present), DESCRIPTOR_BYTES), dtype=np.uint8)
    for g, (s, e) in enumerate(zip(starts, ends)):
        block, need = ds[s:e], (e - s + 1) // 2
        for bit in range(8):  # count bit `bit` of every byte over the group
            ones = ((block >> bit) & 1).sum(axis=0, dtype=np.int64)
            centres[g] |= (ones >= need).astype(np.uint8) << bit
    return present, centres


def majority_vote(descriptors: np.ndarray) -> np.ndarray:
    """The (32,) bitwise majority of descriptors: a bit is set when at least ceil(n/2) of them have it (DBoW2)."""
    d = _as_descriptors(descriptors)
    if not len(d):
        raise ValueError("majority_vote: no descriptors")
    return _group_majority(d, np.zeros(len(d), dtype=np.int64))[1][0]


# ---------------------------------------------------------------------------------------------- ORB features

def orb_descriptors(images: Sequence[np.ndarray] | np.ndarray, n_features: int = DEFAULT_FEATURES,
                    scale_factor: float = 1.2, n_levels: int = 8, fast_threshold: int = FAST_THRESHOLD,
                    min_fast_threshold: int = FAST_THRESHOLD_MIN) -> np.ndarray:
    """(N, 32) uint8 ORB descriptors of gray images, ORB-SLAM-like (see the module docstring)."""
    if isinstance(images, np.ndarray) and images.ndim == 2:
        images = [images]
    out = [_orb_one(img, n_features, scale_factor, n_levels, fast_threshold, min_fast_threshold) for img in images]
    return np.concatenate(out) if out else np.zeros((0, DESCRIPTOR_BYTES), np.uint8)


_ORB: dict[tuple, cv2.ORB] = {}


def _orb(n_features: int, scale_factor: float, n_levels: int, threshold: int) -> cv2.ORB:
    key = (n_features, scale_factor, n_levels, threshold)
    if key not in _ORB:
        _ORB[key] = cv2.ORB_create(nfeatures=n_features, scaleFactor=scale_factor, nlevels=n_levels, edgeThreshold=19,
                                   firstLevel=0, WTA_K=2, scoreType=cv2.ORB_HARRIS_SCORE, patchSize=31,
                                   fastThreshold=threshold)
    return _ORB[key]


def _orb_one(img: np.ndarray, n_features: int, scale_factor: float, n_levels: int, fast_threshold: int,
             min_fast_threshold: int) -> np.ndarray:
    """ORB descriptors of one gray image, detecting again with the lower FAST threshold when too few are found."""
    img = np.asarray(img)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        raise ValueError(f"orb_descriptors: expected uint8 gray images, got {img.dtype}")
    best = None
    for threshold in (fast_threshold, min_fast_threshold):
        _, d = _orb(n_features, scale_factor, n_levels, threshold).detectAndCompute(img, None)
        d = np.zeros((0, DESCRIPTOR_BYTES), np.uint8) if d is None else d
        if best is None or len(d) > len(best):
            best = d
        if len(d) >= MIN_FEATURE_FRACTION * n_features or threshold == min_fast_threshold:
            break
    return np.ascontiguousarray(best, dtype=np.uint8)


# ---------------------------------------------------------------------------------------------- vocabulary

@dataclass
class Vocabulary:
    """A DBoW2 vocabulary tree: node 0 is the root; parents[i] < i for every other node."""

    k: int
    L: int
    parents: np.ndarray  # (n,) int64, -1 for the root
    descriptors: np.ndarray  # (n, 32) uint8 (the root's is zeros and never written)
    is_leaf: np.ndarray  # (n,) bool
    weights: np.ndarray  # (n,) float64, 0 on non-leaves
    scoring: int = SCORING_L1_NORM
    weighting: int = WEIGHTING_TF_IDF
    image_hits: np.ndarray | None = field(default=None, repr=False, compare=False)  # n_i per word, when built here
    _table: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def n_nodes(self) -> int:
        """Nodes, the root included."""
        return len(self.parents)

    @property
    def word_nodes(self) -> np.ndarray:
        """The node id of each word, in word id order (leaves by node id, as ORB-SLAM3 numbers them)."""
        return np.flatnonzero(self.is_leaf)

    @property
    def n_words(self) -> int:
        """Words (leaves)."""
        return int(self.is_leaf.sum())

    def children_table(self) -> np.ndarray:
        """(n, max children) node ids of each node's children in id order, -1 padded."""
        if self._table is None:
            child = np.arange(1, self.n_nodes)
            par = self.parents[1:]
            order = np.argsort(par, kind="stable")
            counts = np.bincount(par, minlength=self.n_nodes)
            width = max(1, int(counts.max()) if len(counts) else 1)
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            rank = np.arange(len(order)) - starts[par[order]]
            table = np.full((self.n_nodes, width), -1, dtype=np.int64)
            table[par[order], rank] = child[order]
            self._table = table
        return self._table

    def validate(self) -> None:
        """ValueError unless the tree is one ORB-SLAM3 can use (parents first, non-leaves with children)."""
        n = self.n_nodes
        if not (K_RANGE[0] <= self.k <= K_RANGE[1] and L_RANGE[0] <= self.L <= L_RANGE[1]):
            raise ValueError(f"k={self.k}, L={self.L}: ORB-SLAM3 accepts 0 < k <= 20 and 1 <= L <= 10")
        if n < 2 or self.parents[0] != -1 or np.any(self.parents[1:] < 0) or \
                np.any(self.parents[1:] >= np.arange(1, n)):
            raise ValueError("vocabulary: every node but the root needs a parent with a smaller id")
        has_children = np.bincount(self.parents[1:], minlength=n) > 0
        if self.is_leaf[0] or np.any(~self.is_leaf & ~has_children):
            bad = np.flatnonzero(~self.is_leaf & ~has_children)
            raise ValueError(f"vocabulary: non-leaf node(s) without children, e.g. {bad[:5].tolist()} "
                             "(ORB-SLAM3 would loop forever)")
        if np.any(self.is_leaf & has_children):
            raise ValueError("vocabulary: a leaf node has children")

    def transform(self, descriptors: np.ndarray) -> np.ndarray:
        """The word id of each (N, 32) descriptor: descend to the child of least Hamming distance (the first on ties)."""
        packed = _pack(descriptors)
        table = self.children_table()
        nodes = self.descriptors.view(np.uint64)
        cur = np.zeros(len(packed), dtype=np.int64)
        width = table.shape[1]
        step = max(1, _CHUNK_BYTES // (width * 32))
        while True:
            todo = np.flatnonzero(~self.is_leaf[cur])
            if not len(todo):
                break
            for s in range(0, len(todo), step):
                idx = todo[s:s + step]
                ch = table[cur[idx]]
                valid = ch >= 0
                c = _popcount64(packed[idx, None, :] ^ nodes[np.where(valid, ch, 0)])
                d = c[..., 0].astype(np.int32) + c[..., 1] + c[..., 2] + c[..., 3]
                d[~valid] = np.iinfo(np.int32).max
                cur[idx] = ch[np.arange(len(idx)), np.argmin(d, axis=1)]
        word_of_node = np.cumsum(self.is_leaf) - 1
        return word_of_node[cur]

    def text(self) -> str:
        """The DBoW2 text format (see the module docstring), without a trailing newline."""
        lines = [f"{self.k} {self.L} {self.scoring} {self.weighting}"]
        for i in range(1, self.n_nodes):
            w = float(self.weights[i]) if self.is_leaf[i] else 0.0
            lines.append(f"{int(self.parents[i])} {int(self.is_leaf[i])} "
                         f"{' '.join(map(str, self.descriptors[i].tolist()))} {'0' if w == 0 else repr(w)}")
        return "\n".join(lines)

    def save_text(self, path: str | Path) -> Path:
        """Write the text format atomically (temporary file, then rename); no trailing newline."""
        self.validate()
        return atomic.write_text(path, self.text())

    @classmethod
    def load_text(cls, path: str | Path) -> "Vocabulary":
        """Read a DBoW2 text vocabulary (blank lines at the end are ignored); DataError naming the line otherwise."""
        from viobench.data.errors import DataError

        lines = Path(path).read_text().split("\n")
        while lines and not lines[-1].strip():
            lines.pop()
        if not lines:
            raise DataError(path, "empty file", expected="a DBoW2 text vocabulary")
        head = lines[0].split()
        try:
            k, L, scoring, weighting = (int(v) for v in head)
        except ValueError:
            raise DataError(path, f"header {lines[0]!r}", line=1, expected="'k L scoring weighting' (4 integers)")
        if not (K_RANGE[0] <= k <= K_RANGE[1] and L_RANGE[0] <= L <= L_RANGE[1]):
            raise DataError(path, f"k={k}, L={L}", line=1, expected="0 < k <= 20 and 1 <= L <= 10")
        n = len(lines)
        parents = np.full(n, -1, dtype=np.int64)
        desc = np.zeros((n, DESCRIPTOR_BYTES), dtype=np.uint8)
        leaf = np.zeros(n, dtype=bool)
        weights = np.zeros(n, dtype=np.float64)
        for i in range(1, n):
            tok = lines[i].split()
            try:
                if len(tok) != DESCRIPTOR_BYTES + 3:
                    raise ValueError
                p, f = int(tok[0]), int(tok[1])
                b = [int(v) for v in tok[2:2 + DESCRIPTOR_BYTES]]
                w = float(tok[-1])
                if not (0 <= p < i) or f not in (0, 1) or min(b) < 0 or max(b) > 255:
                    raise ValueError
            except ValueError:
                raise DataError(path, f"node {i}: {lines[i][:80]!r}", line=i + 1,
                                expected=f"'parent is_leaf d0..d31 weight' with 0 <= parent < {i} and bytes 0..255")
            parents[i], leaf[i], weights[i] = p, bool(f), w
            desc[i] = b
        voc = cls(k, L, parents, desc, leaf, weights, scoring, weighting)
        try:
            voc.validate()
        except ValueError as e:
            raise DataError(path, str(e)) from e
        return voc


def _kmeans(d: np.ndarray, k: int, rng: np.random.Generator, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """(centres (C, 32), labels (N,) in 0..C-1) of Hamming k-means on descriptors `d`, C <= k (module docstring)."""
    packed = d.view(np.uint64)
    n = len(d)
    # k-means++ as DBoW2's initiateClustersKMpp: probability proportional to the distance D
    chosen = [int(rng.integers(n))]
    min_d = _distances_packed(packed, packed[chosen[-1]][None])[:, 0].astype(np.int64)
    while len(chosen) < k:
        total = int(min_d.sum())
        if total == 0:  # every descriptor equals a centre: fewer clusters
            break
        cut = 0.0
        while cut == 0.0:
            cut = rng.uniform(0.0, total)
        i = min(int(np.searchsorted(np.cumsum(min_d), cut, side="left")), n - 1)
        chosen.append(i)
        np.minimum(min_d, _distances_packed(packed, packed[i][None])[:, 0], out=min_d)
    centres = d[chosen]
    labels = np.argmin(_distances_packed(packed, centres.view(np.uint64)), axis=1)
    for _ in range(iterations):
        _, centres = _group_majority(d, labels)  # empty clusters drop out here
        new = np.argmin(_distances_packed(packed, centres.view(np.uint64)), axis=1)
        if np.array_equal(new, labels):
            return centres, labels
        labels = new
    present, centres = _group_majority(d, labels)  # not converged: centres = majorities of the last groups
    return centres, np.searchsorted(present, labels)


def build_vocabulary(descriptors_per_image: Sequence[np.ndarray], k: int = DEFAULT_K, L: int = DEFAULT_L,
                     seed: int = DEFAULT_SEED, iterations: int = DEFAULT_ITERATIONS,
                     max_descriptors: int | None = None, progress: bool = False) -> Vocabulary:
    """Hierarchical Hamming k-means (DBoW2) over the images' descriptors, with TF-IDF word weights."""
    from tqdm import tqdm

    _check_kl(k, L)
    if iterations < 1:
        raise ValueError(f"iterations={iterations}: at least 1")
    per_image = [_as_descriptors(d, f"descriptors of image {i}") for i, d in enumerate(descriptors_per_image)]
    pool = np.concatenate(per_image) if per_image else np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    if not len(pool):
        raise ValueError("no descriptors to build a vocabulary from (no images, or no ORB features found)")
    rng = np.random.default_rng(seed)
    if max_descriptors and len(pool) > max_descriptors:
        pool = pool[np.sort(rng.choice(len(pool), size=max_descriptors, replace=False))]
    parents, descs, leaf = [-1], [np.zeros(DESCRIPTOR_BYTES, np.uint8)], [False]
    frontier = [(0, np.arange(len(pool)))]
    for depth in range(L):
        nxt = []
        for node, idx in tqdm(frontier, desc=f"k-means level {depth + 1}/{L}", unit="node",
                              disable=not progress):
            d = pool[idx]
            if len(d) <= k:
                _, first = np.unique(d, axis=0, return_index=True)
                groups = [(d[i], None) for i in np.sort(first)]
            else:
                centres, labels = _kmeans(d, k, rng, iterations)
                order = np.argsort(labels, kind="stable")
                bounds = np.searchsorted(labels[order], np.arange(len(centres) + 1))
                groups = [(centres[c], idx[order[bounds[c]:bounds[c + 1]]]) for c in range(len(centres))]
            for centre, members in groups:
                child = len(parents)
                parents.append(node)
                descs.append(centre)
                split = members is not None and depth + 1 < L and len(members) > 1 and \
                    np.any(pool[members] != pool[members[0]])
                leaf.append(not split)
                if split:
                    nxt.append((child, members))
        frontier = nxt
        if not frontier:
            break
    voc = Vocabulary(k, L, np.array(parents, dtype=np.int64), np.array(descs, dtype=np.uint8),
                     np.array(leaf, dtype=bool), np.zeros(len(parents)))
    voc.image_hits = set_tfidf_weights(voc, per_image)
    voc.validate()
    return voc


def word_sets(voc: Vocabulary, descriptors_per_image: Sequence[np.ndarray]) -> list[np.ndarray]:
    """The distinct word ids each image's descriptors quantise to."""
    return [np.unique(voc.transform(d)) if len(d) else np.zeros(0, np.int64) for d in descriptors_per_image]


def set_tfidf_weights(voc: Vocabulary, descriptors_per_image: Sequence[np.ndarray]) -> np.ndarray:
    """Set leaf weights idf = ln(N / n_i) (0 where n_i = 0), as DBoW2's TF_IDF; returns n_i per word."""
    n_images = len(descriptors_per_image)
    hits = np.zeros(voc.n_words, dtype=np.int64)
    for words in word_sets(voc, descriptors_per_image):
        hits[words] += 1
    idf = np.zeros(voc.n_words)
    seen = hits > 0
    idf[seen] = np.log(n_images / hits[seen])
    voc.weights = np.zeros(voc.n_nodes)
    voc.weights[voc.word_nodes] = idf
    return hits


def _check_kl(k: int, L: int) -> None:
    if not K_RANGE[0] <= k <= K_RANGE[1]:
        raise ValueError(f"k={k}: ORB-SLAM3's vocabulary loader accepts 0 < k <= 20")
    if not L_RANGE[0] <= L <= L_RANGE[1]:
        raise ValueError(f"L={L} levels: ORB-SLAM3's vocabulary loader accepts 1 <= L <= 10")
