"""The global deformable model: intuitive parameters on face regions.

The model point of coarse node ``i`` is ``s_i = T(q; e)_i = e_i + sum_k
d_k(q_k)_i``: the rest shape ``e`` plus one displacement per parameter. Each
parameter acts on a set of regions through a smooth weight ``w_ki``
(region mask diffused over the mesh, times a compact distance falloff around a
landmark anchor) and is one of three kinds:

``translate``  ``d = w q u``, ``u`` a direction in the face frame;
``normal``     ``d = w q n_i``, ``n_i`` the rest normal (cheek puff);
``rotate``     ``d = w (R(a, q)(e_i - c) - (e_i - c))``, a weighted rotation
               by ``q`` radians about axis ``a`` through pivot ``c`` (the jaw
               hinge, the eyelids).

The Jacobian ``J_i = ds_i/dq`` is analytic: ``w u``, ``w n_i`` and
``w (a x R(a, q)(e_i - c))``. The internal elastic energy is
``1/2 sum_k kappa_k q_k^2`` (force ``-kappa q``). The face frame (x from the
right eye to the left, y down towards the mouth, z = x cross y into the face)
comes from the landmarks of the rest shape, so the same parameters apply to
any template with landmarks, the generic face or a lab's own.

The fine mesh is ``subdivision @ s(q) + detail``, except across the mouth line:
there the parameters that act on one lip only (jaw, lower lip, upper lip) get
fine-level weights with a ~2 mm step between the lips (a real face's lips
separate there, which 4.8 mm coarse weights can't follow); see
:meth:`FaceModel.fine_correction` and ``lip_separation_mm`` of
:func:`build_face_model`.

Following Huang et al. 2004 (Sec. 3) and the deformable-model framework of
Metaxas; the 21 default parameters (:data:`DEFAULT_PARAMETERS`) extend the
paper's 17 smile parameters with brows, eyelids, the nose and the jaw's forward glide.

References
----------
X. Huang, S. Zhang, Y. Wang, D. Metaxas, D. Samaras, *A hierarchical framework
for high resolution facial expression tracking*, IEEE CVPR Workshop on
Articulated and Nonrigid Motion, 2004.
D. Metaxas, D. Terzopoulos, *Shape and nonrigid motion estimation through
physics-based synthesis*, IEEE PAMI 15(6), 1993 (the deformable-model framework).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numba
import numpy as np
import scipy.sparse as sp

from tracker.model.mesh import unique_edges, vertex_normals
from tracker.model.template import FaceTemplate, TemplateError

__all__ = [
    "ParameterSpec",
    "DEFAULT_PARAMETERS",
    "FaceModel",
    "ModelEvaluation",
    "SiteCorrection",
    "build_face_model",
    "face_frame",
    "mouth_line_distance",
    "rotation_about_axis",
]

_KINDS = ("translate", "normal", "rotate")


@dataclass(frozen=True)
class ParameterSpec:
    """One intuitive control parameter.

    Attributes
    ----------
    name : str
    kind : {"translate", "normal", "rotate"}
    anchor : tuple of int
        iBUG-68 numbers whose mean rest position (plus ``offset``) is the
        centre of the falloff.
    radius : float, mm
        Support radius of the falloff ``(1 - r^2)^3``.
    regions : tuple of str
        Regions it acts on (empty: everywhere within the radius).
    direction : (3,) face frame
        Translation direction (normalized) or rotation axis.
    offset : (3,) mm, face frame
    pivot : (3,) mm, face frame, rotation centre relative to the falloff centre
    stiffness : float
        Elastic stiffness ``kappa`` (energy ``1/2 kappa q^2``, mm^2 per unit^2).
    lower, upper : float
        Plausible range (mm or radians), used to clip the global solution.
    """

    name: str
    kind: str
    anchor: tuple[int, ...]
    radius: float
    regions: tuple[str, ...] = ()
    direction: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pivot: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stiffness: float = 0.5
    lower: float = -15.0
    upper: float = 15.0


def _mouth(side):
    return ("upper_lip", "lower_lip", f"cheek_{side}", "jaw")


DEFAULT_PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("jaw_open", "rotate", (58, 9), 80.0, ("jaw", "lower_lip"), (1.0, 0.0, 0.0),
                  pivot=(0.0, -62.0, 85.0), stiffness=0.5 * 80.0 ** 2, lower=-0.08, upper=0.45),
    ParameterSpec("jaw_slide", "translate", (58, 9), 80.0, ("jaw", "lower_lip"), (1.0, 0.0, 0.0), lower=-8, upper=8),
    # the mandible glides forward as it opens (the condyles translate on the articular eminence): with the
    # rotation about the hinge alone, the chin would go back as much as down
    ParameterSpec("jaw_protrude", "translate", (58, 9), 80.0, ("jaw", "lower_lip"), (0.0, 0.0, -1.0),
                  stiffness=2.0, lower=-8, upper=8),
    ParameterSpec("mouth_corner_raise_right", "translate", (49,), 34.0, _mouth("right"), (0.0, -1.0, 0.35)),
    ParameterSpec("mouth_corner_raise_left", "translate", (55,), 34.0, _mouth("left"), (0.0, -1.0, 0.35)),
    ParameterSpec("mouth_corner_stretch_right", "translate", (49,), 34.0, _mouth("right"), (-1.0, 0.0, 0.3)),
    ParameterSpec("mouth_corner_stretch_left", "translate", (55,), 34.0, _mouth("left"), (1.0, 0.0, 0.3)),
    ParameterSpec("upper_lip_raise", "translate", (52,), 20.0, ("upper_lip",), (0.0, -1.0, -0.2)),
    ParameterSpec("lower_lip_depress", "translate", (58,), 20.0, ("lower_lip",), (0.0, 1.0, -0.1)),
    ParameterSpec("lip_protrude", "translate", (52, 58), 28.0, ("upper_lip", "lower_lip"), (0.0, 0.0, -1.0)),
    ParameterSpec("cheek_raise_right", "translate", (42, 49), 30.0, ("cheek_right",), (0.0, -1.0, -0.3),
                  offset=(-6.0, 0.0, 0.0)),
    ParameterSpec("cheek_raise_left", "translate", (47, 55), 30.0, ("cheek_left",), (0.0, -1.0, -0.3),
                  offset=(6.0, 0.0, 0.0)),
    ParameterSpec("cheek_puff_right", "normal", (42, 49), 28.0, ("cheek_right",), offset=(-6.0, 0.0, 0.0),
                  lower=-8, upper=8),
    ParameterSpec("cheek_puff_left", "normal", (47, 55), 28.0, ("cheek_left",), offset=(6.0, 0.0, 0.0),
                  lower=-8, upper=8),
    ParameterSpec("brow_raise_right", "translate", (18, 19, 20, 21, 22), 32.0, ("brow_right", "forehead"),
                  (0.0, -1.0, 0.0)),
    ParameterSpec("brow_raise_left", "translate", (23, 24, 25, 26, 27), 32.0, ("brow_left", "forehead"),
                  (0.0, -1.0, 0.0)),
    ParameterSpec("brow_lower", "translate", (22, 23), 22.0, ("brow_right", "brow_left", "nose", "forehead"),
                  (0.0, 1.0, 0.0)),
    ParameterSpec("eyelid_close_right", "rotate", (38, 39, 41, 42), 18.0, ("eyelid_right",), (1.0, 0.0, 0.0),
                  pivot=(0.0, 0.0, 12.0), stiffness=0.5 * 12.0 ** 2, lower=-0.3, upper=0.7),
    ParameterSpec("eyelid_close_left", "rotate", (44, 45, 47, 48), 18.0, ("eyelid_left",), (1.0, 0.0, 0.0),
                  pivot=(0.0, 0.0, 12.0), stiffness=0.5 * 12.0 ** 2, lower=-0.3, upper=0.7),
    ParameterSpec("nose_wrinkle", "translate", (32, 36), 14.0, ("nose",), (0.0, -1.0, 0.0), lower=-6, upper=6),
    ParameterSpec("upper_lip_protrude", "translate", (52,), 18.0, ("upper_lip",), (0.0, 0.0, -1.0), lower=-8, upper=8),
)


def rotation_about_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about the ``axis`` (normalized here; Rodrigues,
    ``R = cos I + sin [a]x + (1 - cos) a a^T``)."""
    x, y, z = (float(v) for v in np.asarray(axis, dtype=np.float64).reshape(3))
    n = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / n, y / n, z / n
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    # scalar arithmetic: the global stage builds these dozens of times a frame, and NumPy's per-call
    # overhead on 3x3 arrays is far more than the arithmetic
    return np.array([[c + t * x * x, t * x * y - s * z, t * x * z + s * y],
                     [t * x * y + s * z, c + t * y * y, t * y * z - s * x],
                     [t * x * z - s * y, t * y * z + s * x, c + t * z * z]])


