"""Local registration: a cubic B-spline free-form deformation (Huang et al. 2004, Sec. 4).

A control lattice ``Theta`` of spacing ``h`` deforms space,
``L(Theta; x) = x + sum_j B_j(x) Theta_j`` with ``B_j`` the tensor product of
uniform cubic B-splines. The energy of the paper,

    E(Theta) = sum_i omega_i (Phi_D(L(x_i)))^2
             + alpha * smoothness(Theta)
             + beta  * sum_l |L(x_sl) - x_dl|^2,

has its data term on the scan's distance function ``Phi_D`` sampled in a
narrow band (``|Phi_D| < band``; farther samples and those that fall on the
scan's border or holes drop out), the smoothness term a membrane on the
lattice (``sum |Theta_j - mean of its 6 neighbours|^2``) and the feature term
the landmark correspondences (first frame). ``Phi_D`` near the surface is
evaluated from the k-d tree: the point-to-plane distance to the closest scan
point, ``n . (x - c)``, whose gradient is the scan normal ``n``.

It is minimised by preconditioned gradient descent, coarse to fine: on each
lattice level the descent direction for ``Theta_j`` is the B-spline
approximation of the samples' steepest-descent displacements
``-Phi_D(x_i) n_i`` (and ``x_dl - L(x_sl)`` for the features) with the
normalisation of Lee, Wolberg and Shin's multilevel B-splines, i.e. the
gradient ``dE/dTheta_j`` divided by the diagonal of the Gauss-Newton matrix;
the smoothness term enters that Jacobi step as the neighbour mean. The levels
add up (a multilevel B-spline FFD), each level refining what the coarser ones
left.

References
----------
X. Huang, S. Zhang, Y. Wang, D. Metaxas, D. Samaras, *A hierarchical framework
for high resolution facial expression tracking*, IEEE CVPR Workshop on
Articulated and Nonrigid Motion, 2004 (Sec. 4, the energy above).
X. Huang, N. Paragios, D. Metaxas, *Shape registration in implicit spaces using
information theory and free form deformations*, IEEE PAMI 28(8), 2006 (the
B-spline FFD on distance functions in a narrow band).
D. Rueckert et al., *Nonrigid registration using free-form deformations*, IEEE
TMI 18(8), 1999 (the cubic B-spline FFD).
S. Lee, G. Wolberg, S. Y. Shin, *Scattered data interpolation with multilevel
B-splines*, IEEE TVCG 3(3), 1997 (the descent direction's normalisation, the
multilevel lattice).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from tracker.registration._ffd_kernels import (
    _accumulate_terms,
    _add_rows,
    _bspline_rows,
    _bspline_weights,
    _compact_kernel,
    _counting_order,
    _evaluate,
    _evaluate_compact,
    _largest_move,
    _membrane_step,
    _rows_sum,
    _set_pulls,
    _set_rows_difference,
    _solve_texture_cells,
    _sort_segments,
    _take_weights,
)
from tracker.registration.surface import ScanSurface, closest_points
from tracker.registration.texture import TextureTerm, texture_forces

__all__ = ["ControlLattice", "LatticeWeights", "LocalResult", "TextureResidual", "control_lattice",
           "lattice_weights", "evaluate_ffd", "local_registration", "texture_residual"]


@dataclass(frozen=True)
class ControlLattice:
    """A uniform control lattice.

    Attributes
    ----------
    origin : (3,) float64, mm, position of control point (0, 0, 0)
    spacing : float, mm
    shape : (3,) int, control points along x, y, z
    """

    origin: np.ndarray
    spacing: float
    shape: tuple[int, int, int]


@dataclass(frozen=True)
class LatticeWeights:
    """B-spline weights of points on a lattice: ``base`` (N, 3) int64 first control index, ``weights`` (N, 3, 4)."""

    base: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True)
class LocalResult:
    """Result of :func:`local_registration`.

    Attributes
    ----------
    vertices : (N, 3) float64, mm, the deformed vertices ``L(Theta; x)``
    rms : float, mm, RMS of ``Phi_D`` over the in-band samples
    inlier_fraction : float, samples in the band and off the border
    n_iter : int, gradient steps taken (all levels)
    converged : bool, the last step moved no sample more than the tolerance
    """

    vertices: np.ndarray
    rms: float
    inlier_fraction: float
    n_iter: int
    converged: bool


def control_lattice(lo: np.ndarray, hi: np.ndarray, spacing: float) -> ControlLattice:
    """The lattice of spacing ``spacing`` whose cubic B-splines cover the box [lo, hi] (mm)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if spacing <= 0:
        raise ValueError(f"spacing: expected a positive lattice spacing in mm, got {spacing}")
    origin = lo - spacing
    shape = tuple(int(k) for k in np.floor((hi - origin) / spacing).astype(int) + 3)
    return ControlLattice(origin=origin, spacing=float(spacing), shape=shape)


