"""GenICam SFNC camera settings, shared by the harvesters and pypylon backends.

Both backends reach the camera's GenApi node map; this module sets the
Standard Features Naming Convention features the rig needs through a small
:class:`FeatureAccess` interface, so the logic is the same whichever library
talks to the camera:

- ``TriggerSelector = FrameStart``, ``TriggerMode``, ``TriggerSource``
  (the wired input line, or ``Software``), ``TriggerActivation``; other
  trigger selectors are switched off so that only frame starts wait for a
  trigger;
- ``ExposureAuto = Off``, ``ExposureMode = Timed``, ``ExposureTime`` (µs;
  ``ExposureTimeAbs`` on older GigE cameras);
- ``GainAuto = Off``, ``Gain`` (dB, from the rig's gain factor);
- ``PixelFormat``;
- free-running: ``AcquisitionFrameRateEnable``, ``AcquisitionFrameRate``.

A feature the camera lacks, or a value it doesn't offer, is an error that
names the feature, what the camera offers and what was asked.
"""

from __future__ import annotations

import math
from typing import Protocol, Sequence

import numpy as np

from rig.devices import CameraSettings, DeviceError, TriggerMode

__all__ = ["FeatureAccess", "PylonFeatures", "GenApiFeatures", "apply_sfnc", "to_uint8", "FrameCounter",
           "PIXEL_FORMATS"]

#: Pixel formats the backends deliver as (H, W) uint8, and the right shift that takes them to 8 bits.
PIXEL_FORMATS = {"Mono8": 0, "Mono10": 2, "Mono12": 4, "Mono16": 8}


class FeatureAccess(Protocol):
    """Read and write GenApi features by name."""

    def available(self, name: str) -> bool: ...

    def get(self, name: str): ...

    def set(self, name: str, value) -> None: ...

    def symbolics(self, name: str) -> list[str]:
        """The values an enumeration feature offers now."""
        ...

    def limits(self, name: str) -> tuple[float, float]: ...

    def execute(self, name: str) -> None: ...


class PylonFeatures:
    """:class:`FeatureAccess` over a pypylon node map (``camera.GetNodeMap()``)."""

    def __init__(self, nodemap):
        self._nm = nodemap

    def _node(self, name: str):
        return self._nm.GetNode(name)

    def available(self, name: str) -> bool:
        node = self._node(name)
        return node is not None and (node.IsReadable() or node.IsWritable())

    def get(self, name: str):
        return self._node(name).GetValue()

    def set(self, name: str, value) -> None:
        self._node(name).SetValue(value)

    def symbolics(self, name: str) -> list[str]:
        return list(self._node(name).GetSettableValues())

    def limits(self, name: str) -> tuple[float, float]:
        node = self._node(name)
        return float(node.GetMin()), float(node.GetMax())

    def execute(self, name: str) -> None:
        self._node(name).Execute()


class GenApiFeatures:
    """:class:`FeatureAccess` over a ``genicam.genapi`` node map (harvesters' ``remote_device.node_map``)."""

    _NOT_AVAILABLE = {0, 1}  # EAccessMode NI (not implemented), NA (not available)

    def __init__(self, nodemap):
        self._nm = nodemap

    def _node(self, name: str):
        if hasattr(self._nm, "has_node") and not self._nm.has_node(name):
            return None
        try:
            return self._nm.get_node(name) if hasattr(self._nm, "get_node") else getattr(self._nm, name)
        except Exception:  # noqa: BLE001 (genicam's LogicalErrorException for an absent node)
            return None

    def available(self, name: str) -> bool:
        node = self._node(name)
        if node is None:
            return False
        try:
            return int(node.get_access_mode()) not in self._NOT_AVAILABLE
        except Exception:  # noqa: BLE001
            return False

    def get(self, name: str):
        return self._node(name).value

    def set(self, name: str, value) -> None:
        self._node(name).value = value

    def symbolics(self, name: str) -> list[str]:
        node = self._node(name)
        out = []
        for entry in node.entries:
            try:
                if int(entry.get_access_mode()) not in self._NOT_AVAILABLE:
                    out.append(entry.symbolic)
            except Exception:  # noqa: BLE001
                continue
        return out or list(node.symbolics)

    def limits(self, name: str) -> tuple[float, float]:
        node = self._node(name)
        return float(node.min), float(node.max)

    def execute(self, name: str) -> None:
        self._node(name).execute()


def _set_enum(f: FeatureAccess, name: str, value: str, who: str, required: bool = True) -> bool:
    if not f.available(name):
        if required:
            raise DeviceError(f"{who}: the camera has no {name} feature (GenICam SFNC); can't set it to {value!r}")
        return False
    offered = f.symbolics(name)
    if value not in offered:
        if required:
            raise DeviceError(f"{who}: {name}: expected one of {offered}, got {value!r}")
        return False
    f.set(name, value)
    return True


