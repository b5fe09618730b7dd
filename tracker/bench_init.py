"""``tracker bench-init``: the automatic initialisation on ICT heads and on scans with no face, and tracking from it.

::

    tracker bench-init [--heads-path NPZ] [--cases 50] [--cases-per-rig 10] [--sequences 8] [--frames 40]
                       [--seed S] [--scans fringe|direct] [--true-calibration] [--landmark-noise 2]

Three parts, all drawn from the seed (``numpy.random.SeedSequence(seed, spawn_key=...)``: ``(0, r)`` rig
``r`` (as :mod:`tracker.bench_heads`), ``(3, i)`` landmark case ``i``, ``(4, r, k)`` no-face scan ``k``
of rig ``r``; the tracking sequences are :mod:`tracker.bench_heads`' ``(1, i)`` and ``(2, i)``):

* **landmarks**: ``cases`` random ICT identities and expressions (a random frame of one of
  :data:`rig.sim.head_sequence.HEAD_KINDS`, in turn) at random poses (yaw +-25, pitch +-15 degrees,
  roll +-8, distance within 40 mm of the rig's working distance, 450-800 mm), scanned by a random
  rig (``cases_per_rig`` a rig) with fringes decoded through its lab's calibration (or directly
  sampled); :func:`tracker.registration.autoinit.find_face` on each. ``landmark_error_mm_median``
  is the median over every landmark it gave (iBUG 18-68) of its distance to the true landmark
  vertex; a case is *lit* when at least 70 % of the inner-face landmarks have a scan point within
  2 mm (:meth:`rig.sim.head_sequence.HeadSequence.landmarks`), and ``missed_lit`` counts the lit
  cases where no face was found.
* **no face**: on every rig, a wall (tilted plate), a head-sized ball, a hand-sized ball, each at a
  random distance and offset, rendered and decoded the same way, and an empty frame (nothing
  decoded); ``false_faces`` counts those where a face was reported.
* **tracking**: :mod:`tracker.bench_heads`' sequences, tracked from the true landmarks with
  ``landmark_noise_mm`` of error (``marker_rms_mm_given``) and from the automatic ones
  (``marker_rms_mm_auto``), scored alike (:func:`tracker.bench_heads.score_sequence`: failed
  frames counted at the mesh held for them).

The last line printed is the JSON of the figures.
"""

from __future__ import annotations

import json
import time

import numpy as np

from tracker.bench_heads import _Tally, _heads_path, _make_sequence, _seed, _track, pooled_rms, score_sequence
from tracker.model.template import generic_face
from tracker.registration.autoinit import find_face
from tracker.registration.hierarchy import TrackerConfig

__all__ = ["run_init_bench", "LIT_SHARE"]

#: share of the inner-face landmarks with a scan point within 2 mm that makes a case "lit"
LIT_SHARE = 0.7
_SET_TIMES = (0.0, 1 / 120, 2 / 120)


def _rig(tally: _Tally, seed: int, r: int, estimated: bool, log):
    from rig.sim.head_sequence import lab_rig

    if r not in tally.rigs:
        t0 = time.perf_counter()
        tally.rigs[r] = lab_rig(_seed(seed, 0, r), estimated=estimated)
        tally.seconds["rigs"] += time.perf_counter() - t0
        log(f"rig {r}: {tally.rigs[r].rig.describe()}")
        log(f"       calibration: {tally.rigs[r].report or 'the truth'}")
    return tally.rigs[r]


def _landmark_case(model, rig, i: int, seed: int, scans: str):
    """Case ``i``: (the one-frame sequence, xyz, texture)."""
    from rig.sim.head_sequence import HEAD_KINDS, head_expression_weights, make_head_sequence

    g = np.random.default_rng(_seed(seed, 3, i))
    kind = HEAD_KINDS[i % len(HEAD_KINDS)]
    weights = head_expression_weights(kind, 40, rng=g)
    w = weights[int(g.integers(len(weights)))]
    seq = make_head_sequence(model, kind, 1, rng=g, rig=rig, yaw_deg=25.0, pitch_deg=15.0,
                             expression_weights=[w])
    scan = seq.fringe_scan(0) if scans == "fringe" else seq.scan(0)
    return seq, scan.xyz, scan.texture


def _score_landmarks(seq, xyz, texture, template, parameters):
    """One case's figures: found, lit, its landmarks' errors (mm), confidence, seconds."""
    det = find_face(xyz, template, parameters, texture)
    truth = seq.true_landmarks(0)
    err = np.array([np.linalg.norm(np.asarray(p) - truth[n - 1]) for n, p in det.landmarks.items()])
    lit = len(seq.landmarks(0, xyz=xyz)) / 51.0
    return {"found": det.found, "lit": lit, "errors": err, "confidence": det.confidence, "seconds": det.seconds,
            "message": det.message}


