"""``rig bench robustness``: the decoder on random real heads, random rigs and the lab's calibration.

::

    rig bench robustness [--cases N] [--seed S] [--cases-per-rig K] [--heads PATH] [--workers W]
                         [--save DIR] [--only CASE ...]

Every case is drawn from the seed (``numpy.random.SeedSequence(seed, spawn_key=...)``:
one stream per rig, ``(rig,)``, and one per case, ``(rig, case number)``), so a
case is the same whatever the number of workers, and ``--only`` runs (and
``--save`` writes) a chosen one of a run:

* **a rig** (:func:`rig.sim.rigs.random_rig`: projector left, right or above,
  baseline, convergence, lenses, gamma, blur, black level, room light, sensor
  noise), shared by ``cases_per_rig`` cases, **calibrated as its lab would**
  (:func:`rig.sim.lab_calibration.calibrate_rig`: the ChArUco captures through
  ``calibrate_captures``, the phase table and the gamma from flat-board sets);
  the decoder gets that estimate, never the truth;
* **a head** of the ICT-FaceKit morphable model (:mod:`rig.sim.heads`):
  random identity, skin, hair, and an expression of one to four shapes, one of
  them jaw open, smile, pucker, funnel or cheek puff (one case in ten
  neutral);
* **a pose**: yaw +-30, pitch +-15, roll +-10 degrees, the nose tip 450-800 mm
  away, within 100 mm of the rig's working distance (a lab seats its subject
  where its rig is aimed), 15 +- 10 mm below and +-10 mm beside the camera's
  axis (the face's centre, not its nose tip, near the axis);
* **the capture**: a three-step set rendered with integrating pixels
  (:class:`rig.sim.area.AreaRenderer`, 3 x 3 subpixels), the gain set by auto
  exposure (the 99th percentile of the lit face under full white at 220 DN,
  gain 0.5-8, the exposure shortened below gain 0.5), then the sensor's noise.

Each set is decoded by ``rig.decode.Decoder(estimated_calibration, spec)``
and scored against the simulator's truth, counting every pixel the decoder
emitted (:func:`score_scan`); the same set decoded without the crosses' check
(``verify=False``, :mod:`rig.decode.verify`) is scored beside it, the peer of
the JSON's ``unverified``:

* **wrong-order pixels**: emitted pixels whose absolute phase is ``pi`` or more
  from the true phase (``2 pi * projector coordinate along the fringes /
  pitch``) of every lit surface point inside the pixel (its lit subpixels:
  a pixel across a silhouette placed on either surface it saw is not a wrong
  order; one placed on neither is, and so is an emitted pixel that no
  projector light reached). ``wrong_order_pixels_centre`` counts against the
  pixel's centre alone (those extra pixels are mixed pixels);
* **coverage** of the face region (lit pixel centres on the head's ``face``
  vertices, :data:`rig.sim.heads.REGIONS`): emitted with the right order /
  lit; the same for the neck and the ears;
* **depth RMS over the face**: decoded minus true camera ``z`` at the pixel
  centres of the face's right-order points (mixed pixels included);
* the decoder's status (``ok``, warnings) and its time.

The output: one line per case, a summary, the worst cases with their rig and
pose, and a last line of JSON. ``--save DIR`` writes each case to
``DIR/case_NNNN/``: the camera images (``00.png``...), ``truth.npz``
(:class:`CaseTruth`), the estimated calibration (``calibration.yaml``, the
decoder's input) and the true one, the pattern specification (``spec.json``)
and ``case.json`` (rig, pose, expression, gain, scores), so a case can be
decoded again (:func:`load_case`, :func:`rescore_case`).

Work is spread over ``workers`` spawned processes, one rig (its calibration
and its cases) at a time, each given its seeds, not objects.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from typing import NamedTuple
from pathlib import Path

import numpy as np

__all__ = ["BenchError", "heads_path_from", "CaseTruth", "CaseScore", "true_phase_of", "pixel_regions",
           "score_scan", "draw_expression", "draw_placement", "RenderedCase", "render_case", "run_robustness", "load_case", "rescore_case",
           "add_parser", "robustness_command"]

#: Shapes one of which every non-neutral case has (smile and cheek puff on both sides).
MAIN_EXPRESSIONS = ("jawOpen", "mouthSmile", "mouthPucker", "mouthFunnel", "cheekPuff")
#: Times of the three exposures of a set, s.
SET_TIMES = (0.0, 1 / 120, 2 / 120)
#: Region label of pixels that see no head (index -1 in the region maps).
BACKGROUND = "background"


class BenchError(ValueError):
    """Arguments of the benchmark that can't be used (a missing head model file, bad counts)."""


