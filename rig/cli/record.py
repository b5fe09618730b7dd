"""``rig record``, ``rig import`` and ``rig recording``: argparse parsers and their handlers.

``rig record --out FILE [--seconds S] [--config RIG.yaml]``
    record the raw fringe stream of the simulated rig (default) or the configured rig
``rig import FOLDER --out FILE (--calibration CAL [--spec SPEC] | --bsc-hand)``
    a folder of camera images as a recording
``rig recording info FILE`` / ``rig recording repair FILE [--out OUT]`` / ``rig recording bench``
    what a recording holds (exit 1: truncated); rewrite a truncated file with its whole frames, or make a
    killed recorder's file open in any HDF5 tool; how fast the recorder writes

Each ``add_*_parser(subparsers)`` adds one command; :func:`add_parser` adds all three.
The handlers print user errors as one line on stderr and return 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["add_parser", "add_record_parser", "add_import_parser", "add_recording_parser",
           "cmd_record", "cmd_import", "cmd_recording"]


def _user_errors() -> tuple[type[BaseException], ...]:
    from rig.calibration import CalibrationError
    from rig.config import RigConfigError
    from rig.devices import DeviceError
    from rig.patterns import PatternSpecError
    from rig.record.recording import RecordingError

    return (RecordingError, CalibrationError, PatternSpecError, RigConfigError, DeviceError)


def _guarded(name: str, handler):
    def run(args) -> int:
        try:
            return handler(args)
        except _user_errors() as exc:
            print(f"rig {name}: {exc}", file=sys.stderr)
            return 2
    return run


def _simulated_scene(name: str, seed: int):
    from rig.sim import scenes

    if name == "plane":
        return scenes.plane_scene(texture="noise", rng=seed)
    if name == "sphere":
        return scenes.sphere_scene()
    return scenes.face_scene()


def _record(args) -> int:
    from rig.calibration import load_calibration
    from rig.capture import CaptureLoop
    from rig.hardware.factory import open_devices
    from rig.patterns import fringe_patterns, load_spec
    from rig.record.recording import Recorder, RecordingError
    from rig.sim.clock import ClockKind

    if not args.seconds > 0:
        raise RecordingError(f"--seconds: expected a positive duration, got {args.seconds}")
    clock = ClockKind.realtime if args.realtime else ClockKind.simulated
    if args.config:
        from rig.config import CameraBackend, load_rig_config

        config = load_rig_config(args.config)
        calibration = load_calibration(config.calibration)
        spec = load_spec(config.patterns)
        scene = _simulated_scene(args.scene, args.seed) if config.camera.backend is CameraBackend.simulated else None
        devices = open_devices(config, scene=scene, calibration=calibration, clock=clock, rng=args.seed)
        sequence, camera_settings = config.pattern_sequence(), config.camera_settings()
    else:
        devices = open_devices(None, scene=_simulated_scene(args.scene, args.seed), clock=clock, rng=args.seed)
        calibration, spec = devices.simulated_rig.calibration, load_spec(args.spec)
        sequence = camera_settings = None
    rig, projector, camera = devices.simulated_rig, devices.projector, devices.camera
    loop = CaptureLoop(projector, camera, fringe_patterns(spec), sequence, camera_settings, spec, mode=args.mode)
    settings = {**loop.settings(), "command": "rig record",
                "scene": args.scene if rig is not None else None, "seed": args.seed}
    out = Path(args.out)
    t0 = time.perf_counter()
    with Recorder(out, calibration, spec, settings, flush_every=args.flush_every, overwrite=args.overwrite) as rec:
        with loop:
            first = None
            for step in loop.steps():  # the frames whose exposure starts within the first --seconds
                first = step.frame.timestamp if first is None else first
                if step.frame.timestamp - first >= args.seconds:
                    break
                rec.write(step.frame, step.host_time)
    wall = time.perf_counter() - t0
    st = loop.stats
    print(f"recorded {rec.n_frames} frames ({st.sets} sets, {st.dropped} dropped, {st.duplicated} duplicated, "
          f"{st.out_of_order} out of order; {args.mode} mode) in {wall:.2f} s to {out}")
    return 0


def _import(args) -> int:
    from rig.calibration import load_calibration
    from rig.patterns import load_spec
    from rig.record.importers import import_bsc_hand, import_image_folder
    from rig.record.recording import Recording, RecordingError

    if args.bsc_hand:
        if args.calibration or args.spec:
            raise RecordingError("--bsc-hand: the bsc-hand folder brings its own calibration and patterns; "
                                 "drop --calibration and --spec")
        path = import_bsc_hand(args.folder, args.out, frame_rate_hz=args.frame_rate or 100.0,
                               overwrite=args.overwrite)
    else:
        if not args.calibration:
            raise RecordingError("--calibration: importing a folder needs the rig's calibration file "
                                 "(or --bsc-hand for the bsc-hand captures)")
        path = import_image_folder(args.folder, load_calibration(args.calibration), load_spec(args.spec), args.out,
                                   pattern=args.glob, frame_rate_hz=args.frame_rate or 120.0,
                                   first_pattern=args.first_pattern, overwrite=args.overwrite)
    with Recording.open(path) as rec:
        print(rec.summary())
    return 0


def _recording(args) -> int:
    from rig.record.recording import Recording

    if args.action in ("info", "repair"):
        if not args.file:
            from rig.record.recording import RecordingError

            raise RecordingError(f"{args.action}: expected the recording FILE")
        if args.action == "repair":
            from rig.record.repair import repair_recording

            repaired = repair_recording(args.file, args.out)
            print(repaired.describe())
            args.file = repaired.path
        with Recording.open(args.file) as rec:
            print(rec.summary())
            return 1 if rec.truncated else 0
    from rig.record.bench import format_record_benchmark, record_benchmark

    print(format_record_benchmark(record_benchmark(args.dir, n_frames=args.frames, fsync=not args.no_fsync)))
    return 0


def cmd_record(args) -> int:
    return _guarded("record", _record)(args)


def cmd_import(args) -> int:
    return _guarded("import", _import)(args)


def cmd_recording(args) -> int:
    return _guarded("recording", _recording)(args)


def add_record_parser(subparsers) -> argparse.ArgumentParser:
    """``rig record``."""
    p = subparsers.add_parser("record", help="record the raw fringe stream (simulated rig, or --config) to HDF5")
    p.add_argument("--out", required=True, help="recording to write (.h5)")
    p.add_argument("--seconds", type=float, default=2.0, help="device-clock seconds to record (default 2)")
    p.add_argument("--config", help="rig configuration (YAML); default: the simulated rig")
    p.add_argument("--spec", help="pattern specification for the simulated rig (default: the built-in one)")
    p.add_argument("--scene", choices=["face", "plane", "sphere"], default="face",
                   help="what the simulated rig looks at (default face)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated camera noise")
    p.add_argument("--realtime", action="store_true", help="simulated rig on the wall clock (120 frames/s) "
                   "instead of simulated time")
    p.add_argument("--mode", choices=["set", "sliding"], default="set", help="how the capture loop counts sets")
    p.add_argument("--flush-every", type=int, default=30, help="frames per flushed block (default 30)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    p.set_defaults(func=cmd_record)
    return p


def add_import_parser(subparsers) -> argparse.ArgumentParser:
    """``rig import``."""
    p = subparsers.add_parser("import", help="import a folder of camera images (in capture order) as a recording")
    p.add_argument("folder", help="folder of images; with --bsc-hand the bsc-hand folder (camera1/, "
                   "projection_matrices.json)")
    p.add_argument("--out", required=True, help="recording to write (.h5)")
    p.add_argument("--bsc-hand", action="store_true", help="the bsc-hand captures (4-step looping sequence)")
    p.add_argument("--calibration", help="calibration file of the rig (OpenCV FileStorage YAML)")
    p.add_argument("--spec", help="pattern specification (default: the built-in one)")
    p.add_argument("--glob", default="*.png", help="image files in the folder (default *.png)")
    p.add_argument("--frame-rate", type=float, help="capture rate for the timestamps, Hz (default 120; "
                   "bsc-hand 100, nominal)")
    p.add_argument("--first-pattern", type=int, default=0, help="pattern index of the first image")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    p.set_defaults(func=cmd_import)
    return p


def add_recording_parser(subparsers) -> argparse.ArgumentParser:
    """``rig recording info|repair FILE`` and ``rig recording bench``."""
    p = subparsers.add_parser("recording", help="inspect or repair a recording; benchmark the recorder")
    p.add_argument("action", choices=["info", "repair", "bench"], help="info: what it holds; repair: rewrite a "
                   "truncated file with its whole frames, or clear the open-for-writing flag of a killed recorder's "
                   "file, so any HDF5 tool opens it; bench: recorder speed")
    p.add_argument("file", nargs="?", help="info, repair: the recording (info exits 1 when it is truncated)")
    p.add_argument("--out", help="repair: write the repaired recording here instead of replacing FILE")
    p.add_argument("--dir", help="bench: folder to write in (default the temporary folder)")
    p.add_argument("--frames", type=int, default=600, help="bench: frames to write (default 600)")
    p.add_argument("--no-fsync", action="store_true", help="bench: leave fsync out of the timing")
    p.set_defaults(func=cmd_recording)
    return p


def add_parser(subparsers) -> None:
    """Add ``record``, ``import`` and ``recording`` to the ``rig`` command's subparsers."""
    add_record_parser(subparsers)
    add_import_parser(subparsers)
    add_recording_parser(subparsers)
