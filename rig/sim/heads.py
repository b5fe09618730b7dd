"""Real heads for the simulator: a morphable model built from scans of real people.

The model is a file of the ICT-FaceKit layout (``ict_head.npz``: a neutral
head, identity modes and expression shapes on one topology, with the iBUG-68
landmark vertices; see ``shared/data/ict-facekit/README.md``). It is test
data: facetrack does not ship it, and nothing in the tracker is built from it.
A head is ``neutral + sum_i a_i identity_i + sum_j w_j expression_j``: its
proportions, asymmetries and fine shape are those of real faces, with ears,
neck and the back of the head.

The scan topology is open at the eyes, between the lips and at the bottom of
the neck. :class:`HeadModel` closes each opening with a cap that follows the
deformed rim: a slightly bulging eyeball (a light sclera round a dark iris)
and a dark mouth cavity 20 mm deep, so an open mouth shows what a real one
does. The neck's bottom gets a flat cap.

Head frame
----------
The same as :mod:`rig.sim.face`'s: millimetres, ``x`` to the right in the
image of a frontal camera (the subject's left), ``y`` down, ``z`` away from the
camera, the origin at the neutral nose tip (iBUG 31). The model file's axes
(``y`` up, ``z`` out of the face) are turned by 180 degrees about ``x``.

Regions
-------
Each vertex belongs to one region (:data:`REGIONS`): ``face`` (forehead to
chin, ear to ear: the model's face vertices above the jaw line), ``neck``
(below the jaw line, front and sides), ``ears``, ``scalp`` (the back and top of
the head), and the caps ``eyes`` and ``mouth``.

References
----------
.. [1] Li, Bladin, Zhao, Chinara, Yeo, Xiao, Ghosh, Lu, Wang, Roy, Yi, Fyffe,
   Debevec, "Learning Formation of Physically-Based Face Attributes", CVPR 2020
   (the ICT-FaceKit model).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.path import Path as _Polygon

from rig.sim.surface_points import SurfacePoints
from rig.sim.scenes import Mesh, MeshScene, head_pose

__all__ = ["REGIONS", "HeadModel", "Head", "HeadPlacement", "load_head_model", "random_placement"]

REGIONS = ("face", "neck", "ears", "scalp", "eyes", "mouth")

#: Depth of the mouth cavity behind the lips, mm, and the eyeball's bulge in front of the lid rims, mm
_MOUTH_DEPTH_MM = 20.0
_EYE_BULGE_MM = 2.0
#: Rings of each cap between its rim and its centre
_CAP_RINGS = 4


@dataclass(frozen=True)
class _Cap:
    """A cap closing one rim loop: its new vertices are fixed blends of the rim and its centroid,
    pushed along the head frame's ``z`` by ``depth * profile``."""

    region: str
    rim: np.ndarray  # (n,) vertex indices of the loop, in order
    blend: np.ndarray  # (m,) weight of the rim vertex (1 - weight: the centroid) of each new vertex
    rim_of: np.ndarray  # (m,) position in ``rim`` of each new vertex (-1: the centre)
    profile: np.ndarray  # (m,) 0 at the rim, 1 at the centre
    depth: float
    faces: np.ndarray  # (f, 3) triangles over the model's vertices and the cap's (offset by ``first``)
    first: int  # index of the cap's first new vertex in the closed mesh


@dataclass(frozen=True)
class Head:
    """One head of the model (head frame, see the module docstring).

    Attributes
    ----------
    vertices : (V, 3) float64, mm, the closed mesh (the model's vertices, then the caps')
    faces : (F, 3) int32, triangles with normals out of the skin
    albedo : (V,) float64 in [0, 1]
    region : (V,) int8, index into :data:`REGIONS` of each vertex
    landmark_ids : tuple of int, iBUG-68 numbers 1..68
    landmark_points : SurfacePoints, the landmarks on the mesh
    head_center : (3,) float64, mm, a point between the ears about which the head turns
    """

    vertices: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray
    region: np.ndarray
    landmark_ids: tuple
    landmark_points: SurfacePoints
    head_center: np.ndarray

    def region_mask(self, name: str) -> np.ndarray:
        """(V,) bool, the vertices of region ``name``."""
        if name not in REGIONS:
            raise ValueError(f"name: expected one of {REGIONS}, got {name!r}")
        return self.region == REGIONS.index(name)

    def landmark_array(self, vertices: np.ndarray | None = None) -> np.ndarray:
        """(68, 3) float64: landmarks 1..68 on ``vertices`` (default: this head's)."""
        v = self.vertices if vertices is None else vertices
        return self.landmark_points.positions(v, self.faces)

    def mesh(self) -> Mesh:
        return Mesh(self.vertices, self.faces, self.albedo)