def _set_float(f: FeatureAccess, names: Sequence[str], value: float, who: str, unit: str) -> str:
    for name in names:
        if f.available(name):
            lo, hi = f.limits(name)
            if not lo - 1e-9 <= value <= hi + 1e-9:
                raise DeviceError(f"{who}: {name}: expected {lo:g}..{hi:g} {unit}, got {value:g}")
            f.set(name, float(value))
            return name
    raise DeviceError(f"{who}: the camera has none of the features {list(names)} (GenICam SFNC)")


def apply_sfnc(f: FeatureAccess, settings: CameraSettings, *, pixel_format: str = "Mono8",
               trigger_source: str = "Line1", trigger_activation: str = "RisingEdge", who: str = "camera") -> None:
    """Set the camera's SFNC features for ``settings`` (the acquisition must be stopped).

    Parameters
    ----------
    f : FeatureAccess of the camera's node map.
    settings : CameraSettings; ``trigger_mode`` external uses ``trigger_source``/``trigger_activation``.
    pixel_format : SFNC PixelFormat, one of :data:`PIXEL_FORMATS`.
    trigger_source : the input line wired to the projector's trigger output (SFNC TriggerSource).
    trigger_activation : SFNC TriggerActivation of that line.
    """
    if pixel_format not in PIXEL_FORMATS:
        raise ValueError(f"pixel_format: expected one of {list(PIXEL_FORMATS)}, got {pixel_format!r}")
    _set_enum(f, "PixelFormat", pixel_format, who)
    if f.available("AcquisitionMode"):
        _set_enum(f, "AcquisitionMode", "Continuous", who, required=False)

    mode = settings.trigger_mode
    if f.available("TriggerSelector"):
        for selector in f.symbolics("TriggerSelector"):  # only frame starts wait for a trigger
            if selector != "FrameStart":
                f.set("TriggerSelector", selector)
                if f.available("TriggerMode"):
                    _set_enum(f, "TriggerMode", "Off", who, required=False)
        _set_enum(f, "TriggerSelector", "FrameStart", who)
    if mode is TriggerMode.internal:
        _set_enum(f, "TriggerMode", "Off", who)
    else:
        _set_enum(f, "TriggerMode", "On", who)
        _set_enum(f, "TriggerSource", "Software" if mode is TriggerMode.software else trigger_source, who)
        if mode is TriggerMode.external and f.available("TriggerActivation"):
            _set_enum(f, "TriggerActivation", trigger_activation, who)

    if f.available("ExposureAuto"):
        _set_enum(f, "ExposureAuto", "Off", who)
    if f.available("ExposureMode"):
        _set_enum(f, "ExposureMode", "Timed", who, required=False)
    _set_float(f, ("ExposureTime", "ExposureTimeAbs"), settings.exposure_us, who, "µs")

    if f.available("GainAuto"):
        _set_enum(f, "GainAuto", "Off", who)
    if f.available("GainSelector"):
        _set_enum(f, "GainSelector", "All", who, required=False)
    if f.available("Gain"):
        _set_float(f, ("Gain",), 20.0 * math.log10(settings.gain), who, "dB")
    elif settings.gain != 1.0:
        raise DeviceError(f"{who}: the camera has no Gain feature; can't set gain {settings.gain}")

    if mode is TriggerMode.internal:
        if f.available("AcquisitionFrameRateEnable"):
            f.set("AcquisitionFrameRateEnable", True)
        _set_float(f, ("AcquisitionFrameRate", "AcquisitionFrameRateAbs"), 1e6 / settings.frame_period_us, who, "Hz")


def to_uint8(image: np.ndarray, pixel_format: str) -> np.ndarray:
    """(H, W) uint8 from a camera buffer of ``pixel_format`` (deeper formats shifted to 8 bits); a new array."""
    a = np.asarray(image)
    if a.ndim != 2:
        raise DeviceError(f"camera: expected a (H, W) monochrome image, got shape {a.shape} ({pixel_format})")
    shift = PIXEL_FORMATS[pixel_format]
    if shift == 0:
        return np.array(a, dtype=np.uint8, copy=True)
    return (a.astype(np.uint16) >> shift).astype(np.uint8)


class FrameCounter:
    """Trigger indices from a camera's frame counter (GenTL frame id, pylon block id).

    The first frame after a start is trigger 0; later frames count up from it
    by the device's counter (so frames lost on the way show as gaps), with
    the counter's wraparound undone. Without a counter, frames are numbered
    as they arrive.
    """

    def __init__(self, modulus: int = 2**64):
        self.modulus = int(modulus)
        self.reset()

    def reset(self) -> None:
        self._first = None
        self._last = None
        self._offset = 0
        self._count = 0

    def index(self, device_counter: int | None, skipped: int = 0) -> int:
        """Trigger index of the next frame; ``skipped`` counts frames the library says it dropped before it."""
        if device_counter is None:
            self._count += 1 + int(skipped)
            return self._count - 1
        c = int(device_counter)
        if self._first is None:
            self._first = c
        elif c < self._last:
            self._offset += self.modulus
        self._last = c
        return self._offset + c - self._first
