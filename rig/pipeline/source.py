"""The decoder process: frames in (live rig or a recording), scans out on the lossless channel.

One OS process (started by :class:`rig.pipeline.Pipeline` with the ``spawn``
method) runs:

* a **capture thread**: reads camera frames (the simulated rig through its
  device interface, the devices of a rig configuration (:mod:`rig.pipeline.hardware`),
  or a recording's frames), writes each one to the
  :class:`Recorder` first (live sessions with a recording path), then puts
  it on the backlog. Nothing downstream can block it, so a slow tracker never
  costs the recording a frame. Only when the backlog holds ``max_backlog``
  frames (the tracker is far behind) does it wait; a live camera then drops
  triggers, which the set assembler counts (``capture.dropped``).
* the **decode loop** (main thread): frames from the backlog -> set assembler
  (grouping by trigger index) -> :class:`rig.decode.Decoder` -> a ``scan``
  message on the lossless :class:`rig.stream.ScanServer` (waits for the
  worker's credit: backpressure) and a ``preview`` on the lossy publisher.
  The first scan with a point cloud carries the first frame's landmarks (given,
  or from the simulated subject's truth, keeping those that lie on the scan);
  scans before it are skipped and counted (the tracker can't use them).
* a heartbeat thread reporting the counters to the service.

At the end (the source ran out, or ``stop`` was set) it finishes what was
captured (``drain``) or not (``abandoned`` counts the scans left), waits for the
worker's acks, tells the worker to stop, and reports ``done``.
"""

from __future__ import annotations

import os
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SourceConfig", "run_source"]


@dataclass
class SourceConfig:
    """What the decoder process does (plain data: it crosses the process boundary).

    Attributes
    ----------
    events : str, the service's event endpoint
    preview : str, the service's preview endpoint
    mode : "live" (the simulated rig), "hardware" (the devices of ``rig_config``) or "replay" (a recording)
    subject : dict, live: the simulated subject (:func:`rig.sim.sequence.subject_scene`)
    n_sets : int, live: 3D frames to capture (None: until stopped)
    clock : "simulated" (as fast as rendering goes) or "realtime" (paced at the projector's period)
    seed : int, the simulated sensor's noise
    recording_path : str or None, live: record the raw frames here
    replay_path : str, replay: the recording
    rig_config : str, hardware: the rig configuration (:mod:`rig.config`)
    realtime : bool, replay at the recorded timing (else as fast as possible)
    speed : float, replay speed of the realtime mode (2: twice as fast)
    assembler_mode : "set" or "sliding"
    landmarks : dict iBUG number -> [x, y, z] mm, or "scene" (the simulated subject's truth)
    period_us, exposure_us : projector period and camera exposure, µs
    preview_every : int, publish a preview of every n-th scan
    max_backlog : int, frames the capture may run ahead of the decoder
    heartbeat_s : float, s
    drain : bool, at stop, decode and track what was captured (else leave it, counted)
    worker_wait_s : float, s, how long to wait for the tracking worker before capturing
    track : bool, stream scans to a tracking worker; False: record (and preview) only, no worker
    """

    events: str
    preview: str
    mode: str = "live"
    subject: dict = field(default_factory=dict)
    n_sets: int | None = 10
    clock: str = "simulated"
    seed: int = 0
    recording_path: str | None = None
    replay_path: str | None = None
    rig_config: str | None = None
    realtime: bool = False
    speed: float = 1.0
    assembler_mode: str = "set"
    landmarks: object = "scene"
    period_us: int = 8333
    exposure_us: float = 8000.0
    preview_every: int = 1
    max_backlog: int = 3000
    heartbeat_s: float = 0.5
    drain: bool = True
    worker_wait_s: float = 120.0
    track: bool = True


