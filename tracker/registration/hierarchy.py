"""The per-frame hierarchy: rigid ICP -> global model -> subdivision -> local FFD.

First frame (:meth:`Tracker.initialize`): the landmarks give a similarity
(Umeyama, with scale) of the template onto the scan; rigid ICP and the global
model refine it; the fine mesh is registered by the multilevel B-spline FFD
with the landmark correspondences as very stiff feature constraints. The
registered fine mesh becomes the subject's rest shape: its least-squares
coarse mesh ``e`` (``subdivision @ e`` closest to it) carries the global
parameters, and what the coarse mesh can't hold is kept as fine detail.

Every later frame (:meth:`Tracker.track`): robust rigid ICP of the previous
frame's model; global tracking of the parameters and pose; the coarse result,
subdivided (with the fine-level lip weights), initializes the fine mesh; the local FFD registers it. Each frame
starts from the model (parameters and pose) of the last good frame, not from
the previous local deformation, so local errors don't accumulate.

What pins a vertex's meaning to the first frame is the texture: with a
texture, both the global stage (on the coarse sites) and the local one
compare each vertex's first-frame texture with the frame's. In the global
stage it fixes the parameters' motion along the surface, which the distance
to the scan can't see (the mouth corners' slide in a smile), so the model
that every frame starts from holds to the first frame instead of carrying
the last frame's error on.

A frame whose residual is far above its neighbours' (or with too few
inliers) is re-run from the rigid stage with a wider search from the neutral
parameters; if that doesn't bring it back it is flagged ``failed``, its
vertices are NaN, and the next frame starts from the last good one.

References
----------
X. Huang, S. Zhang, Y. Wang, D. Metaxas, D. Samaras, *A hierarchical framework
for high resolution facial expression tracking*, IEEE CVPR Workshop on
Articulated and Nonrigid Motion, 2004.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Annotated, Mapping, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt

from tracker.model.deformation import DEFAULT_PARAMETERS, FaceModel, build_face_model
from tracker.model.mesh import subdivide, vertex_normals
from tracker.model.template import FaceTemplate, generic_face
from tracker.registration.ffd import local_registration, texture_residual
from tracker.registration.autoinit import AutoInitConfig, FaceDetection, find_face
from tracker.registration.global_fit import fit_global
from tracker.registration.rigid import rigid_icp, umeyama
from tracker.registration.surface import ScanError, ScanSurface, closest_points, prepare_scan
from tracker.registration.texture import EdgeStretch, TextureTerm, sample_texture, texture_pyramid, vertex_pixels

__all__ = ["TrackerConfig", "FrameResult", "Tracker", "LandmarkError", "NoFaceError", "track_sequence",
           "TrackingResult"]


class LandmarkError(ValueError):
    """First-frame landmarks that can't initialise tracking."""


class NoFaceError(LandmarkError):
    """The automatic initialisation found no face in the scan (``detection`` says why)."""

    def __init__(self, detection: FaceDetection):
        super().__init__(detection.message)
        self.detection = detection


