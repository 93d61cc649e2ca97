"""soundgeom batch / pipeline.batch.process_many on a real Dask cluster (no mock).

Recordings: the bundled demo copied into a small tree, plus a folder whose audio file is
not audio. The shared in-process cluster runs most tests; one test starts a real
one-process LocalCluster through the command line.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import pytest

from soundgeom.errors import InputError
from soundgeom.pipeline.batch import INDEX_COLUMNS, MARKER, find_recordings, process_many
from soundgeom.pipeline.cli import main
from soundgeom.pipeline.process import DEMO, process


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("batch") / "data"
    shutil.copytree(DEMO, root / "roomA" / "take1")
    shutil.copytree(DEMO, root / "take2")
    (root / "bad").mkdir()
    (root / "bad" / "x.wav").write_bytes(b"this is not audio")
    (root / "notes").mkdir()  # no audio anywhere: not a recording, nothing below
    (root / ".hidden").mkdir()
    shutil.copytree(DEMO, root / ".hidden" / "take9")
    return root


def _index(out: Path) -> list[dict[str, str]]:
    with open(out / "index.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and list(rows[0]) == list(INDEX_COLUMNS)
    return rows


def test_find_recordings_names_and_search(tree, tmp_path):
    found = find_recordings([tree])
    assert [(f.relative_to(tree).as_posix(), n) for f, n in found] == [
        ("bad", "data__bad"),
        ("roomA/take1", "data__roomA__take1"),
        ("take2", "data__take2"),
    ]  # hidden folders skipped, signals/ inside a recording not searched
    # a recording given directly is named after itself; a folder given twice counts once
    assert find_recordings([tree / "take2", tree / "take2"]) == [(tree / "take2", "take2")]
    # equal names from different places get a stable suffix from their absolute path
    shutil.copytree(DEMO, tmp_path / "take2")
    a, b = find_recordings([tree / "take2", tmp_path / "take2"])
    assert a[1].startswith("take2-") and b[1].startswith("take2-") and a[1] != b[1]
    assert find_recordings([tmp_path / "take2", tree / "take2"])[1][1] == a[1]
    for bad, msg in [(tree / "nope", "not found"), (tree / "notes", "no recording folders"),
                     (tree / "bad" / "x.wav", "not a folder")]:  # fmt: skip
        with pytest.raises(InputError, match=msg):
            find_recordings([bad])


def test_batch_bad_folder_rerun_skip_and_force(tree, tmp_path, dask_client):
    out = tmp_path / "out"
    rows = process_many([tree], out, client=dask_client, plots=False)
    by = {r["output"]: r for r in rows}
    assert [r["status"] for r in rows] == ["failed", "ok", "ok"]
    assert "cannot read audio file x.wav" in by["data__bad"]["error"]
    assert "\n" not in by["data__bad"]["error"]
    direct = process(tree / "take2", None, plots=False).summary  # the same work, in-process
    for name in ("data__take2", "data__roomA__take1"):
        r = by[name]
        assert (r["mode"], r["microphones"], r["sources"]) == ("toa", 7, 4)
        assert r["residual_mm"] == round(1000 * direct.residual_rms_m, 4)
        assert r["rmse_mics_cm"] == round(100 * direct.rmse_mics_m, 4) < 1.0
        assert r["seconds"] > 0 and r["error"] == ""
        assert (out / name / "positions.csv").is_file()
        assert (out / name / "geometry.json").is_file()
        assert json.loads((out / name / MARKER).read_text())["row"]["status"] == "ok"
    assert not (out / "data__bad").exists()
    index = _index(out)
    assert [r["status"] for r in index] == ["failed", "ok", "ok"]
    assert index[2]["folder"] == str(tree / "take2")
    assert float(index[2]["rmse_mics_cm"]) == by["data__take2"]["rmse_mics_cm"]

    # re-run: complete, up-to-date outputs are skipped (not rewritten), the failure retried
    stamp = (out / "data__take2" / "positions.csv").stat().st_mtime_ns
    rows2 = process_many([tree], out, client=dask_client, plots=False)
    assert [r["status"] for r in rows2] == ["failed", "skipped", "skipped"]
    assert rows2[2]["residual_mm"] == by["data__take2"]["residual_mm"]
    assert (out / "data__take2" / "positions.csv").stat().st_mtime_ns == stamp
    assert [r["status"] for r in _index(out)] == ["failed", "skipped", "skipped"]

    # an input newer than the outputs, or a missing output: processed again
    marker = out / "data__take2" / MARKER
    earlier = (tree / "take2" / "reference.csv").stat().st_mtime - 10
    os.utime(marker, (earlier, earlier))  # as if reference.csv had been edited since
    (out / "data__roomA__take1" / "toa.csv").unlink()
    rows3 = process_many([tree], out, client=dask_client, plots=False)
    assert [r["status"] for r in rows3] == ["failed", "ok", "ok"]
    assert (out / "data__roomA__take1" / "toa.csv").is_file()

    # other options (figures wanted) are not up to date either; --force redoes everything
    rows4 = process_many([tree / "take2"], out, client=dask_client, plots=False, force=True)
    assert [(r["output"], r["status"]) for r in rows4] == [("take2", "ok")]


def test_cli_exit_codes(tree, tmp_path, dask_client, capsys):
    out = tmp_path / "out"
    sched = ["--scheduler", dask_client.scheduler.address, "--no-plots", "-q"]
    assert main(["batch", str(tree / "take2"), "--out", str(out), *sched]) == 0
    assert "1 processed" in capsys.readouterr().out
    assert main(["batch", str(tree / "take2"), "--out", str(out), *sched]) == 0
    assert "1 up to date" in capsys.readouterr().out
    assert main(["batch", str(tree / "bad"), str(tree / "take2"), "--out", str(out), *sched]) == 1
    cap = capsys.readouterr()
    assert "1 failed" in cap.out and "cannot read audio file" in cap.err
    assert [r["status"] for r in _index(out)] == ["failed", "skipped"]
    # bad arguments: exit 2 before anything runs
    assert main(["batch", str(tree / "nope"), "--out", str(out), *sched]) == 2
    assert main(["batch", str(tree / "notes"), "--out", str(out), *sched]) == 2
    assert main(["batch", str(tree), "--out", str(tree / "take2" / "reference.csv")]) == 2
    assert main(["batch", str(tree), "--out", str(out), "--workers", "0"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # --workers and --scheduler exclude each other
        main(["batch", str(tree), "--out", str(out), "--workers", "1", *sched])
    assert exc.value.code == 2


def test_cli_on_a_local_process_cluster(tree, tmp_path, capsys):
    """The default engine: a LocalCluster of worker processes (here one)."""
    out = tmp_path / "out"
    assert main(["batch", str(tree / "bad"), "--out", str(out), "--workers", "1", "-q"]) == 1
    (row,) = _index(out)
    assert row["status"] == "failed" and "cannot read audio file x.wav" in row["error"]
    assert float(row["seconds"]) > 0