class _Capture(threading.Thread):
    """Frames -> recorder -> backlog."""

    def __init__(self, frames, recorder, backlog: deque, max_backlog: int, stop: threading.Event, stats: dict):
        super().__init__(name="capture", daemon=True)
        self.frames, self.recorder, self.backlog = frames, recorder, backlog
        self.max_backlog, self.stop_event, self.stats = max_backlog, stop, stats
        self.error: str | None = None
        self.done = threading.Event()

    def run(self) -> None:
        try:
            for frame in self.frames:
                host_time = time.time()
                if self.recorder is not None:
                    self.recorder.write(frame, host_time=host_time)
                    self.stats["recorded"] += 1
                self.stats["captured"] += 1
                while len(self.backlog) >= self.max_backlog and not self.stop_event.is_set():
                    self.stats["capture_waits"] += 1
                    time.sleep(0.005)
                self.backlog.append((frame, host_time))
                if self.stop_event.is_set():
                    break
        except Exception as exc:  # reported to the service, not swallowed: the session fails with it
            self.error = f"capture: {type(exc).__name__}: {exc}"
        finally:
            close = getattr(self.frames, "close", None)
            if close is not None:  # a generator over devices stops and closes them now, not when collected
                try:
                    close()
                except Exception as exc:  # the devices failed to stop: reported, the recording still closes
                    self.error = self.error or f"capture: stopping the devices: {type(exc).__name__}: {exc}"
            if self.recorder is not None:
                self.recorder.close()
            self.done.set()


def _live_frames(rig, spec, config: SourceConfig, stop: threading.Event):
    """Camera frames of the simulated rig through the device interface (:class:`rig.capture.CaptureLoop`)."""
    from rig.capture import CaptureLoop, frames_for_sets
    from rig.devices import CameraSettings, PatternSequence, TriggerMode
    from rig.patterns import fringe_patterns

    sequence = PatternSequence(exposure_us=int(config.period_us), period_us=int(config.period_us))
    settings = CameraSettings(exposure_us=float(config.exposure_us), trigger_mode=TriggerMode.external)
    total = frames_for_sets(config.n_sets, spec.n_patterns, config.assembler_mode)
    loop = CaptureLoop(rig.projector, rig.camera, fringe_patterns(spec), sequence, settings, spec,
                       mode=config.assembler_mode)
    loop.start()  # connects the devices, arms the camera, then starts the projector
    try:
        yield from loop.frames(total, stop)
    finally:
        loop.stop()


def _preview_image(texture: np.ndarray, step: int = 2) -> np.ndarray:
    """(H/step, W/step) uint8: the fringe-free texture, subsampled, clipped to 0..255 DN."""
    t = np.nan_to_num(np.asarray(texture, dtype=np.float32)[::step, ::step], nan=0.0)
    return np.clip(t, 0, 255).astype(np.uint8)


