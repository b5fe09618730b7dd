"""Real heads performing expressions: ICT-FaceKit subjects for the tracker, with ground truth.

:func:`make_head_sequence` is the counterpart of :func:`rig.sim.subject.make_sequence`
for the heads of :mod:`rig.sim.heads` (a morphable model built from scans of
real people, test data that nothing in the tracker is built from): a random
identity and skin, an expression sequence of one of :data:`HEAD_KINDS` (the
model's ARKit-style shapes, weights changing with time), under rigid head
motion about a random placement in front of the rig.

Expression kinds
----------------
``smile``           both mouth corners up and out, the cheeks squinting
``brows``           brows raised, then lowered (frown)
``talk``            speech: syllables of 4-8 frames, each a jaw opening (``jawOpen`` 0.15-0.4:
                    the lower lip 5-15 mm down) with one lip shape (open, funnel "o",
                    pucker "u", stretched "e", closed "m")
``jaw_open``        a slow wide jaw opening (``jawOpen`` up to 0.8: the lower lip ~28 mm down)
``smile_one_side``  one mouth corner (the subject's left) and its cheek
``brow_one_side``   one brow raised (the subject's right), the other lowered after it
``cheek_puff``      both cheeks blown out, the lips pressed and pursed
``mixed``           an asymmetric smile, raised brows and the jaw opening with a funnel, out of phase

Weights go from neutral at frame 0 to full and back every ``period_frames``
(``talk``: its syllables within an envelope that starts at neutral); each
sequence scales its kind's weights by a factor in [0.75, 1].

Markers
-------
:data:`HEAD_MARKER_NAMES`: points on the face's skin (cheeks, forehead, above a
brow, the side of the nose, beside the mouth corners, the philtrum, below the
lower lip, the chin, the lower cheeks over the jaw), placed frontally on the
subject's neutral face from landmark-relative positions and kept at least
:data:`MIN_MARKER_LANDMARK_MM` from every iBUG-68 landmark vertex: the tracker's
landmark term pins the landmarks, so markers on them would measure the clicks,
not the tracking.

Landmarks
---------
:meth:`HeadSequence.landmarks` gives the first frame's inner-face landmarks
(iBUG 18-68) with Gaussian error per axis (2 mm: a click or a detector); with a
scan, only those whose *true* position the scan has a point near (a detector
finds no landmark in the projector's shadow).

Scans
-----
- :meth:`HeadSequence.scan`: direct sampling (:func:`rig.sim.subject.sample_scan`)
  through the pinhole of the sequence's camera: fast, noiseless texture.
- :meth:`HeadSequence.fringe_scan`: the set rendered on a :class:`LabRig` with
  integrating pixels (:class:`rig.sim.area.AreaRenderer`, 3 x 3 subpixels),
  the gain set by auto exposure on the face in the first frame and held for
  the sequence (as a lab locks it for a recording), then decoded by
  :class:`rig.decode.Decoder` with the rig's calibration as its lab estimated
  it (:func:`rig.sim.lab_calibration.calibrate_rig`), not the truth that
  rendered the images.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from rig.sim.heads import REGIONS, HeadModel, HeadPlacement
from rig.sim.scenes import Mesh, MeshScene
from rig.sim.subject import SyntheticScan, sample_scan
from rig.sim.surface_points import SurfacePoints, surface_points_frontal

__all__ = ["HEAD_KINDS", "HEAD_MARKER_NAMES", "MIN_MARKER_LANDMARK_MM", "LabRig", "lab_rig", "HeadSequence",
           "head_expression_weights", "make_head_sequence"]

HEAD_KINDS = ("smile", "brows", "talk", "jaw_open", "smile_one_side", "brow_one_side", "cheek_puff", "mixed")

HEAD_MARKER_NAMES = ("cheek_left", "cheek_right", "forehead", "above_brow_left", "nose_side_left",
                     "beside_mouth_left", "beside_mouth_right", "philtrum", "below_lower_lip", "chin",
                     "lower_cheek_left", "lower_cheek_right")

#: Least distance of a marker from every landmark vertex of the subject's neutral face, mm.
MIN_MARKER_LANDMARK_MM = 5.0

#: Times of the three exposures of a set, s (a 120 Hz camera).
_SET_TIMES = (0.0, 1 / 120, 2 / 120)


# --------------------------------------------------------------------------- expressions


def _ramp(t, period, delay=0.0):
    """0 -> 1 -> 0 raised cosine of ``period`` frames, starting at ``delay`` (0 before)."""
    x = (t - delay) / period
    return np.where(t >= delay, 0.5 * (1.0 - np.cos(2 * np.pi * x)), 0.0)


def _syllables(n_frames: int, rng) -> list[dict[str, float]]:
    """Speech-like mouth weights per frame: syllables of 4-8 frames, each a jaw opening with a lip shape
    (raised sine within the syllable), inside an envelope that rises from neutral over 6 frames."""
    shapes = (
        {"jawOpen": 1.0, "mouthLowerDown_L": 0.35, "mouthLowerDown_R": 0.35},  # "a"
        {"jawOpen": 0.55, "mouthFunnel": 1.0},  # "o"
        {"jawOpen": 0.25, "mouthPucker": 1.0, "mouthFunnel": 0.3},  # "u"
        {"jawOpen": 0.45, "mouthStretch_L": 0.5, "mouthStretch_R": 0.5, "mouthSmile_L": 0.2,
         "mouthSmile_R": 0.2},  # "e"
        # "m": the jaw a little open, the lips closed over it (mouthClose never exceeds jawOpen)
        {"jawOpen": 0.3, "mouthClose": 0.27, "mouthPress_L": 0.4, "mouthPress_R": 0.4},
    )
    out = [dict() for _ in range(n_frames)]
    t = 0
    while t < n_frames:
        length = int(rng.integers(4, 9))
        shape = shapes[int(rng.integers(len(shapes)))]
        jaw = float(rng.uniform(0.15, 0.4))  # speech opens the jaw 5-15 mm at the lips, not a yawn
        for k in range(length):
            if t + k >= n_frames:
                break
            s = math.sin(math.pi * (k + 0.5) / length)
            envelope = min(1.0, (t + k) / 6.0)
            w = out[t + k]
            for name, v in shape.items():
                w[name] = w.get(name, 0.0) + (jaw if name in ("jawOpen", "mouthClose") else 1.0) * v * s * envelope
        t += length
    return out


def head_expression_weights(kind: str, n_frames: int, period_frames: int = 40, rng=None) -> list[dict[str, float]]:
    """Expression weights (ICT shape name -> weight in [0, 1]) per frame of a sequence of ``kind``.

    Parameters
    ----------
    kind : one of :data:`HEAD_KINDS` (module docstring)
    n_frames : int
    period_frames : int, frames from neutral to full and back
    rng : seed or Generator: the sequence's amplitude and the syllables of ``talk``

    Returns
    -------
    list of ``n_frames`` dicts; frame 0 is neutral (all weights 0)
    """
    if kind not in HEAD_KINDS:
        raise ValueError(f"kind: expected one of {HEAD_KINDS}, got {kind!r}")
    if n_frames < 1 or period_frames < 2:
        raise ValueError(f"n_frames, period_frames: expected >= 1 and >= 2, got {n_frames}, {period_frames}")
    g = np.random.default_rng(rng)
    gain = float(g.uniform(0.75, 1.0))
    t = np.arange(n_frames, dtype=np.float64)
    p = float(period_frames)
    r = _ramp(t, p)
    r2 = _ramp(t, p, p / 4) * (t < 1.25 * p)  # a quarter period later, one bump
    s = np.sin(2 * np.pi * t / p)
    up, down = np.clip(s, 0, None), np.clip(-s, 0, None)
    if kind == "talk":
        frames = _syllables(n_frames, g)
    else:
        tracks: dict[str, np.ndarray] = {}
        if kind == "smile":
            tracks = {"mouthSmile_L": r, "mouthSmile_R": 0.9 * r, "cheekSquint_L": 0.4 * r, "cheekSquint_R": 0.4 * r}
        elif kind == "brows":
            tracks = {"browInnerUp_L": up, "browInnerUp_R": up, "browOuterUp_L": up, "browOuterUp_R": up,
                      "browDown_L": down, "browDown_R": down}
        elif kind == "jaw_open":
            tracks = {"jawOpen": 0.8 * r, "mouthLowerDown_L": 0.2 * r, "mouthLowerDown_R": 0.2 * r}
        elif kind == "smile_one_side":
            tracks = {"mouthSmile_L": r, "cheekSquint_L": 0.5 * r, "mouthLeft": 0.25 * r}
        elif kind == "brow_one_side":
            tracks = {"browInnerUp_R": r, "browOuterUp_R": r, "browDown_L": 0.7 * r2}
        elif kind == "cheek_puff":
            tracks = {"cheekPuff_L": r, "cheekPuff_R": r, "mouthPress_L": 0.3 * r, "mouthPress_R": 0.3 * r,
                      "mouthPucker": 0.3 * r}
        elif kind == "mixed":
            tracks = {"mouthSmile_L": r, "mouthSmile_R": 0.5 * r, "browInnerUp_L": r2, "browInnerUp_R": r2,
                      "browOuterUp_L": 0.7 * r2, "jawOpen": 0.5 * r2, "mouthFunnel": 0.4 * r2}
        frames = [{name: float(v[k]) for name, v in tracks.items()} for k in range(n_frames)]
    out = []
    for k, w in enumerate(frames):
        w = {} if k == 0 else {name: float(np.clip(gain * v, 0.0, 1.0)) for name, v in w.items() if v > 0}
        out.append(w)
    return out


# --------------------------------------------------------------------------- the rig


@dataclass(frozen=True, eq=False)
class LabRig:
    """A rig to scan with: its truth renders the fringes, its lab's estimate decodes them.

    Attributes
    ----------
    rig : rig.sim.rigs.RandomRig, the truth (calibration, projector and sensor physics, patterns)
    calibration : rig.calibration.Calibration, what the decoder got (the lab's estimate, or the truth when
        ``estimated`` is False)
    estimated : bool
    report : str, the lab calibration's summary (reprojection errors, phase table), or ""
    """

    rig: object
    calibration: object
    estimated: bool
    report: str = ""
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def camera_matrix(self) -> np.ndarray:
        """(3, 3) the true camera matrix (direct scans use it, without the lens distortion)."""
        return np.asarray(self.rig.calibration.camera_matrix, dtype=np.float64)

    @property
    def image_size(self) -> tuple[int, int]:
        w, h = self.rig.calibration.camera_size
        return int(w), int(h)

    def renderer(self):
        """The rig's :class:`rig.sim.area.AreaRenderer` (3 x 3 subpixels, built once)."""
        if "area" not in self._cache:
            from rig.sim.area import AreaRenderer

            self._cache["area"] = AreaRenderer(self.rig.calibration, self.rig.settings, 3)
        return self._cache["area"]

    def decoder(self):
        """``rig.decode.Decoder(calibration, spec)`` (built once)."""
        if "decoder" not in self._cache:
            from rig.decode import Decoder

            self._cache["decoder"] = Decoder(self.calibration, self.rig.spec)
        return self._cache["decoder"]

    def patterns(self) -> np.ndarray:
        if "patterns" not in self._cache:
            from rig.patterns import fringe_patterns

            self._cache["patterns"] = fringe_patterns(self.rig.spec)
        return self._cache["patterns"]


