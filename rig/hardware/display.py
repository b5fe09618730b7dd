"""A projector driven as a display, and the video output that feeds it.

Two uses:

- the DLPC350 in pattern mode with the *video* source takes its 24-bit
  frame from the video port: a :class:`VideoOutput` shows the packed frame
  there (:class:`rig.hardware.dlpc350.DLPC350Projector`);
- any projector used as a plain monitor (a LightCrafter in video mode, an
  office projector) with a camera that has no trigger input (UVC): the
  :class:`DisplayProjector` shows one pattern per :meth:`~DisplayProjector.trigger`
  and the camera takes the first frame exposed after the display has
  settled (:func:`capture_software_synced`). This is slow (a few display
  frames per pattern) but needs no trigger wiring.

:class:`FramebufferOutput` writes to a Linux framebuffer (``/dev/fbN``), so
no window system or GUI toolkit is involved.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from rig.devices import ContextDevice, DeviceError, Frame, PatternSequence, TriggerMode

__all__ = ["VideoOutput", "FramebufferOutput", "DisplayProjector", "capture_software_synced"]


@runtime_checkable
class VideoOutput(Protocol):
    """Shows full-screen frames on the display the projector is connected to."""

    @property
    def frame_period_us(self) -> float | None:
        """Refresh period of the display, µs (None when unknown)."""
        ...

    def show(self, frame: np.ndarray) -> None:
        """Show ``frame``: (H, W, 3) uint8 RGB, or (H, W) uint8 gray, at the top-left of the screen."""
        ...


class FramebufferOutput:
    """A Linux framebuffer device as a :class:`VideoOutput`.

    Parameters
    ----------
    device : the framebuffer node, e.g. ``/dev/fb1`` for the projector's output.
    refresh_hz : the display's refresh rate (the framebuffer doesn't tell).
    sysfs_root : where ``class/graphics/fbN`` is (tests point it elsewhere).

    Supported layouts: 32 bits per pixel (bytes B, G, R, X: XRGB8888 little-endian),
    24 (B, G, R) and 16 (RGB565), as read from sysfs.
    """

    def __init__(self, device: str | os.PathLike = "/dev/fb1", refresh_hz: float = 60.0,
                 sysfs_root: str | os.PathLike = "/sys"):
        self.device = Path(device)
        refresh_hz = float(refresh_hz)
        if not (refresh_hz > 0 and math.isfinite(refresh_hz)):
            raise ValueError(f"refresh_hz: expected > 0, got {refresh_hz}")
        self.refresh_hz = refresh_hz
        info = Path(sysfs_root) / "class" / "graphics" / self.device.name
        try:
            w, h = (int(v) for v in (info / "virtual_size").read_text().strip().split(","))
            self.bits_per_pixel = int((info / "bits_per_pixel").read_text())
            self.stride = int((info / "stride").read_text())
        except (OSError, ValueError) as exc:
            raise DeviceError(f"framebuffer {self.device}: can't read its geometry from {info} ({exc}); "
                              "is it the projector's framebuffer?") from exc
        if self.bits_per_pixel not in (16, 24, 32):
            raise DeviceError(f"framebuffer {self.device}: {self.bits_per_pixel} bits per pixel, expected 16, 24 or 32")
        self.size = (w, h)

    @property
    def frame_period_us(self) -> float:
        return 1e6 / self.refresh_hz

    def encode(self, frame: np.ndarray) -> np.ndarray:
        """(H, stride) uint8: ``frame`` in the framebuffer's pixel layout, rows padded to the stride."""
        f = np.asarray(frame)
        if f.ndim == 2:
            f = np.repeat(f[..., None], 3, axis=2)
        w, h = self.size
        if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3 or f.shape[0] > h or f.shape[1] > w:
            raise ValueError(f"frame: expected (H, W, 3) or (H, W) uint8 within {w}x{h}, got {f.shape} {f.dtype}")
        r, g, b = f[..., 0], f[..., 1], f[..., 2]
        if self.bits_per_pixel == 32:
            px = np.stack([b, g, r, np.zeros_like(r)], axis=-1).reshape(f.shape[0], -1)
        elif self.bits_per_pixel == 24:
            px = np.stack([b, g, r], axis=-1).reshape(f.shape[0], -1)
        else:
            v = ((r.astype(np.uint16) >> 3) << 11) | ((g.astype(np.uint16) >> 2) << 5) | (b.astype(np.uint16) >> 3)
            px = v.astype("<u2").view(np.uint8).reshape(f.shape[0], -1)
        out = np.zeros((f.shape[0], self.stride), np.uint8)
        out[:, :px.shape[1]] = px
        return out

    def show(self, frame: np.ndarray) -> None:
        rows = self.encode(frame)
        try:
            with open(self.device, "r+b", buffering=0) as fb:
                fb.write(rows.tobytes())
        except PermissionError as exc:
            raise DeviceError(f"framebuffer {self.device}: permission denied; add the user to the video group "
                              "(sudo usermod -aG video $USER)") from exc
        except OSError as exc:
            raise DeviceError(f"framebuffer {self.device}: {exc}") from exc


