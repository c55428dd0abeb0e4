"""ATE / RPE against evo (the oracle) on real KITTI ground truth and perturbed estimates, all alignments."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viobench import metrics as vm
from viobench.alignment import ALIGNMENTS, Alignment, align, umeyama
from viobench.geometry import invert, kitti_rows_to_poses, make_pose

evo_metrics = pytest.importorskip("evo.core.metrics")
from evo import main_ape, main_rpe  # noqa: E402
from evo.core.geometry import umeyama_alignment  # noqa: E402
from evo.core.trajectory import PosePath3D  # noqa: E402

POSES_04 = Path(__file__).parent / "data" / "kitti_04" / "poses" / "04.txt"
REL = 1e-6
EVO_ALIGN = {"se3": dict(align=True), "sim3": dict(align=True, correct_scale=True),
             "origin": dict(align_origin=True), "none": {}}
EVO_REL = {"translation": evo_metrics.PoseRelation.translation_part,
           "rotation": evo_metrics.PoseRelation.rotation_angle_deg}


@pytest.fixture(scope="module")
def gt() -> np.ndarray:
    return kitti_rows_to_poses(np.loadtxt(POSES_04))


def perturb(gt: np.ndarray, seed: int, scale: float = 1.03) -> np.ndarray:
    """Random-walk drift in position and rotation, white noise, a scale error and a rigid offset."""
    rng = np.random.default_rng(seed)
    n = len(gt)
    drift_t = np.cumsum(rng.normal(0, 0.02, (n, 3)), axis=0) + rng.normal(0, 0.05, (n, 3))
    drift_r = np.cumsum(rng.normal(0, 0.002, (n, 3)), axis=0) + rng.normal(0, 0.001, (n, 3))
    est = gt.copy()
    est[:, :3, :3] = gt[:, :3, :3] @ Rotation.from_rotvec(drift_r).as_matrix()
    est[:, :3, 3] = scale * gt[:, :3, 3] + drift_t
    offset = make_pose(Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix(), rng.normal(0, 5, 3))
    return offset @ est


def evo_value(kind: str, gt, est, alignment: str, relation: str, stat: str = "rmse") -> float:
    ref, e = PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est))
    if kind == "ate":
        res = main_ape.ape(ref, e, EVO_REL[relation], **EVO_ALIGN[alignment])
    else:
        res = main_rpe.rpe(ref, e, EVO_REL[relation], delta=1, delta_unit=evo_metrics.Unit.frames,
                           pairs_from_reference=True, **EVO_ALIGN[alignment])
    return float(res.stats[stat])


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("alignment", ALIGNMENTS)
@pytest.mark.parametrize("relation", ["translation", "rotation"])
@pytest.mark.parametrize("kind", ["ate", "rpe"])
def test_matches_evo(gt, seed, alignment, relation, kind):
    est = perturb(gt, seed)
    ours = (vm.ate if kind == "ate" else vm.rpe)(gt, est, alignment, relation)
    theirs = evo_value(kind, gt, est, alignment, relation)
    assert ours == pytest.approx(theirs, rel=REL)


def test_alignments_differ(gt):
    """The perturbation is strong enough that the four policies give four different ATEs."""
    est = perturb(gt, 0)
    values = [vm.ate(gt, est, a) for a in ALIGNMENTS]
    assert len({round(v, 6) for v in values}) == 4


@pytest.mark.parametrize("alignment", ALIGNMENTS)
def test_evaluate_trajectory_matches_evo(gt, alignment):
    est = perturb(gt, 2, scale=0.95)
    m = vm.evaluate_trajectory(gt, est, alignment)
    for name, kind, rel in [("ate_trans_m", "ate", "translation"), ("ate_rot_deg", "ate", "rotation"),
                            ("rpe_trans_m", "rpe", "translation"), ("rpe_rot_deg", "rpe", "rotation")]:
        r = getattr(m, name)
        assert r.value == pytest.approx(evo_value(kind, gt, est, alignment, rel), rel=REL)
        for stat in ("mean", "median", "max", "min", "std"):
            assert r.stats[stat] == pytest.approx(evo_value(kind, gt, est, alignment, rel, stat), rel=REL, abs=1e-12)
        assert r.alignment == alignment and r.averaging == "per sequence"
    assert m.t_rel_pct.alignment == "none"


def test_metric_objects_evo_style(gt):
    est = perturb(gt, 3)
    m = vm.RPE("rotation", "sim3")
    m.process_data((gt, est))
    assert m.get_statistic("median") == pytest.approx(evo_value("rpe", gt, est, "sim3", "rotation", "median"), rel=REL)
    assert m.result().unit == "deg" and m.name == "rpe_rot_deg"
    with pytest.raises(RuntimeError):
        vm.ATE().get_statistic()


def test_result_is_json_with_units_alignment_averaging(gt):
    m = vm.evaluate_trajectory(gt, perturb(gt, 4))
    d = json.loads(json.dumps(m.to_dict()))
    assert d["alignment"] == "se3" and d["averaging"] == "per sequence"
    assert d["ate_trans_m"]["unit"] == "m" and d["r_rel_deg_per_100m"]["unit"] == "deg/100m"
    assert d["kitti"]["too_short_m"] == [400.0, 500.0, 600.0, 700.0, 800.0]   # sequence 04 is ~394 m long

    def walk(x):
        if isinstance(x, dict):
            for v in x.values():
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)
        else:
            assert x is None or type(x) in (float, int, str, bool), type(x)   # no numpy scalars
    walk(m.to_dict())
    v = m.values()
    assert set(v) >= {"ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct",
                      "r_rel_deg_per_100m", "nees_mean", "coverage_1sigma", "coverage_2sigma", "alignment"}


def test_umeyama_matches_evo_and_recovers_similarity(gt):
    rng = np.random.default_rng(5)
    x = gt[:, :3, 3] + rng.normal(0, 0.5, (len(gt), 3))
    for with_scale in (False, True):
        R, t, s = umeyama(x, gt[:, :3, 3], with_scale)
        R2, t2, s2 = umeyama_alignment(x.T, gt[:, :3, 3].T, with_scale)
        np.testing.assert_allclose(R, R2, atol=1e-12)
        np.testing.assert_allclose(t, t2, atol=1e-9)
        assert s == pytest.approx(s2, rel=1e-12)
    # An estimate that is an exact similarity of the ground truth aligns back onto it.
    S = Alignment("sim3", Rotation.from_rotvec([0.3, -0.1, 0.7]).as_matrix(), np.array([10.0, -4.0, 2.0]), 0.8)
    est = S.apply(gt)
    aligned, fitted = align(gt, est, "sim3")
    np.testing.assert_allclose(aligned, gt, atol=1e-9)
    assert fitted.scale == pytest.approx(1 / 0.8, rel=1e-12)
    assert vm.ate(gt, est, "sim3") < 1e-9
    assert vm.ate(gt, est, "se3") > 1.0
    with pytest.raises(ValueError, match="degenerate"):
        umeyama(np.zeros((5, 3)), np.ones((5, 3)))


def test_origin_alignment_puts_first_pose_on_reference(gt):
    est = perturb(gt, 6)
    aligned, a = align(gt, est, "origin")
    np.testing.assert_allclose(aligned[0], gt[0], atol=1e-8)   # KITTI's rounded R is orthonormal to ~1e-9
    np.testing.assert_allclose(a.matrix(), gt[0] @ invert(est[0]), atol=1e-12)


def test_non_finite_estimate_names_first_bad_frame(gt):
    est = perturb(gt, 7)
    est[123, 0, 3] = np.nan
    est[200, 1, 1] = np.inf
    with pytest.raises(ValueError, match="frame 123"):
        vm.evaluate_trajectory(gt, est)
    with pytest.raises(ValueError, match="frame 123"):
        vm.ate(gt, est)
    with pytest.raises(ValueError, match="271 poses"):
        vm.evaluate_trajectory(gt, gt[:-1])
    rows = np.loadtxt(POSES_04)
    assert vm.ate(rows, perturb(gt, 1)) == vm.ate(gt, perturb(gt, 1))       # KITTI rows are accepted
    with pytest.raises(ValueError, match="alignment"):
        vm.evaluate_trajectory(gt, gt, alignment="sim2")


def test_pool_is_exact(gt):
    a = vm.evaluate_trajectory(gt, perturb(gt, 8))
    b = vm.evaluate_trajectory(gt[:150], perturb(gt[:150], 9))
    p = vm.pool([a, b])
    assert p.averaging == "pooled" and p.ate_trans_m.averaging == "pooled"
    e = np.concatenate([vm.ate_errors(gt, align(gt, perturb(gt, 8))[0]),
                        vm.ate_errors(gt[:150], align(gt[:150], perturb(gt[:150], 9))[0])])
    assert p.ate_trans_m.value == pytest.approx(float(np.sqrt(np.mean(e ** 2))), rel=1e-12)
    assert p.kitti.n_segments == a.kitti.n_segments + b.kitti.n_segments
    t = (a.kitti.t_sum + b.kitti.t_sum) / p.kitti.n_segments * 100
    assert p.t_rel_pct.value == pytest.approx(t, rel=1e-12)
    assert p.n_poses == len(gt) + 150
    single = vm.pool([a])
    assert single.rpe_rot_deg.value == pytest.approx(a.rpe_rot_deg.value, rel=1e-12)
    with pytest.raises(ValueError, match="alignments"):
        vm.pool([a, vm.evaluate_trajectory(gt, perturb(gt, 8), "sim3")])


# ------------------------------------------------------------------ rotation error and alignment conditioning
def embedded_gt(sequence: str) -> np.ndarray:
    """Ground-truth poses of a sequence from the embedded assets (no rendering)."""
    import io

    from viobench.data import embedded

    return kitti_rows_to_poses(np.loadtxt(io.BytesIO(embedded.member(f"poses/{sequence}.txt")), ndmin=2))


def rotation_drift(gt: np.ndarray, w: np.ndarray, walk_m: float = 0.0, seed: int = 0) -> np.ndarray:
    """``R_est_k = R_gt_k exp(k w)``, positions plus a random walk of `walk_m` per frame, in a rotated world."""
    k = np.arange(len(gt))[:, None]
    est = gt.copy()
    est[:, :3, :3] = gt[:, :3, :3] @ Rotation.from_rotvec(k * w).as_matrix()
    est[:, :3, 3] += np.cumsum(np.random.default_rng(seed).normal(0, walk_m, (len(gt), 3)), axis=0)
    world = make_pose(Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix(), np.array([3.0, -1.0, 7.0]))
    return world @ est


@pytest.mark.parametrize("axis", [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)])  # travel (z), yaw, pitch
def test_headline_rotation_error_measures_an_injected_drift_on_04(axis):
    gt = embedded_gt("04")
    w = np.deg2rad(0.01) * np.asarray(axis)
    injected_rms = float(np.sqrt(np.mean(np.rad2deg(np.arange(len(gt)) * np.linalg.norm(w)) ** 2)))
    headline, positional = [], []
    for seed in range(4):
        est = rotation_drift(gt, w, walk_m=0.01, seed=seed)
        m = vm.evaluate_trajectory(gt, est, "se3")
        assert m.ate_rot_origin_deg.value == pytest.approx(injected_rms, rel=0.10)
        assert m.ate_rot_origin_deg.alignment == "origin" and m.ate_rot_origin_deg.unit == "deg"
        assert m.ate_rot_origin_deg.value == pytest.approx(evo_value("ate", gt, est, "origin", "rotation"), rel=REL)
        assert m.ate_rot_deg.value == pytest.approx(evo_value("ate", gt, est, "se3", "rotation"), rel=REL)
        headline.append(m.ate_rot_origin_deg.value)
        positional.append(m.ate_rot_deg.value)
    # the positional alignment's figure follows the position noise (the roll about the line is fitted to it)
    assert max(headline) / min(headline) < 1.01
    assert max(positional) / min(positional) > 1.3, positional


def test_headline_rotation_error_is_in_every_output(gt):
    est = perturb(gt, 10)
    m = vm.evaluate_trajectory(gt, est, "sim3")
    assert m.values()["ate_rot_origin_deg"] == m.ate_rot_origin_deg.value
    assert m.to_dict()["ate_rot_origin_deg"]["alignment"] == "origin" and m.units["ate_rot_origin_deg"] == "deg"
    assert m.ate_rot_origin_deg.value == pytest.approx(vm.ate(gt, est, "origin", "rotation"), rel=1e-12)
    rec = m.record()
    assert rec["ate_rot_origin_deg"] == m.ate_rot_origin_deg.value and rec["detail"] == m.to_dict()
    assert set(rec) >= set(m.values()) | {"units", "alignment_conditioning", "detail"}
    p = vm.pool([m, vm.evaluate_trajectory(gt[:100], perturb(gt[:100], 11), "sim3")])
    e = np.concatenate([vm.ate_errors(gt, align(gt, est, "origin")[0], "rotation"),
                        vm.ate_errors(gt[:100], align(gt[:100], perturb(gt[:100], 11), "origin")[0], "rotation")])
    assert p.ate_rot_origin_deg.value == pytest.approx(float(np.sqrt(np.mean(e ** 2))), rel=1e-12)
    assert len(p.conditioning) == 2 and isinstance(p.record()["alignment_conditioning"], list)


def test_alignment_conditioning_of_kitti_ground_truth():
    from viobench.alignment import CONDITIONING_THRESHOLD, conditioning
    from viobench.data import embedded

    ratios = {}
    for s in embedded.SEQUENCES:
        x = embedded_gt(s)[:, :3, 3]
        c = conditioning(x, "se3")
        sv = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)  # independent: numpy's SVD of the centred matrix
        np.testing.assert_allclose(c["singular_values_m"], sv, rtol=1e-12)
        assert c["ratio"] == pytest.approx(sv[1] / sv[0], rel=1e-12) and c["threshold"] == CONDITIONING_THRESHOLD
        ratios[s] = c["ratio"]
        assert c["ill_conditioned"] == (s == "04"), (s, c)
    assert ratios["04"] < CONDITIONING_THRESHOLD / 5 and min(r for s, r in ratios.items() if s != "04") > \
        CONDITIONING_THRESHOLD * 4  # the threshold sits well inside the gap, not at its edge
    gt04 = embedded_gt("04")
    assert conditioning(gt04[:, :3, 3], "sim3")["ill_conditioned"]
    assert not conditioning(gt04[:, :3, 3], "origin")["ill_conditioned"]   # not fitted on positions
    assert not conditioning(gt04[:, :3, 3], "none")["ill_conditioned"]
    c = conditioning(np.zeros((5, 3)), "se3")
    assert c["ratio"] == 0.0 and c["ill_conditioned"]


def test_score_records_the_conditioning():
    from viobench import scoring

    gt04, gt00 = embedded_gt("04"), embedded_gt("00")[:600]
    for gt_, ill in ((gt04, True), (gt00, False)):
        m = scoring.score(gt_, rotation_drift(gt_, np.array([0.0, 0.0, 1e-4]), 0.01), "se3", None)
        c = m["alignment_conditioning"]
        assert set(c) == {"alignment", "singular_values_m", "ratio", "threshold", "ill_conditioned"}
        assert c["ill_conditioned"] is ill and scoring.ate_rot_ill_conditioned(m) is ill
        assert len(c["singular_values_m"]) == 3 and c["alignment"] == "se3"
        assert m["ate_rot_origin_deg"] is not None and m["units"]["ate_rot_origin_deg"] == "deg"
    m = scoring.score(gt04, rotation_drift(gt04, np.zeros(3), 0.01), "origin", None)
    assert not scoring.ate_rot_ill_conditioned(m) and m["ate_rot_origin_deg"] == m["ate_rot_deg"]
    assert not scoring.ate_rot_ill_conditioned(scoring.unscored("se3", "no ground truth"))
    assert not scoring.ate_rot_ill_conditioned(None)