def lab_rig(rng=None, estimated: bool = True, attempts: int = 3) -> LabRig:
    """A random rig (:func:`rig.sim.rigs.random_rig`) with its lab's calibration.

    Parameters
    ----------
    rng : seed or Generator of the rig and of its calibration's captures
    estimated : calibrate it as its lab would (about 30 s); False: the decoder gets the truth
    attempts : calibration tries (a lab whose calibration fails captures the target again)

    Raises
    ------
    rig.calibration.CalibrationError
        Every attempt failed.
    """
    from rig.calibration import CalibrationError
    from rig.sim.lab_calibration import calibrate_rig
    from rig.sim.rigs import random_rig

    g = np.random.default_rng(rng)
    rig = random_rig(g)
    if not estimated:
        return LabRig(rig=rig, calibration=rig.calibration, estimated=False)
    out = LabRig(rig=rig, calibration=rig.calibration, estimated=True)
    error = None
    for _ in range(max(1, int(attempts))):
        try:
            cal = calibrate_rig(rig, g, renderer=out.renderer())
        except CalibrationError as exc:
            error = exc
            continue
        return LabRig(rig=rig, calibration=cal.calibration, estimated=True, report=cal.describe(),
                      _cache=out._cache)
    raise error


# --------------------------------------------------------------------------- the sequence


