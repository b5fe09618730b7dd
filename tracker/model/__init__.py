"""The face model: coarse and fine meshes, regions, parameters, landmarks.

The numerical core of the tracker; imports nothing from ``rig``.
"""

from tracker.model.deformation import (
    DEFAULT_PARAMETERS,
    FaceModel,
    ModelEvaluation,
    ParameterSpec,
    build_face_model,
    face_frame,
    rotation_about_axis,
)
from tracker.model.mesh import MeshError, Subdivision, check_mesh, loop_subdivision, subdivide, vertex_normals
from tracker.model.meshfile import MeshFileError, read_mesh, read_ply, write_obj, write_ply
from tracker.model.template import INNER_FACE_LANDMARKS, FaceTemplate, TemplateError, generic_face, load_template

__all__ = [
    "DEFAULT_PARAMETERS",
    "FaceModel",
    "FaceTemplate",
    "INNER_FACE_LANDMARKS",
    "MeshError",
    "MeshFileError",
    "ModelEvaluation",
    "ParameterSpec",
    "Subdivision",
    "TemplateError",
    "build_face_model",
    "check_mesh",
    "face_frame",
    "generic_face",
    "load_template",
    "loop_subdivision",
    "read_mesh",
    "read_ply",
    "rotation_about_axis",
    "subdivide",
    "vertex_normals",
    "write_obj",
    "write_ply",
]
