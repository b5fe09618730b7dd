"""The scan's texture for the photometric (optical-flow-like) term of the local stage.

Geometry alone can't tell where skin slid along the surface; its texture
can. The first frame's texture is carried by the mesh (each fine vertex
keeps the value it had there) and compared with each later frame's texture
at the vertex's image position: brightness constancy, linearised, gives
a displacement along the image gradient (the normal flow); the FFD lattice
gathers many of them, which resolves the aperture problem like Lucas-Kanade.

The texture is first made shading-free: divided by its own low-pass
(normalized convolution over the valid pixels), which removes the slowly
varying irradiance (``albedo * cos(incidence)`` changes with the head pose)
and keeps the albedo's detail (skin, brows, lips). It is then smoothed at
one scale per lattice level (coarse to fine: a wide basin first, detail
last), with its gradients.

Brightness constancy fails where the shading changes faster than that
low-pass follows (the mouth corners as the jaw opens: the lips part and
the corner creases). There the texture prefers a wrong position to the
true one, so the tracker weighs each vertex's samples by how well its
texture kept matching in the frames before (``reliability``, from
:func:`tracker.registration.ffd.texture_residual` after each frame), and by
how little the skin around it is stretched (:class:`EdgeStretch`): the
carried texture is the first frame's blurred over 1-4 px, which no longer
matches where the skin stretches across the blur.

Vertex -> pixel: the fitted pinhole of the organized scan, corrected by the
offset between the pinhole and the true pixel of the nearest kept scan
point (so lens distortion, which the fit leaves out, drops out locally). A
vertex whose nearest scan point is far (occluded, off the scan) has no
texture sample.

References
----------
B. D. Lucas, T. Kanade, *An iterative image registration technique with an
application to stereo vision*, IJCAI 1981.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from tracker.model.mesh import unique_edges
from tracker.registration.surface import ScanSurface, nearest_in_window, projective_nearest

__all__ = ["EdgeStretch", "TexturePyramid", "TextureSamples", "TextureTerm", "VertexPixels", "texture_pyramid",
           "sample_texture", "texture_forces", "vertex_pixels"]


@dataclass(frozen=True, eq=False)
class TexturePyramid:
    """A shading-normalized texture smoothed at several scales.

    Attributes
    ----------
    images : tuple of (H, W) float32, normalized texture (about 1 on skin)
        per scale, NaN where invalid
    grad_x, grad_y : tuple of (H, W) float32, its derivatives along the
        columns and rows (per pixel)
    sigmas_px : tuple of float, the smoothing of each scale (pixels)
    origin : (int, int), (column, row) of the images' first pixel in the
        scan's image (the images cover the valid pixels' bounding box with
        a margin; outside it nothing is valid)
    """

    images: tuple
    grad_x: tuple
    grad_y: tuple
    sigmas_px: tuple
    origin: tuple = (0, 0)

    @property
    def n_levels(self) -> int:
        return len(self.images)


@dataclass(frozen=True)
class TextureSamples:
    """Texture at points: ``value`` (N,), ``grad`` (N, 2) (d/dcol, d/drow per pixel), ``valid`` (N,) bool."""

    value: np.ndarray
    grad: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True, eq=False)
class TextureTerm:
    """The photometric term of :func:`tracker.registration.local_registration`.

    Attributes
    ----------
    pyramid : TexturePyramid of the current scan's texture
    index : (K,) int64, the vertices that carry texture
    carried : (L, K) float64, their first-frame texture per pyramid level
        (NaN where they had none)
    weight : float, the whole term's weight against the data term (1: as
        much as all data samples together, for an average texture gradient)
    robust : float, residual scale of the Cauchy weights (normalized texture units)
    counts : tuple of int or None, per lattice level how many of the first
        texture vertices take part (coarse levels need fewer; None: all)
    reliability : (K,) float64 in [0, 1] or None, per vertex a factor on its
        samples' weights (how well its texture kept constant in the frames
        before; None: 1)
    """

    pyramid: TexturePyramid
    index: np.ndarray
    carried: np.ndarray
    weight: float = 1.0
    robust: float = 0.1
    counts: tuple | None = None
    reliability: np.ndarray | None = None


@numba.njit(cache=True, nogil=True)
def _stretch_kernel(v, edges, rest_length, degree, out):
    """Per vertex, the RMS over its edges of tanh(log(length / rest length)), into ``out``."""
    out[:] = 0.0
    for k in range(edges.shape[0]):
        a, b = edges[k, 0], edges[k, 1]
        dx = v[b, 0] - v[a, 0]
        dy = v[b, 1] - v[a, 1]
        dz = v[b, 2] - v[a, 2]
        ratio2 = (dx * dx + dy * dy + dz * dz) / (rest_length[k] * rest_length[k])
        # tanh(log r) = (r^2 - 1) / (r^2 + 1): log r for small stretches, bounded by 1, and no log to take
        ts = (ratio2 - 1.0) / (ratio2 + 1.0)
        out[a] += ts * ts
        out[b] += ts * ts
    for i in range(out.shape[0]):
        if degree[i] > 0:
            out[i] = np.sqrt(out[i] / degree[i])


@dataclass(frozen=True, eq=False)
class EdgeStretch:
    """How much a mesh is stretched against its rest shape, per vertex (:meth:`rms_stretch`).

    Build it once with :meth:`from_mesh`; each evaluation is then one pass over the edges.

    Attributes
    ----------
    edges : (E, 2) int64, the mesh's unique edges
    rest_length : (E,) float64, mm, their rest lengths (> 0)
    degree : (N,) int64, how many edges each vertex has
    """

    edges: np.ndarray
    rest_length: np.ndarray
    degree: np.ndarray

    @classmethod
    def from_mesh(cls, rest_vertices: np.ndarray, faces: np.ndarray) -> "EdgeStretch":
        """The gauge of a triangle mesh: ``rest_vertices`` (N, 3) mm, ``faces`` (F, 3) int."""
        rest = np.asarray(rest_vertices, dtype=np.float64)
        f = np.asarray(faces)
        if rest.ndim != 2 or rest.shape[1] != 3 or not np.all(np.isfinite(rest)):
            raise ValueError(f"rest_vertices: expected finite (N, 3) mm, got shape {rest.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(rest))):
            raise ValueError(f"faces: expected (F, 3) indices into the {len(rest)} vertices, got shape {f.shape}")
        edges, _ = unique_edges(f)
        length = np.linalg.norm(rest[edges[:, 1]] - rest[edges[:, 0]], axis=1)
        if np.any(length <= 0):
            raise ValueError(f"rest_vertices: expected no zero-length edges, got {int(np.sum(length <= 0))}")
        degree = np.bincount(edges.ravel(), minlength=len(rest)).astype(np.int64)
        for arr in (edges, length, degree):
            arr.setflags(write=False)
        return cls(edges=np.ascontiguousarray(edges), rest_length=length, degree=degree)

    def rms_stretch(self, vertices: np.ndarray) -> np.ndarray:
        """(N,) float64 in [0, 1]: per vertex, the RMS over its edges of ``tanh(log r)`` = ``(r^2 - 1) /
        (r^2 + 1)``, ``r`` an edge's length over its rest length (0: only rigid motion; ~ ``|log r|`` for
        small stretches; 0.6 where every edge doubled or halved; a vertex on no edge: 0).

        Parameters
        ----------
        vertices : (N, 3) float, mm, the deformed mesh (any rigid pose)
        """
        v = np.ascontiguousarray(vertices, dtype=np.float64)
        n_v = len(self.degree)
        if v.shape != (n_v, 3):
            raise ValueError(f"vertices: expected ({n_v}, 3), got shape {v.shape}")
        out = np.empty(n_v)
        _stretch_kernel(v, self.edges, self.rest_length, self.degree, out)
        return out


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return img.copy()
    k = int(2 * np.ceil(3 * sigma) + 1)
    return cv2.GaussianBlur(img, (k, k), sigma, borderType=cv2.BORDER_REPLICATE)


@numba.njit(cache=True, nogil=True)
def _usable_pixels(tex, valid):
    """``valid & isfinite(tex) & (tex > 0)`` and the first and last row and column holding one (-1 when none)."""
    h, w = tex.shape
    ok = np.zeros((h, w), np.bool_)
    r0, r1, c0, c1 = -1, -1, w, -1
    for r in range(h):
        for c in range(w):
            v = tex[r, c]
            if valid[r, c] and np.isfinite(v) and v > 0:
                ok[r, c] = True
                if r0 < 0:
                    r0 = r
                r1 = r
                c0 = min(c0, c)
                c1 = max(c1, c)
    return ok, r0, r1, c0 if c1 >= 0 else -1, c1


@numba.njit(cache=True, nogil=True)
def _masked(tex, ok):
    """The mask as float32 and the texture with zeros where it is not usable."""
    h, w = tex.shape
    m = np.zeros((h, w), np.float32)
    t0 = np.zeros((h, w), np.float32)
    for r in range(h):
        for c in range(w):
            if ok[r, c]:
                m[r, c] = 1.0
                t0[r, c] = tex[r, c]
    return m, t0


@numba.njit(cache=True, nogil=True)
def _shading_free(t0, ok, t0_low, m_low):
    """``t0 / low`` where usable (0 elsewhere), ``low = t0_low / max(m_low, 1e-6)`` the normalized
    convolution (float32 throughout, as NumPy computes it)."""
    h, w = t0.shape
    eps = np.float32(1e-6)
    out = np.zeros((h, w), np.float32)
    for r in range(h):
        for c in range(w):
            if ok[r, c]:
                low = t0_low[r, c] / max(m_low[r, c], eps)
                out[r, c] = t0[r, c] / max(low, eps)
    return out


@numba.njit(cache=True, nogil=True)
def _level_image(blurred, wsum, ok):
    """The level's image ``blurred / max(wsum, 1e-6)`` and the pixels whose filter saw almost only usable
    ones (``ok & wsum > 0.98``, uint8)."""
    h, w = blurred.shape
    eps = np.float32(1e-6)
    full = np.float32(0.98)
    img = np.empty((h, w), np.float32)
    good = np.zeros((h, w), np.uint8)
    for r in range(h):
        for c in range(w):
            ws = wsum[r, c]
            img[r, c] = blurred[r, c] / max(ws, eps)
            if ok[r, c] and ws > full:
                good[r, c] = 1
    return img, good


@numba.njit(cache=True, nogil=True)
def _where_good(img, good):
    h, w = img.shape
    out = np.empty((h, w), np.float32)
    for r in range(h):
        for c in range(w):
            out[r, c] = img[r, c] if good[r, c] else np.nan
    return out


def texture_pyramid(texture: np.ndarray, sigmas_px=(4.0, 2.0, 1.0), shading_sigma_px: float = 10.0,
                    valid: np.ndarray | None = None) -> TexturePyramid:
    """Prepare a scan texture for the photometric term.

    Parameters
    ----------
    texture : (H, W) float, the scan's texture (any scale), NaN where none
    sigmas_px : sequence of float, pixels, smoothing per level (coarse to fine)
    shading_sigma_px : float, pixels, the low-pass the texture is divided by
    valid : (H, W) bool, optional, pixels to use (finite texture by default)

    Returns
    -------
    TexturePyramid
    """
    tex = np.ascontiguousarray(texture, dtype=np.float32)
    if tex.ndim != 2:
        raise ValueError(f"texture: expected an (H, W) image, got shape {tex.shape}")
    if valid is None:
        mask = np.ones(tex.shape, dtype=np.bool_)
    else:
        mask = np.ascontiguousarray(valid, dtype=np.bool_)
        if mask.shape != tex.shape:
            raise ValueError(f"valid: expected shape {tex.shape} to match texture, got {mask.shape}")
    ok, rows_lo, rows_hi, cols_lo, cols_hi = _usable_pixels(tex, mask)
    # work on the valid pixels' bounding box with a margin wider than every filter, which gives the
    # same images as the whole frame (outside the box there is nothing valid) for less work
    margin = int(np.ceil(3 * max([float(shading_sigma_px), *[float(x) for x in sigmas_px]]))) + 4
    if rows_lo >= 0:
        r0, r1 = max(rows_lo - margin, 0), min(rows_hi + margin + 1, tex.shape[0])
        c0, c1 = max(cols_lo - margin, 0), min(cols_hi + margin + 1, tex.shape[1])
    else:
        r0, r1, c0, c1 = 0, tex.shape[0], 0, tex.shape[1]
    tex = tex[r0:r1, c0:c1]
    ok = np.ascontiguousarray(ok[r0:r1, c0:c1])
    m, t0 = _masked(tex, ok)
    norm = _shading_free(t0, ok, _blur(t0, shading_sigma_px), _blur(m, shading_sigma_px))
    images, gxs, gys = [], [], []
    kernel = np.ones((3, 3), np.uint8)
    for sigma in sigmas_px:
        sigma = float(sigma)
        img, good = _level_image(_blur(norm, sigma), _blur(m, sigma), ok)
        # one more pixel of margin so that the gradient never reaches across the border
        good = cv2.erode(good, kernel)
        gxs.append(cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=0.125))
        gys.append(cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=0.125))
        images.append(_where_good(img, good))
    return TexturePyramid(images=tuple(images), grad_x=tuple(gxs), grad_y=tuple(gys),
                          sigmas_px=tuple(float(s) for s in sigmas_px), origin=(c0, r0))


@numba.njit(cache=True, nogil=True)
def bilinear_at(img, gx, gy, col, row):
    """Bilinear texture and gradient at sub-pixel (col, row): ``(ok, value, d/dcol, d/drow)``;
    ``ok`` is False outside the image or where the texture is not finite."""
    h, w = img.shape
    if not (col >= 0.0 and row >= 0.0 and col < w - 1 and row < h - 1):
        return False, 0.0, 0.0, 0.0
    c0 = int(col)
    r0 = int(row)
    fc = col - c0
    fr = row - r0
    w00 = (1 - fc) * (1 - fr)
    w01 = fc * (1 - fr)
    w10 = (1 - fc) * fr
    w11 = fc * fr
    v = w00 * img[r0, c0] + w01 * img[r0, c0 + 1] + w10 * img[r0 + 1, c0] + w11 * img[r0 + 1, c0 + 1]
    if not np.isfinite(v):
        return False, 0.0, 0.0, 0.0
    dcol = w00 * gx[r0, c0] + w01 * gx[r0, c0 + 1] + w10 * gx[r0 + 1, c0] + w11 * gx[r0 + 1, c0 + 1]
    drow = w00 * gy[r0, c0] + w01 * gy[r0, c0 + 1] + w10 * gy[r0 + 1, c0] + w11 * gy[r0 + 1, c0 + 1]
    return True, v, dcol, drow


@numba.njit(cache=True, nogil=True)
def _bilinear(img, gx, gy, pix, value, grad, valid):
    for i in range(pix.shape[0]):
        ok, v, dcol, drow = bilinear_at(img, gx, gy, pix[i, 0], pix[i, 1])
        valid[i] = ok
        if ok:
            value[i] = v
            grad[i, 0] = dcol
            grad[i, 1] = drow


def sample_texture(pyramid: TexturePyramid, level: int, pixels: np.ndarray) -> TextureSamples:
    """Bilinear texture and gradient of one level at sub-pixel ``pixels`` (N, 2) (col, row)."""
    pix = np.asarray(pixels, dtype=np.float64) - np.asarray(pyramid.origin, dtype=np.float64)
    pix = np.ascontiguousarray(pix.reshape(-1, 2))
    n = len(pix)
    value = np.zeros(n)
    grad = np.zeros((n, 2))
    valid = np.zeros(n, dtype=np.bool_)
    _bilinear(pyramid.images[level], pyramid.grad_x[level], pyramid.grad_y[level], pix, value, grad, valid)
    return TextureSamples(value=value, grad=grad, valid=valid)


@dataclass(frozen=True)
class VertexPixels:
    """Image positions of 3D points: ``pixels`` (N, 2) (col, row), ``jacobian`` (N, 2, 3) d pixel / d x (per mm),
    ``visible`` (N,) bool (a scan point within the visibility distance), ``normals`` (N, 3) the scan normal
    there."""

    pixels: np.ndarray
    jacobian: np.ndarray
    visible: np.ndarray
    normals: np.ndarray


def vertex_pixels(surface: ScanSurface, points: np.ndarray, max_distance: float = 2.0,
                  window: int | None = None) -> VertexPixels:
    """Image positions of 3D points in the organized scan behind ``surface``.

    Parameters
    ----------
    surface : ScanSurface of an organized scan (``grid`` and ``pixels`` set)
    points : (N, 3) float, mm, camera frame
    max_distance : float, mm, a point farther than this from every scan
        point is not visible (occluded or off the scan)
    window : int, optional, half width (cells) of the search for the nearest
        scan point around the pinhole's pixel (the surface's by default)

    Returns
    -------
    VertexPixels
    """
    if surface.grid is None or surface.pixels is None:
        raise ValueError("surface: expected an organized scan (a texture needs the pixel grid), got a point cloud")
    x = np.ascontiguousarray(points, dtype=np.float64)
    fx, fy, cx, cy = surface.projection
    idx, dist = projective_nearest(surface, x, max_distance, window)
    visible = np.isfinite(dist)
    z = x[:, 2]
    col = fx * x[:, 0] / z + cx
    row = fy * x[:, 1] / z + cy
    near = surface.points[idx]
    # offset of the pinhole fit from the true pixel at the nearest scan point (lens distortion, locally)
    dcol = surface.pixels[idx, 1] - (fx * near[:, 0] / near[:, 2] + cx)
    drow = surface.pixels[idx, 0] - (fy * near[:, 1] / near[:, 2] + cy)
    pix = np.stack([col + np.where(visible, dcol, 0.0), row + np.where(visible, drow, 0.0)], axis=1)
    jac = np.zeros((len(x), 2, 3))
    jac[:, 0, 0] = fx / z
    jac[:, 0, 2] = -fx * x[:, 0] / z ** 2
    jac[:, 1, 1] = fy / z
    jac[:, 1, 2] = -fy * x[:, 1] / z ** 2
    visible &= ~surface.border[idx]
    return VertexPixels(pixels=pix, jacobian=jac, visible=visible, normals=surface.normals[idx])


@numba.njit(cache=True, nogil=True)
def _texture_kernel(x, points, grid, grid_points, pixels, normals, border, fx, fy, cx, cy, stride, window, error_px,
                    max_distance, img, gx, gy, col0, row0, carried, min_cos, g, r, ok):
    """Per point: its pixel (pinhole + the offset at the nearest scan point, as :func:`vertex_pixels`), the
    texture there (bilinear, as :func:`sample_texture`), the residual against ``carried`` and the texture
    gradient in 3D (per mm) projected on the scan's tangent plane; none where the camera sees the nearest
    scan point more obliquely than ``acos(min_cos)``."""
    md2 = max_distance * max_distance
    for i in range(x.shape[0]):
        ok[i] = False
        r[i] = 0.0
        g[i, 0] = 0.0
        g[i, 1] = 0.0
        g[i, 2] = 0.0
        px, py, pz = x[i, 0], x[i, 1], x[i, 2]
        if not pz > 0 or not np.isfinite(carried[i]):
            continue
        br, bc, _ = nearest_in_window(px, py, pz, grid_points, fx, fy, cx, cy, stride, window, error_px, md2)
        if br < 0:
            continue
        bi = grid[br, bc]
        if border[bi]:
            continue
        nx_, ny_, nz_ = points[bi, 0], points[bi, 1], points[bi, 2]
        if min_cos > 0.0:
            view = -(normals[bi, 0] * nx_ + normals[bi, 1] * ny_ + normals[bi, 2] * nz_)
            if view < min_cos * np.sqrt(nx_ * nx_ + ny_ * ny_ + nz_ * nz_):
                continue
        col = fx * px / pz + cx + (pixels[bi, 1] - (fx * nx_ / nz_ + cx)) - col0
        row = fy * py / pz + cy + (pixels[bi, 0] - (fy * ny_ / nz_ + cy)) - row0
        sampled, v, dcol, drow = bilinear_at(img, gx, gy, col, row)
        if not sampled:
            continue
        # d pixel / d x of the pinhole, times the image gradient
        g0 = dcol * fx / pz
        g1 = drow * fy / pz
        g2 = -(dcol * fx * px + drow * fy * py) / (pz * pz)
        n0, n1, n2 = normals[bi, 0], normals[bi, 1], normals[bi, 2]
        dn = g0 * n0 + g1 * n1 + g2 * n2
        g0 -= dn * n0
        g1 -= dn * n1
        g2 -= dn * n2
        if not (g0 * g0 + g1 * g1 + g2 * g2 > 0.0):
            continue
        g[i, 0] = g0
        g[i, 1] = g1
        g[i, 2] = g2
        r[i] = v - carried[i]
        ok[i] = True


def texture_forces(term: TextureTerm, surface: ScanSurface, x: np.ndarray, level: int, carried: np.ndarray,
                    max_distance: float = 2.0, min_cos: float = 0.0, reliability: np.ndarray | None = None):
    """Per texture sample at ``x``: tangential 3D texture gradient (per mm), ``-residual`` and weight
    (``carried``: the samples' first-frame texture on this level; none where the surface is seen more
    obliquely than ``acos(min_cos)``): the linearised photometric term of the local registration
    (:mod:`tracker.registration.ffd`) and of the global stage
    (:func:`tracker.registration.global_fit.fit_global`).

    Returns
    -------
    (g (N, 3) float64 per mm, minus_residual (N,) float64, weight (N,) float64, valid (N,) bool)
    """
    if surface.grid is None or surface.pixels is None:
        raise ValueError("surface: expected an organized scan (a texture needs the pixel grid), got a point cloud")
    lev = min(level, term.pyramid.n_levels - 1)
    pts = np.ascontiguousarray(x, dtype=np.float64)
    n = len(pts)
    g = np.empty((n, 3))
    r = np.empty(n)
    ok = np.empty(n, dtype=np.bool_)
    fx, fy, cx, cy = surface.projection
    col0, row0 = term.pyramid.origin
    _texture_kernel(pts, surface.points, surface.grid, surface.grid_points, surface.pixels, surface.normals,
                    surface.border, float(fx), float(fy), float(cx), float(cy), surface.stride, 1,
                    float(surface.pinhole_error_px), float(max_distance),
                    term.pyramid.images[lev], term.pyramid.grad_x[lev], term.pyramid.grad_y[lev],
                    float(col0), float(row0), np.ascontiguousarray(carried, dtype=np.float64), float(min_cos),
                    g, r, ok)
    g2 = np.einsum("ij,ij->i", g, g)
    # the gradients' mean square normalizes the term; samples weigh into it as much as they count
    rel = np.ones(n) if reliability is None else np.asarray(reliability, dtype=np.float64)
    w_ok = np.where(ok, rel, 0.0)
    mean_g2 = float((w_ok * g2).sum() / w_ok.sum()) if w_ok.sum() > 0 else 1.0
    gamma = w_ok / (1.0 + (r / term.robust) ** 2) / mean_g2
    return g, -r, gamma, ok
