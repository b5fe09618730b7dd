"""Automatic initialisation: find the face in a scan and the first frame's landmarks, from its geometry.

The tracker's first frame needs landmarks (:meth:`tracker.registration.hierarchy.Tracker.initialize`).
:func:`find_face` finds them from the scan alone, with the tracker's own template (never a subject's
model):

1. **Nose-tip candidates** (:func:`nose_candidates`): on the scan thinned to a voxel grid, the
   *protrusion* of each point is its height above the least-squares plane of its neighbours within
   ``protrusion_radius_mm`` (towards the camera); the highest local maxima, at least
   ``candidate_separation_mm`` apart, are the candidates. They are tried in that order, and the
   first whose fit (steps 2-3) passes the tests below is the face.
2. **Multi-hypothesis robust rigid alignment**: the template's coarse sites, turned by every yaw and
   pitch of a grid (``yaw_deg`` x ``pitch_deg``) with their nose tip on a candidate, are aligned by
   trimmed point-to-plane ICP (:func:`tracker.registration.rigid.rigid_icp`, the nose weighing
   ``nose_weight``), first with a wide then with a narrow rejection distance; a pose whose nose
   left the candidate (``nose_shift_mm``) is dropped. Each pose is scored by the truncated mean
   squared distance of the template's *face region* (the box of its inner-face landmarks, iBUG
   18-68) to the scan (a point off it counts ``inlier_mm``, normals must agree); the best one wins.
3. **Scale and expression**: a trimmed similarity ICP (Umeyama on closest points) gives the
   subject's size; the global model (:func:`tracker.registration.global_fit.fit_global`), on the
   template at that size, fits the expression (an open jaw, a smile) and refines the pose.
4. **Landmarks**: the template's landmark vertices after that fit, projected onto the scan (the
   closest scan point, those within ``landmark_max_distance_mm`` only).

"No face" is decided by physical tests on the final fit, not by a score tuned to a case: the share
of the face region on the scan (``min_face_inliers``), the fit's RMS distance
(``max_rms_mm``), the subject's size against the template's (``scale_range``: a hand is not a
head), the scan's protrusion at the fitted nose tip against the template's own
(``min_nose_protrusion``: a plane, or a cheek, has no nose) and the relief of the scan under the face
region, its RMS distance from its best quadric, against the template's (``min_relief``: a ball or a
plate is smooth; a face has a nose, eye sockets and a mouth). An empty or tiny scan is "no face" too.

References
----------
A. S. Mian, M. Bennamoun, R. Owens, *Automatic 3D face detection, normalization and recognition*,
3DPVT 2006 (nose tip as the most protruding point, then pose by ICP against a reference face).
X. Huang et al., *A hierarchical framework for high resolution facial expression tracking*, 2004.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt
from scipy.spatial import cKDTree

from tracker.model.deformation import FaceModel, build_face_model
from tracker.model.mesh import vertex_normals
from tracker.model.template import FaceTemplate
from tracker.registration.global_fit import fit_global
from tracker.registration.rigid import rigid_icp, umeyama
from tracker.registration.surface import ScanError, ScanSurface, closest_points, prepare_scan

__all__ = ["AutoInitConfig", "FaceDetection", "NoseCandidates", "find_face", "nose_candidates", "protrusion",
           "quadric_relief"]

#: iBUG-68 numbers whose box on the template is its face region, and the landmarks :func:`find_face`
#: gives (the inner face: brows, eyes, nose, mouth; the jaw line 1-17 is the template's outline, not a
#: feature on the scan)
INNER_FACE = tuple(range(18, 69))
NOSE_TIP = 31


class AutoInitConfig(BaseModel):
    """Settings of :func:`find_face` (mm unless said otherwise)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scan_stride: PositiveInt = Field(2, description="scan pixels kept (every n-th; 2: ~1 mm)")
    voxel_mm: PositiveFloat = Field(4.0, description="grid the nose-tip search thins the scan to")
    protrusion_radius_mm: PositiveFloat = Field(35.0, description="neighbourhood of the protrusion's plane: "
                                                "about the nose's length, so the nose tip stands out most")
    candidate_separation_mm: PositiveFloat = 30.0
    nose_weight: PositiveFloat = Field(5.0, description="ICP weight of the template's nose sites (others 1)")
    nose_shift_mm: PositiveFloat = Field(15.0, description="a pose whose ICP took the template's nose tip "
                                         "farther from its candidate is dropped (the generic template fits a "
                                         "face loosely, so the protrusion keeps the nose where it is)")
    n_candidates: PositiveInt = Field(4, description="nose-tip candidates tried")
    yaw_deg: tuple[float, ...] = (-30.0, -15.0, 0.0, 15.0, 30.0)
    pitch_deg: tuple[float, ...] = (-20.0, -10.0, 0.0, 10.0, 20.0)
    inlier_mm: PositiveFloat = Field(5.0, description="a template point this close to the scan (normals "
                                     "within 60 degrees) is on it: the generic template is a face to about "
                                     "this (ICT heads at their true pose: 75-90 % of its face region)")
    min_face_inliers: float = Field(0.45, gt=0.0, le=1.0, description="share of the template's face region "
                                    "on the scan (ICT heads, tuning seed: 0.60-0.78)")
    max_rms_mm: PositiveFloat = Field(2.75, description="RMS distance of the face region's inliers (within "
                                      "inlier_mm; residuals spread evenly over +-5 mm give 2.9; ICT heads "
                                      "1.8-2.3)")
    scale_range: tuple[PositiveFloat, PositiveFloat] = Field((0.75, 1.35), description="the subject's size "
                                                             "against the template's (adult faces; ICT heads "
                                                             "by their landmarks 1.06-1.18)")
    min_nose_protrusion: float = Field(0.4, gt=0.0, description="the scan's protrusion at the fitted nose "
                                       "tip over the template's own there (ICT heads 0.63-0.86; a plane 0)")
    min_relief: float = Field(0.5, gt=0.0, description="the scan's relief under the face region (RMS from its "
                              "best quadric: quadric_relief) over the template's own")
    landmark_max_distance_mm: PositiveFloat = Field(4.0, description="a landmark farther from the scan "
                                                    "(in a hole, in the shadow) is not given")


