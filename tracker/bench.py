"""``tracker bench``: speed and accuracy of the hierarchy, its ablations and peers, side by side.

All methods run in the same process on the same synthetic sequences (direct
sampled scans of :mod:`rig.sim.subject`: 0.5 mm lateral sampling, 0.2 mm
depth noise, rigid head motion, expressions the model can't express
exactly; or, with ``scans="fringe"``, scans of the full simulated rig:
fringe images rendered and decoded). Scans are made before timing starts. The per-frame time of the
hierarchy is reported as the median and the mean over the frames after the first, per sequence and over all
of them (the first frame's registration from the landmarks is reported apart). Marker errors are RMS over
the frames after the first and all markers. With ``baseline`` (``--speed-baseline``: the settings before
issue 17, :data:`BEFORE_SPEED_CONFIG`) the full hierarchy also runs with those settings on the same scans.

Peers: ``trimesh.registration.nricp_amberg`` and ``nricp_sumner`` on the same
16K-node fine mesh, the first frame from the same landmarks (the template
aligned to them by the same similarity, then registered with the landmarks
as constraints), each later frame initialized from the previous result; they
are much slower, so they run on ``peer_frames`` frames only.

References
----------
B. Amberg, S. Romdhani, T. Vetter, *Optimal step nonrigid ICP algorithms for
surface registration*, CVPR 2007 (``nricp_amberg``). R. W. Sumner, J. Popovic,
*Deformation transfer for triangle meshes*, SIGGRAPH 2004 (``nricp_sumner``).
"""

from __future__ import annotations

import time

import numpy as np

from rig.sim.subject import landmarks_on_scan, make_sequence
from tracker.evaluate import marker_errors
from tracker.registration.hierarchy import Tracker, TrackerConfig
from tracker.registration.rigid import umeyama

__all__ = ["run_bench", "BEFORE_CONFIG", "BEFORE_SPEED_CONFIG"]

#: The settings that issue 17 (the tracker at the rig's rate) changed, at their values before it.
_BEFORE_SPEED = dict(local_texture_mesh_levels=(0, 1, 2), global_iterations=10, rigid_iterations=20)

#: The tracker's settings before issue 15 (the ICT heads), for before/after figures in one run
#: (``tracker bench --heads ict --baseline``): the defaults changed for the ICT heads at their old values
#: (and those issue 17 changed since, at theirs then).
BEFORE_CONFIG = TrackerConfig(failure_min_inliers=0.5, failure_inlier_ratio=0.85, **_BEFORE_SPEED)

#: The tracker's settings before issue 17 (``tracker bench [--heads ict] --speed-baseline``): the fine
#: mesh's texture samples on the finest local level, 10 global and 20 rigid iterations at most. Issue 17's
#: speed-up is in the code, with the same results; the defaults are still these (fewer iterations or
#: texture samples were measured and left: each made the ICT heads' figures a little worse).
BEFORE_SPEED_CONFIG = TrackerConfig(**_BEFORE_SPEED)

ABLATIONS = {"full": ("rigid", "global", "local"), "global only": ("rigid", "global"),
             "local only": ("rigid", "local")}


def _track(scans, textures, landmarks, stages, config=None):
    tracker = Tracker(config=config)
    t0 = time.perf_counter()
    frames = [tracker.initialize(scans[0], landmarks, textures[0])]
    init_ms = 1e3 * (time.perf_counter() - t0)
    for s, tex in zip(scans[1:], textures[1:]):
        frames.append(tracker.track(s, tex, stages=stages))
    return tracker, frames, init_ms


def _stage_ms(frames) -> dict:
    """Per stage, the median ms over the frames after the first; ``mean`` the mean total."""
    keys = ("scan", "rigid", "global", "fine", "local", "residual", "total")
    out = {k: float(np.median([f.timing_ms.get(k, 0.0) for f in frames[1:]])) for k in keys}
    out["mean"] = float(np.mean([f.timing_ms["total"] for f in frames[1:]]))
    return out


