"""The one place where a rig configuration becomes a projector and a camera.

The rest of facetrack asks :func:`make_devices` for a :class:`RigDevices`
and never asks which backend it got.

Dry runs without hardware: ``projector.transport: emulated`` gives the
DLPC350 driver on an in-process transport with the emulated controller
behind it (:class:`rig.hardware.dlpc350.EmulatedDLPC350`, its flash holding
the configuration's patterns, TRIG_IN_1 pulsed by the host), and
``camera.device_class: BaslerCamEmu`` pylon's camera emulator (replaying
``camera.emulator_images``); :attr:`RigDevices.emulated_projector` is the
emulated controller (what it showed: ``.shown``).
"""

from __future__ import annotations

from dataclasses import dataclass

import os

from rig.config import CameraBackend, ProjectorBackend, ProjectorTransport, RigConfig
from rig.devices import Camera, Projector

__all__ = ["RigDevices", "make_projector", "make_camera", "make_devices", "emulated_dlpc350"]


@dataclass(frozen=True)
class RigDevices:
    """The rig's projector and camera (not yet connected).

    ``emulated_projector``: the :class:`~rig.hardware.dlpc350.EmulatedDLPC350` behind the
    projector of ``projector.transport: emulated`` (None otherwise).
    """

    projector: Projector
    camera: Camera
    emulated_projector: object = None


def emulated_dlpc350(config: RigConfig, patterns=None):
    """An emulated DLPC350 whose flash holds ``patterns`` at ``projector.flash_images``, three per image.

    Parameters
    ----------
    patterns : (N, 1140, 912) uint8, N a multiple of 3 (default the fringe patterns of ``config.patterns``).
    """
    import numpy as np  # noqa: PLC0415

    from rig.hardware.dlpc350.emulator import EmulatedDLPC350  # noqa: PLC0415
    from rig.patterns import fringe_patterns, load_spec, pack_dlpc350  # noqa: PLC0415

    patterns = fringe_patterns(load_spec(config.patterns)) if patterns is None else np.asarray(patterns)
    images = config.projector.flash_images
    if patterns.ndim != 3 or len(patterns) % 3 or len(patterns) // 3 > len(images):
        raise ValueError(f"patterns: expected (3k, H, W) with k <= {len(images)} (projector.flash_images), got "
                         f"{patterns.shape}")
    return EmulatedDLPC350(flash={images[k]: pack_dlpc350(patterns[3 * k:3 * k + 3])
                                  for k in range(len(patterns) // 3)})


def make_projector(config: RigConfig, *, transport=None, video_output=None, trigger_in=None, simulated_rig=None):
    """The projector of ``config``.

    Parameters
    ----------
    transport : HidTransport for the DLPC350 (default hidapi; an
        :class:`~rig.hardware.dlpc350.EmulatedHidTransport` for dry runs).
    video_output : VideoOutput (default a framebuffer at ``projector.framebuffer``).
    trigger_in : callable pulsing the DLPC350's TRIG_IN_1 (software trigger mode).
    simulated_rig : the :class:`rig.sim.devices.SimulatedRig` of the simulated backend.
    """
    p = config.projector
    if p.backend is ProjectorBackend.simulated:
        return _simulated(simulated_rig).projector
    if video_output is None and p.framebuffer is not None:
        from rig.hardware.display import FramebufferOutput  # noqa: PLC0415

        video_output = FramebufferOutput(p.framebuffer, refresh_hz=p.refresh_hz)
    if p.backend is ProjectorBackend.display:
        from rig.hardware.display import DisplayProjector  # noqa: PLC0415

        return DisplayProjector(video_output, size=p.size)
    from rig.hardware.dlpc350 import DLPC350Projector, Leds, PatternSource, TriggerOutput  # noqa: PLC0415

    t = config.trigger
    out = TriggerOutput(inverted=t.inverted, rising_delay_us=t.delay_us)
    return DLPC350Projector(transport, source=PatternSource(p.source.value), flash_images=p.flash_images,
                            bit_depth=p.bit_depth, leds=Leds[p.leds], trigger_out1=out, trigger_out2=out,
                            video_output=video_output if p.source.value == "video" else None,
                            trigger_in=trigger_in, serial=p.serial, timeout_s=p.usb_timeout_s)


def make_camera(config: RigConfig, *, simulated_rig=None):
    """The camera of ``config`` (its vendor library is imported here, when it is needed)."""
    c, t = config.camera, config.trigger
    if c.backend is CameraBackend.simulated:
        return _simulated(simulated_rig).camera
    if c.backend is CameraBackend.basler:
        if c.device_class == "BaslerCamEmu":
            # pylon lists its emulator only when this is set before its transport-layer factory is first made
            os.environ.setdefault("PYLON_CAMEMU", "1")
        from rig.hardware.basler import BaslerCamera  # noqa: PLC0415

        return BaslerCamera(c.serial, pixel_format=c.pixel_format, trigger_source=t.camera_line,
                            trigger_activation=t.activation, device_class=c.device_class,
                            emulator_images=c.emulator_images, size=c.size)
    if c.backend is CameraBackend.genicam:
        from rig.hardware.genicam import GenICamCamera  # noqa: PLC0415

        return GenICamCamera(c.gentl_producer, c.serial, pixel_format=c.pixel_format,
                             trigger_source=t.camera_line, trigger_activation=t.activation)
    from rig.hardware.uvc import UVCCamera  # noqa: PLC0415

    return UVCCamera(c.device, settle_s=t.settle_ms * 1e-3)


def make_devices(config: RigConfig, *, simulated_rig=None, patterns=None, **projector_options) -> RigDevices:
    """Projector and camera of ``config``; the simulated ones share ``simulated_rig``.

    With ``projector.transport: emulated`` (and no ``transport`` option) the projector is the DLPC350 driver on
    an :class:`~rig.hardware.dlpc350.EmulatedHidTransport` to an :func:`emulated_dlpc350` holding ``patterns``.
    """
    if config.projector.backend is ProjectorBackend.simulated:
        simulated_rig = _simulated(simulated_rig)
    emulated = None
    if config.projector.transport is ProjectorTransport.emulated and projector_options.get("transport") is None:
        from rig.hardware.dlpc350.emulator import EmulatedHidTransport  # noqa: PLC0415

        emulated = emulated_dlpc350(config, patterns)
        projector_options = {**projector_options, "transport": EmulatedHidTransport(emulated, serial="emulated")}
        projector_options.setdefault("trigger_in", emulated.trigger_in)
    return RigDevices(make_projector(config, simulated_rig=simulated_rig, **projector_options),
                      make_camera(config, simulated_rig=simulated_rig), emulated)


def _simulated(rig):
    if rig is None:
        raise ValueError("simulated_rig: the simulated backend needs the SimulatedRig (scene, calibration, clock) "
                         "its projector and camera share; got none")
    return rig