def _no_face_scenes(rig, g):
    """A wall, a head-sized and a hand-sized ball in front of ``rig`` (random distance and offset)."""
    from rig.sim.scenes import plane_scene, sphere_scene

    d = float(rig.rig.working_distance_mm)
    off = g.uniform(-40, 40, (3, 2))
    return {
        "wall": plane_scene(distance=d + g.uniform(-50, 50), tilt_deg=(g.uniform(-20, 20), g.uniform(-30, 30)),
                            size=(900.0, 700.0)),
        "head-sized ball": sphere_scene(center=(off[1, 0], off[1, 1], d + g.uniform(-30, 60)),
                                        radius=float(g.uniform(80, 110))),
        "hand-sized ball": sphere_scene(center=(off[2, 0], off[2, 1], d + g.uniform(-80, 0)),
                                        radius=float(g.uniform(35, 50))),
    }


def _fringe_scan_of(rig, scene, g):
    """``scene`` rendered by ``rig`` (auto exposure on all it lights) and decoded: xyz (H, W, 3), NaN off it."""
    from rig.sim.area import exposure_gain

    area = rig.renderer()
    geometry = area.geometry(scene.mesh_at(0.0))
    e = exposure_gain(area.full_white(geometry), area.centre_values(geometry.lit))
    rendered = area.render_set(scene, rig.patterns(), _SET_TIMES,
                               exposure_us=rig.rig.settings.reference_exposure_us * e.exposure_scale, gain=e.gain,
                               rng=g)
    scan = rig.decoder().decode(rendered.images)
    return np.where(scan.mask[..., None], scan.xyz, np.nan).astype(np.float32)


def _no_face_cases(rig, r: int, seed: int, template, parameters, log) -> list[dict]:
    g = np.random.default_rng(_seed(seed, 4, r, 0))
    out = []
    scans = {name: _fringe_scan_of(rig, scene, g) for name, scene in _no_face_scenes(rig, g).items()}
    h, w = scans["wall"].shape[:2]
    scans["empty frame"] = np.full((h, w, 3), np.nan, np.float32)
    for name, xyz in scans.items():
        det = find_face(xyz, template, parameters)
        out.append({"name": name, "found": det.found, "valid": float(np.isfinite(xyz[..., 2]).mean())})
        log(f"  rig {r} {name}: {'FACE' if det.found else 'ok'} ({out[-1]['valid']:.0%} decoded): {det.message}")
    return out


def _landmark_part(model, tally, n_cases, cases_per_rig, seed, scans, estimated, log):
    from tracker.model.deformation import DEFAULT_PARAMETERS

    template = generic_face()
    cases, no_faces = [], []
    for i in range(n_cases):
        r = i // cases_per_rig
        rig = _rig(tally, seed, r, estimated, log)
        if i % cases_per_rig == 0:
            no_faces += _no_face_cases(rig, r, seed, template, DEFAULT_PARAMETERS, log)
        seq, xyz, tex = _landmark_case(model, rig, i, seed, scans)
        c = _score_landmarks(seq, xyz, tex, template, DEFAULT_PARAMETERS)
        cases.append(c)
        p = seq.placement
        med = float(np.median(c["errors"])) if len(c["errors"]) else float("nan")
        log(f"case {i} rig {r}: yaw {p.yaw_deg:+.0f} pitch {p.pitch_deg:+.0f} d {p.distance_mm:.0f} mm, lit "
            f"{c['lit']:.0%}: {'found' if c['found'] else 'NOT FOUND'}, {len(c['errors'])} landmarks, median "
            f"error {med:.2f} mm, {c['seconds']:.1f} s; {c['message']}")
    return cases, no_faces


def _tracking_part(model, tally, n_sequences, n_frames, seed, scans, noise, estimated, config, log):
    from rig.sim.head_sequence import HEAD_KINDS

    scores = {"given": [], "auto": []}
    for i in range(n_sequences):
        kind = HEAD_KINDS[i % len(HEAD_KINDS)]
        seq, xyz, tex, landmarks = _make_sequence(tally, model, i, kind, n_frames, seed, scans, noise, 2,
                                                  estimated, log)
        for name, lm in (("given", landmarks), ("auto", None)):
            v, failed, faces, message, ms = _track(config, xyz, tex, lm)
            sc = score_sequence(v, failed, faces, seq.markers, seq.marker_names)
            scores[name].append(sc)
            log(f"    {name}: marker RMS {sc.rms:.3f} mm, {sc.n_failed} failed frames, {ms:.0f} ms/frame"
                + (f"; {message}" if message else ""))
    return scores


