"""The calibration a lab gets for a rig: the project's own procedures run on simulated captures.

A decoder measured with the calibration that rendered its images is measured
against its own twin. :func:`calibrate_rig` gives a rig (:class:`rig.sim.rigs.RandomRig`)
the calibration its lab would have:

1. **Geometry**, as ``rig calibrate --simulate`` does it: captures of the
   ChArUco target (:func:`rig.sim.target.simulate_captures`, rendered with the
   rig's *true* calibration and :class:`~rig.sim.render.RenderSettings`), then
   :func:`rig.calibrate.solve.calibrate_captures`. The board is the lab's:
   13 x 9 squares sized so that it fills about 60 % of the smaller of the
   camera's and the projector's fields at the working distance (a board that
   doesn't fit the view would not be used), posed by
   :func:`rig.sim.target.target_poses` at the working distance with the pose
   spread scaled to that field, and exposed so that its paper sits near
   200 DN (the exposure, not the gain, as a lab sets it for a static board).
2. **Phase error and gamma**, as ``rig calibrate-phase`` does it: fringe sets
   of a flat matte board (a frontal and a tilted pose near the working
   distance) rendered on the rig with integrating pixels
   (:class:`rig.sim.area.AreaRenderer`, auto exposure on the board), then
   :func:`rig.decode.lut.calibrate_phase_error` (each board's reference phase
   is its own smooth fit: no truth).

The result's :attr:`RigCalibration.calibration` is the estimated geometry
with the table and the gamma: what the decoder gets, never the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rig.calibrate.capture import CalibrationPatterns
from rig.calibrate.solve import CalibrationResult, calibrate_captures
from rig.calibrate.target import ChArUcoTarget
from rig.calibration import Calibration
from rig.decode.lut import PhaseErrorCalibration, calibrate_phase_error
from rig.patterns import fringe_patterns
from rig.sim.area import AreaRenderer, exposure_gain
from rig.sim.render import Renderer
from rig.sim.rigs import RandomRig
from rig.sim.scenes import plane_scene
from rig.sim.target import simulate_captures, target_poses

__all__ = ["RigCalibration", "lab_target", "calibrate_rig", "calibration_errors"]

#: Times of the three exposures of a set, s (a 120 Hz camera).
SET_TIMES = (0.0, 1 / 120, 2 / 120)


@dataclass(frozen=True)
class RigCalibration:
    """What the lab's calibration of one rig gave.

    Attributes
    ----------
    calibration : Calibration, the estimate with the phase-error table and the gamma (for the decoder)
    geometry : CalibrationResult of ``calibrate_captures`` (reprojection errors, per-pose table)
    phase : PhaseErrorCalibration of the board sets (table, gamma, phase RMS before and after)
    target : ChArUcoTarget used
    errors : dict of the estimate's errors against the truth (:func:`calibration_errors`)
    """

    calibration: Calibration
    geometry: CalibrationResult
    phase: PhaseErrorCalibration
    target: ChArUcoTarget
    errors: dict

    def describe(self) -> str:
        g, p, e = self.geometry, self.phase, self.errors
        return (f"reprojection cam {g.camera_rms_px:.3f}px proj {g.projector_rms_px:.3f}px stereo "
                f"{g.stereo_rms_px:.3f}px ({g.n_poses_used}/{len(g.poses)} poses, {self.target.square_mm:g}mm squares); "
                f"fx {e['camera_fx_rel']:+.1e} baseline {e['baseline_mm']:+.3f}mm; gamma {p.gamma.gamma:.2f}; "
                f"phase {p.rms_before:.3f}->{p.rms_after:.3f}rad")

    def as_dict(self) -> dict:
        g, p = self.geometry, self.phase
        return {"camera_rms_px": g.camera_rms_px, "projector_rms_px": g.projector_rms_px,
                "stereo_rms_px": g.stereo_rms_px, "n_poses_used": g.n_poses_used, "n_poses": len(g.poses),
                "square_mm": self.target.square_mm, "gamma_estimated": p.gamma.gamma,
                "phase_rms_before_rad": p.rms_before, "phase_rms_after_rad": p.rms_after, "errors": self.errors}


def lab_target(rig: RandomRig, fill: float = 0.7) -> ChArUcoTarget:
    """The 13 x 9 ChArUco board that fills ``fill`` of the smaller of the camera's and the projector's
    fields at the rig's working distance (squares rounded to 0.5 mm, markers 0.6 of a square)."""
    c, d = rig.calibration, rig.working_distance_mm
    (w, h), (pw, ph) = c.camera_size, c.projector_size
    field_w = d * min(w / c.camera_matrix[0, 0], pw / c.projector_matrix[0, 0])
    field_h = d * min(h / c.camera_matrix[1, 1], ph / c.projector_matrix[1, 1])
    squares_x, squares_y = 11, 8
    square = fill * min(field_w / squares_x, field_h / squares_y)
    square = max(round(2 * square) / 2, 4.0)
    return ChArUcoTarget(squares_x=squares_x, squares_y=squares_y, square_mm=square, marker_mm=0.6 * square)