class DisplayProjector(ContextDevice):
    """A projector used as a monitor, implementing :class:`rig.devices.Projector` in software trigger mode.

    Each :meth:`trigger` shows the next pattern on ``output``; the projector
    has no trigger output, so the camera is synchronized in software
    (:func:`capture_software_synced`). Internal timing isn't offered: a
    display can't promise when a frame lands.

    Parameters
    ----------
    output : VideoOutput
    size : (width, height) of the projector, pixels.
    clock : callable returning seconds (default ``time.monotonic``, the clock of V4L2 timestamps).
    """

    def __init__(self, output: VideoOutput, size: tuple[int, int], clock: Callable[[], float] = time.monotonic):
        if not isinstance(output, VideoOutput):
            raise TypeError(f"output: expected a VideoOutput, got {type(output).__name__}")
        self.output = output
        self._size = (int(size[0]), int(size[1]))
        self._clock = clock
        self._connected = False
        self._patterns = None
        self._sequence = None
        self._running = False
        self._next = 0
        self.last_shown: tuple[int, float] | None = None  #: (pattern index, time it was sent)

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._running = False
        self._connected = False

    def configure(self, patterns: np.ndarray, sequence: PatternSequence | None = None) -> None:
        if not self._connected:
            raise DeviceError("projector: configure() needs a connected projector, call connect() first")
        if self._running:
            raise DeviceError("projector: configure() while running, call stop() first")
        sequence = sequence or PatternSequence(trigger_mode=TriggerMode.software)
        if sequence.trigger_mode is not TriggerMode.software:
            raise ValueError("sequence.trigger_mode: a projector driven as a display only shows a pattern per "
                             "trigger(); expected software")
        p = np.asarray(patterns)
        w, h = self._size
        if p.ndim != 3 or p.shape[1:] != (h, w) or p.dtype != np.uint8 or len(p) < 1:
            raise ValueError(f"patterns: expected (N, {h}, {w}) uint8 with N >= 1, got {p.shape} {p.dtype}")
        p = p.copy()
        p.setflags(write=False)
        self._patterns, self._sequence = p, sequence

    def start(self) -> None:
        if self._patterns is None:
            raise DeviceError("projector: start() before configure()")
        if self._running:
            raise DeviceError("projector: start() while already running")
        self._running, self._next = True, 0

    def stop(self) -> None:
        self._running = False

    def trigger(self) -> None:
        """Show the next pattern now."""
        if not self._running:
            raise DeviceError("projector: trigger() needs a started projector")
        n = len(self._patterns)
        if not self._sequence.repeat and self._next >= n:
            raise DeviceError("projector: the sequence was shown once (repeat=False) and has ended")
        k = self._next % n
        self.output.show(self._patterns[k])
        self.last_shown = (k, self._clock())
        self._next += 1


def capture_software_synced(projector: DisplayProjector, camera, n_frames: int, timeout_s: float = 2.0) -> list[Frame]:
    """Show patterns one at a time and take, for each, the first camera frame exposed after it settled.

    ``camera`` is in software trigger mode: its ``trigger()`` marks the
    moment from which a frame counts (:class:`rig.hardware.uvc.UVCCamera`
    adds the display's settling time). Returns the frames in order, each with
    the ``pattern_index`` it shows.
    """
    frames = []
    for _ in range(int(n_frames)):
        projector.trigger()
        camera.trigger()
        frame = camera.read(timeout_s)
        frames.append(dataclasses.replace(frame, pattern_index=projector.last_shown[0]))
    return frames
