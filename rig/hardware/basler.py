"""Basler cameras through pypylon (extra ``basler``: ``pip install 'facetrack[basler]'``).

:class:`BaslerCamera` implements :class:`rig.devices.Camera` with pylon's
``InstantCamera``: SFNC settings (:mod:`rig.hardware.sfnc`), one-by-one
grabbing, hardware (``Line1``...) or software triggers.

Frame records:

- ``trigger_index`` from the camera's block id (frames lost between camera
  and host leave a gap) plus pylon's count of skipped images; a trigger the
  camera itself ignored (it was still exposing or reading out) doesn't reach
  the block id, so the rig's frame period must leave the camera time;
- ``timestamp`` from the camera's clock (ns on USB3 Vision, ticks of
  ``GevTimestampTickFrequency`` on GigE) when it gives one, otherwise the
  host's monotonic clock at the buffer's arrival minus the exposure (pylon's
  camera emulator has no clock).

pylon's camera emulator (``PYLON_CAMEMU=1``, serial ``0815-0000``) stands in
for a camera in tests: software triggers work, and it can replay images from
a folder (:attr:`BaslerCamera.emulator_images`).
"""

from __future__ import annotations

import os
import time
from typing import Callable

from rig.devices import CameraBase, CameraSettings, DeviceError, DeviceTimeout, Frame
from rig.hardware.errors import UDEV_HINT, DeviceNotFound, DevicePermissionError, MissingBackend
from rig.hardware.sfnc import PIXEL_FORMATS, FrameCounter, PylonFeatures, apply_sfnc, to_uint8

__all__ = ["BaslerCamera", "import_pylon"]

_NO_BLOCK_ID = 2**64 - 1


def import_pylon():
    """pypylon's ``pylon`` module, or :class:`MissingBackend` saying what to install."""
    try:
        from pypylon import pylon  # noqa: PLC0415 (optional dependency)
    except ImportError as exc:
        raise MissingBackend("basler camera: pypylon is missing: pip install 'facetrack[basler]' "
                             "(or pip install pypylon)") from exc
    return pylon


