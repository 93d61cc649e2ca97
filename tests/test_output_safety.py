"""Runs never lose, mix or hide results (issue 12, items 8-11): staging, manifest, lock, signals."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from soundgeom.pipeline import atomic
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.recording import RecordingError, write_folder

ROOT = Path(__file__).resolve().parents[1]


def run(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _stage_dirs(*folders: Path) -> list[Path]:
    return [p for f in folders if f.exists() for p in f.rglob(".soundgeom-stage-*")]


def test_empty_out_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tdoa.csv").write_text("hand-edited\n")
    with pytest.raises(SystemExit) as exc:
        main(["process", "--out", ""])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "output path is empty" in err
    assert (tmp_path / "tdoa.csv").read_text() == "hand-edited\n"


def test_a_file_soundgeom_did_not_write_is_never_overwritten(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "positions.csv").write_text("mine\n")
    rc, _, err = run(["process", "-q", "--out", str(out)], capsys)
    assert rc == 2 and "was not written by soundgeom" in err and err.count("\n") == 1
    assert (out / "positions.csv").read_text() == "mine\n"
    assert sorted(p.name for p in out.iterdir()) == ["positions.csv"]


def test_manifest_lists_the_run_and_only_its_files_are_replaced(tmp_path):
    out = tmp_path / "o"
    with atomic.staged_dir(out) as st:
        (st / "a.txt").write_text("1")
        (st / "sub").mkdir()
        (st / "sub" / "b.txt").write_text("2")
    assert atomic.written_files(out) == {"a.txt", "sub/b.txt"}
    (out / "notes.txt").write_text("mine")
    with atomic.staged_dir(out) as st:
        (st / "c.txt").write_text("3")
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        "c.txt",
        "notes.txt",
    ]
    assert atomic.written_files(out) == {"c.txt"}


def test_staging_happens_inside_the_output_folder(tmp_path):
    """A rename never crosses file systems: works at the root of a mount point."""
    out = tmp_path / "mnt"
    with atomic.staged_dir(out) as st:
        (st / "x").write_text("x")
        seen = st.parent
        assert st.stat().st_mode & 0o777 == 0o700  # private while it is being written
    assert seen == out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mnt"]  # nothing beside it


def test_failed_first_run_leaves_nothing(tmp_path):
    out = tmp_path / "new"
    with pytest.raises(RuntimeError), atomic.staged_dir(out) as st:
        (st / "half.txt").write_text("half")
        raise RuntimeError("boom")
    assert not out.exists()


def test_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        out = tmp_path / "o"
        with atomic.staged_dir(out) as st:
            atomic.write_text(st / "a.csv", "1\n")
            (st / "b.png").write_bytes(b"png")
        atomic.write_text(out / "c.json", "{}\n")
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in out.iterdir()}
    assert modes["a.csv"] == modes["b.png"] == modes["c.json"] == 0o644


def test_concurrent_run_into_the_same_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDONLY); "
            "fcntl.flock(fd, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(60)",
            str(out),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        rc, _, err = run(["process", "-q", "--out", str(out)], capsys)
        assert rc == 2 and "another soundgeom run is writing to" in err
    finally:
        holder.kill()
        holder.wait()
    fd = os.open(out, os.O_RDONLY)  # the folder itself is the lock: free again, nothing left
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.close(fd)
    assert list(out.iterdir()) == []


#: The command line in a child process whose staging step lingers 2 s once its files are
#: staged, so that a signal sent while the staging folder exists lands before the moves
#: (on a loaded machine the window is otherwise milliseconds wide).
SLOW_STAGE = (
    "import sys, time; import soundgeom.pipeline.atomic as a; f = a._files; "
    "a._files = lambda root: (time.sleep(2), f(root))[1]; "
    "from soundgeom.pipeline.cli import main; raise SystemExit(main(sys.argv[1:]))"
)


def _cli(*args: str, slow: bool = False) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = ["-c", SLOW_STAGE] if slow else ["-m", "soundgeom"]
    return subprocess.Popen(
        [sys.executable, *cmd, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


@pytest.mark.parametrize(
    ("sig", "code", "word"),
    [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
)
def test_signal_during_a_run_keeps_the_old_outputs_whole(tmp_path, sig, code, word):
    out = tmp_path / "out"
    first = _cli("process", "-q", "--out", str(out))
    assert first.wait(120) == 0, first.stderr.read()
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    # a second run, interrupted while it works (its staging folder exists)
    proc = _cli("process", "-q", "--out", str(out), slow=True)
    deadline = time.monotonic() + 60
    while not _stage_dirs(out) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(sig)
    rc = proc.wait(60)
    err = proc.stderr.read()
    assert rc == code and err.strip() == f"soundgeom: {word}", err
    assert "Traceback" not in err
    assert not _stage_dirs(out)  # no hidden staging folder left
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert after == before  # the old run, whole


def test_synth_force_never_deletes_a_recording_it_did_not_write(tmp_path, rng):
    import numpy as np

    rec = tmp_path / "theirs"
    rec.mkdir()
    (rec / "take1.wav").write_bytes(b"RIFF....")  # someone's recording
    with pytest.raises(RecordingError, match="did not write"):
        write_folder(rec, np.zeros((2, 100)), 8000, force=True)
    assert (rec / "take1.wav").read_bytes() == b"RIFF...."
    ours = tmp_path / "ours"
    write_folder(ours, np.zeros((3, 100)), 8000, per_channel=True, audio_format="wav")
    write_folder(ours, np.zeros((2, 100)), 8000, force=True, audio_format="wav")
    assert sorted(p.name for p in ours.iterdir() if not p.name.startswith(".")) == ["audio.wav"]


def _interrupt_after(monkeypatch, name: str, hit) -> None:
    """Make ``os.<name>`` raise KeyboardInterrupt right after it succeeds on a path ``hit``.

    A signal is raised at the first bytecode after the system call returns: this is the
    narrowest window between a file or folder appearing and the code that cleans it up.
    """
    real = getattr(os, name)

    def spy(path, *a, **k):
        res = real(path, *a, **k)
        if hit(Path(path)):
            if name == "open":
                os.close(res)
            raise KeyboardInterrupt
        return res

    monkeypatch.setattr(os, name, spy)


@pytest.mark.parametrize("which", ["staging", "output"])
def test_an_interrupt_just_after_a_folder_is_made_leaves_nothing(tmp_path, monkeypatch, which):
    out = tmp_path / "o"
    if which == "staging":
        out.mkdir()
        _interrupt_after(monkeypatch, "mkdir", lambda p: p.name.startswith(".soundgeom-stage-"))
    else:
        _interrupt_after(monkeypatch, "mkdir", lambda p: p == out)
    with pytest.raises(KeyboardInterrupt), atomic.staged_dir(out):
        pass
    monkeypatch.undo()
    assert list(tmp_path.rglob("*")) == ([out] if which == "staging" else [])


def test_an_interrupt_just_after_a_temporary_file_is_made_leaves_nothing(tmp_path, monkeypatch):
    _interrupt_after(monkeypatch, "open", lambda p: p.name.startswith(".a.csv."))
    with pytest.raises(KeyboardInterrupt):
        atomic.write_text(tmp_path / "a.csv", "1\n")
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []
