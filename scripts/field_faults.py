"""Issue 12 fault-injection table: every numbered item, the case, and its outcome now.

Each case is a real recording folder (the bundled demo, or ``soundgeom synth claps`` at
16 kHz) with one fault injected, run through the command line in-process; the row gives
the exit code, the first warning or error line and the microphones' RMSE against the
reference (centimetres). ``python scripts/field_faults.py`` prints the markdown table;
``--write`` also writes it into ``docs/field-faults.md`` (between the table markers).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import logging
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import soundfile as sf

from soundgeom.pipeline.cli import main
from soundgeom.pipeline.process import DEMO
from soundgeom.pipeline.synth import make_scenario

DOC = Path(__file__).resolve().parents[1] / "docs" / "field-faults.md"
BEGIN, END = "<!-- table: begin -->", "<!-- table: end -->"


def run(argv: list[str]) -> tuple[int, str, str]:
    """Exit code, stdout, and the warnings / error lines of one CLI call."""
    log = io.StringIO()
    h = logging.StreamHandler(log)
    logging.getLogger("soundgeom").addHandler(h)
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
    finally:
        logging.getLogger("soundgeom").removeHandler(h)
    lines = [ln for ln in (err.getvalue() + log.getvalue()).splitlines() if ln.strip()]
    seen = list(dict.fromkeys(ln for ln in lines if "warning" in ln or "error" in ln))
    return rc, out.getvalue(), " / ".join(seen)


def rmse(stdout: str) -> str:
    for line in stdout.splitlines():
        if "RMSE vs reference, mics (cm)" in line:
            return line.split()[-1]
    return "—"


def copy_with(src: Path, dest: Path, *, audio=None, session=None, reference=None) -> Path:
    shutil.copytree(src, dest)
    if audio is not None:
        x, fs = sf.read(src / "audio.flac")
        sf.write(dest / "audio.flac", audio(x.copy()), fs, subtype="PCM_24")
    if session is not None:
        (dest / "session.toml").write_text(session((dest / "session.toml").read_text()))
    if reference is not None:
        rows = list(csv.DictReader(open(dest / "reference.csv")))
        reference(rows)
        with open(dest / "reference.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return dest


def _col(op):
    def f(x):
        op(x)
        return x

    return f


def _ref_x(name, value):
    def f(rows):
        for r in rows:
            if r["name"] == name:
                r["x"] = value(float(r["x"]))

    return f


def _swap_rows(rows):
    a, b = rows[2], rows[4]
    for k in "xyz":
        a[k], b[k] = b[k], a[k]


def _scale_mics(rows):
    for r in rows[:7]:
        r["x"] = str(100 * float(r["x"]))


def cases(tmp: Path):
    """(item, case, folder or argv) for every case run."""
    claps = tmp / "claps"
    make_scenario("claps", claps, seed=0, fs=16000, max_order=3)

    def c(name, **kw):
        return copy_with(claps, tmp / name, **kw)

    def d(name, **kw):
        return copy_with(DEMO, tmp / name, **kw)

    def swap_ch(x):
        x[:, [2, 4]] = x[:, [4, 2]]

    yield 0, "baseline: synth claps, 8 mics, 16 kHz", claps
    yield 0, "baseline: demo (7 table mics, 4 speakers)", DEMO
    yield 1, "polarity inverted (mic3, claps)", c("inv", audio=_col(lambda x: x.__setitem__(
        (slice(None), 2), -x[:, 2])))  # fmt: skip
    yield 2, "silent channel (mic4 zero, claps)", c("sil", audio=_col(
        lambda x: x.__setitem__((slice(None), 3), 0.0)))  # fmt: skip
    yield (
        2,
        "microphones = [0,1,2,4,5,6,7] by hand (claps)",
        c("sub", session=lambda t: t + "\nmicrophones = [0, 1, 2, 4, 5, 6, 7]\n"),
    )
    yield 3, "duplicated channel (mic6 = mic5, claps)", c("dup", audio=_col(
        lambda x: x.__setitem__((slice(None), 5), x[:, 4])))  # fmt: skip
    yield 3, "swapped channels (mic3 <-> mic5, claps)", c("swapch", audio=_col(swap_ch))
    yield (
        4,
        "start_s 10 ms early (spk2, demo)",
        d("early", session=lambda t: t.replace("start_s = 1.9", "start_s = 1.89", 1)),
    )
    yield (
        4,
        "start_s 1 ms early (spk2, demo)",
        d("early1", session=lambda t: t.replace("start_s = 1.9", "start_s = 1.899", 1)),
    )
    yield (
        4,
        "start_s 50 ms late (spk2, demo)",
        d("late", session=lambda t: t.replace("start_s = 1.9", "start_s = 1.95", 1)),
    )
    yield (
        4,
        "start_s 10 ms late (spk3, demo)",
        d("late10", session=lambda t: t.replace("start_s = 3.5", "start_s = 3.51", 1)),
    )
    yield (
        4,
        "wrong loopback channel (loopback = 6, demo)",
        d("loop", session=lambda t: "loopback = 6\n" + t),
    )
    yield 5, "speed_of_sound = 1 (demo)", d("c1", session=lambda t: t.replace("343.0", "1"))
    yield 5, "speed_of_sound = 1e9 (demo)", d("c9", session=lambda t: t.replace("343.0", "1e9"))
    yield 5, "temperature_c = 68 (demo)", d("t68", session=lambda t: t.replace(
        "speed_of_sound = 343.0", "temperature_c = 68"))  # fmt: skip
    yield 6, "reference: mic3 x in cm (demo)", d("cm", reference=_ref_x("mic3", lambda x: 100 * x))
    yield (
        6,
        "reference: mic1 x = 1e300 (demo)",
        d("huge", reference=_ref_x("mic1", lambda x: 1e300)),
    )
    yield 6, "reference: rows mic3, mic5 exchanged (demo)", d("swapref", reference=_swap_rows)
    yield 6, "reference: every mic x in cm (demo)", d("allcm", reference=_scale_mics)
    # item 7: the matrix `detect` writes, with one microphone's row empty, unlabelled
    run(["detect", str(DEMO), "--out", str(tmp / "det")])
    rows = (tmp / "det" / "toa.csv").read_text().splitlines()[1:]
    cells = [r.split(",")[1:] for r in rows]
    cells[3] = [""] * len(cells[3])
    (tmp / "empty.csv").write_text("\n".join(",".join(r) for r in cells) + "\n")
    yield 7, "solve: unlabelled toa.csv with mic4's row empty", [
        "solve", "toa", str(tmp / "empty.csv"), "--out", str(tmp / "o-empty")]  # fmt: skip


def outcome(item: int, target, tmp: Path, k: int) -> tuple[int, str, str]:
    if isinstance(target, list):
        rc, out, msg = run(target)
        pos = list(csv.DictReader(open(target[-1] + "/positions.csv"))) if rc == 0 else []
        mics = [r["name"] for r in pos if r["kind"] == "mic"]
        empty = [r["name"] for r in pos if r["kind"] == "mic" and r["x"] == ""]
        geo = f"{len(mics)} mics kept ({mics[0]}..{mics[-1]}), empty: {', '.join(empty) or '—'}"
        return rc, msg, geo
    rc, out, msg = run(["process", str(target), "--out", str(tmp / f"out{k}"), "-q"])
    return rc, msg, rmse(out)


SAFETY = "done on main: tests/test_output_safety.py"
NOT_RUN = [
    (8, "`--out` at a mount point's root", "done on main: tests/test_output_safety.py"),
    (9, '`--out ""`, deleting files a run did not write', SAFETY),
    (10, "atomic runs, locks, SIGINT/SIGTERM", f"{SAFETY} (subprocesses)"),
    (11, "file modes follow the umask", "done on main: tests/test_output_safety.py"),
    (12, "messages (delimiters, paths, Errno texts)", "done on main: tests/test_messages.py"),
    (13, "Python warnings leaking to the terminal", "done on main: tests/test_messages.py"),
    (14, "one vocabulary across commands", "done on main: tests/test_messages.py"),
]  # fmt: skip


def table() -> str:
    np.seterr(all="ignore")
    lines = [
        "| item | case | exit | message (warnings / error) | mics RMSE vs reference (cm) |",
        "|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for k, (item, case, target) in enumerate(cases(tmp)):
            rc, msg, geo = outcome(item, target, tmp, k)
            msg = (msg or "—").replace("|", "\\|")
            lines.append(f"| {item or 'base'} | {case} | {rc} | {msg} | {geo} |")
            print(lines[-1], file=sys.stderr, flush=True)
    for item, case, what in NOT_RUN:
        lines.append(f"| {item} | {case} | — | {what} | — |")
    return "\n".join(lines)


def main_() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help=f"write the table into {DOC}")
    args = ap.parse_args()
    t = table()
    print(t)
    if args.write:
        text = DOC.read_text()
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        DOC.write_text(f"{head}{BEGIN}\n{t}\n{END}{tail}")


if __name__ == "__main__":
    main_()