@dataclass(frozen=True)
class HeadPlacement:
    """Where a head is in front of the rig: angles in degrees, distance of the nose tip, mm."""

    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    distance_mm: float
    offset_mm: tuple[float, float] = (0.0, 0.0)

    def transform(self, head_center: np.ndarray) -> np.ndarray:
        """(4, 4) head -> camera transform (:func:`rig.sim.scenes.head_pose`)."""
        return head_pose(self.yaw_deg, self.pitch_deg, self.roll_deg,
                         translation_mm=(self.offset_mm[0], self.offset_mm[1], 0.0),
                         distance_mm=self.distance_mm, head_center=head_center)


def random_placement(rng, yaw_deg: float = 30.0, pitch_deg: float = 15.0, roll_deg: float = 10.0,
                     distance_mm: tuple[float, float] = (450.0, 800.0), offset_mm: float = 0.0) -> HeadPlacement:
    """A placement drawn uniformly within +-the angles, the distance range and +-``offset_mm`` across."""
    rng = np.random.default_rng(rng)
    return HeadPlacement(float(rng.uniform(-yaw_deg, yaw_deg)), float(rng.uniform(-pitch_deg, pitch_deg)),
                         float(rng.uniform(-roll_deg, roll_deg)), float(rng.uniform(*distance_mm)),
                         (float(rng.uniform(-offset_mm, offset_mm)), float(rng.uniform(-offset_mm, offset_mm))))


