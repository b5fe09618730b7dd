"""Evaluation of a tracked sequence against ground-truth markers.

Markers are attached to the tracked fine mesh in the first frame (the closest
point on its triangles to each true marker position: a triangle and
barycentric coordinates) and followed through the sequence by those
correspondences; their error in frame ``t`` is the distance to the true
marker position. This is how the paper validates with attached markers
(its Figures 5-8). The texture check of its Figure 3 carries the first frame's
texture by the same correspondences to every frame and compares it with the
texture captured there.

References
----------
X. Huang, S. Zhang, Y. Wang, D. Metaxas, D. Samaras, *A hierarchical framework
for high resolution facial expression tracking*, IEEE CVPR Workshop on
Articulated and Nonrigid Motion, 2004 (Sec. 5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["MarkerAttachment", "attach_markers", "marker_positions", "MarkerErrors", "marker_errors",
           "closest_points_on_mesh", "texture_check", "TextureCheck", "write_figures"]


@dataclass(frozen=True)
class MarkerAttachment:
    """Points on a mesh: ``triangles`` (M,) int64 and ``barycentric`` (M, 3) float64."""

    triangles: np.ndarray
    barycentric: np.ndarray


def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles (a, b, c) to points p, all (N, 3); returns points and barycentric (N, 3)."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
    bary = np.stack([1 - v - w, v, w], axis=1)
    # Regions outside the face (Ericson, Real-Time Collision Detection, 5.1.5).
    cases = [
        ((d1 <= 0) & (d2 <= 0), lambda: np.stack([np.ones_like(d1), 0 * d1, 0 * d1], 1)),
        ((d3 >= 0) & (d4 <= d3), lambda: np.stack([0 * d1, np.ones_like(d1), 0 * d1], 1)),
        ((d6 >= 0) & (d5 <= d6), lambda: np.stack([0 * d1, 0 * d1, np.ones_like(d1)], 1)),
    ]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    edge_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    bary = np.where(edge_bc[:, None], np.stack([0 * d1, 1 - t_bc, t_bc], 1), bary)
    bary = np.where(edge_ac[:, None], np.stack([1 - t_ac, 0 * d1, t_ac], 1), bary)
    bary = np.where(edge_ab[:, None], np.stack([1 - t_ab, t_ab, 0 * d1], 1), bary)
    for mask, value in reversed(cases):
        bary = np.where(mask[:, None], value(), bary)
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return q, bary


def closest_points_on_mesh(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                           k: int = 8) -> tuple[MarkerAttachment, np.ndarray]:
    """Closest points on a triangle mesh (among the triangles around the ``k`` nearest vertices).

    Returns
    -------
    attachment : MarkerAttachment
    distance : (M,) float64, mm
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(v), axis=1)
    tree = cKDTree(v[ok])
    idx_ok = np.flatnonzero(ok)
    _, near = tree.query(p, k=min(k, len(idx_ok)))
    near = idx_ok[np.atleast_2d(near)]
    # vertex -> incident faces
    order = np.argsort(f.ravel(), kind="stable")
    starts = np.searchsorted(f.ravel()[order], np.arange(len(v) + 1))
    tris_out = np.zeros(len(p), dtype=np.int64)
    bary_out = np.zeros((len(p), 3))
    dist_out = np.full(len(p), np.inf)
    for m in range(len(p)):
        cand = np.unique(np.concatenate([order[starts[j]:starts[j + 1]] // 3 for j in near[m]]))
        tri = f[cand]
        q, bary = _closest_on_triangles(np.repeat(p[m:m + 1], len(cand), 0), v[tri[:, 0]], v[tri[:, 1]],
                                        v[tri[:, 2]])
        d = np.linalg.norm(q - p[m], axis=1)
        best = int(np.nanargmin(d))
        tris_out[m], bary_out[m], dist_out[m] = cand[best], bary[best], d[best]
    return MarkerAttachment(triangles=tris_out, barycentric=bary_out), dist_out


def attach_markers(vertices: np.ndarray, faces: np.ndarray, markers: np.ndarray) -> MarkerAttachment:
    """Attach markers (M, 3) to the mesh (first frame): the closest point on its triangles."""
    attachment, _ = closest_points_on_mesh(vertices, faces, markers)
    return attachment


def marker_positions(vertices: np.ndarray, faces: np.ndarray, attachment: MarkerAttachment) -> np.ndarray:
    """(M, 3) positions of attached markers on (possibly deformed) vertices of the same mesh."""
    tri = np.asarray(faces)[attachment.triangles]
    v = np.asarray(vertices, dtype=np.float64)
    return np.einsum("mk,mkj->mj", attachment.barycentric, v[tri])


@dataclass(frozen=True)
class MarkerErrors:
    """Marker errors of a tracked sequence.

    Attributes
    ----------
    names : tuple of str
    tracked : (T, M, 3) float64, mm, markers carried by the tracked mesh
    truth : (T, M, 3) float64, mm
    error : (T, M) float64, mm, 3D distance (NaN in failed frames)
    attach_distance : (M,) float64, mm, distance of each true marker to the
        first frame's tracked surface
    """

    names: tuple
    tracked: np.ndarray
    truth: np.ndarray
    error: np.ndarray
    attach_distance: np.ndarray

    @property
    def rms_per_marker(self) -> np.ndarray:
        """(M,) RMS over the frames after the first."""
        return np.sqrt(np.nanmean(self.error[1:] ** 2, axis=0))

    @property
    def rms(self) -> float:
        """RMS over all markers and the frames after the first."""
        return float(np.sqrt(np.nanmean(self.error[1:] ** 2)))


def marker_errors(vertices: np.ndarray, faces: np.ndarray, truth: np.ndarray, names=()) -> MarkerErrors:
    """Marker errors of tracked meshes.

    Parameters
    ----------
    vertices : (T, N, 3) float, mm, the tracked fine mesh per frame
    faces : (F, 3) int
    truth : (T, M, 3) float, mm, the true marker trajectories
    names : sequence of M str

    Returns
    -------
    MarkerErrors
    """
    v = np.asarray(vertices, dtype=np.float64)
    gt = np.asarray(truth, dtype=np.float64)
    if v.ndim != 3 or gt.ndim != 3 or v.shape[0] != gt.shape[0]:
        raise ValueError(f"vertices, truth: expected (T, N, 3) and (T, M, 3) with the same T, got {v.shape} "
                         f"and {gt.shape}")
    attachment, dist = closest_points_on_mesh(v[0], faces, gt[0])
    tracked = np.stack([marker_positions(v[t], faces, attachment) for t in range(len(v))])
    err = np.linalg.norm(tracked - gt, axis=2)
    names = tuple(names) if names else tuple(f"marker {k}" for k in range(gt.shape[1]))
    return MarkerErrors(names=names, tracked=tracked, truth=gt, error=err, attach_distance=dist)


@dataclass(frozen=True)
class TextureCheck:
    """The texture check of the paper's Figure 3.

    Attributes
    ----------
    carried : (T, N) float64, the first frame's texture at each vertex
        (constant: it moves with the correspondences)
    captured : (T, N) float64, each frame's captured texture at the tracked
        vertex position (NaN where the scan has none)
    rms_difference : (T,) float64, RMS of captured - carried over the vertices
        with both values
    """

    carried: np.ndarray
    captured: np.ndarray
    rms_difference: np.ndarray


def _sample_texture(points: np.ndarray, xyz: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """Texture of the scan pixel whose 3D point is nearest to each point (NaN beyond 2 mm)."""
    valid = np.all(np.isfinite(xyz), axis=2) & np.isfinite(texture)
    pts = xyz[valid].astype(np.float64)
    tex = texture[valid].astype(np.float64)
    out = np.full(len(points), np.nan)
    ok = np.all(np.isfinite(points), axis=1)
    if len(pts) == 0 or not ok.any():
        return out
    d, i = cKDTree(pts).query(points[ok], distance_upper_bound=2.0)
    found = np.isfinite(d)
    vals = np.full(ok.sum(), np.nan)
    vals[found] = tex[i[found]]
    out[ok] = vals
    return out


def texture_check(vertices: np.ndarray, scans_xyz, textures) -> TextureCheck:
    """Carry the first frame's texture by the tracked correspondences and compare with each frame's.

    Parameters
    ----------
    vertices : (T, N, 3) tracked fine meshes, mm
    scans_xyz : sequence of T organized scans (H, W, 3)
    textures : sequence of T textures (H, W)

    Returns
    -------
    TextureCheck
    """
    v = np.asarray(vertices, dtype=np.float64)
    captured = np.stack([_sample_texture(v[t], np.asarray(scans_xyz[t]), np.asarray(textures[t]))
                         for t in range(len(v))])
    carried = np.broadcast_to(captured[0], captured.shape).copy()
    diff = captured - carried
    rms = np.sqrt(np.nanmean(diff ** 2, axis=1))
    return TextureCheck(carried=carried, captured=captured, rms_difference=rms)


def write_figures(out_dir, errors: MarkerErrors, title: str = "", texture: TextureCheck | None = None,
                  vertices: np.ndarray | None = None, faces: np.ndarray | None = None) -> list:
    """Write the evaluation figures (PNG, matplotlib Agg) into ``out_dir``; returns the paths.

    - ``markers_<name>.png``: per marker, the tracked and true x, y, z
      trajectories and the 3D error per frame (the paper's Figures 5-8);
    - ``marker_errors.png``: all markers' errors per frame (drift over the
      sequence);
    - ``texture_check.png``: the carried vs captured texture difference per
      frame and, when the meshes are given, the first and last frames' maps.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    frames = np.arange(errors.error.shape[0])
    for m, name in enumerate(errors.names):
        fig, axes = plt.subplots(4, 1, figsize=(7, 8), sharex=True)
        for k, axis in enumerate("xyz"):
            axes[k].plot(frames, errors.truth[:, m, k], "k-", label="true marker")
            axes[k].plot(frames, errors.tracked[:, m, k], "r--", label="tracked")
            axes[k].set_ylabel(f"{axis} (mm)")
        axes[0].legend(loc="best", fontsize=8)
        axes[3].plot(frames, errors.error[:, m], "b-")
        axes[3].set_ylabel("3D error (mm)")
        axes[3].set_xlabel("frame")
        fig.suptitle(f"{title} {name}: RMS {errors.rms_per_marker[m]:.2f} mm".strip())
        fig.tight_layout()
        p = out / f"markers_{name.replace(' ', '_')}.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(p)
    fig, ax = plt.subplots(figsize=(8, 4))
    for m, name in enumerate(errors.names):
        ax.plot(frames, errors.error[:, m], label=name, lw=1)
    ax.set_xlabel("frame")
    ax.set_ylabel("marker error (mm)")
    ax.set_title(f"{title} marker error per frame, RMS {errors.rms:.2f} mm".strip())
    ax.legend(fontsize=6, ncol=3)
    fig.tight_layout()
    p = out / "marker_errors.png"
    fig.savefig(p, dpi=80)
    plt.close(fig)
    paths.append(p)
    if texture is not None:
        n_panels = 3 if vertices is not None and faces is not None else 1
        fig, axes = plt.subplots(1, n_panels, figsize=(5 * n_panels, 4))
        axes = np.atleast_1d(axes)
        axes[0].plot(np.arange(len(texture.rms_difference)), texture.rms_difference, "b-")
        axes[0].set_xlabel("frame")
        axes[0].set_ylabel("RMS texture difference")
        axes[0].set_title("first frame's texture carried vs captured")
        if n_panels == 3:
            v = np.asarray(vertices)
            for ax, t, lab in ((axes[1], 0, "first frame"), (axes[2], len(v) - 1, "last frame: captured - carried")):
                val = texture.captured[t] if t == 0 else texture.captured[t] - texture.carried[t]
                ok = np.isfinite(val) & np.all(np.isfinite(v[t]), axis=1)
                sc = ax.scatter(v[t, ok, 0], v[t, ok, 1], c=val[ok], s=0.5, cmap="gray" if t == 0 else "coolwarm")
                ax.invert_yaxis()
                ax.set_aspect("equal")
                ax.set_title(lab)
                fig.colorbar(sc, ax=ax)
        fig.tight_layout()
        p = out / "texture_check.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(p)
    return paths
