"""The ``rig`` command: the dispatcher, and one module per subcommand beside it.

``rig patterns``  write the projector images of one phase-shift set
``rig decode``    decode one set of camera images into a scan
``rig demo``      record and track a simulated smile live, report it against the truth
``rig devices``   list the rig's USB devices and their permissions
``rig calibrate`` calibrate the camera and the projector from captures of a ChArUco board
``rig calibrate-phase``  add the phase-error table and the projector's gamma from captures of a flat board
``rig record``    record the raw fringe stream of the (simulated or real) rig to HDF5
``rig import``    turn a folder of camera images (or ../shared/data/bsc-hand) into a recording
``rig recording`` info, repair and write benchmark of recordings
``rig replay``    play a recording through decoding and tracking (the live path)
``rig batch``     re-track many recordings on Dask, one task per recording
``rig serve``     the REST service and the web dashboard
``rig bench decode``  decoder speed and accuracy, side by side with OpenCV's PSP
``rig bench pipeline``  live pipeline: 3D frame rate, latency, drops, stream and recording rates
``rig bench batch``  batch re-tracking: frames/s on 1 and 2 workers, scheduler overhead, decode vs tracking time
``rig bench robustness``  the decoder on random real heads and rigs with the lab's calibration

The arguments and the handler of each larger subcommand live beside this module:
:mod:`rig.cli.calibrate`, :mod:`rig.cli.calibrate_phase`, :mod:`rig.cli.record` (record, import,
recording), :mod:`rig.cli.replay`, :mod:`rig.cli.batch` and :mod:`rig.cli.serve`. A user error is a
:class:`rig.cli.errors.CommandError`: one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rig.cli.batch import add_bench_parser as add_batch_bench_parser
from rig.cli.batch import add_parser as add_batch_parser
from rig.cli.calibrate import add_parser as add_calibrate_parser
from rig.cli.calibrate_phase import add_parser as add_calibrate_phase_parser
from rig.cli.errors import CommandError
from rig.cli.images import write_numbered_pngs
from rig.cli.record import add_parser as add_recording_parsers
from rig.cli.replay import add_parser as add_replay_parser
from rig.cli.serve import add_parser as add_serve_parser
from rig.hardware.usb import add_devices_arguments, devices_command
from rig.bench_robustness import BenchError
from rig.bench_robustness import add_parser as add_robustness_bench_parser
from rig.pipeline.bench import add_parser as add_pipeline_bench_parser

__all__ = ["main", "build_parser", "CommandError"]


def cmd_patterns(args) -> int:
    import cv2

    from rig.patterns import fringe_patterns, load_spec, pack_dlpc350

    spec = load_spec(args.spec)
    patterns = fringe_patterns(spec)
    out = write_numbered_pngs(patterns, args.out, "--out", CommandError)
    if args.dlpc350:
        if spec.n_patterns != 3:
            raise CommandError(f"--dlpc350: packs exactly 3 patterns, the specification has {spec.n_patterns}")
        rgb = pack_dlpc350(patterns)
        cv2.imwrite(str(args.dlpc350), rgb[..., ::-1])
    print(f"wrote {spec.n_patterns} patterns of {spec.width}x{spec.height} (pitch {spec.pitch:g} px, "
          f"{spec.orientation.value} fringes) to {out}")
    return 0


def cmd_decode(args) -> int:
    from rig.calibration import load_calibration
    from rig.decode import Decoder
    from rig.image_files import read_gray_stack
    from rig.patterns import load_spec

    calibration = load_calibration(args.calibration)
    spec = load_spec(args.spec)
    out = Path(args.out)
    if out.suffix.lower() not in (".ply", ".npz"):
        raise CommandError(f"--out {out}: expected a .ply or .npz file name")
    images = read_gray_stack(args.images, CommandError)
    scan = Decoder(calibration, spec).decode(images)
    if not scan.status.ok:
        raise CommandError("; ".join(scan.status.warnings) or "the images decode to no points")
    scan.save(out)
    print(scan.summary())
    return 0


def cmd_demo(args) -> int:
    from rig.demo import run_demo

    if not args.seconds > 0:
        raise CommandError(f"--seconds: expected a positive duration, got {args.seconds}")
    run_demo(Path(args.out), seconds=args.seconds, seed=args.seed)
    return 0


def cmd_bench(args) -> int:
    from rig.bench import decode_benchmark

    decode_benchmark(repeats=args.repeats)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rig", description="facetrack's structured-light rig")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("patterns", help="write the projector images of one phase-shift set as PNGs")
    p.add_argument("--out", required=True, help="folder for 00.png, 01.png, ... in projection order")
    p.add_argument("--spec", help="pattern specification (JSON or YAML); default: the built-in one")
    p.add_argument("--dlpc350", metavar="PNG", help="also write the three patterns packed into one 24-bit "
                   "RGB frame in the DLPC350's bit-plane order (G, R, B)")
    p.set_defaults(func=cmd_patterns)

    p = sub.add_parser("decode", help="decode the camera images of one set into a scan")
    p.add_argument("--calibration", required=True, help="calibration file (OpenCV FileStorage YAML)")
    p.add_argument("--spec", help="pattern specification the images were captured with")
    p.add_argument("images", nargs="+", help="camera images of one set, in projection order")
    p.add_argument("--out", required=True, help=".ply (valid points) or .npz (organized xyz, texture, quality)")
    p.set_defaults(func=cmd_decode)

    p = sub.add_parser("demo", help="record and track a simulated smile live; report against the truth")
    p.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    p.add_argument("--seconds", type=float, default=2.0, help="seconds of capture at 120 Hz (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the subject and the simulated camera noise")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("devices", help="list the rig's USB devices and their permissions; reset a stuck projector")
    add_devices_arguments(p)
    p.set_defaults(func=devices_command)

    add_calibrate_parser(sub)
    add_calibrate_phase_parser(sub)
    add_recording_parsers(sub)
    add_replay_parser(sub)
    add_batch_parser(sub)
    add_serve_parser(sub)

    p = sub.add_parser("bench", help="benchmarks that print figures beside a peer's")
    benches = p.add_subparsers(dest="what", required=True)
    b = benches.add_parser("decode", help="decoder speed and accuracy, side by side with OpenCV's PSP")
    b.add_argument("--repeats", type=int, default=200, help="sets decoded per measurement")
    b.set_defaults(func=cmd_bench)
    add_pipeline_bench_parser(benches)
    add_batch_bench_parser(benches)
    add_robustness_bench_parser(benches)
    return parser


def main(argv: list[str] | None = None) -> int:
    from rig.calibration import CalibrationError
    from rig.decode import DecodeError
    from rig.patterns import PatternSpecError
    from rig.scan import ScanFileError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (CommandError, CalibrationError, PatternSpecError, DecodeError, ScanFileError, BenchError) as exc:
        print(f"rig {args.command}: {exc}", file=sys.stderr)
        return 2
