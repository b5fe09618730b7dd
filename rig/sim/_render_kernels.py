"""The compiled kernels of :mod:`rig.sim.render`.

The z-buffer rasterizer against each sample's own ray, the mesh's vertex
normals and vertex-triangle lists, the exact ray-triangle tests of the
projector's shadow, the shading of each camera pixel's hit, the projector
light's bilinear sampling, and the sensor noise. :mod:`rig.sim.render`
documents the model and prepares the arrays.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit


@njit(cache=True)
def _distort(x, y, k1, k2, p1, p2, k3):
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


@njit(cache=True)
def _table_index(table, t0, inv_dt, x, below, above):
    """Look ``x`` up in a table sampled at ``t0 + b / inv_dt``; ``below``/``above`` outside it."""
    f = (x - t0) * inv_dt
    if f < 0.0:
        return below
    b = int(f)
    if b >= table.shape[0]:
        return above
    return table[b]


@njit(cache=True)
def _rasterize(verts, faces, ray_x, ray_y, col_start, col_end, row_start, row_end, table_origin, table_inv_dt,
               near, depth, tri_out, bary_out, want_bary):
    """Z-buffer the triangles against each sample's ray (x_n, y_n, 1) in the device frame.

    verts are device-frame points; ray_x/ray_y (H, W) the samples' normalized
    coordinates. A triangle whose normalized bounding box is [x0, x1] x [y0, y1]
    can only cover columns col_start[bin(x0)] <= j < col_end[bin(x1)] and rows
    row_start[bin(y0)] <= i < row_end[bin(y1)] (conservative tables, see
    ``rig.sim.render._SampleGrid``). depth, tri_out and (if want_bary) bary_out, the
    perspective-correct barycentric weights, are updated in place.
    """
    h, w = ray_x.shape
    n_tri = faces.shape[0]
    tx0, ty0 = table_origin[0], table_origin[1]
    ix, iy = table_inv_dt[0], table_inv_dt[1]
    for t in range(n_tri):
        i0, i1, i2 = faces[t, 0], faces[t, 1], faces[t, 2]
        z0, z1, z2 = verts[i0, 2], verts[i1, 2], verts[i2, 2]
        if z0 < near or z1 < near or z2 < near:
            continue
        x0, y0 = verts[i0, 0] / z0, verts[i0, 1] / z0
        x1, y1 = verts[i1, 0] / z1, verts[i1, 1] / z1
        x2, y2 = verts[i2, 0] / z2, verts[i2, 1] / z2
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0:
            continue
        inv_area = 1.0 / area
        bx0 = min(x0, min(x1, x2))
        bx1 = max(x0, max(x1, x2))
        by0 = min(y0, min(y1, y2))
        by1 = max(y0, max(y1, y2))
        j_start = _table_index(col_start, tx0, ix, bx0, 0, w)
        j_end = _table_index(col_end, tx0, ix, bx1, 0, w)
        if j_start >= j_end:
            continue
        r_start = _table_index(row_start, ty0, iy, by0, 0, h)
        r_end = _table_index(row_end, ty0, iy, by1, 0, h)
        if r_start >= r_end:
            continue
        iz0, iz1, iz2 = 1.0 / z0, 1.0 / z1, 1.0 / z2
        eps = -1e-12
        for i in range(r_start, r_end):
            for j in range(j_start, j_end):
                qx = ray_x[i, j]
                qy = ray_y[i, j]
                if qx < bx0 or qx > bx1 or qy < by0 or qy > by1:
                    continue
                w0 = ((x1 - qx) * (y2 - qy) - (x2 - qx) * (y1 - qy)) * inv_area
                w1 = ((x2 - qx) * (y0 - qy) - (x0 - qx) * (y2 - qy)) * inv_area
                w2 = 1.0 - w0 - w1
                if w0 < eps or w1 < eps or w2 < eps:
                    continue
                inv_z = w0 * iz0 + w1 * iz1 + w2 * iz2
                z = 1.0 / inv_z
                if z < depth[i, j]:
                    depth[i, j] = z
                    tri_out[i, j] = t
                    if want_bary:
                        bary_out[i, j, 0] = w0 * iz0 * z
                        bary_out[i, j, 1] = w1 * iz1 * z
                        bary_out[i, j, 2] = w2 * iz2 * z


@njit(cache=True)
def _vertex_triangles(faces, n_vertices):
    """CSR lists of the triangles round each vertex: those of vertex v are vt_tris[vt_start[v]:vt_start[v + 1]]."""
    counts = np.zeros(n_vertices + 1, dtype=np.int64)
    for t in range(faces.shape[0]):
        for k in range(3):
            counts[faces[t, k] + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    tris = np.empty(3 * faces.shape[0], dtype=np.int64)
    for t in range(faces.shape[0]):
        for k in range(3):
            v = faces[t, k]
            tris[fill[v]] = t
            fill[v] += 1
    return start, tris


@njit(cache=True)
def _vertex_normals(vertices, faces):
    """(V, 3) area-weighted vertex normals (unnormalized: the shader normalizes)."""
    out = np.zeros_like(vertices)
    for t in range(faces.shape[0]):
        a, b, c = faces[t, 0], faces[t, 1], faces[t, 2]
        e1x = vertices[b, 0] - vertices[a, 0]
        e1y = vertices[b, 1] - vertices[a, 1]
        e1z = vertices[b, 2] - vertices[a, 2]
        e2x = vertices[c, 0] - vertices[a, 0]
        e2y = vertices[c, 1] - vertices[a, 1]
        e2z = vertices[c, 2] - vertices[a, 2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        for v in (a, b, c):
            out[v, 0] += nx
            out[v, 1] += ny
            out[v, 2] += nz
    return out


@njit(cache=True)
def _ray_hits(verts_proj, c0, c1, c2, xn, yn, z_max):
    """Does the projector ray (xn, yn, 1) cross triangle (c0, c1, c2) (projector frame) nearer than z_max?"""
    z0, z1, z2 = verts_proj[c0, 2], verts_proj[c1, 2], verts_proj[c2, 2]
    if z0 <= 0.0 or z1 <= 0.0 or z2 <= 0.0:
        return False
    x0, y0 = verts_proj[c0, 0] / z0, verts_proj[c0, 1] / z0
    x1, y1 = verts_proj[c1, 0] / z1, verts_proj[c1, 1] / z1
    x2, y2 = verts_proj[c2, 0] / z2, verts_proj[c2, 1] / z2
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    if area == 0.0:
        return False
    w0 = ((x1 - xn) * (y2 - yn) - (x2 - xn) * (y1 - yn)) / area
    w1 = ((x2 - xn) * (y0 - yn) - (x0 - xn) * (y2 - yn)) / area
    w2 = 1.0 - w0 - w1
    if w0 < 0.0 or w1 < 0.0 or w2 < 0.0:
        return False
    return 1.0 / (w0 / z0 + w1 / z1 + w2 / z2) < z_max


@njit(cache=True)
def _ray_plane_depth(verts_proj, c0, c1, c2, xn, yn):
    """Depth at which the projector ray (xn, yn, 1) meets the plane of triangle (c0, c1, c2); inf if parallel."""
    e1x = verts_proj[c1, 0] - verts_proj[c0, 0]
    e1y = verts_proj[c1, 1] - verts_proj[c0, 1]
    e1z = verts_proj[c1, 2] - verts_proj[c0, 2]
    e2x = verts_proj[c2, 0] - verts_proj[c0, 0]
    e2y = verts_proj[c2, 1] - verts_proj[c0, 1]
    e2z = verts_proj[c2, 2] - verts_proj[c0, 2]
    mx = e1y * e2z - e1z * e2y
    my = e1z * e2x - e1x * e2z
    mz = e1x * e2y - e1y * e2x
    den = mx * xn + my * yn + mz
    if den == 0.0:
        return math.inf
    z = (mx * verts_proj[c0, 0] + my * verts_proj[c0, 1] + mz * verts_proj[c0, 2]) / den
    return z if z > 0.0 else math.inf


class _CameraHits(NamedTuple):
    """What the camera's z-buffer found per pixel: its ray ``(ray_x, ray_y, 1)`` (H, W), the depth (H, W) mm,
    the triangle hit (H, W) int32 (-1: none) and the hit's barycentric weights (H, W, 3)."""

    ray_x: np.ndarray
    ray_y: np.ndarray
    depth: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray


