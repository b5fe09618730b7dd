"""``rig bench pipeline``: the live path's frame rate, latency, drops and stream throughput.

What it measures, in order:

1. **Recording write rate** against the raw rate of 640x480 frames at 120 Hz
   (:func:`rig.record.bench.record_benchmark`).
2. **Stream throughput alone**: scan-sized messages (640x480: xyz float32,
   texture, quality: 6.1 MB each) from a :class:`rig.stream.ScanServer` to a
   consumer process that acks each at once (credit window 2), in MB/s.
3. **The pipeline at 40 3D frames per second.** The simulated rig renders a
   synthetic smile through its device interface (projector, triggered camera),
   recorded to a file. Rendering a camera frame takes much longer than a camera
   period, so it can't run at 120 Hz: the frames are rendered first, on the simulated
   clock, with their 120 Hz timestamps, and then played into the pipeline at
   that recorded timing (8.33 ms per camera frame: 40 sets/s). From there on it
   is the live path: capture thread -> set assembler -> decoder -> lossless
   stream -> tracking worker process -> results, with latency measured from a
   set's newest camera frame reaching the host to its tracked mesh reaching the
   service. When the tracker is slower than 40 fps the lossless path lags
   (latency grows with the session) and never drops: ``dropped_lossless`` is
   the scans sent that got no result.
4. **The work on the path per 3D frame** (decode + one scan through the stream
   + tracking, no queueing): ``work_ms_per_frame``, the latency a tracker that
   kept up would give. ``--unloaded-sets N`` also runs a session of N sets
   played at ``--unloaded-speed`` times the recorded rate and reports its
   latency over the second half of the frames (``latency_unloaded_*``); on
   a loaded machine the tracker may not keep up even then.

The last line printed is a JSON object with ``fps`` (tracked 3D frames/s),
``capture_fps`` (3D frames/s the capture delivered), ``decode_fps_capacity``
(1 / mean decode time), ``latency_p50_ms``, ``latency_p99_ms``,
``dropped_lossless``, ``stream_mb_per_s`` (alone), ``scan_mb_total``,
``work_ms_per_frame``, ``track_ms_median``, ``record_mb_per_s``,
``raw_mb_per_s``, ``record_ratio``, and what the run was.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["render_recording", "stream_benchmark", "pipeline_benchmark", "add_parser", "add_arguments",
           "bench_command", "main"]


def render_recording(path, n_sets: int, subject: dict | None = None, seed: int = 0, log=print) -> dict:
    """Render ``n_sets`` phase-shift sets of a simulated subject into a recording (simulated clock).

    Returns
    -------
    dict: frames, seconds (wall time of the rendering), subject (the completed description)
    """
    from rig.capture import CaptureLoop
    from rig.devices import CameraSettings, PatternSequence
    from rig.hardware.factory import open_devices
    from rig.patterns import PatternSpec
    from rig.pipeline.simulated import SimulatedSubject
    from rig.record import Recorder

    scene = SimulatedSubject(subject).scene
    rig = open_devices(None, scene=scene, rng=seed).simulated_rig
    spec = PatternSpec()
    sequence = PatternSequence(exposure_us=8333, period_us=8333)
    camera = CameraSettings(exposure_us=8000.0)
    settings = {"source": "simulated", "subject": scene.description, "seed": seed,
                "pattern_sequence": sequence.model_dump(mode="json"), "camera_settings": camera.model_dump(mode="json"),
                "devices": {"projector": "SimProjector", "camera": "SimCamera"}, "assembler_mode": "set"}
    t0 = time.perf_counter()
    n_frames = n_sets * spec.n_patterns
    loop = CaptureLoop(rig.projector, rig.camera, None, sequence, camera, spec)
    with Recorder(path, rig.calibration, spec, settings) as rec:
        loop.start()
        try:
            for k, frame in enumerate(loop.frames(n_frames)):
                rec.write(frame)
                if (k + 1) % 30 == 0:
                    log(f"  rendered {k + 1}/{n_frames} camera frames")
        finally:
            loop.stop()
    return {"frames": n_frames, "seconds": time.perf_counter() - t0, "subject": scene.description}


def _consume(endpoint: str, n: int) -> int:
    import zmq

    from rig.stream import ScanClient

    context = zmq.Context()
    with ScanClient(context, endpoint, window=2) as client:
        got = 0
        while got < n:
            msg = client.recv(30.0)
            if msg is None:
                return 1
            if msg.kind == "scan":
                got += 1
                client.ack(msg.seq)
    context.term()
    return 0


def stream_benchmark(n_messages: int = 60, shape=(480, 640)) -> dict:
    """Scan-sized messages through the lossless channel to another process; MB/s and messages/s."""
    import zmq

    from rig.stream import ScanServer

    h, w = shape
    rng = np.random.default_rng(0)
    arrays = {"xyz": rng.normal(800, 20, (h, w, 3)).astype(np.float32),
              "texture": rng.uniform(0, 255, (h, w)).astype(np.float32),
              "quality": rng.uniform(0, 90, (h, w)).astype(np.float32)}
    nbytes = sum(a.nbytes for a in arrays.values())
    context = zmq.Context()
    with ScanServer(context) as server:
        peer = subprocess.Popen([sys.executable, "-m", "rig.pipeline.bench", "consume", server.endpoint,
                                 str(n_messages + 1)])
        try:
            server.send_scan({"set_index": 0, "host_time": time.time(), "ok": True}, arrays, timeout_s=60)
            server.drain(timeout_s=60)  # the consumer is up
            t0 = time.perf_counter()
            for k in range(n_messages):
                server.send_scan({"set_index": k + 1, "host_time": time.time(), "ok": True}, arrays, timeout_s=60)
            server.drain(timeout_s=60)
            dt = time.perf_counter() - t0
            peer.wait(timeout=30)
        finally:
            if peer.poll() is None:
                peer.kill()
            peer.wait(timeout=10)
    context.term()
    return {"stream_mb_per_s": n_messages * nbytes / dt / 1e6, "stream_messages_per_s": n_messages / dt,
            "message_mb": nbytes / 1e6}


def _session(recording: str, speed: float, results: str, timeout_s: float) -> dict:
    from rig.pipeline import Pipeline

    p = Pipeline(recording, realtime=True, speed=speed, results_path=results)
    p.start()
    if not p.wait(timeout_s):
        p.stop()
        p.wait(60)
    s = p.status()
    r = p.results() if s.state == "finished" else None
    return {"status": s, "results": r}


def pipeline_benchmark(n_sets: int = 40, unloaded_sets: int = 0, unloaded_speed: float = 0.05, seed: int = 0,
                       directory=None, log=print) -> dict:
    """Run the whole benchmark (see the module docstring); returns the figures."""
    out = {"target_fps": 40.0, "n_sets": n_sets}
    try:
        from rig.record.bench import record_benchmark

        rb = record_benchmark(n_frames=240)
        out.update(record_mb_per_s=rb.write_mb_per_s, raw_mb_per_s=rb.raw_mb_per_s, record_ratio=rb.ratio)
        log(f"recording: {rb.write_mb_per_s:.0f} MB/s written, raw rate {rb.raw_mb_per_s:.1f} MB/s "
            f"(x{rb.ratio:.1f})")
    except ImportError as exc:
        out.update(record_mb_per_s=None, raw_mb_per_s=None, record_ratio=None, record_error=str(exc))
    st = stream_benchmark()
    out.update(st)
    log(f"stream alone: {st['stream_mb_per_s']:.0f} MB/s ({st['stream_messages_per_s']:.0f} scans/s of "
        f"{st['message_mb']:.1f} MB)")
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        rec = str(Path(tmp) / "bench_recording.h5")
        subject = {"kind": "smile", "n_frames": max(60, n_sets + 2), "period_frames": 40, "seed": seed}
        log(f"rendering {n_sets} sets ({3 * n_sets} camera frames) of a synthetic smile on the simulated clock...")
        made = render_recording(rec, n_sets, subject, seed, log=lambda m: None)
        out["render_s_per_frame"] = made["seconds"] / made["frames"]
        log(f"  {1e3 * out['render_s_per_frame']:.0f} ms per camera frame to render (not real time)")
        log(f"pipeline at 40 3D frames/s (120 Hz camera timing), {n_sets} sets...")
        loaded = _session(rec, 1.0, str(Path(tmp) / "loaded.h5"), timeout_s=60 + 2.0 * n_sets)
        s = loaded["status"]
        if s.state != "finished":
            raise RuntimeError(f"the pipeline session failed: {s.error}")
        tracked = loaded["results"]
        out.update(fps=s.fps, capture_fps=s.capture_fps / 3.0,
                   decode_ms=s.decode_ms_mean,
                   decode_fps_capacity=1e3 / s.decode_ms_mean if s.decode_ms_mean else None,
                   latency_p50_ms=s.latency_ms.p50, latency_p99_ms=s.latency_ms.p99,
                   dropped_lossless=s.drops.lossless, dropped_capture=s.drops.capture_dropped,
                   tracked_frames=int(len(tracked.frame_index)), failed_frames=int(tracked.failed.sum()),
                   residual_rms_mm_median=float(np.nanmedian(tracked.residual_rms_mm)),
                   scan_mb_total=s.scan_mb,
                   track_ms_median=float(np.nanmedian(tracked.track_ms[1:])) if len(tracked.track_ms) > 1 else None)
        log(f"  captured {out['capture_fps']:.1f} 3D frames/s, decoder capacity {out['decode_fps_capacity']:.0f}/s "
            f"({out['decode_ms']:.0f} ms), tracked {out['fps']:.1f} 3D frames/s "
            f"({out['track_ms_median']:.0f} ms/frame in the worker)")
        out["work_ms_per_frame"] = (out["decode_ms"] or 0.0) + (out["track_ms_median"] or 0.0) + 1e3 * st["message_mb"] / st["stream_mb_per_s"]
        log(f"  work on the path per 3D frame (decode + stream + track, no queueing): {out['work_ms_per_frame']:.0f} ms")
        log(f"  latency p50 {out['latency_p50_ms']:.0f} ms, p99 {out['latency_p99_ms']:.0f} ms (queueing: the "
            f"tracker is slower than 40 fps); lossless drops {out['dropped_lossless']}")
        if unloaded_sets > 0:
            rec2 = str(Path(tmp) / "bench_unloaded.h5")
            render_recording(rec2, unloaded_sets, subject, seed + 1, log=lambda m: None)
            log(f"pipeline unloaded ({unloaded_sets} sets at {40 * unloaded_speed:g} 3D frames/s)...")
            un = _session(rec2, unloaded_speed, str(Path(tmp) / "unloaded.h5"), timeout_s=60 + 60 * unloaded_sets)
            us = un["status"]
            # after the first frame (the tracker's initialization, ~2 s) and the queue it leaves behind
            lat = un["results"].latency_ms[len(un["results"].latency_ms) // 2:] if un["results"] is not None else np.array([])
            if us.state != "finished":
                raise RuntimeError(f"the slow pipeline session failed: {us.error}")
            out.update(latency_unloaded_p50_ms=float(np.percentile(lat, 50)) if len(lat) else None,
                       latency_unloaded_p99_ms=float(np.percentile(lat, 99)) if len(lat) else None,
                       unloaded_fps=40 * unloaded_speed, dropped_lossless_unloaded=us.drops.lossless)
            log(f"  latency without a queue (second half of the frames): p50 {out['latency_unloaded_p50_ms']:.0f} ms, "
                f"p99 {out['latency_unloaded_p99_ms']:.0f} ms")
    return out


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``pipeline`` to a subparsers object (``rig bench pipeline``)."""
    p = subparsers.add_parser("pipeline", help="live pipeline: 3D frame rate, latency, drops, stream MB/s; last line JSON")
    add_arguments(p)
    p.set_defaults(func=bench_command)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sets", type=int, default=40, help="3D frames in the 40 fps session (3 camera frames each)")
    p.add_argument("--unloaded-sets", type=int, default=0, help="3D frames of a slow session (0: none)")
    p.add_argument("--unloaded-speed", type=float, default=0.05, help="replay speed of the slow session")
    p.add_argument("--seed", type=int, default=0)


def bench_command(args) -> int:
    """The handler of ``rig bench pipeline`` (prints the progress, then the figures as JSON)."""
    figures = pipeline_benchmark(n_sets=args.sets, unloaded_sets=args.unloaded_sets,
                                 unloaded_speed=args.unloaded_speed, seed=args.seed)
    print(json.dumps(figures))
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["consume"]:
        return _consume(argv[1], int(argv[2]))
    parser = argparse.ArgumentParser(prog="rig bench pipeline", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return bench_command(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
