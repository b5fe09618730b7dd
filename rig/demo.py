"""``rig demo``: capture a simulated face, decode it, write the scan, report against the truth.

The main job of the README on the simulated rig: one phase-shift set of the
default face at 800 mm through the simulated projector and camera, the whole
decode, and the figures that tell whether the scan is right (coverage of the
pixels both devices see, depth and phase error, wrong fringe orders).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, asdict
from pathlib import Path

import cv2
import numpy as np

from rig.calibration import save_calibration
from rig.decode import Decoder
from rig.patterns import Orientation, PatternSpec
from rig.scan import Scan
from rig.sim.devices import SimulatedRig
from rig.sim.render import GroundTruth
from rig.sim.scenes import face_scene

__all__ = ["ScanAccuracy", "scan_accuracy", "run_demo"]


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


def run_demo(out: Path, seed: int = 0) -> ScanAccuracy:
    """Capture, decode and report one set of the simulated face; write everything under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    spec = PatternSpec()
    rig = SimulatedRig(face_scene(), rng=seed)
    captured = rig.capture_set(spec=spec)
    decoder = Decoder(rig.calibration, spec)
    decoder.decode(captured.images)  # first call compiles or loads the numba kernels
    start = time.perf_counter()
    scan = decoder.decode(captured.images)
    decode_ms = (time.perf_counter() - start) * 1e3
    accuracy = scan_accuracy(scan, captured.truth, spec)

    for k, image in enumerate(captured.images):
        cv2.imwrite(str(out / f"camera_{k:02d}.png"), image)
    save_calibration(rig.calibration, out / "calibration.yaml")
    (out / "spec.json").write_text(spec.model_dump_json(indent=2))
    scan.save(out / "scan.npz")
    scan.save(out / "scan.ply")
    cv2.imwrite(str(out / "texture.png"), np.clip(scan.texture, 0, 255).astype(np.uint8))
    cv2.imwrite(str(out / "depth.png"), _depth_image(scan))
    report = {"decode_ms": decode_ms, **asdict(accuracy), "status": json.loads(scan.status.to_json())}
    (out / "report.json").write_text(json.dumps(report, indent=2))

    print(f"simulated face at 800 mm, one set of {spec.n_patterns} fringe images (pitch {spec.pitch:g} px)")
    print(scan.summary())
    print(f"points          {accuracy.n_points} ({100 * accuracy.coverage:.1f}% of the {accuracy.n_lit} pixels "
          "both camera and projector see)")
    print(f"depth error     {accuracy.depth_rms_mm:.3f} mm RMS against the simulator's truth")
    print(f"phase error     {accuracy.phase_rms_rad:.4f} rad RMS; wrong fringe orders: {accuracy.wrong_fringe_orders}")
    print(f"decode time     {decode_ms:.1f} ms")
    print(f"wrote {out}/: camera_00..{spec.n_patterns - 1:02d}.png, calibration.yaml, spec.json, scan.npz, "
          "scan.ply, texture.png, depth.png, report.json")
    print(f"decode them again with: rig decode --calibration {out}/calibration.yaml --spec {out}/spec.json "
          f"{' '.join(f'{out}/camera_{k:02d}.png' for k in range(spec.n_patterns))} --out {out}/again.ply")
    return accuracy
