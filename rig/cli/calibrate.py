"""``rig calibrate``: calibrate the rig from captures of the ChArUco target.

Three uses::

    rig calibrate --write-patterns DIR             # the projector images of one pose, 00.png ...
    rig calibrate --captures DIR --out CAL.yaml    # DIR/<pose>/00.png ... (one folder per pose)
    rig calibrate --simulate 12 --out CAL.yaml     # render 12 poses on the simulated rig

The calibration file (shared/DESIGN.md keys plus the report keys) goes to
``--out``, the JSON report to ``--report`` (default: ``--out`` with ``.json``).
A per-pose table is printed; leave out a bad pose with ``--exclude NAME``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rig.cli.images import write_numbered_pngs

__all__ = ["add_parser", "calibrate_command"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``calibrate`` sub-command to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser("calibrate", help="calibrate camera and projector from captures of a ChArUco target",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--captures", metavar="DIR", help="folder with one sub-folder of camera images per pose")
    source.add_argument("--simulate", metavar="N", type=int, help="render N target poses on the simulated rig")
    source.add_argument("--write-patterns", metavar="DIR", help="write the projector images of one pose and exit")
    p.add_argument("--out", metavar="CAL.yaml", help="calibration file to write (required with --captures/--simulate)")
    p.add_argument("--report", metavar="REPORT.json", help="JSON report (default: --out with .json)")
    p.add_argument("--target", metavar="FILE", help="target description (JSON/YAML); default: the built-in board")
    p.add_argument("--patterns", metavar="FILE", help="calibration patterns (JSON/YAML); default: built-in")
    p.add_argument("--exclude", metavar="NAME", action="append", default=None, help="leave out a pose (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated poses and noise (--simulate)")
    p.add_argument("--save-captures", metavar="DIR", help="with --simulate: also write the rendered images")
    p.set_defaults(func=calibrate_command)
    return p


def _table(result) -> str:
    lines = [f"{'pose':<16} {'status':<32} {'corners':>7} {'camera px':>10} {'projector px':>12}"]
    for r in result.poses:
        ce = "" if r.camera_rms_px != r.camera_rms_px else f"{r.camera_rms_px:.3f}"
        pe = "" if r.projector_rms_px != r.projector_rms_px else f"{r.projector_rms_px:.3f}"
        lines.append(f"{r.name:<16} {r.status.value:<32} {r.n_features:>7} {ce:>10} {pe:>12}"
                     + (f"  {r.reason}" if r.reason else ""))
    return "\n".join(lines)


def calibrate_command(args) -> int:
    """Run ``rig calibrate``; errors are raised as CalibrationError (rig's main prints them)."""
    from rig.calibrate.capture import (CaptureError, calibration_pattern_images, load_captures, load_patterns,
                                       save_captures)
    from rig.calibrate.solve import calibrate_captures, save_result
    from rig.calibrate.target import load_target

    patterns = load_patterns(args.patterns)
    if args.write_patterns:
        images = calibration_pattern_images(patterns)
        out = write_numbered_pngs(images, args.write_patterns, "--write-patterns", CaptureError)
        print(f"wrote {len(images)} projector images of {patterns.width}x{patterns.height} to {out}")
        return 0
    if not args.out:
        raise CaptureError("--out: expected the calibration file to write (CAL.yaml)")
    target = load_target(args.target)
    if args.simulate is not None:
        from rig.sim.target import simulate_captures

        if args.simulate < 3:
            raise CaptureError(f"--simulate: expected at least 3 poses, got {args.simulate}")
        captures = simulate_captures(args.simulate, target=target, patterns=patterns, rng=args.seed).captures
        if args.save_captures:
            save_captures(captures, args.save_captures)
    else:
        captures = load_captures(args.captures, patterns)
    result = calibrate_captures(captures, target, patterns, exclude=args.exclude or ())
    out = Path(args.out)
    report = Path(args.report) if args.report else out.with_suffix(".json")
    for path in (out, report):
        path.parent.mkdir(parents=True, exist_ok=True)
    save_result(result, out, report)
    print(_table(result))
    c = result.calibration
    print(f"camera    f = ({c.camera_matrix[0, 0]:.2f}, {c.camera_matrix[1, 1]:.2f}) px, "
          f"c = ({c.camera_matrix[0, 2]:.2f}, {c.camera_matrix[1, 2]:.2f}) px, rms {result.camera_rms_px:.3f} px")
    print(f"projector f = ({c.projector_matrix[0, 0]:.2f}, {c.projector_matrix[1, 1]:.2f}) px, "
          f"c = ({c.projector_matrix[0, 2]:.2f}, {c.projector_matrix[1, 2]:.2f}) px, "
          f"rms {result.projector_rms_px:.3f} px")
    print(f"stereo rms {result.stereo_rms_px:.3f} px, baseline {float((c.T ** 2).sum() ** 0.5):.2f} mm, "
          f"{result.n_poses_used} of {len(result.poses)} poses used")
    print(f"wrote {out} and {report}")
    return 0
