"""The learned peers: deepvo, selectfusion-soft / -hard (networks, masks, runtime through the runner)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from viobench.baselines import training as T
from viobench.baselines.learned_peers import PeerConfig, build_peer
from viobench.baselines.proposed_model import MultiscaleCNN

from viobench.runner import make_cells, run_cell

MINI = Path(__file__).parent / "data" / "kitti_mini"
TINY = {"image_height": 32, "image_width": 96}


def _inputs(B=2, L=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(B, L + 1, 32, 96, generator=g), torch.randn(B, L, 11, 6, generator=g),
            torch.ones(B, L, 11))


@pytest.mark.parametrize("name", ["deepvo", "selectfusion-soft", "selectfusion-hard"])
def test_shapes_and_shared_encoder(name):
    net = build_peer(PeerConfig.for_model(name, **TINY))
    assert isinstance(net.visual, MultiscaleCNN)  # the proposed model's visual encoder, reused
    out = net(*_inputs())
    assert out["translation"].shape == (2, 3, 3) and out["rotation"].shape == (2, 3, 3)


def test_masks():
    x = _inputs()
    soft = build_peer(PeerConfig.for_model("selectfusion-soft", **TINY)).eval()
    a = torch.randn(4, 512)
    m = soft.mask(a)
    assert ((m > 0) & (m < 1)).all()
    hard = build_peer(PeerConfig.for_model("selectfusion-hard", **TINY))
    hard.train()
    mh = hard.mask(a)
    assert set(mh.unique().tolist()) <= {0.0, 1.0}
    out = hard(*x)
    out["translation"].sum().backward()  # straight-through: the mask logits get a gradient
    assert hard.mask_logits.weight.grad is not None and hard.mask_logits.weight.grad.abs().sum() > 0
    assert hard.anneal(10 ** 6) == pytest.approx(hard.config.tau_min)
    hard.eval()
    assert set(hard.mask(a).unique().tolist()) <= {0.0, 1.0}


def test_config_checks():
    with pytest.raises(ValueError, match="does not fit"):
        PeerConfig(kind="selectfusion", mask="none")
    with pytest.raises(ValueError, match="contradict|needs kind"):
        T.make_config("deepvo", {"kind": "selectfusion", "mask": "soft"})


@pytest.mark.parametrize("name", ["deepvo", "selectfusion-soft"])
def test_runtime_through_run_cell(name, tmp_path):
    torch.manual_seed(0)
    path = T.save_weights(T.build_network(name, TINY), tmp_path / f"{name}.pt", name)
    cell = make_cells([name], sequences=["06"], dataset="kitti", root=str(MINI), model_config={"weights": str(path)},
                      frames=(0, 12), progress=False)[0]
    rec = run_cell(cell)
    assert rec.ok, rec.status
    assert np.isfinite(rec.metrics["ate_trans_m"]) and rec.metrics["nees_mean"] is None  # no covariance


def test_peer_training_step_lowers_loss(tmp_path, monkeypatch):
    monkeypatch.setenv("VIOBENCH_WEIGHTS", str(tmp_path / "w"))
    r = T.Recipe(name="tiny", epochs=4, batch_size=4, lr=1e-3, pairs_per_epoch=4, val_frames=None, sequences=("06",))
    s = T.train("selectfusion-soft", r, tmp_path / "run", dataset="kitti", root=str(MINI), config={**TINY, "seq_len": 2},
                progress=False, install=False)
    losses = [h["train"]["total"] for h in s["history"]]
    assert losses[-1] < losses[0], losses