def heads_path_from(heads_path=None) -> Path:
    """The head model file: ``heads_path``, else ``$FACETRACK_DATA/ict-facekit/ict_head.npz``.

    Raises
    ------
    BenchError
        Neither is given, or the file doesn't exist (the message names both ways).
    """
    if heads_path is not None:
        path = Path(heads_path)
        if not path.is_file():
            raise BenchError(f"--heads: no such file {path}")
        return path
    root = os.environ.get("FACETRACK_DATA")
    if not root:
        raise BenchError("no head model: give --heads PATH (an ict_head.npz) or set FACETRACK_DATA to the data "
                         "folder holding ict-facekit/ict_head.npz")
    path = Path(root) / "ict-facekit" / "ict_head.npz"
    if not path.is_file():
        raise BenchError(f"no head model: FACETRACK_DATA={root} has no ict-facekit/ict_head.npz; give --heads PATH")
    return path


# --------------------------------------------------------------------------- truth and scores


def true_phase_of(projector_uv: np.ndarray, spec) -> np.ndarray:
    """Absolute phase (rad, float64) of projector coordinates ``(..., 2)`` (u, v): ``2 pi * u / pitch``
    for vertical fringes, ``2 pi * v / pitch`` for horizontal ones; NaN where ``projector_uv`` is."""
    uv = np.asarray(projector_uv, np.float64)
    axis = 0 if spec.orientation.value == "vertical" else 1
    return 2 * math.pi * uv[..., axis] / float(spec.pitch)


def pixel_regions(triangle: np.ndarray, barycentric: np.ndarray, faces: np.ndarray,
                  vertex_region: np.ndarray) -> np.ndarray:
    """(H, W) int8: the region (index into :data:`rig.sim.heads.REGIONS`) of each pixel's surface point,
    the region of the nearest vertex of its triangle (largest barycentric weight); -1 where none."""
    tri = np.asarray(triangle)
    out = np.full(tri.shape, -1, np.int8)
    hit = tri >= 0
    corner = np.argmax(np.asarray(barycentric)[hit], axis=1)
    out[hit] = np.asarray(vertex_region)[np.asarray(faces)[tri[hit], corner]]
    return out


@dataclass(frozen=True)
class CaseTruth:
    """What a case's scores are measured against (all at the camera's resolution).

    Attributes
    ----------
    true_phase : (H, W) float64, rad, absolute phase at each pixel centre; NaN where the centre isn't lit
    subpixel_phase : (S*S, H, W) float32, rad, that of each subpixel; NaN where it isn't lit
    region : (H, W) int8, region of the centre's surface point (:func:`pixel_regions`), -1 none
    lit : (H, W) bool, the centre's point is lit by the projector
    xyz : (H, W, 3) float32, mm, camera frame, the centre's surface point; NaN where none
    """

    true_phase: np.ndarray
    subpixel_phase: np.ndarray
    region: np.ndarray
    lit: np.ndarray
    xyz: np.ndarray

    @classmethod
    def from_rendered(cls, rendered, region: np.ndarray, spec) -> "CaseTruth":
        """From an :class:`rig.sim.area.AreaRenderedSet` and the pixels' regions."""
        t = rendered.truth
        phase = np.where(t.lit, true_phase_of(t.projector_uv, spec), np.nan)
        sub = np.where(rendered.subpixel_lit, true_phase_of(rendered.subpixel_projector_uv, spec),
                       np.nan).astype(np.float32)
        return cls(true_phase=phase, subpixel_phase=sub, region=np.asarray(region, np.int8), lit=t.lit.copy(),
                   xyz=t.xyz.astype(np.float32))

    def save(self, path, **extra) -> None:
        """Write to an ``.npz`` (compressed); ``extra`` arrays go with it."""
        np.savez_compressed(path, true_phase=self.true_phase.astype(np.float64), subpixel_phase=self.subpixel_phase,
                            region=self.region, lit=self.lit, xyz=self.xyz, **extra)

    @classmethod
    def load(cls, path) -> "CaseTruth":
        with np.load(path) as d:
            return cls(true_phase=d["true_phase"], subpixel_phase=d["subpixel_phase"], region=d["region"],
                       lit=d["lit"], xyz=d["xyz"])


@dataclass(frozen=True)
class CaseScore:
    """One decoded set against its truth (:func:`score_scan`).

    Attributes
    ----------
    n_points : int, pixels the decoder emitted
    wrong_order_pixels : int, emitted pixels pi or more from every lit surface inside them
    wrong_order_pixels_centre : int, emitted pixels pi or more from the centre's true phase, or whose
        centre isn't lit
    wrong_by_region : dict region -> wrong-order pixels (by the centre's region; ``background``: none)
    lit_by_region, covered_by_region : dict region -> lit pixel centres, and those emitted with the right order
    face_coverage, neck_coverage, ears_coverage : float in [0, 1], covered / lit; NaN where none is lit
    depth_rms_mm : float, mm, RMS of decoded - true z over the face's right-order points; NaN where none
    depth_median_abs_mm, depth_p99_abs_mm : float, mm, the median and 99th percentile of |dz| there
    n_depth : int, points in those figures
    """

    n_points: int
    wrong_order_pixels: int
    wrong_order_pixels_centre: int
    wrong_by_region: dict
    lit_by_region: dict
    covered_by_region: dict
    face_coverage: float
    neck_coverage: float
    ears_coverage: float
    depth_rms_mm: float
    depth_median_abs_mm: float
    depth_p99_abs_mm: float
    n_depth: int