def face_frame(points: dict[int, np.ndarray]) -> np.ndarray:
    """(3, 3) face frame from landmark positions; columns x (right eye -> left eye), y (down), z (into the face).

    Needs iBUG 37, 40, 43, 46 (eye corners) and 49, 55 (mouth corners).
    """
    need = (37, 40, 43, 46, 49, 55)
    missing = [n for n in need if n not in points]
    if missing:
        raise TemplateError(f"landmarks: the face frame needs iBUG landmarks {list(need)}, missing {missing}")
    right_eye = 0.5 * (points[37] + points[40])
    left_eye = 0.5 * (points[43] + points[46])
    ex = left_eye - right_eye
    ex = ex / np.linalg.norm(ex)
    down = 0.5 * (points[49] + points[55]) - 0.5 * (right_eye + left_eye)
    ey = down - (down @ ex) * ex
    ey = ey / np.linalg.norm(ey)
    ez = np.cross(ex, ey)
    return np.stack([ex, ey, ez], axis=1)


@numba.njit(inline="always", cache=True)
def _pivot_rotation(x0, x1, x2, pivots, rotations, k, a0, a1, a2):
    """Point ``x`` rotated by ``rotations[k]`` about ``pivots[k]``: its displacement ``o - r`` and the
    rotation's velocity there ``a x o`` per unit angle (``r = x - pivot``, ``o = R r``, ``a`` the axis)."""
    r0 = x0 - pivots[k, 0]
    r1 = x1 - pivots[k, 1]
    r2 = x2 - pivots[k, 2]
    o0 = r0 * rotations[k, 0, 0] + r1 * rotations[k, 0, 1] + r2 * rotations[k, 0, 2]
    o1 = r0 * rotations[k, 1, 0] + r1 * rotations[k, 1, 1] + r2 * rotations[k, 1, 2]
    o2 = r0 * rotations[k, 2, 0] + r1 * rotations[k, 2, 1] + r2 * rotations[k, 2, 2]
    return o0 - r0, o1 - r1, o2 - r2, a1 * o2 - a2 * o1, a2 * o0 - a0 * o2, a0 * o1 - a1 * o0