class TrackerConfig(BaseModel):
    """Settings of the hierarchical tracker (mm unless said otherwise)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scan_stride: PositiveInt = Field(2, description="keep every n-th scan pixel (2: ~1 mm from the rig's 0.5 mm)")
    roi_margin_mm: PositiveFloat = Field(25.0, description="scan points kept around the predicted face")
    rigid_iterations: PositiveInt = 20
    rigid_max_distance_mm: PositiveFloat = 10.0
    rigid_trim: float = Field(0.85, gt=0.0, le=1.0)
    rigid_tol: PositiveFloat = Field(1e-4, description="rigid ICP stops when an update moves the face less than "
                                     "about 10 x this (mm at 100 mm lever)")
    global_iterations: PositiveInt = 10
    global_max_distance_mm: PositiveFloat = 8.0
    global_tol: PositiveFloat = 2e-3
    local_spacings_mm: tuple[PositiveFloat, ...] = (16.0, 8.0, 4.0)
    local_iterations: tuple[PositiveInt, ...] = (2, 2, 2)
    local_band_mm: tuple[PositiveFloat, ...] = (5.0, 3.0, 2.0)
    local_alpha: float = Field(0.05, ge=0.0)
    local_texture_mesh_levels: tuple[Annotated[int, Field(ge=0, le=2)], ...] | None = Field(None, description="per local level, the mesh "
                                                               "level whose vertices carry texture samples (0: "
                                                               "coarse nodes, 1: first subdivision, 2: the fine "
                                                               "mesh); None: the finest local level on the fine "
                                                               "mesh, each coarser one a mesh level down")
    init_spacings_mm: tuple[PositiveFloat, ...] = (40.0, 20.0, 10.0, 5.0, 2.5)
    init_iterations: tuple[PositiveInt, ...] = (4, 4, 4, 4, 4)
    init_band_mm: tuple[PositiveFloat, ...] = Field((25.0, 12.0, 8.0, 5.0, 3.0), description="narrow band "
                                                   "per first-frame level: wide enough at the 10 and 5 mm levels "
                                                   "that a region without landmarks (lips in a decoder's hole) or "
                                                   "without the neck below it (the chin) still comes in")
    feature_beta: PositiveFloat = Field(30.0, description="weight of a landmark against one data sample")
    landmark_max_distance_mm: PositiveFloat = Field(5.0, description="a landmark farther from the scan is left out "
                                                    "(named in the first frame's message)")
    min_landmarks: PositiveInt = 6
    landmark_sigma_mm: PositiveFloat = Field(2.0, description="the landmarks' error (per axis) that "
                                             "feature_beta is for: landmarks given with another sigma weigh "
                                             "feature_beta x (landmark_sigma_mm / sigma)^2")
    auto_landmark_sigma_mm: PositiveFloat = Field(5.0, description="the error assumed for automatic landmarks "
                                                  "(the generic template's landmarks after a fit to the scan)")
    autoinit: AutoInitConfig = Field(default_factory=AutoInitConfig, description="the automatic "
                                     "initialisation's settings (first frame without landmarks)")
    failure_factor: PositiveFloat = Field(2.0, description="fail when the residual exceeds this many times the median")
    failure_excess_mm: PositiveFloat = Field(0.15, description="... and exceeds the median by at least this")
    failure_abs_mm: PositiveFloat = Field(1.5, description="fail above this residual whatever the history")
    failure_min_inliers: float = Field(0.3, gt=0.0, le=1.0, description="fail below this share of the fine "
                                       "mesh's samples with a scan point (was 0.5)")
    failure_inlier_ratio: float = Field(0.6, gt=0.0, le=1.0, description="fail below this share of the median "
                                        "inliers (was 0.85: a fringe scan that loses the far cheek to "
                                        "unanchored components drops the share from ~0.7 to ~0.5 while the fit "
                                        "stays at 0.23 mm; rejecting it held the mesh while the head moved on: "
                                        "ICT heads, seed 1, mixed sequence 15.8 mm -> 0.49 mm)")
    failure_motion_mm: PositiveFloat = Field(15.0, description="fail when the mesh jumps farther in one frame")
    failure_window: PositiveInt = 10
    global_rigid: bool = Field(False, description="refine the rigid pose with the global parameters")
    mobile_weight: float = Field(0.0, ge=0.0, le=1.0, description="rigid-ICP weight of mouth, jaw, cheeks, brows")
    texture_weight: float = Field(1.0, ge=0.0, description="photometric term against the data term (0: off)")
    texture_sigmas_px: tuple[PositiveFloat, ...] = Field((4.0, 2.0, 1.0), description="texture smoothing per "
                                                         "local level, camera pixels")
    texture_shading_px: PositiveFloat = Field(3.0, description="low-pass the texture is divided by (shading: "
                                              "the rig's light is the projector, beside the camera, so the shading "
                                              "of curved skin changes with the head's pose, and what a wider "
                                              "low-pass leaves of it pulls the cheeks and the nose)")
    texture_max_view_deg: float = Field(60.0, gt=0.0, le=90.0, description="texture samples seen more "
                                        "obliquely than this (degrees between the scan normal and the camera "
                                        "ray) are not used: foreshortened, and lit by the projector at a grazing "
                                        "angle, their texture changes most with the head's pose")
    texture_constancy_scale: PositiveFloat | None = Field(0.05, description="a vertex's texture samples weigh "
                                                          "1 / (1 + c / scale^2), c its mean squared residual at "
                                                          "the end of the frames before (normalized texture "
                                                          "units; ~0.02-0.03 rms where constancy holds): where its "
                                                          "texture stopped matching what it carried, however it "
                                                          "moved, its shading changed (the mouth corners as the "
                                                          "jaw opens: 0.07-0.15 rms at the true correspondences) "
                                                          "and it would pull the skin the wrong way. None: off")
    texture_constancy_memory: float = Field(0.7, ge=0.0, lt=1.0, description="share of the last mean the next "
                                            "frame's keeps (an exponential mean of the squared residuals)")
    texture_stretch_scale: PositiveFloat | None = Field(0.3, description="in the local stage a vertex's texture "
                                                        "samples also weigh 1 / (1 + (s / scale)^2), s the RMS "
                                                        "stretch of its edges (tanh of the log of their length "
                                                        "ratio: EdgeStretch) against the rest shape where "
                                                        "the local stage starts (the model's prediction plus the "
                                                        "carried correction): the carried texture is the first "
                                                        "frame's blurred over 1-4 px, which no longer matches "
                                                        "where the skin stretches across the blur (the mouth "
                                                        "corners as the jaw opens: s ~ 0.6; a smile or raised "
                                                        "brows: s < 0.2). None: off")
    global_texture_weight: float = Field(0.5, ge=0.0, description="photometric term of the global stage (on "
                                         "the coarse sites, against their first-frame texture) against its "
                                         "geometric one (0: off)")
    global_texture_level: int = Field(0, ge=0, description="texture pyramid level of the global stage's term")
    global_texture_every: PositiveInt = Field(2, description="the global stage samples its texture term on the "
                                              "first step and every this many steps after (in between: "
                                              "its linearisation)")
    texture_robust: PositiveFloat = Field(0.1, description="residual scale of the photometric term's Cauchy weights")
    lip_separation_mm: PositiveFloat | None = Field(1.0, description="half width of the step across the mouth "
                                                    "line in the fine-level weights of the jaw and lip parameters "
                                                    "(the lips separate there); None: subdivided coarse weights")
    lip_corner_widening: float = Field(0.8, ge=0.0, description="growth of that step's half width beyond the "
                                       "outer lip corners, where the mouth line ends (mm per mm): the skin "
                                       "beside the corners stretches over a widening band")
    offset_memory: float = Field(0.9, ge=0.0, le=1.0, description="share of the last frame's local correction "
                                 "the next frame starts from (texture tracking; < 1 forgets what the texture "
                                 "doesn't keep confirming, so it can't drift)")


@dataclass(frozen=True, eq=False)
class FrameResult:
    """The tracker's result for one frame.

    Attributes
    ----------
    index : int, frame number
    fine_vertices : (Nf, 3) float32, mm, camera frame (NaN when ``failed``)
    coarse_vertices : (Nc, 3) float32, mm, camera frame, the global model's
    parameters : (P,) float64, the global parameters q
    rotation : (3, 3), translation : (3,) mm, rigid pose (model -> camera)
    residual_rms_mm : float, RMS point-to-plane distance of the fine mesh's
        samples to the scan (in the narrow band)
    inlier_fraction : float, samples with a valid correspondence
    timing_ms : Mapping[str, float], per stage: scan, rigid, global, fine,
        local, total
    converged : Mapping[str, bool], per stage
    recovered : bool, the frame failed the check and a re-run fixed it
    failed : bool, the frame could not be tracked (see ``message``)
    message : str
    """

    index: int
    fine_vertices: np.ndarray
    coarse_vertices: np.ndarray
    parameters: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    residual_rms_mm: float
    inlier_fraction: float
    timing_ms: Mapping[str, float]
    converged: Mapping[str, bool]
    recovered: bool = False
    failed: bool = False
    message: str = ""


@dataclass(frozen=True, eq=False)
class TrackingResult:
    """A tracked sequence: ``frames`` and the fine mesh's ``faces`` (F, 3) int64."""

    frames: tuple[FrameResult, ...]
    faces: np.ndarray
    parameter_names: tuple[str, ...] = ()

    @property
    def vertices(self) -> np.ndarray:
        """(T, Nf, 3) float32, mm, camera frame (NaN rows for failed frames)."""
        return np.stack([f.fine_vertices for f in self.frames])


