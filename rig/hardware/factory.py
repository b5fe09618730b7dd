"""The one place where a rig configuration becomes a projector and a camera.

The rest of facetrack asks :func:`make_devices` for a :class:`RigDevices`
and never asks which backend it got.
"""

from __future__ import annotations

from dataclasses import dataclass

from rig.config import CameraBackend, ProjectorBackend, RigConfig
from rig.devices import Camera, Projector

__all__ = ["RigDevices", "make_projector", "make_camera", "make_devices"]


@dataclass(frozen=True)
class RigDevices:
    """The rig's projector and camera (not yet connected)."""

    projector: Projector
    camera: Camera


def make_projector(config: RigConfig, *, transport=None, video_output=None, trigger_in=None, simulated_rig=None):
    """The projector of ``config``.

    Parameters
    ----------
    transport : HidTransport for the DLPC350 (default hidapi; a
        :class:`~rig.hardware.dlpc350.FakeHidTransport` for dry runs).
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
        from rig.hardware.basler import BaslerCamera  # noqa: PLC0415

        return BaslerCamera(c.serial, pixel_format=c.pixel_format, trigger_source=t.camera_line,
                            trigger_activation=t.activation)
    if c.backend is CameraBackend.genicam:
        from rig.hardware.genicam import GenICamCamera  # noqa: PLC0415

        return GenICamCamera(c.gentl_producer, c.serial, pixel_format=c.pixel_format,
                             trigger_source=t.camera_line, trigger_activation=t.activation)
    from rig.hardware.uvc import UVCCamera  # noqa: PLC0415

    return UVCCamera(c.device, settle_s=t.settle_ms * 1e-3)


def make_devices(config: RigConfig, *, simulated_rig=None, **projector_options) -> RigDevices:
    """Projector and camera of ``config``; the simulated ones share ``simulated_rig``."""
    if config.projector.backend is ProjectorBackend.simulated:
        simulated_rig = _simulated(simulated_rig)
    return RigDevices(make_projector(config, simulated_rig=simulated_rig, **projector_options),
                      make_camera(config, simulated_rig=simulated_rig))


def _simulated(rig):
    if rig is None:
        raise ValueError("simulated_rig: the simulated backend needs the SimulatedRig (scene, calibration, clock) "
                         "its projector and camera share; got none")
    return rig