class _ShadedMesh(NamedTuple):
    """The mesh as the shader reads it: faces (F, 3), the CSR lists of the triangles round each vertex
    (``vt_start``, ``vt_tris``, :func:`_vertex_triangles`), vertex normals (V, 3) and albedo (V,), and the
    vertices in the projector frame (V, 3) mm."""

    faces: np.ndarray
    vt_start: np.ndarray
    vt_tris: np.ndarray
    vertex_normals: np.ndarray
    albedo: np.ndarray
    verts_proj: np.ndarray


class _ProjectorModel(NamedTuple):
    """The projector: pose ``X_p = rotation X_c + translation`` (mm), its centre in the camera frame (3,) mm,
    its camera matrix (3, 3), OpenCV distortion (5,) and image width and height (px)."""

    rotation: np.ndarray
    translation: np.ndarray
    center: np.ndarray
    matrix: np.ndarray
    distortion: np.ndarray
    width: float
    height: float


class _ShadowMap(NamedTuple):
    """The projector's shadow map: the first triangle (Hs, Ws) int32 (-1: none) and its depth (Hs, Ws) mm per
    texel, texel (0, 0) at normalized (x0, y0), texels (dx, dy) apart."""

    triangle: np.ndarray
    depth: np.ndarray
    x0: float
    y0: float
    dx: float
    dy: float


