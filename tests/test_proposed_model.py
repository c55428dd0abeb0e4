"""The proposed model's parts (baselines/proposed_*.py): shapes, gate, loss, uncertainty, variants."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from scipy.spatial.transform import Rotation  # noqa: E402

from viobench.baselines.proposed_config import ABLATION_VARIANTS, EULER_SEQS, ProposedConfig  # noqa: E402
from viobench.baselines.proposed_loss import (  # noqa: E402
    ProposedLoss, euler_to_matrix, euler_to_rotvec, matrix_to_euler, matrix_to_rotvec, mse_loss,
    pose_vec_to_target, prediction_to_pose_vec, rotvec_to_euler, rotvec_to_matrix, uncertainty_loss)
from viobench.baselines.proposed_model import (  # noqa: E402
    AdaptiveFusion, ConcreteGate, DepthwiseSeparableConv, ImuViT, MultiscaleBlock, MultiscaleCNN, PoseHead,
    ProposedNet, ResidualBlock, count_parameters)

# The model card (docs/models/proposed.md) states the default network's size: 6,894,865 parameters, and
# promises it stays within 5 % of the paper's 6.983 M.
PAPER_PARAMS = 6.983e6
CARD_PARAMS = 6_894_865

H, W = 32, 64


def tiny(**kw) -> ProposedConfig:
    base = dict(image_height=H, image_width=W, cnn_channels=(8, 12, 12, 16, 16, 16, 16, 16, 16),
                vit_dim=16, vit_heads=2, vit_depth=1, feature_dim=16, gate_hidden=16, head_hidden=16,
                branch_head_hidden=8, visual_pool=(1, 2))
    base.update(kw)
    return ProposedConfig(**base)


def batch(B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, 2, H, W, generator=g)
    imu = torch.randn(B, 11, 6, generator=g) * torch.tensor([1.0, 1.0, 1.0, 0.1, 0.1, 0.1]) + \
        torch.tensor([0.0, 0.0, 9.81, 0.0, 0.0, 0.0])
    mask = torch.ones(B, 11)
    return images, imu, mask


# ------------------------------------------------------------------------------ shapes per part
def test_block_shapes():
    x = torch.randn(2, 10, 17, 33)
    assert DepthwiseSeparableConv(10, 7, 5, 2)(x).shape == (2, 7, 9, 17)
    ms = MultiscaleBlock(10, 14, stride=2, kernels=(7, 5, 3))
    assert ms(x).shape == (2, 14, 9, 17)
    assert [b.pointwise[0].out_channels for b in ms.branches] == [5, 5, 4]
    assert [b.depthwise[0].kernel_size for b in ms.branches] == [(7, 7), (5, 5), (3, 3)]
    assert all(b.depthwise[0].groups == 10 for b in ms.branches)  # depthwise
    rb = ResidualBlock(10, 10)
    assert isinstance(rb.skip, torch.nn.Identity) and rb(x).shape == x.shape
    assert ResidualBlock(10, 12, stride=2)(x).shape == (2, 12, 9, 17)


def test_residual_block_adds_its_input():
    rb = ResidualBlock(4, 4, bn=False)
    for p in rb.conv2.parameters():
        torch.nn.init.zeros_(p)  # the conv path then outputs exactly 0
    x = torch.randn(1, 4, 5, 5)
    assert torch.equal(rb(x), x)


def test_cnn_follows_the_paper_layout():
    cfg = ProposedConfig()
    assert len(cfg.cnn_channels) == 9
    assert cfg.cnn_kernels == (7, 5, 5, 3, 3, 3, 3, 3, 3) and cfg.cnn_strides == (2,) * 6 + (1,) * 3
    cnn = MultiscaleCNN(tiny())
    assert cnn(torch.randn(2, 2, H, W)).shape == (2, 16)
    kinds = [type(s).__name__ for s in cnn.stages]
    assert kinds.count("MultiscaleBlock") == 2 and kinds.count("ResidualBlock") == 3


def test_imu_vit_and_head_shapes():
    cfg = tiny(imu_patch=2)  # 11 samples -> 6 tokens (one padded sample)
    vit = ImuViT(cfg)
    _, imu, mask = batch()
    assert vit(imu, mask).shape == (3, 16)
    head = PoseHead(16, 8, 0.1)
    out = head(torch.randn(5, 16))
    assert {k: tuple(v.shape) for k, v in out.items()} == {"translation": (5, 3), "rotation": (5, 3),
                                                          "s_t": (5, 1), "s_r": (5, 1)}


@pytest.mark.parametrize("fusion,feat", [("adaptive", 16), ("concat", 32), ("vision_only", 16)])
def test_network_outputs(fusion, feat):
    torch.manual_seed(0)
    net = ProposedNet(tiny(fusion=fusion))
    out = net(*batch())
    for k, shape in (("translation", (3, 3)), ("rotation", (3, 3)), ("s_t", (3, 1)), ("s_r", (3, 1)),
                     ("features", (3, feat)), ("f_visual", (3, 16))):
        assert out[k].shape == shape, k
    if fusion == "adaptive":
        assert out["gate"].shape == (3, 16) and out["s_imu"].shape == out["s_visual"].shape == (3, 1)
        assert set(out["branches"]) == {"imu", "visual"}
    else:
        assert out["gate"] is None and out["branches"] is None
    assert (out["f_imu"] is None) == (fusion == "vision_only")


def test_imu_mask_hides_dropped_samples_and_empty_window_is_finite():
    torch.manual_seed(0)
    net = ProposedNet(tiny()).eval()
    images, imu, mask = batch()
    mask[:, 3:7] = 0
    other = imu.clone()
    other[:, 3:7] = 1e3 * torch.randn(3, 4, 6)
    with torch.no_grad():
        a, b = net(images, imu, mask), net(images, other, mask)
        assert torch.equal(a["translation"], b["translation"])
        empty = net(images, torch.zeros_like(imu), torch.zeros_like(mask))  # frame 0: no IMU at all
    assert all(torch.isfinite(empty[k]).all() for k in ("translation", "rotation", "s_t", "gate"))


# ------------------------------------------------------------------------------------- the gate
def test_gate_range_and_hard_limit():
    torch.manual_seed(0)
    logits = torch.randn(64, 128) * 3
    gate = ConcreteGate(tau=1.0)
    for mode in (True, False):
        gate.train(mode)
        w = gate(logits)
        assert ((w >= 0) & (w <= 1)).all()
    gate.set_temperature(1e-3)
    gate.eval()  # noise-free: sigmoid(logit / tau), exactly binary for |logit| >> tau
    w = gate(logits.sign() * logits.abs().clamp(min=0.1))
    assert torch.equal(w, (logits > 0).float())
    gate.train()  # sampled: nearly every entry lands on 0 or 1
    w = gate(logits)
    assert (torch.minimum(w, 1 - w) < 1e-3).float().mean() > 0.98
    gate.set_temperature(1e3)  # high temperature: all soft, near 0.5
    assert ((gate(logits) - 0.5).abs() < 0.01).all()
    with pytest.raises(ValueError):
        gate.set_temperature(0.0)


def test_gate_is_stochastic_in_training_only():
    gate = ConcreteGate(tau=0.5)
    logits = torch.zeros(4, 32)
    gate.train()
    assert not torch.equal(gate(logits), gate(logits))
    gate.eval()
    assert torch.equal(gate(logits), gate(logits))
    noisy = ConcreteGate(0.5, noise_at_eval=True).eval()
    assert not torch.equal(noisy(logits), noisy(logits))
    assert torch.equal(noisy(logits, sample=False), gate(logits))


def test_gate_follows_uncertainty():
    torch.manual_seed(0)
    fusion = AdaptiveFusion(tiny()).eval()
    f_imu, f_vis = torch.randn(8, 16), torch.randn(8, 16)
    lo, hi = torch.zeros(8, 1), torch.full((8, 1), 3.0)
    _, w_vis_uncertain, _ = fusion(f_imu, f_vis, lo, hi)
    _, w_imu_uncertain, _ = fusion(f_imu, f_vis, hi, lo)
    assert (w_vis_uncertain > w_imu_uncertain).all()  # uncertain camera -> more IMU weight
    fused, w, _ = fusion(f_imu, f_vis, lo, lo)
    assert torch.allclose(fused, w * f_imu + (1 - w) * f_vis)


def test_temperature_annealing_schedule():
    cfg = ProposedConfig(tau_start=2.0, tau_min=0.2, tau_anneal_rate=1e-3)
    taus = [cfg.temperature(s) for s in range(0, 10_000, 50)]
    assert taus[0] == 2.0 and taus[-1] == 0.2
    assert all(b <= a for a, b in zip(taus, taus[1:]))
    assert any(b < a for a, b in zip(taus, taus[1:]))
    net = ProposedNet(tiny(tau_start=2.0, tau_min=0.2, tau_anneal_rate=1e-3))
    assert net.temperature == 2.0
    assert net.anneal(1000) == pytest.approx(2.0 * math.exp(-1.0)) == net.temperature
    assert "fusion.gate.temperature" in net.state_dict()


# ------------------------------------------------------------------------------------- the loss
def _hand_case():
    t_pred = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    t_true = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, 0.0]])  # ||.||^2 = 5, 1
    r_pred = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.0, 0.0]])
    r_true = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.2, 0.0]])  # ||.||^2 = 0.01, 0.04
    s_t = torch.tensor([[0.0], [1.0]])
    s_r = torch.tensor([[math.log(2.0)], [-1.0]])
    return t_pred, r_pred, s_t, s_r, t_true, r_true


def test_uncertainty_loss_matches_the_paper_by_hand():
    t_pred, r_pred, s_t, s_r, t_true, r_true = _hand_case()
    sample0 = 1.0 * 5 + 0.5 * 0.01 + 0.0 + math.log(2.0)
    sample1 = math.exp(-1.0) * 1 + math.exp(1.0) * 0.04 + 1.0 - 1.0
    expect = (sample0 + sample1) / 2
    got = uncertainty_loss(t_pred, r_pred, s_t, s_r, t_true, r_true)
    assert got.item() == pytest.approx(expect, rel=1e-6)
    assert uncertainty_loss(t_pred, r_pred, s_t.reshape(2), s_r.reshape(2), t_true, r_true).item() == \
        pytest.approx(expect, rel=1e-6)
    assert mse_loss(t_pred, r_pred, t_true, r_true).item() == pytest.approx((5 + 1) / 2 + (0.01 + 0.04) / 2)
    zero = torch.zeros(2, 1)  # s = 0: L_total reduces to L_pose
    assert uncertainty_loss(t_pred, r_pred, zero, zero, t_true, r_true).item() == \
        pytest.approx(mse_loss(t_pred, r_pred, t_true, r_true).item())
    with pytest.raises(ValueError):
        uncertainty_loss(t_pred, r_pred, torch.zeros(2, 3), zero, t_true, r_true)


def test_uncertainty_loss_is_minimised_at_log_error():
    t_pred, r_pred, _, _, t_true, r_true = _hand_case()
    s_t = torch.zeros(2, 1, requires_grad=True)
    s_r = torch.zeros(2, 1, requires_grad=True)
    opt = torch.optim.LBFGS([s_t, s_r], max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = uncertainty_loss(t_pred, r_pred, s_t, s_r, t_true, r_true)
        loss.backward()
        return loss

    opt.step(closure)
    assert s_t.detach().flatten().tolist() == pytest.approx([math.log(5), 0.0], abs=1e-4)
    assert s_r.detach().flatten().tolist() == pytest.approx([math.log(0.01), math.log(0.04)], abs=1e-4)


@pytest.mark.parametrize("kind", ["uncertainty", "mse"])
def test_proposed_loss_combines_main_and_branch_terms(kind):
    t_pred, r_pred, s_t, s_r, t_true, r_true = _hand_case()
    out = {"translation": t_pred, "rotation": r_pred, "s_t": s_t, "s_r": s_r}
    branch = {"translation": t_true, "rotation": r_pred, "s_t": s_t, "s_r": s_r}
    cfg = ProposedConfig(loss=kind, branch_loss_weight=0.25)
    loss, parts = ProposedLoss(cfg)(dict(out, branches={"imu": branch, "visual": out}), t_true, r_true)
    main = (mse_loss(t_pred, r_pred, t_true, r_true) if kind == "mse"
            else uncertainty_loss(t_pred, r_pred, s_t, s_r, t_true, r_true))
    aux = uncertainty_loss(t_true, r_pred, s_t, s_r, t_true, r_true) + \
        uncertainty_loss(t_pred, r_pred, s_t, s_r, t_true, r_true)  # branches: always L_total
    assert loss.item() == pytest.approx((main + 0.25 * aux).item(), rel=1e-6)
    assert parts["main"].item() == pytest.approx(main.item(), rel=1e-6)
    alone, _ = ProposedLoss(cfg)(dict(out, branches=None), t_true, r_true)
    assert alone.item() == pytest.approx(main.item(), rel=1e-6)


# ------------------------------------------------------------------------- rotation conversions
@pytest.mark.parametrize("seq", EULER_SEQS)
def test_euler_matches_scipy(seq):
    rots = Rotation.random(200, random_state=3)
    e = rots.as_euler(seq)
    ok = np.abs(np.cos(e[:, 1])) > 1e-3  # away from the gimbal lock, where the triple is not unique
    M = torch.tensor(rots.as_matrix())
    np.testing.assert_allclose(matrix_to_euler(M, seq).numpy()[ok], e[ok], atol=1e-9)
    np.testing.assert_allclose(euler_to_matrix(torch.tensor(e), seq).numpy(), rots.as_matrix(), atol=1e-12)


def test_rotvec_conversions_match_scipy():
    rots = Rotation.random(300, random_state=4)
    rv = rots.as_rotvec()
    small = np.random.default_rng(0).normal(size=(20, 3)) * 1e-9
    np.testing.assert_allclose(rotvec_to_matrix(torch.tensor(rv)).numpy(), rots.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(matrix_to_rotvec(torch.tensor(rots.as_matrix())).numpy(), rv, atol=1e-9)
    np.testing.assert_allclose(rotvec_to_matrix(torch.tensor(small)).numpy(),
                               Rotation.from_rotvec(small).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(matrix_to_rotvec(torch.tensor(Rotation.from_rotvec(small).as_matrix())).numpy(),
                               small, atol=1e-15)
    np.testing.assert_allclose(rotvec_to_euler(torch.tensor(rv), "xyz").numpy(), rots.as_euler("xyz"), atol=1e-9)
    e = Rotation.from_rotvec(rv * 0.05).as_euler("zyx")
    np.testing.assert_allclose(euler_to_rotvec(torch.tensor(e), "zyx").numpy(), rv * 0.05, atol=1e-9)
    pose = torch.tensor(np.concatenate([np.ones((300, 3)), rv * 0.05], 1))
    t, eu = pose_vec_to_target(pose)
    np.testing.assert_allclose(prediction_to_pose_vec(t, eu).numpy(), pose.numpy(), atol=1e-9)
    with pytest.raises(ValueError):
        matrix_to_euler(torch.eye(3), "xyx")  # proper Euler (repeated axis): not supported


# ----------------------------------------------------------------------- epistemic uncertainty
def test_mc_dropout_variance():
    torch.manual_seed(0)
    net = ProposedNet(tiny(dropout=0.3))
    net.train()
    args = batch()
    on = net.mc_predict(*args, samples=6)
    assert (on["translation_var"] > 0).all() and (on["rotation_var"] > 0).all()
    assert (on["epistemic_imu"] > 0).all() and (on["epistemic_visual"] > 0).all()
    assert net.training and all(m.training for m in net.modules())  # modes restored
    off = net.mc_predict(*args, samples=6, dropout=False)
    for k in ("translation_var", "rotation_var", "epistemic_imu", "epistemic_visual"):
        assert torch.count_nonzero(off[k]) == 0, k
    with torch.no_grad():
        ref = net.eval()(*args)
    assert torch.equal(off["translation"], ref["translation"])
    assert torch.allclose(off["aleatoric_translation_var"], (ref["s_t"].exp() / 3).expand(-1, 3))
    no_dropout = ProposedNet(tiny(dropout=0.0)).mc_predict(*args, samples=4)
    assert torch.count_nonzero(no_dropout["translation_var"]) == 0
    assert on["translation"].shape == (3, 3) and on["samples"] == 6


# ------------------------------------------------------------------------------------- variants
def test_vision_only_ignores_the_imu():
    torch.manual_seed(0)
    net = ProposedNet(tiny().variant("vision_only")).eval()
    assert net.imu is None and net.fusion is None
    images, imu, mask = batch()
    with torch.no_grad():
        a = net(images, imu, mask)
        b = net(images, torch.randn_like(imu) * 100, torch.zeros_like(mask))
        c = net(images)
    for k in ("translation", "rotation", "s_t", "s_r"):
        assert torch.equal(a[k], b[k]) and torch.equal(a[k], c[k])


def test_fusions_use_the_imu():
    images, imu, mask = batch()
    for fusion in ("adaptive", "concat"):
        torch.manual_seed(0)
        net = ProposedNet(tiny(fusion=fusion)).eval()
        with torch.no_grad():
            assert not torch.equal(net(images, imu, mask)["translation"],
                                   net(images, imu + 1, mask)["translation"])
        with pytest.raises(ValueError):
            net(images)


def test_ablation_variants():
    assert set(ABLATION_VARIANTS) == {"standard_fusion", "adaptive_fusion", "uncertainty_loss", "vision_only", "all"}
    cfg = ProposedConfig()
    assert (cfg.fusion, cfg.loss) == ("adaptive", "uncertainty")
    assert cfg.variant("standard_fusion").fusion == "concat" and cfg.variant("standard_fusion").loss == "mse"
    assert cfg.variant("adaptive_fusion").loss == "mse"
    assert not cfg.variant("vision_only").uses_imu
    assert cfg.variant("all").replace(name="proposed") == cfg
    with pytest.raises(KeyError):
        cfg.variant("nope")


def test_config_round_trip_and_validation():
    cfg = ProposedConfig(fusion="concat", cnn_channels=[8] * 9)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert ProposedConfig.from_dict(d) == cfg and isinstance(cfg.cnn_channels, tuple)
    with pytest.raises(ValueError):
        ProposedConfig.from_dict({"nope": 1})
    for bad in ({"fusion": "sum"}, {"loss": "l1"}, {"euler_seq": "xyx"}, {"cnn_kernels": (3,)},
                {"vit_heads": 5}, {"tau_min": 2.0}, {"cnn_blocks": ("residual",) * 9}):
        with pytest.raises(ValueError):
            ProposedConfig(**bad)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.fusion = "adaptive"


# ------------------------------------------------------------------------ training, determinism
@pytest.mark.parametrize("variant", ["all", "standard_fusion"])
def test_few_steps_lower_the_loss(variant):
    torch.manual_seed(0)
    cfg = tiny(dropout=0.0).variant(variant)
    net = ProposedNet(cfg)
    crit = ProposedLoss(cfg)
    images, imu, mask = batch(B=6, seed=1)
    g = torch.Generator().manual_seed(2)
    t_true = torch.randn(6, 3, generator=g) * torch.tensor([0.05, 0.02, 1.0])
    e_true = torch.randn(6, 3, generator=g) * 0.01
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for step in range(30):
        net.anneal(step * 100)
        loss, _ = crit(net(images, imu, mask), t_true, e_true)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    assert np.mean(losses[-5:]) < 0.7 * losses[0], losses


def test_determinism_with_manual_seed():
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        net = ProposedNet(tiny(dropout=0.2))
        net.train()  # dropout and gate noise active: still reproducible under the same seed
        outs.append((net.state_dict(), net(*batch())))
    (sd_a, a), (sd_b, b) = outs
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    for k in ("translation", "rotation", "gate", "s_t"):
        assert torch.equal(a[k], b[k])


# ------------------------------------------------------------------------------- size, imports
def test_parameter_count_matches_the_model_card():
    net = ProposedNet(ProposedConfig())
    n = count_parameters(net)
    parts = {name: count_parameters(m) for name, m in net.named_children()}
    print(f"proposed default: {n:,} parameters ({n / 1e6:.3f} M; paper 6.983 M) {parts}")
    assert n == CARD_PARAMS, "the default architecture changed: update docs/models/proposed.md"
    assert abs(n - PAPER_PARAMS) / PAPER_PARAMS < 0.05
    sizes = {v: count_parameters(ProposedNet(ProposedConfig().variant(v))) for v in ABLATION_VARIANTS}
    print("variants:", sizes)
    assert sizes["all"] == n and sizes["vision_only"] < sizes["standard_fusion"] < n


def test_coord_channels_tell_the_trunk_where_a_pattern_is():
    """Without coordinates the trunk is translation-equivariant up to its padding: a blob's features barely
    depend on its row; with them, the first convolution sees the row (two more input channels, 2 x 7 x 7 x 24
    weights), so the same blob in another row gives another feature."""
    torch.manual_seed(0)
    plain, coord = MultiscaleCNN(ProposedConfig()), MultiscaleCNN(ProposedConfig(coord_channels=True))
    assert count_parameters(coord) - count_parameters(plain) == 2 * 7 * 7 * 24
    assert abs(count_parameters(ProposedNet(ProposedConfig(coord_channels=True))) - PAPER_PARAMS) / PAPER_PARAMS < 0.05
    x = torch.zeros(2, 2, 64, 64)
    x[0, :, 20:28, 28:36] = 1.0  # the same blob, 16 rows apart
    x[1, :, 36:44, 28:36] = 1.0
    with torch.no_grad():
        coord.stages[0][0].weight[:, :2] = plain.stages[0][0].weight  # the same image weights
    for net in (plain, coord):
        net.eval()
    seen = []
    coord.stages[0].register_forward_pre_hook(lambda m, args: seen.append(args[0]))
    with torch.no_grad():
        out = coord(x)
        grid = torch.stack(torch.meshgrid(torch.linspace(-1, 1, 64), torch.linspace(-1, 1, 64), indexing="xy"))
        f_plain, f_coord = plain.stages[0](x), coord.stages[0](torch.cat([x, grid.expand(2, 2, 64, 64)], 1))
    assert seen[0].shape == (2, 4, 64, 64) and torch.equal(seen[0][1, 2:], grid)  # what forward feeds the trunk
    # first stage: the plain features of the two blobs are shifted copies; with coordinates they are not
    assert torch.allclose(f_plain[0, :, 10:14, 14:18], f_plain[1, :, 18:22, 14:18], atol=1e-5)
    assert not torch.allclose(f_coord[0, :, 10:14, 14:18], f_coord[1, :, 18:22, 14:18], atol=1e-3)
    assert out.shape == (2, ProposedConfig().feature_dim) and torch.isfinite(out).all()


def test_baselines_package_does_not_import_torch():
    code = ("import sys, viobench.baselines, viobench.baselines.proposed_config; "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
