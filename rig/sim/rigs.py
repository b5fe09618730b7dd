"""Random rigs: the camera-projector geometries, lenses, projectors and sensors a lab may have.

:func:`random_rig` draws one rig from an ``rng``. Everything the simulator's
default rig (:mod:`rig.sim.calibration`) fixes is drawn here within the ranges
of real lab rigs:

Geometry
    * the projector to the **left** of, to the **right** of, or **above** the
      camera (one in three each), at a baseline of 100-300 mm, up to 8 mm off
      the line across it and 15 mm along the camera's axis;
    * **convergence**: the projector is aimed (:func:`rig.calibration.look_at`)
      at a point on the camera's axis at the rig's *working distance*
      450-800 mm, jittered by up to 20 mm across, and turned about its own axis
      by up to 1.5 degrees (a projector is never mounted exactly square);
    * the fringes run across the baseline: vertical fringes (the phase along
      projector columns) for a projector beside the camera, horizontal fringes
      (``PatternSpec(orientation="horizontal")``, the phase along projector
      rows) for one above it. The DLPC350's rows are half the pitch of its
      columns (``fy = 2 fx``), so horizontal fringes get a pitch of 48 rows,
      the same angle as 24 columns.

Camera
    640x480; ``fx`` such that a face 160 mm across fills 42-62 % of the
    image's width at the working distance (the head from chin to hairline,
    about 220 mm, 77-114 % of its height: the neck below the chin in view on
    the wider ones), kept within 1100-2200 px (``fy`` within 0.2 % of it); the principal point within about 12 px of the
    centre; lens distortion ``k1`` in [-0.25, 0.05], ``k2`` in [-0.2, 0.3],
    ``p1, p2`` within +-1e-3 and ``k3 = 0`` (the lab's calibration fixes k3
    at 0, :mod:`rig.calibrate.solve`). Read noise 0.5-3 DN, 10-60 electrons
    per DN (at gain 1; the gain is set per capture, by auto exposure).

Projector
    A DLPC350 (912x1140, ``fy = 2 fx``) whose vertical field at the working
    distance is 200-280 mm, ``fx`` kept within 1500-2300 px; principal point
    within 15 px (columns) and 20 px (rows) of the centre; distortion
    ``k1`` in [-0.08, 0.03], ``k2`` within +-0.05, ``p1, p2`` within +-3e-4.
    Gamma 1.0-2.6, defocus blur 0.3-1.5 px (Gaussian sigma), black level
    0-5 % of full white, brightness 260-420 DN, room light 0-40 DN (both on a
    white surface at gain 1, see :class:`rig.sim.render.RenderSettings`).

Examples
--------
>>> rig = random_rig(0)
>>> rig.side in ("left", "right", "above")
True
>>> 100 <= rig.baseline_mm <= 300
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rig.calibration import Calibration, look_at
from rig.patterns import Orientation, PatternSpec
from rig.sim.render import RenderSettings

__all__ = ["SIDES", "RandomRig", "random_rig", "rig_pattern_spec"]

#: Where the projector sits, seen from behind the camera.
SIDES = ("left", "right", "above")

#: Camera and projector sizes, pixels (width, height).
CAMERA_SIZE = (640, 480)
PROJECTOR_SIZE = (912, 1140)


@dataclass(frozen=True)
class RandomRig:
    """One drawn rig: its true calibration, its physics and its patterns.

    Attributes
    ----------
    calibration : Calibration, the truth (what renders the images; the decoder gets an estimate)
    settings : RenderSettings, projector, room and sensor physics
    spec : PatternSpec of the fringe sets (vertical fringes beside the camera, horizontal above)
    side : str, one of :data:`SIDES`
    baseline_mm : float, mm, distance between the camera's and the projector's centres
    working_distance_mm : float, mm, camera depth of the point the projector is aimed at
    triangulation_angle_deg : float, degrees, angle between the camera's and the projector's rays
        at that point
    projector_roll_deg : float, degrees, turn of the projector about its own axis
    """

    calibration: Calibration
    settings: RenderSettings
    spec: PatternSpec
    side: str
    baseline_mm: float
    working_distance_mm: float
    triangulation_angle_deg: float
    projector_roll_deg: float

    def describe(self) -> str:
        """One line for reports: geometry, lenses, projector and sensor."""
        c, s = self.calibration, self.settings
        return (f"{self.side} b={self.baseline_mm:.0f}mm wd={self.working_distance_mm:.0f}mm "
                f"angle={self.triangulation_angle_deg:.1f}deg roll={self.projector_roll_deg:+.1f}deg "
                f"cam fx={c.camera_matrix[0, 0]:.0f} k1={c.camera_distortion[0]:+.2f} "
                f"proj fx={c.projector_matrix[0, 0]:.0f} k1={c.projector_distortion[0]:+.3f} "
                f"gamma={s.projector_gamma:.2f} blur={s.projector_blur_px:.2f}px black={s.projector_black_level:.3f} "
                f"ambient={s.ambient_dn:.0f}DN read={s.read_noise_dn:.1f}DN e/DN={s.electrons_per_dn:.0f} "
                f"{self.spec.orientation.value} pitch={self.spec.pitch:g}")

    def as_dict(self) -> dict:
        """Plain JSON-able figures of the rig (the calibration's matrices included)."""
        c, s = self.calibration, self.settings
        return {"side": self.side, "baseline_mm": self.baseline_mm, "working_distance_mm": self.working_distance_mm,
                "triangulation_angle_deg": self.triangulation_angle_deg,
                "projector_roll_deg": self.projector_roll_deg,
                "camera_matrix": c.camera_matrix.tolist(), "camera_distortion": c.camera_distortion.tolist(),
                "projector_matrix": c.projector_matrix.tolist(),
                "projector_distortion": c.projector_distortion.tolist(), "R": c.R.tolist(), "T": c.T.tolist(),
                "settings": s.model_dump(), "spec": self.spec.model_dump(mode="json")}


def rig_pattern_spec(side: str) -> PatternSpec:
    """The fringes of a rig whose projector is on ``side``: vertical (pitch 24 columns) beside the
    camera, horizontal (pitch 48 rows, the same angle on the DLPC350) above it; the default marker."""
    if side not in SIDES:
        raise ValueError(f"side: expected one of {SIDES}, got {side!r}")
    if side == "above":
        return PatternSpec(orientation=Orientation.horizontal, pitch=48.0)
    return PatternSpec()


def _roll(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def random_rig(rng=None, *, side: str | None = None) -> RandomRig:
    """A rig drawn within the ranges of the module docstring.

    Parameters
    ----------
    rng : seed or Generator (``np.random.default_rng(rng)``)
    side : one of :data:`SIDES`, or None to draw it

    Returns
    -------
    RandomRig
    """
    if side is not None and side not in SIDES:
        raise ValueError(f"side: expected one of {SIDES} or None, got {side!r}")
    g = np.random.default_rng(rng)
    drawn_side = SIDES[int(g.integers(len(SIDES)))]
    side = drawn_side if side is None else side
    baseline = float(g.uniform(100.0, 300.0))
    working = float(g.uniform(450.0, 800.0))
    across, along = float(g.uniform(-8.0, 8.0)), float(g.uniform(-15.0, 15.0))
    if side == "right":
        eye = np.array([baseline, across, along])
    elif side == "left":
        eye = np.array([-baseline, across, along])
    else:  # above: camera y points down
        eye = np.array([across, -baseline, along])
    eye *= baseline / np.linalg.norm(eye)  # the baseline is the distance between the centres
    target = np.array([float(g.uniform(-20.0, 20.0)), float(g.uniform(-20.0, 20.0)), working])
    r, t = look_at(eye=eye, target=target)
    roll = float(g.uniform(-1.5, 1.5))
    r, t = _roll(roll) @ r, _roll(roll) @ t
    to_target = target / np.linalg.norm(target)
    from_projector = (target - eye) / np.linalg.norm(target - eye)
    angle = math.degrees(math.acos(float(np.clip(to_target @ from_projector, -1.0, 1.0))))

    w, h = CAMERA_SIZE
    fx = float(np.clip(g.uniform(0.42, 0.62) * w * working / 160.0, 1100.0, 2200.0))
    fy = fx * float(1.0 + g.uniform(-0.002, 0.002))
    cx = (w - 1) / 2 + float(g.uniform(-12.0, 12.0))
    cy = (h - 1) / 2 + float(g.uniform(-10.0, 10.0))
    camera_matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    camera_distortion = np.array([g.uniform(-0.25, 0.05), g.uniform(-0.2, 0.3), g.uniform(-1e-3, 1e-3),
                                  g.uniform(-1e-3, 1e-3), 0.0])
    pw, ph = PROJECTOR_SIZE
    pfx = float(np.clip((ph / 2) * working / g.uniform(200.0, 280.0), 1500.0, 2300.0))
    projector_matrix = np.array([[pfx, 0.0, (pw - 1) / 2 + float(g.uniform(-15.0, 15.0))],
                                 [0.0, 2.0 * pfx, (ph - 1) / 2 + float(g.uniform(-20.0, 20.0))],
                                 [0.0, 0.0, 1.0]])
    projector_distortion = np.array([g.uniform(-0.08, 0.03), g.uniform(-0.05, 0.05), g.uniform(-3e-4, 3e-4),
                                     g.uniform(-3e-4, 3e-4), 0.0])
    calibration = Calibration(camera_matrix=camera_matrix, camera_distortion=camera_distortion, camera_size=CAMERA_SIZE,
                              projector_matrix=projector_matrix, projector_distortion=projector_distortion,
                              projector_size=PROJECTOR_SIZE, R=r, T=t)
    settings = RenderSettings(
        projector_brightness_dn=float(g.uniform(260.0, 420.0)),
        projector_gamma=float(g.uniform(1.0, 2.6)),
        projector_black_level=float(g.uniform(0.0, 0.05)),
        projector_blur_px=float(g.uniform(0.3, 1.5)),
        ambient_dn=float(g.uniform(0.0, 40.0)),
        read_noise_dn=float(g.uniform(0.5, 3.0)),
        electrons_per_dn=float(g.uniform(10.0, 60.0)),
    )
    return RandomRig(calibration=calibration, settings=settings, spec=rig_pattern_spec(side), side=side,
                     baseline_mm=baseline, working_distance_mm=working, triangulation_angle_deg=angle,
                     projector_roll_deg=roll)