class _Shading(NamedTuple):
    """The shader's outputs, the arrays of :class:`rig.sim.render.PixelGeometry` of the same names (written
    where seen)."""

    xyz: np.ndarray
    normal: np.ndarray
    uv: np.ndarray
    in_frame: np.ndarray
    lit: np.ndarray
    albedo: np.ndarray
    irradiance: np.ndarray


@njit(cache=True, inline="always")
def _shares_vertex(c0, c1, c2, a0, a1, a2):
    """Do triangles (c0, c1, c2) and (a0, a1, a2) share a vertex?"""
    return (c0 == a0 or c0 == a1 or c0 == a2 or c1 == a0 or c1 == a1 or c1 == a2
            or c2 == a0 or c2 == a1 or c2 == a2)


@njit(cache=True)
def _corner_triangles_hit(faces, vt_start, vt_tris, verts_proj, c0, c1, c2, a0, a1, a2, xn, yn, z_max):
    """Does the projector ray (xn, yn, 1) cross, nearer than ``z_max``, one of the triangles round the corners
    c0, c1, c2 that shares no vertex with the point's own triangle (a0, a1, a2)?"""
    for c in (c0, c1, c2):
        for q in range(vt_start[c], vt_start[c + 1]):
            o2 = vt_tris[q]
            d0, d1, d2 = faces[o2, 0], faces[o2, 1], faces[o2, 2]
            if _shares_vertex(d0, d1, d2, a0, a1, a2):
                continue
            if _ray_hits(verts_proj, d0, d1, d2, xn, yn, z_max):
                return True
    return False


@njit(cache=True, inline="always")
def _surface_normal(vertex_normals, a0, a1, a2, b0, b1, b2, X, Y, Z):
    """The unit normal at barycentric (b0, b1, b2) of triangle (a0, a1, a2), interpolated from the vertex
    normals and turned towards the camera (the point is (X, Y, Z), camera frame)."""
    nx = b0 * vertex_normals[a0, 0] + b1 * vertex_normals[a1, 0] + b2 * vertex_normals[a2, 0]
    ny = b0 * vertex_normals[a0, 1] + b1 * vertex_normals[a1, 1] + b2 * vertex_normals[a2, 1]
    nz = b0 * vertex_normals[a0, 2] + b1 * vertex_normals[a1, 2] + b2 * vertex_normals[a2, 2]
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nn > 0.0:
        nx, ny, nz = nx / nn, ny / nn, nz / nn
    if nx * X + ny * Y + nz * Z > 0.0:  # turn it towards the camera
        nx, ny, nz = -nx, -ny, -nz
    return nx, ny, nz