def lattice_weights(points: np.ndarray, lattice: ControlLattice) -> LatticeWeights:
    """Cubic B-spline weights of ``points`` (N, 3) on ``lattice`` (points outside are clamped to it)."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    base = np.empty((len(pts), 3), dtype=np.int64)
    w = np.empty((len(pts), 3, 4))
    _bspline_weights(pts, np.asarray(lattice.origin, dtype=np.float64), float(lattice.spacing),
                     np.asarray(lattice.shape, dtype=np.int64), base, w)
    return LatticeWeights(base=base, weights=w)


@dataclass(frozen=True, eq=False)
class _CompactLattice:
    """The control points of a lattice that some points' B-splines reach (plus a halo), numbered in C order.

    ``index`` (X, Y, Z) int64: compact number of each control point, -1 where left out; the 4 control points
    ``(x, y, z..z+3)`` of a point's support are numbered consecutively. ``neighbours`` (K, 6) int64: the
    compact numbers of the 6 neighbours (+x, -x, +y, -y, +z, -z), the point itself at the lattice's faces
    (edge replication), -1 for a left-out one (whose value is zero while the halo lasts).
    """

    index: np.ndarray
    neighbours: np.ndarray
    n: int


def _compact_lattice(bases: np.ndarray, shape, halo: int) -> _CompactLattice:
    """The compact lattice of the supports of points with first control indices ``bases`` (N, 3).

    With ``halo`` rings (6-neighbour dilation) around those supports, ``n`` Jacobi steps of the membrane
    give the same values on the supports as on the whole lattice as long as ``n <= halo + 2`` (the left-out
    points are still zero when their values would first be read).
    """
    nx, ny, nz = (int(k) for k in shape)
    index, nb, n = _compact_kernel(np.ascontiguousarray(bases, dtype=np.int64), nx, ny, nz, int(halo))
    return _CompactLattice(index=index, neighbours=nb, n=int(n))


@dataclass(frozen=True)
class TextureResidual:
    """The photometric term's residual at some vertices (:func:`texture_residual`).

    Attributes
    ----------
    residual : (K,) float64, current texture minus the carried one (normalized texture units; 0 where not valid)
    valid : (K,) bool, where the vertex has a texture sample
    """

    residual: np.ndarray
    valid: np.ndarray


def texture_residual(term: TextureTerm, surface: ScanSurface, vertices: np.ndarray,
                     texture_max_view_deg: float = 90.0) -> TextureResidual:
    """The texture residual of the term's vertices at their positions, on the finest pyramid level.

    Parameters
    ----------
    term : TextureTerm
    surface : ScanSurface, organized (the pixel grid)
    vertices : (N, 3) float, mm, camera frame; the rows ``term.index`` are the term's vertices
    texture_max_view_deg : float, degrees, as :func:`local_registration`'s

    Returns
    -------
    TextureResidual, in the order of ``term.index``
    """
    v = np.asarray(vertices, dtype=np.float64)
    idx = np.asarray(term.index, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected (N, 3) points, got shape {v.shape}")
    if len(idx) and (idx.min() < 0 or idx.max() >= len(v)):
        raise ValueError(f"term: expected vertex indices in [0, {len(v)}), got [{idx.min()}, {idx.max()}]")
    lev = min(term.pyramid.n_levels, term.carried.shape[0]) - 1
    x = v[idx]
    order = _projected_image_order(surface, x)  # each sample on its own: the order only serves the caches
    _, minus_r, _, ok = texture_forces(term, surface, x[order], lev, term.carried[lev][order],
                                        min_cos=np.cos(np.deg2rad(texture_max_view_deg)))
    residual, valid = np.zeros(len(idx)), np.zeros(len(idx), dtype=bool)
    residual[order] = np.where(ok, -minus_r, 0.0)
    valid[order] = ok
    return TextureResidual(residual=residual, valid=valid)


def _projected_image_order(surface: ScanSurface, x: np.ndarray) -> np.ndarray:
    """The points ``x`` (N, 3) in image order of their pinhole pixels (bands of 8 rows, then by column; see
    :func:`_image_order`), so that the texture kernel walks the images and the pixel grid in memory order;
    ``arange(N)`` without a pinhole projection."""
    if surface.projection is None:
        return np.arange(len(x))
    fx, fy, cx, cy = surface.projection
    with np.errstate(divide="ignore", invalid="ignore"):
        band_row = np.nan_to_num(np.floor((fy * x[:, 1] / x[:, 2] + cy) / 8.0))
        col = np.nan_to_num(fx * x[:, 0] / x[:, 2] + cx)
    return _image_order(band_row, col)


def _cell_key(base: np.ndarray, shape) -> np.ndarray:
    """(N,) int64 linear index of each point's first control point (C order)."""
    return (base[:, 0] * shape[1] + base[:, 1]) * shape[2] + base[:, 2]


