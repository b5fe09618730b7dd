"""Errors of the hardware backends, all :class:`rig.devices.DeviceError`."""

from __future__ import annotations

from rig.devices import DeviceError

__all__ = ["DeviceNotFound", "DevicePermissionError", "DeviceDisconnected", "MissingBackend", "UDEV_HINT"]

#: What to do when a USB device node can't be opened.
UDEV_HINT = ("install the udev rules: sudo cp deploy/udev/60-facetrack.rules /etc/udev/rules.d/ && "
             "sudo udevadm control --reload-rules && sudo udevadm trigger, then unplug and replug the device "
             "(and add your user to the plugdev group: sudo usermod -aG plugdev $USER, then log in again)")


class DeviceNotFound(DeviceError):
    """No device matches what was asked for (not plugged in, not powered, wrong serial)."""


class DevicePermissionError(DeviceError, PermissionError):
    """The device is there, but this user may not open it."""


class DeviceDisconnected(DeviceError, ConnectionError):
    """The device went away while in use (unplugged, reset, crashed)."""


class MissingBackend(DeviceError, ImportError):
    """The vendor library a backend needs isn't installed."""
