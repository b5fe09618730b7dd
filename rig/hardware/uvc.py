"""UVC webcams through OpenCV's ``VideoCapture`` (extra ``uvc``: nothing beyond the base install).

**Limit: a UVC camera has no trigger input.** It free-runs at its own frame
rate, so it can't expose once per projector pattern. :class:`UVCCamera`
therefore offers two modes:

- ``internal``: free-running frames, numbered by their timestamps (a frame
  period missing between two timestamps counts as a lost frame);
- ``software``: for a projector driven as a display
  (:class:`rig.hardware.display.DisplayProjector`). :meth:`UVCCamera.trigger`
  marks the moment a pattern was sent; :meth:`UVCCamera.read` skips frames
  whose exposure began before that moment plus ``settle_s`` (the display's
  latency and the projector's frame) and returns the first one after.
  :func:`rig.hardware.display.capture_software_synced` runs the pattern
  sequence this way. It costs a few camera frames per pattern, and anything
  that moves between patterns moves by that much more than on a triggered
  rig.

External trigger mode is refused with an error saying so.

Timestamps come from the V4L2 buffer (``CAP_PROP_POS_MSEC``: the kernel's
monotonic clock, the same as ``time.monotonic``) when the backend gives
them, otherwise from the host clock when the frame arrived, minus the
exposure.
"""

from __future__ import annotations

import math
import re
import time
from typing import Callable

import numpy as np

from rig.devices import CameraBase, CameraSettings, DeviceError, DeviceTimeout, Frame, TriggerMode
from rig.hardware.errors import DeviceNotFound, DevicePermissionError

__all__ = ["UVCCamera"]


