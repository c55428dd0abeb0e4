"""The named protocols: their grids, which records belong to them, and `viobench run --protocol`."""

from __future__ import annotations

import pytest

from viobench.corruptions import build_configs
from viobench.protocols import PROTOCOLS, get_protocol


def test_grids_have_the_issue_sizes():
    assert PROTOCOLS["paper"].cells_per_model == 63  # (clean + 6) x 3 sequences x 3 seeds
    assert PROTOCOLS["full"].cells_per_model == 279  # (clean + 6 x 5 severities) x 3 x 3
    assert set(PROTOCOLS["paper"].conditions()) < set(PROTOCOLS["full"].conditions())  # full contains paper
    for c in PROTOCOLS["paper"].corruptions:  # level 3 is the paper's setting: one cell, severity None
        assert build_configs(c, 3, None) == build_configs(c, None, None)
    with pytest.raises(ValueError, match="unknown protocol 'x'; one of paper, full"):
        get_protocol("x")


def _record(spec="blur", severity=None, sequence="04", seed=0, source="embedded-rendered", frames=None, **kw):
    return {"corruption": {"spec": spec, "severity": severity, "seed": seed, "params": None},
            "dataset": {"source": source, "sequence": sequence, "frames": frames, "n_frames": 271},
            "alignment": kw.get("alignment", "se3")}


def test_membership():
    paper, full = PROTOCOLS["paper"], PROTOCOLS["full"]
    assert paper.key(_record()) == ("blur", None, "04", 0) == full.key(_record())
    assert paper.key(_record(severity=3)) == ("blur", None, "04", 0)  # blur@3 is blur
    assert paper.key(_record(severity=5)) is None and full.key(_record(severity=5)) == ("blur", 5, "04", 0)
    assert paper.key(_record(spec="none")) == ("none", None, "04", 0)
    assert paper.key(_record(frames=[0, 271])) is not None  # the whole sequence, said explicitly
    for bad in (_record(seed=3), _record(sequence="00"), _record(source="kitti"), _record(frames=[0, 60]),
                _record(spec="blur+imu_noise"), _record(alignment="sim3")):
        assert paper.key(bad) is None and full.key(bad) is None


@pytest.mark.parametrize("extra", [["--corruption", "blur"], ["--seeds", "0"], ["--dataset", "kitti", "--root", "x"]])
def test_cli_protocol_fixes_the_grid(tmp_path, capsys, extra):
    from viobench.cli import main

    out = tmp_path / "out"
    assert main(["run", "--model", "imu-only", "--protocol", "paper", "--results", str(out), *extra]) == 2
    assert "--protocol paper fixes the grid" in capsys.readouterr().err
    assert not out.exists()
