"""The one place where a rig configuration becomes a projector and a camera.

The rest of facetrack asks :func:`open_devices` for a :class:`RigDevices`
and never asks which backend it got: the simulated backends (the
:class:`~rig.sim.devices.SimulatedRig` it builds, with the scene,
calibration, clock and noise seed given), a real rig, or a dry run.

Dry runs without hardware: ``projector.transport: emulated`` gives the
DLPC350 driver on an in-process transport with the emulated controller
behind it (:class:`rig.hardware.dlpc350.EmulatedDLPC350`, its flash holding
the configuration's patterns, TRIG_IN_1 pulsed by the host), and
``camera.device_class: BaslerCamEmu`` pylon's camera emulator (replaying
``camera.emulator_images``); :attr:`RigDevices.emulated_projector` is the
emulated controller (what it showed: ``.shown``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from rig.config import CameraBackend, ProjectorBackend, ProjectorTransport, RigConfig
from rig.devices import Camera, Projector
from rig.sim.clock import Clock, ClockKind, make_clock

__all__ = ["RigDevices", "open_devices"]


@dataclass(frozen=True)
class RigDevices:
    """The rig's projector and camera (not yet connected).

    Attributes
    ----------
    projector : Projector
    camera : Camera
    emulated_projector : the :class:`~rig.hardware.dlpc350.EmulatedDLPC350` behind the projector of
        ``projector.transport: emulated``, or None.
    simulated_rig : the :class:`~rig.sim.devices.SimulatedRig` whose projector and camera these are
        (simulated backends), or None.
    """

    projector: Projector
    camera: Camera
    emulated_projector: object = None
    simulated_rig: object = None


def open_devices(config: RigConfig | None, *, scene=None, calibration=None,
                 clock: Clock | ClockKind | str | None = None, rng=None, patterns=None,
                 **projector_options) -> RigDevices:
    """The projector and camera of ``config``, simulated or real, made but not connected.

    Parameters
    ----------
    config : RigConfig, or None for the all-simulated default rig.
    scene : Scene the simulated rig looks at (simulated backends: required).
    calibration : Calibration of the simulated rig (default
        :func:`rig.sim.calibration.simulated_calibration`; give the configuration's, loaded, to simulate that rig).
    clock : Clock, or a :class:`~rig.sim.clock.ClockKind` name (``"simulated"``, ``"realtime"``), of the
        simulated rig (default a new SimulatedClock).
    rng : seed or Generator of the simulated sensor noise.
    patterns : (N, 1140, 912) uint8, N a multiple of 3: what the emulated DLPC350 holds in flash
        (``projector.transport: emulated``; default the fringe patterns of ``config.patterns``).
    **projector_options : for the DLPC350 and display backends: ``transport`` (a
        :class:`~rig.hardware.dlpc350.HidTransport`; default hidapi, or the emulated controller's),
        ``video_output`` (default a framebuffer at ``projector.framebuffer``), ``trigger_in`` (a callable
        pulsing TRIG_IN_1, software trigger mode).

    The scene, calibration, clock and rng are the simulated rig's; the real backends don't take them.

    Raises
    ------
    ValueError
        The simulated backends without a scene; patterns that don't fit ``projector.flash_images``.
    """
    if config is None or config.projector.backend is ProjectorBackend.simulated:
        rig = _simulated_rig(scene, calibration, clock, rng)
        return RigDevices(rig.projector, rig.camera, simulated_rig=rig)
    emulated = None
    if config.projector.transport is ProjectorTransport.emulated and projector_options.get("transport") is None:
        from rig.hardware.dlpc350.emulator import EmulatedHidTransport  # noqa: PLC0415

        emulated = _emulated_dlpc350(config, patterns)
        projector_options = {**projector_options, "transport": EmulatedHidTransport(emulated, serial="emulated")}
        projector_options.setdefault("trigger_in", emulated.trigger_in)
    return RigDevices(_projector(config, **projector_options), _camera(config), emulated)


def _simulated_rig(scene, calibration, clock, rng):
    if scene is None:
        raise ValueError("scene: the simulated backends need the scene their projector and camera look at; got none")
    from rig.sim.devices import SimulatedRig  # noqa: PLC0415 (the renderer: heavy, and a real rig needs none)

    return SimulatedRig(scene, calibration=calibration, clock=make_clock(clock), rng=rng)


def _emulated_dlpc350(config: RigConfig, patterns=None):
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


def _projector(config: RigConfig, *, transport=None, video_output=None, trigger_in=None):
    """The DLPC350 or display projector of ``config`` (see :func:`open_devices` for the options)."""
    p = config.projector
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


def _camera(config: RigConfig):
    """The real camera of ``config`` (its vendor library is imported here, when it is needed)."""
    c, t = config.camera, config.trigger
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