def _lattice_order(base: np.ndarray, shape) -> np.ndarray:
    """The rows in lattice order of their first control point: ``np.argsort(_cell_key(base, shape),
    kind="stable")``, by a counting sort."""
    n_keys = int(np.prod(shape))
    key = _cell_key(base, shape)
    if n_keys > 16 * len(key) + 1_000_000:
        return np.argsort(key, kind="stable")
    return _counting_order(np.ascontiguousarray(key, dtype=np.int64), n_keys)


def _image_order(band_row: np.ndarray, col: np.ndarray) -> np.ndarray:
    """``np.lexsort((col, band_row))`` for integral ``band_row``: a counting sort by band, then each band by
    column (stable)."""
    if len(band_row) == 0:
        return np.zeros(0, dtype=np.int64)
    lo, hi = float(band_row.min()), float(band_row.max())
    if not (hi - lo < 1_000_000 and np.all(band_row == np.floor(band_row))):
        return np.lexsort((col, band_row))
    key = (band_row - lo).astype(np.int64)
    order = _counting_order(key, int(hi - lo) + 1)
    _sort_segments(order, key, np.ascontiguousarray(col, dtype=np.float64))
    return order


def evaluate_ffd(weights: LatticeWeights, theta: np.ndarray) -> np.ndarray:
    """(N, 3) displacements ``sum_j B_j(x) Theta_j`` of the points behind ``weights``."""
    out = np.zeros((weights.base.shape[0], 3))
    _evaluate(weights.base, weights.weights, np.ascontiguousarray(theta, dtype=np.float64), out)
    return out


def _row_weights(points: np.ndarray, rows: np.ndarray, lattice: ControlLattice) -> LatticeWeights:
    """``lattice_weights(points[rows], lattice)``."""
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    base = np.empty((len(rows), 3), dtype=np.int64)
    w = np.empty((len(rows), 3, 4))
    _bspline_rows(points, rows, np.asarray(lattice.origin, dtype=np.float64), float(lattice.spacing),
                  np.asarray(lattice.shape, dtype=np.int64), base, w)
    return LatticeWeights(base=base, weights=w)


def _lattice_rows(points: np.ndarray, rows: np.ndarray, lattice: ControlLattice):
    """``rows`` in lattice order of their first control point (stable) and their weights in that order."""
    weights = _row_weights(points, rows, lattice)
    order = _lattice_order(weights.base, lattice.shape)
    base, w = _take_weights(weights.base, weights.weights, order)
    return rows[order], LatticeWeights(base=base, weights=w)


@dataclass(frozen=True, eq=False)
class _Samples:
    """The rows that the FFD moves and what they sample, the same on every level.

    Attributes
    ----------
    points : (R, 3) float64, mm: the vertices, then a copy of each feature vertex (so that a feature vertex is
        also a data sample)
    n_vertices : int, the vertex rows come first
    sample : (K,) int64, vertex rows of the data samples
    sample_normals : (K, 3) float or None, their model normals
    feature_rows : (L,) int64, rows of the features' copies
    feature_targets : (L, 3) float64, mm, the features' scan positions
    texture_index : (T,) int64, vertex rows of the texture samples (empty without the photometric term)
    """

    points: np.ndarray
    n_vertices: int
    sample: np.ndarray
    sample_normals: np.ndarray | None
    feature_rows: np.ndarray
    feature_targets: np.ndarray
    texture_index: np.ndarray


