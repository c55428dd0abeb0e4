"""Build hook: the wheel ships `leaderboard/entries/*.json` as one `entries.tar.gz` (see leaderboard/entries_archive.py)."""

import importlib.util
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _archive_module():
    spec = importlib.util.spec_from_file_location("_viobench_entries_archive", ROOT / "leaderboard" / "entries_archive.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class BuildPyWithEntries(build_py):
    """build_py, plus `viobench/leaderboard/entries.tar.gz` made from `leaderboard/entries/` (not in editable mode)."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):  # an editable install reads leaderboard/entries/ in place
            return
        mod = _archive_module()
        out = Path(self.build_lib) / "viobench" / "leaderboard" / mod.ARCHIVE
        n = mod.write_archive(ROOT / "leaderboard" / mod.FOLDER, out)
        self.announce(f"archived {n} published records into {out}", level=2)


setup(cmdclass={"build_py": BuildPyWithEntries})
