"""``tracker bench --heads ict``: the tracker on real heads, real scans and clicked landmarks, with its peers.

::

    tracker bench --heads ict [--heads-path NPZ] [--scans fringe|direct] [--frames 40] [--sequences 8]
                  [--seed S] [--landmark-noise 2] [--sequences-per-rig 2] [--peer-frames N] [--no-peers]
                  [--baseline]

Every sequence is an ICT-FaceKit head (:mod:`rig.sim.head_sequence`: random identity and
skin, one of :data:`rig.sim.head_sequence.HEAD_KINDS` in turn, head motion about a
random placement), drawn from the seed (``numpy.random.SeedSequence(seed,
spawn_key=(1, i))`` for sequence ``i``, ``(0, r)`` for rig ``r``, ``(2, i)`` for its
landmark error), so a sequence is the same whatever the others:

* **scans**: ``fringe`` (default): rendered on a random rig (:func:`rig.sim.rigs.random_rig`,
  ``sequences_per_rig`` sequences per rig) with integrating pixels and auto exposure and
  decoded with the rig's calibration *as its lab estimated it*
  (:func:`rig.sim.lab_calibration.calibrate_rig`); ``direct``: direct sampling through the
  same rig's camera (fast, noiseless texture);
* **landmarks**: the first frame's inner-face landmarks (iBUG 18-68) with Gaussian error of
  ``landmark_noise_mm`` per axis, only those whose true position the first scan has a point at;
* **markers**: :data:`rig.sim.head_sequence.HEAD_MARKER_NAMES`, skin points off the landmarks.

Scoring (:func:`score_sequence`): markers are attached to each method's first-frame mesh
(the closest point to each true marker) and carried by its correspondences. A **failed
frame counts**: its markers are scored on the mesh the method holds for it (the last
frame it tracked, :func:`held_vertices`), never dropped. A sequence whose first frame can't
be registered counts every later frame as failed, its markers at their true displacement
since the first frame (the error of a mesh left where the face started; a lower bound).
The headline ``marker_rms_mm`` is the RMS over all markers of all frames after the first of
all sequences.

Peers: ``trimesh.registration.nricp_amberg`` and ``nricp_sumner`` on the same scans and
landmarks, registering the tracker's template at its first subdivision level (4K nodes:
the 16K-node mesh costs them 4-10 times more), aligned to the landmarks by the same
similarity; the first frame with the landmarks as constraints, each later one from the
previous result, after a trimmed rigid ICP (:func:`_rigid_prealign`: the head moves
several mm a frame, and from the last frame's mesh the closest points are the wrong ones;
seed 1, 4 fringe sequences x 4 frames: Amberg 10.3 mm without it, 5.6 mm with it;
Sumner 10.8 and 6.4 mm). Their settings (:data:`PEER_SETTINGS`, distance thresholds in mm
and stiffness schedules for millimetre-scale meshes) were chosen by :func:`sweep_peers` on
tuning seeds. They are slow, so they run on the first ``peer_frames`` frames of every
sequence, and the tracker is reported on those same frames beside them.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field

import numpy as np

from tracker.evaluate import MarkerErrors, marker_errors
from tracker.registration.hierarchy import LandmarkError, Tracker, TrackerConfig
from tracker.registration.rigid import umeyama
from tracker.registration.surface import ScanError

__all__ = ["PEER_SETTINGS", "held_vertices", "score_sequence", "pooled_rms", "SequenceScore", "run_peer",
           "sweep_peers", "run_heads_bench"]

#: The peers' settings for millimetre-scale meshes, chosen by :func:`sweep_peers` on tuning seeds
#: (distance thresholds in mm; the steps as each function takes them: Amberg ``[stiffness, landmark
#: weight, normal weight, iterations]``, Sumner ``[smoothness, identity, closest-point, landmark, normal]``).
#: The sweep (seed 1, fringe scans, smile / jaw_open / mixed / smile_one_side x 4 frames, with the rigid
#: pre-alignment): Amberg 3 mm 1.57 (stiffer later steps) or 2.02, 6 mm 3.59 or 5.60, 12 mm 11.06 or 9.83;
#: Sumner 3 mm 3.98 or 4.04, 6 mm 6.43 or 4.30, 12 mm 13.48 or more (marker RMS, mm).
PEER_SETTINGS = {
    "nricp_amberg": {"distance_threshold_mm": 3.0, "rigid_icp": True,
                     "steps_first": [[0.01, 10, 0.5, 10], [0.02, 5, 0.5, 10], [0.03, 2.5, 0.5, 10],
                                     [0.01, 0, 0.0, 10]],
                     "steps_next": [[0.1, 0, 0.5, 5], [0.05, 0, 0.0, 5]]},
    "nricp_sumner": {"distance_threshold_mm": 3.0, "rigid_icp": True,
                     "steps_first": [[1, 0.001, 1.0, 1000, 0], [1, 0.001, 1.0, 1000, 0], [10, 0.001, 1.0, 1000, 0],
                                     [100, 0.001, 1.0, 1000, 0]],
                     "steps_next": [[10, 0.001, 1.0, 0, 0], [100, 0.001, 1.0, 0, 0]]},
}


# --------------------------------------------------------------------------- scoring


def held_vertices(vertices: np.ndarray, failed) -> np.ndarray:
    """(T, N, 3) float64: ``vertices`` with every failed frame replaced by the last frame before it that
    was tracked (the mesh a method holds for a frame it could not track).

    Parameters
    ----------
    vertices : (T, N, 3) float, mm, one mesh per frame (failed frames may be NaN)
    failed : (T,) bool; frame 0 must not be failed

    Raises
    ------
    ValueError
        Shapes that don't match, a failed first frame, or a frame not failed with non-finite vertices.
    """
    v = np.array(vertices, dtype=np.float64)
    f = np.asarray(failed, dtype=bool).reshape(-1)
    if v.ndim != 3 or v.shape[0] != f.shape[0]:
        raise ValueError(f"vertices, failed: expected (T, N, 3) and (T,), got {v.shape} and {f.shape}")
    if f[0]:
        raise ValueError("failed: the first frame must be tracked (markers are attached to it)")
    for t in range(len(v)):
        if f[t]:
            v[t] = v[t - 1]
        elif not np.all(np.isfinite(v[t])):
            raise ValueError(f"vertices: frame {t} is not failed but has non-finite vertices")
    return v


@dataclass(frozen=True)
class SequenceScore:
    """One method on one sequence.

    Attributes
    ----------
    error : (T - 1, M) float64, mm, every marker's error in every frame after the first (failed frames
        included, :func:`held_vertices`); all finite
    failed : (T,) bool
    names : tuple of str, the markers
    initialized : bool, the first frame was registered
    """

    error: np.ndarray
    failed: np.ndarray
    names: tuple
    initialized: bool = True

    @property
    def rms(self) -> float:
        return pooled_rms([self.error])

    @property
    def rms_per_marker(self) -> np.ndarray:
        return np.sqrt(np.mean(self.error ** 2, axis=0))

    @property
    def n_failed(self) -> int:
        return int(self.failed[1:].sum())


def score_sequence(vertices, failed, faces, truth, names=()) -> SequenceScore:
    """Marker errors of a method on a sequence, failed frames counted (module docstring).

    Parameters
    ----------
    vertices : (T, N, 3) float, mm, the method's mesh per frame (NaN allowed in failed frames), or None
        when the first frame could not be registered
    failed : (T,) bool
    faces : (F, 3) int, the mesh's triangles
    truth : (T, M, 3) float, mm, the true marker trajectories
    names : M marker names

    Returns
    -------
    SequenceScore
    """
    gt = np.asarray(truth, dtype=np.float64)
    fl = np.asarray(failed, dtype=bool).reshape(-1)
    names = tuple(names) if names else tuple(f"marker {k}" for k in range(gt.shape[1]))
    if vertices is None:
        err = np.linalg.norm(gt[1:] - gt[:1], axis=2)
        return SequenceScore(error=err, failed=np.ones(len(gt), bool), names=names, initialized=False)
    held = held_vertices(vertices, fl)
    errors: MarkerErrors = marker_errors(held, faces, gt, names)
    err = errors.error[1:]
    if not np.all(np.isfinite(err)):
        raise ValueError("score_sequence: non-finite marker errors (a mesh with NaN in a frame not failed)")
    return SequenceScore(error=err, failed=fl, names=names)


def pooled_rms(errors) -> float:
    """RMS of all the given error arrays together (mm); every value counts (a NaN is an error here)."""
    e = np.concatenate([np.asarray(x, dtype=np.float64).ravel() for x in errors])
    if e.size == 0:
        return math.nan
    if not np.all(np.isfinite(e)):
        raise ValueError("pooled_rms: non-finite errors; failed frames must be scored, not NaN")
    return float(np.sqrt(np.mean(e ** 2)))


# --------------------------------------------------------------------------- the tracker


def _track(config, scans, textures, landmarks):
    """The tracker on a sequence: (vertices (T, N, 3) or None, failed (T,), faces, first-frame message,
    ms per frame after the first)."""
    tracker = Tracker(config=config)
    try:
        first = tracker.initialize(scans[0], landmarks, textures[0])
    except (LandmarkError, ScanError) as exc:
        return None, np.ones(len(scans), bool), tracker.template.fine_faces, f"first frame: {exc}", math.nan
    frames = [first]
    for xyz, tex in zip(scans[1:], textures[1:]):
        frames.append(tracker.track(xyz, tex))
    v = np.stack([f.fine_vertices for f in frames])
    ms = float(np.median([f.timing_ms["total"] for f in frames[1:]])) if len(frames) > 1 else math.nan
    return v, np.array([f.failed for f in frames]), tracker.template.fine_faces, first.message, ms


# --------------------------------------------------------------------------- peers


def _peer_template():
    """The tracker's template at its first subdivision level: (vertices (N1, 3), faces, landmark vertex of
    each iBUG number)."""
    from scipy.spatial import cKDTree

    from tracker.model.mesh import subdivide
    from tracker.model.template import generic_face

    tpl = generic_face()
    sub = subdivide(tpl.coarse_faces, tpl.n_coarse, 1)
    v = np.asarray(sub.matrix @ tpl.coarse_vertices)
    numbers = tpl.landmark_numbers
    _, near = cKDTree(v).query(tpl.fine_vertices[tpl.landmark_indices(numbers)])
    return v, np.asarray(sub.faces, dtype=np.int64), dict(zip(numbers, (int(i) for i in near)))


def _rigid_prealign(source: np.ndarray, points: np.ndarray, threshold_mm: float,
                    iterations: int = 60) -> np.ndarray:
    """``source`` (N, 3) moved rigidly onto ``points`` (P, 3) by ICP on the closest pairs within a distance
    shrinking from 3 ``threshold_mm`` to ``threshold_mm`` (the template reaches past the scan's edges:
    pairs there would drag it)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    x = source
    for k in range(iterations):
        limit = threshold_mm * max(1.0, 3.0 * 0.85 ** k)
        d, j = tree.query(x, distance_upper_bound=limit)
        ok = np.isfinite(d)
        if ok.sum() < 50:
            break
        step = umeyama(x[ok], points[j[ok]], with_scale=False)
        x_new = step.apply(x)
        moved = float(np.abs(x_new - x).max())
        x = x_new
        if moved < 1e-3:
            break
    return x


