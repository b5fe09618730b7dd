"""Scenes for the simulated rig: triangle meshes with albedo, possibly moving and deforming.

A scene answers one question, :meth:`Scene.mesh_at`: the surface in the
camera frame (mm, OpenCV: x right, y down, z forward) at time ``t`` (s). A
scene that doesn't change returns the very same :class:`Mesh` object at every
time, which the renderer uses to reuse its ray casting.

Scenes provided:

* :func:`plane_scene`: a flat plate, optionally tilted and textured;
* :func:`sphere_scene`: a finely tessellated sphere (piecewise-planar error
  at most ``rho**2 / (2 R)`` for triangles of circumradius ``rho``: about
  0.015 mm at the default 2 mm grid and 100 mm radius);
* :func:`face_scene`: the parametric face of :mod:`rig.sim.face`, with a head
  pose and an expression, each fixed or a function of time;
* :class:`MeshScene` for any mesh with a rigid motion and a deformation in time,
  and :func:`merge_meshes` to put several objects in one scene (an occluder in
  front of a wall, say).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numba import njit

from rig.sim.face import FaceIdentity, FaceMesh, SurfacePoints, expression_displacement, face_mesh

__all__ = [
    "Mesh",
    "Scene",
    "MeshScene",
    "FaceScene",
    "PlaneScene",
    "SphereScene",
    "merge_meshes",
    "rigid_transform",
    "rigid_points",
    "head_pose",
    "plane_scene",
    "sphere_scene",
    "face_scene",
]


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh with per-vertex albedo.

    Attributes
    ----------
    vertices : (V, 3) float64, mm (camera frame when returned by a scene).
    faces : (F, 3) int32, vertex indices.
    albedo : (V,) float64 in [0, 1], diffuse reflectance.

    The arrays are copied on construction and read-only.
    """

    vertices: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray

    def __post_init__(self) -> None:
        v = np.array(self.vertices, dtype=np.float64, copy=True)
        f = np.array(self.faces, copy=True)
        a = np.array(self.albedo, dtype=np.float64, copy=True)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
            raise ValueError(f"vertices: expected (V, 3) with V >= 3, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("vertices: expected finite coordinates, got NaN or inf")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) < 1 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"faces: expected (F, 3) integer indices with F >= 1, got {f.shape} {f.dtype}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"faces: expected indices in [0, {len(v) - 1}], got [{f.min()}, {f.max()}]")
        if a.shape != (len(v),):
            raise ValueError(f"albedo: expected shape ({len(v)},), got {a.shape}")
        if not np.all((a >= 0) & (a <= 1)):
            raise ValueError(f"albedo: expected values in [0, 1], got [{a.min()}, {a.max()}]")
        f = f.astype(np.int32)
        for arr in (v, f, a):
            arr.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "albedo", a)

    def transformed(self, transform: np.ndarray) -> "Mesh":
        """This mesh moved by a (4, 4) rigid transform (``X' = R X + t``)."""
        m = _as_transform(transform, "transform")
        return Mesh(_apply(m, self.vertices), self.faces, self.albedo)


@runtime_checkable
class Scene(Protocol):
    """Anything that gives the surface at a time."""

    def mesh_at(self, t: float) -> Mesh:
        """The scene at time ``t`` (s), camera frame, mm."""
        ...


def _as_transform(m, name: str) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"{name}: expected a (4, 4) rigid transform, got shape {m.shape}")
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0 or not np.allclose(m[3], [0, 0, 0, 1]):
        raise ValueError(f"{name}: expected a rigid transform [[R, t], [0, 0, 0, 1]] with R a rotation")
    return m


@njit(cache=True)
def _rigid(points, rot, trans):
    out = np.empty_like(points)
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        for k in range(3):
            out[i, k] = rot[k, 0] * x + rot[k, 1] * y + rot[k, 2] * z + trans[k]
    return out


def rigid_points(points: np.ndarray, rotation: np.ndarray, translation) -> np.ndarray:
    """(V, 3) float64: ``points @ rotation.T + translation`` (mm).

    A plain compiled loop rather than a BLAS product: on a busy machine, waking a multithreaded BLAS
    for a (V, 3) x (3, 3) product costs far more than the product.
    """
    return _rigid(np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(rotation, dtype=np.float64),
                  np.ascontiguousarray(translation, dtype=np.float64).reshape(3))