@numba.njit(cache=True, nogil=True)
def _evaluate_kernel(rest, q, weights, directions, pivots, rotate, rotations, active, offsets, with_jacobian, s, jac):
    """:meth:`FaceModel.evaluate` into ``s`` (the rest shape on entry) and ``jac`` (zero on entry): parameter
    ``k`` moves the nodes ``active[offsets[k]:offsets[k + 1]]``, along its direction (translate, normal) or
    by ``rotations[k]`` about its pivot (rotate)."""
    for k in range(q.shape[0]):
        qk = q[k]
        for m in range(offsets[k], offsets[k + 1]):
            i = active[m]
            w = weights[k, i]
            if rotate[k]:
                d0, d1, d2, v0, v1, v2 = _pivot_rotation(rest[i, 0], rest[i, 1], rest[i, 2], pivots, rotations, k,
                                                         directions[k, 0, 0], directions[k, 0, 1], directions[k, 0, 2])
                s[i, 0] += w * d0
                s[i, 1] += w * d1
                s[i, 2] += w * d2
                c0 = w * v0
                c1 = w * v1
                c2 = w * v2
            else:
                c0 = w * directions[k, i, 0]
                c1 = w * directions[k, i, 1]
                c2 = w * directions[k, i, 2]
                s[i, 0] += qk * c0
                s[i, 1] += qk * c1
                s[i, 2] += qk * c2
            if with_jacobian:
                jac[i, 0, k] = c0
                jac[i, 1, k] = c1
                jac[i, 2, k] = c2


@numba.njit(cache=True, nogil=True)
def _site_correction_kernel(n_sites, n_parameters, ks, offsets, rows, delta, points, rotate, axes, pivots, rotations,
                            q):
    """:meth:`FaceModel.site_correction` of the overrides flattened: override ``o`` is parameter ``ks[o]`` on
    the fine rows ``rows[offsets[o]:offsets[o + 1]]`` (ascending) with weight changes ``delta`` and rest points
    ``points`` there. Returns the touched sites (ascending), the correction and its Jacobian."""
    slot = np.full(n_sites, -1, np.int64)
    for o in range(ks.shape[0]):
        for m in range(offsets[o], offsets[o + 1]):
            if rows[m] >= n_sites:
                break
            slot[rows[m]] = 0
    n_touched = 0
    for r in range(n_sites):
        if slot[r] == 0:
            n_touched += 1
    touched = np.empty(n_touched, np.int64)
    n_touched = 0
    for r in range(n_sites):
        if slot[r] == 0:
            slot[r] = n_touched
            touched[n_touched] = r
            n_touched += 1
    out = np.zeros((n_touched, 3))
    jac = np.zeros((n_touched, 3, n_parameters))
    for o in range(ks.shape[0]):
        k = ks[o]
        a0, a1, a2 = axes[k, 0], axes[k, 1], axes[k, 2]
        for m in range(offsets[o], offsets[o + 1]):
            if rows[m] >= n_sites:
                break
            at = slot[rows[m]]
            dl = delta[m]
            if rotate[k]:
                d0, d1, d2, v0, v1, v2 = _pivot_rotation(points[m, 0], points[m, 1], points[m, 2], pivots, rotations,
                                                         k, a0, a1, a2)
                out[at, 0] += dl * d0
                out[at, 1] += dl * d1
                out[at, 2] += dl * d2
                jac[at, 0, k] += dl * v0
                jac[at, 1, k] += dl * v1
                jac[at, 2, k] += dl * v2
            else:
                out[at, 0] += dl * (q[k] * a0)
                out[at, 1] += dl * (q[k] * a1)
                out[at, 2] += dl * (q[k] * a2)
                jac[at, 0, k] += dl * a0
                jac[at, 1, k] += dl * a1
                jac[at, 2, k] += dl * a2
    return touched, out, jac


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