def run_peer(name: str, scans, landmarks, n_frames: int, settings: dict | None = None, stride: int = 3):
    """A peer on the first ``n_frames`` scans.

    Returns
    -------
    (vertices (n, N1, 3) float64 or None, failed (n,) bool, faces (F1, 3), ms per frame after the first)
    """
    import trimesh
    from trimesh import registration

    s = PEER_SETTINGS[name] if settings is None else settings
    fn = getattr(registration, name)
    v, faces, lm_vertex = _peer_template()
    numbers = sorted(n for n in landmarks if int(n) in lm_vertex)
    idx = np.array([lm_vertex[int(n)] for n in numbers])
    targets = np.array([landmarks[n] for n in numbers], dtype=np.float64)
    if len(numbers) < 6:
        return None, np.ones(n_frames, bool), faces, math.nan
    source = umeyama(v[idx], targets, with_scale=True).apply(v)
    out, failed, times = [], [], []
    for k in range(n_frames):
        pts = np.asarray(scans[k])[::stride, ::stride].reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)].astype(np.float64)
        lo, hi = source.min(0) - 20, source.max(0) + 20
        pts = pts[np.all((pts > lo) & (pts < hi), axis=1)]
        mesh = trimesh.Trimesh(source, faces, process=False)
        # the functions scale the source into [-1, 1]^3: a threshold in mm is divided by that scale
        threshold = s["distance_threshold_mm"] / float(mesh.scale)
        t0 = time.perf_counter()
        try:
            if len(pts) < 100:
                raise ValueError(f"{len(pts)} scan points near the face")
            if k == 0:
                res = fn(mesh, pts, source_landmarks=idx, target_positions=targets, steps=s["steps_first"],
                         distance_threshold=threshold, use_faces=False, use_vertex_normals=False)
            else:
                if s.get("rigid_icp", False):
                    # the head moves several mm a frame: a trimmed rigid ICP takes the motion out first, so
                    # the non-rigid steps start from closest points that are the right ones
                    mesh = trimesh.Trimesh(_rigid_prealign(source, pts, s["distance_threshold_mm"]), faces,
                                           process=False)
                res = fn(mesh, pts, steps=s["steps_next"], distance_threshold=threshold, use_faces=False,
                         use_vertex_normals=False)
            res = np.asarray(res, dtype=np.float64)
            if not np.all(np.isfinite(res)):
                raise ValueError("non-finite result")
        except (ValueError, np.linalg.LinAlgError, RuntimeError) as exc:
            if k == 0:
                return None, np.ones(n_frames, bool), faces, math.nan
            res, bad = source, True
            del exc
        else:
            bad = False
        times.append(1e3 * (time.perf_counter() - t0))
        source = res
        out.append(res)
        failed.append(bad)
    ms = float(np.median(times[1:])) if len(times) > 1 else float(times[0])
    return np.stack(out), np.array(failed), faces, ms


