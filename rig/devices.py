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
    "Device",
    "Projector",
    "Camera",
    "ContextDevice",
]


class DeviceError(RuntimeError):
    """A device used in the wrong state, or a failure it reported."""


class DeviceTimeout(DeviceError, TimeoutError):
    """Nothing arrived within the timeout."""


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
