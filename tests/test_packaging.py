"""Packaging: one version source, the wheel's metadata and files, docstring examples,
optional components that say what to install."""

from __future__ import annotations

import doctest
import importlib
import pkgutil
import subprocess
import sys

import pytest
import tomllib
from conftest import ROOT

import soundgeom
from soundgeom.errors import MissingDependencyError
from soundgeom.pipeline.cli import main

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_one_version_source(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"soundgeom {soundgeom.__version__}"
    project = PYPROJECT["project"]
    assert "version" not in project and project["dynamic"] == ["version"]
    attr = PYPROJECT["tool"]["setuptools"]["dynamic"]["version"]["attr"]
    assert attr == "soundgeom.__version__"
    from soundgeom import pipeline

    assert pipeline.__version__ is soundgeom.__version__


def test_version_of_the_installed_command():
    out = subprocess.run(
        [sys.executable, "-m", "soundgeom", "--version"], capture_output=True, text=True
    )
    assert out.returncode == 0 and out.stdout.split() == ["soundgeom", soundgeom.__version__]


def test_metadata_licence_and_data_files():
    project = PYPROJECT["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "soundgeom developers" in text
    assert "Typing :: Typed" in project["classifiers"] and project["keywords"]
    assert (ROOT / "py.typed").is_file()
    data = PYPROJECT["tool"]["setuptools"]["package-data"]["soundgeom"]
    assert "py.typed" in data
    # every bundled file matches a package-data pattern (so the wheel carries it)
    files = [p for p in (ROOT / "fixtures").rglob("*") if p.is_file()]
    assert files and all(any(p.relative_to(ROOT).match(g) for g in data) for p in files)
    # the test extra brings the optional components the tests use
    extras = project["optional-dependencies"]
    assert "soundgeom[synth]" in extras["test"]
    assert any(d.startswith("pyroomacoustics") for d in extras["synth"])
    assert not any(d.startswith("pyroomacoustics") for d in project["dependencies"])


# -- docstring examples ------------------------------------------------------------------
def _modules() -> list[str]:
    names = ["soundgeom"] + [
        m.name
        for m in pkgutil.walk_packages(soundgeom.__path__, "soundgeom.")
        if not m.name.endswith("__main__")
    ]
    finder = doctest.DocTestFinder()
    return [n for n in names if any(t.examples for t in finder.find(importlib.import_module(n)))]


MODULES = _modules()


def test_docstring_examples_are_found():
    """Guards the discovery below: the solvers, detectors and pipeline all have examples."""
    assert len(MODULES) >= 20
    assert {"soundgeom.solvers.toa.calibrate", "soundgeom.detectors.stream"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    flags = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
    res = doctest.testmod(importlib.import_module(name), optionflags=flags, report=True)
    assert res.failed == 0, f"{res.failed} of {res.attempted} examples failed in {name}"


# -- optional components -----------------------------------------------------------------
@pytest.fixture
def no_pyroomacoustics(monkeypatch):
    """Import as if pyroomacoustics were not installed (its sys.modules entry None), with
    the modules that import it forgotten so that they are imported again."""
    import soundgeom.pipeline.synth as synth

    monkeypatch.setitem(sys.modules, "pyroomacoustics", None)
    for sub in ("rooms", "scenarios"):
        monkeypatch.delitem(sys.modules, f"soundgeom.pipeline.synth.{sub}", raising=False)
        monkeypatch.delattr(synth, sub, raising=False)


@pytest.mark.parametrize(
    "argv",
    [["synth", "claps", "--seed", "1"], ["reproduce", "table-audio", "--quick"]],
    ids=["synth", "reproduce-simulated"],
)
def test_missing_optional_package_is_a_one_line_hint(no_pyroomacoustics, tmp_path, capsys, argv):
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "internal error" not in err
    assert "pyroomacoustics" in err and "pip install 'soundgeom[synth]'" in err


def test_missing_optional_package_leaves_the_rest_working(no_pyroomacoustics, tmp_path):
    """The real-data reproductions and the demo need no room simulation."""
    assert main(["reproduce", "table-experiment", "-q", "--out", str(tmp_path)]) == 0


def test_require():
    from soundgeom._optional import require

    assert require("json", extra="synth") is importlib.import_module("json")
    with pytest.raises(MissingDependencyError, match=r"pip install 'soundgeom\[x\]'") as e:
        require("no_such_module_soundgeom", extra="x")
    assert isinstance(e.value, ImportError)


def test_every_subpackage_is_in_the_wheel():
    """pyproject lists the packages by hand (the root is the package): none may be missing."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cfg = tomllib.loads((root / "pyproject.toml").read_text())
    listed = set(cfg["tool"]["setuptools"]["packages"])
    found = {"soundgeom"} | {
        "soundgeom." + ".".join(p.parent.relative_to(root).parts)
        for top in ("detectors", "solvers", "pipeline")
        for p in (root / top).rglob("__init__.py")
    }
    assert found == listed, (found - listed, listed - found)
