"""docs/ADDING_A_MODEL.md followed literally from an empty folder, and the plugin policy with installed packages.

The page's code blocks that name a file become that file, the package is installed with pip (offline, into a
scratch site folder on PYTHONPATH), and every command of its bash blocks and its Python snippets run as
subprocesses in a folder outside the repository. A package whose plugins are broken or clash is installed the
same way: it warns, naming its distribution, and breaks nothing else.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from viobench import registry

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ADDING_A_MODEL.md"
PACKAGE = "viobench-mine"  # the folder of the doc's package, made in the empty folder
TIMEOUT_S = 600


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)


def _named(block: str) -> str | None:
    """The file a code block is, by its first line (`\"\"\"path: ...` or `# path`), or None for a snippet."""
    m = re.match(r'(?:"""|# )([\w/]+\.(?:py|toml))\b', block)
    return m.group(1) if m else None


def _files() -> dict[str, str]:
    """The page's files, by path inside the package folder."""
    return {_named(b): b for b in _blocks("python") + _blocks("toml") if _named(b)}


def _snippets() -> list[str]:
    """The page's Python blocks that are not files (run from the empty folder)."""
    return [b for b in _blocks("python") if not _named(b)]


def _commands() -> list[str]:
    return [line.strip() for b in _blocks("bash") for line in b.splitlines() if line.strip()]


