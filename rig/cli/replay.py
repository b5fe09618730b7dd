"""``rig replay``: a recording through the decode -> stream -> track path, as a live session goes.

::

    rig replay REC.h5 --results OUT.h5 [--landmarks auto|LM.json] [--realtime [--speed S]] [--mode set|sliding]

The recording plays into the same pipeline as live capture (decoder process, ZeroMQ, tracking
worker); the tracked meshes go to ``--results`` (the layout of :mod:`rig.pipeline.results`). A
recording of the simulated rig carries its subject, whose first-frame landmarks are used when
``--landmarks`` isn't given; in any other recording the tracker finds the face itself
(:mod:`tracker.registration.autoinit`), as ``--landmarks auto`` asks for any recording. Landmarks
given are a JSON object from iBUG-68 number to ``[x, y, z]`` mm, as ``tracker track`` takes.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rig.cli.errors import CommandError

__all__ = ["add_parser", "cmd_replay"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``replay`` to the ``rig`` command's subparsers."""
    p = subparsers.add_parser("replay", help="play a recording through decoding and tracking (the live path)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("recording", metavar="REC.h5", help="a recording (rig record, rig import, the service)")
    p.add_argument("--results", required=True, metavar="OUT.h5", help="tracked meshes (HDF5)")
    p.add_argument("--landmarks", metavar="auto|LM.json", help="first frame's iBUG-68 landmarks, mm, or 'auto': "
                   "the tracker finds the face (default: the simulated subject's for a recording of the "
                   "simulated rig, found for any other)")
    p.add_argument("--realtime", action="store_true", help="play at the recorded timing (default: as fast as "
                   "decoding and tracking go)")
    p.add_argument("--speed", type=float, default=1.0, help="with --realtime: playback speed (default 1)")
    p.add_argument("--mode", choices=("set", "sliding"), default="set",
                   help="one 3D frame per phase-shift set, or one per camera frame (default set)")
    p.set_defaults(func=cmd_replay)
    return p


def _landmarks(recording: Path, given: str | None, load):
    """What the pipeline initializes the tracker from: the file given, "auto", or the simulated subject
    ("scene") of a recording that has one (else "auto")."""
    if given == "auto":
        return "auto"
    if given is not None:
        return load(given)
    from rig.service.subject_markers import subject_of_recording

    return "scene" if subject_of_recording(recording) is not None else "auto"


def cmd_replay(args) -> int:
    """Run the replay to its end, printing progress and the figures; 2 with a one-line message on bad input."""
    from rig.pipeline import Pipeline, PipelineError
    from rig.service.pipeline_controller import load_landmarks_file

    recording, results = Path(args.recording), Path(args.results)
    if not recording.is_file():
        raise CommandError(f"recording {recording}: no such file")
    if results.resolve() == recording.resolve():
        raise CommandError(f"--results {results}: that is the recording itself")
    try:
        landmarks = _landmarks(recording, args.landmarks, load_landmarks_file)
        pipeline = Pipeline(str(recording), results_path=results, landmarks=landmarks, realtime=args.realtime,
                            speed=args.speed, mode=args.mode)
    except (PipelineError, ValueError) as exc:
        raise CommandError(str(exc)) from exc
    pipeline.start()
    last = time.monotonic()
    while not pipeline.wait(0.5):
        if time.monotonic() - last >= 5.0:
            s = pipeline.status()
            print(f"  {s.state}: {s.sets} sets decoded, {s.results} tracked", flush=True)
            last = time.monotonic()
    s = pipeline.status()
    if s.state != "finished":
        raise CommandError(f"the replay {s.state}: {s.error}")
    residual = s.residual_rms_mm.median
    print(f"replayed {recording}: {s.sets} sets, {s.results} tracked ({s.failed_frames} failed), "
          f"lossless drops {s.drops.lossless}, median residual "
          f"{float('nan') if residual is None else residual:.3f} mm, tracking {s.fps:.1f} frames/s -> {results}")
    return 0
