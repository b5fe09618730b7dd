"""``rig demo``: the whole pipeline on the simulated rig, with the truth to check it against.

The README's main job. The simulated projector and camera capture a synthetic
subject smiling under rigid head motion at 120 camera frames per second (40 3D
frames per second); the capture is recorded (HDF5), decoded in its own
process, streamed over ZeroMQ to the tracking worker, and tracked live. Then
the demo writes the recording, the tracked meshes and a report: the skin
markers' errors against their true trajectories (plots like the paper's
Figures 5-8), the pipeline's figures (frames, drops, rates, latency), and one
phase-shift set of the same subject decoded against the simulator's truth
(coverage, depth error, wrong fringe orders).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from rig.calibration import save_calibration
from rig.decode import Decoder
from rig.patterns import Orientation, PatternSpec
from rig.scan import Scan
from rig.sim.render import GroundTruth

__all__ = ["ScanAccuracy", "scan_accuracy", "DemoReport", "run_demo"]

#: 3D frames per second of the simulated rig (120 Hz camera, three patterns per set)
SETS_PER_SECOND = 40.0


@dataclass(frozen=True)
class ScanAccuracy:
    """A decoded scan against the simulator's ground truth.

    Attributes
    ----------
    coverage : fraction of the pixels seen by the camera and lit by the projector that got a point
    depth_rms_mm : RMS distance along the camera ray between decoded and true points, mm
    phase_rms_rad : RMS absolute-phase error of the valid points, rad
    wrong_fringe_orders : valid points whose absolute phase is off by a whole fringe or more
    n_points : valid points
    n_lit : pixels seen by the camera and lit by the projector
    """

    coverage: float
    depth_rms_mm: float
    phase_rms_rad: float
    wrong_fringe_orders: int
    n_points: int
    n_lit: int


def true_absolute_phase(truth: GroundTruth, spec: PatternSpec) -> np.ndarray:
    """(H, W) float64, rad: the absolute phase the projector threw on each pixel's surface point."""
    axis = 0 if spec.orientation is Orientation.vertical else 1
    return spec.absolute_phase(truth.projector_uv[..., axis])


def scan_accuracy(scan: Scan, truth: GroundTruth, spec: PatternSpec) -> ScanAccuracy:
    """Compare ``scan`` with the ``truth`` of the set it was decoded from."""
    valid = scan.mask & truth.seen
    phase_error = scan.absolute_phase.astype(np.float64) - true_absolute_phase(truth, spec)
    orders = np.rint(phase_error[valid] / (2 * np.pi))
    depth_error = np.linalg.norm(scan.xyz[valid].astype(np.float64) - truth.xyz[valid], axis=1)
    n_lit = int(truth.lit.sum())
    return ScanAccuracy(
        coverage=float((scan.mask & truth.lit).sum() / max(n_lit, 1)),
        depth_rms_mm=float(np.sqrt(np.mean(depth_error**2))) if depth_error.size else float("nan"),
        phase_rms_rad=float(np.sqrt(np.mean(phase_error[valid] ** 2))) if valid.any() else float("nan"),
        wrong_fringe_orders=int(np.count_nonzero(orders)),
        n_points=int(scan.mask.sum()),
        n_lit=n_lit,
    )


def _depth_image(scan: Scan) -> np.ndarray:
    z = scan.xyz[..., 2]
    image = np.zeros(z.shape + (3,), np.uint8)
    if scan.mask.any():
        lo, hi = np.percentile(z[scan.mask], [1, 99])
        level = np.clip((z - lo) / max(hi - lo, 1e-6) * 255, 0, 255)
        colored = cv2.applyColorMap(np.nan_to_num(level).astype(np.uint8), cv2.COLORMAP_TURBO)
        image[scan.mask] = colored[scan.mask]
    return image


@dataclass(frozen=True)
class DemoReport:
    """What ``rig demo`` measured (also written to ``report.json``).

    Attributes
    ----------
    n_sets : 3D frames captured
    frames_recorded : camera frames in the recording
    tracked : 3D frames with a tracked mesh; failed: flagged as failed by the tracker
    marker_rms_mm : RMS over markers and tracked frames of the 3D marker error, mm
    marker_rms_per_marker_mm : {marker name: RMS, mm}
    pipeline : the pipeline's final status (``rig.pipeline.Pipeline.status().to_dict()``)
    first_set : ScanAccuracy of one set of the subject decoded against the truth
    wall_s : seconds the whole demo took
    """

    n_sets: int
    frames_recorded: int
    tracked: int
    failed: int
    marker_rms_mm: float
    marker_rms_per_marker_mm: dict
    pipeline: dict
    first_set: ScanAccuracy
    wall_s: float


def _first_set(out: Path, subject: dict, seed: int) -> ScanAccuracy:
    """One set of the subject at t = 0 through the simulated devices, decoded and compared with the
    truth; then tracked (initialized on it and tracked once more), so that the decoder's and the
    tracker's kernels are compiled and cached (once per install) before the live session, whose
    latency they would otherwise be."""
    from rig.hardware.factory import open_devices
    from rig.pipeline.simulated import SimulatedSubject
    from tracker.registration.hierarchy import Tracker
    from tracker.worker import tracking_texture

    spec = PatternSpec()
    truth = SimulatedSubject(subject)
    scene = truth.scene
    rig = open_devices(None, scene=scene, rng=seed).simulated_rig
    captured = rig.capture_set(spec=spec)
    scan = Decoder(rig.calibration, spec).decode(captured.images)
    texture = tracking_texture(scan.xyz, scan.texture)
    tracker = Tracker()
    tracker.initialize(scan.xyz, truth.landmarks_on_scan(float(np.mean(captured.timestamps)), scan.xyz), texture)
    tracker.track(scan.xyz, texture)
    for k, image in enumerate(captured.images):
        cv2.imwrite(str(out / f"camera_{k:02d}.png"), image)
    save_calibration(rig.calibration, out / "calibration.yaml")
    (out / "spec.json").write_text(spec.model_dump_json(indent=2))
    scan.save(out / "scan.npz")
    scan.save(out / "scan.ply")
    cv2.imwrite(str(out / "texture.png"), np.clip(scan.texture, 0, 255).astype(np.uint8))
    cv2.imwrite(str(out / "depth.png"), _depth_image(scan))
    return scan_accuracy(scan, captured.truth, spec)


