"""Synthetic recordings on several recorders, each with its own clock (issue 13).

:func:`make_device_scenario` renders a ``claps`` / ``chirps`` scene (or a continuous
``talker`` / ``music`` scene, :mod:`pipeline.synth.ambient`) once on the true timeline
(:func:`scenarios.synthesize`, noise-free; the continuous scenes with their diffuse
background, which is one sound field heard by every device), then plays the part of each
recorder:
device ``d`` presses record at true time ``T_d`` (drawn in ``[0, S]``, stratified so
that the devices start seconds apart) and its clock runs
``1 + eps_d`` times as fast as the true one, so its sample ``k`` (rate ``fs_d``) is the
true signal at ``T_d + k / (fs_d (1 + eps_d))``, obtained by windowed-sinc interpolation
(:func:`drifted_resample`); its sensor noise and level are then added as for one sound
card (:func:`rooms.add_sensor_noise`; for ``talker`` / ``music`` the level only, their
noise being the diffuse background). The first device is the time reference (its clock
is the reference clock, ``eps_0 = 0``). Times on device ``d``'s clock are

.. math::

    t_d = (1 + \\varepsilon_d)\\, t_{\\mathrm{ref}} + \\delta_d, \\qquad
    \\delta_d = (1 + \\varepsilon_d)(T_0 - T_d),

so that in metres (times ``c``) ``z_ij = (1 + eps_d)(||r_i - s_j|| + o_j) + u_d`` with
``u_d = c delta_d`` and ``o_j = c`` times the emission on the reference clock: the model
of :mod:`soundgeom.solvers.tdoa.devices`. The sounds start after every device started.
For ``talker`` / ``music`` the path's times in ``truth.json`` (``path.times_s``,
``path.start_s``) are on the reference clock as the emissions are.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np

from soundgeom.errors import InputError

from .. import recording as rec
from . import rooms
from .ambient import BUILDERS as AMBIENT
from .catalog import DEFAULTS
from .scenarios import _active, _rng, build_scene, synthesize

__all__ = ["CONVENTION", "drifted_resample", "make_device_scenario"]

#: How ``truth.json`` states the clock model.
CONVENTION = (
    "t_device = (1 + drift) * t_reference + offset_s; in metres "
    "z_ij = (1 + drift_d) * (||r_i - s_j|| + o_j) + u_d with u_d = c * offset_s, "
    "o_j = c * emission_s[j] (reference clock); device 0 is the reference"
)
#: Half-length of the interpolation kernel, input samples.
HALF_TAPS = 24
#: Kaiser window parameter of the interpolation kernel.
KAISER_BETA = 8.6
#: Fractional positions of the kernel table per sample (timing quantised to 1/16384
#: sample, 1.3 ns at 48 kHz).
PHASES = 8192
#: Output samples interpolated at a time (memory: chunk x 2 HALF_TAPS per channel).
CHUNK = 1 << 15


def drifted_resample(
    x: np.ndarray, fs_in: float, start_s: float, rate: float, fs_out: float, n_out: int
) -> np.ndarray:
    """Sample ``x`` as a recorder with its own clock would.

    Output sample ``k`` is the band-limited signal at time ``start_s + k / (fs_out *
    rate)`` seconds of ``x``'s timeline (zero outside it): Kaiser-windowed sinc
    (:data:`HALF_TAPS` input samples each side, tabulated at :data:`PHASES` fractional
    positions per sample), cut off at the lower of the two Nyquist frequencies.

    Parameters
    ----------
    x : ndarray, shape (m, samples)
        Signal at ``fs_in`` Hz, sample 0 at time 0.
    fs_in, fs_out : float
        Sample rates, Hz.
    start_s : float
        When the recorder's sample 0 is taken, seconds of ``x``'s timeline.
    rate : float
        ``1 + eps``: how fast the recorder's clock runs.
    n_out : int
        Output samples.

    Returns
    -------
    ndarray, shape (m, n_out)
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    m, N = x.shape
    cut = min(1.0, fs_out / fs_in)  # cut-off, fraction of the input Nyquist
    W = int(np.ceil(HALF_TAPS / cut))
    pad = np.zeros((m, N + 2 * W + 1))
    pad[:, W : W + N] = x
    out = np.empty((m, n_out))
    taps = np.arange(-W + 1, W + 1)
    # the kernel at fractional positions quantised to 1/PHASES of a sample (a table)
    d = taps[None, :] - np.arange(PHASES + 1)[:, None] / PHASES
    u = np.clip(d / W, -1.0, 1.0)
    table = cut * np.sinc(cut * d) * np.i0(KAISER_BETA * np.sqrt(1 - u**2)) / np.i0(KAISER_BETA)
    for a in range(0, n_out, CHUNK):
        k = np.arange(a, min(a + CHUNK, n_out))
        pos = (start_s + k / (fs_out * rate)) * fs_in
        n0 = np.floor(pos).astype(np.int64)
        w = table[np.rint((pos - n0) * PHASES).astype(np.int64)]
        idx = np.clip(n0[:, None] + taps[None, :] + W, 0, pad.shape[1] - 1)
        out[:, a : a + len(k)] = np.einsum("mkt,kt->mk", pad[:, idx], w)
    return out