class _KernelArrays(NamedTuple):
    """:class:`FaceModel`'s arrays as the evaluation kernels take them: the rest shape, weights, directions,
    pivots and rotate flags; the nodes each parameter moves (``active[offsets[k]:offsets[k + 1]]``); the
    fine-level overrides flattened (parameter, fine rows, weight change and rest points per override, rows
    of override ``o`` at ``override_offsets[o]:override_offsets[o + 1]``); each parameter's unit axis or
    direction."""

    rest: np.ndarray
    weights: np.ndarray
    directions: np.ndarray
    pivots: np.ndarray
    rotate: np.ndarray
    active: np.ndarray
    offsets: np.ndarray
    override_parameters: np.ndarray
    override_offsets: np.ndarray
    override_rows: np.ndarray
    override_delta: np.ndarray
    override_points: np.ndarray
    axes: np.ndarray


@dataclass(frozen=True)
class ModelEvaluation:
    """The model at one parameter vector.

    Attributes
    ----------
    vertices : (Nc, 3) float64, mm, model frame: ``s = T(q; e)``
    jacobian : (Nc, 3, P) float64: ``ds_i / dq``
    """

    vertices: np.ndarray
    jacobian: np.ndarray


@dataclass(frozen=True)
class SiteCorrection:
    """The fine-level weights' correction at some sites (:meth:`FaceModel.site_correction`).

    Attributes
    ----------
    index : (M,) int64, the sites it touches (fine vertex numbers, ascending)
    correction : (M, 3) float64, mm
    jacobian : (M, 3, P) float64, its derivative by the parameters
    """

    index: np.ndarray
    correction: np.ndarray
    jacobian: np.ndarray


