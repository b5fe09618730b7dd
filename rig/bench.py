"""``rig bench decode``: decoder speed and accuracy, side by side with OpenCV's PSP.

Both decoders get the same input: one phase-shift set of the simulated face
(:mod:`rig.sim`, default rig settings, noise on), rendered for the simulated
calibration at 640x480 and for a 1280x1024 version of it (focal length and
principal point scaled by two, the same lenses and projector). Both run on one
core: the process is pinned to a single CPU for the measurement
(``os.sched_setaffinity``), OpenCV gets ``cv2.setNumThreads(1)``, and the
thread variables of the BLAS / OpenMP runtimes are set to 1 (facetrack's
kernels are numba without ``parallel``: numba's thread pool is never started,
so ``NUMBA_NUM_THREADS`` plays no part; any thread would share the one CPU).
``sets_per_second`` is from the mean time of a set; the JSON also gives the
median and the best, which a busy machine (other processes on the same CPU)
moves apart from the mean. OpenCV's sets are spread evenly among facetrack's,
so both see the same states of the machine, and ``speedup_vs_opencv`` (the
ratio of their mean speeds) holds when the absolute figures drift.

* **facetrack**: :meth:`rig.decode.Decoder.decode` of the whole set (wrapped
  phase, quality, unwrapping, marker, absolute phase, triangulation to xyz),
  with its stages timed.
* **OpenCV**: ``cv2.structured_light.SinusoidalPattern`` with ``methodId=PSP``,
  ``computePhaseMap`` then ``unwrapPhaseMap`` on a fresh object per set (a
  reused one gives wrong results). It gives a *relative* phase (no marker, no
  triangulation), so it does less work than facetrack's decode.

Phase errors are against the simulator's true absolute phase
``2 pi u / pitch`` (``u`` the projector column each pixel sees), over the
pixels each method declares valid that the projector lights. OpenCV's phase
conventions differ from facetrack's (its patterns are ``sin(2 pi f x + i s)``
with shifts 0, s, 2s; facetrack's ``cos(Phi + delta_k)`` with
``delta = -2 pi/3, 0, 2 pi/3``), so its wrapped phase is ``sign * Phi + c``: the
sign and the constant ``c`` are measured (circular mean over its valid lit
pixels) and removed, and its unwrapped phase, defined up to a multiple of
2 pi, gets the one global ``2 pi k`` that fits best (median). What remains
is OpenCV's error: its phase formula and the Fourier filtering it applies
first, and the fringe-order errors of its unwrapping. Both RMS figures
include fringe-order errors; the wrapped-phase RMS figures leave them out.

The last printed line is a JSON object with the 640x480 figures
(``sets_per_second``, ``opencv_sets_per_second``, ``phase_rms_rad``,
``opencv_phase_rms_rad``, ...) and the others by size.
"""

from __future__ import annotations

import json
import math
import os
import time
from contextlib import contextmanager

import numpy as np

__all__ = ["decode_benchmark", "scaled_calibration"]

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def _one_core():
    """Pin this process to one CPU and ask every runtime for one thread; restore afterwards."""
    import cv2

    saved_env = {k: os.environ.get(k) for k in _THREAD_VARIABLES}
    for k in _THREAD_VARIABLES:
        os.environ[k] = "1"
    saved_cv = cv2.getNumThreads()
    cv2.setNumThreads(1)
    saved_affinity = None
    cpu = None
    if hasattr(os, "sched_setaffinity"):
        saved_affinity = os.sched_getaffinity(0)
        cpu = max(saved_affinity)
        os.sched_setaffinity(0, {cpu})
    try:
        yield cpu
    finally:
        if saved_affinity is not None:
            os.sched_setaffinity(0, saved_affinity)
        cv2.setNumThreads(saved_cv)
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def scaled_calibration(size: tuple[int, int]):
    """The simulated rig's calibration for a camera of ``size`` (width, height).

    The focal length scales with the width (640 px -> 1600 px), the principal
    point keeps its offset from the image centre (scaled), the lens distortion and
    the projector are unchanged.
    """
    from rig.sim.calibration import simulated_calibration

    base = simulated_calibration()
    w0, h0 = base.camera_size
    w, h = size
    s = w / w0
    k = base.camera_matrix.copy()
    k[0, 0] *= s
    k[1, 1] *= s
    k[0, 2] = (k[0, 2] - (w0 - 1) / 2) * s + (w - 1) / 2
    k[1, 2] = (k[1, 2] - (h0 - 1) / 2) * s + (h - 1) / 2
    return base.replace(camera_matrix=k, camera_size=(w, h))


def _render_face(calibration, spec, seed: int):
    from rig.patterns import fringe_patterns
    from rig.sim.render import Renderer
    from rig.sim.scenes import face_scene

    rendered = Renderer(calibration).render_set(face_scene(), fringe_patterns(spec), times=[0.0, 1 / 120, 2 / 120],
                                                rng=seed)
    truth = rendered.truth
    coord = truth.projector_uv[..., 0] if spec.orientation.value == "vertical" else truth.projector_uv[..., 1]
    phase = np.where(truth.lit, spec.absolute_phase(coord), np.nan)
    return rendered.images, phase, truth.lit