def _apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (V, 3) moved by the (4, 4) rigid transform ``m``."""
    return rigid_points(points, m[:3, :3], m[:3, 3])


def rigid_transform(rotation=None, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) float64 homogeneous transform from a (3, 3) rotation (default identity) and a translation (mm)."""
    m = np.eye(4)
    if rotation is not None:
        m[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    m[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return m


def _rotation_xyz(rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
    """R = Ry @ Rx @ Rz (angles in degrees, right-handed about the camera axes)."""
    ax, ay, az = (math.radians(a) for a in (rx_deg, ry_deg, rz_deg))
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return ry @ rx @ rz


class MeshScene:
    """A mesh, optionally deforming and moving rigidly in time.

    At time ``t`` the camera-frame vertices are
    ``pose(t) @ (vertices + deformation(t))`` (homogeneous).

    Parameters
    ----------
    mesh : Mesh, in its own object frame (mm).
    pose : (4, 4) array, or callable t -> (4, 4), or None (identity): object -> camera frame.
    deformation : callable t -> (V, 3) displacement in the object frame (mm), or None.
    """

    def __init__(self, mesh: Mesh, pose=None, deformation: Callable[[float], np.ndarray] | None = None):
        if not isinstance(mesh, Mesh):
            raise TypeError(f"mesh: expected a Mesh, got {type(mesh).__name__}")
        if deformation is not None and not callable(deformation):
            raise TypeError(f"deformation: expected a callable t -> (V, 3) or None, got {type(deformation).__name__}")
        self.mesh = mesh
        self._pose_fn = pose if callable(pose) else None
        self._pose_fixed = None if callable(pose) else (np.eye(4) if pose is None else _as_transform(pose, "pose"))
        self._deformation = deformation
        self._static_mesh = None
        if self.is_static:
            self._static_mesh = mesh.transformed(self._pose_fixed) if pose is not None else mesh

    @property
    def is_static(self) -> bool:
        """True when the scene is the same at all times."""
        return self._pose_fn is None and self._deformation is None

    def pose_at(self, t: float) -> np.ndarray:
        """(4, 4) float64: object -> camera transform at time ``t``."""
        if self._pose_fn is None:
            return self._pose_fixed
        return _as_transform(self._pose_fn(float(t)), "pose(t)")

    def object_vertices_at(self, t: float) -> np.ndarray:
        """(V, 3) float64: the deformed vertices in the object frame at time ``t``."""
        v = self.mesh.vertices
        if self._deformation is None:
            return v
        d = np.asarray(self._deformation(float(t)), dtype=np.float64)
        if d.shape != v.shape:
            raise ValueError(f"deformation(t): expected a displacement of shape {v.shape}, got {d.shape}")
        return v + d

    def mesh_at(self, t: float) -> Mesh:
        if self._static_mesh is not None:
            return self._static_mesh
        return Mesh(_apply(self.pose_at(t), self.object_vertices_at(t)), self.mesh.faces, self.mesh.albedo)


def merge_meshes(*meshes: Mesh) -> Mesh:
    """One mesh holding all the given meshes (their faces re-indexed)."""
    if not meshes:
        raise ValueError("meshes: expected at least one Mesh, got none")
    verts, faces, albedo, offset = [], [], [], 0
    for k, m in enumerate(meshes):
        if not isinstance(m, Mesh):
            raise TypeError(f"meshes[{k}]: expected a Mesh, got {type(m).__name__}")
        verts.append(m.vertices)
        faces.append(m.faces.astype(np.int64) + offset)
        albedo.append(m.albedo)
        offset += len(m.vertices)
    return Mesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(albedo))


# --------------------------------------------------------------------------- plane


def _grid_mesh(nu: int, nv: int):
    """Faces of an (nv, nu) vertex grid, two triangles per cell."""
    ii, jj = np.meshgrid(np.arange(nv - 1), np.arange(nu - 1), indexing="ij")
    a = (ii * nu + jj).ravel()
    b, c = a + 1, a + nu
    d = c + 1
    return np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int32)


class PlaneScene(MeshScene):
    """A flat plate; ``plane_point`` and ``plane_normal`` (towards the camera) describe it at rest."""

    def __init__(self, mesh: Mesh, plane_point: np.ndarray, plane_normal: np.ndarray, pose=None):
        super().__init__(mesh, pose=pose)
        self.plane_point = np.asarray(plane_point, dtype=np.float64)
        self.plane_normal = np.asarray(plane_normal, dtype=np.float64)


def plane_scene(distance: float = 800.0, tilt_deg: tuple[float, float] = (0.0, 0.0),
                size: tuple[float, float] = (500.0, 400.0), cell_mm: float = 5.0, albedo: float = 0.6,
                texture: str | None = None, texture_period_mm: float = 20.0, texture_contrast: float = 0.4,
                rng=None, pose=None) -> PlaneScene:
    """A flat rectangular plate facing the camera.

    Parameters
    ----------
    distance : mm, the plate's centre is at ``(0, 0, distance)`` in the camera frame.
    tilt_deg : (about x, about y), degrees: the plate is turned about its centre,
        first about the camera's x axis, then about its y axis
        (``R = Ry(tilt_y) @ Rx(tilt_x)``). A positive tilt about y brings the
        plate's right side (+x) nearer the camera.
    size : (width, height) of the plate, mm (the default overfills the camera's view at 800 mm).
    cell_mm : edge of the grid cells, mm (any tessellation is exact for a plane;
        a fine one resolves the texture).
    albedo : mean albedo in [0, 1].
    texture : None (uniform), ``"checker"`` (squares of ``texture_period_mm / 2``,
        albedo ``albedo * (1 +- texture_contrast)``) or ``"noise"`` (smooth random
        albedo, correlation length ``texture_period_mm``, std ``texture_contrast * albedo / 2``,
        drawn from ``rng``).
    rng : seed or Generator, only used by ``texture="noise"``.
    pose : optional (4, 4) or callable t -> (4, 4) applied after the placement (motion).
    """
    if not distance > 0:
        raise ValueError(f"distance: expected a positive distance in mm, got {distance}")
    tx, ty = (float(a) for a in tilt_deg)
    w, h = (float(s) for s in size)
    if not (w > 0 and h > 0 and 0.2 <= cell_mm <= min(w, h)):
        raise ValueError(f"size, cell_mm: expected positive size and 0.2 <= cell_mm <= size, got {size}, {cell_mm}")
    if not 0 <= albedo <= 1:
        raise ValueError(f"albedo: expected a value in [0, 1], got {albedo}")
    nu, nv = int(math.ceil(w / cell_mm)) + 1, int(math.ceil(h / cell_mm)) + 1
    xs, ys = np.linspace(-w / 2, w / 2, nu), np.linspace(-h / 2, h / 2, nv)
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    local = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3)
    if texture is None:
        alb = np.full(len(local), float(albedo))
    elif texture == "checker":
        half = texture_period_mm / 2
        parity = (np.floor(local[:, 0] / half) + np.floor(local[:, 1] / half)) % 2
        alb = albedo * (1.0 + texture_contrast * np.where(parity > 0, 1.0, -1.0))
    elif texture == "noise":
        gen = np.random.default_rng(rng)
        # a sum of random plane waves: smooth, stationary, reproducible from rng
        n_waves = 24
        k = 2 * np.pi / texture_period_mm * gen.uniform(0.5, 1.5, n_waves)
        ang = gen.uniform(0, 2 * np.pi, n_waves)
        phase = gen.uniform(0, 2 * np.pi, n_waves)
        field = np.zeros(len(local))
        for kk, aa, pp in zip(k, ang, phase):
            field += np.cos(kk * (local[:, 0] * np.cos(aa) + local[:, 1] * np.sin(aa)) + pp)
        field /= math.sqrt(n_waves / 2)
        alb = albedo * (1.0 + 0.5 * texture_contrast * field)
    else:
        raise ValueError(f"texture: expected None, 'checker' or 'noise', got {texture!r}")
    alb = np.clip(alb, 0.0, 1.0)
    r = _rotation_xyz(tx, ty, 0.0)
    centre = np.array([0.0, 0.0, float(distance)])
    verts = local @ r.T + centre
    normal = r @ np.array([0.0, 0.0, -1.0])
    mesh = Mesh(verts, _grid_mesh(nu, nv), alb)
    if pose is not None and not callable(pose):
        pose = _as_transform(pose, "pose")
    scene = PlaneScene(mesh, centre, normal, pose=pose)
    return scene


