"""Face templates: the coarse and fine meshes, landmarks and regions.

A :class:`FaceTemplate` is what the tracker deforms: a coarse control mesh
(about 1K nodes), its twice Loop-subdivided fine mesh (about 16K nodes) as a
fixed sparse matrix of the coarse nodes, iBUG-68 landmarks as fine-mesh vertex
indices and a region label per coarse node. :func:`generic_face` builds the
one shipped in code; :func:`load_template` reads a lab's own face (OBJ or PLY
mesh plus a JSON file of landmarks and regions).

Template JSON (``face.json`` beside ``face.obj`` by default)::

    {
      "landmarks": {"31": 512, "49": 830, "55": 845, ...},
      "regions": {"nose": [1, 2, 3, ...], "upper_lip": [...], ...}
    }

``landmarks`` maps iBUG-68 numbers (1-based, as strings) to vertex indices
(0-based) of the given mesh; ``regions`` maps region names to vertex indices
(the names the default parameters use are in
:data:`tracker.model.generic.REGION_NAMES`; vertices in no region are
"rigid"). ``regions`` may be left out: every parameter then acts through its
distance falloff alone.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import numpy as np
import scipy.sparse as sp

from tracker.model.generic import REGION_NAMES, generic_coarse_mesh, generic_landmarks_2d, generic_regions
from tracker.model.mesh import MeshError, check_mesh, subdivide
from tracker.model.meshfile import read_mesh

__all__ = ["TemplateError", "FaceTemplate", "generic_face", "load_template", "INNER_FACE_LANDMARKS"]

#: The 51 inner-face iBUG landmarks: brows, nose, eyes, mouth (no jaw line).
INNER_FACE_LANDMARKS = tuple(range(18, 69))


class TemplateError(ValueError):
    """A face template that can't be used for tracking."""


@dataclass(frozen=True, eq=False)
class FaceTemplate:
    """A face mesh at two resolutions with landmarks and regions.

    Attributes
    ----------
    coarse_vertices : (Nc, 3) float64, mm, model frame (x right, y down,
        z away from the camera; the face looks at -z)
    coarse_faces : (Fc, 3) int64
    fine_faces : (Ff, 3) int64
    subdivision : scipy.sparse.csr_matrix (Nf, Nc)
        ``fine_vertices = subdivision @ coarse_vertices``; fine vertex ``i < Nc``
        is the image of coarse vertex ``i``.
    landmarks : Mapping[int, int]
        iBUG-68 number (1-based) -> fine-mesh vertex index.
    region_names : tuple of str
    region_labels : (Nc,) int64, index into ``region_names``
    name : str
    """

    coarse_vertices: np.ndarray
    coarse_faces: np.ndarray
    fine_faces: np.ndarray
    subdivision: sp.csr_matrix
    landmarks: Mapping[int, int]
    region_names: tuple[str, ...]
    region_labels: np.ndarray
    name: str = "template"

    @property
    def n_coarse(self) -> int:
        return int(self.coarse_vertices.shape[0])

    @property
    def n_fine(self) -> int:
        return int(self.subdivision.shape[0])

    @property
    def fine_vertices(self) -> np.ndarray:
        """(Nf, 3) float64, mm: the subdivided rest mesh."""
        return np.asarray(self.subdivision @ self.coarse_vertices)

    @property
    def landmark_numbers(self) -> tuple[int, ...]:
        return tuple(sorted(self.landmarks))

    def landmark_indices(self, numbers=None) -> np.ndarray:
        """Fine-mesh vertex indices of the given iBUG numbers (all when None)."""
        numbers = self.landmark_numbers if numbers is None else tuple(numbers)
        missing = [n for n in numbers if n not in self.landmarks]
        if missing:
            raise TemplateError(f"landmarks: the template {self.name!r} has no landmarks {missing}")
        return np.array([self.landmarks[n] for n in numbers], dtype=np.int64)


def _freeze(*arrays):
    for a in arrays:
        a.setflags(write=False)


def _check_landmarks(landmarks: Mapping, n_vertices: int, name: str) -> dict[int, int]:
    if not landmarks:
        raise TemplateError(f"template {name!r}: expected iBUG-68 landmarks (number -> vertex index), got none; "
                            "tracking needs at least the inner-face landmarks to initialise")
    out: dict[int, int] = {}
    for key, value in landmarks.items():
        try:
            number = int(key)
        except (TypeError, ValueError) as exc:
            raise TemplateError(f"template {name!r} landmarks: expected iBUG numbers 1..68 as keys, got {key!r}") from exc
        if not 1 <= number <= 68:
            raise TemplateError(f"template {name!r} landmarks: expected iBUG numbers 1..68, got {number}")
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TemplateError(f"template {name!r} landmark {number}: expected a vertex index, got {value!r}")
        if not 0 <= int(value) < n_vertices:
            raise TemplateError(f"template {name!r} landmark {number}: expected a vertex index in "
                                f"[0, {n_vertices - 1}], got {value}")
        out[number] = int(value)
    return out


