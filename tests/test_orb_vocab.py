"""The DBoW2 ORB vocabulary viobench builds for ORB-SLAM3: Hamming k-means, TF-IDF, the text format, the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from viobench import cli
from viobench.baselines import orb_vocab as V
from viobench.baselines import orb_vocab_build as B

MINI = Path(__file__).parent / "data" / "kitti_mini"
K, L = 5, 3
FEATURES = 400  # per frame: keeps the builds of this module to about a second each


@pytest.fixture(scope="module")
def per_image() -> list[np.ndarray]:
    """ORB descriptors of the 51 real frames of kitti_mini's sequence 06 (training data), one array per frame."""
    cfg = B.resolve_config("06", root=MINI, stride=1, n_features=FEATURES)
    out, stats = B.collect_descriptors(cfg)
    assert stats.frames == {"06": 51} and len(out) == 51
    return out


@pytest.fixture(scope="module")
def vocab_file(per_image, tmp_path_factory) -> Path:
    voc = V.build_vocabulary(per_image, K, L, seed=0)
    return voc.save_text(tmp_path_factory.mktemp("voc") / "voc.txt")


def _nodes(path: Path) -> tuple[list[str], list[tuple[int, int, list[int], float]]]:
    """(header tokens, (parent, is_leaf, bytes, weight) of nodes 1..n), read as ORB-SLAM3's loader does."""
    lines = path.read_text().split("\n")
    nodes = []
    for line in lines[1:]:
        tok = line.split()
        nodes.append((int(tok[0]), int(tok[1]), [int(v) for v in tok[2:34]], float(tok[34])))
    return lines[0].split(), nodes


def _bits(d: np.ndarray) -> np.ndarray:
    return np.unpackbits(np.asarray(d, np.uint8).reshape(-1, 32), axis=1)


def _descend(desc: np.ndarray, children: dict[int, list[int]], node_desc: dict[int, np.ndarray]) -> int:
    """The leaf node a descriptor reaches, by bit-by-bit Hamming distances (independent of the module)."""
    node, b = 0, _bits(desc)[0]
    while children.get(node):
        d = [int((_bits(node_desc[c])[0] != b).sum()) for c in children[node]]
        node = children[node][int(np.argmin(d))]
    return node


# ---------------------------------------------------------------------------------------------- Hamming space

def test_hamming_distances_match_opencv(per_image):
    rng = np.random.default_rng(3)
    a = np.concatenate([per_image[0][:40], rng.integers(0, 256, (20, 32), dtype=np.uint8)])
    b = np.concatenate([per_image[7][:15], np.zeros((1, 32), np.uint8), np.full((1, 32), 255, np.uint8)])
    oracle = np.array([[cv2.norm(x, y, cv2.NORM_HAMMING) for y in b] for x in a])
    assert np.array_equal(V.hamming_distances(a, b), oracle)


def test_popcount_lookup_table_fallback(per_image, monkeypatch):
    a, b = per_image[1][:30], per_image[2][:11]
    want = V.hamming_distances(a, b)
    monkeypatch.setattr(V, "_HAS_BITWISE_COUNT", False)  # numpy < 2 has no np.bitwise_count
    assert np.array_equal(V.hamming_distances(a, b), want)


def test_majority_vote_on_a_hand_made_set():
    d = np.zeros((3, 32), np.uint8)
    d[:, 0] = [0b1100_0001, 0b1000_0000, 0b0100_0001]  # bit 7: 2 of 3, bit 6: 2 of 3, bit 0: 2 of 3
    d[:, 1] = [0b0000_0001, 0, 0]  # 1 of 3: not set
    d[:, 31] = [0xFF, 0xFF, 0x0F]
    want = np.zeros(32, np.uint8)
    want[0], want[31] = 0b1100_0001, 0xFF
    assert np.array_equal(V.majority_vote(d), want)
    # an even split sets the bit (DBoW2's FORB::meanValue: at least ceil(n/2) members)
    two = np.stack([np.full(32, 0xF0, np.uint8), np.full(32, 0x3C, np.uint8)])
    assert np.array_equal(V.majority_vote(two), np.full(32, 0xFC, np.uint8))
    with pytest.raises(ValueError):
        V.majority_vote(np.zeros((0, 32), np.uint8))