# --------------------------------------------------------------------------- sphere


class SphereScene(MeshScene):
    """A sphere; ``center`` and ``radius`` describe the exact sphere the mesh's vertices lie on."""

    def __init__(self, mesh: Mesh, center: np.ndarray, radius: float, pose=None):
        super().__init__(mesh, pose=pose)
        self.center = np.asarray(center, dtype=np.float64)
        self.radius = float(radius)


def sphere_mesh(center=(0.0, 0.0, 800.0), radius: float = 100.0, resolution_mm: float = 2.0,
                albedo: float = 0.5, full: bool = False) -> Mesh:
    """A cube-sphere: the faces of a subdivided cube projected onto the sphere.

    ``full=False`` leaves out the cube face at the back (+z), which neither the
    camera nor the projector sees; the rest covers everything within about
    125 degrees of the direction towards the camera.
    """
    if not radius > 0:
        raise ValueError(f"radius: expected a positive radius in mm, got {radius}")
    if not 0.1 <= resolution_mm <= radius:
        raise ValueError(f"resolution_mm: expected a value in [0.1, radius], got {resolution_mm}")
    n = 2 * max(1, int(math.ceil(radius * math.pi / 4 / resolution_mm)))  # even: a vertex faces the camera
    s = np.tan(np.linspace(-math.pi / 4, math.pi / 4, n + 1))  # equal-angle cube grid
    vv, uu = np.meshgrid(s, s, indexing="ij")
    one = np.ones_like(uu)
    # (axis triples): each face as (u-dir, v-dir, normal) with a right-handed u x v = outward normal
    faces_def = [
        (np.stack([uu, vv, -one], -1), True),    # -z (towards the camera)
        (np.stack([one, vv, uu], -1), True),     # +x
        (np.stack([-one, vv, -uu], -1), True),   # -x
        (np.stack([uu, one, vv], -1), True),     # +y
        (np.stack([uu, -one, -vv], -1), True),   # -y
    ]
    if full:
        faces_def.append((np.stack([-uu, vv, one], -1), True))  # +z
    verts, faces, offset = [], [], 0
    grid_faces = _grid_mesh(n + 1, n + 1).astype(np.int64)
    for pts, _ in faces_def:
        p = pts.reshape(-1, 3)
        p = p / np.linalg.norm(p, axis=1, keepdims=True)
        f = grid_faces.copy()
        # orient outward: check the first triangle
        a, b, c = p[f[0, 0]], p[f[0, 1]], p[f[0, 2]]
        if np.dot(np.cross(b - a, c - a), a) < 0:
            f = f[:, [0, 2, 1]]
        verts.append(p)
        faces.append(f + offset)
        offset += len(p)
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    # weld the duplicated seam vertices
    key = np.round(v * 1e9).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    v = v[first]
    f = inverse.reshape(-1)[f]
    v = v * radius + np.asarray(center, dtype=np.float64)
    return Mesh(v, f, np.full(len(v), float(albedo)))