def _device_fs(fs: int, K: int, device_fs: list[int] | None) -> list[int]:
    if device_fs is None:
        return [fs] * K
    rates = [int(r) for r in device_fs]
    if len(rates) == 1:
        rates = rates * K
    if len(rates) != K:
        raise InputError(f"device_fs gives {len(rates)} sample rates for {K} devices")
    for r in rates:
        if not 8000 <= r <= 384000:
            raise InputError(f"device sample rates must lie in [8000, 384000] Hz, got {r}")
    return rates


def make_device_scenario(
    name: str,
    out_dir: str | Path,
    *,
    devices: int,
    device_offset_s: float = 2.0,
    drift_ppm: float = 50.0,
    device_fs: list[int] | None = None,
    seed: int = 0,
    take: int = 0,
    rt60: float | None = None,
    snr_db: float | None = None,
    fs: int | None = None,
    force: bool = False,
    audio_format: str = "flac",
    subtype: str = "PCM_24",
    per_channel: bool = False,
    level_dbfs: float = -6.0,
    mics: int | None = None,
    sounds: int | None = None,
    duration: float | None = None,
    segment: float | None = None,
    **room: Any,
) -> Path:
    """Render scenario ``name`` as recorded by ``devices`` recorders and write the folder.

    Parameters
    ----------
    name : {"claps", "chirps", "talker", "music"}
    out_dir : path
        Output folder (must be empty unless ``force``).
    devices : int
        Number of recorders ``K`` >= 2; the microphones are split over them in order
        (``numpy.array_split``: 8 microphones on 4 devices are 2 each). Default
        microphones: ``max(scenario default, 2 K)`` (claps 8, chirps 12, talker 8,
        music 12).
    device_offset_s : float
        Start offsets are up to this many seconds (each device presses record at a time
        drawn uniformly in ``[0, S]``; offsets relative to the first device).
    drift_ppm : float
        Clock drifts drawn uniformly in ``[-P, P]`` ppm (the first device: 0).
    device_fs : list of int, optional
        Sample rate of each device (one value: all); default the scenario's ``fs``.
    seed, take, rt60, snr_db, fs, mics, sounds, duration, segment, room
        As in :func:`scenarios.make_scenario` (``room``: ``max_order``, ``ray_tracing``,
        ``air_absorption``; ``segment``: talker, music; ``snr_db``: for talker, music the
        diffuse background's).
    audio_format, subtype, per_channel, level_dbfs, force
        Output: one file per device (``dev1.flac``, all its channels), or with
        ``per_channel`` one mono file per channel (``dev1_ch1.flac``, ...).

    Returns
    -------
    Path
        ``out_dir``. ``truth.json`` holds, besides the scenario's truth, ``devices`` (per
        device ``name``, ``offset_s``, ``drift``, ``drift_ppm``, ``fs``, ``start_s``
        (true timeline), ``samples``, ``microphones``, ``files``), ``clock_model`` (the
        convention), ``arrival_s`` on each microphone's device clock and the geometry with
        its device fields.

    Raises
    ------
    InputError
        Fewer than 2 devices, more devices than microphones, negative offsets or drift,
        a scenario without unknown emission times (``table``).
    """
    if name not in ("claps", "chirps", *AMBIENT):
        raise InputError(
            f"devices: the {name} scenario has one sound card (claps, chirps, talker, music only)"
        )
    K = int(devices)
    if K < 2:
        raise InputError(f"devices must be >= 2 (several recorders), got {K}")
    if not np.isfinite(device_offset_s) or device_offset_s < 0:
        raise InputError(f"device_offset_s must be >= 0 seconds, got {device_offset_s}")
    if not np.isfinite(drift_ppm) or drift_ppm < 0:
        raise InputError(f"drift_ppm must be >= 0, got {drift_ppm}")
    out_dir = Path(out_dir)
    if out_dir.exists() and out_dir.is_dir() and any(out_dir.iterdir()) and not force:
        raise rec.RecordingError(f"output folder {out_dir} is not empty (use --force to overwrite)")
    rec._check_subtype("." + audio_format.lower(), subtype)
    n_mics = mics if mics is not None else max(8 if name in ("claps", "talker") else 12, 2 * K)
    if K > n_mics:
        raise InputError(f"{K} devices for {n_mics} microphones: each device needs one")
    scene = build_scene(
        name, seed=seed, take=take, fs=fs, rt60=rt60, mics=n_mics, sounds=sounds,
        duration=duration, segment=segment, **room,
    )  # fmt: skip
    ambient = scene.background is not None  # continuous sound in a diffuse background
    rates = _device_fs(scene.fs, K, device_fs)
    rng = _rng(name, seed, 4, take)
    S = float(device_offset_s)
    starts = S * (rng.permutation(K) + rng.uniform(0.0, 1.0, K)) / K  # stratified: spread
    eps = np.r_[0.0, rng.uniform(-drift_ppm, drift_ppm, K - 1)] * 1e-6
    stops = rng.uniform(0.0, 0.3, K)  # each device stops a little before the others
    lead = S + 0.1  # every device records before the first sound
    scene = copy.copy(scene)
    scene.sources = [copy.copy(s) for s in scene.sources]
    for s in scene.sources:
        s.emit_s = round((s.emit_s + lead) * scene.fs) / scene.fs
    if scene.n_samples is not None:
        scene.n_samples += round(lead * scene.fs)
    snr = float(DEFAULTS["snr_db"] if snr_db is None else snr_db)
    # the diffuse background is one sound field on the true timeline (heard by every
    # device); white sensor noise is each device's own
    syn = synthesize(scene, snr_db=snr if ambient else np.inf, level_dbfs=0.0, subtype=subtype)
    clean, c, truth = syn.audio, syn.truth["speed_of_sound"], syn.truth
    true_arrival = np.asarray(truth["arrival_s"])
    groups = np.array_split(np.arange(n_mics), K)
    dev_names = [f"dev{d + 1}" for d in range(K)]
    files: dict[str, tuple[int, np.ndarray]] = {}
    specs, dev_truth, mic_names = [], [], []
    arrival = np.empty_like(true_arrival)
    offsets = (1 + eps) * (starts[0] - starts)
    for d in range(K):
        rows = groups[d]
        span = clean.shape[1] / scene.fs - starts[d] - stops[d]
        n_out = int(np.floor(span * rates[d] * (1 + eps[d])))
        x = drifted_resample(clean[rows], scene.fs, starts[d], 1 + eps[d], rates[d], n_out)
        arr = (1 + eps[d]) * (true_arrival[rows] - starts[d])  # on the device's clock
        arrival[rows] = arr
        if ambient:  # the background is in the sound field already: the level only
            active, dev_snr = None, None
        else:
            sig_len = [e["signal_samples"] * rates[d] / scene.fs for e in truth["sources"]]
            emis = [rooms.Emission(np.zeros(3), np.zeros(max(1, round(n))), 0) for n in sig_len]
            active, dev_snr = _active(arr, emis, rates[d], 0, n_out), snr
        noisy, noise = rooms.add_sensor_noise(
            x, _rng(name, seed, 5 + d, take), snr_db=dev_snr, active=active, level_dbfs=level_dbfs
        )
        names = (
            [f"{dev_names[d]}_ch{k + 1}" for k in range(len(rows))]
            if per_channel
            else [dev_names[d]]
        )
        if per_channel:
            for nm, ch in zip(names, noisy, strict=True):
                files[nm] = (rates[d], ch[None])
        else:
            files[names[0]] = (rates[d], noisy)
        fnames = [f"{nm}.{audio_format.lower()}" for nm in names]
        specs.append(rec.DeviceSpec(dev_names[d], fnames))
        mic_names += [f"{dev_names[d]}:{k + 1}" for k in range(len(rows))]
        dev_truth.append({
            "name": dev_names[d], "offset_s": float(offsets[d]), "drift": float(eps[d]),
            "drift_ppm": float(eps[d] * 1e6), "fs": rates[d], "start_s": float(starts[d]),
            "samples": n_out, "microphones": mic_names[-len(rows):], "files": fnames,
            "noise_rms": noise["noise_rms"], "clipped_fraction": noise["clipped_fraction"],
        })  # fmt: skip
    emit_ref = np.asarray(truth["emission_s"]) - starts[0]
    dev_idx = np.concatenate([np.full(len(g), d) for d, g in enumerate(groups)])
    from soundgeom.solvers import Geometry

    g0 = Geometry.from_dict(truth["geometry"])
    geom = Geometry(
        receivers=g0.receivers, senders=g0.senders, offsets=c * emit_ref,
        receiver_names=mic_names, sender_names=g0.sender_names,
        receiver_devices=dev_idx, device_names=dev_names, device_offsets=c * offsets,
        device_drift=eps, metadata=g0.metadata,
    )  # fmt: skip
    truth.update(
        {
            "devices": dev_truth,
            "clock_model": CONVENTION,
            "emission_s": emit_ref.tolist(),
            "arrival_s": arrival.tolist(),
            "geometry": geom.to_dict(),
            "fs": rates[0],
            "n_samples": max(d["samples"] for d in dev_truth),
            "notes": (
                "emission_s[j]: emission of source j on the reference clock (device 0); "
                "arrival_s[i][j]: direct-path arrival at microphone i on its own device's "
                "clock, (1 + drift) * (emission_s[j] + distance / c) + offset_s"
            ),
        }
    )
    truth["params"].update(
        {"devices": K, "device_offset_s": S, "drift_ppm": float(drift_ppm), "device_fs": rates}
    )
    truth["sensor"].update({"snr_db": snr if np.isfinite(snr) else None, "level_dbfs": level_dbfs})
    for j, src in enumerate(truth["sources"]):
        src["emission_s"] = float(emit_ref[j])
        src.pop("emission_sample", None)
    if "path" in truth:  # the moving source's path, on the reference clock
        path = truth["path"] = dict(truth["path"])
        for key in ("times_s", "start_s"):
            path[key] = [t + lead - starts[0] for t in path[key]]
    for k, m in enumerate(truth["microphones"]):
        m["name"], m["device"] = mic_names[k], dev_names[dev_idx[k]]
    session = rec.Session(speed_of_sound=c, devices=specs)
    pos = np.array([s.position for s in scene.sources])
    reference = rec.Reference(
        mic_names + [s.name for s in scene.sources],
        ["mic"] * n_mics + [s.kind for s in scene.sources],
        np.vstack([scene.mics, pos]),
    )
    return rec.write_folder(
        out_dir, files, rates[0], session=session, reference=reference, truth=truth,
        signals=syn.signal_files, audio_format=audio_format, subtype=subtype, force=force,
    )  # fmt: skip
