"""The recording folder: what ``soundgeom`` reads (and ``soundgeom synth`` writes).

::

    FOLDER/
      *.wav | *.flac     one multichannel file, or one mono file per channel (name order);
                         also .aiff/.aif, .w64, .rf64, .caf, .ogg (what soundfile reads)
      session.toml       optional description of the set-up
      reference.csv      optional reference geometry: name,kind,x,y,z (kind = mic|speaker|clap)
      truth.json         optional ground truth (written by ``soundgeom synth``)

Audio files are taken from the top level of the folder only (``signals/`` holds what the
speakers played, never recorded channels). With several audio files every file must be
mono, with the same sample rate and length; they are ordered by name, numbers inside a
name comparing numerically (``ch2`` before ``ch10``). Hidden files (``.name``) are ignored.

``session.toml`` (every key optional; an unknown key is an error that names it)::

    speed_of_sound = 343.0          # m/s; or temperature_c = 20.1 (then c is derived)
    humidity_pct = 45               # with temperature_c: humid-air formula (0-30 °C)
    microphones = [0, 1, 2, 3]      # channel indices that are microphones (default: all)
    loopback = 7                    # channel carrying the emitted signal, if recorded
    receiver_dim = 2                # hint: microphones lie in a plane (1 = on a line)
    dim = 2                         # every node in one plane (a 2-D scene); default 3
    latency_s = "estimate"          # TOA: output-to-input delay, seconds, or "estimate"
    receiver_delays = false         # a constant delay per microphone: true, false or "auto"
    sources = "ambient"             # TDOA: "onsets", "ambient" (continuous sound) or "auto"
    [[speakers]]                    # present -> TOA mode (emission times known)
    name = "spk1"
    signal = "signals/sweep.wav"    # what was played, mono, relative to the folder
    start_s = 0.50                  # when it started, on the recording's clock (seconds)
    drift = true                    # with [[devices]]: estimate clock drift (default: chosen)
    [[devices]]                     # present -> microphones on recorders with their own clocks
    name = "phone1"                 # microphones are then named phone1:1, phone1:2, ...
    files = ["phone1.wav"]          # all channels of these files share one clock

Every failure raises :class:`RecordingError` (a ``ValueError``) with a one-line message.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf

from soundgeom.errors import InputError

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from . import atomic

__all__ = [
    "AUDIO_SUFFIXES",
    "KINDS",
    "POSITION_EXTRAS",
    "AudioWriter",
    "DeviceAudio",
    "DeviceSpec",
    "Recording",
    "RecordingError",
    "Reference",
    "Session",
    "Speaker",
    "json_text",
    "parse_reference",
    "parse_session",
    "read_folder",
    "resample",
    "speed_from_temperature",
    "speed_in_humid_air",
    "write_folder",
]

#: File-name endings of the audio formats read as channels, per libsndfile format. Formats
#: the installed libsndfile lacks are left out (:func:`_audio_suffixes`). MP3 is not among
#: them: its decoders' start-up delay and padding shift every arrival time.
AUDIO_FORMATS = {
    "WAV": (".wav",),
    "FLAC": (".flac",),
    "AIFF": (".aiff", ".aif", ".aifc"),
    "W64": (".w64",),
    "RF64": (".rf64",),
    "CAF": (".caf",),
    "OGG": (".ogg", ".oga", ".opus"),
}


def _audio_suffixes() -> tuple[str, ...]:
    have = sf.available_formats()
    return tuple(x for fmt, exts in AUDIO_FORMATS.items() if fmt in have for x in exts)


#: Endings (lower case) of the audio files of a recording folder.
AUDIO_SUFFIXES = _audio_suffixes()
KINDS = ("mic", "speaker", "clap")
#: Columns of soundgeom's ``positions.csv`` after ``name,kind,x,y,z`` (each only when
#: known); ``reference.csv`` may carry them too (they are ignored), so a result can serve
#: as the reference of the next run.
POSITION_EXTRAS = ("offset", "emission_s", "sx", "sy", "sz")
SESSION_KEYS = (
    "speed_of_sound", "temperature_c", "humidity_pct", "microphones", "loopback", "receiver_dim",
    "dim", "latency_s", "receiver_delays",
    "sources",
)  # fmt: skip
#: Values of ``sources`` in ``session.toml``: onsets (claps and other sound events),
#: ambient (continuous sound: windowed TDOA tracks), auto (ambient when onsets are too few).
SOURCES = ("auto", "onsets", "ambient")
SPEAKER_KEYS = ("name", "signal", "start_s")
DEVICE_KEYS = ("name", "files")
SUBTYPES = {".wav": ("PCM_16", "PCM_24", "FLOAT"), ".flac": ("PCM_16", "PCM_24")}
FLAC_MAX_CHANNELS = 8
OWNED_FILES = ("session.toml", "reference.csv", "truth.json")


class RecordingError(InputError):
    """A recording folder (or one of its files) is missing or invalid; the message says why."""


def speed_from_temperature(temperature_c: float) -> float:
    """Speed of sound in dry air, m/s, at ``temperature_c`` degrees Celsius.

    ``c = 331.3 sqrt(1 + T / 273.15)`` (343.2 m/s at 20 °C).
    """
    return 331.3 * math.sqrt(1.0 + temperature_c / 273.15)


#: Range of validity of :func:`speed_in_humid_air` (Cramer 1993), °C.
HUMID_TEMPERATURE_RANGE = (0.0, 30.0)
#: Coefficients a0 ... a15 of Cramer's eq. (1993, p. 2514).
_CRAMER = (
    331.5024, 0.603055, -0.000528, 51.471935, 0.1495874, -0.000782, -1.82e-7, 3.73e-8,
    -2.93e-10, -85.20931, -0.228525, 5.91e-5, -2.835149, -2.15e-13, 29.179762, 0.000486,
)  # fmt: skip


def speed_in_humid_air(
    temperature_c: float,
    humidity_pct: float,
    *,
    pressure_kpa: float = 101.325,
    co2_fraction: float = 0.0004,
) -> float:
    """Zero-frequency speed of sound in humid air, m/s.

    O. Cramer, "The variation of the specific heat ratio and the speed of sound in air with
    temperature, pressure, humidity, and CO2 concentration", J. Acoust. Soc. Am. 93(5),
    2510-2516 (1993), the approximate formula of p. 2514, with the water-vapour mole
    fraction from the relative humidity through the enhancement factor and the saturation
    vapour pressure of R. S. Davis, Metrologia 29, 67-70 (1992) — the method of the NPL
    speed-of-sound calculator. 343.99 m/s at 20 °C, 50 % RH, 101.325 kPa, 400 ppm CO2
    (the dry-air formula of :func:`speed_from_temperature` gives 343.21 m/s, 0.23 % low).

    Parameters
    ----------
    temperature_c : float
        Air temperature, °C; the formula holds for 0 ... 30 °C.
    humidity_pct : float
        Relative humidity, percent, 0 ... 100.
    pressure_kpa : float
        Atmospheric pressure, kPa; the formula holds for 75 ... 102 kPa.
    co2_fraction : float
        Mole fraction of carbon dioxide (0.0004 = 400 ppm).

    Raises
    ------
    RecordingError
        An argument outside the formula's range of validity (the message names it).
    """
    lo, hi = HUMID_TEMPERATURE_RANGE
    if not lo <= temperature_c <= hi:
        raise RecordingError(
            f"the humid-air formula (Cramer 1993) holds for temperatures of {lo:g} to {hi:g} "
            f"°C, got temperature_c = {temperature_c:g}"
        )
    if not 0.0 <= humidity_pct <= 100.0:
        raise RecordingError(f"humidity_pct must lie in [0, 100] %, got {humidity_pct:g}")
    if not 75.0 <= pressure_kpa <= 102.0:
        raise RecordingError(
            f"the humid-air formula (Cramer 1993) holds for 75 to 102 kPa, got {pressure_kpa:g}"
        )
    if not 0.0 <= co2_fraction <= 0.01:
        raise RecordingError(f"co2_fraction must lie in [0, 0.01], got {co2_fraction:g}")
    t, p, xc = float(temperature_c), 1000.0 * float(pressure_kpa), float(co2_fraction)
    T = t + 273.15
    enhancement = 1.00062 + 3.14e-8 * p + 5.6e-7 * t * t
    p_sat = math.exp(1.2811805e-5 * T * T - 1.9509874e-2 * T + 34.04926034 - 6.3536311e3 / T)
    xw = humidity_pct / 100.0 * enhancement * p_sat / p  # water-vapour mole fraction
    a = _CRAMER
    return (
        a[0] + a[1] * t + a[2] * t * t
        + (a[3] + a[4] * t + a[5] * t * t) * xw
        + (a[6] + a[7] * t + a[8] * t * t) * p
        + (a[9] + a[10] * t + a[11] * t * t) * xc
        + a[12] * xw * xw + a[13] * p * p + a[14] * xc * xc + a[15] * xw * p * xc
    )  # fmt: skip


# --------------------------------------------------------------------------- session
@dataclass
class Speaker:
    """One speaker driven by the recording's sound card (TOA mode).

    Attributes
    ----------
    name : str
        Label, matched against ``reference.csv`` names.
    signal : str
        Path of the emitted mono signal, relative to the recording folder; at another
        sample rate than the recording it is resampled (:func:`resample`).
    start_s : float
        When the signal started, seconds on the recording's clock.
    audio : ndarray, shape (samples,), optional
        The signal, loaded by :func:`read_folder` (at the recording's sample rate).
    """

    name: str
    signal: str
    start_s: float
    audio: np.ndarray | None = field(default=None, repr=False, compare=False)


@dataclass
class DeviceSpec:
    """One ``[[devices]]`` entry: a recorder with its own clock.

    Attributes
    ----------
    name : str
        Label; its microphones are ``<name>:1``, ``<name>:2``, ... (1-based channel within
        the device, over its files in the order listed).
    files : list of str
        Its audio files (top level of the folder); all their channels share one clock.
    """

    name: str
    files: list[str]


@dataclass
class DeviceAudio:
    """A device as read from the folder: its files' common sample rate and length.

    Attributes
    ----------
    name : str
    files : list of Path
    fs : int
        Sample rate, Hz (its own clock).
    frames : int
        Samples per channel.
    channels : list of int
        Its channels' indices in the recording's channel order.
    """

    name: str
    files: list[Path]
    fs: int
    frames: int
    channels: list[int]

    @property
    def duration(self) -> float:
        """Seconds on the device's clock."""
        return self.frames / self.fs


@dataclass
class Session:
    """The parsed ``session.toml`` (all fields optional, see the module docstring)."""

    speed_of_sound: float | None = None
    temperature_c: float | None = None
    humidity_pct: float | None = None
    microphones: list[int] | None = None
    loopback: int | None = None
    receiver_dim: int | None = None
    dim: int | None = None
    latency_s: float | str | None = None
    receiver_delays: bool | str | None = None
    sources: str | None = None
    speakers: list[Speaker] = field(default_factory=list)
    devices: list[DeviceSpec] = field(default_factory=list)
    drift: bool | None = None

    @property
    def mode(self) -> str:
        """``"toa"`` when speakers with known start times are listed, else ``"tdoa"``."""
        return "toa" if self.speakers else "tdoa"

    def c(self, default: float = 343.0) -> float:
        """Speed of sound in m/s: given, derived from the temperature (and the humidity:
        :func:`speed_in_humid_air`), or ``default``."""
        if self.speed_of_sound is not None:
            return self.speed_of_sound
        if self.temperature_c is not None and self.humidity_pct is not None:
            return speed_in_humid_air(self.temperature_c, self.humidity_pct)
        if self.temperature_c is not None:
            return speed_from_temperature(self.temperature_c)
        return float(default)

    @property
    def c_source(self) -> str:
        """Where :meth:`c` comes from: ``"given"`` (``speed_of_sound``), ``"temperature"``,
        ``"temperature+humidity"`` or ``"default"``."""
        if self.speed_of_sound is not None:
            return "given"
        if self.temperature_c is not None:
            return "temperature+humidity" if self.humidity_pct is not None else "temperature"
        return "default"

    def to_toml(self) -> str:
        """The TOML text of this session (round-trips through :func:`parse_session`)."""
        lines = []
        for key in SESSION_KEYS:
            v = getattr(self, key)
            if v is not None:
                lines.append(f"{key} = {_toml_value(v)}")
        for spk in self.speakers:
            lines += [
                "",
                "[[speakers]]",
                f"name = {_toml_value(spk.name)}",
                f"signal = {_toml_value(spk.signal)}",
                f"start_s = {_toml_value(float(spk.start_s))}",
            ]
        if self.drift is not None:
            lines.append(f"drift = {_toml_value(self.drift)}")
        for dev in self.devices:
            lines += ["", "[[devices]]", f"name = {_toml_value(dev.name)}",
                      f"files = {_toml_value(list(dev.files))}"]  # fmt: skip
        return "\n".join(lines) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            raise RecordingError(f"cannot write non-finite number {v} to session.toml")
        return repr(float(v))
    if isinstance(v, str):  # a TOML basic string: JSON's escapes, but raw non-ASCII and no DEL
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise RecordingError(f"cannot write {type(v).__name__} to session.toml")


def _number(where: str, v: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RecordingError(f"{where} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise RecordingError(f"{where} must be finite, got {v}")
    if positive and v <= 0:
        raise RecordingError(f"{where} must be positive, got {v}")
    if nonneg and v < 0:
        raise RecordingError(f"{where} must be >= 0, got {v}")
    return v


def _index(where: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise RecordingError(f"{where} must be a channel index (integer), got {v!r}")
    if v < 0:
        raise RecordingError(f"{where} must be >= 0, got {v}")
    return v


def parse_session(data: dict[str, Any] | str, *, n_channels: int | None = None) -> Session:
    """Validate a ``session.toml`` (its text or its parsed table) into a :class:`Session`.

    Parameters
    ----------
    data : dict or str
        The TOML text, or the table ``tomllib`` parsed from it.
    n_channels : int, optional
        Number of recorded channels; channel indices are checked against it.

    Raises
    ------
    RecordingError
        Invalid TOML, an unknown key, or a value of the wrong type or range; the message
        names the key (``session.toml: speakers[1].start_s must be a number, ...``).
    """
    if isinstance(data, str):
        try:
            data = tomllib.loads(data)
        except tomllib.TOMLDecodeError as exc:
            raise RecordingError(f"session.toml: invalid TOML: {exc}") from None
    p = "session.toml: "
    known = (*SESSION_KEYS, "speakers", "drift", "devices")
    unknown = [k for k in data if k not in known]
    if unknown:
        raise RecordingError(f"{p}unknown key {unknown[0]!r} (known: {', '.join(known)})")
    s = Session()
    if "speed_of_sound" in data:
        s.speed_of_sound = _number(f"{p}speed_of_sound", data["speed_of_sound"], positive=True)
    if "temperature_c" in data:
        t = _number(f"{p}temperature_c", data["temperature_c"])
        if not -60.0 <= t <= 100.0:
            raise RecordingError(f"{p}temperature_c must lie in [-60, 100] °C, got {t}")
        s.temperature_c = t
    if s.speed_of_sound is not None and s.temperature_c is not None:
        raise RecordingError(f"{p}give speed_of_sound or temperature_c, not both")
    if "humidity_pct" in data:
        h = _number(f"{p}humidity_pct", data["humidity_pct"])
        if not 0.0 <= h <= 100.0:
            raise RecordingError(f"{p}humidity_pct must lie in [0, 100] %, got {h:g}")
        if s.temperature_c is None:
            raise RecordingError(f"{p}humidity_pct needs temperature_c (c is derived from both)")
        lo, hi = HUMID_TEMPERATURE_RANGE
        if not lo <= s.temperature_c <= hi:
            raise RecordingError(
                f"{p}humidity_pct: the humid-air formula (Cramer 1993) holds for "
                f"temperature_c in [{lo:g}, {hi:g}] °C, got {s.temperature_c:g} (give "
                "speed_of_sound, or temperature_c alone for the dry-air formula)"
            )
        s.humidity_pct = h
    if "microphones" in data:
        mics = data["microphones"]
        if not isinstance(mics, list) or not mics:
            raise RecordingError(f"{p}microphones must be a non-empty list of channel indices")
        s.microphones = [_index(f"{p}microphones[{k}]", v) for k, v in enumerate(mics)]
        if len(set(s.microphones)) != len(s.microphones):
            raise RecordingError(f"{p}microphones lists a channel twice")
    if "loopback" in data:
        s.loopback = _index(f"{p}loopback", data["loopback"])
        if s.microphones is not None and s.loopback in s.microphones:
            raise RecordingError(f"{p}loopback channel {s.loopback} is also in microphones")
    if "receiver_dim" in data:
        rd = data["receiver_dim"]
        if isinstance(rd, bool) or rd not in (1, 2, 3):
            raise RecordingError(f"{p}receiver_dim must be 1, 2 or 3, got {rd!r}")
        s.receiver_dim = int(rd)
    if "dim" in data:
        dm = data["dim"]
        if isinstance(dm, bool) or dm not in (2, 3):
            raise RecordingError(f"{p}dim must be 2 (every node in one plane) or 3, got {dm!r}")
        s.dim = int(dm)
        if s.receiver_dim is not None and s.receiver_dim > s.dim:
            raise RecordingError(f"{p}receiver_dim = {s.receiver_dim} exceeds dim = {s.dim}")
    if "latency_s" in data:
        lat = data["latency_s"]
        if lat != "estimate":
            lat = _number(f"{p}latency_s", lat)
            if abs(lat) > 10:
                raise RecordingError(f"{p}latency_s must be seconds within +-10, got {lat:g}")
        s.latency_s = lat
    if "receiver_delays" in data:  # solvers.calibrate(receiver_delays=...)
        rd = data["receiver_delays"]
        if rd not in (True, False, "auto") or not isinstance(rd, (bool, str)):
            raise RecordingError(f"{p}receiver_delays must be true, false or 'auto', got {rd!r}")
        s.receiver_delays = rd
    if "sources" in data:
        src = data["sources"]
        if src not in SOURCES:
            raise RecordingError(f"{p}sources must be one of {', '.join(map(repr, SOURCES))}, "
                                 f"got {src!r}")  # fmt: skip
        s.sources = src
    if n_channels is not None:
        _check_channels(s, n_channels)
    if "speakers" in data:
        spk = data["speakers"]
        if not isinstance(spk, list) or not all(isinstance(x, dict) for x in spk):
            raise RecordingError(f"{p}speakers must be an array of tables ([[speakers]])")
        names: set[str] = set()
        for j, entry in enumerate(spk):
            w = f"{p}speakers[{j}]"
            bad = [k for k in entry if k not in SPEAKER_KEYS]
            if bad:
                raise RecordingError(
                    f"{w}: unknown key {bad[0]!r} (known: {', '.join(SPEAKER_KEYS)})"
                )
            for k in SPEAKER_KEYS:
                if k not in entry:
                    raise RecordingError(f"{w}.{k} is missing")
            name, sig = entry["name"], entry["signal"]
            if not isinstance(name, str) or not name.strip():
                raise RecordingError(f"{w}.name must be a non-empty string")
            if name in names:
                raise RecordingError(f"{w}.name {name!r} is used twice")
            names.add(name)
            if not isinstance(sig, str) or not sig.strip():
                raise RecordingError(f"{w}.signal must be a path (string)")
            if Path(sig).is_absolute() or ".." in Path(sig).parts:
                raise RecordingError(f"{w}.signal must be a path inside the folder, got {sig!r}")
            start = _number(f"{w}.start_s", entry["start_s"], nonneg=True)
            s.speakers.append(Speaker(name=name, signal=sig, start_s=start))
    if "devices" in data:
        s.devices = _parse_devices(data["devices"], p)
        if s.speakers:
            raise RecordingError(
                f"{p}[[speakers]] and [[devices]] together are not supported: speaker start "
                "times need one clock (TOA); recorders with their own clocks take claps (TDOA)"
            )
        if s.loopback is not None:
            raise RecordingError(f"{p}loopback needs one clock: not supported with [[devices]]")
    if "drift" in data:
        if not isinstance(data["drift"], bool):
            raise RecordingError(f"{p}drift must be true or false, got {data['drift']!r}")
        if not s.devices:
            raise RecordingError(f"{p}drift is about device clocks: it needs [[devices]]")
        s.drift = data["drift"]
    if s.sources is not None and s.sources != "auto" and s.speakers:
        raise RecordingError(
            f"{p}sources = {s.sources!r} is for recordings without [[speakers]] (TDOA)"
        )
    return s


def _check_channels(s: Session, n_channels: int) -> None:
    """The session's channel indices against the recording's ``n_channels``."""
    p = "session.toml: "
    for k, ch in enumerate(s.microphones or []):
        if ch >= n_channels:
            raise RecordingError(
                f"{p}microphones[{k}] = {ch} but the recording has {n_channels} channels"
            )
    if s.loopback is not None and s.loopback >= n_channels:
        raise RecordingError(
            f"{p}loopback = {s.loopback} but the recording has {n_channels} channels"
        )


def _parse_devices(devs: Any, p: str) -> list[DeviceSpec]:
    """The ``[[devices]]`` array of tables (names unique, each file in one device)."""
    if not isinstance(devs, list) or not devs or not all(isinstance(x, dict) for x in devs):
        raise RecordingError(f"{p}devices must be a non-empty array of tables ([[devices]])")
    out: list[DeviceSpec] = []
    owner: dict[str, str] = {}
    for k, entry in enumerate(devs):
        w = f"{p}devices[{k}]"
        bad = [x for x in entry if x not in DEVICE_KEYS]
        if bad:
            raise RecordingError(f"{w}: unknown key {bad[0]!r} (known: {', '.join(DEVICE_KEYS)})")
        for x in DEVICE_KEYS:
            if x not in entry:
                raise RecordingError(f"{w}.{x} is missing")
        name, files = entry["name"], entry["files"]
        if not isinstance(name, str) or not name.strip() or ":" in name or name != name.strip():
            raise RecordingError(
                f"{w}.name must be a non-empty string without ':' or surrounding spaces "
                f"(microphones are named <device>:<channel>), got {name!r}"
            )
        if any(d.name == name for d in out):
            raise RecordingError(f"{w}.name {name!r} is used twice")
        if not isinstance(files, list) or not files or not all(isinstance(f, str) for f in files):
            raise RecordingError(f"{w}.files must be a non-empty list of file names")
        for f in files:
            if Path(f).name != f or f.startswith("."):
                raise RecordingError(
                    f"{w}.files: {f!r} must be an audio file at the top level of the folder"
                )
            if f in owner:
                where = "twice in" if owner[f] == name else f"in devices {owner[f]!r} and"
                raise RecordingError(f"{w}.files: {f} is listed {where} {name!r}")
            owner[f] = name
        out.append(DeviceSpec(name, list(files)))
    return out


# ------------------------------------------------------------------------- reference
@dataclass
class Reference:
    """The reference geometry of ``reference.csv``.

    Attributes
    ----------
    names : list of str
    kinds : list of str
        Each ``"mic"``, ``"speaker"`` or ``"clap"``.
    positions : ndarray, shape (k, 3)
        Metres.
    """

    names: list[str]
    kinds: list[str]
    positions: np.ndarray

    def select(self, kind: str | tuple[str, ...]) -> tuple[list[str], np.ndarray]:
        """Names and positions (shape (k, 3), metres) of the rows of the given kind(s)."""
        kinds = (kind,) if isinstance(kind, str) else tuple(kind)
        idx = [i for i, k in enumerate(self.kinds) if k in kinds]
        return [self.names[i] for i in idx], self.positions[idx].reshape(-1, 3)

    def to_csv(self) -> str:
        """CSV text with the header ``name,kind,x,y,z``."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["name", "kind", "x", "y", "z"])
        for n, k, p in zip(self.names, self.kinds, self.positions, strict=True):
            w.writerow([n, k, *(repr(float(x)) for x in p)])
        return buf.getvalue()


def parse_reference(text: str) -> Reference:
    """Parse ``reference.csv`` text (header ``name,kind,x,y,z``; blank lines ignored).

    soundgeom's own ``positions.csv`` is accepted too: the header may go on with any of
    :data:`POSITION_EXTRAS` (``offset``, ``emission_s``, ``sx``, ``sy``, ``sz``), whose
    values are ignored, and a row with x, y and z all empty (a node the run could not
    determine) is skipped.

    Raises
    ------
    RecordingError
        Wrong header, wrong number of fields, unknown kind, non-numeric or non-finite
        coordinates, or a repeated name; the message gives the line number.
    """
    rows = list(csv.reader(io.StringIO(text)))
    rows = [(i + 1, r) for i, r in enumerate(rows) if r and any(c.strip() for c in r)]
    if not rows:
        raise RecordingError("reference.csv is empty (expected header name,kind,x,y,z)")
    header = [c.strip().lower() for c in rows[0][1]]
    extra = header[5:]
    if header[:5] != ["name", "kind", "x", "y", "z"] or any(
        c not in POSITION_EXTRAS for c in extra
    ):
        raise RecordingError(
            f"reference.csv: header must be name,kind,x,y,z (optionally followed by "
            f"{','.join(POSITION_EXTRAS)}), got {','.join(rows[0][1])}"
        )
    if len(set(extra)) != len(extra):
        raise RecordingError("reference.csv: a column name is repeated in the header")
    width = len(header)
    names, kinds, pos, seen = [], [], [], set()
    for line, r in rows[1:]:
        if len(r) != width:
            raise RecordingError(
                f"reference.csv line {line}: expected {width} fields, got {len(r)}"
            )
        name, kind = r[0].strip(), r[1].strip().lower()
        if not name:
            raise RecordingError(f"reference.csv line {line}: empty name")
        if kind not in KINDS:
            raise RecordingError(
                f"reference.csv line {line}: kind must be mic, speaker or clap, got {r[1]!r}"
            )
        if name in seen:
            raise RecordingError(f"reference.csv line {line}: name {name!r} is used twice")
        seen.add(name)
        if not any(c.strip() for c in r[2:5]):
            continue  # undetermined in the run that wrote it: no reference position
        try:
            xyz = [float(c) for c in r[2:5]]
        except ValueError:
            raise RecordingError(
                f"reference.csv line {line}: x, y, z must be numbers, got {','.join(r[2:5])}"
            ) from None
        if not all(math.isfinite(c) for c in xyz):
            raise RecordingError(f"reference.csv line {line}: coordinates must be finite")
        names.append(name)
        kinds.append(kind)
        pos.append(xyz)
    return Reference(names, kinds, np.array(pos, dtype=float).reshape(-1, 3))


# ------------------------------------------------------------------------- recording
@dataclass
class Recording:
    """A recording folder: its session, reference and (lazily read) audio.

    The audio files are checked when the folder is read (headers: channels, rate, length);
    the samples are read on first use of :attr:`audio`, or in pieces with :meth:`blocks`
    and :meth:`read`, so a long recording never has to fit in memory.

    Attributes
    ----------
    path : Path
    fs : int
        Sample rate, Hz.
    channel_names : list of str
        ``ch0``, ``ch1``, ... for one multichannel file; file stems for one file per channel.
    session : Session
        Empty :class:`Session` when there is no ``session.toml``.
    reference : Reference or None
    truth : dict or None
        The parsed ``truth.json`` of a synthetic recording.
    files : list of Path
        The audio files, in channel order (one multichannel file or one mono file each).
    frames : int
        Samples per channel.
    devices : list of DeviceAudio
        With ``[[devices]]`` in ``session.toml``: the recorders, each on its own clock
        (sample rate, length); ``fs`` is then the first (reference) device's rate,
        ``frames`` the longest device's length, channel names are ``<device>:<k>``, and
        :meth:`read` reads each channel at sample indices of its own device (zeros past its
        end). Empty for one clock.
    """

    path: Path
    fs: int
    channel_names: list[str]
    session: Session
    reference: Reference | None = None
    truth: dict[str, Any] | None = None
    files: list[Path] = field(default_factory=list)
    frames: int = 0
    devices: list[DeviceAudio] = field(default_factory=list)
    _audio: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def audio(self) -> np.ndarray:
        """All samples, float64 in [-1, 1], shape (channels, samples) (read on first use)."""
        if self._audio is None:
            self._audio = self.read(0, self.frames)
        return self._audio

    @property
    def loaded(self) -> bool:
        """Whether all samples are in memory (after a first use of :attr:`audio`)."""
        return self._audio is not None

    @property
    def n_channels(self) -> int:
        return len(self.channel_names)

    @property
    def n_samples(self) -> int:
        return int(self.frames)

    @property
    def duration(self) -> float:
        """Seconds."""
        return self.n_samples / self.fs

    def read(self, start: int, stop: int, channels: list[int] | None = None) -> np.ndarray:
        """Samples ``start:stop`` (clipped to the recording) of ``channels`` (default all).

        Returns
        -------
        ndarray, shape (len(channels), stop - start), float64
        """
        start, stop = max(int(start), 0), min(int(stop), self.frames)
        stop = max(stop, start)
        chans = list(range(self.n_channels)) if channels is None else list(channels)
        if self._audio is not None:
            return self._audio[chans, start:stop]
        if self.devices:
            return self._read_devices(start, stop, chans)
        if len(self.files) == 1:
            data = _read_audio(self.files[0], start, stop)
            return data[chans]
        out = np.empty((len(chans), stop - start))  # one file at a time: no second copy
        for i, c in enumerate(chans):
            out[i] = _read_audio(self.files[c], start, stop)[0]
        return out

    def _read_devices(self, start: int, stop: int, chans: list[int]) -> np.ndarray:
        """Samples ``start:stop`` of each channel on its own device's clock (zero-padded)."""
        out = np.zeros((len(chans), stop - start))
        for dev in self.devices:
            want = [(r, dev.channels.index(c)) for r, c in enumerate(chans) if c in dev.channels]
            if not want or start >= dev.frames:
                continue
            parts = [_read_audio(f, start, min(stop, dev.frames)) for f in dev.files]
            data = np.vstack(parts)
            for r, k in want:
                out[r, : data.shape[1]] = data[k]
        return out

    def device_of(self, channel: int) -> int:
        """Index into :attr:`devices` of the device recording ``channel``."""
        return next(k for k, d in enumerate(self.devices) if channel in d.channels)

    def blocks(self, channels: list[int] | None = None, blocksize: int = 1 << 16):
        """Iterate over the audio in consecutive blocks (len(channels), <= blocksize).

        The files stay open and are decoded in order (:meth:`reader`); the samples are
        those of :meth:`read`.
        """
        chans = list(range(self.n_channels)) if channels is None else list(channels)
        with self.reader(chans) as read:
            for b0 in range(0, self.frames, blocksize):
                out = np.empty((len(chans), min(blocksize, self.frames - b0)))
                read(out)
                yield out

    @contextmanager
    def reader(self, channels: list[int] | None = None) -> Iterator[Callable[[np.ndarray], int]]:
        """The audio of ``channels`` (default all) decoded in order into arrays the caller
        gives: yields ``read(out)``, which writes the next ``k`` samples into ``out``
        (len(channels), k) float64 -- the samples of :meth:`read` -- and returns how many
        it wrote (fewer at the end of the recording, 0 after it).

        The files stay open while the context lasts and are decoded in order (no seek per
        block, which costs as much as the decoding for FLAC), straight into ``out``: a
        streaming consumer that owns its buffer (:meth:`StreamingDetector.feed_from
        <soundgeom.detectors.StreamingDetector.feed_from>`) copies no samples.
        """
        chans = list(range(self.n_channels)) if channels is None else list(channels)
        pos = 0
        if self._audio is not None or not self.files or self.devices:  # devices: own clocks

            def read(out: np.ndarray) -> int:
                nonlocal pos
                k = max(min(out.shape[1], self.frames - pos), 0)
                out[:, :k] = self.read(pos, pos + k, chans)
                pos += k
                return k

            yield read
            return
        one = len(self.files) == 1
        paths = self.files[:1] if one else [self.files[c] for c in chans]
        handles = []
        try:
            try:
                handles = [sf.SoundFile(str(f)) for f in paths]
            except (sf.LibsndfileError, RuntimeError, OSError) as exc:
                raise RecordingError(f"cannot read audio file: {exc}") from None

            def read(out: np.ndarray) -> int:
                nonlocal pos
                k = max(min(out.shape[1], self.frames - pos), 0)
                if not k:
                    return 0
                try:
                    if one:
                        out[:, :k] = handles[0].read(k, dtype="float64", always_2d=True).T[chans]
                    else:
                        for i, fh in enumerate(handles):
                            got = len(fh.read(k, dtype="float64", out=out[i, :k]))
                            out[i, got:k] = 0.0
                except (sf.LibsndfileError, RuntimeError) as exc:
                    raise RecordingError(f"cannot read audio at frame {pos}: {exc}") from None
                pos += k
                return k

            yield read
        finally:
            for fh in handles:
                fh.close()

    @property
    def mic_channels(self) -> list[int]:
        """Channel indices of the microphones (``session.microphones``, else all but loopback)."""
        if self.session.microphones is not None:
            return list(self.session.microphones)
        return [c for c in range(self.n_channels) if c != self.session.loopback]

    def mic_name(self, channel: int) -> str:
        """The name of the microphone on ``channel`` (0-based): ``micK`` for the K-th channel
        that is not the loopback, whichever channels ``session.microphones`` selects, so a
        left-out channel never renames the others (``reference.csv`` stays valid).
        With devices: ``<device>:<k>``, the k-th channel (1-based) of its device."""
        if self.devices:
            return self.channel_names[channel]
        lb = self.session.loopback
        if channel == lb:
            return f"ch{channel + 1}"
        return f"mic{channel + 1 - (lb is not None and channel > lb)}"

    def truth_geometry(self):
        """The ground truth as a :class:`solvers.Geometry` (None without ``truth.json``)."""
        if self.truth is None or "geometry" not in self.truth:
            return None
        from soundgeom.solvers import Geometry

        return Geometry.from_dict(self.truth["geometry"])


def _natural_key(name: str) -> list[Any]:
    return [(0, int(t), t) if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", name)]


def audio_files(folder: Path) -> list[Path]:
    """The audio files of a recording folder, in channel order."""
    files = [
        f
        for f in Path(folder).iterdir()
        if f.is_file() and not f.name.startswith(".") and f.suffix.lower() in AUDIO_SUFFIXES
    ]
    return sorted(files, key=lambda f: _natural_key(f.name))


def _read_audio(f: Path, start: int = 0, stop: int | None = None) -> np.ndarray:
    """Samples ``start:stop`` of an audio file, float64, shape (channels, samples)."""
    try:
        data, _ = sf.read(str(f), start=start, stop=stop, dtype="float64", always_2d=True)
    except (sf.LibsndfileError, RuntimeError, OSError) as exc:
        raise RecordingError(f"cannot read audio file {f.name}: {exc}") from None
    return data.T


def _audio_info(f: Path) -> tuple[int, int, int]:
    """(channels, sample rate, frames) from an audio file's header."""
    try:
        info = sf.info(str(f))
    except (sf.LibsndfileError, RuntimeError, OSError) as exc:
        raise RecordingError(f"cannot read audio file {f.name}: {exc}") from None
    return int(info.channels), int(info.samplerate), int(info.frames)


def read_folder(path: str | Path, *, load_signals: bool = True) -> Recording:
    """Read a recording folder.

    Parameters
    ----------
    path : str or Path
        The folder.
    load_signals : bool
        Load each speaker's emitted signal into :attr:`Speaker.audio`.

    Returns
    -------
    Recording

    Raises
    ------
    RecordingError
        Missing folder, no audio, several files that are not mono or whose sample rates or
        lengths differ, an invalid ``session.toml`` (naming the key), ``reference.csv`` or
        ``truth.json``, or a speaker signal that is missing or not mono.
    """
    folder = Path(path)
    if not folder.exists():
        raise RecordingError(f"recording folder not found: {folder}")
    if not folder.is_dir():
        raise RecordingError(f"not a folder: {folder} (a recording is a folder of audio files)")
    files = audio_files(folder)
    if not files:
        raise RecordingError(f"no audio ({', '.join('*' + x for x in AUDIO_SUFFIXES)}) in {folder}")
    st = folder / "session.toml"
    devices: list[DeviceAudio] = []
    text, table, session = _session_devices(st)
    specs = session.devices if session is not None else []
    if specs:
        files, devices = _device_layout(folder, files, specs)
        fs, frames = devices[0].fs, max(d.frames for d in devices)
        names = [f"{d.name}:{k + 1}" for d in devices for k in range(len(d.channels))]
        n_ch = len(names)
    elif len(files) == 1:
        n_ch, fs, frames = _audio_info(files[0])
        names = [f"ch{k}" for k in range(n_ch)]
    else:
        infos = [_audio_info(f) for f in files]
        for f, (c, _, _) in zip(files, infos, strict=True):
            if c != 1:
                others = ", ".join(g.name for g in files if g != f)
                raise RecordingError(
                    f"{f.name} has {c} channels, and {others} "
                    f"{'is' if len(files) == 2 else 'are'} also at the top level: every "
                    "top-level audio file is read as microphone channels, so with several "
                    "files each must be mono (one file per channel); a speaker signal "
                    "belongs in signals/"
                )
        rates = [r for _, r, _ in infos]
        lengths = [n for _, _, n in infos]
        if len(set(rates)) > 1:
            k = next(i for i, r in enumerate(rates) if r != rates[0])
            raise RecordingError(
                f"sample rates differ: {files[0].name} is {rates[0]} Hz, "
                f"{files[k].name} is {rates[k]} Hz"
            )
        if len(set(lengths)) > 1:
            k = next(i for i, n in enumerate(lengths) if n != lengths[0])
            raise RecordingError(
                f"lengths differ: {files[0].name} has {lengths[0]} samples, "
                f"{files[k].name} has {lengths[k]}"
            )
        fs, frames, n_ch = rates[0], lengths[0], len(files)
        names = [f.stem for f in files]
    if frames == 0:
        raise RecordingError(f"the audio in {folder} is empty (0 samples)")

    if text is None:
        session = Session()
    else:
        if session is None:  # no [[devices]]: validated after the audio, as it always was
            session = parse_session(text if table is None else table, n_channels=n_ch)
        else:  # parsed once, with the devices: only the channel indices are left to check
            _check_channels(session, n_ch)
        if load_signals:
            for j, spk in enumerate(session.speakers):
                spk.audio = _speaker_signal(folder, j, spk, fs)

    reference = None
    rc = folder / "reference.csv"
    if rc.exists():
        reference = parse_reference(_read_text(rc))

    truth = None
    tj = folder / "truth.json"
    if tj.exists():
        try:
            truth = json.loads(_read_text(tj))
        except json.JSONDecodeError as exc:
            raise RecordingError(f"truth.json: invalid JSON: {exc}") from None
        if not isinstance(truth, dict):
            raise RecordingError("truth.json must hold a JSON object")
    return Recording(folder, fs, names, session, reference, truth, files=files, frames=frames,
                     devices=devices)  # fmt: skip


def _session_devices(st: Path) -> tuple[str | None, dict[str, Any] | None, Session | None]:
    """``session.toml`` read and parsed once: its text (None: no file), its TOML table
    (None: invalid TOML, reported by the full parse) and, when it has ``[[devices]]`` (needed
    to find the audio), the validated :class:`Session` (channel indices not yet checked);
    a session without them is validated later, after the audio, as it always was."""
    if not st.exists():
        return None, None, None
    text = _read_text(st)
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return text, None, None
    return text, table, parse_session(table) if "devices" in table else None


def _device_layout(
    folder: Path, found: list[Path], specs: list[DeviceSpec]
) -> tuple[list[Path], list[DeviceAudio]]:
    """The devices' files, rates, lengths and channels (``[[devices]]`` checked on disk)."""
    p = "session.toml: "
    files: list[Path] = []
    devices: list[DeviceAudio] = []
    ch = 0
    for k, spec in enumerate(specs):
        w = f"{p}devices[{k}] ({spec.name})"
        paths = []
        for name in spec.files:
            f = folder / name
            if not f.is_file():
                raise RecordingError(f"{w}: file not found: {name}")
            if f.suffix.lower() not in AUDIO_SUFFIXES:
                raise RecordingError(
                    f"{w}: {name} is not an audio file ({', '.join(AUDIO_SUFFIXES)})"
                )
            paths.append(f)
        infos = [_audio_info(f) for f in paths]
        for f, (_, r, n) in zip(paths, infos, strict=True):
            if r != infos[0][1]:
                raise RecordingError(
                    f"{w}: files of one device share one clock, but {paths[0].name} is "
                    f"{infos[0][1]} Hz and {f.name} is {r} Hz"
                )
            if n != infos[0][2]:
                raise RecordingError(
                    f"{w}: files of one device must have the same length, but "
                    f"{paths[0].name} has {infos[0][2]} samples and {f.name} has {n}"
                )
        if infos[0][2] == 0:
            raise RecordingError(f"{w}: the audio is empty (0 samples)")
        n_ch = sum(c for c, _, _ in infos)
        devices.append(DeviceAudio(spec.name, paths, infos[0][1], infos[0][2],
                                   list(range(ch, ch + n_ch))))  # fmt: skip
        files += paths
        ch += n_ch
    listed = {f for d in specs for f in d.files}
    stray = [f.name for f in found if f.name not in listed]
    if stray:
        raise RecordingError(
            f"{p}audio file {stray[0]} is in no [[devices]] entry: list it in one device's "
            "files (every top-level audio file is recorded channels)"
        )
    return files, devices


def _read_text(f: Path) -> str:
    try:
        return f.read_text(encoding="utf-8-sig")  # a BOM (spreadsheet export) is fine
    except UnicodeDecodeError:
        raise RecordingError(f"{f.name} is not UTF-8 text") from None


def _speaker_signal(folder: Path, j: int, spk: Speaker, fs: int) -> np.ndarray:
    """The emitted signal at the recording's rate ``fs`` (resampled when it differs)."""
    w = f"session.toml: speakers[{j}].signal"
    f = folder / spk.signal
    if not f.is_file():
        raise RecordingError(f"{w}: file not found: {spk.signal}")
    _, r, _ = _audio_info(f)
    a = _read_audio(f)
    if a.shape[0] != 1:
        raise RecordingError(f"{w}: {spk.signal} must be mono, has {a.shape[0]} channels")
    if r != fs:
        return resample(a[0], r, fs)
    return a[0]


def resample(x: np.ndarray, fs_from: int, fs_to: int) -> np.ndarray:
    """Resample a signal by the exact rational ratio ``fs_to / fs_from``.

    Polyphase filtering (:func:`scipy.signal.resample_poly`, Kaiser-windowed FIR, zero
    phase): sample 0 stays at time 0, so a signal played at ``start_s`` keeps its timing.

    Parameters
    ----------
    x : ndarray, shape (samples,)
    fs_from, fs_to : int
        Sample rates, Hz.

    Returns
    -------
    ndarray, shape (ceil(samples * fs_to / fs_from),)
    """
    from scipy.signal import resample_poly

    g = math.gcd(int(fs_from), int(fs_to))
    return resample_poly(np.asarray(x, dtype=float), int(fs_to) // g, int(fs_from) // g)


# --------------------------------------------------------------------------- writing
def _check_subtype(suffix: str, subtype: str) -> None:
    if suffix not in SUBTYPES:
        raise RecordingError(f"audio format must be wav or flac, got {suffix.lstrip('.')!r}")
    if subtype not in SUBTYPES[suffix]:
        raise RecordingError(
            f"{suffix.lstrip('.')} supports {', '.join(SUBTYPES[suffix])}, not {subtype!r}"
        )


def _pcm_ready(x: np.ndarray, subtype: str) -> np.ndarray:
    """Clip to the representable range of ``subtype`` (libsndfile would wrap around)."""
    if subtype.startswith("PCM_"):
        bits = int(subtype[4:])
        return np.clip(x, -1.0, 1.0 - 2.0 ** (1 - bits))
    return x


def write_audio(f: Path, x: np.ndarray, fs: int, subtype: str) -> None:
    """Write ``x`` (shape (samples,) or (channels, samples)) to ``f`` (wav or flac)."""
    suffix = f.suffix.lower()
    _check_subtype(suffix, subtype)
    x = np.asarray(x, dtype=float)
    data = x if x.ndim == 1 else x.T
    f.parent.mkdir(parents=True, exist_ok=True)
    try:
        if suffix == ".wav" and subtype == "FLOAT":  # no time-stamped PEAK chunk: same bytes
            from scipy.io import wavfile

            wavfile.write(str(f), int(fs), np.ascontiguousarray(data, dtype=np.float32))
        else:
            sf.write(str(f), _pcm_ready(data, subtype), int(fs), subtype=subtype)
    except (sf.LibsndfileError, RuntimeError, ValueError) as exc:
        raise RecordingError(f"cannot write {f.name}: {exc}") from None


class AudioWriter:
    """Recording audio written block by block: one file, or one mono file per channel.

    Opened by :func:`write_folder` for audio that comes in blocks (an object with
    ``n_channels`` and ``write(writer)``, e.g. ``synth.StreamedAudio``). The files are
    named as :func:`write_folder` names them; PCM blocks are clipped as
    :func:`write_audio` clips them, and FLOAT wav files carry no time-stamped PEAK chunk.
    """

    def __init__(
        self, folder: Path, n_channels: int, fs: int, suffix: str, subtype: str, per_channel: bool
    ) -> None:
        _check_subtype(suffix, subtype)
        if suffix == ".flac" and n_channels > FLAC_MAX_CHANNELS:
            per_channel = True
        self.per_channel, self.subtype = per_channel, subtype
        width = max(2, len(str(n_channels)))
        names = (
            [f"ch{k + 1:0{width}d}{suffix}" for k in range(n_channels)]
            if per_channel
            else [f"audio{suffix}"]
        )
        self._files: list[sf.SoundFile] = []
        try:
            for name in names:
                f = sf.SoundFile(
                    str(folder / name), "w", int(fs), 1 if per_channel else n_channels,
                    subtype=subtype,
                )  # fmt: skip
                if subtype == "FLOAT":  # SFC_SET_ADD_PEAK_CHUNK off: reproducible bytes
                    sf._snd.sf_command(f._file, 0x1050, sf._ffi.NULL, 0)
                self._files.append(f)
        except (sf.LibsndfileError, RuntimeError) as exc:
            self.close()
            raise RecordingError(f"cannot write audio: {exc}") from None

    def write(self, block: np.ndarray) -> None:
        """Append ``block``, shape (channels, samples), to the (one) recording file."""
        if self.per_channel:
            for k, ch in enumerate(np.asarray(block)):
                self.write_channel(k, ch)
        else:
            self._files[0].write(_pcm_ready(np.asarray(block, dtype=float).T, self.subtype))

    def write_channel(self, k: int, x: np.ndarray) -> None:
        """Append samples ``x``, shape (samples,), to channel ``k``'s own file."""
        if not self.per_channel:
            raise RecordingError("write_channel needs one file per channel")
        self._files[k].write(_pcm_ready(np.asarray(x, dtype=float), self.subtype))

    def close(self) -> None:
        for f in self._files:
            f.close()


def write_folder(
    out: str | Path,
    audio: np.ndarray,
    fs: int,
    *,
    session: Session | None = None,
    reference: Reference | None = None,
    truth: dict[str, Any] | None = None,
    signals: dict[str, np.ndarray] | None = None,
    audio_format: str = "flac",
    subtype: str = "PCM_24",
    per_channel: bool = False,
    force: bool = False,
    extra_files: dict[str, str] | None = None,
) -> Path:
    """Write a recording folder atomically (all files appear, or none).

    Parameters
    ----------
    out : str or Path
        The folder; it must be empty or absent unless ``force``.
    audio : ndarray, shape (channels, samples), or streamed audio
        Samples in [-1, 1]; values outside are clipped for PCM subtypes. Audio too long
        to hold is an object with ``n_channels`` and ``write(writer)`` that writes its
        blocks through an :class:`AudioWriter` (``synth.StreamedAudio``).
        Several recorders (``[[devices]]``): a dict of file name (top level, without
        suffix) -> ``(fs, samples)`` with samples of shape (channels, samples), each file
        at its own rate and length (``fs`` then only sets the rate of ``signals``).
    fs : int
        Sample rate, Hz.
    session, reference, truth : optional
        Written as ``session.toml``, ``reference.csv`` and ``truth.json``.
    signals : dict, optional
        Relative path (e.g. ``"signals/sweep.wav"``) -> mono signal written there, float
        for wav and PCM_24 for flac.
    audio_format : {"flac", "wav"}
    subtype : {"PCM_16", "PCM_24", "FLOAT"}
        Bit depth (FLOAT is wav only).
    per_channel : bool
        One mono file per channel (``ch01.flac``, ``ch02.flac``, ...) instead of one file;
        always so for FLAC with more than 8 channels (the FLAC format's limit).
    force : bool
        Replace the recording files of a non-empty folder (audio at its top level,
        ``session.toml``, ``reference.csv``, ``truth.json``, ``signals/``, and any
        ``extra_files`` names); other files are kept.
    extra_files : dict, optional
        Relative path -> text, for example a README.

    Returns
    -------
    Path
        ``out``.
    """
    out = Path(out)
    suffix = "." + audio_format.lower().lstrip(".")
    _check_subtype(suffix, subtype)
    per_file = isinstance(audio, dict)
    streamed = hasattr(audio, "n_channels") and hasattr(audio, "write")
    if per_file:
        for name, (_, x) in audio.items():
            if Path(name).name != name or not np.all(np.isfinite(x)) or np.ndim(x) != 2:
                raise RecordingError(f"audio file {name!r}: a top-level name and finite "
                                     "(channels, samples) samples are needed")  # fmt: skip
    elif not streamed:
        audio = np.asarray(audio, dtype=float)
        if audio.ndim != 2 or audio.shape[1] == 0:
            raise RecordingError(f"audio must have shape (channels, samples), got {audio.shape}")
        if not np.all(np.isfinite(audio)):
            raise RecordingError("audio contains NaN or infinite samples")
    if out.exists() and not out.is_dir():
        raise RecordingError(f"output {out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not force:
        raise RecordingError(f"output folder {out} is not empty (use --force to overwrite)")
    for rel in [*(signals or {}), *(extra_files or {})]:
        if Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise RecordingError(f"file name must be relative to the folder, got {rel!r}")
    if not streamed and not per_file and suffix == ".flac" and audio.shape[0] > FLAC_MAX_CHANNELS:
        per_channel = True
    if force and out.is_dir():  # replace only a recording soundgeom wrote, never someone's
        foreign = atomic.foreign_files(out, _recording_files(out, extra=list(extra_files or {})))
        if foreign:
            raise RecordingError(
                f"{out} holds a recording soundgeom did not write ({foreign[0]}): --force "
                "replaces only recordings written by soundgeom; choose another folder"
            )
    with atomic.staged_dir(out) as tmp:
        if per_file:
            for name, (rate, x) in audio.items():
                x = np.asarray(x, dtype=float)
                write_audio(tmp / f"{name}{suffix}", x[0] if len(x) == 1 else x, rate, subtype)
        elif streamed:
            writer = AudioWriter(tmp, audio.n_channels, fs, suffix, subtype, per_channel)
            try:
                audio.write(writer)
            finally:
                writer.close()
        elif per_channel:
            width = max(2, len(str(audio.shape[0])))
            for k, ch in enumerate(audio):
                write_audio(tmp / f"ch{k + 1:0{width}d}{suffix}", ch, fs, subtype)
        else:
            write_audio(tmp / f"audio{suffix}", audio, fs, subtype)
        for rel, sig in (signals or {}).items():
            sig_sub = "FLOAT" if Path(rel).suffix.lower() == ".wav" else "PCM_24"
            write_audio(tmp / rel, np.asarray(sig, dtype=float).reshape(-1), fs, sig_sub)
        if session is not None:
            (tmp / "session.toml").write_text(session.to_toml(), encoding="utf-8")
        if reference is not None:
            (tmp / "reference.csv").write_text(reference.to_csv(), encoding="utf-8")
        if truth is not None:
            (tmp / "truth.json").write_text(json_text(truth) + "\n", encoding="utf-8")
        for rel, text in (extra_files or {}).items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_text(text, encoding="utf-8")
    return out


def json_text(obj: Any, indent: str = "") -> str:
    """Indented JSON, matrices one row per line: valid JSON that stays short to read.

    A list of numbers is written on one line, a matrix (list of such lists) one row per
    line, and a stack of matrices (e.g. per-node 3 x 3 covariances) one matrix per line.
    NumPy arrays and scalars are converted; non-finite floats become ``null``.
    """
    step = indent + "  "

    def scalar(v: Any) -> bool:
        return v is None or isinstance(v, (bool, int, float, str))

    def depth(v: Any) -> int:  # nesting depth of a list of numbers, -1 when mixed
        if scalar(v):
            return 0
        if isinstance(v, (list, tuple)) and v:
            ds = {depth(x) for x in v}
            return -1 if len(ds) != 1 or -1 in ds else 1 + ds.pop()
        return -1

    obj = _plain(obj)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{step}{json.dumps(str(k))}: {json_text(v, step)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(obj, list):
        if all(scalar(v) for v in obj):
            return json.dumps(obj, allow_nan=False)
        d = depth(obj)
        if d == 3:  # a stack of matrices: one matrix per line
            items = [f"{step}{json.dumps(v, allow_nan=False)}" for v in obj]
        else:
            items = [f"{step}{json_text(v, step)}" for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + indent + "]"
    return json.dumps(obj, allow_nan=False)


def _plain(v: Any) -> Any:
    """JSON-ready copy one level deep: arrays to lists, NumPy scalars to Python, NaN to None."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    elif isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, list):
        return [_plain(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    return v


def _recording_files(out: Path, extra: list[str]) -> list[str]:
    """Relative paths of the recording's files in ``out`` (audio, session, reference, signals)."""
    names = []
    for f in sorted(out.rglob("*")):
        rel = f.relative_to(out)
        if not f.is_file() or rel.parts[0].startswith("."):
            continue
        top = len(rel.parts) == 1
        if (top and (f.suffix.lower() in AUDIO_SUFFIXES or f.name in OWNED_FILES)) or (
            rel.parts[0] == "signals" or str(rel) in extra
        ):
            names.append(str(rel))
    return names