def sphere_scene(center=(0.0, 0.0, 800.0), radius: float = 100.0, resolution_mm: float = 2.0,
                 albedo: float = 0.5, pose=None) -> SphereScene:
    """A sphere (camera frame, mm); see :func:`sphere_mesh`.

    The default albedo (0.5) keeps the sphere's front, 100 mm nearer the
    projector than the working distance, below saturation (peak ~230 DN).

    The piecewise-planar error of the mesh is at most ``rho**2 / (2 R)`` for
    triangles of circumradius ``rho`` (about 0.015 mm at the defaults, 0.004 mm
    at ``resolution_mm=1``); the rendered ground truth is the mesh itself.
    """
    mesh = sphere_mesh(center, radius, resolution_mm, albedo)
    if pose is not None and not callable(pose):
        pose = _as_transform(pose, "pose")
    return SphereScene(mesh, center, radius, pose=pose)


# --------------------------------------------------------------------------- face


def head_pose(yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0,
              translation_mm=(0.0, 0.0, 0.0), distance_mm: float = 800.0,
              head_center=(0.0, 0.0, 100.0)) -> np.ndarray:
    """(4, 4) head frame -> camera frame transform of a head turned about its centre.

    With zero angles and translation the head is frontal with its nose tip
    at ``(0, 0, distance_mm)``. The head turns about ``head_center`` (head
    frame, mm; use ``FaceMesh.head_center``) by
    ``R = Ry(-yaw) @ Rx(-pitch) @ Rz(roll)`` (right-handed rotations about the
    camera axes). A positive yaw turns the nose towards the image
    right (+x), a positive pitch tips the nose up (-y), a positive roll turns
    the head clockwise in the image. ``translation_mm`` then moves it.
    """
    r = _rotation_xyz(-pitch_deg, -yaw_deg, roll_deg)
    c = np.asarray(head_center, dtype=np.float64)
    nose_cam = np.array([0.0, 0.0, float(distance_mm)])
    centre_cam = nose_cam + c  # the centre's position for the frontal head
    t = centre_cam - r @ c + np.asarray(translation_mm, dtype=np.float64)
    return rigid_transform(r, t)