def calibration_errors(estimate: Calibration, truth: Calibration) -> dict:
    """The estimate's errors against the truth: relative focal lengths, principal points (px),
    the baseline (mm), the rotation (degrees) and the direction of ``T`` (degrees)."""
    def rel(a, b):
        return float(a / b - 1.0)

    r = estimate.R @ truth.R.T
    angle = math.degrees(math.acos(float(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))
    te, tt = estimate.T, truth.T
    t_angle = math.degrees(math.acos(float(np.clip(te @ tt / (np.linalg.norm(te) * np.linalg.norm(tt)), -1, 1))))
    return {
        "camera_fx_rel": rel(estimate.camera_matrix[0, 0], truth.camera_matrix[0, 0]),
        "camera_fy_rel": rel(estimate.camera_matrix[1, 1], truth.camera_matrix[1, 1]),
        "camera_c_px": float(np.hypot(*(estimate.camera_matrix[:2, 2] - truth.camera_matrix[:2, 2]))),
        "projector_fx_rel": rel(estimate.projector_matrix[0, 0], truth.projector_matrix[0, 0]),
        "projector_fy_rel": rel(estimate.projector_matrix[1, 1], truth.projector_matrix[1, 1]),
        "projector_c_px": float(np.hypot(*(estimate.projector_matrix[:2, 2] - truth.projector_matrix[:2, 2]))),
        "baseline_mm": float(np.linalg.norm(te) - np.linalg.norm(tt)),
        "rotation_deg": angle,
        "translation_direction_deg": t_angle,
    }


def calibrate_rig(rig: RandomRig, rng=None, *, n_poses: int = 10, renderer: AreaRenderer | None = None,
                  patterns: CalibrationPatterns | None = None) -> RigCalibration:
    """Calibrate ``rig`` as its lab would (module docstring).

    Parameters
    ----------
    rig : RandomRig (its truth renders the captures)
    rng : seed or Generator of the target's poses, the board poses and the noise
    n_poses : target poses for the geometry
    renderer : AreaRenderer of the rig's truth to reuse for the board sets (default: built, S = 3)
    patterns : CalibrationPatterns of the target captures (default: the built-in ones)

    Returns
    -------
    RigCalibration

    Raises
    ------
    rig.calibration.CalibrationError
        The calibration fails (fewer than 3 usable poses: the message lists each pose's status).
    """
    if not isinstance(rig, RandomRig):
        raise TypeError(f"rig: expected a RandomRig, got {type(rig).__name__}")
    gen = np.random.default_rng(rng)
    patterns = CalibrationPatterns() if patterns is None else patterns
    truth, settings, d = rig.calibration, rig.settings, rig.working_distance_mm
    target = lab_target(rig)
    # 1. geometry: the target at the working distance, its pose spread scaled to the field
    w, h = truth.camera_size
    field = (w * d / truth.camera_matrix[0, 0], h * d / truth.camera_matrix[1, 1])
    poses = target_poses(n_poses, target, distance=d, offset_mm=(0.3 * field[0], 0.28 * field[1]), rng=gen)
    # the paper (albedo 0.55) near 200 DN: the exposure of the target captures
    projector_distance = float(np.linalg.norm(np.array([0.0, 0.0, d]) - truth.projector_center))
    paper_dn = 0.55 * (settings.projector_brightness_dn * (settings.reference_distance_mm / projector_distance) ** 2
                       + settings.ambient_dn)
    exposure_us = settings.reference_exposure_us * 200.0 / paper_dn
    point = Renderer(truth, settings)
    captures = simulate_captures(n_poses, target=target, patterns=patterns, poses=poses, exposure_us=exposure_us,
                                 rng=gen, renderer=point).captures
    del point
    geometry = calibrate_captures(captures, target, patterns)
    # 2. phase error and gamma: a flat board, frontal and tilted, near the working distance
    area = AreaRenderer(truth, settings) if renderer is None else renderer
    spec_patterns = fringe_patterns(rig.spec)
    sets = []
    for k, (dz, tilt) in enumerate(((0.0, (0.0, 0.0)), (-0.05 * d, (12.0, -18.0)))):
        board = plane_scene(distance=d + dz, tilt_deg=tilt, size=(600.0, 500.0), albedo=0.6)
        g = area.geometry(board.mesh_at(0.0))
        white = area.full_white(g)
        exposure = exposure_gain(white, area.bin(g.lit.astype(np.float32)) > 0.99)
        sets.append(area.render_set(board, spec_patterns, SET_TIMES, gain=exposure.gain, rng=gen,
                                    exposure_us=settings.reference_exposure_us * exposure.exposure_scale).images)
    phase = calibrate_phase_error(sets, rig.spec)
    estimate = phase.apply_to(geometry.calibration)
    return RigCalibration(calibration=estimate, geometry=geometry, phase=phase, target=target,
                          errors=calibration_errors(geometry.calibration, truth))