@dataclass(frozen=True)
class _Options:
    """The weights and tests of :func:`local_registration` that every level uses."""

    alpha: float
    beta: float
    max_angle_deg: float
    exact: bool
    texture_max_view_deg: float


@dataclass(frozen=True, eq=False)
class _Level:
    """The rows of one lattice level.

    Attributes
    ----------
    active : (M,) int64, the rows this level samples (data, features, its prefix of texture vertices), in
        lattice order: they follow the iterations
    weights : LatticeWeights of ``active``
    sample_pos, feature_pos : positions in ``active`` of the data samples and the features
    texture_pos : positions in ``active`` of the texture samples, in image order
    carried, reliability : the texture samples' carried texture on this level and their reliability (in
        the order of ``texture_pos``; None without texture samples or reliabilities)
    rest : vertex rows that take the level's deformation once, at its end
    rest_weights : LatticeWeights of ``rest``, None when there are none
    compact : the control points that ``active`` and ``rest`` reach, with the membrane's halo
    """

    active: np.ndarray
    weights: LatticeWeights
    sample_pos: np.ndarray
    feature_pos: np.ndarray
    texture_pos: np.ndarray
    carried: np.ndarray | None
    reliability: np.ndarray | None
    rest: np.ndarray
    rest_weights: LatticeWeights | None
    compact: _CompactLattice

    @property
    def has_texture(self) -> bool:
        return self.carried is not None


class _RowTerms(NamedTuple):
    """What each active row (lattice order) pulls with, rewritten by every iteration.

    ``target`` (M, 3) mm and ``omega`` (M,): the data or feature pull and its weight; ``grad`` (M, 3) per mm,
    ``rhs`` (M,) and ``gamma`` (M,): the photometric term's texture gradient, residual and weight.
    """

    target: np.ndarray
    omega: np.ndarray
    grad: np.ndarray
    rhs: np.ndarray
    gamma: np.ndarray

    @classmethod
    def zeros(cls, m: int) -> "_RowTerms":
        return cls(np.zeros((m, 3)), np.zeros(m), np.zeros((m, 3)), np.zeros(m), np.zeros(m))


@dataclass
class _Progress:
    """The figures of the last gradient step (all levels): :class:`LocalResult`'s."""

    n_iter: int = 0
    rms: float = np.inf
    inlier_fraction: float = 0.0
    moved: float = np.inf