@dataclass(frozen=True, eq=False)
class NoseCandidates:
    """Nose-tip candidates: ``points`` (K, 3) mm, camera frame, ``protrusion`` (K,) mm, highest first."""

    points: np.ndarray
    protrusion: np.ndarray


@dataclass(frozen=True, eq=False)
class FaceDetection:
    """Result of :func:`find_face`.

    Attributes
    ----------
    found : bool, a face passed every test (else ``landmarks`` is empty and ``message`` says why)
    landmarks : Mapping[int, tuple[float, float, float]], iBUG-68 number -> mm, camera frame, on the scan
    confidence : float in [0, 1], face-region inlier share x nose protrusion ratio (at most 1) x
        (1 - rms / max_rms_mm)
    rotation : (3, 3), translation : (3,) mm, scale : float, the template's pose (model -> camera)
    face_inliers, nose_inliers : float, shares of the template's face region and nose on the scan (the
        nose's is reported, not tested: the generic nose is too unlike real ones)
    residual_rms_mm : float, RMS distance of the face region's inliers
    nose_protrusion : float, the scan's protrusion at the fitted nose tip over the template's
    relief : float, the scan's relief under the face region over the template's (:func:`quadric_relief`)
    n_hypotheses : int, poses tried
    seconds : float
    message : str
    """

    found: bool
    landmarks: Mapping[int, tuple[float, float, float]]
    confidence: float
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    face_inliers: float
    nose_inliers: float
    residual_rms_mm: float
    nose_protrusion: float
    relief: float
    n_hypotheses: int
    seconds: float
    message: str


# --------------------------------------------------------------------------- protrusion and candidates

