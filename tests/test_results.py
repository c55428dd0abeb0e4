"""ResultRecord: JSON round trip, validation with clear errors, and the trajectory file formats."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from viobench.data.errors import DataError
from viobench.geometry import make_pose
from viobench.results import SCHEMA_VERSION, RecordError, ResultRecord, jsonable, read_record
from viobench.trajectory_io import check_kitti, kitti_text, read_kitti, read_tum, write_kitti, write_tum


def make_record(state: str = "ok", **kw) -> ResultRecord:
    metrics = None
    if state == "ok":
        metrics = {k: 0.5 for k in ("ate_trans_m", "ate_rot_deg", "rpe_trans_m", "rpe_rot_deg", "t_rel_pct",
                                    "r_rel_deg_per_100m")}
        metrics.update(nees_mean=None, coverage_1sigma=None, coverage_2sigma=None, alignment="se3",
                       averaging="per sequence", units={"ate_trans_m": "m"}, detail={})
    d = dict(
        cell_hash=kw.pop("cell_hash", "ab" * 32), cell_id=kw.pop("cell_id", "m_none_paper_06_s0_abababab"),
        cell={"v": 1}, model={"name": "m", "config": {}, "config_hash": "cd" * 32},
        corruption={"spec": "none", "severity": None, "params": None, "seed": 0, "applied": None},
        dataset={"source": "kitti", "sequence": "06", "checksum": "", "root": "/x", "frames": [0, 10]},
        env={"stereo": False, "image_size": None, "imu_window": 11}, metrics=metrics, alignment="se3",
        timing={"ms_per_frame": 1.0, "env_ms_per_frame": 2.0, "wall_s": 0.1, "peak_mem_mb": 100.0},
        status={"state": state, "reason": None if state == "ok" else "boom", "frame": None},
        versions={"viobench": "0.1.0", "git_commit": "unknown", "python": "3.11", "numpy": np.__version__},
        files={"kitti": None, "tum": None, "plot": None})
    d.update(kw)
    return ResultRecord(**d)


def test_round_trip():
    rec = make_record()
    rec.artifacts["x"] = b"not serialised"
    text = rec.to_json()
    d = json.loads(text)
    assert list(d)[:4] == ["schema_version", "kind", "cell_hash", "cell_id"] and "artifacts" not in d
    back = ResultRecord.from_json(text)
    assert back.to_dict() == rec.to_dict() and back.artifacts == {}
    assert back.ok and back.metric("ate_trans_m") == 0.5 and back.summary()["sequence"] == "06"
    failed = ResultRecord.from_json(make_record("failed").to_json())
    assert not failed.ok and failed.reason == "boom" and failed.metric("ate_trans_m") is None


def test_jsonable_makes_plain_json():
    out = jsonable({"a": np.float32(1.5), "b": np.arange(3), "c": (1, float("nan")), "d": np.int64(2)})
    assert out == {"a": 1.5, "b": [0, 1, 2], "c": [1, None], "d": 2}
    with pytest.raises(TypeError, match="cannot store a object"):
        jsonable(object())


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(kind="something.else"), "not a viobench result record"),
    (lambda d: d.update(schema_version=SCHEMA_VERSION + 1), "newer than this viobench"),
    (lambda d: d.update(schema_version="1"), "schema_version is '1'"),
    (lambda d: d.update(cell_hash="xyz"), "64 hex digits"),
    (lambda d: d.pop("timing"), "'timing' is missing"),
    (lambda d: d["dataset"].pop("checksum"), "'dataset' lacks 'checksum'"),
    (lambda d: d["status"].update(state="maybe"), "status.state is 'maybe'"),
    (lambda d: d["metrics"].pop("t_rel_pct"), "metrics lacks 't_rel_pct'"),
    (lambda d: d["metrics"].update(ate_trans_m="big"), "metrics.ate_trans_m is 'big'"),
    (lambda d: d.update(metrics=None), "'ok' but 'metrics' is not an object"),
])
def test_validation_names_the_problem(mutate, message):
    d = make_record().to_dict()
    mutate(d)
    with pytest.raises(RecordError, match=message):
        ResultRecord.from_dict(d, where="rec.json")


def test_foreign_and_corrupt_files(tmp_path):
    p = tmp_path / "r.json"
    p.write_text('{"schema_version": 1, "kind": "viobench.res')
    with pytest.raises(RecordError, match=r"r\.json: not valid JSON \(line 1"):
        read_record(p)
    p.write_text("[1, 2]")
    with pytest.raises(RecordError, match="top level is a JSON list"):
        read_record(p)
    p.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(RecordError, match="not a text file"):
        read_record(p)
    with pytest.raises(RecordError, match="file not found"):
        read_record(tmp_path / "missing.json")
    rec = make_record("failed", status={"state": "failed", "reason": "", "frame": None})
    with pytest.raises(RecordError, match="without a reason"):
        ResultRecord.from_json(rec.to_json())


def _poses(n: int = 7) -> np.ndarray:
    rng = np.random.default_rng(0)
    return make_pose(Rotation.from_rotvec(rng.normal(0, 0.5, (n, 3))), rng.normal(0, 10, (n, 3)))


def test_kitti_and_tum_files_round_trip(tmp_path):
    P = _poses()
    write_kitti(tmp_path / "a.kitti.txt", P)
    lines = (tmp_path / "a.kitti.txt").read_text().splitlines()
    assert len(lines) == 7 and all(len(line.split()) == 12 for line in lines)
    assert all(tok == repr(float(tok)) for tok in lines[0].split())  # the shortest round-trip repr
    assert np.array_equal(read_kitti(tmp_path / "a.kitti.txt", expected_rows=7)[:, :3], P[:, :3])  # exactly
    assert check_kitti(tmp_path / "a.kitti.txt", expected_rows=7) == []
    t = np.arange(7) * 0.1 + 3.0
    write_tum(tmp_path / "a.tum.txt", t, P)
    t2, P2 = read_tum(tmp_path / "a.tum.txt")
    assert np.allclose(t2, t) and np.allclose(P2, P, atol=1e-8)
    assert not list(tmp_path.glob(".*.tmp"))
    with pytest.raises(ValueError, match="3 timestamps for 7 poses"):
        write_tum(tmp_path / "b.tum.txt", t[:3], P)


def test_kitti_reader_reports_every_bad_line(tmp_path):
    rows = kitti_text(_poses(5)).splitlines()
    rows[1] = rows[1].rsplit(" ", 1)[0]  # 11 numbers
    rows[2] = rows[2].replace(rows[2].split()[3], "abc", 1)
    rows[3] = " ".join(["2.0"] * 12)  # not a rotation
    rows.append(" ".join(["nan"] * 12))
    p = tmp_path / "sub.txt"
    p.write_text("\n".join(rows) + "\n")
    problems = check_kitti(p, expected_rows=5)
    assert len(problems) == 5, problems
    assert "line 2: expected 12 numbers (a 3x4 pose), got 11" in problems[0]
    assert "line 3: cannot parse 'abc' as a number (column 4)" in problems[1]
    assert "line 4: rotation is not orthonormal" in problems[2]
    assert "line 6: non-finite value 'nan'" in problems[3]
    assert "6 poses (expected 5 rows, one per frame)" in problems[4]
    with pytest.raises(DataError, match="line 2: expected 12"):
        read_kitti(p)
    assert len(check_kitti(p, max_problems=2)) == 3 and "and 2 more" in check_kitti(p, max_problems=2)[-1]
    assert "file not found" in check_kitti(tmp_path / "none.txt")[0]
    (tmp_path / "empty.txt").write_text("\n")
    assert "file is empty" in check_kitti(tmp_path / "empty.txt")[0]
    p.write_text(kitti_text(_poses(3)))
    with pytest.raises(DataError, match="3 poses"):
        read_kitti(p, expected_rows=4)
