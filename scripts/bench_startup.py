"""Benchmark the command line's start-up: CPU time of ``soundgeom --help`` and ``--version``.

Usage: ``python scripts/bench_startup.py [--runs N] [--no-write]``. Each command runs
``N`` times (default 15) in a fresh interpreter, interleaved with the baseline
``python -c pass``; the CPU time (user + system) of each child comes from
``getrusage(RUSAGE_CHILDREN)`` and the median is reported, with the median above the
baseline. A third row, *every command registered*, imports all command modules as the
command line did before it registered them lazily (``build_parser(load=True)``), as a
reference in the same run. Target: ``--help`` and ``--version`` <= 0.2 s CPU above
``python -c pass``. Writes the ``startup`` section of ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine, table, write_section

TARGET_S = 0.2


def _soundgeom() -> list[str]:
    """The ``soundgeom`` console script of this interpreter, else ``python -m soundgeom``."""
    script = Path(sys.executable).parent / "soundgeom"
    if script.exists() or shutil.which("soundgeom") == str(script):
        return [str(script)]
    return [sys.executable, "-m", "soundgeom"]


def cpu_seconds(cmd: list[str]) -> float:
    """User + system CPU time of one run of ``cmd`` (output discarded), seconds."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=15, help="runs per command (median)")
    ap.add_argument("--no-write", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args()
    sg = _soundgeom()
    cmds = {
        "python -c pass (baseline)": [sys.executable, "-c", "pass"],
        "soundgeom --help": [*sg, "--help"],
        "soundgeom --version": [*sg, "--version"],
        "every command registered (before: eager imports)": [
            sys.executable,
            "-c",
            "from soundgeom.pipeline.cli import build_parser; build_parser(load=True)",
        ],
    }
    times: dict[str, list[float]] = {k: [] for k in cmds}
    for _ in range(args.runs):  # interleaved: the machine's load hits every row alike
        for name, cmd in cmds.items():
            times[name].append(cpu_seconds(cmd))
    base = statistics.median(times["python -c pass (baseline)"])
    rows = []
    for name, ts in times.items():
        med = statistics.median(ts)
        above = med - base
        target = "" if "soundgeom -" not in name else ("yes" if above <= TARGET_S else "NO")
        rows.append([name, f"{med:.3f}", f"{min(ts):.3f}", f"{above:+.3f}", target])
    headers = ["command", "CPU median (s)", "CPU min (s)", "above baseline (s)",
               f"<= {TARGET_S} s above"]  # fmt: skip
    body = (
        "## Command-line start-up (`scripts/bench_startup.py`)\n\n"
        f"{machine()}; CPU time (user + system) of a fresh process, median of {args.runs} "
        "interleaved runs.\nBaseline: `python -c pass` in the same run. Commands are "
        "registered lazily (a command's module is imported when it runs); the last row "
        "imports every command module, as the command line did before.\n\n" + table(headers, rows)
    )
    print(body)
    if not args.no_write:
        write_section("startup", body)


if __name__ == "__main__":
    main()