def _voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the first) per ``voxel``-sized cell of ``points`` (N, 3)."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def protrusion(points: np.ndarray, query: np.ndarray, radius: float, min_share: float = 0.35) -> np.ndarray:
    """Height of each query point above the least-squares plane of the ``points`` within ``radius``.

    Parameters
    ----------
    points : (N, 3) float, mm, camera frame, roughly uniform (a voxel-thinned scan)
    query : (Q, 3) float, mm
    radius : float, mm
    min_share : float, a query whose neighbourhood holds fewer points than this share of the
        neighbourhood's median count (an edge, a sliver) gets NaN

    Returns
    -------
    (Q,) float64, mm, positive towards the camera (the origin); NaN where too few neighbours
    """
    pts = np.asarray(points, dtype=np.float64)
    q = np.asarray(query, dtype=np.float64)
    pairs = cKDTree(q).sparse_distance_matrix(cKDTree(pts), radius, output_type="coo_matrix")
    row, col = pairs.row, pairs.col
    count = np.bincount(row, minlength=len(q)).astype(np.float64)
    safe = np.maximum(count, 1.0)
    mean = np.stack([np.bincount(row, pts[col, k], len(q)) for k in range(3)], axis=1) / safe[:, None]
    d = pts[col] - mean[row]
    cov = np.zeros((len(q), 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(row, d[:, a] * d[:, b], len(q)) / safe
    _, vec = np.linalg.eigh(cov)
    normal = vec[:, :, 0]
    towards = -np.sign(np.einsum("ij,ij->i", normal, mean))  # the normal's side facing the camera
    height = towards * np.einsum("ij,ij->i", normal, q - mean)
    enough = count >= max(8.0, min_share * float(np.median(count[count > 0]) if (count > 0).any() else 0.0))
    return np.where(enough, height, np.nan)


def nose_candidates(points: np.ndarray, config: AutoInitConfig | None = None) -> NoseCandidates:
    """The most protruding points of a scan, at least ``candidate_separation_mm`` apart.

    Parameters
    ----------
    points : (N, 3) float, mm, camera frame, the scan's valid points
    config : AutoInitConfig, optional

    Returns
    -------
    NoseCandidates (at most ``n_candidates``; none on an empty scan)
    """
    cfg = AutoInitConfig() if config is None else config
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 10:
        return NoseCandidates(np.zeros((0, 3)), np.zeros(0))
    thin = _voxel_thin(pts, cfg.voxel_mm)
    h = protrusion(thin, thin, cfg.protrusion_radius_mm)
    order = [k for k in np.argsort(-np.nan_to_num(h, nan=-np.inf)) if np.isfinite(h[k]) and h[k] > 0]
    chosen: list[int] = []
    for k in order:
        if all(np.linalg.norm(thin[k] - thin[j]) >= cfg.candidate_separation_mm for j in chosen):
            chosen.append(k)
            if len(chosen) == cfg.n_candidates:
                break
    idx = np.array(chosen, dtype=np.int64)
    return NoseCandidates(thin[idx], h[idx])


# --------------------------------------------------------------------------- the template's regions

@dataclass(frozen=True, eq=False)
class _TemplateParts:
    """What the search uses of the template: coarse sites (model frame, scaled), their normals, the face
    region and nose masks, the nose tip and its own protrusion."""

    sites: np.ndarray
    normals: np.ndarray
    face: np.ndarray
    nose: np.ndarray
    nose_tip: np.ndarray
    nose_protrusion_mm: float
    relief_mm: float


def _template_parts(template: FaceTemplate, config: AutoInitConfig) -> _TemplateParts:
    fine = template.fine_vertices
    nc = template.n_coarse
    sites = fine[:nc]
    normals = vertex_normals(fine, template.fine_faces)[:nc]
    numbers = [n for n in INNER_FACE if n in template.landmarks]
    if NOSE_TIP not in template.landmarks or len(numbers) < 6:
        raise ValueError(f"template: expected the nose tip (iBUG {NOSE_TIP}) and at least 6 inner-face "
                         f"landmarks (iBUG 18-68) for the automatic initialisation, got {sorted(template.landmarks)}")
    box = fine[template.landmark_indices(numbers)]
    lo, hi = box[:, :2].min(axis=0), box[:, :2].max(axis=0)
    face = np.all((sites[:, :2] >= lo) & (sites[:, :2] <= hi), axis=1)
    tip = fine[template.landmarks[NOSE_TIP]]
    nose = np.linalg.norm(sites - tip, axis=1) < 18.0
    # the template's own protrusion at its nose tip, measured as on a scan (model frame: the camera at -z)
    seen_from = fine - np.array([0.0, 0.0, -600.0])
    own = protrusion(_voxel_thin(seen_from, config.voxel_mm), (tip - np.array([0.0, 0.0, -600.0]))[None],
                     config.protrusion_radius_mm)[0]
    return _TemplateParts(sites, normals, face, nose, tip, float(own), quadric_relief(sites[face]))


def quadric_relief(points: np.ndarray) -> float:
    """RMS distance (mm) of ``points`` (N, 3), model frame (z along the view), from the least-squares quadric
    height field ``z = f(x, y)`` over them: what a ball, a plate or a cheek lacks and a face has (the nose,
    the eye sockets, the mouth). NaN for fewer than 12 points."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 12:
        return float("nan")
    x, y = p[:, 0] - p[:, 0].mean(), p[:, 1] - p[:, 1].mean()
    a = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    coef, *_ = np.linalg.lstsq(a, p[:, 2], rcond=None)
    return float(np.sqrt(np.mean((p[:, 2] - a @ coef) ** 2)))


def _turn(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """(3, 3) rotation: pitch about x, then yaw about y (camera frame, y down)."""
    a, b = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    ry = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(b), -np.sin(b)], [0.0, np.sin(b), np.cos(b)]])
    return ry @ rx


class _Score(NamedTuple):
    """How well a pose puts the template on the scan: the shares of its face region and nose on the scan,
    the RMS distance of the face region's inliers and its truncated mean squared distance (a missing
    point counts as ``inlier_mm``, mm^2)."""

    face: float
    nose: float
    rms: float
    cost: float


def _scan_relief(surface, parts: _TemplateParts, rotation, translation, scale, inlier_mm) -> float:
    """:func:`quadric_relief` of the scan points under the template's face region (in the template's frame)
    over the template's own."""
    x = scale * parts.sites[parts.face] @ rotation.T + translation
    c = closest_points(surface, x, parts.normals[parts.face] @ rotation.T, max_distance=inlier_mm, exact=True)
    local = (c.points[c.valid] - translation) @ rotation / scale
    return quadric_relief(local) / max(parts.relief_mm, 1e-6)


