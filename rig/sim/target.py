"""A printed planar calibration target for the simulated rig, and captures of it.

The target is a flat plate carrying the printed ChArUco board of
:class:`rig.calibrate.target.ChArUcoTarget` with a white margin round it. It is
a fine grid mesh whose per-vertex albedo samples the print (the renderer
interpolates it linearly across each triangle): the print is first blurred by
a Gaussian of ``print_blur_mm`` (about one camera pixel at the working
distance), which stands for the camera's pixel area and lens blur that the
point-sampling renderer leaves out, so edges and corners are not aliased.
Black ink has albedo ``dark``, the paper ``light``: a grey-on-white print
keeps the fringe modulation usable on the dark squares.

The mesh (:func:`target_mesh`) lies in the board frame (mm, ``z = 0``, ``+z``
into the board); :func:`target_scene` places it in the camera frame by
``board_to_camera`` (4x4), and :func:`simulate_captures` renders the
calibration sequence of :mod:`rig.calibrate.capture` in several poses
(:func:`target_poses`). The renderer draws it as any other mesh: a grid of
0.3 mm cells with per-vertex albedo resolves the blurred print (about 0.6
camera pixel per cell at 800 mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from rig.calibrate.capture import CalibrationPatterns, PoseCapture, calibration_pattern_images
from rig.calibrate.target import ChArUcoTarget
from rig.calibration import Calibration
from rig.sim.calibration import simulated_calibration
from rig.sim.render import Renderer, RenderSettings
from rig.sim.scenes import Mesh, MeshScene, _as_transform, _grid_mesh, _rotation_xyz, rigid_transform

__all__ = ["TargetScene", "target_mesh", "target_scene", "target_poses", "SimulatedCaptures", "simulate_captures"]


class TargetScene(MeshScene):
    """A posed calibration target.

    Attributes
    ----------
    target : ChArUcoTarget
    board_to_camera : (4, 4) float64, board frame -> camera frame (mm)
    corners : (n_corners, 3) float64, mm, camera frame: the board's corners, in id order
    """

    def __init__(self, mesh: Mesh, target: ChArUcoTarget, board_to_camera: np.ndarray):
        super().__init__(mesh, pose=board_to_camera)
        self.target = target
        self.board_to_camera = self.pose_at(0.0).copy()
        obj = target.object_points()
        self.corners = obj @ self.board_to_camera[:3, :3].T + self.board_to_camera[:3, 3]


def _bilinear(image: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    h, w = image.shape
    col = np.clip(col, 0, w - 1)
    row = np.clip(row, 0, h - 1)
    c0 = np.minimum(np.floor(col).astype(np.int64), w - 2)
    r0 = np.minimum(np.floor(row).astype(np.int64), h - 2)
    fc, fr = col - c0, row - r0
    return ((1 - fr) * ((1 - fc) * image[r0, c0] + fc * image[r0, c0 + 1])
            + fr * ((1 - fc) * image[r0 + 1, c0] + fc * image[r0 + 1, c0 + 1]))


def target_mesh(target: ChArUcoTarget, *, light: float = 0.55, dark: float = 0.15, margin_mm: float = 12.0,
                cell_mm: float = 0.3, print_blur_mm: float = 0.5, print_px_per_mm: float = 10.0) -> Mesh:
    """The printed board as a mesh in the board frame (mm, ``z = 0``).

    Parameters
    ----------
    target : ChArUcoTarget (sizes of the print, mm)
    light, dark : albedo of the paper and of the ink, ``0 <= dark < light <= 1``
    margin_mm : white border round the squares, mm
    cell_mm : grid step of the mesh, mm (finer than the print blur)
    print_blur_mm : standard deviation of the Gaussian blur of the print, mm (> 0)
    print_px_per_mm : resolution at which the print is drawn before sampling
    """
    if not isinstance(target, ChArUcoTarget):
        raise TypeError(f"target: expected a ChArUcoTarget, got {type(target).__name__}")
    if not 0 <= dark < light <= 1:
        raise ValueError(f"light, dark: expected 0 <= dark < light <= 1, got light={light}, dark={dark}")
    if not (margin_mm >= 0 and 0.05 <= cell_mm <= 5 and print_blur_mm > 0):
        raise ValueError(f"margin_mm, cell_mm, print_blur_mm: expected >= 0, 0.05..5 and > 0 mm, got "
                         f"{margin_mm}, {cell_mm}, {print_blur_mm}")
    w, h = target.size_mm
    s = float(print_px_per_mm)
    ink = 1.0 - target.print_image(s)  # 1 where inked
    pad = int(math.ceil(margin_mm * s)) + 2
    ink = np.pad(ink, pad)
    ink = cv2.GaussianBlur(ink, (0, 0), print_blur_mm * s, borderType=cv2.BORDER_CONSTANT)
    nu = int(math.ceil((w + 2 * margin_mm) / cell_mm)) + 1
    nv = int(math.ceil((h + 2 * margin_mm) / cell_mm)) + 1
    xs = np.linspace(-margin_mm, w + margin_mm, nu)
    ys = np.linspace(-margin_mm, h + margin_mm, nv)
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    local = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3)
    # board x (mm) -> print column: x * s - 0.5 (pixel centres at (col + 0.5) / s), shifted by the padding
    coverage = _bilinear(ink, local[:, 0] * s - 0.5 + pad, local[:, 1] * s - 0.5 + pad)
    albedo = light - (light - dark) * np.clip(coverage, 0.0, 1.0)
    return Mesh(local, _grid_mesh(nu, nv), albedo)


def target_scene(target: ChArUcoTarget, board_to_camera, *, mesh: Mesh | None = None, **print_settings
                 ) -> TargetScene:
    """The target as a static scene.

    Parameters
    ----------
    target : ChArUcoTarget
    board_to_camera : (4, 4) rigid transform, board frame -> camera frame (mm)
    mesh : the board's mesh from :func:`target_mesh` (reuse it across poses); default: built
        from ``print_settings`` (the keyword arguments of :func:`target_mesh`)
    """
    pose = _as_transform(board_to_camera, "board_to_camera")
    if mesh is None:
        mesh = target_mesh(target, **print_settings)
    elif print_settings:
        raise ValueError(f"print_settings: give them to target_mesh, not with a mesh: {sorted(print_settings)}")
    return TargetScene(mesh, target, pose)


def target_poses(n: int, target: ChArUcoTarget | None = None, *, distance: float = 800.0,
                 tilt_deg: float = 40.0, offset_mm: tuple[float, float] = (110.0, 75.0), depth_spread: float = 0.12,
                 rng=None) -> np.ndarray:
    """(n, 4, 4) float64: board -> camera transforms spread for calibration.

    Pose 0 faces the camera, centred on its axis at ``distance`` (mm). The others are tilted
    by ``0.6`` or ``1 x tilt_deg`` (alternately) towards directions spread round the circle,
    turned in their plane by up to +-15 degrees, at ``distance`` +-12 %, their centres spread
    over an ellipse of half axes ``offset_mm`` (x, y) round the camera axis (a golden-angle
    sequence), so the corners cover the camera's and the projector's fields; ``rng`` jitters
    all of it.
    """
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n: expected a positive number of poses, got {n!r}")
    target = ChArUcoTarget() if target is None else target
    gen = np.random.default_rng(rng)
    w, h = target.size_mm
    centre_board = np.array([w / 2, h / 2, 0.0])
    golden = math.pi * (3 - math.sqrt(5))
    out = np.empty((n, 4, 4))
    for i in range(n):
        if i == 0:
            tilt, azimuth, spin, ox, oy, z = 0.0, 0.0, 0.0, 0.0, 0.0, distance
        else:
            azimuth = 2 * math.pi * (i - 1) / max(n - 1, 1) + gen.uniform(-0.2, 0.2)
            tilt = tilt_deg * (0.6 + 0.4 * ((i - 1) % 2)) * gen.uniform(0.95, 1.05)
            spin = gen.uniform(-15, 15)
            radius = math.sqrt(i / n)
            ox = offset_mm[0] * radius * math.cos(golden * i) + gen.uniform(-5, 5)
            oy = offset_mm[1] * radius * math.sin(golden * i) + gen.uniform(-5, 5)
            z = distance * (1 + depth_spread * math.sin(2.7 * i)) * gen.uniform(0.98, 1.02)
        rot = _rotation_xyz(tilt * math.sin(azimuth), tilt * math.cos(azimuth), spin)
        centre = np.array([ox, oy, z])
        out[i] = rigid_transform(rot, centre - rot @ centre_board)
    return out


@dataclass(frozen=True)
class SimulatedCaptures:
    """Captures of the target in several poses on the simulated rig, with their truth.

    Attributes
    ----------
    captures : list of PoseCapture (names ``pose_00``, ``pose_01``, ...)
    board_to_camera : (P, 4, 4) float64, the true pose of each
    calibration : Calibration of the simulated rig (the truth)
    target : ChArUcoTarget
    patterns : CalibrationPatterns
    """

    captures: list[PoseCapture]
    board_to_camera: np.ndarray
    calibration: Calibration
    target: ChArUcoTarget
    patterns: CalibrationPatterns


def simulate_captures(n_poses: int, *, target: ChArUcoTarget | None = None,
                      patterns: CalibrationPatterns | None = None, calibration: Calibration | None = None,
                      settings: RenderSettings | None = None, poses=None, exposure_us: float = 6000.0,
                      rng=None, renderer: Renderer | None = None) -> SimulatedCaptures:
    """Render the calibration sequence of the target in ``n_poses`` poses.

    Parameters
    ----------
    n_poses : number of poses (ignored when ``poses`` is given)
    target, patterns : default ChArUcoTarget(), CalibrationPatterns()
    calibration : the simulated rig (default :func:`simulated_calibration`)
    settings : RenderSettings of the renderer
    poses : (P, 4, 4) board -> camera transforms (default :func:`target_poses` with ``rng``)
    exposure_us : camera exposure, µs
    rng : seed or Generator for the poses' jitter and the sensor noise
    renderer : a Renderer of ``calibration`` to reuse (its settings win)
    """
    target = ChArUcoTarget() if target is None else target
    patterns = CalibrationPatterns() if patterns is None else patterns
    gen = np.random.default_rng(rng)
    if renderer is None:
        calibration = simulated_calibration() if calibration is None else calibration
        renderer = Renderer(calibration, settings)
    calibration = renderer.calibration
    if (patterns.width, patterns.height) != calibration.projector_size:
        raise ValueError(f"patterns: expected the projector's size {calibration.projector_size}, got "
                         f"{(patterns.width, patterns.height)}")
    poses = target_poses(n_poses, target, rng=gen) if poses is None else np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected (P, 4, 4) transforms, got shape {poses.shape}")
    emitted = renderer.emitted(calibration_pattern_images(patterns))
    mesh = target_mesh(target)
    captures = []
    for i, pose in enumerate(poses):
        scene = target_scene(target, pose, mesh=mesh)
        geometry = renderer.geometry(scene.mesh_at(0.0))
        images = renderer.expose(renderer.radiance(geometry, emitted, exposure_us), gen)
        captures.append(PoseCapture(f"pose_{i:02d}", images))
    return SimulatedCaptures(captures, poses, calibration, target, patterns)
