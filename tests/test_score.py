"""Trajectory files that reproduce the record: exact round trips, and `viobench score` rescoring a stored grid."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viobench import cli, registry
from viobench.cli_score import TOLERANCE, compare, relative_difference, rescore
from viobench.geometry import make_pose
from viobench.registry import Estimate, register_model, unregister_model
from viobench.trajectory_io import kitti_text, read_kitti, tum_text

MINI = Path(__file__).parent / "data" / "kitti_mini"
MODEL = "t-score-wobble"
FRAMES = (5, 45)
NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")  # what C's strtod / fscanf("%lf") reads


class Wobble:
    """Forward at about 1 m a frame along a gentle, seed-dependent wobbling arc, with a covariance."""

    def reset(self, info, seed):
        self.rng = np.random.default_rng(seed)

    def step(self, obs):
        r = self.rng.normal(0, 1, 6)
        return Estimate(np.array([0.01 * r[0], 0.01 * r[1], 1.0 + 0.05 * r[2], 1e-3 * r[3], 0.02 + 1e-3 * r[4],
                                  1e-3 * r[5]]), np.diag([1e-4, 1e-4, 1e-2, 1e-6, 1e-6, 1e-6]))


def awkward_poses(n: int = 40) -> np.ndarray:
    """Poses whose numbers need all 17 significant digits, plus tiny, huge, zero and negative-zero values."""
    rng = np.random.default_rng(3)
    P = make_pose(Rotation.from_rotvec(rng.normal(0, 1.0, (n, 3))).as_matrix(), rng.normal(0, 1, (n, 3)) * 10.0 **
                  rng.integers(-8, 9, (n, 1)))
    P[0] = np.eye(4)
    P[1, :3, 3] = (1 / 3, -0.0, 5e-324)
    P[2, :3, 3] = (123456789.12345679, 1e-300, -2.5e15)
    return P


def test_kitti_file_round_trips_exactly(tmp_path):
    P = awkward_poses()
    text = kitti_text(P)
    assert all(NUMBER.match(tok) for tok in text.split()), "a token a %lf reader cannot read"
    (tmp_path / "a.txt").write_text(text)
    back = read_kitti(tmp_path / "a.txt", expected_rows=len(P))
    assert back.dtype == np.float64 and np.array_equal(back, P)  # bit for bit, not approximately
    assert np.array_equal(np.loadtxt(tmp_path / "a.txt").reshape(-1, 3, 4), P[:, :3, :4])  # an independent reader
    assert "%.6e" not in text and len(text.split()) == 12 * len(P)


def test_tum_file_round_trips_exactly():
    P = awkward_poses()
    t = 1e9 + np.cumsum(np.full(len(P), 0.1036))  # a large time with a fine step
    text = tum_text(t, P)
    rows = np.array([[float(tok) for tok in line.split()] for line in text.splitlines()])
    assert all(NUMBER.match(tok) for tok in text.split())
    q = Rotation.from_matrix(P[:, :3, :3]).as_quat()
    q[q[:, 3] < 0] *= -1.0
    assert np.array_equal(rows[:, 0], t) and np.array_equal(rows[:, 1:4], P[:, :3, 3])
    assert np.array_equal(rows[:, 4:], q)


def test_relative_difference():
    assert relative_difference(1.0, 1.0) == 0.0 and relative_difference(0.0, 1e-13) == 0.0  # a zero's noise
    assert relative_difference(2.0, 2.0 * (1 + 1e-6)) == pytest.approx(1e-6 / (1 + 1e-6), rel=1e-9)
    assert relative_difference(1.0, float("nan")) == np.inf
    worst, where, n = compare({"a": 1.0, "b": {"c": [2.0, 3.0]}, "nees_mean": 9.0, "s": "x"},
                              {"a": 1.0, "b": {"c": [2.0, 3.3]}, "nees_mean": 1.0, "new": 5.0})
    assert where == "b.c[1]" and worst == pytest.approx(0.3 / 3.3) and n == 3   # NEES is not in the files
    assert compare({"a": 1.0}, {})[0] == np.inf  # a stored number that is not recomputed


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """A stored grid of two seeds of a model with covariances on kitti_mini 06, frames 5:45."""
    from viobench.grid import make_cells, run_grid

    registry.list_models()
    register_model(MODEL, override=True)(Wobble)
    out = tmp_path_factory.mktemp("grid")
    try:
        cells = make_cells([MODEL], ["none"], sequences=["06"], seeds=(0, 1), dataset="kitti", root=MINI,
                           frames=FRAMES, progress=False)
        summary = run_grid(cells, out, progress=False)
    finally:
        unregister_model(MODEL)
    assert len(summary.records) == 2 and all(r.ok for r in summary.records), [r.reason for r in summary.records]
    return out, summary.records


def test_rescoring_a_stored_cell_reproduces_its_metrics(grid):
    out, records = grid
    for rec in records:
        assert rec.dataset["frames"] == list(FRAMES)
        assert rec.metrics["nees_mean"] is not None and "alignment_conditioning" in rec.metrics
        new = rescore(rec, out / "trajectories")
        worst, where, n = compare(rec.metrics, new)
        assert worst <= TOLERANCE, (where, worst)
        assert n > 100  # the flat metrics, every statistic, the KITTI segments, the alignment, the conditioning
        for k in ("ate_trans_m", "ate_rot_deg", "ate_rot_origin_deg", "rpe_trans_m", "rpe_rot_deg"):
            assert new[k] == pytest.approx(rec.metrics[k], rel=TOLERANCE)


def score_cli(*argv: str) -> int:
    """`viobench score ARGV` through its own parser (the other subcommands are not needed here)."""
    import argparse

    from viobench.cli_score import add_parser

    ap = argparse.ArgumentParser(prog="viobench")
    add_parser(ap.add_subparsers(dest="command"))
    args = ap.parse_args(["score", *argv])
    return args.func(args)


def test_score_command(grid, tmp_path, capsys):
    assert "viobench.cli_score" in cli.PLUGGED_COMMANDS
    out, records = grid
    traj = out / "trajectories"
    assert score_cli("--trajectories", str(traj), "--results", str(out)) == 0
    text = capsys.readouterr().out
    for rec in records:
        assert f"{rec.cell_id}: reproduced: largest relative difference" in text
    assert "NEES/coverage not checked" in text and "2 of 2 record(s) reproduced to 1e-09 relative" in text

    # the files of the old format (%.6e) cannot reproduce the record: the command says so and exits 1
    copy = tmp_path / "six"
    copy.mkdir()
    for p in traj.glob("*.kitti.txt"):
        P = read_kitti(p)
        (copy / p.name).write_text("".join(" ".join(f"{v:.6e}" for v in row[:3].ravel()) + "\n" for row in P))
    assert score_cli("--trajectories", str(copy), "--results", str(out)) == 1
    text = capsys.readouterr().out
    assert text.count(": DIFFERS: largest relative difference") == 2 and "; 2 not" in text

    # a missing file is not a reproduction either
    gone = tmp_path / "gone"
    gone.mkdir()
    assert score_cli("--trajectories", str(gone), "--results", str(out)) == 1
    assert capsys.readouterr().out.count("NOT REPRODUCED") == 2
    with pytest.raises(ValueError, match="not a folder"):  # `viobench` prints it and exits 2
        score_cli("--trajectories", str(tmp_path / "nowhere"), "--results", str(out))