@dataclass(frozen=True, eq=False)
class FaceModel:
    """The deformable face model on a template with a rest shape.

    Attributes
    ----------
    template : FaceTemplate
    rest : (Nc, 3) float64, mm: coarse rest shape ``e`` (model frame)
    detail : (Nf, 3) float64, mm: fine-mesh offsets, so that the fine rest
        shape is ``subdivision @ rest + detail`` (zero for the generic face;
        the subject's fine detail after the first frame)
    parameters : tuple of ParameterSpec
    weights : (P, Nc) float64 in [0, 1]
    frame : (3, 3) face frame (columns x, y, z) in the model frame
    """

    template: FaceTemplate
    rest: np.ndarray
    detail: np.ndarray
    parameters: tuple[ParameterSpec, ...]
    weights: np.ndarray
    frame: np.ndarray
    _directions: np.ndarray = field(repr=False)  # (P, Nc, 3): translate/normal directions, rotate axis
    _pivots: np.ndarray = field(repr=False)  # (P, 3)
    _kinds: np.ndarray = field(repr=False)  # (P,) index into _KINDS
    _active: tuple = field(repr=False)  # per parameter: indices of nodes with w > 0
    #: per overridden parameter (see :func:`lip_separation_weights`): (k, fine rows, weight change, fine rest rows)
    _fine_override: tuple = field(default=(), repr=False)

    @property
    def n_parameters(self) -> int:
        return len(self.parameters)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @cached_property
    def stiffness(self) -> np.ndarray:
        """(P,) elastic stiffness kappa (read-only)."""
        return _read_only(np.array([p.stiffness for p in self.parameters], dtype=np.float64))

    @cached_property
    def lower(self) -> np.ndarray:
        """(P,) lower bounds of q (read-only)."""
        return _read_only(np.array([p.lower for p in self.parameters], dtype=np.float64))

    @cached_property
    def upper(self) -> np.ndarray:
        """(P,) upper bounds of q (read-only)."""
        return _read_only(np.array([p.upper for p in self.parameters], dtype=np.float64))

    @cached_property
    def _kernel_arrays(self) -> "_KernelArrays":
        """The model's parameters flattened once for the evaluation kernels (the global stage evaluates the
        model a dozen times a frame)."""
        rotate = self._kinds == _KINDS.index("rotate")
        sizes = np.array([len(a) for a in self._active], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        active = np.concatenate(self._active).astype(np.int64) if len(self._active) else np.zeros(0, np.int64)
        overrides = self._fine_override
        if overrides:
            ks = np.array([k for k, _, _, _ in overrides], dtype=np.int64)
            o_offsets = np.concatenate([[0], np.cumsum([len(r) for _, r, _, _ in overrides])]).astype(np.int64)
            rows = np.concatenate([r for _, r, _, _ in overrides]).astype(np.int64)
            delta = np.concatenate([d for _, _, d, _ in overrides]).astype(np.float64)
            points = np.concatenate([p for _, _, _, p in overrides]).astype(np.float64)
        else:
            ks, o_offsets, rows = np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64)
            delta, points = np.zeros(0), np.zeros((0, 3))
        arrays = _KernelArrays(
            rest=np.array(self.rest, dtype=np.float64, order="C"), weights=np.array(self.weights, order="C"),
            directions=np.array(self._directions, order="C"), pivots=np.array(self._pivots, order="C"),
            rotate=rotate, active=active, offsets=offsets, override_parameters=ks, override_offsets=o_offsets,
            override_rows=rows, override_delta=delta, override_points=points,
            axes=np.array(self._directions[:, 0, :], dtype=np.float64, order="C"))
        for a in arrays:
            a.setflags(write=False)
        return arrays

    def _rotations(self, q: np.ndarray, parameters) -> np.ndarray:
        """(P, 3, 3): the rotation of each rotate-kind parameter among ``parameters`` at ``q`` (zero elsewhere)."""
        rotate = self._kernel_arrays.rotate
        rotations = np.zeros((self.n_parameters, 3, 3))
        for k in parameters:
            if rotate[k]:
                rotations[k] = rotation_about_axis(self._directions[k, 0], q[k])
        return rotations

    @property
    def fine_rest(self) -> np.ndarray:
        """(Nf, 3) float64, mm: fine rest shape."""
        return np.asarray(self.template.subdivision @ self.rest) + self.detail

    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.n_parameters,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q: expected {self.n_parameters} finite parameters, got shape {q.shape}")
        return q

    def evaluate(self, q, with_jacobian: bool = True) -> ModelEvaluation:
        """Model points and Jacobian at parameters ``q``.

        Parameters
        ----------
        q : (P,) float
        with_jacobian : bool
            When False, ``jacobian`` is an empty (Nc, 3, 0) array.

        Returns
        -------
        ModelEvaluation
        """
        q = self._check_q(q)
        ka = self._kernel_arrays
        s = ka.rest.copy()
        n_p = self.n_parameters if with_jacobian else 0
        jac = np.zeros((self.rest.shape[0], 3, n_p))
        rotations = self._rotations(q, range(self.n_parameters))
        _evaluate_kernel(ka.rest, q, ka.weights, ka.directions, ka.pivots, ka.rotate, rotations, ka.active, ka.offsets,
                         bool(with_jacobian), s, jac)
        return ModelEvaluation(vertices=s, jacobian=jac)

    def coarse(self, q) -> np.ndarray:
        """(Nc, 3) float64: coarse model vertices at ``q`` (model frame)."""
        return self.evaluate(q, with_jacobian=False).vertices

    def fine(self, q) -> np.ndarray:
        """(Nf, 3) float64: fine model vertices at ``q``, ``subdivision @ s(q) + detail + fine_correction(q)``."""
        return np.asarray(self.template.subdivision @ self.coarse(q)) + self.detail + self.fine_correction(q)

    def site_correction(self, q, n_sites: int) -> SiteCorrection:
        """:meth:`fine_correction` at the first ``n_sites`` fine vertices (the global fit's sites), with its
        Jacobian, on the sites it touches only.

        Returns
        -------
        SiteCorrection
        """
        q = self._check_q(q)
        n_sites = int(n_sites)
        ka = self._kernel_arrays
        rotations = self._rotations(q, ka.override_parameters)
        # the unit axis as rotation_about_axis takes it (translations: their direction, already unit): ka.axes
        touched, out, jac = _site_correction_kernel(n_sites, self.n_parameters, ka.override_parameters,
                                                    ka.override_offsets, ka.override_rows, ka.override_delta,
                                                    ka.override_points, ka.rotate, ka.axes, ka.pivots, rotations, q)
        return SiteCorrection(index=touched, correction=out, jacobian=jac)

    def fine_correction(self, q) -> np.ndarray:
        """(Nf, 3) float64, mm: what the fine-level weights add to the subdivided coarse model at ``q``.

        The parameters that act on one lip only (jaw, lower lip, upper lip) have sharper weights on the
        fine mesh than subdivision gives, across the mouth line (:func:`lip_separation_weights`); this is
        ``sum_k (w_fine_k - S w_k) d_k(q)`` with ``d_k`` the parameter's full-weight displacement at the
        fine rest points (zero everywhere else).
        """
        q = self._check_q(q)
        out = np.zeros((self.template.n_fine, 3))
        for k, rows, delta, points in self._fine_override:
            kind = _KINDS[self._kinds[k]]
            if kind == "translate":
                d = q[k] * np.broadcast_to(self._directions[k, 0], points.shape)
            else:  # rotate (normal-kind parameters are never overridden)
                rel = points - self._pivots[k]
                d = rel @ rotation_about_axis(self._directions[k, 0], q[k]).T - rel
            out[rows] += delta[:, None] * d
        return out

    def with_rest(self, rest: np.ndarray, detail: np.ndarray | None = None) -> "FaceModel":
        """The same parameters rebuilt on a new rest shape (e.g. the subject's, after the first frame)."""
        return build_face_model(self.template, self.parameters, rest=rest, detail=detail)