@pytest.mark.parametrize("small", [True, False])
def test_group_majorities_match_one_group_at_a_time(per_image, monkeypatch, small):
    if not small:
        monkeypatch.setattr(V, "_SMALL_GROUPS", 0)  # the per-group path of big nodes
    d = np.concatenate(per_image[:3])
    labels = np.random.default_rng(0).integers(0, 7, len(d)) * 2  # labels with gaps
    present, centres = V._group_majority(d, labels)
    assert present.tolist() == sorted(set(labels.tolist()))
    for lab, c in zip(present, centres):
        assert np.array_equal(c, V.majority_vote(d[labels == lab]))


def test_kmeans_assigns_each_descriptor_to_its_nearest_centre(per_image):
    d = np.concatenate(per_image[:4])
    centres, labels = V._kmeans(d, 6, np.random.default_rng(1), iterations=50)
    dist = np.array([[cv2.norm(x, c, cv2.NORM_HAMMING) for c in centres] for x in d[:300]])
    assert np.array_equal(labels[:300], np.argmin(dist, axis=1))
    for j, c in enumerate(centres):  # converged: centres are their members' majority
        assert np.array_equal(c, V.majority_vote(d[labels == j]))


def test_kmeans_plus_plus_stops_at_the_distinct_descriptors():
    base = np.random.default_rng(2).integers(0, 256, (3, 32), dtype=np.uint8)
    d = base[np.arange(30) % 3]
    centres, labels = V._kmeans(d, 10, np.random.default_rng(0), iterations=10)
    assert len(centres) == 3 and sorted(map(bytes, centres)) == sorted(map(bytes, base))
    assert np.array_equal(centres[labels], d)


# ---------------------------------------------------------------------------------------------- the file

def test_text_file_is_what_orbslam3_reads(vocab_file):
    text = vocab_file.read_text()
    assert not text.endswith("\n"), "a trailing newline makes ORB-SLAM3's loader add an empty node"
    header, nodes = _nodes(vocab_file)
    assert header == [str(K), str(L), "0", "0"]
    voc = V.Vocabulary.load_text(vocab_file)
    assert len(text.split("\n")) == voc.n_nodes == len(nodes) + 1  # header + one line per non-root node
    children: dict[int, list[int]] = {}
    depth = {0: 0}
    for i, (parent, leaf, b, w) in enumerate(nodes, start=1):
        assert 0 <= parent < i, f"node {i}: parent {parent} is not written before it"
        assert leaf in (0, 1) and len(b) == 32 and all(0 <= v <= 255 for v in b)
        children.setdefault(parent, []).append(i)
        depth[i] = depth[parent] + 1
        assert depth[i] <= L
        if not leaf:
            assert w == 0.0
    for i, (_, leaf, _, _) in enumerate(nodes, start=1):
        assert bool(children.get(i)) != bool(leaf), f"node {i}: leaf={leaf} but {len(children.get(i, []))} children"
    assert children[0], "the root has children"
    assert 0.5 * K ** L < sum(leaf for _, leaf, _, _ in nodes) <= K ** L


def test_weights_are_tf_idf(vocab_file, per_image):
    _, nodes = _nodes(vocab_file)
    children: dict[int, list[int]] = {}
    node_desc = {i: np.array(b, np.uint8) for i, (_, _, b, _) in enumerate(nodes, start=1)}
    for i, (parent, _, _, _) in enumerate(nodes, start=1):
        children.setdefault(parent, []).append(i)
    hits: dict[int, int] = {}
    for desc in per_image:  # the word set of each image, by an independent descent
        for leaf in {_descend(x, children, node_desc) for x in desc}:
            hits[leaf] = hits.get(leaf, 0) + 1
    n = len(per_image)
    for i, (_, leaf, _, w) in enumerate(nodes, start=1):
        if leaf:
            want = math.log(n / hits[i]) if i in hits else 0.0
            assert w == pytest.approx(want, abs=1e-12), f"word node {i}"
    assert any(w > 0 for _, leaf, _, w in nodes if leaf)