def score_scan(xyz: np.ndarray, absolute_phase: np.ndarray, mask: np.ndarray, truth: CaseTruth) -> CaseScore:
    """Score a decoded scan (its organized ``xyz`` (H, W, 3) mm, ``absolute_phase`` (H, W) rad and
    ``mask`` (H, W) bool of emitted points) against ``truth`` (definitions in the module docstring)."""
    from rig.sim.heads import REGIONS

    mask = np.asarray(mask, bool)
    if mask.shape != truth.lit.shape:
        raise ValueError(f"mask: expected shape {truth.lit.shape} (the truth's), got {mask.shape}")
    phase = np.asarray(absolute_phase, np.float64)
    with np.errstate(invalid="ignore"):
        gap = np.abs(phase[None] - truth.subpixel_phase.astype(np.float64))
        nearest = np.where(np.isnan(gap), np.inf, gap).min(axis=0)
        wrong = mask & ~(nearest < math.pi)
        centre_ok = truth.lit & (np.abs(phase - truth.true_phase) < math.pi)
    wrong_centre = mask & ~centre_ok
    right = mask & ~wrong
    names = REGIONS + (BACKGROUND,)
    region = np.where(truth.region < 0, len(REGIONS), truth.region)
    n = len(names)
    wrong_by = np.bincount(region[wrong], minlength=n)
    lit_by = np.bincount(region[truth.lit], minlength=n)
    covered_by = np.bincount(region[truth.lit & right], minlength=n)

    def coverage(name):
        k = names.index(name)
        return float(covered_by[k] / lit_by[k]) if lit_by[k] else math.nan

    face = truth.lit & right & (region == REGIONS.index("face"))
    dz = np.asarray(xyz, np.float64)[..., 2][face] - truth.xyz[..., 2][face].astype(np.float64)
    dz = dz[np.isfinite(dz)]
    if dz.size:
        rms, med, p99 = (float(np.sqrt(np.mean(dz ** 2))), float(np.median(np.abs(dz))),
                         float(np.percentile(np.abs(dz), 99)))
    else:
        rms = med = p99 = math.nan
    return CaseScore(n_points=int(mask.sum()), wrong_order_pixels=int(wrong.sum()),
                     wrong_order_pixels_centre=int(wrong_centre.sum()),
                     wrong_by_region={k: int(v) for k, v in zip(names, wrong_by) if v},
                     lit_by_region={k: int(v) for k, v in zip(names, lit_by)},
                     covered_by_region={k: int(v) for k, v in zip(names, covered_by)},
                     face_coverage=coverage("face"), neck_coverage=coverage("neck"), ears_coverage=coverage("ears"),
                     depth_rms_mm=rms, depth_median_abs_mm=med, depth_p99_abs_mm=p99, n_depth=int(dz.size))


# --------------------------------------------------------------------------- drawing cases


def draw_expression(names, rng) -> dict:
    """A random expression of the model's shape ``names``: one case in ten neutral; otherwise one of
    :data:`MAIN_EXPRESSIONS` at weight 0.3-1 (smile and cheek puff on both sides, the second side at
    0.6-1 of the first) and up to three other shapes at 0-0.6."""
    g = np.random.default_rng(rng)
    names = tuple(names)
    if g.random() < 0.1:
        return {}
    main = MAIN_EXPRESSIONS[int(g.integers(len(MAIN_EXPRESSIONS)))]
    w = float(g.uniform(0.3, 1.0))
    out = {}
    if main in ("mouthSmile", "cheekPuff"):
        first, second = (f"{main}_L", f"{main}_R") if g.random() < 0.5 else (f"{main}_R", f"{main}_L")
        out[first], out[second] = w, w * float(g.uniform(0.6, 1.0))
    else:
        out[main] = w
    others = [n for n in names if n not in out and not n.startswith("eyeLook")]
    for k in g.choice(len(others), int(g.integers(0, 4)), replace=False):
        out[others[int(k)]] = float(g.uniform(0.0, 0.6))
    return {k: v for k, v in out.items() if k in names}


