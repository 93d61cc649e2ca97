"""TDOA with a constant delay per receiver: ``z_ij = ||r_i - s_j|| + d_i + o_j``."""

from __future__ import annotations

import numpy as np
import pytest

from soundgeom.errors import InputError
from soundgeom.solvers import Geometry, calibrate
from soundgeom.solvers.align import compare
from soundgeom.solvers.refine.schur import refine_nodes
from soundgeom.solvers.tdoa import calibrate as tdoa_calibrate


def _scene(rng, m=10, n=30, one_side=False):
    R = rng.uniform(-1, 1, (m, 3))
    S = rng.uniform(-3, 3, (n, 3))
    if one_side:  # every sender on one side, far: a delay is a move towards them
        S[:, 0] = np.abs(S[:, 0]) + 6.0
    o = rng.uniform(0, 5, n)
    d = rng.uniform(-0.01, 0.01, m)
    d[0] = 0.0
    return R, S, o, d


def _Z(R, S, o, d):
    return np.linalg.norm(R[:, None] - S[None], axis=2) + d[:, None] + o[None]


def test_exact_delays_recovered(rng):
    R, S, o, d = _scene(rng)
    Z = _Z(R, S, o, d)
    g = calibrate(Z, "tdoa", receiver_delays=True)
    assert np.abs(g.receiver_delays_m - d).max() < 1e-9
    assert compare(g, Geometry(R, S)).rmse < 1e-8
    assert g.receiver_delays_std_m[0] == 0.0 and g.receiver_delays_std_m[1:].max() < 1e-6
    # default "auto": the criterion keeps them, the refit starts from the plain fit
    ga = calibrate(Z, "tdoa")
    ch = ga.metadata["model_choice"]["receiver_delays"]
    assert ch["estimated"] and ch["cost_with"] < ch["cost_without"]
    assert np.abs(ga.receiver_delays_m - d).max() < 1e-9
    assert ch["determined"]
    # the plain model cannot absorb them
    assert compare(calibrate(Z, "tdoa", receiver_delays=False), Geometry(R, S)).rmse > 1e-3
    # serialised and scaled with the geometry
    back = Geometry.from_dict(g.to_dict())
    np.testing.assert_allclose(back.receiver_delays_m, g.receiver_delays_m)
    np.testing.assert_allclose(g.transformed(scale=2.0).receiver_delays_m, 2 * g.receiver_delays_m)
    assert "receiver delays" in repr(g)
    assert "receiver_delays_m" not in calibrate(Z - d[:, None], "tdoa").to_dict()


def test_noisy_delays_error_grows_with_noise(rng):
    R, S, o, d = _scene(rng)
    Z = _Z(R, S, o, d)
    errs = []
    for s in (1e-4, 1e-3):
        g = calibrate(Z + s * rng.standard_normal(Z.shape), "tdoa", receiver_delays="auto")
        assert g.metadata["model_choice"]["receiver_delays"]["estimated"]
        e = np.abs(g.receiver_delays_m - d)[1:]
        assert (e < 5 * g.receiver_delays_std_m[1:] + 1e-9).all()
        errs.append(float(np.sqrt(np.mean(e**2))))
    assert errs[0] < errs[1] < 0.01


def test_no_delays_or_senders_on_one_side_keep_the_plain_model(rng):
    # no delays in the data: they do not pay for their m - 1 parameters
    R, S, o, d = _scene(rng)
    Z = _Z(R, S, o, 0 * d) + 1e-3 * rng.standard_normal((len(R), len(S)))
    g = calibrate(Z, "tdoa", receiver_delays="auto")
    assert not g.metadata["model_choice"]["receiver_delays"]["estimated"]
    assert g.receiver_delays_m is None
    # senders on one side: a delay is a move of the receiver, undetermined
    R, S, o, d = _scene(rng, one_side=True)
    Z = _Z(R, S, o, 0 * d) + 1e-3 * rng.standard_normal((len(R), len(S)))
    g = calibrate(Z, "tdoa")
    ch = g.metadata["model_choice"]["receiver_delays"]
    assert not ch["estimated"] and not ch["determined"] and g.receiver_delays_m is None
    assert max(ch["receiver_delays_std_m"]) > 10 * 1e-3  # far weaker than the noise
    assert "undetermined" in ch["reason"]


def test_toa_delays_exact_and_too_few_entries(rng):
    R, S = rng.uniform(-1, 1, (8, 3)), rng.uniform(-3, 3, (40, 3))
    d = rng.uniform(0.005, 0.02, 8)  # a common latency plus each channel's own
    D = np.linalg.norm(R[:, None] - S[None], axis=2)
    f = refine_nodes(D + d[:, None], R + 0.01 * rng.standard_normal(R.shape), S, latency=d * 0)
    assert np.abs(f.latency - d).max() < 1e-9
    g = calibrate(D + d[:, None], "toa")  # default "auto": chosen
    assert g.metadata["model_choice"]["receiver_delays"]["estimated"]
    assert np.abs(g.receiver_delays_m - d).max() < 1e-9
    assert compare(g, Geometry(R, S)).rmse < 1e-8
    # a table's 7 x 4: more unknowns than entries, the plain model with the reason
    g = calibrate(D[:7, :4], "toa", receiver_dim=None)
    assert "too few entries" in g.metadata["model_choice"]["receiver_delays"]["error"]
    with pytest.raises(InputError, match="exclusive"):
        calibrate(D, "toa", latency=True, receiver_delays=True)


def test_receiver_delays_arguments(rng):
    R, S, o, d = _scene(rng)
    Z = _Z(R, S, o, d)
    with pytest.raises(InputError, match="receiver_delays must be"):
        calibrate(Z, "tdoa", receiver_delays="yes")
    with pytest.raises(InputError, match="exclusive"):
        calibrate(Z, "tdoa", receiver_delays=True, devices=np.arange(len(R)) // 2)
    with pytest.raises(InputError, match="too few entries"):
        tdoa_calibrate(Z[:9, :5], receiver_delays=True)
    with pytest.raises(InputError, match="start"):
        tdoa_calibrate(Z, start=Geometry(R[:3], S))


def test_toa_delay_std_with_an_unplaced_receiver(rng):
    """A receiver without entries is not placed: its delay's 1-sigma is NaN, the others'
    are finite (one latency per receiver, each determined by its own row)."""
    from soundgeom.solvers.toa import calibrate as toa_calibrate

    R, S = rng.uniform(-1, 1, (8, 3)), rng.uniform(-3, 3, (20, 3))
    d = rng.uniform(0.005, 0.02, 8)
    D = np.linalg.norm(R[:, None] - S[None], axis=2) + d[:, None]
    D += 1e-3 * rng.standard_normal(D.shape)
    D[1] = np.nan
    g = toa_calibrate(D, receiver_delays=True)
    sd = g.receiver_delays_std_m
    assert np.isnan(sd[1]) and np.isfinite(np.delete(sd, 1)).all()
    assert (np.delete(sd, 1) < 0.01).all()
