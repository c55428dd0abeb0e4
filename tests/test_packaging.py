"""The distribution: package-dir mapping, shipped data with its licence, no top-level `baselines`."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import tarfile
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
    # the published records travel as one archive holding exactly the source tree's files
    assert not [n for n in names if n.startswith("viobench/leaderboard/entries/")]
    with zipfile.ZipFile(wheel) as z, tarfile.open(fileobj=io.BytesIO(z.read("viobench/leaderboard/entries.tar.gz"))) as tf:
        packed = {m.name: tf.extractfile(m).read() for m in tf}
    assert packed == {p.name: p.read_bytes() for p in (REPO / "leaderboard" / "entries").glob("*.json")}
    # 5.6 MB of data + 13.9 MB of fp16 `proposed` weights + the published entries + code. Per-file deflated,
    # the entries cost about 3.7 KB a record (31.8 MB at 3610 records); as one tar.gz about 1.2 KB a record
    # (4.5 MB at 3610 records, 5.0 MB and a 23.6 MB wheel at 4043, 5.3 MB and a 23.9 MB wheel at 4306)
    assert wheel.stat().st_size < 27_000_000
    # installed, the wheel finds its records: unpacked once into the cache
    target, cache = tmp_path / "site", tmp_path / "cache"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    code = ("import viobench.leaderboard.entries_archive as ea; d = ea.entries_dir(); "
            "print(ea.__file__); print(d); print(len(list(d.glob('*.json'))))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(target), "VIOBENCH_CACHE": str(cache)}).stdout.split("\n")
    assert Path(out[0]).is_relative_to(target) and Path(out[1]).parent == cache / "leaderboard"
    assert int(out[2]) == len(packed)