def local_registration(surface: ScanSurface, vertices: np.ndarray, sample_index: np.ndarray | None = None,
                       spacings=(16.0, 8.0, 4.0), iterations=(2, 2, 2), alpha: float = 0.05,
                       band=(6.0, 3.0, 2.0), feature_index: np.ndarray | None = None,
                       feature_targets: np.ndarray | None = None, beta: float = 20.0,
                       vertex_normals: np.ndarray | None = None, max_angle_deg: float = 60.0,
                       tol: float = 0.02, exact: bool = False, texture: TextureTerm | None = None,
                       texture_max_view_deg: float = 90.0) -> LocalResult:
    """Register vertices to a scan by a multilevel cubic B-spline FFD.

    Parameters
    ----------
    surface : ScanSurface
    vertices : (N, 3) float, mm, camera frame: the fine mesh from the global stage
    sample_index : (K,) int, optional
        The vertices where the data term is sampled (all by default; the
        tracker samples the ~4K vertices of the first subdivision level, which
        is ample for lattices of 4 mm and more). The FFD moves all vertices.
    spacings : sequence of float, mm, lattice spacing per level, coarse to fine
    iterations : sequence of int, gradient steps per level
    alpha : float, weight of the smoothness (membrane) term relative to the
        data weight a control point collects
    band : sequence of float, mm, narrow-band half width per level
    feature_index, feature_targets : (L,) int and (L, 3) float, optional
        Feature correspondences (landmark vertices and their scan positions).
    beta : float, weight of a feature relative to a data sample
    vertex_normals : (N, 3) float, optional, for the normal-compatibility test
    max_angle_deg : float
    tol : float, mm
    exact : bool, closest points by the k-d tree (see :func:`closest_points`)
    texture : TextureTerm, optional
        The photometric term: the vertices ``texture.index`` carry their
        first-frame texture; on level ``k`` each pulls along its (tangential)
        texture gradient by the linearised brightness-constancy residual of
        pyramid level ``k`` (normal flow). The control points gather those
        pulls in a 3x3 system (Lucas-Kanade), so that many gradient
        directions fix the tangential motion the distance function can't see.
    texture_max_view_deg : float, degrees
        Texture samples where the camera sees the scan more obliquely than this are left out: there the
        captured texture is foreshortened and its shading (the projector's light at a grazing angle)
        changes fastest with the head's pose, which brightness constancy doesn't allow for.

    Returns
    -------
    LocalResult

    Notes
    -----
    On each level only the vertices that level samples (data,
    features, its prefix of texture vertices) follow the iterations; the
    others get the level's deformation once, at its end (the same result).
    The lattice is held compact: only the control points that some vertex's
    B-splines reach, plus a halo of ``iterations - 2`` rings, so that the
    membrane's Jacobi steps give what they give on the whole box (a control
    point that no vertex reaches only spreads its neighbours' values, one
    ring per step). The data, feature and texture samples are gathered in
    one pass, in lattice order, so that the kernels walk the control points'
    memory in order; the texture samples are looked up in image order.
    """
    x0 = np.asarray(vertices, dtype=np.float64)
    if x0.ndim != 2 or x0.shape[1] != 3:
        raise ValueError(f"vertices: expected (N, 3), got shape {x0.shape}")
    levels = _check_levels(spacings, iterations, band)
    samples = _samples(x0, sample_index, feature_index, feature_targets, vertex_normals, texture)
    options = _Options(alpha=alpha, beta=beta, max_angle_deg=max_angle_deg, exact=exact,
                       texture_max_view_deg=texture_max_view_deg)
    pts = samples.points
    cols = np.ascontiguousarray(x0.T)  # (reductions along rows, not down an (N, 3) array's columns)
    lo = cols.min(axis=1) - 1.0
    hi = cols.max(axis=1) + 1.0
    disp = np.zeros((len(pts), 3))
    progress = _Progress()
    for level, (spacing, n_it, half_band) in enumerate(levels):
        lv = _level_rows(samples, disp, surface, texture, level, control_lattice(lo, hi, spacing), n_it)
        xa = _rows_sum(pts, disp, lv.active)  # the active rows' positions, moved in place by each step
        theta = np.zeros((lv.compact.n, 3))
        terms = _RowTerms.zeros(len(lv.active))
        for _ in range(n_it):
            theta = _gradient_step(surface, samples, lv, xa, theta, terms, half_band, options, texture, level,
                                   progress)
        _end_level(disp, lv, xa, pts, theta)
    out = x0 + disp[:samples.n_vertices]
    return LocalResult(vertices=out, rms=progress.rms, inlier_fraction=progress.inlier_fraction,
                       n_iter=progress.n_iter, converged=bool(progress.moved < tol))


def _check_levels(spacings, iterations, band) -> tuple[tuple[float, int, float], ...]:
    """(spacing, iterations, band) per level, the three sequences checked for equal lengths."""
    spacings = tuple(float(s) for s in spacings)
    iterations = tuple(int(k) for k in iterations)
    band = tuple(float(b) for b in band)
    if not (len(spacings) == len(iterations) == len(band)):
        raise ValueError(f"spacings, iterations, band: expected equal lengths, got {len(spacings)}, "
                         f"{len(iterations)}, {len(band)}")
    return tuple(zip(spacings, iterations, band))


def _samples(x0: np.ndarray, sample_index, feature_index, feature_targets, vertex_normals,
             texture: TextureTerm | None) -> _Samples:
    """The checked sample, feature and texture rows of :func:`local_registration`'s arguments."""
    n_x = len(x0)
    sample = np.arange(n_x) if sample_index is None else np.asarray(sample_index, dtype=np.int64)
    if sample.ndim != 1 or (len(sample) and (sample.min() < 0 or sample.max() >= n_x)):
        raise ValueError(f"sample_index: expected indices into the {n_x} vertices, got {sample_index!r}")
    if feature_index is not None and len(feature_index) > 0:
        fidx = np.asarray(feature_index, dtype=np.int64)
        ftarget = np.asarray(feature_targets, dtype=np.float64)
        if ftarget.shape != (len(fidx), 3):
            raise ValueError(f"feature_targets: expected shape ({len(fidx)}, 3), got {ftarget.shape}")
        pts = np.concatenate([x0, x0[fidx]])
    else:
        fidx = np.zeros(0, dtype=np.int64)
        ftarget = np.zeros((0, 3))
        pts = x0
    tidx = np.zeros(0, dtype=np.int64) if texture is None else _check_texture(texture, n_x)
    sample_normals = None if vertex_normals is None else np.asarray(vertex_normals)[sample]
    return _Samples(points=pts, n_vertices=n_x, sample=sample, sample_normals=sample_normals,
                    feature_rows=n_x + np.arange(len(fidx)), feature_targets=ftarget, texture_index=tidx)