def _neighbour_average(faces: np.ndarray, n: int) -> sp.csr_matrix:
    edges, _ = unique_edges(faces)
    a = sp.coo_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])),
                      shape=(n, n)).tocsr()
    a = a + sp.identity(n, format="csr")
    deg = np.asarray(a.sum(axis=1)).ravel()
    return sp.diags(1.0 / deg) @ a


#: iBUG inner-lip landmarks along the mouth line: the upper lip's (61 -> 65) and the lower lip's (61 -> 65)
_INNER_UPPER = (61, 62, 63, 64, 65)
_INNER_LOWER = (61, 68, 67, 66, 65)


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def mouth_line_distance(fine: np.ndarray, points: dict[int, np.ndarray], frame: np.ndarray) -> tuple[np.ndarray,
                                                                                                      np.ndarray]:
    """Signed distance of fine points below the mouth line, and how far inside its corners they lie.

    The mouth line is the mean of the upper and lower inner-lip polylines (iBUG 61-65 and 61, 68-65),
    continued to the outer lip corners (the commissures, iBUG 49 and 55, where ``points`` has them: there
    the lips meet), in the face frame's (x, y) plane; beyond its ends it runs on level.

    Parameters
    ----------
    fine : (N, 3) float, mm, model frame
    points : iBUG number -> (3,) position (needs 61-68; 49 and 55 optional)
    frame : (3, 3) face frame (columns x, y down, z)

    Returns
    -------
    below : (N,) float64, mm, face-frame y of a point minus the mouth line's at its x (> 0: lower lip side)
    inside : (N,) float64, mm, face-frame x distance to the nearer end of the line (the outer lip corners
        49 and 55 where given, else the inner-lip corners 61 and 65), positive between them, negative
        beyond them
    """
    up = np.array([points[n] for n in _INNER_UPPER]) @ frame
    lo = np.array([points[n] for n in _INNER_LOWER]) @ frame
    line = 0.5 * (up + lo)
    order = np.argsort(line[:, 0])
    lx, ly = line[order, 0], line[order, 1]
    p = np.asarray(fine, dtype=np.float64) @ frame
    if 49 in points and 55 in points:
        ends = np.array([points[49], points[55]]) @ frame
        ends = ends[np.argsort(ends[:, 0])]
        lx, ly = np.r_[ends[0, 0], lx, ends[1, 0]], np.r_[ends[0, 1], ly, ends[1, 1]]
    below = p[:, 1] - np.interp(p[:, 0], lx, ly)
    inside = np.minimum(p[:, 0] - lx[0], lx[-1] - p[:, 0])
    return below, inside