def run_source(config: SourceConfig, stop_event, parent_pid: int | None = None) -> None:
    """The decoder process's main function.

    Parameters
    ----------
    config : SourceConfig
    stop_event : an Event (``is_set()``); set to stop capturing (the command sets it on SIGTERM)
    parent_pid : int or None; the process stops capturing when this process is gone
    """
    import zmq

    from rig.stream import ChannelClosed, EventSender, HeartbeatThread, PreviewPublisher, ScanServer, process_alive

    context = zmq.Context()
    stats = {"captured": 0, "recorded": 0, "capture_waits": 0, "sets": 0, "decoded": 0, "decode_failed": 0,
             "decode_ms": 0.0, "sent": 0, "resent": 0, "acked": 0, "unacked": 0, "backlog": 0,
             "skipped_before_init": 0, "abandoned": 0, "preview_published": 0, "preview_dropped": 0,
             "malformed": 0, "dropped": 0, "duplicated": 0, "out_of_order": 0, "incomplete_sets": 0,
             "capture_started": 0.0, "last_capture": 0.0}
    events = EventSender(context, config.events, timeout_s=30.0)
    server = ScanServer(context, heartbeat_s=config.heartbeat_s)
    preview = PreviewPublisher(context, config.preview)
    beat = HeartbeatThread(context, config.events, "decoder", config.heartbeat_s, stats=lambda: stats).start()
    local_stop = threading.Event()
    capture = None
    hardware = None
    try:
        events.send("control", {"command": "ready", "scans": server.endpoint, "pid": os.getpid()})
        from rig.decode import Decoder
        from rig.patterns import PatternSpec

        from rig.capture import SetAssembler
        from rig.record import Recorder, Recording
        from rig.record.replay import replay_frames

        scene = None
        settings = {}
        if config.mode == "live":
            from rig.sim.sequence import subject_scene
            from rig.sim.clock import RealTimeClock, SimulatedClock
            from rig.sim.devices import SimulatedRig

            scene = subject_scene(config.subject)
            clock = RealTimeClock() if config.clock == "realtime" else SimulatedClock()
            rig = SimulatedRig(scene, clock=clock, rng=config.seed)
            calibration = rig.calibration
            spec = PatternSpec()
            settings = {"source": "simulated", "subject": scene.description, "seed": config.seed,
                        "pattern_sequence": {"exposure_us": int(config.period_us), "period_us": int(config.period_us)},
                        "camera_settings": {"exposure_us": float(config.exposure_us), "trigger_mode": "external"},
                        "devices": {"projector": "SimProjector", "camera": "SimCamera"},
                        "assembler_mode": config.assembler_mode}
            recorder = None
            if config.recording_path:
                recorder = Recorder(config.recording_path, calibration, spec, settings)
            frames = _live_frames(rig, spec, config, local_stop)
        elif config.mode == "hardware":
            from rig.pipeline.hardware import open_rig, rig_frames

            hardware = open_rig(config.rig_config, subject=config.subject, clock=config.clock, seed=config.seed)
            calibration, spec, scene = hardware.calibration, hardware.spec, hardware.scene
            settings = {**hardware.settings, "assembler_mode": config.assembler_mode}
            recorder = None
            if config.recording_path:
                recorder = Recorder(config.recording_path, calibration, spec, settings)
            frames = rig_frames(hardware, config.n_sets, config.assembler_mode, local_stop)
        elif config.mode == "replay":
            recording = Recording.open(config.replay_path)
            calibration, spec, settings = recording.calibration, recording.spec, dict(recording.settings)
            if config.landmarks == "scene" and settings.get("subject"):
                from rig.sim.sequence import subject_scene

                scene = subject_scene(settings["subject"])
            recorder = None
            frames = (replay_frames(recording, realtime=True, speed=config.speed) if config.realtime
                      else replay_frames(recording))
        else:
            raise ValueError(f"mode: expected 'live', 'hardware' or 'replay', got {config.mode!r}")
        exposure_s = float(settings.get("camera_settings", {}).get("exposure_us", config.exposure_us)) * 1e-6
        decoder = Decoder(calibration, spec)
        assembler = SetAssembler(spec.n_patterns, spec.shifts, mode=config.assembler_mode)
        landmarks = None if config.landmarks == "scene" else config.landmarks
        if landmarks is None and scene is None and config.track:
            raise ValueError("landmarks: 'scene' needs a simulated subject (live, or a recording of one); "
                             "give the first frame's landmarks")
        # capture starts once a tracking worker is there (a session starts ready to track)
        deadline = time.monotonic() + config.worker_wait_s
        while (config.track and not server.worker_connected and time.monotonic() < deadline
               and not stop_event.is_set()):
            server.poll(0.05)
            if not process_alive(parent_pid):
                raise RuntimeError("the service process is gone")
        if stop_event.is_set():
            frames = iter(())  # stopped before the capture began: nothing to capture
            if recorder is not None:
                recorder.close()
                recorder = None
        elif config.track and not server.worker_connected:
            raise RuntimeError(f"no tracking worker connected within {config.worker_wait_s} s")
        backlog: deque = deque()
        stats["capture_started"] = time.time()
        stats["scan_bytes"] = 0
        capture = _Capture(frames, recorder, backlog, config.max_backlog, local_stop, stats)
        capture.start()
        state = {"initialized": False, "n_scans": 0}

        def decode(ps):
            t0 = time.perf_counter()
            scan = decoder.decode(ps.images)
            decode_ms = 1e3 * (time.perf_counter() - t0)
            stats["decoded"] += 1
            stats["decode_ms"] += decode_ms
            stats["decode_failed"] += int(not scan.status.ok)
            return scan, decode_ms

        def handle(ps, host_time: float) -> None:
            stats["sets"] += 1
            if not config.track:
                stats["untracked"] = stats.get("untracked", 0) + 1
                if stats["sets"] % max(1, config.preview_every):
                    return  # recording only: decode just what the preview shows
                scan, _ = decode(ps)
                preview.publish({"set_index": int(ps.index), "host_time": host_time,
                                 "n_points": int(scan.status.n_points)},
                                {"texture": _preview_image(scan.texture),
                                 "points": np.ascontiguousarray(scan.xyz[::8, ::8])})
                stats.update(preview_published=preview.stats["published"], preview_dropped=preview.stats["dropped"])
                return
            scan, decode_ms = decode(ps)
            set_time = float(np.mean(ps.timestamps)) + exposure_s / 2
            meta = {"set_index": int(ps.index), "set_time": set_time, "host_time": host_time,
                    "trigger_indices": [int(i) for i in ps.trigger_indices],
                    "timestamps": [float(t) for t in ps.timestamps], "ok": bool(scan.status.ok),
                    "n_points": int(scan.status.n_points), "decode_ms": decode_ms}
            init = False
            if not state["initialized"]:
                lm = landmarks
                if lm is None and scan.status.ok:
                    from rig.sim.subject import landmarks_on_scan

                    lm = landmarks_on_scan(scene.landmarks_at(set_time), scan.xyz)
                if not scan.status.ok or not lm or len(lm) < 6:
                    stats["skipped_before_init"] += 1
                    return
                meta["landmarks"] = {str(k): [float(c) for c in v] for k, v in lm.items()}
                init = state["initialized"] = True
            arrays = {"xyz": scan.xyz, "texture": scan.texture, "quality": scan.quality}  # xyz: NaN where invalid
            try:
                server.send_scan(meta, arrays, init=init, stop=stop_event if not config.drain else None)
            except ChannelClosed:
                stats["abandoned"] += 1
                return
            state["n_scans"] += 1
            stats["scan_bytes"] += sum(a.nbytes for a in arrays.values())
            if state["n_scans"] % max(1, config.preview_every) == 0:
                preview.publish({"set_index": int(ps.index), "host_time": host_time,
                                 "n_points": int(scan.status.n_points)},
                                {"texture": _preview_image(scan.texture),
                                 "points": np.ascontiguousarray(scan.xyz[::8, ::8])})
            stats.update(unacked=server.unacked, preview_published=preview.stats["published"],
                         preview_dropped=preview.stats["dropped"],
                         **{k: server.stats[k] for k in ("sent", "resent", "acked")})

        orphaned = False
        host_time = time.time()
        while True:
            if not local_stop.is_set() and stop_event.is_set():
                local_stop.set()
            if not process_alive(parent_pid):
                local_stop.set()
                orphaned = True
                break
            if not backlog:
                if capture.done.is_set() and not backlog:
                    break
                server.poll(0.005)
                stats.update(unacked=server.unacked, **{k: server.stats[k] for k in ("sent", "resent", "acked")})
                continue
            if local_stop.is_set() and not config.drain:
                stats["abandoned"] += len(backlog)
                backlog.clear()
                continue
            frame, host_time = backlog.popleft()
            stats["backlog"] = len(backlog)
            stats["last_capture"] = host_time
            for ps in assembler.push(frame):
                handle(ps, host_time)
            stats.update({k: int(v) for k, v in _assembler_stats(assembler).items() if k in stats})
        if not orphaned and hasattr(assembler, "finish"):
            for ps in assembler.finish():
                handle(ps, host_time)
            stats.update({k: int(v) for k, v in _assembler_stats(assembler).items() if k in stats})
        if orphaned:
            raise RuntimeError("the service process is gone")
        if capture.error:
            raise RuntimeError(capture.error)
        if hardware is not None:
            stats["hardware"] = hardware.report()
        drained = server.drain(stop=None if config.drain else stop_event)
        stats.update(unacked=server.unacked, malformed=server.stats["malformed"],
                     **{k: server.stats[k] for k in ("sent", "resent", "acked")})
        server.send_control("stop")
        events.send("control", {"command": "done", "drained": drained, "stats": dict(stats)})
    except Exception as exc:  # the service must learn why the session failed; then the process ends
        local_stop.set()
        try:
            events.send("control", {"command": "error", "error": f"{type(exc).__name__}: {exc}",
                                    "traceback": traceback.format_exc()[-4000:], "stats": dict(stats)})
        except ChannelClosed:
            pass
        raise
    finally:
        local_stop.set()
        if capture is not None:
            capture.join(timeout=10.0)
        beat.stop()
        for s in (preview, server, events):
            s.close()
        context.term()



def main(argv=None) -> int:
    """``python -m rig.pipeline.source CONFIG_JSON``: run the decoder process (SIGTERM stops the capture)."""
    import json
    import signal
    import sys

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m rig.pipeline.source CONFIG_JSON", file=sys.stderr)
        return 2
    config = SourceConfig(**json.loads(args[0]))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    try:
        run_source(config, stop, parent_pid=os.getppid())
    except Exception:  # already reported to the service by run_source
        return 1
    return 0


def _assembler_stats(assembler) -> dict:
    st = getattr(assembler, "stats", {})
    if hasattr(st, "as_dict"):
        st = st.as_dict()
    return dict(st)


if __name__ == "__main__":
    import sys

    sys.exit(main())
