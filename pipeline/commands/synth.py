"""``soundgeom synth SCENARIO --out DIR``: write a synthetic recording folder with ground truth."""

from __future__ import annotations

import argparse
import math

from soundgeom.errors import InputError

from . import out_path


def register(sub: argparse._SubParsersAction) -> None:
    from ..synth.catalog import DEFAULTS, HELP, LAYOUTS, SCENARIOS

    lines = "\n".join(f"  {n:<8} {HELP[n]}" for n in SCENARIOS)
    lines += "\n  measured measured impulse responses (--rirs FILE) playing a known signal (TOA)"
    p = sub.add_parser(
        "synth",
        help="write a synthetic recording folder (room simulation, known geometry)",
        description=(
            "Render a seeded scenario in a simulated shoebox room and write it as a recording "
            "folder (audio, session.toml, reference.csv, truth.json).\n\nscenarios:\n" + lines
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "scenario", choices=(*SCENARIOS, "measured"), metavar="SCENARIO", help="scenario name"
    )
    p.add_argument("--out", type=out_path, required=True, help="output folder (must be empty)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--take",
        type=int,
        default=0,
        help="another recording with the same microphones (claps, chirps; default 0)",
    )
    p.add_argument(
        "--rt60",
        type=float,
        default=None,
        help=f"reverberation time, s (default {DEFAULTS['rt60']}; 0 = anechoic)",
    )
    p.add_argument(
        "--snr",
        "--snr-db",
        dest="snr",
        type=float,
        default=None,
        help=f"sensor SNR, dB (default {DEFAULTS['snr_db']}; inf = none; talker, music: "
        "of the diffuse background noise)",
    )
    p.add_argument(
        "--fs", type=int, default=None, help=f"sample rate, Hz (default {DEFAULTS['fs']})"
    )
    p.add_argument("--format", choices=("flac", "wav"), default="flac", help="audio format")
    p.add_argument(
        "--bit-depth",
        choices=("16", "24", "float"),
        default="24",
        help="sample format (float: wav only; default 24)",
    )
    p.add_argument(
        "--layout",
        choices=LAYOUTS,
        default="random",
        help="table: seeded random layout, the real experiment's geometry, 'linear' (8 mics "
        "on a line, 6 speakers in 3-D) or 'planar' (every node at one height)",
    )
    p.add_argument(
        "--mics",
        type=int,
        default=None,
        help="claps, chirps, talker, music: microphones, >= 6 (8, 12, 8, 12)",
    )
    p.add_argument(
        "--sounds",
        "--claps",
        dest="sounds",
        type=int,
        default=None,
        help="claps, chirps: number of claps or chirps (30, 40)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="recording length, s (claps, chirps: sounds spread over it, default ~20 s, ~10 s; "
        "talker, music: 20 s)",
    )
    p.add_argument(
        "--segment",
        type=float,
        default=None,
        help="talker, music: the moving source is rendered as static segments of this "
        "many seconds, cross-faded (default 0.1)",
    )
    p.add_argument("--per-channel", action="store_true", help="one mono file per channel")
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        metavar="K",
        help="claps, chirps, talker, music: record on K recorders with their own clocks "
        "(per-device files)",
    )
    p.add_argument(
        "--device-offset-s",
        type=float,
        default=None,
        metavar="S",
        help="with --devices: start offsets up to S seconds (default 2)",
    )
    p.add_argument(
        "--drift-ppm",
        type=float,
        default=None,
        metavar="P",
        help="with --devices: clock drift up to +-P ppm (default 50)",
    )
    p.add_argument(
        "--device-fs",
        default=None,
        metavar="HZ[,HZ...]",
        help="with --devices: each device's sample rate (default --fs), e.g. 48000,44100",
    )
    p.add_argument("--level", type=float, default=-6.0, help="peak level, dBFS (>0 clips)")
    p.add_argument("--loopback", action="store_true", help="table: record the loopback channel")
    p.add_argument(
        "--max-order", type=int, default=None, help="image-source order (default: from RT60)"
    )
    p.add_argument("--ray-tracing", action="store_true", help="hybrid ISM + ray tracing")
    p.add_argument("--air-absorption", action="store_true", help="air absorption")
    p.add_argument(
        "--rirs",
        default=None,
        help="measured: responses file (.npz: rirs, fs, mics, sources; docs/recording-folder.md)",
    )
    p.add_argument(
        "--signal",
        choices=("sweep", "mls", "chirp"),
        default="sweep",
        help="measured: the signal each loudspeaker plays (default sweep)",
    )
    p.add_argument(
        "--transducers",
        choices=("ideal", "real"),
        default="ideal",
        help="table: real loudspeakers and microphones (directivity, band limits, acoustic "
        "centre 3 cm off) and a 2.5 ms sound-card output latency (default ideal)",
    )
    p.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..synth import make_scenario

    if args.rt60 is not None and (not math.isfinite(args.rt60) or args.rt60 < 0):
        raise InputError(f"--rt60 must be >= 0 seconds, got {args.rt60}")
    if args.snr is not None and math.isnan(args.snr):
        raise InputError("--snr must be a number of dB")
    if args.max_order is not None and args.max_order < 0:
        raise InputError(f"--max-order must be >= 0, got {args.max_order}")
    if args.take < 0:
        raise InputError(f"--take must be >= 0, got {args.take}")
    if args.transducers != "ideal" and args.scenario != "table":
        raise InputError("--transducers real is for the table scenario (TOA)")
    if args.scenario == "table" and any(
        v is not None for v in (args.mics, args.sounds, args.duration)
    ):
        raise InputError("--mics, --sounds/--claps and --duration are for claps and chirps")
    device_fs = None
    if args.devices is None:  # options of the recorders: an error, not ignored, without them
        for opt in ("device_offset_s", "drift_ppm", "device_fs"):
            if getattr(args, opt) is not None:
                flag = "--" + opt.replace("_", "-")
                raise InputError(f"{flag} goes with --devices K (record on K recorders)")
    elif args.device_fs is not None:
        try:
            device_fs = [int(v) for v in args.device_fs.split(",")]
        except ValueError:
            raise InputError(f"--device-fs must be integers (Hz), got {args.device_fs!r}") from None
    if args.segment is not None and args.scenario not in ("talker", "music"):
        raise InputError("--segment is for the moving continuous sources (talker, music)")
    if args.segment is not None and not (math.isfinite(args.segment) and args.segment > 0):
        raise InputError(f"--segment must be positive seconds, got {args.segment}")
    subtype = {"16": "PCM_16", "24": "PCM_24", "float": "FLOAT"}[args.bit_depth]
    if subtype == "FLOAT" and args.format == "flac":
        raise InputError("--bit-depth float needs --format wav (FLAC stores integers)")
    if (args.scenario == "measured") != (args.rirs is not None):
        raise InputError("--rirs FILE goes with the measured scenario (and it needs one)")
    if args.scenario == "measured":
        from ..synth.measured import make_measured

        out = make_measured(
            args.rirs, args.out, signal=args.signal, snr_db=args.snr, seed=args.seed,
            level_dbfs=args.level, force=args.force, audio_format=args.format,
            subtype=subtype, per_channel=args.per_channel,
        )  # fmt: skip
        print(f"wrote measured recording to {out}")
        return 0
    out = make_scenario(
        args.scenario,
        args.out,
        seed=args.seed,
        take=args.take,
        rt60=args.rt60,
        snr_db=args.snr,
        fs=args.fs,
        force=args.force,
        audio_format=args.format,
        subtype=subtype,
        per_channel=args.per_channel,
        level_dbfs=args.level,
        loopback=args.loopback,
        max_order=args.max_order,
        ray_tracing=args.ray_tracing,
        air_absorption=args.air_absorption,
        layout=args.layout,
        mics=args.mics,
        sounds=args.sounds,
        duration=args.duration,
        transducers=args.transducers,
        **(
            {}
            if args.devices is None
            else dict(
                devices=args.devices,
                device_fs=device_fs,
                **{  # unset: make_scenario's defaults
                    k: v
                    for k, v in (
                        ("device_offset_s", args.device_offset_s),
                        ("drift_ppm", args.drift_ppm),
                    )
                    if v is not None
                },
            )
        ),
        segment=args.segment,
    )
    print(f"wrote {args.scenario} recording to {out}")
    return 0