def _peer(name, seq, scans, landmarks, n_frames, stride=3):
    import trimesh
    from trimesh import registration

    tracker = Tracker()
    tpl = tracker.template
    numbers = sorted(landmarks)
    idx = tpl.landmark_indices(numbers)
    targets = np.array([landmarks[n] for n in numbers])
    sim = umeyama(tpl.fine_vertices[idx], targets, with_scale=True)
    source = sim.apply(tpl.fine_vertices)
    fn = registration.nricp_amberg if name == "nricp_amberg" else registration.nricp_sumner
    out = []
    times = []
    for k in range(n_frames):
        xyz = scans[k]
        pts = xyz[::stride, ::stride].reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)].astype(np.float64)
        lo, hi = source.min(0) - 20, source.max(0) + 20
        pts = pts[np.all((pts > lo) & (pts < hi), axis=1)]
        mesh = trimesh.Trimesh(source, tpl.fine_faces, process=False)
        t0 = time.perf_counter()
        if k == 0:
            res = fn(mesh, pts, source_landmarks=idx, target_positions=targets, distance_threshold=5.0,
                     use_faces=False, use_vertex_normals=False)
        else:
            res = fn(mesh, pts, distance_threshold=5.0, use_faces=False, use_vertex_normals=False)
        times.append(1e3 * (time.perf_counter() - t0))
        source = np.asarray(res, dtype=np.float64)
        out.append(source.astype(np.float32))
    err = marker_errors(np.stack(out), tpl.fine_faces, seq.markers[:n_frames], seq.marker_names)
    return {"ms_per_frame": float(np.median(times[1:])) if n_frames > 1 else float(times[0]),
            "marker_rms_mm": err.rms, "frames": n_frames, "first_frame_ms": float(times[0])}


def _sequence_figures(seq, tracker, frames, init_ms) -> dict:
    """The full hierarchy's figures on one sequence."""
    v = np.stack([f.fine_vertices for f in frames])
    err = marker_errors(v, tracker.template.fine_faces, seq.markers, seq.marker_names)
    ms = _stage_ms(frames)
    return {"marker_rms_mm": err.rms,
            "marker_rms_per_marker_mm": {n: float(e) for n, e in zip(err.names, err.rms_per_marker)},
            "marker_max_mm": float(np.nanmax(err.error)),
            "ms_per_frame": ms["total"], "ms_per_frame_mean": ms["mean"], "stage_ms": ms,
            "first_frame_ms": init_ms, "failed_frames": int(sum(f.failed for f in frames)),
            "recovered_frames": int(sum(f.recovered for f in frames)),
            "residual_rms_mm": float(np.median([f.residual_rms_mm for f in frames])),
            "_errors": err.error[1:], "_ms": [f.timing_ms["total"] for f in frames[1:]]}


def _log_sequence(log, kind: str, name: str, fig: dict) -> None:
    ms = fig["stage_ms"]
    log(f"{kind:9s} {name}: marker RMS {fig['marker_rms_mm']:.3f} mm, {ms['total']:.1f} ms/frame median, "
        f"{ms['mean']:.1f} mean (scan {ms['scan']:.1f}, rigid {ms['rigid']:.1f}, global {ms['global']:.1f}, "
        f"local {ms['local']:.1f})")


def _pooled(figures: dict) -> dict:
    """Marker RMS and per-frame ms over all sequences' frames after the first; drops the per-frame lists."""
    err = np.concatenate([f.pop("_errors") for f in figures.values()])
    ms = np.concatenate([f.pop("_ms") for f in figures.values()])
    return {"marker_rms_mm": float(np.sqrt(np.nanmean(err ** 2))), "ms_per_frame_median": float(np.median(ms)),
            "ms_per_frame_mean": float(np.mean(ms)),
            "ms_per_frame": float(np.median([f["ms_per_frame"] for f in figures.values()]))}


def _make_scans(kind: str, i: int, n_frames: int, seed: int, scan_kind: str):
    seq = make_sequence(kind, n_frames, rng=seed + i, period_frames=min(n_frames, 40))
    make = seq.fringe_scan if scan_kind == "fringe" else seq.scan
    made = [make(t) for t in range(n_frames)]
    scans = [m.xyz for m in made]
    landmarks = seq.landmarks(0)
    if scan_kind == "fringe":
        # the projector's shadows leave some landmarks without a scan point: a detector wouldn't give them
        landmarks = landmarks_on_scan(landmarks, scans[0])
    return seq, scans, [m.texture for m in made], landmarks