def draw_placement(working_distance_mm: float, rng):
    """A :class:`rig.sim.heads.HeadPlacement` for a rig aimed at ``working_distance_mm`` (module docstring)."""
    from rig.sim.heads import HeadPlacement

    g = np.random.default_rng(rng)
    lo, hi = max(450.0, working_distance_mm - 100.0), min(800.0, working_distance_mm + 100.0)
    return HeadPlacement(yaw_deg=float(g.uniform(-30, 30)), pitch_deg=float(g.uniform(-15, 15)),
                         roll_deg=float(g.uniform(-10, 10)), distance_mm=float(g.uniform(lo, hi)),
                         offset_mm=(float(g.uniform(-10, 10)), float(15.0 + g.uniform(-10, 10))))


def _seed(seed: int, *key: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(int(seed), spawn_key=tuple(int(k) for k in key))


# --------------------------------------------------------------------------- one rig (a worker's job)


def _save_case(folder: Path, rendered, truth: CaseTruth, rig, estimated, spec, record: dict) -> None:
    import cv2

    from rig.calibration import save_calibration

    folder.mkdir(parents=True, exist_ok=True)
    for k, image in enumerate(rendered.images):
        if not cv2.imwrite(str(folder / f"{k:02d}.png"), image):
            raise OSError(f"--save: could not write {folder / f'{k:02d}.png'}")
    truth.save(folder / "truth.npz", noiseless=rendered.truth.images, projector_uv=rendered.truth.projector_uv,
               seen=rendered.truth.seen)
    save_calibration(estimated, folder / "calibration.yaml")
    save_calibration(rig.calibration, folder / "true_calibration.yaml")
    (folder / "spec.json").write_text(spec.model_dump_json(indent=2) + "\n")
    (folder / "case.json").write_text(json.dumps(record, indent=2, default=_json_default) + "\n")


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON-able: {type(x).__name__}")


def _failed_case(index: int, rig_index: int, reason: str) -> dict:
    return {"case": index, "rig": rig_index, "failed": reason, "ok": False, "warnings": [], "decode_ms": math.nan,
            "n_points": 0, "wrong_order_pixels": 0, "wrong_order_pixels_centre": 0, "wrong_by_region": {},
            "face_coverage": 0.0, "neck_coverage": 0.0, "ears_coverage": 0.0, "depth_rms_mm": math.nan,
            "depth_median_abs_mm": math.nan, "depth_p99_abs_mm": math.nan, "n_depth": 0,
            "unverified": {"ok": False, "wrong_order_pixels": 0, "face_coverage": 0.0, "neck_coverage": 0.0}}


def run_rig(seed: int, rig_index: int, case_indices, heads_path: str, save: str | None = None,
            factor: int = 3) -> dict:
    """Draw rig ``rig_index`` of ``seed``, calibrate it, and run its cases (global numbers
    ``case_indices``). Returns plain data: ``rig`` (describe, figures), ``calibration`` (report),
    ``cases`` (one dict per case: pose, expression, gain, status, scores), ``seconds`` by stage."""
    import cv2

    from rig.calibration import CalibrationError
    from rig.decode import DecodeError, Decoder
    from rig.patterns import fringe_patterns
    from rig.sim.area import AreaRenderer
    from rig.sim.heads import HeadModel
    from rig.sim.lab_calibration import calibrate_rig
    from rig.sim.rigs import random_rig

    cv2.setNumThreads(1)
    seconds = {"renderer": 0.0, "calibration": 0.0, "decoder": 0.0, "render": 0.0, "decode": 0.0, "score": 0.0,
               "save": 0.0}
    t = time.perf_counter()
    rng = np.random.default_rng(_seed(seed, rig_index))
    rig = random_rig(rng)
    area = AreaRenderer(rig.calibration, rig.settings, factor)
    seconds["renderer"] += time.perf_counter() - t
    t = time.perf_counter()
    calibration, failure = None, None
    for attempt in range(3):  # a lab whose calibration fails captures the target again
        try:
            calibration = calibrate_rig(rig, rng, renderer=area)
            break
        except CalibrationError as exc:
            failure = f"calibration failed ({attempt + 1} tries): {exc}"
    seconds["calibration"] += time.perf_counter() - t
    out = {"rig": {"index": rig_index, "describe": rig.describe(), **rig.as_dict()},
           "calibration": None if calibration is None else {"describe": calibration.describe(),
                                                            **calibration.as_dict()},
           "cases": [], "seconds": seconds}
    decoder = peer = None
    if calibration is not None:
        t = time.perf_counter()
        try:
            decoder = Decoder(calibration.calibration, rig.spec)
            peer = Decoder(calibration.calibration, rig.spec, verify=False)
        except DecodeError as exc:
            failure = f"decoder failed: {exc}"
        seconds["decoder"] += time.perf_counter() - t
    if decoder is None:
        out["cases"] = [_failed_case(i, rig_index, failure) for i in case_indices]
        return out
    model = HeadModel(heads_path)
    patterns = fringe_patterns(rig.spec)
    for index in case_indices:
        t = time.perf_counter()
        case = render_case(model, rig, area, patterns, seed, rig_index, index)
        rendered, truth, placement, expression, exposure, exposure_us, identity = case
        seconds["render"] += time.perf_counter() - t
        t = time.perf_counter()
        scan = decoder.decode(rendered.images)
        decode_s = time.perf_counter() - t
        seconds["decode"] += decode_s
        t = time.perf_counter()
        score = score_scan(scan.xyz, scan.absolute_phase, scan.mask, truth)
        unverified = peer.decode(rendered.images)
        peer_score = score_scan(unverified.xyz, unverified.absolute_phase, unverified.mask, truth)
        seconds["score"] += time.perf_counter() - t
        record = {"case": index, "rig": rig_index, "failed": None, "ok": bool(scan.status.ok),
                  "warnings": list(scan.status.warnings), "decode_ms": 1000 * decode_s,
                  "n_marker_anchored": int(scan.status.n_marker_anchored),
                  "n_components_dropped": int(scan.status.n_components_dropped),
                  "pixels_dropped": int(scan.status.pixels_dropped),
                  "n_contradicted": int(scan.status.n_contradicted),
                  "pixels_contradicted": int(scan.status.pixels_contradicted),
                  "yaw_deg": placement.yaw_deg, "pitch_deg": placement.pitch_deg, "roll_deg": placement.roll_deg,
                  "distance_mm": placement.distance_mm, "offset_mm": list(placement.offset_mm),
                  "expression": expression, "gain": exposure.gain, "gain_clipped": exposure.clipped,
                  "exposure_us": exposure_us,
                  "skin_level_dn": exposure.level_dn, **asdict(score),
                  "unverified": {"ok": bool(unverified.status.ok), "wrong_order_pixels": peer_score.wrong_order_pixels,
                                 "face_coverage": peer_score.face_coverage,
                                 "neck_coverage": peer_score.neck_coverage}}
        if save is not None:
            t = time.perf_counter()
            _save_case(Path(save) / f"case_{index:04d}", rendered, truth, rig, calibration.calibration, rig.spec,
                       {**record, "seed": seed, "rig_describe": rig.describe(), "rig_figures": out["rig"],
                        "calibration_report": out["calibration"], "identity": identity})
            seconds["save"] += time.perf_counter() - t
        out["cases"].append(record)
    return out


class RenderedCase(NamedTuple):
    """One case of :func:`render_case`: the images and their truth, and what was drawn."""

    rendered: object  #: rig.sim.area.AreaRenderedSet
    truth: CaseTruth
    placement: object  #: rig.sim.heads.HeadPlacement
    expression: dict
    exposure: object  #: rig.sim.area.ExposureGain
    exposure_us: float
    identity: np.ndarray


def render_case(model, rig, area, patterns, seed: int, rig_index: int, index: int) -> RenderedCase:
    """Case ``index`` of rig ``rig_index`` of ``seed``: a head of ``model`` (rig.sim.heads.HeadModel) with a
    random identity, expression and placement, exposed for its face and rendered by ``area`` (an
    AreaRenderer of ``rig``) with ``patterns``; the same case whatever the other cases."""
    from rig.sim.area import exposure_gain
    from rig.sim.heads import REGIONS

    crng = np.random.default_rng(_seed(seed, rig_index, index))
    identity = model.random_identity(crng)
    expression = draw_expression(model.expression_names, crng)
    placement = draw_placement(rig.working_distance_mm, crng)
    head = model.head(identity, expression, rng=crng)
    scene = model.scene(head, placement)
    g = area.geometry(scene.mesh_at(0.0))
    region = pixel_regions(area.centre_values(g.triangle), area.centre_values(g.barycentric), head.faces,
                           head.region)
    exposure = exposure_gain(area.full_white(g), area.centre_values(g.lit) & (region == REGIONS.index("face")))
    exposure_us = rig.settings.reference_exposure_us * exposure.exposure_scale
    rendered = area.render_set(scene, patterns, SET_TIMES, exposure_us=exposure_us, gain=exposure.gain, rng=crng)
    return RenderedCase(rendered, CaseTruth.from_rendered(rendered, region, rig.spec), placement, expression,
                        exposure, exposure_us, identity)


def _run_rig_job(job: dict) -> dict:
    """Worker entry (spawned processes): :func:`run_rig` of a job of plain data."""
    return run_rig(**job)


# --------------------------------------------------------------------------- the benchmark


def _fmt(x: float, spec: str = ".1f", scale: float = 1.0, unit: str = "") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x * scale:{spec}}{unit}"