@dataclass
class _State:
    q: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    fine: np.ndarray  # camera frame, last good
    offset: np.ndarray | None = None  # model frame, last good local correction (texture tracking)
    constancy: np.ndarray | None = None  # (Nf,) mean squared texture residual per vertex after the local stage
    stages: tuple = ("rigid", "global", "local")  # the stages behind ``history``
    history: deque = field(default_factory=lambda: deque(maxlen=10))
    inliers: deque = field(default_factory=lambda: deque(maxlen=10))


def _check_landmarks(landmarks, template: FaceTemplate, min_landmarks: int) -> dict[int, np.ndarray]:
    if landmarks is None or len(landmarks) == 0:
        raise LandmarkError("landmarks: expected the first frame's iBUG-68 landmarks (number -> [x, y, z] mm), "
                            "got none")
    out = {}
    for key, value in landmarks.items():
        try:
            number = int(key)
        except (TypeError, ValueError) as exc:
            raise LandmarkError(f"landmarks: expected iBUG numbers 1..68 as keys, got {key!r}") from exc
        if not 1 <= number <= 68:
            raise LandmarkError(f"landmarks: expected iBUG numbers 1..68, got {number}")
        p = np.asarray(value, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise LandmarkError(f"landmarks: landmark {number}: expected finite [x, y, z] in mm, got {value!r}")
        if number in template.landmarks:
            out[number] = p
    if len(out) < min_landmarks:
        raise LandmarkError(f"landmarks: expected at least {min_landmarks} landmarks the template "
                            f"{template.name!r} has, got {len(out)} ({sorted(out)})")
    return out


class Tracker:
    """The hierarchical face tracker.

    Parameters
    ----------
    template : FaceTemplate, optional (the generic face)
    config : TrackerConfig, optional
    parameters : sequence of ParameterSpec, optional

    Examples
    --------
    >>> tracker = Tracker()                                  # doctest: +SKIP
    >>> first = tracker.initialize(xyz0, landmarks)          # doctest: +SKIP
    >>> results = [tracker.track(xyz) for xyz in scans[1:]]  # doctest: +SKIP
    """

    def __init__(self, template: FaceTemplate | None = None, config: TrackerConfig | None = None,
                 parameters=DEFAULT_PARAMETERS) -> None:
        self.template = generic_face() if template is None else template
        self.config = TrackerConfig() if config is None else config
        self._parameters = tuple(parameters)
        self.model: FaceModel = build_face_model(self.template, self._parameters,
                                                 lip_separation_mm=self.config.lip_separation_mm,
                                                 lip_corner_widening=self.config.lip_corner_widening)
        nc = self.template.n_coarse
        s = self.template.subdivision
        self._site_matrix = s[:nc].tocsr()
        self._n_level1 = subdivide(self.template.coarse_faces, nc, 1).matrix.shape[0] if s.shape[0] > nc else nc
        names = self.template.region_names
        mobile = {"upper_lip", "lower_lip", "jaw", "cheek_right", "cheek_left", "brow_right", "brow_left",
                  "eyelid_right", "eyelid_left"}
        mob = np.array([names[k] in mobile for k in self.template.region_labels])
        self._rigid_weights = np.where(mob, self.config.mobile_weight, 1.0)
        self._state: _State | None = None
        self.detection: FaceDetection | None = None  # the first frame's, when it had no landmarks
        self._frame = 0
        self._carried: np.ndarray | None = None
        self._stretch: EdgeStretch | None = None  # the fine mesh's, against the subject's rest shape
        # texture vertices per local level: the fine mesh's vertices are ordered coarse nodes, then the
        # first subdivision's new ones, then the second's, so a prefix is a uniform subset
        n_levels = len(self.config.local_spacings_mm)
        prefix = (nc, self._n_level1, self.template.n_fine)
        mesh_levels = self.config.local_texture_mesh_levels
        if mesh_levels is None:  # the finest lattice level on the fine mesh, each coarser one a level down
            mesh_levels = tuple(max(0, min(2, 2 - (n_levels - 1 - k))) for k in range(n_levels))
        if len(mesh_levels) != n_levels:
            raise ValueError(f"config.local_texture_mesh_levels: expected one mesh level per local level "
                             f"({n_levels}), got {mesh_levels}")
        self._texture_counts = tuple(prefix[m] for m in mesh_levels)
        # the leading fine vertices whose texture some stage samples (the global stage: the coarse sites):
        # only their constancy is ever read
        self._n_textured = max(self._texture_counts + (nc,))

    # -- helpers ---------------------------------------------------------------------------------------------
    @property
    def initialized(self) -> bool:
        return self._state is not None

    def _prepare(self, xyz, texture, roi) -> ScanSurface:
        return prepare_scan(xyz, texture, stride=self.config.scan_stride, roi=roi)

    def _pyramid(self, xyz, texture):
        """The texture pyramid of an organized scan's texture, or None (no texture, point cloud, term off)."""
        cfg = self.config
        if texture is None or cfg.texture_weight <= 0 or np.asarray(xyz).ndim != 3:
            return None
        return texture_pyramid(texture, cfg.texture_sigmas_px, cfg.texture_shading_px,
                               valid=np.isfinite(np.asarray(xyz)[..., 2]))

    def _carry_texture(self, surface: ScanSurface, fine_cam: np.ndarray, pyramid) -> np.ndarray | None:
        """(L, Nf) first-frame texture of each fine vertex per pyramid level (NaN where none)."""
        if pyramid is None or surface.grid is None:
            return None
        vp = vertex_pixels(surface, fine_cam)
        out = np.full((pyramid.n_levels, len(fine_cam)), np.nan)
        for lev in range(pyramid.n_levels):
            smp = sample_texture(pyramid, lev, vp.pixels)
            ok = smp.valid & vp.visible
            out[lev, ok] = smp.value[ok]
        return out

    def _texture_reliability(self, constancy: np.ndarray | None) -> np.ndarray | None:
        """(Nf,) factor on each vertex's texture samples, from its mean squared residual (None: all 1)."""
        scale = self.config.texture_constancy_scale
        if constancy is None or scale is None:
            return None
        return 1.0 / (1.0 + constancy / scale ** 2)

    def _stretch_reliability(self, fine_model: np.ndarray) -> np.ndarray | None:
        """(Nf,) factor on each vertex's texture samples from the stretch of its edges (None: off)."""
        scale = self.config.texture_stretch_scale
        if scale is None or self._stretch is None:
            return None
        return 1.0 / (1.0 + (self._stretch.rms_stretch(fine_model) / scale) ** 2)

    def _texture_constancy(self, term: TextureTerm, surface: ScanSurface, fine_cam: np.ndarray,
                           constancy: np.ndarray | None) -> np.ndarray:
        """The mean squared texture residual per vertex updated with this frame's (finest level, after the
        local stage; vertices without a sample this frame keep theirs). Only the vertices some stage samples
        the texture of (the first ``_n_textured``) are updated: nothing reads the others'."""
        cfg = self.config
        n = min(self._n_textured, len(term.index))
        sampled = replace(term, index=term.index[:n], carried=term.carried[:, :n], counts=None, reliability=None)
        res = texture_residual(sampled, surface, fine_cam, texture_max_view_deg=cfg.texture_max_view_deg)
        out = np.zeros(len(fine_cam)) if constancy is None else constancy.copy()
        a = cfg.texture_constancy_memory
        rows = sampled.index[res.valid]
        out[rows] = a * out[rows] + (1.0 - a) * res.residual[res.valid] ** 2
        return out

    def _roi(self, vertices: np.ndarray):
        m = self.config.roi_margin_mm
        cols = np.ascontiguousarray(vertices.T)  # (reductions along rows, not down an (N, 3) array's columns)
        return cols.min(axis=1) - m, cols.max(axis=1) + m

    def _sites(self, model: FaceModel, q: np.ndarray):
        ev = model.evaluate(q, with_jacobian=False)
        nc = self.template.n_coarse
        s = np.asarray(self._site_matrix @ ev.vertices) + model.detail[:nc]
        return s

    def _site_normals(self, model: FaceModel, q: np.ndarray) -> np.ndarray:
        fine = model.fine(q)
        return vertex_normals(fine, self.template.fine_faces)[: self.template.n_coarse]

    def _residual(self, surface: ScanSurface, fine_cam: np.ndarray):
        idx = np.arange(self._n_level1)
        c = closest_points(surface, fine_cam[idx], max_distance=3.0)
        ok = c.valid & (np.abs(c.signed_distance) < 2.0)
        rms = float(np.sqrt(np.mean(c.signed_distance[ok] ** 2))) if ok.any() else np.inf
        return rms, float(ok.mean())

    def _landmarks_on_scan(self, xyz, texture, lm: dict[int, np.ndarray]):
        """The prepared scan about the landmarks and the landmarks on its surface: (surface, numbers, targets
        (L, 3), a message naming those left out)."""
        cfg = self.config
        numbers = sorted(lm)
        targets = np.stack([lm[n] for n in numbers])
        margin = 70.0
        surface = self._prepare(xyz, texture, (targets.min(0) - margin, targets.max(0) + margin))
        d = closest_points(surface, targets, max_distance=np.inf, exact=True).distance
        off = [n for n, dd in zip(numbers, d) if dd > cfg.landmark_max_distance_mm]
        if not off:
            return surface, numbers, targets, ""
        # a landmark off the scan (at an edge, in a hole, a mistaken click) is left out, not a stop
        away = np.round(d[[numbers.index(n) for n in off]], 1).tolist()
        if len(numbers) - len(off) < cfg.min_landmarks:
            raise LandmarkError(f"landmarks: expected points on the scan's surface (within "
                                f"{cfg.landmark_max_distance_mm} mm), landmarks {off} are {away} mm away, "
                                f"which leaves fewer than {cfg.min_landmarks}")
        message = (f"landmarks {off} left out: {away} mm from the scan's surface (more than "
                   f"{cfg.landmark_max_distance_mm} mm)")
        keep = [k for k, n in enumerate(numbers) if n not in off]
        return surface, [numbers[k] for k in keep], targets[keep], message

    # -- first frame ------------------------------------------------------------------------------------------
    def detect(self, xyz, texture=None) -> FaceDetection:
        """Find the face in a scan and its landmarks with the tracker's template (:func:`find_face`)."""
        return find_face(xyz, self.template, self._parameters, texture, self.config.autoinit)

    def initialize(self, xyz, landmarks: Mapping | None = None, texture=None,
                   landmark_sigma_mm: float | None = None) -> FrameResult:
        """Register the template to the first scan and make it the subject's rest shape.

        Parameters
        ----------
        xyz : (H, W, 3) organized scan or (N, 3) points, mm, camera frame
        landmarks : mapping iBUG number (int or str, 1-based) -> [x, y, z] mm
            on the first scan; numbers the template lacks are ignored. None: found in the scan
            (:meth:`detect`; the detection is kept as ``self.detection``).
        texture : optional scan texture
        landmark_sigma_mm : float, optional, the landmarks' error per axis (mm): they weigh
            ``feature_beta * (config.landmark_sigma_mm / sigma)^2`` (default ``config.landmark_sigma_mm``
            for given landmarks, ``config.auto_landmark_sigma_mm`` for automatic ones)

        Returns
        -------
        FrameResult (index 0)

        Raises
        ------
        NoFaceError (a LandmarkError)
            No landmarks given and no face found in the scan.
        LandmarkError
            Too few usable landmarks (landmarks farther than ``landmark_max_distance_mm`` from the scan's
            surface are left out, and named in the result's ``message``; fewer than ``min_landmarks`` left
            is an error).
        ScanError
            An empty or tiny scan.
        """
        cfg = self.config
        t_start = time.perf_counter()
        self.detection = None
        found = ""
        if landmarks is None:
            self.detection = self.detect(xyz, texture)
            if not self.detection.found:
                raise NoFaceError(self.detection)
            landmarks = dict(self.detection.landmarks)
            found = f"automatic landmarks: {self.detection.message}"
            sigma = cfg.auto_landmark_sigma_mm if landmark_sigma_mm is None else landmark_sigma_mm
        else:
            sigma = cfg.landmark_sigma_mm if landmark_sigma_mm is None else landmark_sigma_mm
        if not (np.isfinite(sigma) and sigma > 0):
            raise LandmarkError(f"landmark_sigma_mm: expected a positive number of mm, got {sigma!r}")
        beta = cfg.feature_beta * (cfg.landmark_sigma_mm / sigma) ** 2
        lm = _check_landmarks(landmarks, self.template, cfg.min_landmarks)
        surface, numbers, targets, left_out = self._landmarks_on_scan(xyz, texture, lm)
        left_out = "; ".join(m for m in (found, left_out) if m)
        t_scan = time.perf_counter()
        fine_idx = self.template.landmark_indices(numbers)
        generic_fine = self.model.fine_rest
        try:
            sim = umeyama(generic_fine[fine_idx], targets, with_scale=True)
        except ValueError as exc:
            raise LandmarkError(f"landmarks: {exc}") from exc
        if not 0.6 < sim.scale < 1.6:
            raise LandmarkError(f"landmarks: the template fits them only at scale {sim.scale:.2f} (expected about 1): "
                                "are the numbers right and in mm?")
        # The scaled template is the starting rest shape. Its jaw doesn't protrude: a first scan often lacks the
        # neck below the chin (the projector's shadow), and nothing else holds the jaw's glide there.
        first = tuple(p for p in self._parameters if p.name != "jaw_protrude")
        model = build_face_model(self.template, first, rest=self.template.coarse_vertices * sim.scale,
                                 lip_separation_mm=cfg.lip_separation_mm, lip_corner_widening=cfg.lip_corner_widening)
        q = np.zeros(model.n_parameters)
        sites = self._sites(model, q)
        icp = rigid_icp(surface, sites, rotation=sim.rotation, translation=sim.translation,
                        max_iter=20, max_distance=25.0, trim=0.8, exact=True)
        t_rigid = time.perf_counter()
        nc = self.template.n_coarse
        glob = fit_global(model, surface, q, icp.rotation, icp.translation, self._site_matrix,
                          model.detail[:nc], max_iter=20, max_distance=15.0, tol=cfg.global_tol, exact=True,
                          site_correction=True)
        t_global = time.perf_counter()
        fine_model = (np.asarray(self.template.subdivision @ glob.coarse_vertices) + model.detail
                      + model.fine_correction(glob.parameters))
        fine_cam = fine_model @ glob.rotation.T + glob.translation
        t_fine = time.perf_counter()
        local = local_registration(surface, fine_cam, None, cfg.init_spacings_mm, cfg.init_iterations,
                                   cfg.local_alpha, cfg.init_band_mm, feature_index=fine_idx,
                                   feature_targets=targets, beta=beta, exact=True)
        local = local_registration(surface, local.vertices, None, (4.0, 2.0), (3, 3), cfg.local_alpha,
                                   (2.0, 1.5), feature_index=fine_idx, feature_targets=targets,
                                   beta=beta)
        t_local = time.perf_counter()
        # The subject's rest shape in the model frame.
        rot, tr = glob.rotation, glob.translation
        fine_rest = (local.vertices - tr) @ rot
        s = self.template.subdivision
        sts = (s.T @ s).tocsc() + sp.identity(nc, format="csc") * 1e-8
        coarse_rest = spla.splu(sts).solve(np.asarray(s.T @ fine_rest))
        detail = fine_rest - np.asarray(s @ coarse_rest)
        self.model = build_face_model(self.template, self._parameters, rest=coarse_rest, detail=detail,
                                      lip_separation_mm=cfg.lip_separation_mm,
                                      lip_corner_widening=cfg.lip_corner_widening)
        q0 = np.zeros(self.model.n_parameters)
        rms, inl = self._residual(surface, local.vertices)
        self._carried = self._carry_texture(surface, local.vertices, self._pyramid(xyz, texture))
        self._stretch = EdgeStretch.from_mesh(self.model.fine_rest, self.template.fine_faces)
        self._state = _State(q=q0, rotation=rot, translation=tr, fine=local.vertices.copy())
        self._state.history = deque([rms], maxlen=cfg.failure_window)
        self._state.inliers = deque([inl], maxlen=cfg.failure_window)
        self._frame = 1
        t_end = time.perf_counter()
        timing = {"scan": t_scan - t_start, "rigid": t_rigid - t_scan, "global": t_global - t_rigid,
                  "fine": t_fine - t_global, "local": t_local - t_fine, "total": t_end - t_start}
        coarse_cam = coarse_rest @ rot.T + tr
        return FrameResult(index=0, fine_vertices=local.vertices.astype(np.float32),
                           coarse_vertices=coarse_cam.astype(np.float32), parameters=q0, rotation=rot,
                           translation=tr, residual_rms_mm=rms, inlier_fraction=inl,
                           timing_ms=MappingProxyType({k: 1e3 * v for k, v in timing.items()}),
                           converged=MappingProxyType({"rigid": icp.converged, "global": glob.converged,
                                                       "local": local.converged}), message=left_out)

    # -- later frames -----------------------------------------------------------------------------------------
    def _attempt(self, surface: ScanSurface, q, rotation, translation, wide: bool, stages=("rigid", "global", "local"),
                 pyramid=None, offset=None, constancy=None):
        cfg = self.config
        model = self.model
        nc = self.template.n_coarse
        t0 = time.perf_counter()
        converged = {}
        rel = self._texture_reliability(constancy)  # the texture samples' weights, of both stages
        if "rigid" in stages:
            sites = self._sites(model, q)
            icp = rigid_icp(surface, sites, rotation=rotation, translation=translation, weights=self._rigid_weights,
                            max_iter=cfg.rigid_iterations * (3 if wide else 1),
                            max_distance=cfg.rigid_max_distance_mm * (2.5 if wide else 1.0), trim=cfg.rigid_trim,
                            tol=cfg.rigid_tol)
            rotation, translation = icp.rotation, icp.translation
            converged["rigid"] = icp.converged
        t1 = time.perf_counter()
        if "global" in stages:
            g_term = None
            if (cfg.global_texture_weight > 0 and pyramid is not None and self._carried is not None
                    and surface.grid is not None):
                g_term = TextureTerm(pyramid=pyramid, index=np.arange(nc), carried=self._carried[:, :nc],
                                     weight=cfg.global_texture_weight, robust=cfg.texture_robust,
                                     reliability=None if rel is None else rel[:nc])
            glob = fit_global(model, surface, q, rotation, translation, self._site_matrix, model.detail[:nc],
                              max_iter=cfg.global_iterations * (2 if wide else 1),
                              max_distance=cfg.global_max_distance_mm * (2.0 if wide else 1.0), tol=cfg.global_tol,
                              rigid=cfg.global_rigid, site_correction=True, texture=g_term,
                              texture_level=cfg.global_texture_level, texture_max_view_deg=cfg.texture_max_view_deg,
                              texture_every=cfg.global_texture_every)
            q, rotation, translation = glob.parameters, glob.rotation, glob.translation
            converged["global"] = glob.converged
        t2 = time.perf_counter()
        coarse = model.coarse(q)
        fine_model = np.asarray(self.template.subdivision @ coarse) + model.detail + model.fine_correction(q)
        textured = ("local" in stages and pyramid is not None and self._carried is not None
                    and surface.grid is not None)
        if textured:
            # texture anchors the local stage to the first frame, so the last frame's local correction
            # (where the skin slid) is a safe start: it can't drift
            if offset is not None:
                fine_model = fine_model + offset
        fine_cam = fine_model @ rotation.T + translation
        t3 = time.perf_counter()
        new_offset = None
        new_constancy = constancy
        if "local" in stages:
            term = None
            if textured:
                reliability = rel
                stretch = self._stretch_reliability(fine_model)
                if stretch is not None:
                    reliability = stretch if rel is None else rel * stretch
                term = TextureTerm(pyramid=pyramid, index=np.arange(len(fine_cam)), carried=self._carried,
                                   weight=cfg.texture_weight, robust=cfg.texture_robust,
                                   counts=self._texture_counts, reliability=reliability)
            local = local_registration(surface, fine_cam, np.arange(self._n_level1), cfg.local_spacings_mm,
                                       cfg.local_iterations, cfg.local_alpha, cfg.local_band_mm, texture=term,
                                       texture_max_view_deg=cfg.texture_max_view_deg)
            fine_cam = local.vertices
            converged["local"] = local.converged
            if term is not None and cfg.texture_constancy_scale is not None:
                new_constancy = self._texture_constancy(term, surface, fine_cam, constancy)
            if term is not None:
                new_offset = cfg.offset_memory * ((fine_cam - translation) @ rotation
                                                  - (fine_model - (0.0 if offset is None else offset)))
        t4 = time.perf_counter()
        rms, inl = self._residual(surface, fine_cam)
        t5 = time.perf_counter()
        timing = {"rigid": t1 - t0, "global": t2 - t1, "fine": t3 - t2, "local": t4 - t3, "residual": t5 - t4}
        return dict(q=q, rotation=rotation, translation=translation, coarse=coarse @ rotation.T + translation,
                    fine=fine_cam, rms=rms, inliers=inl, timing=timing, converged=converged, offset=new_offset,
                    constancy=new_constancy)

    def _is_bad(self, rms: float, inliers: float, fine: np.ndarray | None = None) -> bool:
        cfg = self.config
        st = self._state
        if not np.isfinite(rms) or rms > cfg.failure_abs_mm or inliers < cfg.failure_min_inliers:
            return True
        if fine is not None and np.linalg.norm(np.ascontiguousarray(fine.T).mean(axis=1)
                                               - np.ascontiguousarray(st.fine.T).mean(axis=1)) > cfg.failure_motion_mm:
            return True
        if not st.history:
            return False
        med = float(np.median(st.history))
        med_in = float(np.median(st.inliers))
        return ((rms > cfg.failure_factor * med and rms > med + cfg.failure_excess_mm)
                or inliers < cfg.failure_inlier_ratio * med_in)

    def resume(self, parameters: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
               fine_vertices: np.ndarray) -> None:
        """Carry on from a frame tracked elsewhere (a previous tracking process): its model, pose and mesh.

        The tracker must be initialized on the session's first scan (that builds the subject's rest
        shape); the next :meth:`track` then starts from the given frame rather than from the last
        one this tracker saw. The failure history and the texture correction start afresh.

        Parameters
        ----------
        parameters : (P,) the global model's parameters
        rotation : (3, 3), translation : (3,) mm, the rigid pose (model -> camera)
        fine_vertices : (Nf, 3) mm, camera frame, the fine mesh
        """
        if self._state is None:
            raise RuntimeError("resume: initialize() the tracker on the session's first scan first")
        st = self._state
        q = np.array(parameters, dtype=np.float64)
        r = np.array(rotation, dtype=np.float64)
        t = np.array(translation, dtype=np.float64).reshape(-1)
        fine = np.array(fine_vertices, dtype=np.float64)
        if q.shape != st.q.shape or r.shape != (3, 3) or t.shape != (3,) or fine.shape != st.fine.shape:
            raise ValueError(f"resume: expected parameters {st.q.shape}, rotation (3, 3), translation (3,) and "
                             f"fine_vertices {st.fine.shape}, got {q.shape}, {r.shape}, {t.shape} and {fine.shape}")
        if not (np.isfinite(q).all() and np.isfinite(r).all() and np.isfinite(t).all() and np.isfinite(fine).all()):
            raise ValueError("resume: the frame to resume from has non-finite values (a failed frame?)")
        st.q, st.rotation, st.translation, st.fine = q, r, t, fine
        st.offset = None
        st.constancy = None
        st.history.clear()
        st.inliers.clear()

    def track(self, xyz, texture=None, stages: Sequence[str] = ("rigid", "global", "local")) -> FrameResult:
        """Track one scan (the frame after the previous call).

        Parameters
        ----------
        xyz : (H, W, 3) organized scan or (N, 3) points, mm, camera frame
        texture : optional
        stages : the stages to run, a subset of ("rigid", "global", "local")
            (for ablations: ("rigid", "global") is "global only",
            ("rigid", "local") is "local only")

        Returns
        -------
        FrameResult
            ``failed`` (with NaN vertices and a ``message``) for a scan that
            can't be used or a fit that the recovery couldn't bring back.
        """
        if self._state is None:
            raise RuntimeError("track: call initialize() with the first frame first")
        unknown = set(stages) - {"rigid", "global", "local"}
        if unknown:
            raise ValueError(f"stages: expected a subset of ('rigid', 'global', 'local'), got {sorted(unknown)}")
        st = self._state
        if tuple(stages) != st.stages:
            # residuals of other stages (an ablation) aren't comparable: start a new history
            st.history.clear()
            st.inliers.clear()
            st.stages = tuple(stages)
        index = self._frame
        self._frame += 1
        t_start = time.perf_counter()
        nan_fine = np.full((self.template.n_fine, 3), np.nan, dtype=np.float32)
        nan_coarse = np.full((self.template.n_coarse, 3), np.nan, dtype=np.float32)
        try:
            surface = self._prepare(xyz, texture, self._roi(st.fine))
        except ScanError as exc:
            return FrameResult(index=index, fine_vertices=nan_fine, coarse_vertices=nan_coarse,
                               parameters=st.q.copy(), rotation=st.rotation, translation=st.translation,
                               residual_rms_mm=np.inf, inlier_fraction=0.0,
                               timing_ms=MappingProxyType({"total": 1e3 * (time.perf_counter() - t_start)}),
                               converged=MappingProxyType({}), failed=True, message=f"scan rejected: {exc}")
        pyramid = self._pyramid(xyz, texture)
        t_scan = time.perf_counter() - t_start
        res = self._attempt(surface, st.q, st.rotation, st.translation, wide=False, stages=stages, pyramid=pyramid,
                            offset=st.offset, constancy=st.constancy)
        recovered = failed = False
        message = ""
        if self._is_bad(res["rms"], res["inliers"], res["fine"]):
            first = res
            retry = self._attempt(surface, np.zeros_like(st.q), st.rotation, st.translation, wide=True,
                                  stages=tuple(stages), pyramid=pyramid, constancy=st.constancy)
            res = retry if retry["rms"] < first["rms"] or not np.isfinite(first["rms"]) else first
            for k, v in first["timing"].items():
                res["timing"][k] = res["timing"][k] + v if res is retry else v
            if self._is_bad(res["rms"], res["inliers"], res["fine"]):
                failed = True
                message = (f"fit rejected: residual {res['rms']:.2f} mm, inliers {res['inliers']:.2f} "
                           f"(recent median {np.median(st.history) if st.history else np.nan:.2f} mm); "
                           "re-run from the rigid stage did not recover")
            else:
                recovered = True
                message = f"recovered: first fit's residual was {first['rms']:.2f} mm"
        timing = {"scan": t_scan, **res["timing"]}
        timing["total"] = time.perf_counter() - t_start
        if not failed:
            st.q, st.rotation, st.translation = res["q"], res["rotation"], res["translation"]
            st.fine = res["fine"]
            st.offset = res["offset"]
            st.constancy = res["constancy"]
            st.history.append(res["rms"])
            st.inliers.append(res["inliers"])
        fine = nan_fine if failed else res["fine"].astype(np.float32)
        coarse = nan_coarse if failed else res["coarse"].astype(np.float32)
        return FrameResult(index=index, fine_vertices=fine, coarse_vertices=coarse, parameters=res["q"].copy(),
                           rotation=res["rotation"], translation=res["translation"], residual_rms_mm=res["rms"],
                           inlier_fraction=res["inliers"],
                           timing_ms=MappingProxyType({k: 1e3 * v for k, v in timing.items()}),
                           converged=MappingProxyType(dict(res["converged"])), recovered=recovered, failed=failed,
                           message=message)


def track_sequence(scans: Sequence, landmarks: Mapping | None, template: FaceTemplate | None = None,
                   config: TrackerConfig | None = None, textures: Sequence | None = None,
                   stages: Sequence[str] = ("rigid", "global", "local")) -> TrackingResult:
    """Track a sequence of scans (the first one with its landmarks).

    Parameters
    ----------
    scans : sequence of (H, W, 3) organized scans or (N, 3) point clouds, mm
    landmarks : mapping iBUG number -> [x, y, z] mm on the first scan, or None (found in it)
    template, config : optional
    textures : optional sequence of textures, one per scan
    stages : stages per later frame (see :meth:`Tracker.track`)

    Returns
    -------
    TrackingResult
    """
    if len(scans) == 0:
        raise ValueError("scans: expected at least one scan, got none")
    tracker = Tracker(template, config)
    tex = [None] * len(scans) if textures is None else list(textures)
    frames = [tracker.initialize(scans[0], landmarks, tex[0])]
    for k in range(1, len(scans)):
        frames.append(tracker.track(scans[k], tex[k], stages=stages))
    return TrackingResult(frames=tuple(frames), faces=tracker.template.fine_faces,
                          parameter_names=tracker.model.names)
