"""The distribution: package-dir mapping, shipped data with its licence, no top-level `baselines`."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_mapped_packages_import_under_viobench():
    import viobench.baselines
    import viobench.corruptions
    import viobench.leaderboard

    for mod, folder in ((viobench.corruptions, "corruptions"), (viobench.baselines, "baselines"),
                        (viobench.leaderboard, "leaderboard")):
        assert Path(mod.__file__).parent.name in (folder, mod.__name__.rsplit(".", 1)[1])


@pytest.mark.slow
def test_wheel_contents(tmp_path):
    # build from a clean copy: setuptools' build/ folder in a working tree can hold stale files
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns("build", "dist", "*.egg-info", "tests", ".git",
                                                             "__pycache__", "results", "out"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(src)],
                   check=True, capture_output=True)
    wheel = next(tmp_path.glob("viobench-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for must in ("viobench/corruptions/__init__.py", "viobench/baselines/__init__.py",
                 "viobench/leaderboard/__init__.py", "viobench/data/assets/kitti_odometry.tar.xz",
                 "viobench/data/assets/LICENSE-DATA", "viobench/data/assets/LICENSE-CC-BY-NC-SA-3.0.txt",
                 "viobench/baselines/weights/proposed.pt", "viobench/baselines/weights/proposed.json",
                 "viobench/baselines/weights/LICENSE-WEIGHTS"):
        assert must in names, must
    tops = {n.split("/", 1)[0] for n in names if not n.split("/", 1)[0].endswith(".dist-info")}
    assert tops == {"viobench"}, tops
    # 5.6 MB of data + 13.9 MB of fp16 `proposed` weights + the published entries (3610 records; the wheel
    # was 28.3 MB at 2660, 31.8 MB at 3610: about 3.7 KB a record) + code
    assert wheel.stat().st_size < 32_000_000
