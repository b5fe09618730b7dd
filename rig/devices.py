"""The device interface of the rig: a projector whose trigger output drives a camera.

Every backend implements these protocols: the simulated devices
(:mod:`rig.sim.devices`) and the hardware ones (a DLPC350 projector over HID;
GenICam, Basler or UVC cameras). The rest of facetrack only sees
:class:`Projector` and :class:`Camera`, chosen in one place at connect time.

Life cycle of both::

    with camera, projector:                 # connect() ... close()
        projector.configure(patterns, PatternSequence(exposure_us=8333, period_us=8333))
        camera.configure(CameraSettings(exposure_us=8000, trigger_mode=TriggerMode.external))
        camera.start()                      # armed: waits for triggers
        projector.start()                   # shows the patterns, one trigger pulse per pattern
        frame = camera.read(timeout_s=1.0)  # Frame(image, trigger_index, timestamp, ...)
        projector.stop(); camera.stop()

Timing conventions: ``Frame.timestamp`` is the start of the exposure, in
seconds on the device's clock (the simulated rig's clock, or the camera's
own clock for hardware); the exposure is centred at
``timestamp + exposure_us / 2e6``. ``Frame.trigger_index`` counts the trigger
pulses the camera received since :meth:`Camera.start` (0-based), including
any it had to drop, so a gap in the indices is a lost frame.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Annotated, Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "TriggerMode",
    "PatternSequence",
    "CameraSettings",
    "Frame",
    "DeviceError",
    "DeviceTimeout",
    "ProjectorLost",
    "Device",
    "Projector",
    "RecoverableProjector",
    "Camera",
    "ContextDevice",
    "CameraBase",
]


class DeviceError(RuntimeError):
    """A device used in the wrong state, or a failure it reported."""


class DeviceTimeout(DeviceError, TimeoutError):
    """Nothing arrived within the timeout."""


class ProjectorLost(DeviceError):
    """A projector that stopped answering and did not come back (the message says what to do)."""


class TriggerMode(str, enum.Enum):
    """What starts an exposure (camera) or advances the pattern (projector)."""

    internal = "internal"  #: free-running on the device's own timer
    external = "external"  #: the trigger input (the camera's is wired to the projector's trigger out)
    software = "software"  #: each call of ``trigger()``


class PatternSequence(BaseModel):
    """How the projector shows a pattern sequence (DLPC350 pattern mode)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    exposure_us: Annotated[int, Field(gt=0, le=10_000_000, description="display time of each pattern, µs")] = 8333
    period_us: Annotated[int, Field(gt=0, le=10_000_000, description="time from one pattern's start to the next's, µs")] = 8333
    trigger_mode: TriggerMode = Field(TriggerMode.internal, description=(
        "internal: patterns follow each other every period_us; software: each trigger() shows the next"))
    repeat: bool = Field(True, description="loop over the sequence; False shows it once and stops")

    @model_validator(mode="after")
    def _check(self) -> "PatternSequence":
        if self.exposure_us > self.period_us:
            raise ValueError(f"exposure_us: expected at most period_us ({self.period_us}), got {self.exposure_us}")
        if self.trigger_mode is TriggerMode.external:
            raise ValueError("trigger_mode: the projector is the rig's trigger master: expected internal or software")
        return self


