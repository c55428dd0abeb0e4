"""The proposed model as a viobench model (network + MC dropout + UKF) on tests/data/kitti_mini."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from viobench.baselines import learned as L
from viobench.baselines import training as T

from viobench.runner import make_cells, run_cell

MINI = Path(__file__).parent / "data" / "kitti_mini"
RAW = Path(__file__).parent / "data" / "raw"  # the raw calibration of 06's day: T_cam0_imu
TINY = {"image_height": 32, "image_width": 96}


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """`proposed` weights from a one-step tiny training run; fresh weights for the other variants."""
    d = tmp_path_factory.mktemp("weights")
    r = T.Recipe(name="tiny", epochs=1, batch_size=2, pairs_per_epoch=2, val_frames=None, sequences=("06",))
    s = T.train("proposed", r, d / "run", dataset="kitti", root=str(MINI), config=TINY, progress=False,
                install=False)
    out = {"proposed": Path(s["weights"])}
    for m in ("proposed-vision-only", "proposed-standard-fusion"):
        torch.manual_seed(1)
        out[m] = T.save_weights(T.build_network(m, TINY), d / f"{m}.pt", m)
    return out


def _cell(model, cfg, corruption="none", frames=(0, 20)):
    return make_cells([model], [corruption], sequences=["06"], dataset="kitti", root=str(MINI), raw_root=str(RAW),
                      model_config=cfg, frames=frames, progress=False)[0]


def _episode(model_name, cfg, corruption="none", stop=20, raw=True):
    from viobench.baselines.episode import run_episode

    from viobench.data.odometry import load_sequence
    from viobench.env import make_kitti_env
    from viobench.registry import create_model

    env = make_kitti_env(load_sequence(MINI, "06", raw_root=RAW if raw else None), corruption=corruption, seed=3)
    model = create_model(model_name, **cfg)
    base, _ = run_episode(model, env, 0, stop, seed=3)
    return base, model


def test_runs_through_run_cell(weights):
    rec = run_cell(_cell("proposed", {"weights": str(weights["proposed"]), "mc_samples": 4}))
    assert rec.ok, rec.status
    assert np.isfinite(rec.metrics["ate_trans_m"]) and np.isfinite(rec.metrics["nees_mean"])  # covariances given
    assert rec.timing["frames"] == 20


def test_trajectory_and_filter_covariance(weights):
    base, model = _episode("proposed", {"weights": str(weights["proposed"]), "mc_samples": 4, "process": "branch"})
    est, covs = base.estimated_poses(), base.estimated_covariances()
    assert est.shape == (20, 4, 4) and np.isfinite(est).all()
    assert np.isfinite(covs[1:]).all() and (np.linalg.eigvalsh(covs[1:]) > 0).all()
    assert model.n_updates == 19 and model.n_cv_predict == 0  # adaptive: inertial-branch prediction
    np.testing.assert_allclose(covs[-1], model.ukf.P)  # the reported covariance is the filter's


def test_imu_process_is_the_default_and_has_memory(weights):
    """process='imu': the IMU state's velocity carries over, so the output is not the network's alone."""
    base, model = _episode("proposed", {"weights": str(weights["proposed"]), "mc_samples": 2})
    assert model.process == "imu" and model.filter is not None and model.n_updates == 19
    est, covs = base.estimated_relative(), base.estimated_covariances()
    assert np.isfinite(est).all() and (np.linalg.eigvalsh(covs[1:]) > 0).all()
    np.testing.assert_allclose(covs[-1], model.filter.output()[1])  # the reported covariance is the filter's
    assert abs(float(model.filter.ukf.x[6])) > 0.1  # a velocity state, learned from the updates
    assert not np.allclose(est[-1], model.last["fused"][0], atol=1e-6)  # filtered, not the network's pose


def test_scale_state_is_a_19th_state_reported_in_the_diagnostics(weights):
    cfg = {"weights": str(weights["proposed"]), "mc_samples": 2}
    base, model = _episode("proposed", cfg, stop=6)
    assert model.filter.n == 18 and "scale_final" not in model.diagnostics()
    scaled, model = _episode("proposed", {**cfg, "scale_state": True, "scale_prior_std": 0.2}, stop=6)
    assert model.filter.n == 19 and model.filter.ukf.P[18, 18] == pytest.approx(0.2 ** 2, rel=0.01)  # its prior
    assert model.diagnostics()["scale_final"] == pytest.approx(np.exp(model.filter.ukf.x[18]))
    assert np.isfinite(scaled.estimated_relative()).all()
    assert not np.allclose(scaled.estimated_relative(), base.estimated_relative())


def test_epistemic_scale_weights_the_mc_dropout_variance_in_r(weights):
    from viobench.baselines.proposed import ProposedVio

    est = (np.zeros(6), np.array([4.0, 4.0, 4.0, 1.0, 1.0, 1.0]), np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5]))
    plain = ProposedVio(weights=str(weights["proposed"]))
    np.testing.assert_allclose(np.diag(plain._R(est)), est[1] * 8.0)  # (aleatoric + epistemic) x r_scale 8
    heavy = ProposedVio(weights=str(weights["proposed"]), epistemic_scale=3.0, r_scale=2.0)
    np.testing.assert_allclose(np.diag(heavy._R(est)), (est[1] + 2.0 * est[2]) * 2.0)
    with pytest.raises(ValueError, match="epistemic_scale"):
        ProposedVio(weights=str(weights["proposed"]), epistemic_scale=-1.0)


def test_imu_process_needs_the_calibration(weights):
    with pytest.raises(ValueError, match="T_cam0_imu"):
        _episode("proposed", {"weights": str(weights["proposed"]), "mc_samples": 2}, stop=3, raw=False)
    _episode("proposed", {"weights": str(weights["proposed"]), "mc_samples": 2, "process": "branch"}, stop=3,
             raw=False)  # the per-frame filter needs no calibration
    with pytest.raises(ValueError, match="process"):
        _episode("proposed-vision-only", {"weights": str(weights["proposed-vision-only"]), "process": "imu"}, stop=2)
    with pytest.raises(ValueError, match="process"):
        _episode("proposed", {"weights": str(weights["proposed"]), "process": "kalman"}, stop=2)


def test_zupt_measures_zero_motion_only_when_the_imu_stands_still(weights, monkeypatch):
    from viobench.baselines import imu_state

    from viobench.registry import get_model_entry

    assert get_model_entry("proposed").defaults["zupt"] is True  # on by default, so part of every cell's identity
    cfg = {"weights": str(weights["proposed"]), "mc_samples": 2}
    base, model = _episode("proposed", {**cfg, "zupt": False}, stop=6)
    assert not model.zupt and "zero_motion_updates" not in model.diagnostics()
    moving, model = _episode("proposed", cfg, stop=6)
    assert model.zupt and model.diagnostics()["zero_motion_updates"] == 0  # kitti_mini's 06 drives: nothing to pin
    np.testing.assert_array_equal(moving.estimated_relative(), base.estimated_relative())
    monkeypatch.setattr(imu_state, "stationary", lambda acc, gyro, rule=None: True)
    still, model = _episode("proposed", cfg, stop=6)
    assert model.diagnostics()["zero_motion_updates"] == 5
    assert np.abs(still.estimated_relative()[1:, :3]).max() < 0.05  # measured as standing still
    off, model = _episode("proposed", {**cfg, "zupt": False}, stop=6)
    assert model.filter.n_zero_motion == 0
    # predict's still-window rule alone leaves more motion than the update pins
    assert np.abs(still.estimated_relative()[1:, :3]).max() < np.abs(off.estimated_relative()[1:, :3]).max()
    _, model = _episode("proposed", {**cfg, "process": "branch"}, stop=3)
    assert not model.zupt  # the per-frame filter has no velocity to pin


def test_imu_process_gate_skips_outliers(weights):
    _, model = _episode("proposed", {"weights": str(weights["proposed"]), "mc_samples": 2, "gate": 0.0}, stop=6)
    assert model.n_gated == 5 and model.n_updates == 0  # a zero gate rejects every measurement


def test_mc_dropout_gives_epistemic_variance(weights):
    _, m8 = _episode("proposed", {"weights": str(weights["proposed"]), "mc_samples": 8, "process": "branch"}, stop=3)
    fused_epi, inertial_epi = m8.last["fused"][2], m8.last["inertial"][2]
    assert (fused_epi > 0).all() and (inertial_epi > 0).all()
    _, m1 = _episode("proposed", {"weights": str(weights["proposed"]), "mc_samples": 1, "process": "branch"}, stop=3)
    assert (m1.last["fused"][2] == 0).all()


def test_batched_repeat_equals_single_passes(weights):
    net, _ = T.load_weights(weights["proposed"])
    net.eval()
    g = torch.Generator().manual_seed(0)
    x, imu, mask = torch.rand(2, 2, 32, 96, generator=g), torch.randn(2, 11, 6, generator=g), torch.ones(2, 11)
    with torch.no_grad():
        one, rep = net(x, imu, mask), net(x, imu, mask, repeat=3)
    for k in ("translation", "rotation", "s_t", "s_r"):
        torch.testing.assert_close(rep[k], one[k].repeat_interleave(3, 0))


def test_omitted_frames_predict_only(weights):
    base, model = _episode("proposed", {"weights": str(weights["proposed"]), "mc_samples": 2},
                           corruption="frame_omission@5", stop=20)
    assert model.n_predict_only > 0 and model.n_updates + model.n_predict_only == 19
    assert np.isfinite(base.estimated_poses()).all() and np.isfinite(base.estimated_covariances()[1:]).all()


def test_vision_only_and_concat_use_constant_velocity(weights):
    _, vo = _episode("proposed-vision-only", {"weights": str(weights["proposed-vision-only"]), "mc_samples": 2},
                     stop=6)
    assert vo.n_cv_predict == 5 and vo.n_updates == 5
    _, sf = _episode("proposed-standard-fusion", {"weights": str(weights["proposed-standard-fusion"]),
                                                  "mc_samples": 2, "process": "branch"}, stop=6)
    assert sf.n_cv_predict == 5


def test_untrained_fails_clearly(tmp_path, monkeypatch):
    monkeypatch.setenv("VIOBENCH_WEIGHTS", str(tmp_path))
    monkeypatch.setattr(L, "PACKAGE_WEIGHTS", tmp_path / "none")  # in this process: so the model runs here
    rec = run_cell(_cell("proposed", {}), isolation="none")
    assert not rec.ok and "viobench train --model proposed" in rec.status["reason"]
    rec = run_cell(_cell("proposed", {"weights": str(tmp_path / "missing.pt")}))  # in its worker process
    assert not rec.ok and "does not exist" in rec.status["reason"]


def test_registration_is_torch_free():
    code = ("import sys, viobench.baselines; from viobench.registry import get_model_entry as g; "
            "assert 'torch' not in sys.modules; "
            "assert g('proposed').requires == ('imu',) and g('proposed-vision-only').requires == (); "
            "assert g('selectfusion-soft').requires == ('imu',) and g('deepvo').requires == ()")
    subprocess.run([sys.executable, "-c", code], check=True)
