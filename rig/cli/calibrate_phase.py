"""``rig calibrate-phase``: the phase-error table and the projector's gamma from a flat board.

::

    rig calibrate-phase --calibration CAL.yaml [--spec SPEC] BOARD_SET_DIR... --out CAL_WITH_TABLE.yaml

Each ``BOARD_SET_DIR`` holds the camera images of one fringe set of a flat, matte board (any pose
filling much of the view), in projection order (sorted file names: ``00.png``, ``01.png``, ...;
PNG, TIFF, BMP or PGM, grayscale, 8 or 16 bits). The reference phase of each board is the smooth
fit of its own unwrapped phase (Zhang & Yau 2007, :func:`rig.decode.lut.plane_reference_phase`);
the table of the phase error per bin of the measured phase, the shifts it holds for and the
fitted gamma are written with the calibration (keys ``phase_lut``, ``phase_lut_shifts``,
``projector_gamma``), which :class:`rig.decode.Decoder` then applies by default. The phase RMS
against the board fit before and after the table, and the gamma, are printed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rig.calibrate.capture import image_files
from rig.image_files import read_gray_stack

__all__ = ["add_parser", "calibrate_phase_command", "load_board_set"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``calibrate-phase`` sub-command to ``subparsers`` (from ``add_subparsers``)."""
    p = subparsers.add_parser("calibrate-phase", help="build the phase-error table and fit the projector gamma "
                              "from fringe sets of a flat board", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("boards", metavar="BOARD_SET_DIR", nargs="+",
                   help="folder with the camera images of one fringe set of the flat board, in projection order")
    p.add_argument("--calibration", metavar="CAL.yaml", required=True, help="calibration of the rig")
    p.add_argument("--spec", metavar="SPEC", help="pattern specification the sets were captured with "
                   "(JSON or YAML); default: the built-in one")
    p.add_argument("--out", metavar="CAL_WITH_TABLE.yaml", required=True, help="calibration file to write")
    p.add_argument("--bins", type=int, default=128, help="bins of the table over the wrapped phase (default 128)")
    p.add_argument("--min-modulation", type=float, default=10.0,
                   help="DN; pixels with a smaller fringe modulation are not used (default 10)")
    p.add_argument("--degree", type=int, default=4, help="degree of the polynomial fit of each board's phase "
                   "(default 4)")
    p.set_defaults(func=calibrate_phase_command)
    return p


def load_board_set(folder: str | Path, n_images: int) -> np.ndarray:
    """The (n_images, H, W) images of one board set, from the sorted image files of ``folder``.

    Raises
    ------
    rig.decode.DecodeError
        No such folder, another number of images than ``n_images``, unreadable or colour images,
        or images of different sizes.
    """
    from rig.decode import DecodeError

    folder = Path(folder)
    if not folder.is_dir():
        raise DecodeError(f"board set {folder}: no such folder")
    files = image_files(folder)
    if len(files) != n_images:
        raise DecodeError(f"board set {folder}: expected {n_images} images (one per phase shift of the "
                          f"specification, in projection order), got {len(files)}")
    return read_gray_stack(files, DecodeError)


def calibrate_phase_command(args) -> int:
    """Run ``rig calibrate-phase``; bad input raises CalibrationError / DecodeError (rig's main prints them)."""
    from rig.calibration import load_calibration, save_calibration
    from rig.decode import DecodeError
    from rig.decode.lut import calibrate_phase_error
    from rig.patterns import load_spec

    calibration = load_calibration(args.calibration)
    spec = load_spec(args.spec)
    w, h = calibration.camera_size
    sets = []
    for folder in args.boards:
        images = load_board_set(folder, spec.n_patterns)
        if images.shape[1:] != (h, w):
            raise DecodeError(f"board set {folder}: the calibration is for a {w}x{h} camera, got images of "
                              f"{images.shape[2]}x{images.shape[1]}")
        sets.append(images)
    result = calibrate_phase_error(sets, spec, n_bins=args.bins, min_modulation=args.min_modulation,
                                   degree=args.degree)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_calibration(result.apply_to(calibration), out)
    g = result.gamma
    print(f"board sets      {len(sets)} ({result.n_pixels} board pixels)")
    print(f"phase error     {result.rms_before:.4f} rad RMS before the table, {result.rms_after:.4f} rad after "
          f"({result.rms_before / max(result.rms_after, 1e-12):.1f}x less), against each board's smooth fit")
    print(f"table           {result.table.n_bins} bins, largest error {float(np.max(np.abs(result.table.error))):.4f} "
          f"rad, shifts {np.round(result.table.shifts, 4).tolist()} rad")
    print(f"projector gamma {g.gamma:.3f} (fit residual {g.rms_residual:.2f} DN, {g.rms_residual_linear:.2f} DN "
          "for gamma 1)")
    print(f"wrote {out}")
    return 0
