"""How far is the Pyramic reference from the truth? A far-field calibration's model error.

The published Pyramic calibration (``fixtures/pyramic/calibrated_locations.json``) comes
from a far-field method (plane waves), while the loudspeakers stand 3.5–4.2 m from a
30 cm array: the wavefronts are curved by about ``a^2 / (2 R)`` = 3 mm at its rim. This
script measures what that does, in three steps:

1. **Synthetic, exact**: near-field TDOAs from the published microphone positions and the
   protocol's loudspeakers (directions from ``pyramic_tdoa.json``, horizontal distances
   and heights from ``protocol.json``) are fitted with the far-field model (microphones,
   one direction and one offset per sound). The fit's distance from the positions that
   made the data is the far-field method's own error on this layout.
2. **Synthetic, noisy**: the same data with the real set's noise (``sigma`` below) through
   :func:`soundgeom.solvers.calibrate` (near field, the product's model).
3. **Real**: the product's calibration without and with (its default, chosen by the
   criterion) a constant delay per microphone (:mod:`soundgeom.solvers.tdoa.delays`), and a
   far-field fit of the inlier entries of the former, each against the published positions.

Run ``python scripts/pyramic_reference.py`` (about a minute); ``--write docs/real-sets.md``
replaces the section between its markers there. Rigid alignment (rotation, reflection,
translation) before every comparison; errors in millimetres.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from soundgeom._resources import fixture
from soundgeom.solvers import calibrate
from soundgeom.solvers.align import procrustes

#: Horizontal distance (m) of the loudspeakers in the order of the last axis of
#: ``pyramic_tdoa.json`` ``sources`` (high, low, middle: elevations +13, -16, +1 degrees).
DISTANCES = (4.071, 3.488, 3.944)
#: Every 3rd turntable angle, as ``../shared/tools/real-sets``.
STEP = 3
#: The microphones the issue names (three nearest the lower apex).
APEX = (0, 16, 32)


def load() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The real TDOA matrix (48, n) in metres, the published positions (48, 3) and the
    loudspeaker unit directions (n, 3) in the array frame."""
    with open(fixture("pyramic", "pyramic_tdoa.json")) as f:
        d = json.load(f)
    delays = np.asarray(d["delays"], float)[:, ::STEP, :]
    Z = np.vstack([np.zeros((1, delays[0].size)), d["sound_speed_mps"] * delays.reshape(47, -1)])
    U = np.asarray(d["sources"], float)[:, ::STEP, :].reshape(3, -1).T
    with open(fixture("pyramic", "calibrated_locations.json")) as f:
        cal = np.asarray(json.load(f)["microphones"], float)
    return Z, cal, U / np.linalg.norm(U, axis=1, keepdims=True)


def far_field_fit(Z: np.ndarray, W: np.ndarray, R0: np.ndarray, U0: np.ndarray) -> np.ndarray:
    """Least-squares plane-wave fit ``z_ij = -r_i . u_j + o_j`` over the entries ``W``.

    Parameters
    ----------
    Z : ndarray, shape (m, n)
        TDOA in metres.
    W : ndarray of bool, shape (m, n)
        Entries used.
    R0 : ndarray, shape (m, 3)
        Starting microphone positions (m).
    U0 : ndarray, shape (n, 3)
        Starting unit directions towards the sources.

    Returns
    -------
    ndarray, shape (m, 3)
        Fitted microphone positions (m).
    """
    m, n = Z.shape
    c0 = R0.mean(0)
    th0, ph0 = np.arctan2(U0[:, 1], U0[:, 0]), np.arcsin(np.clip(U0[:, 2], -1, 1))
    o0 = np.nanmedian(np.where(W, Z + (R0 - c0) @ U0.T, np.nan), axis=0)
    Zf = np.where(W, Z, 0.0)

    def unpack(x):
        r = x[: 3 * m].reshape(m, 3)
        th, ph, o = x[3 * m : 3 * m + n], x[3 * m + n : 3 * m + 2 * n], x[3 * m + 2 * n :]
        u = np.stack([np.cos(th) * np.cos(ph), np.sin(th) * np.cos(ph), np.sin(ph)], 1)
        return r, u, o

    def fun(x):
        r, u, o = unpack(x)
        return np.where(W, -(r @ u.T) + o[None] - Zf, 0.0).ravel()

    x0 = np.concatenate([(R0 - c0).ravel(), th0, ph0, o0])
    return unpack(least_squares(fun, x0, x_scale="jac").x)[0]