def _check_texture(texture: TextureTerm, n_x: int) -> np.ndarray:
    """The texture term's vertex rows (K,) int64, its carried values and reliabilities checked against them."""
    tidx = np.asarray(texture.index, dtype=np.int64)
    if texture.carried.ndim != 2 or texture.carried.shape[1] != len(tidx):
        raise ValueError(f"texture: expected carried values of shape (levels, {len(tidx)}), got "
                         f"{texture.carried.shape}")
    if len(tidx) and (tidx.min() < 0 or tidx.max() >= n_x):
        raise ValueError(f"texture: expected vertex indices in [0, {n_x}), got [{tidx.min()}, {tidx.max()}]")
    if texture.reliability is not None and np.shape(texture.reliability) != (len(tidx),):
        raise ValueError(f"texture: expected a reliability per vertex, shape ({len(tidx)},), got "
                         f"{np.shape(texture.reliability)}")
    return tidx


def _level_rows(samples: _Samples, disp: np.ndarray, surface: ScanSurface, texture: TextureTerm | None,
                level: int, lattice: ControlLattice, n_it: int) -> _Level:
    """The rows of ``level`` on ``lattice``: those that follow its ``n_it`` iterations (in lattice order, so
    that the kernels walk the control points' memory in order) and the rest."""
    pts, tidx = samples.points, samples.texture_index
    n_use = len(tidx)
    if texture is not None and texture.counts is not None:
        n_use = min(n_use, texture.counts[level])
    live_rows = np.zeros(len(pts), dtype=bool)
    live_rows[samples.sample] = True
    live_rows[samples.feature_rows] = True
    live_rows[tidx[:n_use]] = True
    active, wts = _lattice_rows(pts, np.flatnonzero(live_rows), lattice)
    where = np.full(len(pts), -1, dtype=np.int64)
    where[active] = np.arange(len(active))
    t_rows, carried, reliability = _texture_rows(texture, surface, pts, disp, tidx[:n_use], level)
    rest = np.flatnonzero(~live_rows[:samples.n_vertices]) if n_it else np.zeros(0, dtype=np.int64)
    # in lattice order too: the FFD's kernel reuses a support's control points along a run of rows
    rest, w_rest = _lattice_rows(pts, rest, lattice) if len(rest) else (rest, None)
    # the control points that this level's points reach (the rest included: they take the level's
    # deformation at its end), with the halo that keeps the membrane's Jacobi steps exact
    compact = _compact_lattice(wts.base if w_rest is None else np.concatenate([wts.base, w_rest.base]),
                               lattice.shape, max(0, n_it - 2))
    return _Level(active=active, weights=wts, sample_pos=where[samples.sample],
                  feature_pos=where[samples.feature_rows], texture_pos=where[t_rows], carried=carried,
                  reliability=reliability, rest=rest, rest_weights=w_rest, compact=compact)


def _texture_rows(texture: TextureTerm | None, surface: ScanSurface, pts: np.ndarray, disp: np.ndarray,
                  t_rows: np.ndarray, level: int):
    """A level's texture samples ``t_rows`` with their carried texture and reliability, in image order (bands
    of 8 rows, so that the texture kernel walks the images and the pixel grid in memory order) where the
    surface has a pinhole projection. Without samples: ``t_rows`` and no carried texture (None)."""
    if texture is None or not len(t_rows):
        return t_rows, None, None
    n_use = len(t_rows)
    lev_c = min(level, texture.pyramid.n_levels - 1, texture.carried.shape[0] - 1)
    carried_t = texture.carried[lev_c, :n_use]
    reliability_t = None
    if texture.reliability is not None:
        reliability_t = np.asarray(texture.reliability, dtype=np.float64)[:n_use]
    if surface.projection is None:
        return t_rows, carried_t, reliability_t
    image_order = _projected_image_order(surface, _rows_sum(pts, disp, t_rows))
    if reliability_t is not None:
        reliability_t = reliability_t[image_order]
    return t_rows[image_order], np.ascontiguousarray(carried_t[image_order]), reliability_t