@njit(cache=True)
def _shade_geometry(hits, mesh, projector, smap, near, bias, ref_dist, out):
    """Shade every camera pixel whose ray hits the mesh into ``out``: its point, normal and albedo; its
    projector pixel; whether it is inside the projector's frame, facing it and not in shadow (lit); and its
    irradiance ``albedo * cos(i) * (d_ref / d)^2``.

    The groups' arrays are taken out once, here, and helpers called per pixel or texel get at most the few
    arrays they read: numba counts references to the arrays an inlined helper or a tuple field hands over,
    which inside these loops would cost more than the shading.
    """
    ray_x, ray_y, depth, tri, bary = hits
    faces, vt_start, vt_tris, vertex_normals, albedo_v, verts_proj = mesh
    rot, trans, proj_center, kp, dp, proj_w, proj_h = projector
    smap_tri, smap_depth, sx0, sy0, sdx, sdy = smap
    xyz, normal, uv, in_frame, lit, albedo, irradiance = out
    h, w = ray_x.shape
    fx, skew, cx, fy, cy = kp[0, 0], kp[0, 1], kp[0, 2], kp[1, 1], kp[1, 2]
    k1, k2, p1, p2, k3 = dp[0], dp[1], dp[2], dp[3], dp[4]
    sh, sw = smap_tri.shape
    for i in range(h):
        for j in range(w):
            t = tri[i, j]
            if t < 0:
                continue
            z = depth[i, j]
            X = ray_x[i, j] * z
            Y = ray_y[i, j] * z
            Z = z
            xyz[i, j, 0], xyz[i, j, 1], xyz[i, j, 2] = X, Y, Z
            a0, a1, a2 = faces[t, 0], faces[t, 1], faces[t, 2]
            b0, b1, b2 = bary[i, j, 0], bary[i, j, 1], bary[i, j, 2]
            nx, ny, nz = _surface_normal(vertex_normals, a0, a1, a2, b0, b1, b2, X, Y, Z)
            normal[i, j, 0], normal[i, j, 1], normal[i, j, 2] = nx, ny, nz
            alb = b0 * albedo_v[a0] + b1 * albedo_v[a1] + b2 * albedo_v[a2]
            albedo[i, j] = alb
            # the point in the projector frame
            px = rot[0, 0] * X + rot[0, 1] * Y + rot[0, 2] * Z + trans[0]
            py = rot[1, 0] * X + rot[1, 1] * Y + rot[1, 2] * Z + trans[1]
            pz = rot[2, 0] * X + rot[2, 1] * Y + rot[2, 2] * Z + trans[2]
            if pz < near:
                continue
            xn, yn = px / pz, py / pz
            xd, yd = _distort(xn, yn, k1, k2, p1, p2, k3)
            u = fx * xd + skew * yd + cx
            v = fy * yd + cy
            uv[i, j, 0], uv[i, j, 1] = u, v
            if u < -0.5 or u > proj_w - 0.5 or v < -0.5 or v > proj_h - 0.5:
                continue
            in_frame[i, j] = True
            # facing the projector?
            lx, ly, lz = proj_center[0] - X, proj_center[1] - Y, proj_center[2] - Z
            dist = math.sqrt(lx * lx + ly * ly + lz * lz)
            cos_i = (nx * lx + ny * ly + nz * lz) / dist
            if cos_i <= 0.0:
                continue
            # shadow: is a triangle other than the point's own (or a neighbour) on the projector
            # ray in front of it? Candidates are the first triangles of the 3x3 shadow-map texels
            # round the ray, each tested exactly against the ray; a point whose whole
            # neighbourhood is covered by nearer surfaces is in shadow too.
            sj = int(math.floor((xn - sx0) / sdx + 0.5))
            si = int(math.floor((yn - sy0) / sdy + 0.5))
            shadowed = False
            covered = True
            occluder_gap = max(bias, 1.0)
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    ii, jj = si + di, sj + dj
                    if not (0 <= ii < sh and 0 <= jj < sw):
                        covered = False
                        continue
                    o = smap_tri[ii, jj]
                    if o < 0 or o == t:
                        covered = False
                        continue
                    c0, c1, c2 = faces[o, 0], faces[o, 1], faces[o, 2]
                    if _shares_vertex(c0, c1, c2, a0, a1, a2) or smap_depth[ii, jj] >= pz - bias:
                        covered = False
                        continue
                    if _ray_hits(verts_proj, c0, c1, c2, xn, yn, pz - bias):
                        shadowed = True
                        break
                    # the ray may cross a neighbour of the stored triangle instead (small or
                    # steep triangles): if the stored triangle's plane lies well in front of the
                    # point along the ray (an occluding surface, not the point's own surface
                    # seen beside it), test the triangles round its corners
                    if _ray_plane_depth(verts_proj, c0, c1, c2, xn, yn) >= pz - occluder_gap:
                        continue
                    if _corner_triangles_hit(faces, vt_start, vt_tris, verts_proj, c0, c1, c2, a0, a1, a2, xn,
                                             yn, pz - bias):
                        shadowed = True
                        break
                if shadowed:
                    break
            shadowed = shadowed or covered
            if shadowed:
                continue
            lit[i, j] = True
            irradiance[i, j] = alb * cos_i * (ref_dist / dist) ** 2