class FaceScene(MeshScene):
    """The parametric face with a head pose and an expression in time.

    Attributes
    ----------
    face : FaceMesh in its head frame.
    """

    def __init__(self, face: FaceMesh, pose, expression):
        self.face = face
        self._expression = expression
        self._cache_t = None
        self._cache_d = None
        deformation = None
        if callable(expression):
            deformation = self._deformation_at
        elif expression:
            fixed = expression_displacement(face, dict(expression))
            deformation = None
            face_vertices = face.vertices + fixed
            super().__init__(Mesh(face_vertices, face.faces, face.albedo), pose=pose)
            return
        super().__init__(Mesh(face.vertices, face.faces, face.albedo), pose=pose, deformation=deformation)

    def _deformation_at(self, t: float) -> np.ndarray:
        if self._cache_t != t:
            weights = self._expression(t)
            self._cache_d = expression_displacement(self.face, dict(weights))
            self._cache_t = t
        return self._cache_d

    def points_at(self, points: SurfacePoints, t: float) -> np.ndarray:
        """(K, 3) float64: camera-frame positions (mm) of surface points (markers) at time ``t``."""
        return _apply(self.pose_at(t), points.positions(self.object_vertices_at(t), self.face.faces))

    def landmarks_at(self, t: float) -> dict[int, np.ndarray]:
        """iBUG-68 landmarks (1-based) in the camera frame (mm) at time ``t``."""
        pos = self.points_at(self.face.landmark_points, t)
        return {k: pos[n] for n, k in enumerate(self.face.landmark_ids)}


def face_scene(identity: FaceIdentity | None = None, pose=None, expression=None,
               resolution_mm: float = 1.0, face: FaceMesh | None = None) -> FaceScene:
    """A face in front of the rig.

    Parameters
    ----------
    identity : FaceIdentity or None (the average face); ignored when ``face`` is given.
    pose : (4, 4) head -> camera transform, a callable t -> (4, 4), or None for
        :func:`head_pose` ``()``: frontal, nose tip at (0, 0, 800) mm.
    expression : dict of expression weights (see
        :func:`rig.sim.face.expression_displacement`), a callable t -> dict, or None.
    resolution_mm : grid spacing of the face mesh, mm.
    face : a prebuilt FaceMesh (saves building it again).
    """
    if face is None:
        face = face_mesh(identity, resolution_mm)
    elif not isinstance(face, FaceMesh):
        raise TypeError(f"face: expected a FaceMesh or None, got {type(face).__name__}")
    if pose is None:
        pose = head_pose(head_center=face.head_center)
    if not callable(pose):
        pose = _as_transform(pose, "pose")
    if expression is not None and not callable(expression) and not isinstance(expression, Mapping):
        raise TypeError(f"expression: expected a dict of weights, a callable t -> dict, or None, "
                        f"got {type(expression).__name__}")
    return FaceScene(face, pose, expression)