def _figures(cases, no_faces, scores, args: dict) -> dict:
    errors = np.concatenate([c["errors"] for c in cases if c["found"]] or [np.zeros(0)])
    lit = [c for c in cases if c["lit"] >= LIT_SHARE]
    out = {
        "landmark_error_mm_median": float(np.median(errors)) if errors.size else float("nan"),
        "landmark_error_mm_p90": float(np.percentile(errors, 90)) if errors.size else float("nan"),
        "case_median_error_mm_max": float(max((np.median(c["errors"]) for c in cases if c["found"]),
                                              default=float("nan"))),
        "cases": len(cases), "faces_found": int(sum(c["found"] for c in cases)),
        "lit_cases": len(lit), "missed_lit": int(sum(not c["found"] for c in lit)),
        "no_face_scans": len(no_faces), "false_faces": int(sum(c["found"] for c in no_faces)),
        "init_seconds_median": float(np.median([c["seconds"] for c in cases])) if cases else float("nan"),
    }
    for name in ("given", "auto"):
        ss = scores[name]
        out[f"marker_rms_mm_{name}"] = pooled_rms([s.error for s in ss]) if ss else float("nan")
        out[f"failed_frames_{name}"] = int(sum(s.n_failed for s in ss))
        out[f"failed_sequences_{name}"] = int(sum(not s.initialized for s in ss))
    out.update(args)
    return out


def run_init_bench(heads_path=None, n_cases: int = 50, cases_per_rig: int = 10, n_sequences: int = 8,
                   n_frames: int = 40, seed: int = 2, scans: str = "fringe", landmark_noise_mm: float = 2.0,
                   estimated_calibration: bool = True, config: TrackerConfig | None = None, log=print) -> dict:
    """Run the benchmark (module docstring); returns the figures (also printed, as JSON, last).

    Parameters
    ----------
    heads_path : the ICT head model file (default ``$FACETRACK_DATA/ict-facekit/ict_head.npz``)
    n_cases, cases_per_rig : landmark cases, and how many share a random rig
    n_sequences, n_frames : tracking sequences (0: none) and their frames
    seed : int; scans : "fringe" or "direct"; landmark_noise_mm : the given landmarks' error per axis
    estimated_calibration : decode with the lab's estimate (False: the truth)
    config : the tracker's settings
    log : print-like
    """
    from rig.sim.heads import HeadModel

    if scans not in ("fringe", "direct"):
        raise ValueError(f"scans: expected 'fringe' or 'direct', got {scans!r}")
    if n_cases < 0 or cases_per_rig < 1 or n_sequences < 0 or (n_sequences and n_frames < 2):
        raise ValueError(f"n_cases >= 0, cases_per_rig >= 1, n_sequences >= 0 and n_frames >= 2 expected, got "
                         f"{n_cases}, {cases_per_rig}, {n_sequences}, {n_frames}")
    start = time.perf_counter()
    model = HeadModel(_heads_path(heads_path))
    config = TrackerConfig() if config is None else config
    log(f"tracker bench-init: {n_cases} landmark cases ({cases_per_rig} a rig), {n_sequences} sequences of "
        f"{n_frames} frames, {scans} scans, {'estimated' if estimated_calibration else 'true'} calibration, "
        f"seed {seed}")
    tally = _Tally(methods={}, peer_frames=0)
    cases, no_faces = _landmark_part(model, tally, n_cases, cases_per_rig, seed, scans, estimated_calibration, log)
    # the tracking sequences' rigs are bench_heads' (two sequences a rig, rig r from the same seed as here)
    scores = _tracking_part(model, tally, n_sequences, n_frames, seed, scans, landmark_noise_mm,
                            estimated_calibration, config, log)
    out = _figures(cases, no_faces, scores, {"seed": int(seed), "scans": scans, "landmark_noise_mm": landmark_noise_mm,
                                             "calibration": "estimated" if estimated_calibration else "true",
                                             "sequences": int(n_sequences), "frames_per_sequence": int(n_frames)})
    out["seconds"] = round(time.perf_counter() - start, 1)
    log(f"landmarks: median error {out['landmark_error_mm_median']:.2f} mm over {out['faces_found']} of "
        f"{out['cases']} faces found ({out['missed_lit']} of {out['lit_cases']} lit ones missed); "
        f"{out['false_faces']} false faces in {out['no_face_scans']} scans without one")
    log(f"tracking: marker RMS {out['marker_rms_mm_auto']:.3f} mm from automatic landmarks, "
        f"{out['marker_rms_mm_given']:.3f} mm from given ones")
    log(json.dumps(out))
    return out