def _wrap(x):
    return (x + np.pi) % (2 * np.pi) - np.pi


def _opencv_decode(images: np.ndarray, spec):
    import cv2

    h, w = images.shape[1:]
    params = cv2.structured_light_SinusoidalPattern_Params()
    params.width = w
    params.height = h
    params.nbrOfPeriods = int(round(spec.n_periods))
    params.shiftValue = float(2 * np.pi / 3)
    params.methodId = cv2.structured_light.PSP
    params.horizontal = spec.orientation.value == "horizontal"
    params.setMarkers = False
    pattern = cv2.structured_light.SinusoidalPattern_create(params)  # a fresh object per set
    wrapped, shadow = pattern.computePhaseMap([np.ascontiguousarray(im) for im in images])
    unwrapped = pattern.unwrapPhaseMap(wrapped, (w, h), shadowMask=shadow)
    return wrapped, unwrapped, shadow > 0


def _opencv_errors(wrapped, unwrapped, valid, truth, lit):
    """Align OpenCV's convention (sign, constant offset, global 2 pi k) and measure its errors."""
    v = valid & lit & np.isfinite(truth)
    best = None
    for sign in (1, -1):
        z = np.exp(1j * (wrapped[v] - sign * truth[v])).mean()
        if best is None or abs(z) > abs(best[1]):
            best = (sign, z)
    sign, z = best
    offset = float(np.angle(z))
    wrapped_err = _wrap(wrapped[v] - sign * truth[v] - offset)
    e = unwrapped[v] - sign * truth[v] - offset
    k = np.round(np.median(e) / (2 * np.pi))
    e = e - 2 * np.pi * k
    return {
        "sign": sign, "offset_rad": offset, "global_fringe_offset": int(k),
        "phase_rms_rad": float(np.sqrt(np.mean(e ** 2))),
        "wrapped_phase_rms_rad": float(np.sqrt(np.mean(wrapped_err ** 2))),
        "fringe_order_error_fraction": float(np.mean(np.abs(e) > np.pi)),
        "coverage": float(v.sum() / max(lit.sum(), 1)),
    }