def build_face_model(template: FaceTemplate, parameters=DEFAULT_PARAMETERS, rest: np.ndarray | None = None,
                     detail: np.ndarray | None = None, mask_smoothing: int = 3,
                     lip_separation_mm: float | None = 1.0, lip_corner_widening: float = 0.8) -> FaceModel:
    """Build the deformable model on a template.

    Parameters
    ----------
    template : FaceTemplate
    parameters : sequence of ParameterSpec
    rest : (Nc, 3) float, mm, optional
        Coarse rest shape; the template's coarse vertices by default.
    detail : (Nf, 3) float, mm, optional
        Fine offsets added after subdivision; zeros by default.
    mask_smoothing : int
        Neighbour-averaging passes that soften the region masks' borders.
    lip_separation_mm : float or None
        Half width (mm) of the step across the mouth line in the fine-level weights of the parameters
        that act on one lip only (jaw and lower lip, or the upper lip): the lips separate there, which
        the coarse weights (4.8 mm nodes, smoothed) and their subdivision can't follow. The line runs
        through the outer lip corners (:func:`mouth_line_distance`); between them, and up to ~10 mm
        beyond them (fading out from 4 mm), within ~10 mm of the line (fading out from 4 mm past the
        step's half width), the fine weights are the step times the parameter's falloff; elsewhere the
        subdivided coarse weights. The model's fine points (:meth:`FaceModel.fine`) and the global
        fit's sites (:meth:`FaceModel.site_correction`) both carry them. None (or a template without
        the inner-lip landmarks 61-68): subdivided coarse weights everywhere.
    lip_corner_widening : float
        Growth of the step's half width beyond the outer lip corners (mm per mm): there the lips have
        joined, and the skin beside the corners stretches over a widening band rather than separating
        (0: the same step as between the corners).

    Returns
    -------
    FaceModel

    Raises
    ------
    TemplateError
        When a parameter's anchor landmark or the face frame's landmarks are
        missing from the template, or a parameter names a region the template
        lacks.
    """
    params = tuple(parameters)
    e, d = _check_model_inputs(template, params, rest, detail, lip_corner_widening)
    fine = np.asarray(template.subdivision @ e) + d
    points = {n: fine[i] for n, i in template.landmarks.items()}
    frame = face_frame(points)
    coarse = _coarse_weights(template, params, e, points, frame, mask_smoothing)
    override = []
    lips = ({"upper_lip", "lower_lip"} <= set(template.region_names)
            and all(n in points for n in (49, 55, *range(61, 69))))
    if lip_separation_mm is not None and lips:
        override = _lip_overrides(template, params, fine, points, frame, coarse.weights, lip_separation_mm,
                                  lip_corner_widening)
    for arr in (*coarse[:4], frame):
        arr.setflags(write=False)
    e = e.copy()
    d = d.copy()
    e.setflags(write=False)
    d.setflags(write=False)
    return FaceModel(template=template, rest=e, detail=d, parameters=params, weights=coarse.weights, frame=frame,
                     _directions=coarse.directions, _pivots=coarse.pivots, _kinds=coarse.kinds,
                     _active=coarse.active, _fine_override=tuple(override))


def _check_model_inputs(template: FaceTemplate, params: tuple[ParameterSpec, ...], rest, detail,
                        lip_corner_widening) -> tuple[np.ndarray, np.ndarray]:
    """The rest shape (Nc, 3) and fine detail (Nf, 3) of :func:`build_face_model`, float64, with its other
    arguments checked."""
    if not (isinstance(lip_corner_widening, (int, float)) and 0.0 <= lip_corner_widening < math.inf):
        raise ValueError(f"lip_corner_widening: expected a finite number >= 0 (mm per mm), "
                         f"got {lip_corner_widening!r}")
    nc, nf = template.n_coarse, template.n_fine
    e = template.coarse_vertices if rest is None else np.asarray(rest, dtype=np.float64)
    if e.shape != (nc, 3) or not np.all(np.isfinite(e)):
        raise ValueError(f"rest: expected finite ({nc}, 3) coarse vertices, got shape {e.shape}")
    d = np.zeros((nf, 3)) if detail is None else np.asarray(detail, dtype=np.float64)
    if d.shape != (nf, 3) or not np.all(np.isfinite(d)):
        raise ValueError(f"detail: expected finite ({nf}, 3) fine offsets, got shape {d.shape}")
    for p in params:
        if p.kind not in _KINDS:
            raise ValueError(f"parameters: {p.name!r} has kind {p.kind!r}, expected one of {_KINDS}")
    needed = sorted({n for p in params for n in p.anchor} | {37, 40, 43, 46, 49, 55})
    missing = [n for n in needed if n not in template.landmarks]
    if missing:
        raise TemplateError(f"template {template.name!r}: the parameters need iBUG landmarks {needed}, "
                            f"missing {missing}")
    return e, d


def _falloff_centre(p: ParameterSpec, points: dict[int, np.ndarray], frame: np.ndarray) -> np.ndarray:
    """(3,) mm, model frame: the mean rest position of the parameter's anchor landmarks plus its offset."""
    return np.mean([points[n] for n in p.anchor], axis=0) + frame @ np.asarray(p.offset, dtype=np.float64)