class UVCCamera(CameraBase):
    """A UVC camera as a :class:`rig.devices.Camera` (internal or software-synchronized mode only).

    Parameters
    ----------
    device : /dev/videoN index, a device path, or anything ``cv2.VideoCapture`` opens (a file, an image
        sequence such as ``img_%02d.png``).
    size : (width, height) to ask for, or None for the camera's default.
    settle_s : software mode: how long after :meth:`trigger` a frame's exposure must start to count.
    capture : factory ``(source, api) -> VideoCapture`` (for tests); default ``cv2.VideoCapture``.
    clock : host clock, seconds (default ``time.monotonic``).
    dev_root : where the /dev/videoN nodes are (for the permission check).
    """

    def __init__(self, device: int | str = 0, *, size: tuple[int, int] | None = None, settle_s: float = 0.06,
                 capture: Callable | None = None, clock: Callable[[], float] = time.monotonic, dev_root: str = "/dev"):
        self.device = device
        self._size_request = size
        settle_s = float(settle_s)
        if not (settle_s >= 0 and math.isfinite(settle_s)):
            raise ValueError(f"settle_s: expected a finite time >= 0, got {settle_s}")
        self.settle_s = settle_s
        self._capture_factory = capture
        self._clock = clock
        self._dev_root = dev_root
        self._cap = None
        self._settings: CameraSettings | None = None
        self._running = False
        self._armed_at: float | None = None
        self._t0: float | None = None
        self._count = 0
        self._last_index = -1
        self.exposure_us: float | None = None  #: the exposure the driver reports after configure(), µs

    @property
    def description(self) -> str:
        return f"uvc camera {self.device}"

    @property
    def is_connected(self) -> bool:
        return self._cap is not None

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the camera's images; the requested size, or (0, 0), until connected."""
        if self._cap is None:
            return tuple(self._size_request) if self._size_request is not None else (0, 0)
        import cv2  # noqa: PLC0415

        return int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))

    @property
    def is_acquiring(self) -> bool:
        return self._running

    def _node(self) -> str | None:
        if isinstance(self.device, int):
            return f"{self._dev_root}/video{self.device}"
        if isinstance(self.device, str) and re.fullmatch(r"/dev/video\d+", self.device):
            return self.device
        return None

    def connect(self) -> None:
        if self._cap is not None:
            return
        import cv2  # noqa: PLC0415

        factory = self._capture_factory or cv2.VideoCapture
        node = self._node()
        api = cv2.CAP_V4L2 if node is not None else cv2.CAP_ANY
        cap = factory(self.device, api)
        if not cap.isOpened():
            cap.release()
            if node is not None:
                from rig.hardware.usb import node_access  # noqa: PLC0415

                access = node_access(node)
                if access.exists and not access.read_write:
                    raise DevicePermissionError(f"{self.description}: permission denied on {access.describe()}: add "
                                                "the user to the video group (sudo usermod -aG video $USER)")
                if not access.exists:
                    raise DeviceNotFound(f"{self.description}: {node} doesn't exist; is the camera plugged in? "
                                         "`rig devices` lists the USB cameras")
            raise DeviceNotFound(f"{self.description}: OpenCV can't open it")
        if self._size_request is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(self._size_request[0]))
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(self._size_request[1]))
        self._cap = cap

    def close(self) -> None:
        cap, self._cap = self._cap, None
        self._running = False
        if cap is not None:
            cap.release()

    def configure(self, settings: CameraSettings | None = None) -> None:
        """Exposure (V4L2 units of 100 µs, manual mode) and frame rate; external triggers are refused."""
        settings = self._checked_settings(settings, default=CameraSettings(trigger_mode=TriggerMode.internal))
        if settings.trigger_mode is TriggerMode.external:
            raise DeviceError(f"{self.description}: a UVC camera has no trigger input, so it can't follow the "
                              "projector's trigger output; use trigger mode software with a projector driven as a "
                              "display (trigger.mode: software in the rig configuration), or a machine-vision camera")
        import cv2  # noqa: PLC0415

        cap = self._cap
        cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1.0)  # V4L2_EXPOSURE_MANUAL
        cap.set(cv2.CAP_PROP_EXPOSURE, settings.exposure_us / 100.0)
        cap.set(cv2.CAP_PROP_FPS, 1e6 / settings.frame_period_us)
        if hasattr(cv2, "CAP_PROP_READ_TIMEOUT_MSEC"):
            cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, 1000.0)
        reported = cap.get(cv2.CAP_PROP_EXPOSURE)
        self.exposure_us = reported * 100.0 if reported and reported > 0 else None
        self._settings = settings

    def start(self) -> None:
        self._check_start()
        self._running = True
        self._armed_at = None
        self._t0 = None
        self._count = 0
        self._last_index = -1

    def stop(self) -> None:
        self._require("stop()")
        self._running = False

    def trigger(self) -> None:
        """Software mode: frames count from now + ``settle_s`` (the pattern was just sent to the display)."""
        self._check_trigger()
        self._armed_at = self._clock() + self.settle_s

    def _grab(self):
        import cv2  # noqa: PLC0415

        if not self._cap.grab():
            return None
        ok, image = self._cap.retrieve()
        if not ok or image is None:
            return None
        arrived = self._clock()
        stamp_ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)
        exposure_s = (self.exposure_us or self._settings.exposure_us) * 1e-6
        start = stamp_ms * 1e-3 - exposure_s if stamp_ms and stamp_ms > 0 else arrived - exposure_s
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        return np.ascontiguousarray(image, dtype=np.uint8), start

    def read(self, timeout_s: float = 1.0) -> Frame:
        """The next frame (software mode: the first whose exposure began after the trigger plus ``settle_s``)."""
        timeout_s = self._checked_timeout(timeout_s)
        software = self._settings.trigger_mode is TriggerMode.software
        if software and self._armed_at is None:
            raise DeviceError("camera: read() in software mode needs a trigger() first")
        deadline = self._clock() + timeout_s
        while True:
            got = self._grab()
            if got is not None:
                image, start = got
                index = self._index(start)
                if not software or start >= self._armed_at:
                    if software:
                        self._armed_at = None
                    image.setflags(write=False)
                    return Frame(image=image, trigger_index=index, timestamp=start,
                                 exposure_us=float(self.exposure_us or self._settings.exposure_us))
            if self._clock() >= deadline:
                what = "after the trigger and settling time" if software else ""
                raise DeviceTimeout(f"{self.description}: no frame {what} within {timeout_s:g} s".replace("  ", " "))

    def _index(self, start: float) -> int:
        """Frame number since start(): from the timestamps when they are regular, else by count."""
        period = self._settings.frame_period_us * 1e-6
        if self._t0 is None:
            self._t0 = start
        index = int(round((start - self._t0) / period))
        if index <= self._last_index:
            index = self._last_index + 1
        self._last_index = index
        self._count += 1
        return index