def _case_line(c: dict, rig_describe: str) -> str:
    head = f"case {c['case']:4d} rig {c['rig']:3d}"
    if c["failed"]:
        return f"{head} FAILED {c['failed']}"
    regions = ",".join(f"{k}:{v}" for k, v in c["wrong_by_region"].items())
    return (f"{head} yaw={c['yaw_deg']:+5.1f} pitch={c['pitch_deg']:+5.1f} roll={c['roll_deg']:+5.1f} "
            f"d={c['distance_mm']:3.0f} gain={c['gain']:.2f}{'!' if c['gain_clipped'] else ''}"
            f"{'' if c['exposure_us'] >= 7999 else ' exp=%.1fms' % (c['exposure_us'] / 1000)} "
            f"{'ok' if c['ok'] else 'NOT OK'} wrong={c['wrong_order_pixels']}"
            f"{' (' + regions + ')' if regions else ''} centre={c['wrong_order_pixels_centre']} "
            f"face={_fmt(c['face_coverage'], '.1f', 100, '%')} neck={_fmt(c['neck_coverage'], '.0f', 100, '%')} "
            f"ears={_fmt(c['ears_coverage'], '.0f', 100, '%')} rms={_fmt(c['depth_rms_mm'], '.3f', unit='mm')} "
            f"decode={c['decode_ms']:.0f}ms warnings={len(c['warnings'])} "
            f"(unverified: wrong={c['unverified']['wrong_order_pixels']} "
            f"face={_fmt(c['unverified']['face_coverage'], '.1f', 100, '%')})")