def sweep_peers(sequences, n_frames: int, thresholds_mm=(3.0, 6.0, 12.0), log=print) -> dict:
    """Each peer's settings over a grid (distance thresholds, two stiffness schedules for later frames) on
    ``sequences`` (a list of ``(truth markers (T, M, 3), scans, landmarks)``): the pooled marker RMS of each.
    Returns ``{name: [(settings, rms), ...]}`` best first."""
    grids = {
        "nricp_amberg": [[[0.02, 0, 0.5, 5], [0.01, 0, 0.0, 5]], [[0.1, 0, 0.5, 5], [0.05, 0, 0.0, 5]]],
        "nricp_sumner": [[[10, 0.001, 1.0, 0, 0], [100, 0.001, 1.0, 0, 0]],
                         [[1, 0.001, 1.0, 0, 0], [10, 0.001, 1.0, 0, 0]]],
    }
    out = {}
    for name, nexts in grids.items():
        rows = []
        for thr in thresholds_mm:
            for steps_next in nexts:
                s = {**PEER_SETTINGS[name], "distance_threshold_mm": float(thr), "steps_next": steps_next}
                errs = []
                for truth, scans, landmarks in sequences:
                    v, failed, faces, _ = run_peer(name, scans, landmarks, n_frames, s)
                    errs.append(score_sequence(v, failed, faces, truth[:n_frames]).error)
                rms = pooled_rms(errs)
                log(f"sweep {name}: threshold {thr:g} mm, later steps {steps_next}: marker RMS {rms:.3f} mm")
                rows.append((s, rms))
        out[name] = sorted(rows, key=lambda r: r[1])
    return out