def _marker_xy(lm: np.ndarray) -> np.ndarray:
    """(M, 2) frontal head-frame positions of :data:`HEAD_MARKER_NAMES` from the neutral landmarks (68, 3)."""
    def p(n):
        return lm[n - 1, :2]

    brow_y = lm[17:27, 1].mean()
    xy = {
        "cheek_left": (p(47)[0], p(47)[1] + 28.0),
        "cheek_right": (p(42)[0], p(42)[1] + 28.0),
        "forehead": (0.0, brow_y - 25.0),
        "above_brow_left": (0.8 * p(25)[0], p(25)[1] - 13.0),
        "nose_side_left": (p(36)[0] + 4.0, 0.45 * p(36)[1]),
        "beside_mouth_left": (p(55)[0] + 9.0, p(55)[1]),
        "beside_mouth_right": (p(49)[0] - 9.0, p(49)[1]),
        "philtrum": (3.0, 0.5 * (p(34)[1] + p(52)[1])),
        "below_lower_lip": (0.0, p(58)[1] + 8.0),
        "chin": (0.0, p(9)[1] - 10.0),
        "lower_cheek_left": (0.5 * (p(12)[0] + p(55)[0]), 0.5 * (p(12)[1] + p(55)[1])),
        "lower_cheek_right": (0.5 * (p(6)[0] + p(49)[0]), 0.5 * (p(6)[1] + p(49)[1])),
    }
    return np.array([xy[n] for n in HEAD_MARKER_NAMES], dtype=np.float64)