def _falloff(positions: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """The compact falloff ``(1 - r^2)^3`` of ``r = |x - centre| / radius`` (0 from ``r = 1`` on)."""
    r = np.linalg.norm(positions - centre, axis=1) / radius
    return np.where(r < 1.0, (1.0 - np.minimum(r, 1.0) ** 2) ** 3, 0.0)


class _CoarseWeights(NamedTuple):
    """Per parameter, on the coarse nodes: weights (P, Nc), directions (P, Nc, 3) (unit translation
    direction or rotation axis, or the rest normals), pivots (P, 3) mm, kinds (P,) index into ``_KINDS``, and
    the nodes it moves (weight over 1e-6)."""

    weights: np.ndarray
    directions: np.ndarray
    pivots: np.ndarray
    kinds: np.ndarray
    active: tuple


def _coarse_weights(template: FaceTemplate, params: tuple[ParameterSpec, ...], e: np.ndarray,
                    points: dict[int, np.ndarray], frame: np.ndarray, mask_smoothing: int) -> _CoarseWeights:
    """The parameters' coarse weights (region mask times falloff), directions and pivots on the rest ``e``."""
    nc, n_p = template.n_coarse, len(params)
    normals = vertex_normals(e, template.coarse_faces)
    smooth = _neighbour_average(template.coarse_faces, nc)
    weights = np.zeros((n_p, nc))
    directions = np.zeros((n_p, nc, 3))
    pivots = np.zeros((n_p, 3))
    kinds = np.zeros(n_p, dtype=np.int64)
    active = []
    for k, p in enumerate(params):
        centre = _falloff_centre(p, points, frame)
        weights[k] = _region_mask(template, p, smooth, mask_smoothing) * _falloff(e, centre, p.radius)
        kinds[k] = _KINDS.index(p.kind)
        directions[k] = normals if p.kind == "normal" else _unit_direction(p, frame)
        pivots[k] = centre + frame @ np.asarray(p.pivot, dtype=np.float64)
        active.append(np.flatnonzero(weights[k] > 1e-6))
    return _CoarseWeights(weights, directions, pivots, kinds, tuple(active))


def _region_mask(template: FaceTemplate, p: ParameterSpec, smooth: sp.csr_matrix, mask_smoothing: int) -> np.ndarray:
    """(Nc,) float64: the parameter's regions, their borders softened by ``mask_smoothing`` neighbour-averaging
    passes; ones when it names none or the template has no regions."""
    region_index = {name: i for i, name in enumerate(template.region_names)}
    if not (p.regions and len(template.region_names) > 1):
        return np.ones(template.n_coarse)
    unknown = [g for g in p.regions if g not in region_index]
    if unknown:
        raise TemplateError(f"template {template.name!r}: parameter {p.name!r} acts on regions {unknown} "
                            f"that the template lacks (it has {list(template.region_names)})")
    mask = np.isin(template.region_labels, [region_index[g] for g in p.regions]).astype(np.float64)
    for _ in range(mask_smoothing):
        mask = smooth @ mask
    return mask


def _unit_direction(p: ParameterSpec, frame: np.ndarray) -> np.ndarray:
    """(3,) the parameter's translation direction or rotation axis, model frame, normalized."""
    v = frame @ np.asarray(p.direction, dtype=np.float64)
    norm = np.linalg.norm(v)
    if norm == 0:
        raise ValueError(f"parameters: {p.name!r} needs a non-zero direction")
    return v / norm


def _lip_overrides(template: FaceTemplate, params: tuple[ParameterSpec, ...], fine: np.ndarray,
                   points: dict[int, np.ndarray], frame: np.ndarray, weights: np.ndarray,
                   lip_separation_mm: float, lip_corner_widening: float) -> list:
    """The fine-level weights across the mouth line of the parameters that act on one lip only, as
    ``(k, rows, delta, points)``: parameter ``k``'s weight at the fine vertices ``rows`` differs by
    ``delta`` from its subdivided coarse weight; ``points`` are those vertices' rest positions."""
    below, inside = mouth_line_distance(fine, points, frame)
    # full up to the outer lip corners, where the mouth line ends (the lower lip and the skin below the
    # corners go with the mandible, the upper lip and the skin above them stay, so the corners themselves
    # are on the step too); beyond them the step widens (the skin stretches) and fades into the
    # subdivided weights
    beyond = np.maximum(-inside, 0.0)
    half = lip_separation_mm + lip_corner_widening * beyond
    step = _smoothstep(-half, half, below)
    blend = (1.0 - _smoothstep(4.0, 10.0, beyond)) * (1.0 - _smoothstep(4.0 + half, 10.0 + half, np.abs(below)))
    rows = np.flatnonzero(blend > 0)
    sub = template.subdivision[rows]
    override = []
    for k, p in enumerate(params):
        lower_side = "lower_lip" in p.regions and "upper_lip" not in p.regions
        upper_side = "upper_lip" in p.regions and "lower_lip" not in p.regions
        if p.kind == "normal" or not (lower_side or upper_side):
            continue
        falloff = _falloff(fine[rows], _falloff_centre(p, points, frame), p.radius)
        sharp = (step[rows] if lower_side else 1.0 - step[rows]) * falloff
        subdivided = np.asarray(sub @ weights[k]).ravel()
        delta = blend[rows] * (sharp - subdivided)
        keep = np.abs(delta) > 1e-6
        if keep.any():
            pts = fine[rows[keep]].copy()
            dl = delta[keep].copy()
            for arr in (pts, dl):
                arr.setflags(write=False)
            override.append((k, rows[keep], dl, pts))
    return override
