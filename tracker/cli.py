"""The ``tracker`` command.

``tracker track SCAN... [--landmarks LM.json] --out OUT``
    track a sequence of scans (``.npz`` organized scans with ``xyz`` and
    optionally ``texture``, or ``.ply`` point clouds), in time order, from
    the first frame's landmarks (JSON: iBUG-68 number -> [x, y, z] mm), or
    without them from the face found in the first scan
    (:mod:`tracker.registration.autoinit`). ``OUT``
    ending in ``.npz`` gets ``vertices`` (T, N, 3) float32 mm (camera frame;
    NaN rows for failed frames) and ``faces`` (F, 3) int, plus per-frame
    ``failed``, ``recovered``, ``residual_rms_mm``, ``parameters``,
    ``rotation``, ``translation``; ending in ``.obj`` or ``.ply`` it gets one
    mesh per frame, ``OUT`` with the frame number before the suffix.
``tracker evaluate RESULT.npz --markers MARKERS.npz --out DIR [--scans SCAN...]``
    marker errors against ground truth (MARKERS.npz: ``markers`` (T, M, 3) mm,
    ``names``), figures like the paper's Figures 5-8, the texture check of its
    Figure 3 when the scans (with textures) are given; prints a JSON summary.
``tracker synth --kind KIND --frames N --out DIR``
    write a synthetic sequence: scans ``DIR/scan_0000.npz``..., ``landmarks.json``,
    ``markers.npz``.
``tracker bench-init [--cases 50] [--sequences 8] [--frames 40] [--seed S] [--scans fringe|direct]``
    the automatic initialisation on ICT heads (landmark error, faces found), on scans with no face
    (false faces) and tracking from it beside tracking from given landmarks
    (:mod:`tracker.bench_init`); the last line is JSON.
``tracker bench [--frames N] [--kinds K,...] [--scans direct|fringe] [--no-peers] [--speed-baseline]``
    speed and accuracy side by side with the peers; the last line is JSON.
    ``--scans fringe`` makes every scan by the full simulated rig (fringes
    rendered and decoded) instead of direct sampling.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

__all__ = ["main", "load_scan", "load_landmarks"]


class CommandError(Exception):
    """A user error: printed as one line, exit status 2."""


def load_scan(path: Path):
    """(xyz, texture) of a scan file: ``.npz`` (organized) or ``.ply`` (points)."""
    path = Path(path)
    if not path.is_file():
        raise CommandError(f"scan {path}: no such file")
    if path.suffix.lower() == ".npz":
        with np.load(path) as data:
            if "xyz" not in data:
                raise CommandError(f"scan {path}: expected an array 'xyz' (H, W, 3), got {sorted(data.files)}")
            xyz = np.array(data["xyz"])
            texture = np.array(data["texture"]) if "texture" in data else None
        if xyz.ndim != 3 or xyz.shape[2] != 3:
            raise CommandError(f"scan {path}: expected 'xyz' of shape (H, W, 3), got {xyz.shape}")
        if texture is not None and texture.shape != xyz.shape[:2]:
            texture = None
        return xyz, texture
    if path.suffix.lower() == ".ply":
        from tracker.model.meshfile import MeshFileError, read_ply

        try:
            vertices, _ = read_ply(path)
        except (MeshFileError, KeyError, ValueError) as exc:
            raise CommandError(f"scan {path}: {exc}") from exc
        return vertices, None
    raise CommandError(f"scan {path}: expected a .npz or .ply scan, got {path.suffix!r}")


def load_landmarks(path: Path) -> dict[int, list[float]]:
    """Landmarks JSON: an object iBUG number (1..68, as a string) -> [x, y, z] mm."""
    from tracker.landmarks_file import read_landmarks

    try:
        return read_landmarks(path)
    except ValueError as exc:
        raise CommandError(str(exc)) from exc


def cmd_track(args) -> int:
    from tracker.model.meshfile import write_obj, write_ply
    from tracker.model.template import TemplateError, load_template
    from tracker.registration.hierarchy import LandmarkError, Tracker
    from tracker.registration.surface import ScanError

    out = Path(args.out)
    if out.suffix.lower() not in (".npz", ".obj", ".ply"):
        raise CommandError(f"--out {out}: expected a .npz, .obj or .ply path, got {out.suffix!r}")
    landmarks = None if args.landmarks is None else load_landmarks(Path(args.landmarks))
    template = None
    if args.template:
        try:
            template = load_template(args.template)
        except (TemplateError, ValueError) as exc:
            raise CommandError(str(exc)) from exc
    tracker = Tracker(template)
    frames = []
    for k, path in enumerate(args.scans):
        xyz, texture = load_scan(Path(path))
        if k == 0:
            try:
                frames.append(tracker.initialize(xyz, landmarks, texture))
            except (LandmarkError, ScanError) as exc:
                raise CommandError(f"first frame {path}: {exc}") from exc
            if frames[-1].message:
                print(f"tracker: warning: first frame {path}: {frames[-1].message}", file=sys.stderr)
        else:
            frames.append(tracker.track(xyz, texture))
        f = frames[-1]
        flag = " FAILED: " + f.message if f.failed else (" " + f.message if f.recovered else "")
        print(f"frame {k}: residual {f.residual_rms_mm:.3f} mm, inliers {f.inlier_fraction:.2f}, "
              f"{f.timing_ms.get('total', 0.0):.0f} ms{flag}")
    vertices = np.stack([f.fine_vertices for f in frames]).astype(np.float32)
    faces = tracker.template.fine_faces
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".npz":
        np.savez_compressed(out, vertices=vertices, faces=faces.astype(np.int64),
                            failed=np.array([f.failed for f in frames]),
                            recovered=np.array([f.recovered for f in frames]),
                            residual_rms_mm=np.array([f.residual_rms_mm for f in frames]),
                            parameters=np.stack([f.parameters for f in frames]),
                            parameter_names=np.array(tracker.model.names),
                            rotation=np.stack([f.rotation for f in frames]),
                            translation=np.stack([f.translation for f in frames]))
    else:
        writer = write_obj if out.suffix.lower() == ".obj" else write_ply
        for k, v in enumerate(vertices):
            writer(out.with_name(f"{out.stem}_{k:04d}{out.suffix}"), v, faces)
    n_failed = sum(f.failed for f in frames)
    print(f"tracked {len(frames)} frames ({n_failed} failed) -> {out}")
    return 0


def cmd_evaluate(args) -> int:
    from tracker.evaluate import marker_errors, texture_check, write_figures

    res_path, mk_path = Path(args.result), Path(args.markers)
    for p in (res_path, mk_path):
        if not p.is_file():
            raise CommandError(f"{p}: no such file")
    with np.load(res_path) as r:
        vertices, faces = r["vertices"], r["faces"]
    with np.load(mk_path) as m:
        truth = m["markers"]
        names = tuple(str(n) for n in m["names"]) if "names" in m else ()
    if truth.shape[0] != vertices.shape[0]:
        raise CommandError(f"--markers: expected {vertices.shape[0]} frames like the result, got {truth.shape[0]}")
    errors = marker_errors(vertices, faces, truth, names)
    texture = None
    if args.scans:
        if len(args.scans) != vertices.shape[0]:
            raise CommandError(f"--scans: expected {vertices.shape[0]} scans, got {len(args.scans)}")
        loaded = [load_scan(Path(p)) for p in args.scans]
        if all(t is not None and x.ndim == 3 for x, t in loaded):
            texture = texture_check(vertices, [x for x, _ in loaded], [t for _, t in loaded])
    paths = write_figures(args.out, errors, title=res_path.stem, texture=texture, vertices=vertices, faces=faces)
    first, last = errors.error[1: 1 + max(1, len(errors.error) // 10)], errors.error[-max(1, len(errors.error) // 10):]
    summary = {
        "marker_rms_mm": errors.rms,
        "per_marker_rms_mm": {n: float(e) for n, e in zip(errors.names, errors.rms_per_marker)},
        "drift_mm": {n: float(np.nanmean(last[:, k]) - np.nanmean(first[:, k])) for k, n in enumerate(errors.names)},
        "texture_rms_difference": None if texture is None else float(np.nanmean(texture.rms_difference[1:])),
        "figures": [str(p) for p in paths],
    }
    print(json.dumps(summary))
    return 0


def cmd_synth(args) -> int:
    from rig.sim.subject import make_sequence

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seq = make_sequence(args.kind, args.frames, rng=args.seed, period_frames=args.period)
    for t in range(args.frames):
        scan = seq.scan(t)
        np.savez_compressed(out / f"scan_{t:04d}.npz", xyz=scan.xyz, texture=scan.texture)
    (out / "landmarks.json").write_text(json.dumps({str(k): v for k, v in seq.landmarks(0).items()}))
    np.savez_compressed(out / "markers.npz", markers=seq.markers, names=np.array(seq.marker_names))
    print(f"wrote {args.frames} scans, landmarks.json and markers.npz to {out}")
    return 0


def cmd_bench(args) -> int:
    if args.heads is not None:
        return _bench_heads(args)
    from tracker.bench import run_bench

    kinds = tuple(args.kinds.split(","))
    results = run_bench(n_frames=args.frames, kinds=kinds, peer_frames=args.peer_frames, peers=not args.no_peers,
                        scans=args.scans, baseline=_baseline_config(args))
    print(json.dumps(results))
    return 0


def _baseline_config(args):
    """The settings ``--baseline`` (before issue 15) or ``--speed-baseline`` (before issue 17) name, or None."""
    if args.baseline and args.speed_baseline:
        raise CommandError("--baseline, --speed-baseline: expected one of them, got both")
    if not (args.baseline or args.speed_baseline):
        return None
    from tracker.bench import BEFORE_CONFIG, BEFORE_SPEED_CONFIG

    return BEFORE_CONFIG if args.baseline else BEFORE_SPEED_CONFIG


def _bench_heads(args) -> int:
    from tracker.bench_heads import run_heads_bench

    if args.heads != "ict":
        raise CommandError(f"--heads: expected 'ict' (the ICT-FaceKit heads), got {args.heads!r}")
    baseline = _baseline_config(args)

    def given(name, default):  # the ICT bench's own default where the option wasn't given
        return getattr(args, name) if getattr(args, f"{name}_given", False) else default

    try:
        run_heads_bench(heads_path=args.heads_path, n_frames=given("frames", 40), n_sequences=args.sequences,
                        seed=args.seed, scans=given("scans", "fringe"), landmark_noise_mm=args.landmark_noise,
                        sequences_per_rig=args.sequences_per_rig, peer_frames=given("peer_frames", 8),
                        peers=not args.no_peers, baseline=baseline, estimated_calibration=not args.true_calibration,
                        log=lambda line: print(line, flush=True))
    except ValueError as exc:
        raise CommandError(str(exc)) from exc
    return 0


def cmd_bench_init(args) -> int:
    from tracker.bench_init import run_init_bench

    try:
        run_init_bench(heads_path=args.heads_path, n_cases=args.cases, cases_per_rig=args.cases_per_rig,
                       n_sequences=args.sequences, n_frames=args.frames, seed=args.seed, scans=args.scans,
                       landmark_noise_mm=args.landmark_noise, estimated_calibration=not args.true_calibration,
                       log=lambda line: print(line, flush=True))
    except ValueError as exc:
        raise CommandError(str(exc)) from exc
    return 0


class _Given(argparse.Action):
    """Store the value and note that it was given (``<dest>_given``): the ICT bench has other defaults."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        setattr(namespace, f"{self.dest}_given", True)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tracker", description="Hierarchical tracking of high-resolution faces")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("track", help="track a sequence of scans")
    p.add_argument("scans", nargs="+", metavar="SCAN", help=".npz (xyz, texture) or .ply scans, in time order")
    p.add_argument("--landmarks", default=None, metavar="LM.json", help="first frame's iBUG-68 landmarks (mm); "
                   "without: found in the first scan")
    p.add_argument("--out", required=True, metavar="OUT", help=".npz, or .obj/.ply for one mesh per frame")
    p.add_argument("--template", metavar="MESH", help="own template (.obj/.ply with a .json beside it)")
    p.set_defaults(func=cmd_track)
    p = sub.add_parser("evaluate", help="marker errors, figures and texture check against ground truth")
    p.add_argument("result", metavar="RESULT.npz")
    p.add_argument("--markers", required=True, metavar="MARKERS.npz")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--scans", nargs="*", metavar="SCAN", help="the tracked scans, for the texture check")
    p.set_defaults(func=cmd_evaluate)
    p = sub.add_parser("synth", help="write a synthetic sequence with ground truth")
    p.add_argument("--kind", default="smile", choices=("neutral", "smile", "brows_up", "jaw_open", "mixed"))
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--period", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=cmd_synth)
    p = sub.add_parser("bench", help="speed and accuracy with peers; last line JSON")
    p.add_argument("--frames", type=int, default=30, action=_Given, help="frames per sequence (default 30; "
                   "--heads: 40)")
    p.add_argument("--kinds", default="smile,brows_up,jaw_open,mixed")
    p.add_argument("--peer-frames", type=int, default=3, action=_Given, help="frames the peers run on "
                   "(default 3; --heads: the first 8 of every sequence)")
    p.add_argument("--no-peers", action="store_true")
    p.add_argument("--scans", default="direct", choices=("direct", "fringe"), action=_Given,
                   help="direct sampling (fast) or the full simulated rig: fringe images rendered and decoded "
                        "(~2 s per frame to make); default direct (--heads: fringe)")
    p.add_argument("--heads", choices=("ict",), default=None,
                   help="the ICT-FaceKit heads instead of the own face: real heads on random lab-calibrated rigs, "
                        "2 mm landmark error, markers off the landmarks, failed frames counted "
                        "(tracker/bench_heads.py)")
    p.add_argument("--heads-path", metavar="NPZ", help="the ICT head model (default "
                   "$FACETRACK_DATA/ict-facekit/ict_head.npz)")
    p.add_argument("--sequences", type=int, default=8, help="--heads: sequences (the kinds in turn; default 8)")
    p.add_argument("--seed", type=int, default=2, help="--heads: seed of the sequences and rigs (default 2, "
                   "never used to tune; 1 is the tuning seed)")
    p.add_argument("--landmark-noise", type=float, default=2.0, help="--heads: landmark error per axis, mm")
    p.add_argument("--sequences-per-rig", type=int, default=2, help="--heads: sequences sharing a random rig")
    p.add_argument("--true-calibration", action="store_true", help="--heads: decode with the true calibration "
                   "instead of the lab's estimate")
    p.add_argument("--baseline", action="store_true", help="also run the tracker's settings before issue 15 "
                   "on the same scans, side by side")
    p.add_argument("--speed-baseline", action="store_true", help="also run the tracker's settings before issue 17 "
                   "(the speed-up) on the same scans, side by side")
    p.set_defaults(func=cmd_bench)
    p = sub.add_parser("bench-init", help="the automatic initialisation on ICT heads and no-face scans, and "
                       "tracking from it beside given landmarks; last line JSON")
    p.add_argument("--heads-path", metavar="NPZ", help="the ICT head model (default "
                   "$FACETRACK_DATA/ict-facekit/ict_head.npz)")
    p.add_argument("--cases", type=int, default=50, help="landmark cases (random ICT heads; default 50)")
    p.add_argument("--cases-per-rig", type=int, default=10, help="landmark cases sharing a random rig")
    p.add_argument("--sequences", type=int, default=8, help="tracking sequences (0: none; default 8)")
    p.add_argument("--frames", type=int, default=40, help="frames per tracking sequence (default 40)")
    p.add_argument("--seed", type=int, default=2, help="seed of everything (default 2, never used to tune)")
    p.add_argument("--scans", default="fringe", choices=("fringe", "direct"))
    p.add_argument("--landmark-noise", type=float, default=2.0, help="the given landmarks' error per axis, mm")
    p.add_argument("--true-calibration", action="store_true", help="decode with the true calibration")
    p.set_defaults(func=cmd_bench_init)
    from tracker.worker import add_parser as add_worker_parser

    add_worker_parser(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except CommandError as exc:
        print(f"tracker: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