def _face_points(vertices: np.ndarray, faces: np.ndarray, region: np.ndarray, xy: np.ndarray) -> SurfacePoints:
    """Frontal surface points at ``xy`` on the triangles of the face region only."""
    face = REGIONS.index("face")
    on_face = np.flatnonzero(np.all(region[faces] == face, axis=1))
    pts = surface_points_frontal(vertices, faces[on_face], xy)
    return SurfacePoints(on_face[pts.triangles], pts.barycentric)


@dataclass(frozen=True, eq=False)
class HeadSequence:
    """An ICT head performing an expression sequence under head motion, with ground truth.

    Attributes
    ----------
    model : HeadModel
    identity : (n_identity,) float64, the identity weights
    kind : str, one of :data:`HEAD_KINDS`
    weights : tuple of dict, expression weights per frame
    poses : (T, 4, 4) float64, head frame -> camera frame per frame
    faces : (F, 3) int32, the closed mesh's triangles
    albedo : (V,) float64 in [0, 1], the skin (and hair, eyes, mouth) albedo
    region : (V,) int8, :data:`rig.sim.heads.REGIONS` index per vertex
    marker_names : tuple of str
    marker_points : SurfacePoints on the closed mesh
    placement : HeadPlacement of frame 0
    rig : LabRig or None (None: the default camera for direct scans, no fringe scans)
    seed : int, base seed of the scans' noise
    """

    model: HeadModel
    identity: np.ndarray
    kind: str
    weights: tuple
    poses: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray
    region: np.ndarray
    marker_names: tuple
    marker_points: SurfacePoints
    placement: HeadPlacement
    rig: LabRig | None
    seed: int
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_frames(self) -> int:
        return len(self.weights)

    def __len__(self) -> int:
        return self.n_frames

    def _identity_shape(self) -> np.ndarray:
        if "identity" not in self._cache:
            self._cache["identity"] = self.model.shape(self.identity)
        return self._cache["identity"]

    def head_vertices(self, t: int) -> np.ndarray:
        """(V, 3) float64, mm, head frame: the closed mesh at frame ``t``."""
        if not 0 <= t < self.n_frames:
            raise IndexError(f"t: expected a frame in [0, {self.n_frames - 1}], got {t}")
        v = self._identity_shape().copy()
        m = self.model
        for name, w in self.weights[t].items():
            if w:
                v += w * m.expression[m.expression_names.index(name)]
        return m.close(v)

    def vertices(self, t: int) -> np.ndarray:
        """(V, 3) float64, mm, camera frame: the subject at frame ``t``."""
        v = self.head_vertices(t)
        pose = self.poses[t]
        return v @ pose[:3, :3].T + pose[:3, 3]

    @property
    def markers(self) -> np.ndarray:
        """(T, M, 3) float64, mm, camera frame: the true marker trajectories."""
        if "markers" not in self._cache:
            self._cache["markers"] = np.stack([self.marker_points.positions(self.vertices(t), self.faces)
                                               for t in range(self.n_frames)])
        return self._cache["markers"]

    def marker_landmark_distance(self) -> np.ndarray:
        """(M,) float64, mm: each marker's distance to the nearest landmark vertex on the neutral face."""
        v = self.model.close(self._identity_shape())
        markers = self.marker_points.positions(v, self.faces)
        lm = v[self.model.ibug68]
        return np.linalg.norm(markers[:, None] - lm[None], axis=2).min(axis=1)

    def true_landmarks(self, t: int = 0) -> np.ndarray:
        """(68, 3) float64, mm, camera frame: the landmark vertices at frame ``t``."""
        return self.vertices(t)[self.model.ibug68]

    def landmarks(self, t: int = 0, noise_mm: float = 0.0, rng=None, numbers=None, xyz=None,
                  max_distance_mm: float = 2.0) -> dict[int, list[float]]:
        """iBUG-68 landmarks at frame ``t`` (camera frame, mm), as a click or a detector gives them.

        Parameters
        ----------
        t : int
        noise_mm : float, standard deviation of the Gaussian error per axis, mm
        rng : seed or Generator of that error
        numbers : iBUG numbers to give (default the inner face, 18..68)
        xyz : (H, W, 3) or (N, 3) scan, optional: only the landmarks whose true position has a scan point
            within ``max_distance_mm`` are given (none in the projector's shadow)
        """
        if noise_mm < 0:
            raise ValueError(f"noise_mm: expected >= 0, got {noise_mm}")
        g = np.random.default_rng(rng)
        numbers = tuple(range(18, 69)) if numbers is None else tuple(int(n) for n in numbers)
        pts = self.true_landmarks(t)
        keep = set(numbers)
        if xyz is not None:
            from scipy.spatial import cKDTree

            cloud = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
            cloud = cloud[np.all(np.isfinite(cloud), axis=1)]
            if len(cloud) == 0:
                return {}
            d, _ = cKDTree(cloud).query(pts[[n - 1 for n in numbers]])
            keep = {n for n, dd in zip(numbers, d) if dd <= max_distance_mm}
        noise = g.normal(0.0, noise_mm, (len(numbers), 3)) if noise_mm > 0 else np.zeros((len(numbers), 3))
        return {n: [float(c) for c in pts[n - 1] + e] for n, e in zip(numbers, noise) if n in keep}

    def scan(self, t: int, depth_noise_mm: float = 0.2, n_holes: int = 2) -> SyntheticScan:
        """Direct-sampled scan of frame ``t`` through the rig's camera pinhole (seeded by the sequence and ``t``)."""
        k = None if self.rig is None else self.rig.camera_matrix
        size = (640, 480) if self.rig is None else self.rig.image_size
        return sample_scan(self.vertices(t), self.faces, self.albedo, rng=(self.seed, t), camera_matrix=k,
                           image_size=size, depth_noise_mm=depth_noise_mm, n_holes=n_holes)

    def _exposure(self, area, geometry) -> tuple[float, float]:
        """(exposure_us, gain): auto exposure on the lit face of frame 0, held for the sequence."""
        if "exposure" not in self._cache:
            from rig.sim.area import exposure_gain

            g0 = geometry if geometry is not None else area.geometry(self._mesh(0))
            tri = area.centre_values(g0.triangle)
            bary = area.centre_values(g0.barycentric)
            hit = tri >= 0
            corner = np.argmax(bary[hit], axis=1)
            face = np.zeros(tri.shape, bool)
            face[hit] = self.region[self.faces[tri[hit], corner]] == REGIONS.index("face")
            e = exposure_gain(area.full_white(g0), area.centre_values(g0.lit) & face)
            self._cache["exposure"] = (self.rig.rig.settings.reference_exposure_us * e.exposure_scale, e.gain)
        return self._cache["exposure"]

    def _mesh(self, t: int) -> Mesh:
        return Mesh(self.vertices(t), self.faces, self.albedo)

    def fringe_scan(self, t: int) -> SyntheticScan:
        """Scan of frame ``t`` by the sequence's :class:`LabRig`: rendered with integrating pixels, decoded.

        Returns
        -------
        SyntheticScan
            ``xyz`` (H, W, 3) float32 mm, camera frame, NaN where the decoder gave no point; ``texture``
            (H, W) float32, the decoded texture over its peak (NaN where invalid); ``triangle`` all -1;
            ``decoded`` the decoder's status; ``message`` its warnings.
        """
        if self.rig is None:
            raise ValueError("fringe_scan: the sequence has no rig (make_head_sequence(..., rig=lab_rig(...)))")
        area = self.rig.renderer()
        mesh = self._mesh(t)
        geometry = area.geometry(mesh)
        exposure_us, gain = self._exposure(area, geometry if t == 0 else None)
        rendered = area.render_set(MeshScene(mesh), self.rig.patterns(), _SET_TIMES, exposure_us=exposure_us,
                                   gain=gain, rng=(self.seed, t, 7))
        scan = self.rig.decoder().decode(rendered.images)
        xyz = np.where(scan.mask[..., None], scan.xyz, np.nan).astype(np.float32)
        tex = np.asarray(scan.texture, dtype=np.float32)
        peak = float(np.nanmax(np.where(scan.mask, tex, np.nan))) if scan.mask.any() else 1.0
        texture = np.where(scan.mask, tex / max(peak, 1e-6), np.nan).astype(np.float32)
        return SyntheticScan(xyz=xyz, texture=texture, triangle=np.full(scan.mask.shape, -1, dtype=np.int32),
                             decoded=bool(scan.status.ok), message="; ".join(scan.status.warnings))