def _median(values) -> float:
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], np.float64)
    return float(np.median(v)) if v.size else math.nan


def _peer_summary(peer: list[dict]) -> dict:
    """The same set's figures from the peer decoder (without the crosses' check) in the same run."""
    face = np.asarray([c["face_coverage"] for c in peer], np.float64)
    face = face[np.isfinite(face)]
    wrong = [c["wrong_order_pixels"] for c in peer]
    return {"decoder": "Decoder(verify=False)", "wrong_order_pixels": int(sum(wrong)),
            "cases_with_wrong_orders": int(sum(w > 0 for w in wrong)),
            "face_coverage_median": float(np.median(face)) if face.size else math.nan,
            "face_coverage_at_least_95_fraction": float(np.mean(face >= 0.95)) if face.size else math.nan,
            "neck_coverage_median": _median(c["neck_coverage"] for c in peer)}


def summarize(rigs: list[dict], seconds: float, **settings) -> dict:
    """The benchmark's figures (the JSON line) from the rigs' results of :func:`run_rig`."""
    cases = sorted((c for r in rigs for c in r["cases"]), key=lambda c: c["case"])
    face = np.asarray([c["face_coverage"] for c in cases], np.float64)
    face_defined = face[np.isfinite(face)]
    wrong = [c["wrong_order_pixels"] for c in cases]
    by_region: dict = {}
    for c in cases:
        for k, v in c["wrong_by_region"].items():
            by_region[k] = by_region.get(k, 0) + v
    stage: dict = {}
    for r in rigs:
        for k, v in r["seconds"].items():
            stage[k] = stage.get(k, 0.0) + v
    cals = [r["calibration"] for r in rigs if r["calibration"] is not None]
    return {
        "cases": len(cases),
        "rigs": len(rigs),
        "wrong_order_pixels": int(sum(wrong)),
        "cases_with_wrong_orders": int(sum(w > 0 for w in wrong)),
        "wrong_order_pixels_centre": int(sum(c["wrong_order_pixels_centre"] for c in cases)),
        "wrong_order_pixels_by_region": by_region,
        "face_coverage_median": float(np.median(face_defined)) if face_defined.size else math.nan,
        "face_coverage_p5": float(np.percentile(face_defined, 5)) if face_defined.size else math.nan,
        "face_coverage_at_least_95_fraction": float(np.mean(face_defined >= 0.95)) if face_defined.size else math.nan,
        "cases_without_lit_face": int(np.sum(~np.isfinite(face))),
        "neck_coverage_median": _median(c["neck_coverage"] for c in cases),
        "ears_coverage_median": _median(c["ears_coverage"] for c in cases),
        "depth_rms_mm_median": _median(c["depth_rms_mm"] for c in cases),
        "depth_median_abs_mm_median": _median(c["depth_median_abs_mm"] for c in cases),
        "cases_not_ok": int(sum(not c["ok"] for c in cases)),
        "cases_failed": int(sum(bool(c["failed"]) for c in cases)),
        "cases_with_warnings": int(sum(bool(c["warnings"]) for c in cases)),
        "decode_ms_median": _median(c["decode_ms"] for c in cases),
        "calibration": "estimated",
        "calibration_camera_rms_px_median": _median(c["camera_rms_px"] for c in cals),
        "calibration_projector_rms_px_median": _median(c["projector_rms_px"] for c in cals),
        "calibration_baseline_error_mm_max": max((abs(c["errors"]["baseline_mm"]) for c in cals), default=math.nan),
        "rigs_by_side": {s: sum(r["rig"]["side"] == s for r in rigs) for s in ("left", "right", "above")},
        "unverified": _peer_summary([c["unverified"] for c in cases]),
        "stage_seconds": {k: round(v, 1) for k, v in stage.items()},
        "seconds": round(seconds, 1),
        **settings,
    }