def _build(vertices, faces, landmarks_coarse: Mapping[int, int], region_names, region_labels,
           name: str, subdivisions: int, landmarks_fine: Mapping[int, int] | None = None) -> FaceTemplate:
    v, f = check_mesh(vertices, faces, name=f"template {name!r}")
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    if not used.all():
        raise TemplateError(f"template {name!r}: expected every vertex to belong to a triangle, "
                            f"{int((~used).sum())} are isolated (first: {int(np.flatnonzero(~used)[0])})")
    try:
        sub = subdivide(f, len(v), subdivisions)
    except MeshError as exc:
        raise TemplateError(f"template {name!r}: {exc}") from exc
    lm = dict(landmarks_fine) if landmarks_fine is not None else _check_landmarks(landmarks_coarse, len(v), name)
    labels = np.asarray(region_labels, dtype=np.int64).copy()
    matrix = sub.matrix.tocsr()
    _freeze(v, f, sub.faces, labels)
    return FaceTemplate(coarse_vertices=v, coarse_faces=f, fine_faces=sub.faces, subdivision=matrix,
                        landmarks=MappingProxyType(lm), region_names=tuple(region_names),
                        region_labels=labels, name=name)


@lru_cache(maxsize=1)
def generic_face() -> FaceTemplate:
    """The generic face built in code (about 1.05K coarse and 16K fine nodes, 68 landmarks, 12 regions)."""
    vertices, faces = generic_coarse_mesh()
    up = -vertices[:, 1]
    labels = generic_regions(vertices[:, 0], up)
    sub = subdivide(faces, len(vertices), 2)
    fine = sub.matrix @ vertices
    landmarks = {}
    for number, (x, u) in generic_landmarks_2d().items():
        d = (fine[:, 0] - x) ** 2 + (-fine[:, 1] - u) ** 2
        landmarks[number] = int(np.argmin(d))
    return _build(vertices, faces, {}, REGION_NAMES, labels, "generic", 2, landmarks_fine=landmarks)


def load_template(mesh_path: str | Path, meta_path: str | Path | None = None, subdivisions: int = 2) -> FaceTemplate:
    """Load a lab's own face template.

    Parameters
    ----------
    mesh_path : path to an .obj or .ply triangle mesh (mm), the coarse mesh,
        in the model frame (x right, y down, looking at -z) or any frame: the
        first frame's landmarks align it.
    meta_path : path to the template JSON (see the module docstring); by
        default the mesh path with the suffix ``.json``.
    subdivisions : int
        Loop subdivision steps from the given mesh to the fine mesh (2 for a
        ~1K-node mesh; 0 to track the given mesh itself at one resolution).

    Returns
    -------
    FaceTemplate

    Raises
    ------
    TemplateError
        A missing or unreadable JSON, no landmarks, landmark numbers outside
        1..68, vertex indices out of range, a non-manifold mesh.
    """
    mesh_path = Path(mesh_path)
    meta_path = mesh_path.with_suffix(".json") if meta_path is None else Path(meta_path)
    vertices, faces = read_mesh(mesh_path)
    if not meta_path.is_file():
        raise TemplateError(f"template {mesh_path}: expected its landmarks and regions in {meta_path}, "
                            "no such file")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise TemplateError(f"template JSON {meta_path}: not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise TemplateError(f"template JSON {meta_path}: expected an object with 'landmarks', got {type(meta).__name__}")
    landmarks = meta.get("landmarks") or {}
    if not isinstance(landmarks, dict):
        raise TemplateError(f"template JSON {meta_path}: 'landmarks' must be an object number -> vertex index")
    names = ["rigid"]
    labels = np.zeros(len(vertices), dtype=np.int64)
    regions = meta.get("regions") or {}
    if not isinstance(regions, dict):
        raise TemplateError(f"template JSON {meta_path}: 'regions' must be an object name -> vertex indices")
    for region, idx in regions.items():
        idx = np.asarray(idx)
        if idx.size and (not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() >= len(vertices)):
            raise TemplateError(f"template JSON {meta_path}: region {region!r}: expected vertex indices in "
                                f"[0, {len(vertices) - 1}], got {idx.ravel()[:5].tolist()}...")
        if region not in names:
            names.append(region)
        labels[idx.astype(np.int64)] = names.index(region)
    return _build(vertices, faces, landmarks, names, labels, mesh_path.stem, subdivisions)