def _gradient_step(surface: ScanSurface, samples: _Samples, lv: _Level, xa: np.ndarray, theta: np.ndarray,
                   terms: _RowTerms, half_band: float, options: _Options, texture: TextureTerm | None,
                   level: int, progress: _Progress) -> np.ndarray:
    """One preconditioned gradient step of a level: gather the samples' pulls, step the control points,
    move the active rows ``xa`` (in place) by the change; returns the new control points."""
    progress.n_iter += 1
    x = xa[lv.sample_pos]
    phi, ok = _gather_pulls(surface, samples, lv, xa, x, terms, half_band, options, texture, level)
    new_theta = _lattice_step(lv, terms, theta, options.alpha)
    _evaluate_compact(lv.weights.base, lv.weights.weights, lv.compact.index, new_theta - theta, xa)
    if ok.any():
        progress.rms = float(np.sqrt(np.mean(phi[ok] ** 2)))
    progress.inlier_fraction = float(ok.mean())
    progress.moved = float(_largest_move(xa, lv.sample_pos, x))
    return new_theta


def _gather_pulls(surface: ScanSurface, samples: _Samples, lv: _Level, xa: np.ndarray, x: np.ndarray,
                  terms: _RowTerms, half_band: float, options: _Options, texture: TextureTerm | None,
                  level: int) -> tuple[np.ndarray, np.ndarray]:
    """Write the data, feature and texture samples' pulls at positions ``xa`` into ``terms``; returns the
    data samples' ``Phi_D`` (at ``x``, their positions) and where they are in the band."""
    c = closest_points(surface, x, samples.sample_normals, max_distance=half_band + 2.0,
                       max_angle_deg=options.max_angle_deg, exact=options.exact)
    phi = c.signed_distance
    ok = c.valid & (np.abs(phi) < half_band)
    _set_pulls(terms.target, terms.omega, lv.sample_pos, ok, phi, c.normals)
    if len(lv.feature_pos):
        terms.target[lv.feature_pos] = samples.feature_targets - xa[lv.feature_pos]
        terms.omega[lv.feature_pos] = options.beta
    if lv.has_texture:
        # texture samples: a prefix of the texture vertices, denser on finer levels
        g, rt, gamma, _ = texture_forces(texture, surface, xa[lv.texture_pos], level, lv.carried,
                                          min_cos=np.cos(np.deg2rad(options.texture_max_view_deg)),
                                          reliability=lv.reliability)
        gamma = gamma * (texture.weight * max(int(ok.sum()), 1) / max(int((gamma > 0).sum()), 1))
        terms.grad[lv.texture_pos] = g
        terms.rhs[lv.texture_pos] = rt
        terms.gamma[lv.texture_pos] = gamma
    return phi, ok


def _lattice_step(lv: _Level, terms: _RowTerms, theta: np.ndarray, alpha: float) -> np.ndarray:
    """The control points after one Jacobi step of the data, feature and membrane terms (and, where texture
    samples reach a control point, of its 3x3 photometric system)."""
    acc = np.zeros((lv.compact.n, 13))
    _accumulate_terms(lv.weights.base, lv.weights.weights, lv.compact.index, terms.target, terms.omega,
                      terms.grad, terms.rhs, terms.gamma, acc)
    num, den = np.ascontiguousarray(acc[:, :3]), np.ascontiguousarray(acc[:, 3])
    reg = alpha * max(float(den.max()), 1e-9)
    rhs = np.empty_like(theta)
    new_theta = np.empty_like(theta)
    _membrane_step(theta, num, den, lv.compact.neighbours, reg, rhs, new_theta)
    if lv.has_texture:
        _solve_texture_cells(np.ascontiguousarray(acc[:, 7:]), den + reg, rhs, np.ascontiguousarray(acc[:, 4:7]),
                             theta, new_theta)
    return new_theta


def _end_level(disp: np.ndarray, lv: _Level, xa: np.ndarray, pts: np.ndarray, theta: np.ndarray) -> None:
    """Add the level's deformation to ``disp``: the active rows' moves, and the level's FFD at the rest."""
    _set_rows_difference(disp, lv.active, xa, pts)
    if lv.rest_weights is not None:
        d_rest = np.zeros((len(lv.rest), 3))
        _evaluate_compact(lv.rest_weights.base, lv.rest_weights.weights, lv.compact.index, theta, d_rest)
        _add_rows(disp, lv.rest, d_rest)


