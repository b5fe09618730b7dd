"""GenICam cameras through harvesters and a GenTL producer (extra ``genicam``).

Any camera whose maker ships a GenTL producer (a ``.cti`` file: Basler,
FLIR/Teledyne, IDS, Allied Vision, The Imaging Source, Matrix Vision, ...)
works through :class:`GenICamCamera`; the producer's path comes from the rig
configuration (``camera.gentl_producer``). The SFNC features it sets are
those of :mod:`rig.hardware.sfnc`.

Frame records: ``trigger_index`` from the GenTL buffer's frame id (frames
lost on the way leave gaps), ``timestamp`` from the buffer's timestamp (ns,
or ticks of the producer's timestamp frequency) when the producer gives
one, otherwise the host's monotonic clock at arrival minus the exposure.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

from rig.devices import CameraBase, CameraSettings, DeviceError, DeviceTimeout, Frame
from rig.hardware.errors import UDEV_HINT, DeviceNotFound, DevicePermissionError, MissingBackend
from rig.hardware.sfnc import PIXEL_FORMATS, FrameCounter, GenApiFeatures, apply_sfnc, to_uint8

__all__ = ["GenICamCamera", "import_harvester"]


def import_harvester():
    """harvesters' ``Harvester`` class, or :class:`MissingBackend` saying what to install."""
    try:
        from harvesters.core import Harvester  # noqa: PLC0415 (optional dependency)
    except ImportError as exc:
        raise MissingBackend("genicam camera: harvesters is missing: pip install 'facetrack[genicam]' "
                             "(or pip install harvesters)") from exc
    return Harvester


def _optional(obj, *names):
    """The first of ``obj.<names>`` that can be read (GenTL raises for info a producer doesn't give)."""
    for name in names:
        try:
            value = getattr(obj, name)
        except Exception:  # noqa: BLE001 (genicam.gentl exceptions for missing buffer info)
            continue
        if value is not None:
            return value
    return None


class GenICamCamera(CameraBase):
    """A GenICam camera as a :class:`rig.devices.Camera`.

    Parameters
    ----------
    producer : path of the GenTL producer (.cti).
    serial : serial number of the camera; None takes the first one found.
    pixel_format, trigger_source, trigger_activation : as :func:`rig.hardware.sfnc.apply_sfnc`.
    harvester : a ``Harvester`` class or factory (for tests); default harvesters' own.
    clock : the host clock for frames without a timestamp.
    """

    def __init__(self, producer: str | os.PathLike, serial: str | None = None, *, pixel_format: str = "Mono8",
                 trigger_source: str = "Line1", trigger_activation: str = "RisingEdge", harvester=None,
                 clock: Callable[[], float] = time.monotonic):
        if pixel_format not in PIXEL_FORMATS:
            raise ValueError(f"pixel_format: expected one of {list(PIXEL_FORMATS)}, got {pixel_format!r}")
        self.producer = Path(producer)
        self.serial = serial
        self.pixel_format = pixel_format
        self.trigger_source = trigger_source
        self.trigger_activation = trigger_activation
        self._harvester_factory = harvester
        self._clock = clock
        self._h = None
        self._ia = None
        self._settings: CameraSettings | None = None
        self._counter = FrameCounter()

    @property
    def description(self) -> str:
        return f"genicam camera{' ' + self.serial if self.serial else ''}"

    @property
    def is_connected(self) -> bool:
        return self._ia is not None

    @property
    def is_acquiring(self) -> bool:
        return self._ia is not None and bool(self._ia.is_acquiring())

    def _features(self) -> GenApiFeatures:
        return GenApiFeatures(self._ia.remote_device.node_map)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the camera's images; (0, 0) until connected."""
        if not self.is_connected:
            return (0, 0)
        f = self._features()
        return int(f.get("Width")), int(f.get("Height"))

    def connect(self) -> None:
        if self.is_connected:
            return
        if not self.producer.is_file():
            raise DeviceNotFound(f"{self.description}: GenTL producer {self.producer} not found; install the camera "
                                 "maker's SDK and set camera.gentl_producer to its .cti file")
        factory = self._harvester_factory or import_harvester()
        h = factory()
        try:
            h.add_file(str(self.producer))
            h.update()
            infos = list(h.device_info_list)
            chosen = [i for i, d in enumerate(infos)
                      if self.serial is None or _optional(d, "serial_number") == self.serial]
            if not chosen:
                seen = ", ".join(f"{_optional(d, 'model')} {_optional(d, 'serial_number')}" for d in infos) or "none"
                raise DeviceNotFound(f"{self.description}: not found through {self.producer.name} (cameras it sees: "
                                     f"{seen}). Is it plugged in and powered, is the serial right?")
            try:
                ia = h.create(chosen[0])
            except Exception as exc:  # noqa: BLE001 (genicam.gentl AccessDeniedException and friends)
                text = str(exc)
                if "ccess" in text or "ermission" in text:
                    raise DevicePermissionError(f"{self.description}: can't open it ({text.strip()}): {UDEV_HINT}") \
                        from exc
                raise DeviceError(f"{self.description}: can't open it ({text.strip()}); another program may hold it") \
                    from exc
        except BaseException:
            h.reset()
            raise
        self._h, self._ia = h, ia
        self.serial = self.serial or _optional(infos[chosen[0]], "serial_number")

    def close(self) -> None:
        ia, h = self._ia, self._h
        self._ia = self._h = None
        try:
            if ia is not None:
                if ia.is_acquiring():
                    ia.stop()
                ia.destroy()
        finally:
            if h is not None:
                h.reset()

    def configure(self, settings: CameraSettings | None = None) -> None:
        settings = self._checked_settings(settings)
        apply_sfnc(self._features(), settings, pixel_format=self.pixel_format, trigger_source=self.trigger_source,
                   trigger_activation=self.trigger_activation, who=self.description)
        self._settings = settings

    def start(self) -> None:
        self._check_start()
        self._counter.reset()
        self._ia.start()

    def stop(self) -> None:
        self._require("stop()")
        if self._ia.is_acquiring():
            self._ia.stop()

    def trigger(self) -> None:
        """Start an exposure now (software trigger mode): SFNC ``TriggerSoftware``."""
        self._check_trigger()
        self._features().execute("TriggerSoftware")

    def read(self, timeout_s: float = 1.0) -> Frame:
        timeout_s = self._checked_timeout(timeout_s)
        buffer = self._ia.try_fetch(timeout=timeout_s)
        if buffer is None:
            raise DeviceTimeout(f"{self.description}: no frame within {timeout_s:g} s "
                                f"(trigger mode {self._settings.trigger_mode.value})")
        arrived = self._clock()
        try:
            component = buffer.payload.components[0]
            h, w = int(component.height), int(component.width)
            data = component.data
            rows = data.reshape(h, w) if data.size == h * w else data.reshape(h, -1)[:, :w]  # rows may be padded
            image = to_uint8(rows, self.pixel_format)
            frame_id = _optional(buffer.module, "frame_id")
            stamp_ns = _optional(buffer, "timestamp_ns")
            if not stamp_ns:
                ticks, hz = _optional(buffer, "timestamp"), _optional(buffer, "timestamp_frequency")
                stamp_ns = ticks * 1e9 / hz if ticks and hz else None
        finally:
            buffer.queue()
        exposure_s = self._settings.exposure_us * 1e-6
        image.setflags(write=False)
        return Frame(image=image, trigger_index=self._counter.index(frame_id),
                     timestamp=stamp_ns * 1e-9 if stamp_ns else arrived - exposure_s,
                     exposure_us=float(self._settings.exposure_us))