def _score(surface, parts: _TemplateParts, rotation, translation, scale, inlier_mm, exact=False) -> _Score:
    """The :class:`_Score` of a pose (a point is on the scan within ``inlier_mm``, normals within 60 degrees)."""
    x = scale * parts.sites @ rotation.T + translation
    c = closest_points(surface, x, parts.normals @ rotation.T, max_distance=2.0 * inlier_mm, exact=exact)
    dist = np.where(c.valid, np.abs(c.signed_distance), np.inf)
    ok = dist < inlier_mm
    f = ok & parts.face
    rms = float(np.sqrt(np.mean(dist[f] ** 2))) if f.any() else np.inf
    cost = float(np.mean(np.minimum(dist[parts.face], inlier_mm) ** 2))
    return _Score(float(f.sum() / parts.face.sum()), float(ok[parts.nose].mean()), rms, cost)


def _best_pose(surface: ScanSurface, parts: _TemplateParts, candidates: NoseCandidates, config: AutoInitConfig):
    """The best rigid pose over every candidate, yaw and pitch: (rotation, translation, score, n tried)."""
    best, tried = None, 0
    weights = np.where(parts.nose, config.nose_weight, 1.0)  # the nose, the most telling part, holds the fit
    for centre in candidates.points:
        for yaw in config.yaw_deg:
            for pitch in config.pitch_deg:
                r0 = _turn(yaw, pitch)
                t0 = centre - r0 @ parts.nose_tip
                wide = rigid_icp(surface, parts.sites, parts.normals, rotation=r0, translation=t0, max_iter=15,
                                 max_distance=20.0, trim=0.7, tol=1e-3, weights=weights)
                near = rigid_icp(surface, parts.sites, parts.normals, rotation=wide.rotation,
                                 translation=wide.translation, max_iter=15, max_distance=6.0, trim=0.85, tol=1e-4,
                                 weights=weights)
                tried += 1
                if np.linalg.norm(near.rotation @ parts.nose_tip + near.translation - centre) > config.nose_shift_mm:
                    continue  # the template's nose left the candidate: another part of the scan took it
                score = _score(surface, parts, near.rotation, near.translation, 1.0, config.inlier_mm)
                if best is None or score.cost < best[0].cost:
                    best = (score, near.rotation, near.translation)
    if best is None:
        return None, None, _Score(0.0, 0.0, np.inf, np.inf), tried
    return best[1], best[2], best[0], tried