def run_robustness(cases: int = 300, seed: int = 0, cases_per_rig: int = 10, heads_path=None, workers: int = 2,
                   save=None, factor: int = 3, worst: int = 10, only=None, out=print) -> dict:
    """Run the benchmark (module docstring) and print its report; returns the summary (the JSON line).

    Parameters
    ----------
    cases : number of cases; seed : the seed they are drawn from
    cases_per_rig : cases sharing one rig and its calibration
    heads_path : the head model file (default :func:`heads_path_from`)
    workers : processes (spawned); 1 runs in this process
    save : folder to write each case to, or None
    factor : subpixels per pixel along each axis (odd)
    worst : worst cases listed
    only : None, or the numbers of the cases to run of the ``cases`` (each is drawn as in the whole run)
    out : print-like function of the report's lines
    """
    if not (isinstance(cases, int) and cases >= 1):
        raise BenchError(f"--cases: expected a positive number of cases, got {cases!r}")
    if not (isinstance(cases_per_rig, int) and cases_per_rig >= 1):
        raise BenchError(f"--cases-per-rig: expected a positive number, got {cases_per_rig!r}")
    if not (isinstance(workers, int) and workers >= 1):
        raise BenchError(f"--workers: expected a positive number of processes, got {workers!r}")
    path = str(heads_path_from(heads_path))
    if save is not None:
        Path(save).mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    n_rigs = -(-cases // cases_per_rig)
    chosen = set(range(cases))
    if only is not None:
        chosen = {int(i) for i in only}
        if not chosen or not chosen <= set(range(cases)):
            raise BenchError(f"--only: expected case numbers in 0..{cases - 1}, got {sorted(chosen)}")
    jobs = [{"seed": int(seed), "rig_index": r,
             "case_indices": [i for i in range(r * cases_per_rig, min(cases, (r + 1) * cases_per_rig)) if i in chosen],
             "heads_path": path, "save": None if save is None else str(save), "factor": int(factor)}
            for r in range(n_rigs)]
    jobs = [j for j in jobs if j["case_indices"]]
    n_rigs = len(jobs)
    out(f"rig bench robustness: {len(chosen)} cases on {n_rigs} random rigs (seed {seed}, {cases_per_rig} per rig), "
        f"{workers} worker(s), {factor}x{factor} subpixels, estimated calibrations")
    results = []

    def report(r: dict) -> None:
        rd = r["rig"]
        cal = r["calibration"]
        out(f"rig {rd['index']:3d} {rd['describe']}")
        out(f"        calibration: {cal['describe'] if cal else 'none'}")
        for c in r["cases"]:
            out(_case_line(c, rd["describe"]))
        results.append(r)

    if workers == 1:
        for job in jobs:
            report(run_rig(**job))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_run_rig_job, job) for job in jobs]
            for f in as_completed(futures):
                report(f.result())
    results.sort(key=lambda r: r["rig"]["index"])
    summary = summarize(results, time.perf_counter() - start, seed=int(seed), cases_per_rig=int(cases_per_rig),
                        workers=int(workers), subpixels=int(factor))
    rig_of = {r["rig"]["index"]: r["rig"]["describe"] for r in results}
    all_cases = [c for r in results for c in r["cases"]]
    ranked = sorted(all_cases, key=lambda c: (-c["wrong_order_pixels"], _nan_last(c["face_coverage"])))
    out("")
    out(f"summary: {summary['cases']} cases, {summary['rigs']} rigs {summary['rigs_by_side']}")
    out(f"  wrong-order pixels {summary['wrong_order_pixels']} in {summary['cases_with_wrong_orders']} cases "
        f"(by region {summary['wrong_order_pixels_by_region']}; {summary['wrong_order_pixels_centre']} against "
        f"the pixel centres alone)")
    out(f"  face coverage median {_fmt(summary['face_coverage_median'], '.2f', 100, '%')}, p5 "
        f"{_fmt(summary['face_coverage_p5'], '.2f', 100, '%')}, >= 95 % in "
        f"{_fmt(summary['face_coverage_at_least_95_fraction'], '.1f', 100, '%')} of cases; neck median "
        f"{_fmt(summary['neck_coverage_median'], '.1f', 100, '%')}, ears median "
        f"{_fmt(summary['ears_coverage_median'], '.1f', 100, '%')}")
    out(f"  face depth RMS median {_fmt(summary['depth_rms_mm_median'], '.3f', unit=' mm')} (median |dz| "
        f"{_fmt(summary['depth_median_abs_mm_median'], '.3f', unit=' mm')}), estimated calibrations "
        f"(camera {_fmt(summary['calibration_camera_rms_px_median'], '.3f')} px, projector "
        f"{_fmt(summary['calibration_projector_rms_px_median'], '.3f')} px median reprojection RMS)")
    out(f"  status not ok {summary['cases_not_ok']}, failed {summary['cases_failed']}, with warnings "
        f"{summary['cases_with_warnings']}; decode median {_fmt(summary['decode_ms_median'], '.1f')} ms")
    out(f"  {summary['seconds']:.0f} s in all; worker seconds by stage {summary['stage_seconds']}")
    out(f"worst {min(worst, len(ranked))} cases:")
    for c in ranked[:worst]:
        out("  " + _case_line(c, rig_of[c["rig"]]))
        out(f"        rig: {rig_of[c['rig']]}")
        if not c["failed"]:
            out(f"        expression {json.dumps({k: round(v, 2) for k, v in c['expression'].items()})}"
                + (f"; warnings: {' | '.join(c['warnings'])}" if c["warnings"] else ""))
    out(json.dumps(summary, default=_json_default))
    return summary


