"""Report figures: written as PNG and SVG, non-trivial, from records and small trajectory files."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from test_report import SEQUENCES, grid_records, make_record

from viobench.geometry import make_pose
from viobench.store import ResultStore
from viobench.trajectory_io import write_kitti

DATA = Path(__file__).parent / "data"
CONDS = ("none", "occlusion", "imu_noise", "all")


def png_size(path: Path) -> tuple[int, int]:
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    assert float(np.ptp(img[..., :3])) > 0.5  # not a blank canvas
    return img.shape[1], img.shape[0]


def check_written(paths, min_kb=8):
    assert sorted(p.suffix for p in paths) == [".png", ".svg"]
    for p in paths:
        assert p.stat().st_size > min_kb * 1024, p
    png = next(p for p in paths if p.suffix == ".png")
    svg = next(p for p in paths if p.suffix == ".svg")
    assert svg.read_text()[:200].lstrip().startswith("<?xml") and "</svg>" in svg.read_text()[-100:]
    assert not list(png.parent.glob(".*.tmp"))
    return png_size(png)


def perturbed(gt: np.ndarray, k: int) -> np.ndarray:
    """A drifting estimate: a yaw drift and a scale error that grow with k."""
    n = len(gt)
    yaw = np.linspace(0, 0.01 * k, n)
    R = np.stack([[np.cos(yaw), np.zeros(n), np.sin(yaw)], [np.zeros(n), np.ones(n), np.zeros(n)],
                  [-np.sin(yaw), np.zeros(n), np.cos(yaw)]]).transpose(2, 0, 1)
    t = np.einsum("nij,nj->ni", R, gt[:, :3, 3]) * (1 + 0.02 * k)
    return make_pose(np.einsum("nij,njk->nik", R, gt[:, :3, :3]), t)


@pytest.fixture(scope="module")
def traj_store(tmp_path_factory):
    """A store with trajectory files of one model on sequence 04 (ground truth: tests/data/kitti_04)."""
    from viobench.data.odometry import read_poses

    tmp = tmp_path_factory.mktemp("traj")
    root = tmp / "kitti"
    (root / "poses").mkdir(parents=True)
    shutil.copy(DATA / "kitti_04/poses/04.txt", root / "poses/04.txt")
    gt = read_poses(root / "poses/04.txt")
    out = tmp / "out"
    with ResultStore(out) as st:
        for k, c in enumerate(CONDS):
            for seed in (0, 1):
                rel = f"trajectories/m_{c}_04_{seed}.txt"
                write_kitti(out / rel, perturbed(gt, k + seed))
                st.add(make_record("m", c, "04", seed, root=str(root), kitti=rel))
        st.add(make_record("m", "blur", "04", 0, root=str(root), failed="tracking lost at frame 7"))
        for lv in range(1, 6):
            for c in ("blur", "imu_noise"):
                st.add(make_record("m", c, "04", 0, severity=lv, root=str(root)))
    return out, gt


def test_fig4_and_severity(tmp_path):
    from viobench.plots import fig4, save_figure, severity_curves
    from viobench.tables import aggregate, records_frame

    recs = grid_records() + [make_record("ukf-vio", c, s, 0, severity=lv) for c in ("blur", "imu_noise")
                             for s in SEQUENCES for lv in (1, 2, 4, 5)]  # level 3: the paper's runs
    cells = aggregate(records_frame(recs))
    w, h = check_written(save_figure(fig4(cells, "ukf-vio"), tmp_path / "fig4"), min_kb=20)
    assert (w, h) == (int(9.6 * 110), int(7.8 * 110))
    check_written(save_figure(fig4(cells, "stereo-vo", ["ate_trans_m"]), tmp_path / "fig4_one"))
    assert "failed" in (tmp_path / "fig4.svg").read_text()  # the failed cell is marked, not dropped
    fig = severity_curves(cells, "ukf-vio", ["ate_trans_m", "rpe_rot_deg"])
    check_written(save_figure(fig, tmp_path / "sev"))
    assert severity_curves(cells, "stereo-vo") is None  # no severity levels stored


def test_robustness_profile(tmp_path):
    """The heatmap's cells are the relative degradation of the level's mean over the clean mean, in %."""
    from viobench.plots import robustness_profile, save_figure
    from viobench.tables import aggregate, records_frame

    recs = grid_records() + [make_record("ukf-vio", c, s, 0, severity=lv) for c in ("blur", "imu_noise")
                             for s in SEQUENCES for lv in (1, 2, 4, 5)]
    cells = aggregate(records_frame(recs))
    fig = robustness_profile(cells, "ukf-vio", "ate_trans_m")
    check_written(save_figure(fig, tmp_path / "profile"))
    c = cells[cells["model"] == "ukf-vio"]
    clean = float(c[c["condition"] == "none"]["ate_trans_m"].mean())
    blur5 = float(c[(c["corruption"] == "blur") & (c["severity"].astype(str) == "5")]["ate_trans_m"].mean())
    texts = {t.get_text() for t in fig.axes[0].texts}
    assert f"{(blur5 - clean) / clean * 100:.0f}" in texts
    assert "clean ATE" in fig._suptitle.get_text() and f"{clean:.4g}" in fig._suptitle.get_text()
    assert robustness_profile(cells, "stereo-vo") is None  # no severity levels stored


def test_trajectories_and_error_over_distance(traj_store, tmp_path):
    from viobench.plots import error_over_distance, load_estimates, save_figure, trajectory_overlay
    from viobench.store import ResultStore
    from viobench.tables import records_frame

    out, gt = traj_store
    with ResultStore(out) as st:
        df = records_frame(st.records())
    G, est, notes = load_estimates(df, out, "m", "04")
    assert np.allclose(G, gt) and list(est) == list(CONDS)
    assert any("blur" in n and "tracking lost" in n for n in notes)
    # aligned (se3): the clean estimate's seed-0 trajectory is a rotated, scaled copy -> small residual only
    assert np.linalg.norm(est["none"][:, :3, 3] - gt[:, :3, 3], axis=1).max() < 1e-3
    assert np.linalg.norm(est["all"][:, :3, 3] - gt[:, :3, 3], axis=1).max() > 0.5
    w, h = check_written(save_figure(trajectory_overlay(G, est, "04", notes), tmp_path / "traj"))
    assert (w, h) == (770, 704)
    check_written(save_figure(error_over_distance(G, est, "04", notes), tmp_path / "err"))


def test_report_writes_every_plot(traj_store):
    from viobench.report import write_report

    out, _ = traj_store
    rep = write_report(out, formats=["md"])
    names = {p.name for p in rep.files}
    for stem in ("fig4_m_embedded-rendered_se3", "severity_m_embedded-rendered_se3",
                 "trajectories_m_04_embedded-rendered_se3", "error_distance_m_04_embedded-rendered_se3"):
        assert {f"{stem}.png", f"{stem}.svg"} <= names
    for p in rep.files:
        assert p.is_file() and p.stat().st_size > 0


def test_missing_ground_truth_is_a_message(tmp_path):
    from viobench.report import write_report

    with ResultStore(tmp_path) as st:
        for c in ("none", "blur"):
            st.add(make_record("m", c, "04", 0, root=str(tmp_path / "nowhere"), kitti="trajectories/x.txt"))
    rep = write_report(tmp_path, formats=["md"])
    assert any("no trajectory plots" in m for m in rep.messages)
    assert any(p.name.startswith("fig4_") for p in rep.files)


def test_ground_truth_of_the_embedded_dataset(tmp_path):
    from viobench.data.odometry import read_poses
    from viobench.plots import ground_truth

    gt = ground_truth(None, "embedded-rendered", "04")  # records of the embedded cache carry no root
    assert np.allclose(gt, read_poses(DATA / "kitti_04/poses/04.txt"), atol=1e-5)
    with pytest.raises(ValueError, match="names no data root"):
        ground_truth(None, "kitti", "04")
    with pytest.raises(ValueError, match="no ground truth"):
        ground_truth(str(tmp_path), "kitti", "04")


def _viobench_imports(module: str) -> set[str]:
    """Every viobench module a module imports, at module level or inside functions."""
    import ast
    import importlib.util

    tree = ast.parse(Path(importlib.util.find_spec(module).origin).read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("viobench"):
            out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("viobench")}
    return out


def test_imports_point_one_way_report_to_plots_to_labels():
    assert "viobench.plots" in _viobench_imports("viobench.report")
    assert not {m for m in _viobench_imports("viobench.plots") if m.startswith("viobench.report")}
    assert _viobench_imports("viobench.labels") <= {"viobench.corruptions", "viobench.corruptions.get_corruption"}
    for m in ("viobench.tables", "viobench.labels"):
        assert not {i for i in _viobench_imports(m) if i.startswith(("viobench.report", "viobench.plots"))}


def test_labels():
    from viobench.labels import paper_level, slug

    assert slug("fig4", "m/x y", "", "embedded-rendered, frames 0:60", "se3") == \
        "fig4_m-x-y_embedded-rendered--frames-0-60_se3"
    assert paper_level("blur") == 3 and paper_level("no-such-corruption") is None


def test_ill_conditioned_ate_rot_is_marked_in_the_figures():
    """fig4 hatches exactly the ATE-rot bars of sequence 04 (s2/s1 = 0.0019, se3); severity curves draw their
    points hollow; both say why in the legend. Without ill-conditioned records nothing is marked."""
    from viobench.plots import ILL_HATCH, fig4, severity_curves
    from viobench.tables import aggregate, records_frame

    recs = grid_records() + [make_record("ukf-vio", c, s, 0, severity=lv) for c in ("blur", "imu_noise")
                             for s in SEQUENCES for lv in (1, 2, 4, 5)]
    metrics = ["ate_trans_m", "ate_rot_deg", "ate_rot_origin_deg"]
    cells = aggregate(records_frame(recs), metrics)
    fig = fig4(cells, "stereo-vo", metrics)
    for ax, m in zip(fig.axes, metrics):
        bars = [p for p in ax.patches if p.get_height() == p.get_height()]  # drawn bars (not NaN)
        hatched = [p for p in bars if p.get_hatch() == ILL_HATCH]
        if m == "ate_rot_deg":  # one bar per condition for 04 (blue, C0), none of 07 and 10
            assert len(hatched) == 7 and all(p.get_facecolor() == bars[0].get_facecolor() for p in hatched)
        else:
            assert not hatched, m
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any(t.startswith("hatched: ATE-rot under an ill-conditioned alignment") for t in legend)
    sev = severity_curves(cells, "ukf-vio", metrics)
    hollow = [ln for ax in sev.axes for ln in ax.get_lines() if ln.get_markerfacecolor() == "white"
              and ln.get_xydata().size]
    assert hollow and all(ln.axes is sev.axes[1] for ln in hollow)
    assert any("hollow:" in t.get_text() for t in sev.legends[0].get_texts())
    for r in recs:
        if r.metrics:
            r.metrics["alignment_conditioning"]["ill_conditioned"] = False
    plain = aggregate(records_frame(recs), metrics)
    fig = fig4(plain, "stereo-vo", metrics)
    assert not [p for ax in fig.axes for p in ax.patches if p.get_hatch()]
    assert not any("hatched" in t.get_text() for t in fig.legends[0].get_texts())