class CameraSettings(BaseModel):
    """Acquisition settings of the camera."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    exposure_us: Annotated[float, Field(gt=0.0, le=10_000_000.0, description="exposure time, µs")] = 8000.0
    gain: Annotated[float, Field(ge=0.1, le=64.0, description="analog gain (1 = unity)")] = 1.0
    trigger_mode: TriggerMode = TriggerMode.external
    frame_period_us: Annotated[int, Field(gt=0, le=10_000_000, description=(
        "frame period in internal (free-running) mode, µs"))] = 8333


@dataclass(frozen=True)
class Frame:
    """One camera image and when it was taken.

    Attributes
    ----------
    image : (H, W) uint8.
    trigger_index : int, trigger pulses received since the camera started (0-based).
    timestamp : float, s, start of the exposure.
    exposure_us : float, µs.
    pattern_index : int, index in the projector's sequence of the pattern shown
        at the trigger, or -1 where the backend can't know it.
    """

    image: np.ndarray
    trigger_index: int
    timestamp: float
    exposure_us: float
    pattern_index: int = -1


class ContextDevice:
    """Mixin: ``with device:`` connects it and closes it again (exceptions pass through)."""

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


class CameraBase(ContextDevice):
    """Mixin of the state checks every camera backend makes, with the same messages everywhere.

    A subclass provides ``is_connected``, ``is_acquiring`` (started and not
    stopped) and keeps its settings in ``self._settings`` (None until
    :meth:`configure`).
    """

    _settings: CameraSettings | None = None

    @property
    def is_acquiring(self) -> bool:
        raise NotImplementedError

    def _require(self, what: str) -> None:
        if not self.is_connected:
            raise DeviceError(f"camera: {what} needs a connected camera, call connect() first")

    def _checked_settings(self, settings: CameraSettings | None,
                          default: CameraSettings | None = None) -> CameraSettings:
        """The checks of ``configure(settings)``: the settings to apply (``default`` or CameraSettings() for None)."""
        self._require("configure()")
        if self.is_acquiring:
            raise DeviceError("camera: configure() while acquiring, call stop() first")
        if settings is None:
            settings = CameraSettings() if default is None else default
        if not isinstance(settings, CameraSettings):
            raise TypeError(f"settings: expected CameraSettings, got {type(settings).__name__}")
        return settings

    def _check_start(self) -> None:
        self._require("start()")
        if self._settings is None:
            raise DeviceError("camera: start() before configure()")
        if self.is_acquiring:
            raise DeviceError("camera: start() while already acquiring")

    def _check_trigger(self) -> None:
        self._require("trigger()")
        if not self.is_acquiring:
            raise DeviceError("camera: trigger() needs a started camera")
        if self._settings.trigger_mode is not TriggerMode.software:
            raise DeviceError(f"camera: trigger() in {self._settings.trigger_mode.value} mode, "
                              "configure trigger_mode=software")

    def _checked_timeout(self, timeout_s: float, acquiring: bool | None = None) -> float:
        """The checks of ``read(timeout_s)``: the timeout as a float (``acquiring`` overrides ``is_acquiring``)."""
        self._require("read()")
        timeout_s = float(timeout_s)
        if not (timeout_s >= 0 and math.isfinite(timeout_s)):
            raise ValueError(f"timeout_s: expected a finite timeout >= 0, got {timeout_s}")
        if not (self.is_acquiring if acquiring is None else acquiring):
            raise DeviceError("camera: read() needs a started camera")
        return timeout_s


@runtime_checkable
class Device(Protocol):
    """What every device has: its image size, and a connection opened and closed as a context manager."""

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        ...

    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def __enter__(self) -> "Device": ...

    def __exit__(self, exc_type, exc, tb) -> None: ...


@runtime_checkable
class Projector(Device, Protocol):
    """A pattern projector with a trigger output (one pulse at the start of each pattern)."""

    def configure(self, patterns: np.ndarray, sequence: PatternSequence) -> None:
        """Load ``patterns`` ((N, height, width) uint8, in order) and the sequence timing."""
        ...

    def start(self) -> None:
        """Start showing the sequence (internal mode) or arm it for software triggers."""
        ...

    def stop(self) -> None: ...

    def trigger(self) -> None:
        """Show the next pattern now (software trigger mode)."""
        ...


@runtime_checkable
class RecoverableProjector(Projector, Protocol):
    """A projector that can tell that it stopped answering, and be brought back (the DLPC350).

    :class:`rig.capture.CaptureLoop` asks :meth:`responding` when a trigger is missed, and then
    :meth:`recover`; a projector without these methods ends the capture at the first missed trigger.
    """

    def responding(self) -> bool:
        """Whether it still answers its control link and runs its sequence when started (one status query)."""
        ...

    def recover(self, resume: bool = True) -> None:
        """Reset and reconnect it, load its sequence again; start it again when it ran and ``resume``.

        Raises :class:`ProjectorLost` when it doesn't come back.
        """
        ...


@runtime_checkable
class Camera(Device, Protocol):
    """A triggered camera delivering :class:`Frame` objects in order."""

    def configure(self, settings: CameraSettings) -> None: ...

    def start(self) -> None:
        """Start acquiring: arm for triggers, or free-run in internal mode."""
        ...

    def stop(self) -> None: ...

    def trigger(self) -> None:
        """Start an exposure now (software trigger mode)."""
        ...

    def read(self, timeout_s: float) -> Frame:
        """The next frame, waiting up to ``timeout_s``; raises :class:`DeviceTimeout`."""
        ...