def _nan_last(x: float) -> float:
    return math.inf if x is None or math.isnan(x) else x


# --------------------------------------------------------------------------- saved cases


def load_case(folder):
    """A case written by ``--save``: ``(images (3, H, W) uint8, truth CaseTruth, calibration (estimated),
    spec PatternSpec, record dict)``."""
    import cv2

    from rig.calibration import load_calibration
    from rig.patterns import PatternSpec

    folder = Path(folder)
    if not (folder / "case.json").is_file():
        raise BenchError(f"folder: {folder} is not a saved case (no case.json)")
    spec = PatternSpec.model_validate_json((folder / "spec.json").read_text())
    images = np.stack([cv2.imread(str(folder / f"{k:02d}.png"), cv2.IMREAD_UNCHANGED)
                       for k in range(spec.n_patterns)])
    return (images, CaseTruth.load(folder / "truth.npz"), load_calibration(folder / "calibration.yaml"), spec,
            json.loads((folder / "case.json").read_text()))


def rescore_case(folder, decoder=None) -> tuple:
    """Decode a saved case again (``decoder``: a Decoder, or None for ``Decoder(calibration, spec)``)
    and score it. Returns ``(scan, CaseScore)``."""
    from rig.decode import Decoder

    images, truth, calibration, spec, _ = load_case(folder)
    decoder = Decoder(calibration, spec) if decoder is None else decoder
    scan = decoder.decode(images)
    return scan, score_scan(scan.xyz, scan.absolute_phase, scan.mask, truth)


# --------------------------------------------------------------------------- command line


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``robustness`` to the ``rig bench`` sub-commands (``subparsers`` from ``add_subparsers``)."""
    p = subparsers.add_parser("robustness", help="decoder on random ICT heads, random rigs and estimated "
                              "calibrations: wrong orders, coverage, depth RMS; last line JSON",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", type=int, default=300, help="cases (default 300)")
    p.add_argument("--seed", type=int, default=0, help="seed of the cases (default 0)")
    p.add_argument("--cases-per-rig", type=int, default=10, help="cases sharing a rig and its calibration (default 10)")
    p.add_argument("--heads", metavar="PATH", help="head model file (default $FACETRACK_DATA/ict-facekit/ict_head.npz)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2; 1 runs in this process)")
    p.add_argument("--save", metavar="DIR", help="write each case (images, truth, calibration) to DIR/case_NNNN/")
    p.add_argument("--subpixels", type=int, default=3, help="subpixels per pixel along each axis, odd (default 3)")
    p.add_argument("--only", metavar="CASE", type=int, action="append", default=None,
                   help="run only this case of the --cases drawn (repeatable), e.g. to --save a worst case")
    p.set_defaults(func=robustness_command)
    return p


def robustness_command(args) -> int:
    """Run ``rig bench robustness``; bad arguments raise BenchError (a ValueError)."""
    run_robustness(cases=args.cases, seed=args.seed, cases_per_rig=args.cases_per_rig, heads_path=args.heads,
                   workers=args.workers, save=args.save, factor=args.subpixels, only=args.only,
                   out=lambda line: print(line, flush=True))
    return 0


def main(argv=None) -> int:
    """``python -m rig.bench_robustness ...`` until ``rig bench robustness`` is wired in."""
    parser = argparse.ArgumentParser(prog="rig bench")
    add_parser(parser.add_subparsers(dest="what", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except BenchError as exc:
        print(f"rig bench robustness: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