def _smooth_path(n_frames: int, rng, amplitude: float, dims: int) -> np.ndarray:
    """(n_frames, dims): each component a sum of two sinusoids of random periods (60-160 frames) and
    phases, 0 at frame 0, scaled to at most ``amplitude``."""
    t = np.arange(n_frames, dtype=np.float64)
    out = np.zeros((n_frames, dims))
    for d in range(dims):
        for _ in range(2):
            period, phase = rng.uniform(60.0, 160.0), rng.uniform(0, 2 * np.pi)
            out[:, d] += np.sin(2 * np.pi * t / period + phase) - np.sin(phase)
        peak = np.abs(out[:, d]).max()
        out[:, d] *= amplitude * rng.uniform(0.6, 1.0) / max(peak, 1e-9)
    return out


def make_head_sequence(model: HeadModel, kind: str = "smile", n_frames: int = 40, rng=0, rig: LabRig | None = None,
                       period_frames: int = 40, yaw_deg: float = 15.0, pitch_deg: float = 10.0,
                       roll_deg: float = 8.0, max_rotation_deg: float = 8.0, max_translation_mm: float = 15.0,
                       identity=None, expression_weights=None) -> HeadSequence:
    """An ICT head performing an expression sequence (module docstring).

    Parameters
    ----------
    model : HeadModel (:func:`rig.sim.heads.load_head_model`)
    kind : one of :data:`HEAD_KINDS`
    n_frames : int
    rng : seed or Generator: the identity, skin, amplitude, placement, head path and scans' noise
    rig : LabRig to scan with (:func:`lab_rig`), or None (direct scans through the default camera at 800 mm)
    period_frames : frames from neutral to full and back
    yaw_deg, pitch_deg, roll_deg : the first frame's placement is drawn within +- these; its distance within
        40 mm of the rig's working distance (450-800 mm), the face's centre near the camera's axis
    max_rotation_deg, max_translation_mm : amplitude of the head's motion about that placement
    identity : (n_identity,) weights, optional (default drawn: :meth:`HeadModel.random_identity`)
    expression_weights : list of dicts, optional, instead of :func:`head_expression_weights`

    Returns
    -------
    HeadSequence
    """
    if n_frames < 1:
        raise ValueError(f"n_frames: expected at least 1, got {n_frames}")
    # separate streams, so that one seed gives the same subject, placement and path whatever the kind
    g_subject, g_expression, g_path, g_scan = np.random.default_rng(rng).spawn(4)
    ident = model.random_identity(g_subject) if identity is None else np.asarray(identity, dtype=np.float64)
    weights = (head_expression_weights(kind, n_frames, period_frames, g_expression) if expression_weights is None
               else [dict(w) for w in expression_weights])
    if len(weights) != n_frames:
        raise ValueError(f"expression_weights: expected {n_frames} frames, got {len(weights)}")
    head = model.head(ident, None, rng=g_subject)
    working = 800.0 if rig is None else float(rig.rig.working_distance_mm)
    lo, hi = max(450.0, working - 40.0), min(800.0, working + 40.0)
    g = g_path
    base = HeadPlacement(float(g.uniform(-yaw_deg, yaw_deg)), float(g.uniform(-pitch_deg, pitch_deg)),
                         float(g.uniform(-roll_deg, roll_deg)), float(g.uniform(lo, hi)),
                         (float(g.uniform(-10, 10)), float(15.0 + g.uniform(-10, 10))))
    angles = _smooth_path(n_frames, g, max_rotation_deg, 3)
    shifts = _smooth_path(n_frames, g, max_translation_mm, 3)
    poses = np.stack([HeadPlacement(base.yaw_deg + a[0], base.pitch_deg + a[1], base.roll_deg + a[2],
                                    base.distance_mm + s[2], (base.offset_mm[0] + s[0], base.offset_mm[1] + s[1])
                                    ).transform(head.head_center) for a, s in zip(angles, shifts)])
    neutral = model.close(model.shape(ident))
    markers = _face_points(neutral, head.faces, head.region, _marker_xy(neutral[model.ibug68]))
    seed = int(g_scan.integers(2 ** 31))
    return HeadSequence(model=model, identity=ident, kind=kind, weights=tuple(weights), poses=poses,
                        faces=head.faces, albedo=head.albedo, region=head.region, marker_names=HEAD_MARKER_NAMES,
                        marker_points=markers, placement=base, rig=rig, seed=seed)