def run_demo(out: Path, seconds: float = 2.0, seed: int = 0,
             progress: Callable[[str], None] = print) -> DemoReport:
    """Record and track ``seconds`` of a simulated smile live; write everything under ``out``.

    Writes ``recording.h5`` (the raw fringe stream), ``results.h5`` (the pipeline's tracked
    meshes), ``meshes.npz`` (``vertices`` (T, N, 3) float32 mm and ``faces``, as ``tracker
    track`` writes them), ``report.json``, ``report/*.png`` (marker errors), and the first set's
    images, calibration, scan and depth map.
    """
    from rig.pipeline import Pipeline
    from rig.pipeline.simulated import SimulatedSubject
    from tracker.evaluate import marker_errors, write_figures

    if not (seconds > 0 and np.isfinite(seconds)):
        raise ValueError(f"seconds: expected a positive duration, got {seconds}")
    started = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n_sets = max(1, int(round(seconds * SETS_PER_SECOND)))
    subject = {"kind": "smile", "n_frames": n_sets + 1, "seed": int(seed), "period_frames": 40,
               "frame_rate": SETS_PER_SECOND}
    for name in ("recording.h5", "results.h5"):
        (out / name).unlink(missing_ok=True)  # the demo's own outputs of an earlier run

    progress("rig demo: one set of a simulated smile captured, decoded and tracked here first (the first run after "
             "an install compiles the kernels: about a minute)")
    first = _first_set(out, subject, seed)
    progress(f"rig demo: {n_sets} 3D frames ({3 * n_sets} camera frames, {seconds:g} s at 120 Hz) of the smile: "
             "capture + record, decode, stream, track live")
    pipeline = Pipeline("simulated", n_sets=n_sets, subject=subject, clock="simulated",
                        recording_path=out / "recording.h5", results_path=out / "results.h5", seed=seed)
    pipeline.start()
    last = 0.0
    while not pipeline.wait(0.5):
        now = time.perf_counter()
        if now - last >= 5.0:
            s = pipeline.status()
            progress(f"  {s.state}: {s.frames_recorded} frames recorded, {s.sets} sets decoded, {s.results} tracked")
            last = now
    status = pipeline.status()
    if status.state != "finished":
        raise RuntimeError(f"rig demo: the pipeline {status.state}: {status.error}")
    results = pipeline.results()
    np.savez_compressed(out / "meshes.npz", vertices=results.vertices.astype(np.float32), faces=results.faces)

    truth = SimulatedSubject(subject)
    good = np.flatnonzero(np.isfinite(results.vertices).all(axis=(1, 2)))
    if good.size:
        markers = truth.markers_at(results.set_time[good])
        errors = marker_errors(results.vertices[good], results.faces, markers, truth.marker_names)
        write_figures(out / "report", errors, title="rig demo, live smile")
        rms, per_marker = errors.rms, dict(zip(errors.names, map(float, errors.rms_per_marker)))
    else:
        rms, per_marker = float("nan"), {}

    report = DemoReport(n_sets=n_sets, frames_recorded=int(status.frames_recorded), tracked=int(good.size),
                        failed=int(len(results.frame_index) - good.size), marker_rms_mm=float(rms),
                        marker_rms_per_marker_mm=per_marker, pipeline=status.to_dict(), first_set=first,
                        wall_s=time.perf_counter() - started)
    (out / "report.json").write_text(json.dumps(asdict(report), indent=2, default=float))

    drops, latency = status.drops, status.latency_ms
    progress(f"recorded        {report.frames_recorded} camera frames ({drops.capture_dropped} dropped) "
             f"-> {out / 'recording.h5'}")
    progress(f"tracked         {report.tracked} of {n_sets} 3D frames ({report.failed} failed), lossless drops "
             f"{drops.lossless}, worker restarts {status.worker.restarts} -> {out / 'meshes.npz'}")
    progress(f"rates           capture + decode {status.decode_fps:.1f} sets/s (bound by rendering the simulated "
             f"camera), tracking {status.fps:.1f} frames/s; "
             f"latency p50 {latency.p50 or float('nan'):.0f} ms, p99 {latency.p99 or float('nan'):.0f} ms")
    progress(f"marker error    {rms:.2f} mm RMS over {len(per_marker)} skin markers against their true paths "
             f"(worst: {max(per_marker, key=per_marker.get) if per_marker else '-'} "
             f"{max(per_marker.values()) if per_marker else float('nan'):.2f} mm) -> {out / 'report'}/*.png")
    progress(f"one set         {100 * first.coverage:.1f}% of the lit pixels decoded, depth error "
             f"{first.depth_rms_mm:.3f} mm RMS, wrong fringe orders: {first.wrong_fringe_orders}")
    progress(f"report          {out / 'report.json'} ({report.wall_s:.0f} s in all)")
    return report