def _similarity_icp(surface: ScanSurface, parts: _TemplateParts, rotation, translation, n_iter: int = 10,
                    max_distance: float = 6.0, trim: float = 0.8):
    """Trimmed point-to-point ICP with scale (Umeyama on closest points) of the template's face region (its
    outer sites, beyond the scan's edge or on the hair, would pull it smaller): (rotation, translation, scale)."""
    r, t, s = rotation, translation, 1.0
    sites, normals = parts.sites[parts.face], parts.normals[parts.face]
    for _ in range(n_iter):
        x = s * sites @ r.T + t
        c = closest_points(surface, x, normals @ r.T, max_distance=max_distance, exact=True)
        ok = np.flatnonzero(c.valid)
        if len(ok) < 20:
            break
        ok = ok[c.distance[ok] <= np.quantile(c.distance[ok], trim)]
        sim = umeyama(sites[ok], c.points[ok], with_scale=True)
        r, t, s = sim.rotation, sim.translation, sim.scale
    return r, t, float(s)


# --------------------------------------------------------------------------- the face

def _fit_expression(surface: ScanSurface, template: FaceTemplate, parameters, rotation, translation, scale):
    """The global model on the template at ``scale``, from the pose: the fine mesh in the camera frame and the
    final pose."""
    first = tuple(p for p in parameters if p.name != "jaw_protrude")  # as the landmark initialisation
    model: FaceModel = build_face_model(template, first, rest=template.coarse_vertices * scale)
    nc = template.n_coarse
    site_matrix = template.subdivision[:nc].tocsr()
    glob = fit_global(model, surface, np.zeros(model.n_parameters), rotation, translation, site_matrix,
                      model.detail[:nc], max_iter=20, max_distance=8.0, exact=True, site_correction=True)
    fine = (np.asarray(template.subdivision @ glob.coarse_vertices) + model.detail
            + model.fine_correction(glob.parameters))
    return fine @ glob.rotation.T + glob.translation, glob.rotation, glob.translation


def _verdict(face: float, rms: float, scale: float, bump: float, relief: float, config: AutoInitConfig) -> str:
    """Why the fit is not a face ("" when it is): each failed physical test, named with its value."""
    why = []
    if face < config.min_face_inliers:
        why.append(f"{face:.0%} of the template's face region on the scan (expected >= {config.min_face_inliers:.0%})")
    if not rms <= config.max_rms_mm:
        why.append(f"fit RMS {rms:.2f} mm (expected <= {config.max_rms_mm} mm)")
    lo, hi = config.scale_range
    if not lo <= scale <= hi:
        why.append(f"size {scale:.2f} x the template's (expected {lo}-{hi})")
    if not bump >= config.min_nose_protrusion:
        why.append(f"nose protrusion {bump:.2f} x the template's (expected >= {config.min_nose_protrusion})")
    if not relief >= config.min_relief:
        why.append(f"relief {relief:.2f} x the template's (expected >= {config.min_relief}: a smooth surface)")
    return "; ".join(why)


def _no_face(message: str, t0: float, tried: int = 0, **figures) -> FaceDetection:
    base = dict(rotation=np.eye(3), translation=np.zeros(3), scale=float("nan"), face_inliers=0.0,
                nose_inliers=0.0, residual_rms_mm=float("inf"), nose_protrusion=float("nan"), relief=float("nan"))
    base.update(figures)
    return FaceDetection(found=False, landmarks=MappingProxyType({}), confidence=0.0, n_hypotheses=tried,
                         seconds=time.perf_counter() - t0, message=f"no face: {message}", **base)