class HeadModel:
    """A morphable head of the ICT-FaceKit layout, with its openings closed.

    Parameters
    ----------
    path : path of the ``.npz`` file (keys ``neutral``, ``triangles``, ``identity``, ``expression``,
        ``expression_names``, ``ibug68``, ``face_vertices``)

    Raises
    ------
    ValueError
        A file that lacks a key or whose arrays don't fit together (the message names it).
    """

    def __init__(self, path: str | Path):
        path = Path(path)
        try:
            data = np.load(path)
        except (OSError, ValueError) as exc:
            raise ValueError(f"path: {path} is not a readable .npz head model: {exc}") from exc
        with data:
            missing = [k for k in ("neutral", "triangles", "identity", "expression", "expression_names", "ibug68",
                                   "face_vertices") if k not in data]
            if missing:
                raise ValueError(f"path: {path} lacks {', '.join(missing)}")
            flip = np.array([1.0, -1.0, -1.0])
            neutral = data["neutral"].astype(np.float64) * flip
            self.identity = data["identity"].astype(np.float32) * flip.astype(np.float32)
            self.expression = data["expression"].astype(np.float32) * flip.astype(np.float32)
            self.expression_names = tuple(str(n) for n in data["expression_names"])
            self.triangles = data["triangles"].astype(np.int32)
            self.ibug68 = data["ibug68"].astype(np.int64)
            self.n_face = int(data["face_vertices"])
        n = len(neutral)
        if self.identity.shape[1:] != (n, 3) or self.expression.shape[1:] != (n, 3):
            raise ValueError(f"path: {path}: identity {self.identity.shape} and expression {self.expression.shape} "
                             f"modes don't match the {n} vertices of the neutral head")
        if len(self.expression_names) != len(self.expression) or self.ibug68.shape != (68,):
            raise ValueError(f"path: {path}: {len(self.expression_names)} expression names for "
                             f"{len(self.expression)} shapes, {self.ibug68.shape} landmark indices (expected 68)")
        self.origin = neutral[self.ibug68[30]].copy()  # the nose tip
        self.neutral = neutral - self.origin
        self.n_vertices = n
        self._caps = self._close_openings()
        self._region = self._regions()

    # ---- topology, once

    def _rim_loops(self) -> list[np.ndarray]:
        tri = self.triangles
        edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        key = np.sort(edges, axis=1)
        _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        boundary = edges[counts[inverse.reshape(-1)] == 1]  # directed as in their one triangle
        nxt = {int(a): int(b) for a, b in boundary}
        loops, seen = [], set()
        for start in nxt:
            if start in seen:
                continue
            loop, v = [], start
            while v not in seen:
                seen.add(v)
                loop.append(v)
                v = nxt[v]
            loops.append(np.array(loop, np.int64))
        return loops

    def _close_openings(self) -> list[_Cap]:
        caps, first = [], self.n_vertices
        v = self.neutral
        for rim in self._rim_loops():
            c = v[rim].mean(axis=0)
            if c[1] > 120.0:  # below the chin by far: the neck's bottom, a flat cap
                region, depth = "neck", 0.0
            elif abs(c[0]) > 15.0:
                region, depth = "eyes", -_EYE_BULGE_MM
            else:
                region, depth = "mouth", _MOUTH_DEPTH_MM
            caps.append(self._cap(rim, region, depth, first))
            first += len(caps[-1].blend)
        return caps

    @staticmethod
    def _cap(rim: np.ndarray, region: str, depth: float, first: int) -> _Cap:
        n = len(rim)
        rings = _CAP_RINGS
        blend, rim_of, profile = [], [], []
        for r in range(1, rings):
            t = r / rings
            blend += [1.0 - t] * n
            rim_of += list(range(n))
            profile += [1.0 - (1.0 - t) ** 2] * n
        blend.append(0.0)
        rim_of.append(-1)
        profile.append(1.0)
        centre = first + (rings - 1) * n

        def ring(r: int, i: int) -> int:  # vertex i of ring r (0: the rim itself)
            i %= n
            return int(rim[i]) if r == 0 else first + (r - 1) * n + i

        faces = []
        # the rim's boundary edges run a -> b in their triangle, so the cap's triangles run b -> a
        for r in range(rings - 1):
            for i in range(n):
                a0, b0, a1, b1 = ring(r, i), ring(r, i + 1), ring(r + 1, i), ring(r + 1, i + 1)
                faces += [(b0, a0, a1), (b0, a1, b1)]
        for i in range(n):
            faces.append((ring(rings - 1, i + 1), ring(rings - 1, i), centre))
        return _Cap(region=region, rim=rim, blend=np.array(blend), rim_of=np.array(rim_of, np.int64),
                    profile=np.array(profile), depth=depth, faces=np.array(faces, np.int32), first=first)

    def _regions(self) -> np.ndarray:
        """(V,) int8 region of each of the model's own vertices, from the neutral head (the scalp's
        hairline is drawn per head, :meth:`head`)."""
        v = self.neutral
        lm = v[self.ibug68]
        jaw = lm[:17]  # the jaw contour, iBUG 1..17, from the right ear round the chin to the left
        far = 400.0
        outline = np.vstack([[(-far, jaw[0, 1]), (-far, -far), (far, -far), (far, jaw[16, 1])], jaw[::-1, :2]])
        above_jaw = _Polygon(outline).contains_points(v[:, :2], radius=-2.0)
        face = np.zeros(len(v), bool)
        face[:self.n_face] = True
        ears = face & (np.abs(v[:, 0]) > 66.0) & (v[:, 2] > 105.0) & (v[:, 1] > jaw[[0, 16], 1].mean() - 20.0) \
            & (v[:, 1] < jaw[[0, 16], 1].mean() + 70.0)
        region = np.full(len(v), REGIONS.index("scalp"), np.int8)
        region[face & above_jaw] = REGIONS.index("face")
        region[~above_jaw & (face | (v[:, 1] > jaw[[0, 16], 1].mean()))] = REGIONS.index("neck")
        region[ears] = REGIONS.index("ears")
        return region

    # ---- heads

    def random_identity(self, rng, n_modes: int = 12, sigma: float = 0.8) -> np.ndarray:
        """(n_identity,) weights: N(0, sigma) on the first ``n_modes`` identity modes, 0 on the rest."""
        rng = np.random.default_rng(rng)
        a = np.zeros(len(self.identity))
        k = min(int(n_modes), len(a))
        a[:k] = rng.normal(0.0, sigma, k)
        return a

    def shape(self, identity=None, expression: Mapping[str, float] | None = None) -> np.ndarray:
        """(n_vertices, 3) float64, mm, head frame: the model's vertices for these weights.

        Parameters
        ----------
        identity : (n_identity,) weights or None (the neutral identity)
        expression : dict expression name -> weight in [0, 1] (names from ``expression_names``), or None
        """
        v = self.neutral.copy()
        if identity is not None:
            a = np.asarray(identity, dtype=np.float32).reshape(-1)
            if a.shape != (len(self.identity),) or not np.all(np.isfinite(a)):
                raise ValueError(f"identity: expected {len(self.identity)} finite weights, got shape {a.shape}")
            v += np.tensordot(a, self.identity, axes=1)
        for name, w in (expression or {}).items():
            if name not in self.expression_names:
                raise ValueError(f"expression: unknown shape {name!r}; the model has {', '.join(self.expression_names)}")
            if not (isinstance(w, (int, float)) and 0.0 <= w <= 1.0):
                raise ValueError(f"expression[{name!r}]: expected a weight in [0, 1], got {w!r}")
            if w:
                v += float(w) * self.expression[self.expression_names.index(name)]
        return v

    def close(self, shape: np.ndarray) -> np.ndarray:
        """(V, 3) float64: ``shape`` (the model's vertices) with the caps' vertices appended."""
        parts = [shape]
        for cap in self._caps:
            rim = shape[cap.rim]
            centroid = rim.mean(axis=0)
            at = np.where(cap.rim_of >= 0, cap.rim_of, 0)
            pts = cap.blend[:, None] * rim[at] + (1.0 - cap.blend[:, None]) * centroid
            pts[:, 2] += cap.depth * cap.profile
            parts.append(pts)
        return np.concatenate(parts)

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) int32, the closed mesh's triangles."""
        return np.concatenate([self.triangles] + [c.faces for c in self._caps]).astype(np.int32)

    def regions(self) -> np.ndarray:
        """(V,) int8, :data:`REGIONS` index of each vertex of the closed mesh."""
        parts = [self._region]
        for cap in self._caps:
            parts.append(np.full(len(cap.blend), REGIONS.index(cap.region), np.int8))
        return np.concatenate(parts)

    def head(self, identity=None, expression: Mapping[str, float] | None = None, rng=None,
             skin_tone: float | None = None, hairline_mm: float | None = None, bald: bool | None = None) -> Head:
        """A closed head with its albedo.

        Parameters
        ----------
        identity, expression : as for :meth:`shape`
        rng : seed or Generator of what is not given: the skin tone, the hairline, baldness, the hair's
            colour and the skin's blotches
        skin_tone : float in (0, 1], the skin's mean albedo (default: drawn in [0.15, 0.7])
        hairline_mm : float, height of the hairline above the brows, mm (default: drawn in [45, 75]); the
            skin above it is the scalp
        bald : bool, the scalp is skin, not hair (default: one head in five)
        """
        rng = np.random.default_rng(rng)
        vertices = self.close(self.shape(identity, expression))
        faces = self.faces
        region = self.regions()
        hairline = float(rng.uniform(45.0, 75.0)) if hairline_mm is None else float(hairline_mm)
        bald = bool(rng.random() < 0.2) if bald is None else bool(bald)
        brow_y = self.neutral[self.ibug68[17:27], 1].mean()
        region[(region == REGIONS.index("face")) & (self.close(self.neutral)[:, 1] < brow_y - hairline)] = \
            REGIONS.index("scalp")
        albedo = self.albedo(vertices, region, rng, skin_tone, bald)
        landmarks = _vertex_points(self.ibug68, faces)
        nose = vertices[self.ibug68[30]]
        head_center = np.array([0.0, nose[1] - 30.0, nose[2] + 100.0])  # between the ears, behind the eyes
        for arr in (vertices, faces, albedo, region, head_center):
            arr.setflags(write=False)
        return Head(vertices=vertices, faces=faces, albedo=albedo, region=region,
                    landmark_ids=tuple(range(1, 69)), landmark_points=landmarks, head_center=head_center)

    def albedo(self, vertices: np.ndarray, region: np.ndarray, rng=None, skin_tone: float | None = None,
               bald: bool = False) -> np.ndarray:
        """(V,) float64 in [0, 1]: skin of a random tone with smooth blotches and fine mottling, darker
        lips and brows, hair (dark or light) on the scalp, eyes and a dark mouth cavity.

        The skin's mean albedo (``skin_tone``) is drawn in [0.15, 0.7]: from dark to pale skin."""
        rng = np.random.default_rng(rng)
        tone = float(rng.uniform(0.15, 0.7)) if skin_tone is None else float(skin_tone)
        if not 0.0 < tone <= 1.0:
            raise ValueError(f"skin_tone: expected a mean albedo in (0, 1], got {tone}")
        variation = 1.0 + _smooth_field(vertices, rng, 0.08, 40.0) + _smooth_field(vertices, rng, 0.04, 6.0)
        a = tone * variation
        lm = vertices[self.ibug68]
        lips = _near_polyline(vertices, lm[48:60], closed=True, width=4.0)
        a *= 1.0 - 0.25 * lips
        for brow in (lm[17:22], lm[22:27]):
            a *= 1.0 - 0.55 * _near_polyline(vertices, brow, closed=False, width=4.0, shift_y=-2.0)
        scalp = region == REGIONS.index("scalp")
        hair = float(rng.choice([0.06, 0.12, 0.35]))  # dark, brown or fair hair
        if not bald:
            a[scalp] = hair * (1.0 + _smooth_field(vertices[scalp], rng, 0.15, 3.0))
        eyes = region == REGIONS.index("eyes")
        if eyes.any():
            iris = _iris(vertices, eyes, self._caps)
            a[eyes] = np.where(iris, 0.12, 0.55)
        a[region == REGIONS.index("mouth")] = 0.06
        return np.clip(a, 0.0, 1.0)

    def scene(self, head: Head, placement: HeadPlacement) -> MeshScene:
        """The head, fixed, at ``placement`` in front of the rig."""
        return MeshScene(head.mesh(), pose=placement.transform(head.head_center))