def errors(X: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per-microphone distance (mm) of ``X`` from ``ref`` after a rigid alignment."""
    A = procrustes(X, ref, reflection=True).apply(X)
    return np.linalg.norm(A - ref, axis=1) * 1e3


def summary(name: str, e: np.ndarray) -> str:
    apex = " / ".join(f"{e[i]:.1f}" for i in APEX)
    rms = float(np.sqrt(np.mean(e**2)))
    return f"| {name} | {rms:.2f} | {e.max():.1f} | {(e <= 2).sum()}/{e.size} | {apex} |"


def run() -> tuple[list[str], float]:
    Z, cal, U = load()
    g = calibrate(Z, model="tdoa", receiver_delays=False)
    gd = calibrate(Z, model="tdoa")  # default: receiver delays when the criterion says so
    sigma = float(g.noise_m)
    rng = np.random.default_rng(0)
    ranges = np.tile(DISTANCES, Z.shape[1] // 3) / np.sqrt(1 - U[:, 2] ** 2)
    S = cal.mean(0) + U * ranges[:, None]
    T = np.linalg.norm(cal[:, None] - S[None], axis=2)
    T = T - T[0]  # TDOA against microphone 0, as the real matrix
    full = np.ones(T.shape, bool)
    rows = [
        summary("synthetic exact, far-field fit", errors(far_field_fit(T, full, cal, U), cal)),
    ]
    noisy = T + sigma * rng.normal(size=T.shape)
    noisy[0] = 0.0
    near = calibrate(noisy, model="tdoa").receivers
    rows.append(summary("synthetic noisy, soundgeom calibrate", errors(near, cal)))
    far = far_field_fit(noisy, full, cal, U)
    rows.append(summary("synthetic noisy, far-field fit", errors(far, cal)))
    rows.append(
        summary("real, soundgeom calibrate without receiver delays", errors(g.receivers, cal))
    )
    delays = "with" if gd.receiver_delays_m is not None else "without (not chosen)"
    rows.append(summary(f"real, soundgeom calibrate (default: {delays} receiver delays)",
                        errors(gd.receivers, cal)))  # fmt: skip
    c0 = g.receivers.mean(0)
    Ug = g.senders - c0
    Ug /= np.linalg.norm(Ug, axis=1, keepdims=True)
    far = far_field_fit(Z, g.inliers, g.receivers, Ug)
    rows.append(summary("real, far-field fit of the same inliers", errors(far, cal)))
    return rows, sigma


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", type=Path, help="markdown file whose pyramic section to replace")
    args = ap.parse_args(argv)
    rows, sigma = run()
    table = "\n".join(
        [
            "Noise scale of the real set (soundgeom's estimate, used for the noisy rows): "
            f"{sigma * 1e3:.2f} mm.",
            "",
            "| data, method | RMS vs published (mm) | max (mm) | within 2 mm "
            "| mics 0 / 16 / 32 (mm) |",
            "|---|---|---|---|---|",
            *rows,
        ]
    )
    print(table)
    if args.write:
        text = args.write.read_text()
        a, b = "<!-- pyramic -->", "<!-- /pyramic -->"
        if a not in text or b not in text:
            sys.exit(f"{args.write}: markers {a} ... {b} not found")
        head, rest = text.split(a, 1)
        tail = rest.split(b, 1)[1]
        args.write.write_text(f"{head}{a}\n{table}\n{b}{tail}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
