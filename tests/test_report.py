"""Readable results (reprs, typed summary), plots without global state, report.html, view3d."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from soundgeom.pipeline.process import (
    DEMO,
    Result,
    Summary,
    _summary,
    format_summary,
    process,
)
from soundgeom.pipeline.recording import read_folder
from soundgeom.pipeline.report import node_rows, plain_words, write_report
from soundgeom.pipeline.view3d import view3d_html
from soundgeom.solvers import Geometry


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "out"
    return process(DEMO, out), out


def tdoa_result(rng) -> Result:
    """A TDOA result as the robust calibration returns it: noise, flags, covariances, NaN."""
    m, n = 8, 12
    R = rng.uniform(0, 3, (m, 3))
    S = rng.uniform(0, 3, (n, 3))
    o = rng.uniform(0, 5, n)
    Z = np.linalg.norm(R[:, None] - S[None], axis=2) + o + 1e-3 * rng.standard_normal((m, n))
    R[2] = np.nan  # an undetermined microphone
    g = Geometry(R, S, offsets=o)
    res = Z - np.where(np.isfinite(g.tdoa()), g.tdoa(), np.nan)
    inl = np.isfinite(res) & (np.abs(res) < 2.5e-3)
    g.residuals, g.inliers = res, inl
    g.receiver_cov = np.tile(np.diag([1e-6, 4e-6, 9e-6]), (m, 1, 1))
    g.receiver_cov[2] = np.nan
    g.sender_cov = np.tile(np.eye(3) * 1e-6, (n, 1, 1))
    g.model, g.noise_m = "tdoa", 1.0e-3
    g.receiver_flags = [""] * m
    g.receiver_flags[2] = "undetermined: 12 of 12 entries rejected"
    g.sender_flags = [""] * n
    g.sender_flags[5] = "range undetermined, direction only"
    g.receiver_names = [f"mic{i + 1}" for i in range(m)]
    g.sender_names = [f"event{j + 1}" for j in range(n)]
    ref_r = R + 0.002
    ref_r[2] = [1.0, 1.0, 1.0]
    s = _summary(g, Z, "tdoa", None, None, 343.0, "session.toml: speed_of_sound")
    return Result(g, "tdoa", Z / 343.0, Z, np.ones((m, n)), None, ["tdoa.calibrate"], s,
                  ref_r, S.copy(), {"method": "test"}, command="soundgeom process x")  # fmt: skip


# ------------------------------------------------------------------------- reprs
def test_geometry_repr_is_short_and_shows_the_typed_fields(rng):
    big = Geometry(rng.normal(size=(30, 3)), rng.normal(size=(200, 3)))
    assert len(repr(big)) < 200 and repr(big).count("\n") == 0
    g = tdoa_result(rng).geometry
    r = repr(g)
    assert r.count("\n") <= 8 and len(r) < 700, r
    assert "8 (1 undetermined) receivers" in r and "12 senders" in r
    assert "model tdoa" in r and "noise (1-sigma) 1 mm" in r
    assert "mic3: undetermined: 12 of 12 entries rejected" in r
    assert "event6: range undetermined, direction only" in r
    h = g._repr_html_()
    assert h.startswith("<table") and "<td style='text-align:left'>tdoa</td>" in h
    assert "receiver 1-sigma, median" in h


def test_result_repr_and_html_are_short(demo):
    res = demo[0]
    r = repr(res)
    assert r.startswith("Result(TOA, 7 microphones, 4 sources, coplanar microphones")
    assert r.count("\n") <= 3 and len(r) < 300, r
    assert "noise" in r and "RMSE vs reference" in r
    h = res._repr_html_()
    assert "<table class='soundgeom-summary'>" in h and "RMSE vs reference, mics (cm)" in h
    assert h.count("<tr>") == len(res.summary.rows())


def test_summary_fields_are_typed_and_keys_are_names(demo):
    s = demo[0].summary
    assert isinstance(s, Summary)
    assert s.rmse_mics_m < 0.01 and s.noise_m is not None and s.noise_m > 0
    assert s.mic_sigma_median_m is not None and s.speed_of_sound_source.startswith("session")
    d = s.to_dict()
    assert all(re.fullmatch(r"[a-z_]+", k) for k in d), list(d)
    json.dumps(d)  # JSON-ready
    # the labels stay for display only
    text = format_summary(demo[0])
    assert "RMSE vs reference, mics (cm)" in text and f"{100 * s.rmse_mics_m:.2f}" in text
    assert demo[0].geometry.metadata["summary"]["rmse_mics_m"] == pytest.approx(s.rmse_mics_m)


def test_tdoa_summary_shows_noise_uncertainty_and_undetermined(rng):
    s = tdoa_result(rng).summary
    rows = dict(s.rows())
    assert rows["estimated noise (mm)"] == "1.00"
    assert rows["mic 1-sigma, median (mm)"] == f"{1000 * np.sqrt(14e-6):.2f}"
    assert "mic3: undetermined: 12 of 12 entries rejected" in rows["undetermined"]
    assert "event6: range undetermined, direction only" in rows["undetermined"]
    assert s.model == "tdoa" and rows["model"] == "tdoa"


def test_noise_falls_back_to_the_solver_record():
    from soundgeom.pipeline.process import _noise

    g = Geometry(np.zeros((4, 3)), np.ones((2, 3)), metadata={"sigma_m": 2e-3})
    assert _noise(g) == 2e-3
    g.noise_m = 1e-3
    assert _noise(g) == 1e-3


# ------------------------------------------------------------------------ report
def test_plain_words_replace_optimiser_messages():
    assert plain_words("x: `gtol` termination condition is satisfied.") == (
        "x: converged: the gradient is negligible"
    )
    assert "iteration limit" in plain_words(
        "The maximum number of function evaluations is exceeded."
    )
    assert plain_words("toa.solve_lower_dim (p=2)") == "toa.solve_lower_dim (p=2)"


def test_node_rows_count_inliers_and_residuals_per_node(rng):
    res = tdoa_result(rng)
    rows = node_rows(res)
    g = res.geometry
    assert [r.name for r in rows[:8]] == g.receiver_names
    i, j = 4, 7
    mic, src = rows[i], rows[8 + j]
    r_in = np.where(g.inliers, g.residuals, np.nan)
    assert mic.inliers == int(g.inliers[i].sum()) and mic.observed == 12
    assert mic.residual_rms == pytest.approx(np.sqrt(np.nanmean(r_in[i] ** 2)))
    assert src.residual_rms == pytest.approx(np.sqrt(np.nanmean(r_in[:, j] ** 2)))
    assert mic.error == pytest.approx(0.002 * np.sqrt(3))
    assert mic.sigma == pytest.approx(np.sqrt(14e-6))
    np.testing.assert_allclose(mic.sigma_xyz, [1e-3, 2e-3, 3e-3])
    assert src.offset_s == pytest.approx(g.offsets[j] / 343.0)
    assert not rows[2].determined and rows[2].flag.startswith("undetermined")
    assert rows[2].inliers == 0 and np.isnan(rows[2].residual_rms)


def test_report_of_a_tdoa_run_with_undetermined_nodes(rng, tmp_path):
    res = tdoa_result(rng)
    rec = read_folder(DEMO)
    write_report(tmp_path / "report.html", res, rec)
    h = (tmp_path / "report.html").read_text()
    und = h[h.index("id='undetermined'") : h.index("How it was solved")]
    assert "mic3</b>: undetermined: 12 of 12 entries rejected" in und
    assert "event6</b>: range undetermined, direction only" in und
    mic_table = h[h.index("id='mic-table'") : h.index("Sources (")]
    assert mic_table.count("<tr") == 1 + 8
    assert mic_table.count("class='undetermined'") == 1
    # positions to 0.1 mm, 1-sigma in mm (TDOA gets uncertainty too)
    x = 1000 * res.geometry.receivers[0, 0]
    assert f"<td>{x:.1f}</td>" in mic_table
    assert f"<td>{1000 * np.sqrt(14e-6):.2f}</td>" in mic_table
    assert "emission (s)" in h and "No position uncertainty" not in h
    assert "estimated noise (mm)" in h
    assert "<code>soundgeom process x</code>" in h and "session.toml: speed_of_sound" in h


def test_demo_report_contents(demo):
    out = demo[1]
    h = (out / "report.html").read_text()
    assert "termination condition" not in h  # optimiser messages in plain words
    assert h.count("src='data:image/png;base64,") == 4  # one file: images embedded
    for f in ("positions.csv", "geometry.json", "toa.csv", "view3d.html"):
        assert f"<a href='{f}'>{f}</a>" in h
    for pkg in ("soundgeom", "numpy", "scipy", "matplotlib", "soundfile"):
        assert f"<td>{pkg}</td>" in h
    prov = h[h.index("id='provenance'") :]
    assert "soundgeom.pipeline.process.process(" in prov  # called from Python
    assert "none: every node is determined" in h
    src_table = h[h.index("id='source-table'") : h.index("Worst entries")]
    assert src_table.count("<tr") == 1 + 4 and "spk4" in src_table
    assert "Largest errors against the reference" in h


def test_cli_records_its_command_line(tmp_path, capsys):
    from soundgeom.pipeline.cli import main

    assert main(["process", "--out", str(tmp_path / "o"), "--speed-of-sound", "343"]) == 0
    h = (tmp_path / "o" / "report.html").read_text()
    assert f"soundgeom process --out {tmp_path / 'o'} --speed-of-sound 343.0" in h
    assert "given on the command line" in h


# ------------------------------------------------------------------------- plots
def test_geometry_figure_has_equal_aspect_labels_and_top_view_only_when_planar(rng):
    from soundgeom.pipeline.plots import plot_geometry

    # a 3.5 x 3 x 1.1 m scene: the 3-D box keeps those proportions
    R = rng.uniform([0, 0, 0], [3.5, 3.0, 1.1], (8, 3))
    R[:2] = [[0, 0, 0], [3.5, 3.0, 1.1]]
    S = rng.uniform([0.5, 0.5, 0.2], [3.0, 2.5, 1.0], (5, 3))
    g = Geometry(R, S, sender_names=[f"clap{j + 1}" for j in range(5)])
    fig = plot_geometry(g, sender_label="claps")
    assert len(fig.axes) == 1 and fig.axes[0].name == "3d"  # 3-D microphones: no top view
    ax = fig.axes[0]
    box = np.array(ax.get_box_aspect())
    lims = np.array([ax.get_xlim(), ax.get_ylim(), ax.get_zlim()])
    span = lims[:, 1] - lims[:, 0]
    np.testing.assert_allclose(box / span, box[0] / span[0], rtol=1e-9)  # 1 m = 1 m
    assert (lims[:, 0] <= [0, 0, 0]).all() and (lims[:, 1] >= [3.5, 3.0, 1.1]).all()
    assert box[2] / box[0] < 0.45  # a slab, not a cube (padding 5 % of the largest side)
    texts = {t.get_text().strip() for t in fig.axes[0].texts}
    assert {"clap1", "clap5", "mic1", "mic8"} <= texts
    flat = Geometry(np.column_stack([R[:, :2], np.zeros(8)]), S)
    fig2 = plot_geometry(flat)
    assert [a.name for a in fig2.axes] == ["3d", "rectilinear"]


def test_plots_return_figures_and_accept_ax(demo, tmp_path):
    from matplotlib.figure import Figure

    from soundgeom.pipeline.plots import plot_geometry
    from soundgeom.pipeline.plots_refine import plot_residuals, plot_uncertainty

    g = demo[0].geometry
    fig = Figure()
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    assert plot_geometry(g, ax=ax3) is fig and plot_geometry(g, ax=ax2) is fig
    assert len(fig.axes) == 2 and len(ax3.collections) >= 2 and len(ax2.collections) >= 2
    assert plot_uncertainty(g, ax=ax2) is fig
    assert isinstance(plot_residuals(g), Figure)
    plot_residuals(g, tmp_path / "r.svg")
    assert (tmp_path / "r.svg").read_text().lstrip().startswith("<?xml")


# ------------------------------------------------------------------------ view3d
def test_view3d_page_is_small_and_carries_the_scene(demo, rng):
    res, out = demo
    page = (out / "view3d.html").read_text()
    assert len(page.encode()) < 20_000  # own SVG script, no plotly.js (~4.8 MB)
    assert "http://" not in page.replace("http://www.w3.org/2000/svg", "")
    assert "https://" not in page
    data = json.loads(re.search(r"scene-data\" type=\"application/json\">(.*?)</script>",
                                page, re.S).group(1))  # fmt: skip
    names = [n["name"] for n in data["nodes"]]
    assert names == [f"mic{i}" for i in range(1, 8)] + ["spk1", "spk2", "spk3", "spk4"]
    assert all(n["ref"] is not None for n in data["nodes"])
    np.testing.assert_allclose(data["nodes"][0]["p"], res.geometry.receivers[0], atol=1e-5)
    # undetermined nodes are named, not drawn
    t = view3d_html(tdoa_result(rng))
    assert "not drawn (undetermined): mic3 (undetermined: 12 of 12 entries rejected)" in t
