"""The decoder process's hardware source: the devices of a rig configuration through the capture loop.

:func:`open_rig` reads a rig configuration (:func:`rig.config.load_rig_config`),
loads its calibration and pattern specification, and makes its devices
(:func:`rig.hardware.factory.open_devices`); :func:`rig_frames` runs a
:class:`rig.capture.CaptureLoop` over them with the configuration's pattern
sequence, camera settings and trigger wiring, and yields the camera frames to
the same Recorder -> SetAssembler -> Decoder -> stream path as the simulated
source (:mod:`rig.pipeline.source`).

The backends are the configuration's:

- a real rig (``projector.transport: usb``): the projector runs on its own
  timer and its TRIG_OUT_1 triggers the camera (``trigger.mode: hardware``),
  or the projector is a display and the camera is synchronized in software;
- a dry run (``projector.transport: emulated``): the DLPC350 driver talks to
  the emulated controller over the fake HID transport; it has no timer and no
  cable, so each camera frame pulses TRIG_IN_1 (the controller shows the next
  pattern of its LUT) and then triggers the camera in software. With
  ``camera.device_class: BaslerCamEmu`` the camera is pylon's emulator
  replaying ``camera.emulator_images`` in name order;
- the simulated backends: the simulated rig with the session's subject and the
  configuration's calibration.

The patterns the emulated controller showed (its LUT indices, in order) are
reported in the decoder's final statistics (``projector_shown``), and so are
the projector's outages: a projector that stopped answering and was brought
back by the capture loop (``projector_outages``, ``projector_outage_frames``:
the frames lost, gaps in the trigger indices of the recording).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

__all__ = ["HardwareRig", "open_rig", "rig_frames", "MAX_SHOWN_REPORTED"]

#: at most this many shown patterns of the emulated projector are reported (the first ones)
MAX_SHOWN_REPORTED = 100_000


@dataclass
class HardwareRig:
    """What the decoder process captures from.

    Attributes
    ----------
    config : rig.config.RigConfig
    path : str, the configuration file
    calibration : rig.calibration.Calibration, the configuration's
    spec : rig.patterns.PatternSpec, the configuration's
    devices : rig.hardware.factory.RigDevices
    subject : rig.pipeline.simulated.SimulatedSubject, the simulated subject (simulated backends) or None
    settings : dict, JSON-ready, for the recording's ``rig_settings``
    """

    config: object
    path: str
    calibration: object
    spec: object
    devices: object
    subject: object
    settings: dict
    loop: object = None  #: the rig.capture.CaptureLoop of the last rig_frames, for report()

    @property
    def simulated(self) -> bool:
        return self.subject is not None

    def report(self) -> dict:
        """JSON-ready figures of the devices after the capture (the emulated projector's shown patterns)."""
        out: dict = {"projector": type(self.devices.projector).__name__, "camera": type(self.devices.camera).__name__}
        emulated = self.devices.emulated_projector
        if emulated is not None:
            shown = list(emulated.shown)
            out["projector_shown_count"] = len(shown)
            out["projector_shown"] = [int(s.lut_index) for s in shown[:MAX_SHOWN_REPORTED]]
        lost = getattr(self.devices.camera, "lost_frames", None)
        if lost is not None:
            out["camera_lost_frames"] = int(lost)
        if self.loop is not None:
            out["projector_outages"] = [{"after_index": o.after_index, "lost_frames": o.lost_frames,
                                         "seconds": round(o.seconds, 3), "cause": o.cause} for o in self.loop.outages]
            out["projector_outage_frames"] = int(self.loop.outage_frames)
        return out


def open_rig(path: str | Path, *, subject: dict | None = None, clock: str = "simulated", seed: int = 0) -> HardwareRig:
    """The rig of the configuration at ``path``, its devices made but not connected.

    Parameters
    ----------
    path : the rig configuration (YAML/JSON)
    subject : dict, the simulated subject's description (:class:`rig.pipeline.simulated.SimulatedSubject`),
        simulated backends only
    clock : "simulated" or "realtime", simulated backends only
    seed : int, simulated sensor noise

    Raises
    ------
    rig.config.RigConfigError
        The configuration is invalid or names a missing file (the message names the field).
    """
    from rig.calibration import load_calibration
    from rig.config import CameraBackend, load_rig_config
    from rig.hardware.factory import open_devices
    from rig.patterns import fringe_patterns, load_spec

    config = load_rig_config(path)
    calibration = load_calibration(config.calibration)
    spec = load_spec(config.patterns)
    scene = rig = truth = None
    if config.camera.backend is CameraBackend.simulated:
        from rig.pipeline.simulated import SimulatedSubject

        truth = SimulatedSubject(subject)
        scene = truth.scene
    devices = open_devices(config, scene=scene, calibration=calibration, clock=clock, rng=seed,
                           patterns=fringe_patterns(spec))
    sequence, camera_settings = config.pattern_sequence(), config.camera_settings()
    settings = {
        "source": "simulated" if scene is not None else "hardware",
        "rig_config": str(Path(path).resolve()),
        "rig": config.model_dump(mode="json"),
        "pattern_sequence": sequence.model_dump(mode="json"),
        "camera_settings": camera_settings.model_dump(mode="json"),
        "devices": {"projector": type(devices.projector).__name__, "camera": type(devices.camera).__name__,
                    "projector_transport": config.projector.transport.value,
                    "camera_device_class": config.camera.device_class},
    }
    if scene is not None:
        settings.update(subject=scene.description, seed=int(seed))
    return HardwareRig(config=config, path=str(path), calibration=calibration, spec=spec, devices=devices,
                       subject=truth, settings=settings)


def rig_frames(rig: HardwareRig, n_sets: int | None, assembler_mode: str, stop, *,
               projector_check_s: float | None = None) -> Iterator:
    """Camera frames (:class:`rig.devices.Frame`) of ``n_sets`` 3D frames (None: until ``stop`` is set).

    The capture loop connects the devices, configures the projector's sequence and the camera's trigger
    from the configuration, arms the camera, starts the projector; it stops and closes them at the end.
    A projector that stops answering is brought back and the capture goes on (``rig.report()`` lists
    the outages); ``projector_check_s`` is the capture loop's (:class:`rig.capture.CaptureLoop`).

    Raises
    ------
    ValueError
        The camera's images are not the size the calibration is for (``camera.size``).
    rig.devices.ProjectorLost
        The projector stopped answering and did not come back (the message says what to do).
    """
    from rig.capture import CaptureLoop, frames_for_sets
    from rig.patterns import fringe_patterns

    config, spec = rig.config, rig.spec
    total = frames_for_sets(n_sets, spec.n_patterns, assembler_mode)
    loop = CaptureLoop(rig.devices.projector, rig.devices.camera, fringe_patterns(spec), config.pattern_sequence(),
                       config.camera_settings(), spec, mode=assembler_mode,
                       read_timeout_s=config.camera.frame_timeout_s, projector_check_s=projector_check_s)
    rig.loop = loop
    loop.start()
    try:
        size = tuple(int(v) for v in rig.devices.camera.size)
        expected = tuple(int(v) for v in rig.calibration.camera_size)
        if size != expected:
            raise ValueError(f"camera.size: the camera gives {size[0]}x{size[1]} images, the calibration "
                             f"{config.calibration} is for {expected[0]}x{expected[1]}; set camera.size or "
                             "recalibrate")
        yield from loop.frames(total, stop)
    finally:
        loop.stop()
