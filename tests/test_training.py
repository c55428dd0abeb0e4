"""Training pipeline on tests/data/kitti_mini (real KITTI 06 frames): loss goes down, checkpoints round-trip,
corrupt / mismatched files fail clearly, resume continues, untrained models name their training command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from viobench.baselines import learned as L
from viobench.baselines import training as T

MINI = Path(__file__).parent / "data" / "kitti_mini"
TINY = {"image_height": 32, "image_width": 96}


def tiny_recipe(**kw) -> T.Recipe:
    base = dict(name="tiny", epochs=2, batch_size=4, lr=1e-3, pairs_per_epoch=8, val_frames=None,
                sequences=("06",), checkpoint_every=1000)
    return T.Recipe(**{**base, **kw})


def tiny_train(model, out, **kw):
    recipe = kw.pop("recipe", tiny_recipe())
    return T.train(model, recipe, out, dataset="kitti", root=str(MINI), config=TINY, progress=False,
                   install=False, **kw)


@pytest.fixture(autouse=True)
def _isolated_weights(tmp_path, monkeypatch):
    monkeypatch.setenv("VIOBENCH_WEIGHTS", str(tmp_path / "weights"))
    monkeypatch.setattr(L, "PACKAGE_WEIGHTS", tmp_path / "no-package-weights")


def test_split_keeps_validation_apart():
    ends, (v0, v1) = T.split_frames(51, 0.1, 1, None)
    assert (v0, v1) == (45, 51) and ends.max() < v0 and ends.min() == 1
    ends3, _ = T.split_frames(51, 0.1, 3, 4)
    assert ends3.min() == 3
    data = T.TrainingData(["06"], (96, 32), 1, dataset="kitti", root=str(MINI))
    idx = T.training_index(data, tiny_recipe(), 1)
    assert idx == T.training_index(data, tiny_recipe(), 1)  # fixed subsample
    assert len(idx) == 8 and all(k < v0 for _, k in idx)
    w = data.window("06", idx[0][1])
    assert w["images"].shape == (2, 32, 96) and w["images"].dtype == np.uint8
    assert w["imu"].shape == (1, 11, 6) and np.linalg.norm(w["target"][0, :3]) > 0.1  # the car moves


def test_resampling_moves_the_subsample_each_epoch():
    data = T.TrainingData(["06"], (96, 32), 1, dataset="kitti", root=str(MINI))
    _, (v0, _) = T.split_frames(51, 0.1, 1, None)
    r = tiny_recipe(pairs_per_epoch=10)
    e0, e1 = T.training_index(data, r, 1, 0), T.training_index(data, r, 1, 1)
    assert e0 != e1 and len(e0) == len(e1) == 10 and all(1 <= k < v0 for _, k in e0 + e1)
    assert e1 == T.training_index(data, r, 1, 1)  # seeded
    fixed = r.replace(resample=False)
    assert T.training_index(data, fixed, 1, 0) == T.training_index(data, fixed, 1, 3)
    # pairs, not windows: a model reading windows of 3 pairs gets a third as many windows
    assert len(T.training_index(data, r, 3, 0)) == 4
    with pytest.raises(ValueError, match="keep"):
        tiny_recipe(keep="first")


def test_keep_best_ships_the_best_validation_epoch(tmp_path):
    s = tiny_train("proposed-vision-only", tmp_path / "run", recipe=tiny_recipe(epochs=3))
    rpe = [h["val"]["mean"]["rpe_trans_m"] for h in s["history"]]
    best = int(np.argmin(rpe)) + 1
    assert [h["best"] for h in s["history"]] == [r == min(rpe[:i + 1]) for i, r in enumerate(rpe)]
    net, meta = T.load_weights(s["weights"], "proposed-vision-only")
    assert meta["epoch"] == best and meta["metrics"]["mean"]["rpe_trans_m"] == min(rpe)
    saved = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    assert all(torch.equal(v, saved[k]) for k, v in net.state_dict().items())


def test_test_split_is_refused(tmp_path):
    with pytest.raises(ValueError, match="test"):
        T.train("proposed", tiny_recipe(sequences=("06", "07")), tmp_path, dataset="kitti", root=str(MINI),
                config=TINY, progress=False, install=False)


def test_tiny_training_lowers_loss(tmp_path):
    s = tiny_train("proposed", tmp_path / "run", recipe=tiny_recipe(epochs=5))
    losses = [h["train"]["total"] for h in s["history"]]
    assert s["finished"] and len(losses) == 5
    assert losses[-1] < losses[0], losses
    val = s["history"][-1]["val"]["mean"]
    assert np.isfinite(val["ate_trans_m"]) and np.isfinite(val["rpe_trans_m"])
    _, meta = T.load_weights(s["weights"], "proposed")
    assert meta["recipe"]["name"] == "tiny" and meta["config"]["image_height"] == 32
    assert (tmp_path / "run" / "metrics.json").is_file()
    # the log's first line states what the run trains on, the world count included
    assert "epochs, 1 world(s), batch" in (tmp_path / "run" / "train_log.txt").read_text().splitlines()[0]


def _saved(tmp_path, model="proposed-vision-only"):
    torch.manual_seed(0)
    net = T.build_network(model, TINY)
    path = T.save_weights(net, tmp_path / f"{model}.pt", model, {"name": "test"})
    return net, path


def test_checkpoint_round_trip_and_clear_errors(tmp_path):
    net, path = _saved(tmp_path)
    net2, meta = T.load_weights(path, "proposed-vision-only", config=TINY)
    for k, v in net.state_dict().items():
        assert torch.equal(v, net2.state_dict()[k]), k
    # fp16 export loads back into a float32 network
    p16 = T.export_fp16(path, tmp_path / "half" / "proposed-vision-only.pt")
    n16, m16 = T.load_weights(p16)
    assert m16["dtype"] == "float16" and next(n16.parameters()).dtype == torch.float32
    # mismatched config / model name
    with pytest.raises(T.CheckpointError, match=r"config mismatch.*feature_dim"):
        T.load_weights(path, config={**TINY, "feature_dim": 128})
    with pytest.raises(T.CheckpointError, match="not 'proposed'"):
        T.load_weights(path, "proposed")
    # corrupt bytes: checksum
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    bad = tmp_path / "bad" / "proposed-vision-only.pt"
    bad.parent.mkdir()
    bad.write_bytes(bytes(raw))
    (bad.with_suffix(".json")).write_text(path.with_suffix(".json").read_text())
    with pytest.raises(T.CheckpointError, match=r"bad.*checksum mismatch"):
        T.load_weights(bad)
    # unreadable torch file with a matching checksum
    bad.write_bytes(b"not a torch file")
    meta = json.loads(path.with_suffix(".json").read_text())
    meta["sha256"] = T._sha256(bad)
    bad.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(T.CheckpointError, match="cannot be read as a weights-only torch file"):
        T.load_weights(bad)
    # a config in the sidecar that the tensors do not fit
    bad.write_bytes(path.read_bytes())
    meta = json.loads(path.with_suffix(".json").read_text())
    meta["config"]["feature_dim"] = 64
    bad.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(T.CheckpointError, match="do not fit the network.*shape mismatch"):
        T.load_weights(bad)
    # broken / missing sidecar
    bad.with_suffix(".json").write_text("{not json")
    with pytest.raises(T.CheckpointError, match="not valid JSON"):
        T.load_weights(bad)
    bad.with_suffix(".json").unlink()
    with pytest.raises(T.CheckpointError, match="sidecar .* is missing"):
        T.load_weights(bad)


def test_resume_continues_from_saved_step(tmp_path):
    out = tmp_path / "run"
    r = tiny_recipe(epochs=2, checkpoint_every=1)
    s1 = tiny_train("proposed-standard-fusion", out, recipe=r, max_steps=3)
    assert not s1["finished"] and s1["step"] == 3 and s1["weights"] is None
    meta = json.loads((out / "checkpoint.json").read_text())
    assert (meta["step"], meta["epoch"], meta["batch_in_epoch"]) == (3, 1, 1)
    with pytest.raises(T.CheckpointError, match="recipe mismatch.*lr"):
        tiny_train("proposed-standard-fusion", out, recipe=r.replace(lr=0.5), resume=True)
    with pytest.raises(T.CheckpointError, match="config mismatch"):
        T.train("proposed-standard-fusion", r, out, dataset="kitti", root=str(MINI), resume=True,
                config={"image_height": 40, "image_width": 96}, progress=False, install=False)
    s2 = tiny_train("proposed-standard-fusion", out, recipe=r, resume=True)
    assert s2["finished"] and s2["step"] == 4 and [h["epoch"] for h in s2["history"]] == [1, 2]
    # the history's seconds count the first process's training time too
    assert meta["seconds"] >= s2["history"][0]["seconds"] > 0 and s2["history"][1]["seconds"] > meta["seconds"]
    # a corrupted checkpoint is refused clearly
    (out / "checkpoint.pt").write_bytes(b"garbage")
    with pytest.raises(T.CheckpointError, match="checkpoint.pt: checksum mismatch"):
        tiny_train("proposed-standard-fusion", out, recipe=r, resume=True)


def test_untrained_model_names_the_training_command(tmp_path):
    with pytest.raises(T.WeightsNotFound, match=r"not trained.*viobench train --model deepvo"):
        T.find_weights("deepvo")
    assert "viobench train --model proposed" in T.preflight(["proposed", "stereo-vo"])[0]
    _, path = _saved(tmp_path / "w", "deepvo")
    assert T.find_weights("deepvo", path) == path
    T.install_weights(path, "deepvo")
    assert T.find_weights("deepvo") == tmp_path / "weights" / "deepvo.pt"


def test_train_cli_on_a_real_kitti_root_end_to_end(tmp_path, capsys):
    """`viobench train --dataset kitti --root R` on the 51 real frames: weights out, and they run."""
    from viobench.cli import main

    from viobench.runner import make_cells, run_cell

    out = tmp_path / "run"
    assert main(["train", "--model", "proposed", "--dataset", "kitti", "--root", str(MINI), "--sequences", "06",
                 "--epochs", "1", "--out", str(out), "--no-install", "--quiet"]) == 0
    assert "weights:" in capsys.readouterr().out and (out / "proposed.pt").is_file()
    cell = make_cells(["proposed"], ["none"], sequences=["06"], dataset="kitti", root=str(MINI),
                      raw_root=str(MINI.parent / "raw"), model_config={"weights": str(out / "proposed.pt"),
                                                                       "mc_samples": 2},
                      frames=(0, 10), progress=False)[0]
    rec = run_cell(cell, isolation="none")
    assert rec.ok, rec.status
    assert main(["train", "--model", "proposed", "--dataset", "kitti", "--root", str(MINI), "--sequences", "04",
                 "--out", str(tmp_path / "x"), "--no-install", "--quiet"]) == 2
    assert "test split" in capsys.readouterr().err  # never trained on
    assert main(["train", "--model", "proposed", "--dataset", "kitti", "--root", str(MINI), "--sequences", "06",
                 "--max-steps", "0", "--out", str(tmp_path / "y"), "--no-install", "--quiet"]) == 2


def test_train_cli_image_size_sets_the_networks_resolution(tmp_path, capsys):
    """`--image-size HxW` reaches the network's config (the runtime model resizes to it); bad input says so."""
    import json

    from viobench.cli import main

    out = tmp_path / "run"
    base = ["train", "--model", "proposed", "--dataset", "kitti", "--root", str(MINI), "--sequences", "06",
            "--no-install", "--quiet", "--out", str(out)]
    assert main(base + ["--image-size", "48x160", "--max-steps", "1"]) == 0
    meta = json.loads((out / "checkpoint.json").read_text())
    assert (meta["config"]["image_height"], meta["config"]["image_width"]) == (48, 160)
    assert (meta["recipe"]["image_height"], meta["recipe"]["image_width"]) == (48, 160)
    capsys.readouterr()
    for bad in ("48", "48x16", "ax160"):
        assert main(base + ["--image-size", bad, "--max-steps", "1"]) == 2
        assert "--image-size" in capsys.readouterr().err