def find_face(xyz, template: FaceTemplate, parameters, texture=None,
              config: AutoInitConfig | None = None) -> FaceDetection:
    """Find the face in a scan and its inner-face landmarks (module docstring).

    Parameters
    ----------
    xyz : (H, W, 3) organized scan or (N, 3) points, float, mm, camera frame, NaN where invalid
    template : FaceTemplate, the tracker's template (its landmarks and regions)
    parameters : sequence of ParameterSpec, the global model's (the tracker's)
    texture : optional, (H, W) or (N,) (not used yet: the search is geometric)
    config : AutoInitConfig, optional

    Returns
    -------
    FaceDetection
        ``found`` False, with the reason in ``message``, where there is no face (never a fit that
        failed the tests).
    """
    cfg = AutoInitConfig() if config is None else config
    t0 = time.perf_counter()
    parts = _template_parts(template, cfg)
    try:
        surface = prepare_scan(xyz, texture, stride=cfg.scan_stride)
    except ScanError as exc:
        return _no_face(f"the scan can't be used ({exc})", t0)
    candidates = nose_candidates(surface.points, cfg)
    if len(candidates.points) == 0:
        return _no_face("nothing protrudes from the scan (no nose-tip candidate)", t0)
    # the most protruding candidate whose fit passes every test is the nose; the others are tried in turn
    tried, reasons, first_fail = 0, [], None
    for k in range(len(candidates.points)):
        fit = _fit_at(surface, template, parameters, parts, candidates.points[k], cfg)
        tried += fit["tried"]
        if not fit["why"]:
            return _face(surface, template, fit, tried, t0, cfg)
        reasons.append(f"candidate {k + 1}: {fit['why']}")
        first_fail = first_fail or fit
    return _no_face("; ".join(reasons), t0, tried, **(first_fail.get("figures") or {}))


def _fit_at(surface, template, parameters, parts: _TemplateParts, centre, cfg: AutoInitConfig) -> dict:
    """The template fitted with its nose tip on ``centre``: the pose over the yaw/pitch grid, the size, the
    expression, and the tests' verdict (``why``: "" when it is a face)."""
    r, t, score, tried = _best_pose(surface, parts, NoseCandidates(centre[None], np.zeros(1)), cfg)
    if r is None or score.face < 0.5 * cfg.min_face_inliers:
        return {"why": "no pose puts the template's face region on the scan with its nose there", "tried": tried}
    r, t, scale = _similarity_icp(surface, parts, r, t)
    lo, hi = cfg.scale_range
    if not lo <= scale <= hi:
        return {"why": f"size {scale:.2f} x the template's (expected {lo}-{hi})", "tried": tried}
    fine, r, t = _fit_expression(surface, template, parameters, r, t, scale)
    face, nose, rms, _ = _score(surface, parts, r, t, scale, cfg.inlier_mm, exact=True)
    tip = fine[template.landmarks[NOSE_TIP]]
    bump = float(protrusion(_voxel_thin(surface.points, cfg.voxel_mm), tip[None], cfg.protrusion_radius_mm)[0]
                 / max(parts.nose_protrusion_mm, 1e-6))
    relief = _scan_relief(surface, parts, r, t, scale, cfg.inlier_mm)
    figures = dict(rotation=r, translation=t, scale=scale, face_inliers=face, nose_inliers=nose,
                   residual_rms_mm=rms, nose_protrusion=bump, relief=relief)
    return {"why": _verdict(face, rms, scale, bump, relief, cfg), "tried": tried, "figures": figures, "fine": fine}


def _face(surface, template, fit: dict, tried: int, t0: float, cfg: AutoInitConfig) -> FaceDetection:
    f = fit["figures"]
    landmarks = _project_landmarks(surface, template, fit["fine"], cfg.landmark_max_distance_mm)
    confidence = float(np.clip(f["face_inliers"] * min(f["nose_protrusion"], 1.0)
                               * (1.0 - f["residual_rms_mm"] / cfg.max_rms_mm), 0.0, 1.0))
    return FaceDetection(found=True, landmarks=MappingProxyType(landmarks), confidence=confidence,
                         n_hypotheses=tried, seconds=time.perf_counter() - t0,
                         message=(f"face found: {len(landmarks)} landmarks, confidence {confidence:.2f} "
                                  f"({f['face_inliers']:.0%} of the face region and {f['nose_inliers']:.0%} of the "
                                  f"nose on the scan, RMS {f['residual_rms_mm']:.2f} mm, size {f['scale']:.2f})"),
                         **f)


def _project_landmarks(surface: ScanSurface, template: FaceTemplate, fine_cam: np.ndarray,
                       max_distance: float) -> dict[int, tuple[float, float, float]]:
    """The template's inner-face landmark vertices of the fitted mesh, moved to their closest scan points (those
    within ``max_distance``)."""
    numbers = [n for n in INNER_FACE if n in template.landmarks]
    c = closest_points(surface, fine_cam[template.landmark_indices(numbers)], max_distance=max_distance, exact=True)
    return {n: tuple(float(v) for v in p) for n, p, ok in zip(numbers, c.points, c.valid) if ok}