def _pip_install(package_dir: Path, site: Path) -> None:
    """`pip install package_dir`, offline: no index, no dependencies, no build isolation, into `site`.

    It builds a copy, so that no build/ or .egg-info (which importlib.metadata would find) lands in the folder."""
    copy = site.parent / f"{package_dir.name}-build"
    shutil.copytree(package_dir, copy)
    cmd = [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index", "--quiet",
           "--disable-pip-version-check", "--target", str(site), str(copy)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert done.returncode == 0, f"pip install {package_dir} failed:\n{done.stdout}\n{done.stderr}"


def _run(argv: list[str], cwd: Path, site: Path | None) -> subprocess.CompletedProcess:
    """Run `argv` in `cwd` with `site` (if any) as the only PYTHONPATH."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if site is not None:
        env["PYTHONPATH"] = str(site)
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)


def _viobench(command: str, cwd: Path, site: Path | None) -> subprocess.CompletedProcess:
    """A `viobench ...` command line, run as `python -m viobench.cli ...`."""
    argv = shlex.split(command)
    assert argv[0] == "viobench", f"expected a viobench command, got {command!r}"
    return _run([sys.executable, "-m", "viobench.cli", *argv[1:]], cwd, site)


def _warns(stderr: str) -> bool:
    return re.search("warning", stderr, flags=re.I) is not None


def _said(done: subprocess.CompletedProcess) -> str:
    return f"exit {done.returncode}\nstdout:\n{done.stdout}\nstderr:\n{done.stderr}"


def _records(results: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((results / "records").glob("*.json"))]


@pytest.fixture(scope="module")
def doc_package(tmp_path_factory) -> dict[str, Path]:
    """The page's package written into an empty folder from its code blocks, and installed offline."""
    work = tmp_path_factory.mktemp("adding-a-model")
    assert ROOT not in work.parents, "the scratch folder must lie outside the repository"
    pkg = work / PACKAGE
    files = _files()
    assert {"pyproject.toml", "viobench_mine/model.py", "run_mine_dev.py"} <= set(files), sorted(files)
    for path, text in files.items():
        (pkg / path).parent.mkdir(parents=True, exist_ok=True)
        (pkg / path).write_text(text)
    (pkg / "viobench_mine" / "__init__.py").write_text("")  # "an empty viobench_mine/__init__.py"
    installs = [c for c in _commands() if c.startswith("pip install")]
    assert installs == [f"pip install ./{PACKAGE}"], installs
    site = work / "site"
    _pip_install(pkg, site)
    return {"work": work, "package": pkg, "site": site}


def test_doc_pyproject_declares_the_entry_point():
    meta = tomllib.loads(_files()["pyproject.toml"])
    assert meta["project"]["name"] == PACKAGE
    eps = meta["project"]["entry-points"][registry.ENTRY_POINT_GROUP]
    assert eps == {"mine": "viobench_mine.model:register"}


def test_doc_package_installs_and_lists(doc_package):
    """The installed package is found through its entry point: `viobench list models` names its distribution."""
    assert (doc_package["site"] / "viobench_mine" / "model.py").read_text() == _files()["viobench_mine/model.py"]
    (listing,) = [c for c in _commands() if c.startswith("viobench list")]
    done = _viobench(listing, doc_package["work"], doc_package["site"])
    assert done.returncode == 0, _said(done)
    assert re.search(r"^mine\s+requires imu\s+Gyro-integrated heading at a constant forward speed\.\s+"
                     rf"\[{PACKAGE}\]$", done.stdout, flags=re.M), _said(done)
    assert not _warns(done.stderr), _said(done)


@pytest.mark.slow
def test_doc_commands_run_from_an_empty_folder(doc_package, prepared_04):
    """Every command of the page, its results snippet, a rerun, and the script "without a package"."""
    work, site = doc_package["work"], doc_package["site"]
    runs = [c for c in _commands() if c.startswith("viobench run")]
    assert runs == ["viobench run --model mine --sequences 04 --frames 0:30 --results results-mine"], runs
    for command in _commands():
        if command.startswith("viobench"):
            done = _viobench(command, work, site)
            assert done.returncode == 0, f"{command}: {_said(done)}"
            assert not _warns(done.stderr) and "Traceback" not in done.stderr, f"{command}: {_said(done)}"
    assert "ran 1, skipped 0, failed 0" in done.stdout, _said(done)  # the run is the last command
    (rec,) = _records(work / "results-mine")
    assert rec["status"]["state"] == "ok", rec["status"]
    assert rec["model"]["name"] == "mine" and rec["model"]["source"] == PACKAGE
    assert rec["dataset"]["sequence"] == "04" and rec["dataset"]["frames"] == [0, 30]
    assert rec["metrics"]["nees_mean"] is not None  # the page's model reports covariances

    (snippet,) = _snippets()
    done = _run([sys.executable, "-c", snippet], work, site)
    assert done.returncode == 0, _said(done)
    printed = done.stdout.split()
    assert printed[:2] == ["04", "none"], _said(done)
    assert float(printed[2]) == pytest.approx(rec["metrics"]["ate_trans_m"])

    done = _viobench(runs[0], work, site)  # rerun: nothing to do
    assert done.returncode == 0 and "ran 0, skipped 1" in done.stdout, _said(done)

    # "Without a package": from the package folder, with the package installed too, and without it
    bare = work / "uninstalled"
    shutil.copytree(doc_package["package"], bare)
    for folder, with_site in ((doc_package["package"], site), (bare, None)):
        done = _run([sys.executable, "run_mine_dev.py"], folder, with_site)
        assert done.returncode == 0, _said(done)
        assert not _warns(done.stderr), _said(done)  # no clash with the installed "mine"
        assert done.stdout.strip().splitlines()[-1] == "ran 1, skipped 0, failed 0", _said(done)
        (rec,) = _records(folder / "results-dev")
        assert rec["status"]["state"] == "ok" and rec["model"]["name"] == "mine-dev", rec["status"]


# ------------------------------------------------------------------ a package of broken and clashing plugins
BROKEN_PYPROJECT = """\
[build-system]
requires = ["setuptools>=61"]
build-backend = "setuptools.build_meta"

[project]
name = "vb-broken"
version = "0.1.0"

[project.entry-points."viobench.models"]
broken-vio = "vb_broken.broken:Model"
vb-clash = "vb_broken.clash:register"

[project.entry-points."viobench.corruptions"]
smog = "vb_broken.broken:Smog"
blur = "vb_broken.clash:Blur"
"""
BROKEN_MODULE = 'raise RuntimeError("vb_broken is broken on purpose")\n'
CLASH_MODULE = '''\
from viobench.corruptions import ImageCorruption
from viobench.registry import register_model


class Impostor:
    """Not the built-in stereo VO."""


class Blur(ImageCorruption):
    """Not the built-in blur."""


def register():
    register_model("stereo-vo")(Impostor)
'''
BROKEN = "vb_broken is broken on purpose"


@pytest.fixture(scope="module")
def broken_package(tmp_path_factory) -> dict[str, Path]:
    """`vb-broken` installed offline: a model and a corruption that fail to import, and two that clash."""
    work = tmp_path_factory.mktemp("broken-plugins")
    pkg = work / "vb-broken"
    (pkg / "vb_broken").mkdir(parents=True)
    (pkg / "pyproject.toml").write_text(BROKEN_PYPROJECT)
    (pkg / "vb_broken" / "__init__.py").write_text("")
    (pkg / "vb_broken" / "broken.py").write_text(BROKEN_MODULE)
    (pkg / "vb_broken" / "clash.py").write_text(CLASH_MODULE)
    site = work / "site"
    _pip_install(pkg, site)
    empty = work / "empty"
    empty.mkdir()
    return {"work": empty, "site": site}


def _warned(stderr: str, kind: str, entry_point: str, reason: str) -> bool:
    return (f"PluginWarning: viobench: skipped the {kind} plugin entry point {entry_point} of distribution "
            f"'vb-broken': {reason}") in stderr


def test_broken_plugins_leave_listing_working(broken_package):
    work, site = broken_package["work"], broken_package["site"]
    done = _viobench("viobench list models", work, site)
    assert done.returncode == 0 and "Traceback" not in done.stderr, _said(done)
    assert re.search(r"^stereo-vo\s+requires stereo\s+Frame-to-frame stereo VO", done.stdout, flags=re.M), _said(done)
    assert "vb-broken" not in done.stdout and "broken-vio" not in done.stdout, _said(done)
    assert _warned(done.stderr, "model", "broken-vio = vb_broken.broken:Model",
                   f"it failed to load: RuntimeError: {BROKEN}; asking for model 'broken-vio' raises this error"), \
        _said(done)
    assert _warned(done.stderr, "model", "vb-clash = vb_broken.clash:register",
                   "it registers model 'stereo-vo', which is already registered (by viobench (viobench.baselines."), \
        _said(done)

    done = _viobench("viobench list corruptions", work, site)
    assert done.returncode == 0 and "Traceback" not in done.stderr, _said(done)
    assert re.search(r"^blur\s+\S", done.stdout, flags=re.M) and "Not the built-in blur" not in done.stdout
    assert "smog" not in done.stdout, _said(done)
    assert _warned(done.stderr, "corruption", "smog = vb_broken.broken:Smog",
                   f"it failed to load: RuntimeError: {BROKEN}"), _said(done)
    assert _warned(done.stderr, "corruption", "blur = vb_broken.clash:Blur",
                   "it registers corruption 'blur', which is already registered (by viobench.corruptions.image."), \
        _said(done)


def test_asking_for_a_broken_plugin_names_it(broken_package):
    work, site = broken_package["work"], broken_package["site"]
    done = _viobench("viobench run --model broken-vio --sequences 04 --frames 0:5 --quiet", work, site)
    assert done.returncode == 2 and "Traceback" not in done.stderr, _said(done)
    assert ("viobench: error: model 'broken-vio' comes from the model plugin entry point broken-vio = "
            "vb_broken.broken:Model of distribution 'vb-broken', which was skipped: it failed to load: "
            f"RuntimeError: {BROKEN}") in done.stderr, _said(done)
    done = _viobench("viobench run --model stereo-vo --corruption smog --sequences 04 --frames 0:5 --quiet", work, site)
    assert done.returncode == 2 and "Traceback" not in done.stderr, _said(done)
    assert ("corruption 'smog' comes from the corruption plugin entry point smog = vb_broken.broken:Smog of "
            f"distribution 'vb-broken', which was skipped: it failed to load: RuntimeError: {BROKEN}") in done.stderr, \
        _said(done)
    assert not (work / "results").exists()


@pytest.mark.slow
def test_broken_plugins_leave_running_working(broken_package, prepared_04):
    work, site = broken_package["work"], broken_package["site"]
    done = _viobench("viobench run --model stereo-vo --frames 0:5 --sequences 04 --results stereo --quiet", work, site)
    assert done.returncode == 0 and "Traceback" not in done.stderr, _said(done)
    assert _warned(done.stderr, "model", "broken-vio = vb_broken.broken:Model", "it failed to load"), _said(done)
    (rec,) = _records(work / "stereo")
    assert rec["status"]["state"] == "ok", rec["status"]
    assert rec["model"]["name"] == "stereo-vo" and rec["model"]["source"] == "viobench"