def load_head_model(path: str | Path) -> HeadModel:
    """:class:`HeadModel` of the file at ``path``."""
    return HeadModel(path)


# --------------------------------------------------------------------------- helpers


def _vertex_points(vertex_ids: np.ndarray, faces: np.ndarray) -> SurfacePoints:
    """SurfacePoints sitting exactly on the given vertices (a triangle holding each, weight 1 there)."""
    tri = np.empty(len(vertex_ids), np.int64)
    bary = np.zeros((len(vertex_ids), 3))
    for n, v in enumerate(vertex_ids):
        rows, cols = np.nonzero(faces == v)
        tri[n] = rows[0]
        bary[n, cols[0]] = 1.0
    return SurfacePoints(tri, bary)


def _smooth_field(points: np.ndarray, rng, amplitude: float, scale_mm: float, n_waves: int = 12) -> np.ndarray:
    """A smooth random field on ``points`` (sum of random plane waves of wavelength about ``scale_mm``),
    zero-mean with standard deviation ``amplitude``."""
    directions = rng.normal(size=(n_waves, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    k = 2 * math.pi / (scale_mm * rng.uniform(0.7, 1.4, n_waves))
    phase = rng.uniform(0, 2 * math.pi, n_waves)
    f = np.cos(points @ (directions * k[:, None]).T + phase).sum(axis=1)
    return amplitude * f / math.sqrt(n_waves / 2)


def _near_polyline(points: np.ndarray, line: np.ndarray, closed: bool, width: float, shift_y: float = 0.0):
    """(V,) in [0, 1]: 1 within ``width`` mm (frontal x, y distance) of the polyline, fading over as much."""
    line = line[:, :2] + np.array([0.0, shift_y])
    if closed:
        line = np.vstack([line, line[:1]])
    p = points[:, :2]
    best = np.full(len(p), np.inf)
    for a, b in zip(line[:-1], line[1:]):
        ab = b - a
        t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (a + t[:, None] * ab), axis=1))
    return np.clip(2.0 - best / width, 0.0, 1.0)


def _iris(vertices: np.ndarray, eyes: np.ndarray, caps: list[_Cap]) -> np.ndarray:
    """(n_eye_vertices,) bool: the eye cap vertices within 5.5 mm (frontal) of their eye's centre."""
    out = np.zeros(len(vertices), bool)
    for cap in caps:
        if cap.region != "eyes":
            continue
        idx = np.arange(cap.first, cap.first + len(cap.blend))
        centre = vertices[idx[-1], :2]
        out[idx] = np.linalg.norm(vertices[idx, :2] - centre, axis=1) < 5.5
    return out[eyes]