@njit(cache=True)
def _shade_images(lit, uv, irradiance, albedo, emitted, mixing, k_ambient, k_projector, out):
    """out[m] = k_ambient * albedo + k_projector * irradiance * sum_k mixing[m, k] * E_k(u, v), E_k sampled
    bilinearly (centres at integers, edges clamped) at each lit pixel's projector coordinates."""
    n, hp, wp = emitted.shape
    n_out = mixing.shape[0]
    h, w = lit.shape
    sample = np.empty(n)
    for i in range(h):
        for j in range(w):
            base = k_ambient * albedo[i, j]
            if not lit[i, j]:
                for m in range(n_out):
                    out[m, i, j] = base
                continue
            uu = min(max(uv[i, j, 0], 0.0), wp - 1.0)
            vv = min(max(uv[i, j, 1], 0.0), hp - 1.0)
            j0 = int(math.floor(uu))
            i0 = int(math.floor(vv))
            j1 = min(j0 + 1, wp - 1)
            i1 = min(i0 + 1, hp - 1)
            fu = uu - j0
            fv = vv - i0
            for k in range(n):
                top = emitted[k, i0, j0] * (1.0 - fu) + emitted[k, i0, j1] * fu
                bot = emitted[k, i1, j0] * (1.0 - fu) + emitted[k, i1, j1] * fu
                sample[k] = top * (1.0 - fv) + bot * fv
            light = k_projector * irradiance[i, j]
            for m in range(n_out):
                acc = 0.0
                for k in range(n):
                    acc += mixing[m, k] * sample[k]
                out[m, i, j] = base + light * acc


@njit(cache=True)
def _add_noise(signal, z, read_var, shot_per_dn, out):
    """out = clip(rint(signal + sqrt(read_var + shot_per_dn * max(signal, 0)) * z), 0, 255) as uint8."""
    flat_s = signal.reshape(-1)
    flat_z = z.reshape(-1)
    flat_o = out.reshape(-1)
    for q in range(flat_s.shape[0]):
        sg = flat_s[q]
        sd = math.sqrt(read_var + shot_per_dn * max(sg, 0.0))
        v = np.rint(sg + sd * flat_z[q])
        flat_o[q] = np.uint8(min(max(v, 0.0), 255.0))