def test_weight_average_is_the_ema_of_the_steps_and_resumes(tmp_path):
    """`ema` ships d E + (1 - d) W over the optimiser steps (checked against the formula over the raw weights
    of each step, read from per-step resumes) and leaves the raw training trajectory as it was."""
    d, n = 0.6, 4
    r = tiny_recipe(epochs=1, pairs_per_epoch=16, checkpoint_every=1, keep="last", ema=d)
    out = tmp_path / "ema"
    raws = []
    for k in range(1, n + 1):
        s = tiny_train("proposed", out, recipe=r, max_steps=k, resume=k > 1, threads=1)
        raws.append({q: v.clone() for q, v in T._torch_load(out / "checkpoint.pt")["model"].items()})
    assert s["finished"] and s["step"] == n
    expect = dict(raws[0])
    for w in raws[1:]:
        expect = {q: d * expect[q] + (1 - d) * w[q] if w[q].is_floating_point() else w[q] for q in w}
    shipped, meta = T.load_weights(s["weights"], "proposed", config=TINY)
    got = shipped.state_dict()
    floats = [q for q, v in expect.items() if v.is_floating_point() and q != "fusion.gate.temperature"]
    for q in floats:
        assert torch.allclose(got[q], expect[q], atol=1e-6), q
    assert meta["recipe"]["ema"] == d
    assert any(not torch.allclose(got[q], raws[-1][q]) for q in floats)  # the average is not the last step
    # the gate temperature is the schedule's at the last step, not an average of it
    assert float(got["fusion.gate.temperature"]) == pytest.approx(float(raws[-1]["fusion.gate.temperature"]))
    # averaging reads the weights only: the raw trajectory equals a run without it
    plain = tiny_train("proposed", tmp_path / "plain", recipe=r.replace(ema=0.0), threads=1)
    assert plain["finished"] and "ema" not in T.load_weights(plain["weights"], "proposed", config=TINY)[1]["recipe"]
    raw_plain = T._torch_load(tmp_path / "plain" / "checkpoint.pt")["model"]
    for q in floats:
        assert torch.allclose(raw_plain[q], raws[-1][q], atol=1e-6), q
    with pytest.raises(ValueError, match="ema is a decay"):
        T.Recipe(ema=1.0)
