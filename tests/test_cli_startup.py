"""Start-up of the command line: no heavy module is imported to list or register commands.

Counts imports (``sys.modules`` in a fresh interpreter), not time; the CPU time is
measured by ``scripts/bench_startup.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from soundgeom.pipeline import cli

HEAVY = ("scipy.optimize", "scipy.sparse", "matplotlib", "numpy", "distributed")


def _modules_after(code: str) -> set[str]:
    script = textwrap.dedent(code) + textwrap.dedent(
        """
        import json, sys
        print("MODULES=" + json.dumps(sorted(sys.modules)))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True
    ).stdout
    line = next(x for x in out.splitlines() if x.startswith("MODULES="))
    return set(json.loads(line.removeprefix("MODULES=")))


def _heavy(mods: set[str]) -> list[str]:
    return sorted(m for m in mods if any(m == h or m.startswith(h + ".") for h in HEAVY))


def test_import_cli_imports_no_heavy_module():
    mods = _modules_after("import soundgeom.pipeline.cli")
    assert "soundgeom.pipeline.cli" in mods
    assert _heavy(mods) == []


@pytest.mark.parametrize("flag", ["--help", "--version"])
def test_help_and_version_import_no_heavy_module(flag):
    mods = _modules_after(
        f"""
        import contextlib, io
        from soundgeom.pipeline.cli import main
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                main([{flag!r}])
            except SystemExit:
                pass
        """
    )
    assert _heavy(mods) == []
    assert not any(m.startswith("soundgeom.pipeline.commands.") for m in mods)


def test_choosing_a_command_imports_it():
    """The check above can fail: a chosen command does import its module (and numpy)."""
    mods = _modules_after(
        """
        from soundgeom.pipeline.cli import build_parser
        build_parser().parse_args(["solve", "toa", "D.csv"])
        """
    )
    assert "soundgeom.pipeline.commands.solve" in mods
    assert "soundgeom.pipeline.commands.process" not in mods
    assert "numpy" in mods


def _listed(parser) -> dict[str, str]:
    sub = next(a for a in parser._actions if isinstance(a, cli._LazyCommands))
    return {a.dest: a.help for a in sub._choices_actions}


def test_help_lists_every_command_with_the_modules_own_help(capsys):
    placeholders = _listed(cli.build_parser())
    assert list(placeholders) == list(cli.COMMANDS)
    loaded = _listed(cli.build_parser(load=True))
    assert list(loaded) == list(cli.COMMANDS)  # same order after loading
    assert loaded == placeholders  # the table in cli.py says what each module registers
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in text


def test_options_after_a_lazily_loaded_command():
    args = cli.build_parser().parse_args(["solve", "tdoa", "Z.csv", "-q", "-v"])
    assert args.quiet and args.verbose == 1 and args.func is not None
    args = cli.build_parser().parse_args(["-q", "process", "--no-plots"])
    assert args.quiet and args.no_plots
    with pytest.raises(SystemExit) as exc:
        cli.build_parser().parse_args(["nosuchcommand"])
    assert exc.value.code == 2