class BaslerCamera(CameraBase):
    """A Basler camera as a :class:`rig.devices.Camera`.

    Parameters
    ----------
    serial : serial number of the camera; None takes the first one found.
    pixel_format : SFNC PixelFormat (Mono8; Mono10/12/16 are shifted to 8 bits).
    trigger_source : the input line wired to the projector's trigger output.
    trigger_activation : RisingEdge or FallingEdge.
    device_class : look for the camera on one pylon transport layer only
        ("BaslerUsb", "BaslerGigE", "BaslerCamEmu"); None asks them all
        (GigE enumeration broadcasts a discovery packet on every interface).
    emulator_images : a folder of images the pylon camera emulator replays
        in name order (emulator only; the images' size must match).
    size : (width, height) to set, or None for the camera's own.
    clock : the host clock for frames without a camera timestamp.
    """

    def __init__(self, serial: str | None = None, *, pixel_format: str = "Mono8", trigger_source: str = "Line1",
                 trigger_activation: str = "RisingEdge", device_class: str | None = None,
                 emulator_images: str | os.PathLike | None = None, size: tuple[int, int] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        if pixel_format not in PIXEL_FORMATS:
            raise ValueError(f"pixel_format: expected one of {list(PIXEL_FORMATS)}, got {pixel_format!r}")
        self.serial = serial
        self.pixel_format = pixel_format
        self.trigger_source = trigger_source
        self.trigger_activation = trigger_activation
        self.device_class = device_class
        self.emulator_images = None if emulator_images is None else os.fspath(emulator_images)
        self._roi = size
        self._clock = clock
        self._camera = None
        self._pylon = None
        self._settings: CameraSettings | None = None
        self._counter = FrameCounter()
        self._tick_hz = 1e9
        self.lost_frames = 0

    @property
    def description(self) -> str:
        return f"basler camera{' ' + self.serial if self.serial else ''}"

    @property
    def is_connected(self) -> bool:
        return self._camera is not None and self._camera.IsOpen()

    @property
    def is_acquiring(self) -> bool:
        return self._camera is not None and self._camera.IsGrabbing()

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the camera's images; the requested size, or (0, 0), until connected."""
        if not self.is_connected:
            return tuple(self._roi) if self._roi is not None else (0, 0)
        nm = self._camera.GetNodeMap()
        return int(nm.GetNode("Width").GetValue()), int(nm.GetNode("Height").GetValue())

    @property
    def settings(self) -> CameraSettings | None:
        return self._settings

    def connect(self) -> None:
        if self.is_connected:
            return
        pylon = self._pylon = import_pylon()
        factory = pylon.TlFactory.GetInstance()
        if self.device_class is not None:
            try:
                factory = factory.CreateTl(self.device_class)
            except Exception as exc:  # noqa: BLE001 (pylon's RuntimeException for an unknown transport layer)
                raise DeviceNotFound(f"{self.description}: pylon has no transport layer {self.device_class!r} "
                                     f"({str(exc).strip()})") from exc
            if factory is None:
                raise DeviceNotFound(f"{self.description}: pylon has no transport layer {self.device_class!r}")
        found = list(factory.EnumerateDevices())
        chosen = [d for d in found if self.serial is None or d.GetSerialNumber() == self.serial]
        if not chosen:
            seen = ", ".join(f"{d.GetModelName()} {d.GetSerialNumber()}" for d in found) or "none"
            raise DeviceNotFound(f"{self.description}: not found (cameras pylon sees: {seen}). Is it plugged in "
                                 "(USB3 port) or on the network, and is the serial right? `rig devices` lists the "
                                 "USB cameras")
        info = chosen[0]
        try:
            camera = pylon.InstantCamera(factory.CreateDevice(info))
            camera.Open()
        except Exception as exc:  # noqa: BLE001 (pylon raises genicam.RuntimeException and friends)
            text = str(exc)
            if "ccess" in text or "ermission" in text:
                raise DevicePermissionError(f"{self.description}: can't open it ({text.strip()}): {UDEV_HINT}") \
                    from exc
            raise DeviceError(f"{self.description}: can't open it ({text.strip()}); another program (pylon Viewer?) "
                              "may hold it") from exc
        self._camera = camera
        self.serial = self.serial or info.GetSerialNumber()
        nm = camera.GetNodeMap()
        if self.emulator_images is not None:
            nm.GetNode("TestImageSelector").SetValue("Off")
            nm.GetNode("ImageFileMode").SetValue("On")
            nm.GetNode("ImageFilename").SetValue(self.emulator_images)
        if self._roi is not None:
            nm.GetNode("Width").SetValue(int(self._roi[0]))
            nm.GetNode("Height").SetValue(int(self._roi[1]))
        tick = nm.GetNode("GevTimestampTickFrequency")
        self._tick_hz = float(tick.GetValue()) if tick is not None and tick.IsReadable() else 1e9
        gige = "GigE" in info.GetDeviceClass()
        self._counter = FrameCounter(modulus=65535 if gige else 2**64)

    def close(self) -> None:
        camera, self._camera = self._camera, None
        if camera is None:
            return
        try:
            if camera.IsGrabbing():
                camera.StopGrabbing()
        finally:
            camera.Close()
            camera.DestroyDevice()

    def configure(self, settings: CameraSettings | None = None) -> None:
        settings = self._checked_settings(settings)
        apply_sfnc(PylonFeatures(self._camera.GetNodeMap()), settings, pixel_format=self.pixel_format,
                   trigger_source=self.trigger_source, trigger_activation=self.trigger_activation,
                   who=self.description)
        self._settings = settings

    def start(self) -> None:
        self._check_start()
        self._counter.reset()
        self.lost_frames = 0
        self._camera.StartGrabbing(self._pylon.GrabStrategy_OneByOne)

    def stop(self) -> None:
        self._require("stop()")
        if self._camera.IsGrabbing():
            self._camera.StopGrabbing()

    def trigger(self) -> None:
        """Start an exposure now (software trigger mode)."""
        self._check_trigger()
        pylon = self._pylon
        if not self._camera.WaitForFrameTriggerReady(1000, pylon.TimeoutHandling_Return):
            raise DeviceTimeout(f"{self.description}: not ready for a trigger within 1 s (still exposing?)")
        self._camera.ExecuteSoftwareTrigger()

    def read(self, timeout_s: float = 1.0) -> Frame:
        """The next frame, waiting up to ``timeout_s``; a frame the camera failed to deliver leaves an index gap."""
        timeout_s = self._checked_timeout(timeout_s)
        pylon = self._pylon
        deadline = self._clock() + timeout_s
        lost = 0
        while True:
            remaining_ms = max(0, int((deadline - self._clock()) * 1000))
            result = self._camera.RetrieveResult(remaining_ms, pylon.TimeoutHandling_Return)
            if result is None or not result.IsValid():
                raise DeviceTimeout(f"{self.description}: no frame within {timeout_s:g} s "
                                    f"(trigger mode {self._settings.trigger_mode.value})")
            arrived = self._clock()
            try:
                if not result.GrabSucceeded():
                    lost += 1
                    self.lost_frames += 1
                    continue
                image = to_uint8(result.GetArray(), self.pixel_format)
                block = int(result.GetBlockID())
                skipped = int(result.GetNumberOfSkippedImages())
                stamp = int(result.GetTimeStamp())
            finally:
                result.Release()
            exposure_s = self._settings.exposure_us * 1e-6
            index = self._counter.index(None if block == _NO_BLOCK_ID else block, skipped + lost)
            timestamp = stamp / self._tick_hz if stamp else arrived - exposure_s
            image.setflags(write=False)
            return Frame(image=image, trigger_index=index, timestamp=timestamp,
                         exposure_us=float(self._settings.exposure_us))
