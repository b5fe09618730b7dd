"""Triangle-mesh operations the face model needs: normals, edges, Loop subdivision.

Loop subdivision is written as a sparse matrix, so that a subdivided mesh is a
fixed linear combination of the control mesh: ``fine = S @ coarse``. Two
subdivisions of a ~1K-node coarse face give the ~16K-node fine face of the
hierarchical tracker (Huang et al. 2004), and the same matrix carries any
coarse deformation (and its Jacobian) to the fine mesh.

References
----------
C. Loop, *Smooth subdivision surfaces based on triangles*, MSc thesis, 1987;
J. Warren's simplified vertex weights; boundary rules of Hoppe et al. 1994.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = [
    "MeshError",
    "Subdivision",
    "check_mesh",
    "vertex_normals",
    "unique_edges",
    "loop_subdivision",
    "subdivide",
    "boundary_vertices",
]


class MeshError(ValueError):
    """A mesh that the face model can't use."""


def check_mesh(vertices, faces, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Validate and convert a triangle mesh.

    Parameters
    ----------
    vertices : (N, 3) array_like, mm
    faces : (F, 3) array_like of int, indices into ``vertices``
    name : str
        Named in error messages.

    Returns
    -------
    vertices : (N, 3) float64 (a copy)
    faces : (F, 3) int64 (a copy)
    """
    v = np.array(vertices, dtype=np.float64, copy=True)
    f = np.array(faces, copy=True)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise MeshError(f"{name} vertices: expected an (N, 3) array with N >= 3, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise MeshError(f"{name} vertices: expected finite coordinates, got {int((~np.isfinite(v)).any(1).sum())} "
                        "vertices with NaN or inf")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
        raise MeshError(f"{name} faces: expected an (F, 3) array of triangles, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.equal(np.mod(f, 1), 0)):
            raise MeshError(f"{name} faces: expected integer vertex indices, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise MeshError(f"{name} faces: expected indices in [0, {v.shape[0] - 1}], got [{f.min()}, {f.max()}]")
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if degenerate.any():
        raise MeshError(f"{name} faces: expected triangles of three distinct vertices, got {int(degenerate.sum())} "
                        f"degenerate ones (first: face {int(np.flatnonzero(degenerate)[0])})")
    return v, f


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Parameters
    ----------
    vertices : (N, 3) float, mm
    faces : (F, 3) int

    Returns
    -------
    (N, 3) float64 unit normals, oriented by the faces' winding (right hand).
    Isolated vertices get (0, 0, 0).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges and, for each face corner, its edge index.

    Returns
    -------
    edges : (E, 2) int64, sorted pairs (a < b)
    face_edges : (F, 3) int64, edge index of (f0 f1), (f1 f2), (f2 f0)
    """
    f = np.asarray(faces, dtype=np.int64)
    half = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
    half = np.sort(half, axis=1)
    edges, inverse = np.unique(half, axis=0, return_inverse=True)
    return edges, inverse.reshape(-1, 3)


def boundary_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(N,) bool: vertices on an edge that belongs to one face only."""
    edges, face_edges = unique_edges(faces)
    count = np.bincount(face_edges.ravel(), minlength=len(edges))
    flag = np.zeros(n_vertices, dtype=bool)
    flag[edges[count == 1].ravel()] = True
    return flag


@dataclass(frozen=True)
class Subdivision:
    """One or more Loop subdivision steps as a sparse matrix.

    Attributes
    ----------
    matrix : scipy.sparse.csr_matrix, (N_fine, N_coarse)
        ``fine_vertices = matrix @ coarse_vertices``. The first ``N_coarse``
        fine vertices are the (smoothed) images of the coarse vertices, in the
        same order.
    faces : (F_fine, 3) int64
        Triangles of the fine mesh.
    """

    matrix: sp.csr_matrix
    faces: np.ndarray


def loop_subdivision(faces: np.ndarray, n_vertices: int) -> Subdivision:
    """One Loop subdivision step of a manifold triangle mesh (with boundary).

    Parameters
    ----------
    faces : (F, 3) int
    n_vertices : int

    Returns
    -------
    Subdivision
        ``matrix`` of shape (n_vertices + E, n_vertices), ``faces`` (4F, 3).

    Raises
    ------
    MeshError
        On an edge shared by more than two triangles, or a boundary vertex that
        does not have exactly two boundary neighbours (a "bowtie").
    """
    f = np.asarray(faces, dtype=np.int64)
    n = int(n_vertices)
    edges, face_edges = unique_edges(f)
    n_edges = len(edges)
    count = np.bincount(face_edges.ravel(), minlength=n_edges)
    if count.max() > 2:
        bad = edges[np.argmax(count)]
        raise MeshError(f"faces: expected a manifold mesh (each edge in at most 2 triangles), edge {bad.tolist()} "
                        f"is in {int(count.max())}")
    # Opposite vertex of each face corner edge: edge (f0 f1) -> f2, (f1 f2) -> f0, (f2 f0) -> f1.
    opposite = f[:, [2, 0, 1]]
    is_boundary_edge = count == 1

    rows, cols, vals = [], [], []
    # Edge points.
    e_idx = np.arange(n_edges)
    inner = ~is_boundary_edge
    for k in range(2):
        rows.append(n + e_idx)
        cols.append(edges[:, k])
        vals.append(np.where(inner, 3.0 / 8.0, 0.5))
    rows.append(n + face_edges.ravel())
    cols.append(opposite.ravel())
    vals.append(np.where(inner[face_edges.ravel()], 1.0 / 8.0, 0.0))

    # Vertex points.
    valence = np.bincount(edges.ravel(), minlength=n).astype(np.float64)
    boundary_v = np.zeros(n, dtype=bool)
    boundary_v[edges[is_boundary_edge].ravel()] = True
    b_edges = edges[is_boundary_edge]
    b_valence = np.bincount(b_edges.ravel(), minlength=n)
    bad = boundary_v & (b_valence != 2)
    if bad.any():
        raise MeshError(f"faces: expected each boundary vertex to have 2 boundary neighbours, vertex "
                        f"{int(np.flatnonzero(bad)[0])} has {int(b_valence[np.flatnonzero(bad)[0]])} (a bowtie)")
    with np.errstate(divide="ignore", invalid="ignore"):
        beta = np.where(valence > 3, 3.0 / (8.0 * valence), 3.0 / 16.0)
    self_w = np.where(boundary_v, 0.75, 1.0 - valence * beta)
    self_w[valence == 0] = 1.0
    rows.append(np.arange(n))
    cols.append(np.arange(n))
    vals.append(self_w)
    # Interior neighbours: beta each; boundary vertices: 1/8 to each boundary neighbour only.
    for a, b in ((0, 1), (1, 0)):
        va, vb = edges[:, a], edges[:, b]
        w = np.where(boundary_v[va], np.where(is_boundary_edge, 1.0 / 8.0, 0.0), beta[va])
        rows.append(va)
        cols.append(vb)
        vals.append(w)
    rows = np.concatenate(rows)
    cols = np.concatenate(cols)
    vals = np.concatenate(vals)
    keep = vals != 0
    matrix = sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n + n_edges, n))

    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    ab, bc, ca = (n + face_edges[:, k] for k in range(3))
    new_faces = np.concatenate([
        np.stack([a, ab, ca], 1),
        np.stack([ab, b, bc], 1),
        np.stack([ca, bc, c], 1),
        np.stack([ab, bc, ca], 1),
    ])
    return Subdivision(matrix=matrix, faces=new_faces)


def subdivide(faces: np.ndarray, n_vertices: int, levels: int = 2) -> Subdivision:
    """``levels`` Loop subdivision steps composed into one sparse matrix.

    Parameters
    ----------
    faces : (F, 3) int
    n_vertices : int
    levels : int, >= 0

    Returns
    -------
    Subdivision
        ``matrix`` (N_fine, n_vertices), ``faces`` (4**levels F, 3).
    """
    if int(levels) != levels or levels < 0:
        raise MeshError(f"levels: expected a non-negative integer, got {levels!r}")
    matrix = sp.identity(int(n_vertices), format="csr")
    f = np.asarray(faces, dtype=np.int64)
    for _ in range(int(levels)):
        step = loop_subdivision(f, matrix.shape[0])
        matrix = (step.matrix @ matrix).tocsr()
        f = step.faces
    matrix.eliminate_zeros()
    matrix.sort_indices()
    return Subdivision(matrix=matrix, faces=f)