# --------------------------------------------------------------------------- the benchmark


def _heads_path(heads_path=None):
    """The head model file: ``heads_path``, else ``$FACETRACK_DATA/ict-facekit/ict_head.npz``; ValueError
    naming both ways when there is none."""
    import os
    from pathlib import Path

    if heads_path is not None:
        if not Path(heads_path).is_file():
            raise ValueError(f"--heads-path: no such file {heads_path}")
        return Path(heads_path)
    root = os.environ.get("FACETRACK_DATA")
    path = Path(root) / "ict-facekit" / "ict_head.npz" if root else None
    if path is None or not path.is_file():
        raise ValueError(f"no head model: give --heads-path NPZ (an ict_head.npz) or set FACETRACK_DATA to the data "
                         f"folder holding ict-facekit/ict_head.npz (FACETRACK_DATA={root!r})")
    return path


def _seed(seed: int, *key: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(int(seed), spawn_key=tuple(int(k) for k in key))


def _summary(scores: dict, n_frames: int) -> dict:
    """Pooled figures of one method: {label: [SequenceScore, ...]} -> dict."""
    all_scores = [s for ss in scores.values() for s in ss]
    per_marker = np.sqrt(np.mean(np.concatenate([s.error for s in all_scores]) ** 2, axis=0))
    return {
        "marker_rms_mm": pooled_rms([s.error for s in all_scores]),
        "marker_max_mm": float(max(s.error.max() for s in all_scores)),
        "failed_frames": int(sum(s.n_failed for s in all_scores)),
        "failed_sequences": int(sum(not s.initialized for s in all_scores)),
        "frames": int(sum(len(s.failed) for s in all_scores)),
        "per_kind": {k: {"marker_rms_mm": pooled_rms([s.error for s in ss]),
                         "marker_max_mm": float(max(s.error.max() for s in ss)),
                         "failed_frames": int(sum(s.n_failed for s in ss))} for k, ss in scores.items()},
        "per_marker_mm": {n: float(e) for n, e in zip(all_scores[0].names, per_marker)},
    }


@dataclass
class _Tally:
    """What the benchmark gathers over its sequences: each method's scores per kind, timings."""

    methods: dict
    peer_frames: int
    scores: dict = field(default_factory=dict)  # method -> kind -> [SequenceScore]
    on_peer_frames: dict = field(default_factory=dict)  # method -> kind -> [SequenceScore], first peer frames
    peer_scores: dict = field(default_factory=dict)  # peer -> kind -> [SequenceScore]
    ms_per_frame: dict = field(default_factory=dict)  # method or peer -> [ms]
    seconds: dict = field(default_factory=lambda: {"rigs": 0.0, "scans": 0.0, "tracker": 0.0, "peers": 0.0})
    rigs: dict = field(default_factory=dict)

    def __post_init__(self):
        peers = ("nricp_amberg", "nricp_sumner") if self.peer_frames else ()
        self.scores = {m: {} for m in self.methods}
        self.on_peer_frames = {m: {} for m in self.methods}
        self.peer_scores = {p: {} for p in peers}
        self.ms_per_frame = {m: [] for m in (*self.methods, *peers)}


def _make_sequence(tally: _Tally, model, i: int, kind: str, n_frames: int, seed: int, scans: str,
                   landmark_noise_mm: float, sequences_per_rig: int, estimated_calibration: bool, log):
    """Sequence ``i``: (the sequence, scans xyz, textures, first-frame landmarks); its rig made on first use."""
    from rig.sim.head_sequence import lab_rig, make_head_sequence

    r = i // sequences_per_rig
    t0 = time.perf_counter()
    if r not in tally.rigs:
        tally.rigs[r] = lab_rig(_seed(seed, 0, r), estimated=estimated_calibration)
        log(f"rig {r}: {tally.rigs[r].rig.describe()}")
        log(f"       calibration: {tally.rigs[r].report or 'the truth'}")
    tally.seconds["rigs"] += time.perf_counter() - t0
    seq = make_head_sequence(model, kind, n_frames, rng=_seed(seed, 1, i), rig=tally.rigs[r])
    t0 = time.perf_counter()
    made = [seq.fringe_scan(t) if scans == "fringe" else seq.scan(t) for t in range(n_frames)]
    tally.seconds["scans"] += time.perf_counter() - t0
    xyz = [m.xyz for m in made]
    tex = [m.texture for m in made]
    landmarks = seq.landmarks(0, landmark_noise_mm, rng=_seed(seed, 2, i), xyz=xyz[0])
    p = seq.placement
    log(f"sequence {i}:{kind} rig {r}: yaw {p.yaw_deg:+.0f} pitch {p.pitch_deg:+.0f} roll {p.roll_deg:+.0f} "
        f"d {p.distance_mm:.0f} mm, {len(landmarks)} landmarks, decoder warnings in "
        f"{sum(bool(m.message) for m in made)} frames, not ok in {sum(not m.decoded for m in made)}")
    return seq, xyz, tex, landmarks


def _score_methods(tally: _Tally, kind: str, seq, xyz, tex, landmarks, log) -> None:
    """The tracker (and the baseline) and the peers on one sequence, scored into ``tally``."""
    pf = tally.peer_frames
    for name, cfg in tally.methods.items():
        t0 = time.perf_counter()
        v, failed, faces, message, ms = _track(cfg, xyz, tex, landmarks)
        tally.seconds["tracker"] += time.perf_counter() - t0
        sc = score_sequence(v, failed, faces, seq.markers, seq.marker_names)
        tally.scores[name].setdefault(kind, []).append(sc)
        tally.ms_per_frame[name].append(ms)
        if pf:
            tally.on_peer_frames[name].setdefault(kind, []).append(
                SequenceScore(sc.error[:pf - 1], sc.failed[:pf], sc.names, sc.initialized))
        worst = np.argsort(sc.rms_per_marker)[::-1][:3]
        log(f"    {name}: marker RMS {sc.rms:.3f} mm, max {sc.error.max():.2f}, {sc.n_failed} failed frames, "
            f"{ms:.0f} ms/frame; worst " + ", ".join(f"{sc.names[k]} {sc.rms_per_marker[k]:.2f}" for k in worst)
            + (f"; {message}" if message else ""))
    for pname in tally.peer_scores:
        t0 = time.perf_counter()
        v, failed, faces, ms = run_peer(pname, xyz, landmarks, pf)
        tally.seconds["peers"] += time.perf_counter() - t0
        sc = score_sequence(v, failed, faces, seq.markers[:pf], seq.marker_names)
        tally.peer_scores[pname].setdefault(kind, []).append(sc)
        tally.ms_per_frame[pname].append(ms)
        mine = tally.on_peer_frames["tracker"][kind][-1]
        log(f"    {pname} (first {pf} frames): marker RMS {sc.rms:.3f} mm, {sc.n_failed} failed, "
            f"{ms:.0f} ms/frame; the tracker there {mine.rms:.3f} mm")


def _figures(tally: _Tally, n_sequences: int, n_frames: int, landmark_noise_mm: float, scans: str,
             estimated_calibration: bool, seed: int) -> dict:
    """The benchmark's figures (the JSON line) from what it gathered."""
    main = _summary(tally.scores["tracker"], n_frames)
    out = {
        "marker_rms_mm": main["marker_rms_mm"],
        "landmark_noise_mm": float(landmark_noise_mm),
        "sequences": int(n_sequences),
        "frames_per_sequence": int(n_frames),
        "failed_frames": main["failed_frames"],
        "failed_sequences": main["failed_sequences"],
        "marker_max_mm": main["marker_max_mm"],
        "per_kind": main["per_kind"],
        "per_marker_mm": main["per_marker_mm"],
        "scans": scans,
        "calibration": "estimated" if estimated_calibration else "true",
        "seed": int(seed),
        "rigs": len(tally.rigs),
        "tracker_ms_per_frame": float(np.nanmedian(tally.ms_per_frame["tracker"])),
        "peer_frames": int(tally.peer_frames),
        "peers": {},
    }
    if "baseline" in tally.methods:
        b = _summary(tally.scores["baseline"], n_frames)
        out["baseline"] = {"marker_rms_mm": b["marker_rms_mm"], "failed_frames": b["failed_frames"],
                           "per_kind": {k: v["marker_rms_mm"] for k, v in b["per_kind"].items()},
                           "per_marker_mm": b["per_marker_mm"],
                           "ms_per_frame": float(np.nanmedian(tally.ms_per_frame["baseline"]))}
    if tally.peer_frames:
        out["tracker_on_peer_frames_mm"] = _summary(tally.on_peer_frames["tracker"],
                                                    tally.peer_frames)["marker_rms_mm"]
        for pname, ps in tally.peer_scores.items():
            s = _summary(ps, tally.peer_frames)
            out["peers"][pname] = {"marker_rms_mm": s["marker_rms_mm"], "failed_frames": s["failed_frames"],
                                   "failed_sequences": s["failed_sequences"],
                                   "per_kind": {k: v["marker_rms_mm"] for k, v in s["per_kind"].items()},
                                   "ms_per_frame": float(np.nanmedian(tally.ms_per_frame[pname])),
                                   "settings": PEER_SETTINGS[pname]}
    return out


def _log_figures(out: dict, log) -> None:
    """The report's closing lines, the JSON last."""
    log("")
    log(f"tracker: marker RMS {out['marker_rms_mm']:.3f} mm over {out['sequences']} x "
        f"{out['frames_per_sequence'] - 1} frames ({out['failed_frames']} failed frames counted at the mesh held "
        f"for them), max {out['marker_max_mm']:.2f} mm")
    for k, v in out["per_kind"].items():
        line = f"  {k:18s} {v['marker_rms_mm']:.3f} mm ({v['failed_frames']} failed)"
        if "baseline" in out:
            line += f"   baseline {out['baseline']['per_kind'][k]:.3f} mm"
        for pname, p in out["peers"].items():
            line += f"   {pname} {p['per_kind'][k]:.3f}"
        log(line)
    if out["peers"]:
        log(f"on the first {out['peer_frames']} frames: tracker {out['tracker_on_peer_frames_mm']:.3f} mm, "
            + ", ".join(f"{p} {v['marker_rms_mm']:.3f} mm" for p, v in out["peers"].items()))
    log(f"{out['seconds']['total']:.0f} s in all: {out['seconds']}")
    log(json.dumps(out))


def run_heads_bench(heads_path=None, n_frames: int = 40, n_sequences: int = 8, seed: int = 2, scans: str = "fringe",
                    landmark_noise_mm: float = 2.0, sequences_per_rig: int = 2, peer_frames: int = 8,
                    peers: bool = True, config: TrackerConfig | None = None, baseline: TrackerConfig | None = None,
                    estimated_calibration: bool = True, kinds=None, log=print) -> dict:
    """Run the benchmark (module docstring); returns the figures (the command prints them as JSON last).

    Parameters
    ----------
    heads_path : the ICT head model file (default ``$FACETRACK_DATA/ict-facekit/ict_head.npz``)
    n_frames, n_sequences : frames per sequence, sequences (kinds in turn)
    seed : the seed everything is drawn from (module docstring)
    scans : "fringe" or "direct"
    landmark_noise_mm : error of the first frame's landmarks per axis, mm
    sequences_per_rig : sequences that share one random rig and its calibration
    peer_frames : the first frames of each sequence the peers run on (0: none)
    peers : run the peers
    config : the tracker's settings (default ``TrackerConfig()``)
    baseline : other settings to run beside them on the same scans ("before", e.g.), or None
    estimated_calibration : the decoder gets the lab's estimate (False: the truth)
    kinds : the kinds in turn (default :data:`rig.sim.head_sequence.HEAD_KINDS`)
    log : print-like function of the report's lines
    """
    from rig.sim.head_sequence import HEAD_KINDS
    from rig.sim.heads import HeadModel

    if scans not in ("fringe", "direct"):
        raise ValueError(f"scans: expected 'fringe' or 'direct', got {scans!r}")
    if n_frames < 2 or n_sequences < 1 or sequences_per_rig < 1 or landmark_noise_mm < 0 or peer_frames < 0:
        raise ValueError(f"n_frames >= 2, n_sequences >= 1, sequences_per_rig >= 1, landmark_noise_mm >= 0 and "
                         f"peer_frames >= 0 expected, got {n_frames}, {n_sequences}, {sequences_per_rig}, "
                         f"{landmark_noise_mm}, {peer_frames}")
    kinds = tuple(HEAD_KINDS if kinds is None else kinds)
    config = TrackerConfig() if config is None else config
    model = HeadModel(_heads_path(heads_path))
    methods = {"tracker": config} if baseline is None else {"tracker": config, "baseline": baseline}
    tally = _Tally(methods=methods, peer_frames=min(peer_frames, n_frames) if peers else 0)
    start = time.perf_counter()
    log(f"tracker bench --heads ict: {n_sequences} sequences of {n_frames} frames, {scans} scans, landmarks "
        f"with {landmark_noise_mm:g} mm error per axis, seed {seed}; peers on the first {tally.peer_frames} frames")
    for i in range(n_sequences):
        kind = kinds[i % len(kinds)]
        seq, xyz, tex, landmarks = _make_sequence(tally, model, i, kind, n_frames, seed, scans, landmark_noise_mm,
                                                  sequences_per_rig, estimated_calibration, log)
        _score_methods(tally, kind, seq, xyz, tex, landmarks, log)
    out = _figures(tally, n_sequences, n_frames, landmark_noise_mm, scans, estimated_calibration, seed)
    out["seconds"] = {k: round(v, 1) for k, v in tally.seconds.items()}
    out["seconds"]["total"] = round(time.perf_counter() - start, 1)
    _log_figures(out, log)
    return out