def test_transform_matches_an_independent_descent(vocab_file, per_image):
    voc = V.Vocabulary.load_text(vocab_file)
    _, nodes = _nodes(vocab_file)
    children: dict[int, list[int]] = {}
    for i, (parent, _, _, _) in enumerate(nodes, start=1):
        children.setdefault(parent, []).append(i)
    node_desc = {i: np.array(b, np.uint8) for i, (_, _, b, _) in enumerate(nodes, start=1)}
    d = per_image[10][:150]
    words = voc.transform(d)
    assert np.array_equal(voc.word_nodes[words], [_descend(x, children, node_desc) for x in d])


def test_load_text_round_trips(vocab_file, tmp_path):
    voc = V.Vocabulary.load_text(vocab_file)
    again = voc.save_text(tmp_path / "again.txt")
    assert again.read_bytes() == vocab_file.read_bytes()
    back = V.Vocabulary.load_text(again)
    for name in ("parents", "descriptors", "is_leaf", "weights"):
        assert np.array_equal(getattr(back, name), getattr(voc, name))
    assert (back.k, back.L) == (K, L)


def test_load_text_names_the_bad_line(vocab_file, tmp_path):
    lines = vocab_file.read_text().split("\n")
    bad = tmp_path / "bad.txt"
    bad.write_text("\n".join(lines[:3] + ["7 0 1 2 3"] + lines[4:]))
    with pytest.raises(ValueError, match="line 4"):
        V.Vocabulary.load_text(bad)
    bad.write_text("\n".join(["25 3 0 0"] + lines[1:]))
    with pytest.raises(ValueError, match="line 1"):
        V.Vocabulary.load_text(bad)
    parts = lines[1].split()  # add a non-leaf without children under the root
    bad.write_text("\n".join(lines + [" ".join(["0", "0", *parts[2:34], "0"])]))
    with pytest.raises(ValueError, match="without children"):
        V.Vocabulary.load_text(bad)


def test_same_seed_same_bytes(per_image, vocab_file, tmp_path):
    again = V.build_vocabulary(per_image, K, L, seed=0).save_text(tmp_path / "again.txt")
    assert again.read_bytes() == vocab_file.read_bytes()
    other = V.build_vocabulary(per_image, K, L, seed=1)
    assert other.text() != vocab_file.read_text()


def test_small_clusters_make_one_leaf_per_distinct_descriptor():
    rng = np.random.default_rng(5)
    d = rng.integers(0, 256, (4, 32), dtype=np.uint8)
    voc = V.build_vocabulary([d, d[:2], d[:1]], k=8, L=4)  # 7 descriptors <= k: no k-means
    assert voc.n_nodes == 5 and voc.is_leaf[1:].all() and (voc.parents[1:] == 0).all()
    assert np.array_equal(voc.descriptors[1:], d)  # in first-seen order
    w = voc.weights[1:]
    assert w.tolist() == pytest.approx([0.0, math.log(3 / 2), math.log(3), math.log(3)])
    dup = V.build_vocabulary([np.repeat(d[:1], 50, axis=0)], k=5, L=4)
    assert dup.n_nodes == 2 and dup.is_leaf[1]  # all equal: one word, no chain down to level L


def test_max_descriptors_samples_the_clustering_not_the_weights(per_image):
    voc = V.build_vocabulary(per_image, K, L, seed=0, max_descriptors=2000)
    assert voc.image_hits.sum() == sum(len(np.unique(voc.transform(d))) for d in per_image)
    assert voc.n_words <= 2000


def test_no_descriptors_and_bad_ranges_are_refused():
    with pytest.raises(ValueError, match="no descriptors"):
        V.build_vocabulary([np.zeros((0, 32), np.uint8)], K, L)
    for k, levels in ((0, 3), (21, 3), (5, 0), (5, 11)):
        with pytest.raises(ValueError, match="ORB-SLAM3"):
            V.build_vocabulary([np.zeros((3, 32), np.uint8)], k, levels)
    with pytest.raises(ValueError, match="uint8"):
        V.build_vocabulary([np.zeros((3, 32), np.int32)], K, L)