def run_bench(n_frames: int = 30, kinds=("smile", "brows_up", "jaw_open", "mixed"), peer_frames: int = 3,
              seed: int = 7, peers: bool = True, log=print, scans: str = "direct",
              baseline: TrackerConfig | None = None) -> dict:
    """Run the benchmark; returns the figures (the command prints them as JSON on its last line).

    ``scans``: "direct" (:meth:`SyntheticSequence.scan`, direct sampling) or
    "fringe" (:meth:`SyntheticSequence.fringe_scan`, the full simulated rig:
    fringe images rendered and decoded). ``baseline``: other settings (e.g.
    :data:`BEFORE_SPEED_CONFIG`) whose full hierarchy runs on the same scans, right after the
    defaults' on each sequence; its figures go under ``"baseline"``.
    """
    if scans not in ("direct", "fringe"):
        raise ValueError(f"scans: expected 'direct' or 'fringe', got {scans!r}")
    scan_kind = scans
    config = TrackerConfig()
    results = {"sequences": {}, "ablations": {}, "peers": {}}
    base_seq = {}
    abl = {k: {"ms": [], "err": [], "failed": 0} for k in ABLATIONS if k != "full"}
    first_seq = None
    for i, kind in enumerate(kinds):
        seq, scans, textures, landmarks = _make_scans(kind, i, n_frames, seed, scan_kind)
        if first_seq is None:
            first_seq = (seq, scans, landmarks)
        for name, stages in ABLATIONS.items():
            tracker, frames, init_ms = _track(scans, textures, landmarks, stages, config)
            if name == "full":
                results["sequences"][kind] = _sequence_figures(seq, tracker, frames, init_ms)
                _log_sequence(log, kind, "full", results["sequences"][kind])
                if baseline is not None:
                    base_seq[kind] = _sequence_figures(seq, *_track(scans, textures, landmarks, stages, baseline))
                    _log_sequence(log, kind, "baseline", base_seq[kind])
                continue
            v = np.stack([f.fine_vertices for f in frames])
            err = marker_errors(v, tracker.template.fine_faces, seq.markers, seq.marker_names)
            ms = _stage_ms(frames)
            abl[name]["ms"].append(ms["total"])
            abl[name]["err"].append(err.error[1:])
            n_failed = int(sum(f.failed for f in frames))
            abl[name]["failed"] += n_failed
            log(f"{kind:9s} {name}: marker RMS {err.rms:.3f} mm, {ms['total']:.1f} ms/frame, "
                f"{n_failed} failed frames (left out of the RMS)")
    results.update(_pooled(results["sequences"]))
    log(f"full: marker RMS {results['marker_rms_mm']:.3f} mm, per frame {results['ms_per_frame_median']:.1f} ms "
        f"median, {results['ms_per_frame_mean']:.1f} mean")
    if baseline is not None:
        results["baseline"] = {"sequences": base_seq, **_pooled(base_seq), "config": baseline.model_dump(mode="json")}
        b = results["baseline"]
        log(f"baseline: marker RMS {b['marker_rms_mm']:.3f} mm, per frame {b['ms_per_frame_median']:.1f} ms "
            f"median, {b['ms_per_frame_mean']:.1f} mean")
    for name, d in abl.items():
        results["peers"][name] = {"ms_per_frame": float(np.median(d["ms"])),
                                  "marker_rms_mm": float(np.sqrt(np.nanmean(np.concatenate(d["err"]) ** 2))),
                                  "failed_frames": d["failed"]}
        results["ablations"][name] = results["peers"][name]
    if peers and peer_frames > 0:
        _run_peers(results, first_seq, peer_frames, n_frames, log)
    results["frames_per_sequence"] = n_frames
    results["scans"] = scan_kind
    return results


def _run_peers(results: dict, first_seq, peer_frames: int, n_frames: int, log) -> None:
    seq, scans, landmarks = first_seq
    for name in ("nricp_amberg", "nricp_sumner"):
        try:
            results["peers"][name] = _peer(name, seq, scans, landmarks, min(peer_frames, n_frames))
            log(f"{name}: marker RMS {results['peers'][name]['marker_rms_mm']:.3f} mm, "
                f"{results['peers'][name]['ms_per_frame']:.0f} ms/frame over {peer_frames} frames")
        except ImportError as exc:
            results["peers"][name] = {"ms_per_frame": None, "marker_rms_mm": None, "error": str(exc)}