def _measure_size(size, repeats: int, opencv_repeats: int, seed: int) -> dict:
    from rig.decode import Decoder
    from rig.patterns import PatternSpec

    spec = PatternSpec()
    calibration = scaled_calibration(size)
    images, truth, lit = _render_face(calibration, spec, seed)
    decoder = Decoder(calibration, spec)
    for _ in range(3):  # compile / warm the caches
        scan = decoder.decode(images)
    _opencv_decode(images, spec)  # warm-up
    # the OpenCV sets are spread evenly among facetrack's, so that both see the same states of a shared
    # machine (its speed drifts over seconds) and their ratio holds even when the absolute figures move
    block = max(1, -(-repeats // max(opencv_repeats, 1)))
    stage_sums: dict[str, float] = {}
    per_set, cv_times = [], []

    def opencv_set():
        t0 = time.perf_counter()
        out = _opencv_decode(images, spec)
        cv_times.append(time.perf_counter() - t0)
        return out

    cv_out = None
    for i in range(repeats):
        t0 = time.perf_counter()
        scan, timings = decoder.decode_timed(images)
        per_set.append(time.perf_counter() - t0)
        for k, v in timings.items():
            stage_sums[k] = stage_sums.get(k, 0.0) + v
        if (i + 1) % block == 0 and len(cv_times) < opencv_repeats:
            cv_out = opencv_set()
    while len(cv_times) < opencv_repeats:
        cv_out = opencv_set()
    total = float(np.sum(per_set))
    m = scan.mask
    err = scan.absolute_phase[m] - truth[m]
    ours = {
        "sets_per_second": repeats / total,
        "ms_per_set_mean": 1e3 * total / repeats,
        "ms_per_set_median": 1e3 * float(np.median(per_set)),
        "ms_per_set_best": 1e3 * float(np.min(per_set)),
        "stages_ms": {k: 1e3 * v / repeats for k, v in stage_sums.items()},
        "phase_rms_rad": float(np.sqrt(np.mean(err ** 2))) if err.size else math.nan,
        "wrapped_phase_rms_rad": float(np.sqrt(np.mean(_wrap(scan.wrapped_phase[m] - truth[m]) ** 2))) if err.size
        else math.nan,
        "fringe_order_errors": int(np.sum(np.abs(err) > np.pi)),
        "coverage": float((m & lit).sum() / max(lit.sum(), 1)),
        "marker_found": scan.status.marker_found,
        "points": int(scan.status.n_points),
    }
    wrapped, unwrapped, valid = cv_out if cv_out is not None else _opencv_decode(images, spec)
    cv = {"sets_per_second": opencv_repeats / float(np.sum(cv_times)),
          "ms_per_set_mean": 1e3 * float(np.mean(cv_times)), "repeats": opencv_repeats}
    cv.update(_opencv_errors(wrapped, unwrapped, valid, truth, lit))
    return {"facetrack": ours, "opencv": cv, "repeats": repeats}


def decode_benchmark(repeats: int = 200, sizes=((640, 480), (1280, 1024)), *, opencv_repeats: int | None = None,
                     seed: int = 0) -> dict:
    """Measure and print the decode speed and phase accuracy of facetrack and OpenCV's PSP.

    Parameters
    ----------
    repeats : sets decoded by facetrack per size (the speed is their mean)
    sizes : camera sizes (width, height); the JSON line's top-level figures are for the first
    opencv_repeats : sets decoded by OpenCV per size (default ``max(5, repeats // 20)``: it is slow)
    seed : seed of the simulated camera noise

    Returns
    -------
    dict: the figures of the JSON line printed last.
    """
    if repeats < 1:
        raise ValueError(f"repeats: expected at least 1, got {repeats}")
    sizes = [tuple(int(v) for v in s) for s in sizes]
    if not sizes:
        raise ValueError("sizes: expected at least one (width, height)")
    n_cv = max(5, repeats // 20) if opencv_repeats is None else int(opencv_repeats)
    if n_cv < 1:
        raise ValueError(f"opencv_repeats: expected at least 1, got {opencv_repeats}")
    results = {}
    with _one_core() as cpu:
        for size in sizes:
            results[size] = _measure_size(size, repeats, n_cv, seed)
    print(f"decode benchmark: simulated face, one core (pinned to CPU {cpu}), "
          f"facetrack {repeats} sets, OpenCV PSP {n_cv} sets per size")
    header = (f"{'size':>10} {'method':<10} {'sets/s':>8} {'ms/set':>8} {'phase RMS':>10} {'wrapped RMS':>12} "
              f"{'order err':>10} {'coverage':>9}")
    print(header)
    print("-" * len(header))
    for (w, h), r in results.items():
        f, c = r["facetrack"], r["opencv"]
        print(f"{w}x{h:<6} {'facetrack':<10} {f['sets_per_second']:8.1f} {f['ms_per_set_mean']:8.2f} "
              f"{f['phase_rms_rad']:10.4f} {f['wrapped_phase_rms_rad']:12.4f} {f['fringe_order_errors']:>10d} "
              f"{100 * f['coverage']:8.1f}%")
        print(f"{'':>10} {'OpenCV PSP':<10} {c['sets_per_second']:8.1f} {c['ms_per_set_mean']:8.2f} "
              f"{c['phase_rms_rad']:10.4f} {c['wrapped_phase_rms_rad']:12.4f} "
              f"{100 * c['fringe_order_error_fraction']:9.1f}% {100 * c['coverage']:8.1f}%")
        stages = ", ".join(f"{k} {v:.2f}" for k, v in f["stages_ms"].items())
        print(f"{'':>10} facetrack stages (ms, mean): {stages}")
        print(f"{'':>10} facetrack ms/set: mean {f['ms_per_set_mean']:.2f}, median {f['ms_per_set_median']:.2f}, "
              f"best {f['ms_per_set_best']:.2f} (the median and best show how much other load on the CPU cost)")
        print(f"{'':>10} OpenCV convention: sign {c['sign']:+d}, offset {c['offset_rad']:+.3f} rad, "
              f"global fringe offset {c['global_fringe_offset']} (removed before its errors)")
    first = results[sizes[0]]
    summary = {
        "size": f"{sizes[0][0]}x{sizes[0][1]}",
        "cores": 1,
        "sets_per_second": round(first["facetrack"]["sets_per_second"], 2),
        "opencv_sets_per_second": round(first["opencv"]["sets_per_second"], 2),
        "speedup_vs_opencv": round(first["facetrack"]["sets_per_second"] / first["opencv"]["sets_per_second"], 2),
        "ms_per_set_mean": round(first["facetrack"]["ms_per_set_mean"], 3),
        "ms_per_set_median": round(first["facetrack"]["ms_per_set_median"], 3),
        "ms_per_set_best": round(first["facetrack"]["ms_per_set_best"], 3),
        "phase_rms_rad": round(first["facetrack"]["phase_rms_rad"], 5),
        "opencv_phase_rms_rad": round(first["opencv"]["phase_rms_rad"], 5),
        "wrapped_phase_rms_rad": round(first["facetrack"]["wrapped_phase_rms_rad"], 5),
        "opencv_wrapped_phase_rms_rad": round(first["opencv"]["wrapped_phase_rms_rad"], 5),
        "fringe_order_errors": first["facetrack"]["fringe_order_errors"],
        "coverage": round(first["facetrack"]["coverage"], 4),
        "stages_ms": {k: round(v, 3) for k, v in first["facetrack"]["stages_ms"].items()},
        "by_size": {f"{w}x{h}": {
            "sets_per_second": round(r["facetrack"]["sets_per_second"], 2),
            "ms_per_set_median": round(r["facetrack"]["ms_per_set_median"], 3),
            "opencv_sets_per_second": round(r["opencv"]["sets_per_second"], 2),
            "phase_rms_rad": round(r["facetrack"]["phase_rms_rad"], 5),
            "opencv_phase_rms_rad": round(r["opencv"]["phase_rms_rad"], 5),
        } for (w, h), r in results.items()},
    }
    print(json.dumps(summary))
    return summary