def test_orb_falls_back_to_the_lower_fast_threshold():
    img = cv2.imread(str(MINI / "sequences" / "06" / "image_0" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    dull = (img // 8 + 100).astype(np.uint8)  # low contrast: few corners pass FAST threshold 20
    strict = V.orb_descriptors(dull, 1000, min_fast_threshold=20)
    relaxed = V.orb_descriptors(dull, 1000)
    assert len(strict) < V.MIN_FEATURE_FRACTION * 1000 < len(relaxed)
    assert relaxed.dtype == np.uint8 and relaxed.shape[1] == 32
    assert len(V.orb_descriptors(img, 1000)) == 1000


# ---------------------------------------------------------------------------------------------- frames and splits

@pytest.mark.parametrize("kw", [{"sequences": "04"}, {"sequences": "06,7"}, {"sequences": ["10"]},
                                {"split": "test"}, {"split": "all"}, {"sequences": "04", "root": MINI}])
def test_test_split_never_goes_into_a_vocabulary(kw):
    with pytest.raises(ValueError, match="test"):
        B.resolve_config(**kw)


def test_config_defaults_and_errors(tmp_path):
    cfg = B.default_config()
    assert cfg.sequences == ("00", "01", "02", "05", "06", "08", "09") and cfg.split == "train"
    assert (cfg.k, cfg.L, cfg.stride, cfg.root) == (10, 5, 20, None)
    plan = B._frame_plan(cfg)
    assert 800 <= sum(len(ks) for _, ks, _ in plan) <= 1200
    with pytest.raises(FileNotFoundError, match="no such directory"):
        B.resolve_config("06", root=tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="image_0"):
        B.resolve_config("00", root=MINI)
    with pytest.raises(ValueError, match="cannot be rendered"):
        B.resolve_config("03")
    with pytest.raises(ValueError, match="stride"):
        B.resolve_config("06", stride=0)


def test_embedded_frames_are_rendered_like_the_cache(monkeypatch):
    from viobench.data import cache, render, world

    calls = []

    class FakeRenderer:
        def __init__(self, w, K_, width, height):
            calls.append(("init", w, K_.shape, width, height))

        def render(self, pose):
            calls.append(("render", pose.copy()))
            return np.zeros((370, 1226), np.uint8)

    monkeypatch.setattr(render, "Renderer", FakeRenderer)
    monkeypatch.setattr(world, "build_world", lambda poses, seed: ("world", seed))
    monkeypatch.setattr(cache, "is_prepared", lambda root, name: False)
    cfg = B.resolve_config("06", stride=500)
    got = [(s, k) for s, k, _ in B.training_frames(cfg)]
    assert got == [("06", 0), ("06", 500), ("06", 1000)]
    poses, _, _ = cache._pose_and_calib("06")
    assert calls[0] == ("init", ("world", cache.WORLD_SEED + 6), (3, 3), 1226, 370)
    for (_, pose), k in zip(calls[1:], (0, 500, 1000)):
        assert np.array_equal(pose, poses[k])  # the left camera: no offset


def test_prepared_embedded_sequences_reuse_their_pngs(monkeypatch, tmp_path):
    from viobench.data import cache

    folder = tmp_path / "sequences" / "06" / "image_0"
    folder.mkdir(parents=True)
    for k in (0, 500, 1000):
        cv2.imwrite(str(folder / f"{k:06d}.png"), np.full((370, 1226), k // 10, np.uint8))
    monkeypatch.setattr(cache, "is_prepared", lambda root, name: Path(root) == tmp_path and name == "06")
    monkeypatch.setattr(cache, "default_root", lambda: tmp_path)
    stats = B.FrameStats()
    imgs = {k: img for _, k, img in B.training_frames(B.resolve_config("06", stride=500), stats)}
    assert sorted(imgs) == [0, 500, 1000] and imgs[500][0, 0] == 50
    assert (stats.rendered, stats.reused) == (0, 3)


# ---------------------------------------------------------------------------------------------- cache and CLI

def _mini_args(*extra: str) -> list[str]:
    return ["vocab", "build", "--root", str(MINI), "--sequences", "06", "--k", str(K), "--levels", str(L),
            "--stride", "2", "--features", "300", "--quiet", *extra]


def test_cli_writes_the_file_and_its_manifest(tmp_path, capsys):
    out = tmp_path / "v" / "mini.txt"
    assert cli.main(_mini_args("--out", str(out))) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and "words:" in printed and "descriptors:" in printed and "seconds:" in printed
    m = json.loads(out.with_suffix(".json").read_text())
    voc = V.Vocabulary.load_text(out)
    assert (m["k"], m["L"], m["seed"], m["split"], m["sequences"], m["stride"]) == (K, L, 0, None, ["06"], 2)
    assert m["frames"] == {"06": 26} and m["images"] == 26 and m["renderer"] is None
    assert m["words"] == voc.n_words and m["nodes"] == voc.n_nodes and m["descriptors"] > 0
    from viobench.data.cache import sha256_file

    assert m["sha256"] == sha256_file(out) and m["size_bytes"] == out.stat().st_size
    before = out.stat().st_mtime_ns
    assert cli.main(_mini_args("--out", str(out))) == 0  # current: reused
    assert "already built" in capsys.readouterr().out and out.stat().st_mtime_ns == before
    assert cli.main(["vocab", "info", str(out)]) == 0
    assert "sha256 matches" in capsys.readouterr().out
    out.write_text(out.read_text() + "\n")  # a trailing newline: no longer the manifest's file
    assert cli.main(["vocab", "info", str(out)]) == 1
    assert cli.main(_mini_args("--out", str(out))) == 0
    assert "already built" not in capsys.readouterr().out and not out.read_text().endswith("\n")


def test_cli_default_output_goes_to_the_cache(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VIOBENCH_CACHE", str(tmp_path / "cache"))
    assert cli.main(_mini_args()) == 0
    files = sorted(p.name for p in (tmp_path / "cache" / "vocab").iterdir() if not p.name.startswith("."))
    assert len(files) == 2 and files[0].endswith(".json") and files[1].endswith(".txt")
    assert files[1].startswith("orb-kitti-") and "-seq06-k5-L3-" in files[1]


@pytest.mark.parametrize("argv", [["--sequences", "07"], ["--split", "test"], ["--k", "21"], ["--levels", "11"],
                                  ["--root", "/nonexistent/kitti"], ["--stride", "0"], ["--out", "x.bin"]])
def test_cli_bad_input_exits_2(argv, capsys, tmp_path):
    base = ["vocab", "build", "--quiet"]
    if argv[0] in ("--k", "--levels", "--stride", "--out"):
        base += ["--root", str(MINI), "--sequences", "06"]
    if argv[0] == "--out":
        argv = ["--out", str(tmp_path / "x.bin")]
    assert cli.main(base + argv) == 2
    assert "viobench: error:" in capsys.readouterr().err


def test_default_vocabulary_builds_once_and_rebuilds_when_stale(tmp_path, monkeypatch):
    monkeypatch.setenv("VIOBENCH_CACHE", str(tmp_path))
    small = B.resolve_config("06", root=MINI, stride=5, k=4, L=2, n_features=200)
    monkeypatch.setattr(B, "default_config", lambda: small)
    with pytest.raises(FileNotFoundError, match="vocab build"):
        B.default_vocabulary(build=False)
    path = B.default_vocabulary(progress=False)
    assert path.parent == tmp_path / "vocab" and B.read_manifest(path)["words"] > 0
    assert B.default_vocabulary(build=False) == path
    m = B.read_manifest(path)
    m["builder"] = -1  # made by another builder version: stale
    path.with_suffix(".json").write_text(json.dumps(m))
    with pytest.raises(FileNotFoundError):
        B.default_vocabulary(build=False)
    assert B.default_vocabulary(progress=False) == path
    assert B.read_manifest(path)["builder"] == V.BUILDER_VERSION


def test_embedded_manifest_carries_the_renderer_version():
    from viobench.data import cache

    assert B.default_config().params()["renderer"] == cache._renderer_version()
