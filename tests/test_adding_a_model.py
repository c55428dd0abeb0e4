"""docs/ADDING_A_MODEL.md, followed literally: its code becomes a package, its pyproject's entry point is
served by a stubbed `importlib.metadata.entry_points`, and its commands run from a scratch folder."""

from __future__ import annotations

import importlib.metadata
import re
import shlex
import sys
import tomllib
from pathlib import Path

import pytest

from viobench import registry

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ADDING_A_MODEL.md"


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)


def _commands() -> list[str]:
    return [line.strip() for b in _blocks("bash") for line in b.splitlines() if line.strip()]


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """The doc's package installed in a scratch folder, its entry point served by a stub."""
    code = _blocks("python")[0]
    first = code.strip().splitlines()[0]
    module_path = re.search(r"(\w+)/(\w+)\.py", first)
    assert module_path, f"the model block should start by naming its file, got {first!r}"
    pkg, mod = module_path.groups()
    (tmp_path / "site" / pkg).mkdir(parents=True)
    (tmp_path / "site" / pkg / "__init__.py").write_text("")
    (tmp_path / "site" / pkg / f"{mod}.py").write_text(code)
    monkeypatch.syspath_prepend(str(tmp_path / "site"))

    meta = tomllib.loads(_blocks("toml")[0])
    eps = meta["project"]["entry-points"][registry.ENTRY_POINT_GROUP]
    stub = [importlib.metadata.EntryPoint(name=n, value=v, group=registry.ENTRY_POINT_GROUP) for n, v in eps.items()]
    real = importlib.metadata.entry_points

    def entry_points(**params):
        if params.get("group") == registry.ENTRY_POINT_GROUP:
            return importlib.metadata.EntryPoints(stub)
        return real(**params)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    registry.list_models()  # the built-ins first, so only the plugin registers below
    registry.reload_entry_points()
    yield {"names": list(eps), "package": pkg, "meta": meta}
    for n in eps:
        registry.unregister_model(n)
    for m in [m for m in sys.modules if m == pkg or m.startswith(pkg + ".")]:
        del sys.modules[m]
    monkeypatch.undo()
    registry.reload_entry_points()


def test_doc_entry_point_registers_the_model(plugin, capsys):
    assert plugin["names"] == ["mine"]
    entry = registry.get_model_entry("mine")
    assert entry.requires == ("imu",)
    assert entry.source == f"{plugin['package']}.model"  # the stub has no distribution: the module names it
    assert entry.defaults == {"speed_mps": 8.0}
    assert "Gyro-integrated" in entry.description
    model = registry.create_model("mine", speed_mps=10.0)
    assert model.speed == 10.0

    from viobench.cli_run import main

    assert "viobench list models" in _commands()
    assert main(["list", "models"]) == 0
    assert re.search(r"^mine\s+requires imu", capsys.readouterr().out, flags=re.M)


def test_doc_commands_run(plugin, tmp_path, monkeypatch, capsys):
    """The doc's KITTI-root command, then its Python snippet reading the results, from a scratch folder."""
    from viobench.cli_run import main

    work = tmp_path / "work"
    (work / "tests" / "data").mkdir(parents=True)
    (work / "tests" / "data" / "kitti_mini").symlink_to(ROOT / "tests" / "data" / "kitti_mini")
    monkeypatch.chdir(work)
    cmd = next(c for c in _commands() if "--dataset kitti" in c)
    argv = shlex.split(cmd)
    assert argv[:2] == ["viobench", "run"]
    assert main(argv[1:] + ["--quiet"]) == 0
    out = capsys.readouterr().out
    assert "ran 1, skipped 0, failed 0" in out, out

    from viobench.store import ResultStore

    store = ResultStore(work / "results-mine")
    (rec,) = store.records()
    assert rec.ok and rec.model["name"] == "mine" and rec.dataset["sequence"] == "06"
    assert rec.dataset["frames"] == [0, 40]
    assert rec.metrics["nees_mean"] is not None  # the doc's model reports covariances
    for key in ("kitti", "tum", "plot"):
        assert (work / "results-mine" / rec.files[key]).is_file()
    store.close()

    snippet = _blocks("python")[1]
    exec(compile(snippet, "ADDING_A_MODEL.md", "exec"), {})
    printed = capsys.readouterr().out.split()
    assert printed[:2] == ["06", "none"]
    assert float(printed[2]) == pytest.approx(rec.metrics["ate_trans_m"])

    assert main(argv[1:] + ["--quiet"]) == 0  # rerun: nothing to do
    assert "ran 0, skipped 1" in capsys.readouterr().out
