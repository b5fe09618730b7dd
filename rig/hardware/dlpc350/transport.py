"""Moving HID reports to and from the DLPC350: the :class:`HidTransport` interface and hidapi's."""

from __future__ import annotations

import math
import re
from typing import Protocol, runtime_checkable

from rig.devices import DeviceError
from rig.hardware.dlpc350.framing import PRODUCT_ID, REPORT_SIZE, VENDOR_ID
from rig.hardware.errors import UDEV_HINT, DeviceDisconnected, DeviceNotFound, DevicePermissionError, MissingBackend

__all__ = ["HidTransport", "HidapiTransport"]


@runtime_checkable
class HidTransport(Protocol):
    """Moves 64-byte HID reports to and from one device."""

    @property
    def description(self) -> str:
        """Which device, for messages."""
        ...

    @property
    def is_open(self) -> bool: ...

    def open(self) -> None:
        """Open the device; :class:`DeviceNotFound` or :class:`DevicePermissionError` say why not."""
        ...

    def close(self) -> None: ...

    def write(self, report: bytes) -> None:
        """Send one output report (65 bytes: report ID 0 + 64); :class:`DeviceDisconnected` if it's gone."""
        ...

    def read(self, timeout_s: float) -> bytes | None:
        """The next input report (64 bytes), or None when nothing came within ``timeout_s``."""
        ...

    def reset(self) -> None:
        """Reset the device's USB port (it re-enumerates); the transport is closed afterwards."""
        ...


# hidapi's libusb backend names a device "bus:address:interface" in hex, e.g. b"0001:000a:00"
_LIBUSB_PATH = re.compile(rb"^([0-9a-fA-F]{4}):([0-9a-fA-F]{4}):([0-9a-fA-F]{2})$")


class HidapiTransport:
    """The DLPC350's HID interface through hidapi (the ``hidapi`` package: ``pip install hidapi``).

    Parameters
    ----------
    vendor_id, product_id : USB ids (default the DLPC350's 0x0451:0x6401).
    serial : USB serial number to choose one projector of several; None takes the first.
    module : the ``hid`` module (for tests); default imported when opening.
    """

    def __init__(self, vendor_id: int = VENDOR_ID, product_id: int = PRODUCT_ID, serial: str | None = None,
                 module=None):
        self.vendor_id, self.product_id, self.serial = int(vendor_id), int(product_id), serial
        self._module = module
        self._device = None
        self._info: dict | None = None

    @property
    def description(self) -> str:
        s = f" serial {self.serial}" if self.serial else ""
        return f"DLPC350 (USB {self.vendor_id:04x}:{self.product_id:04x}{s})"

    @property
    def is_open(self) -> bool:
        return self._device is not None

    def _hid(self):
        if self._module is None:
            try:
                import hid  # noqa: PLC0415 (imported when used)
            except ImportError as exc:
                raise MissingBackend(f"DLPC350: the hidapi package (a core dependency) can't be imported ({exc}): "
                                     "reinstall facetrack (pip install -e .), or pip install hidapi") from exc
            self._module = hid
        return self._module

    def open(self) -> None:
        if self._device is not None:
            return
        hid = self._hid()
        found = list(hid.enumerate(self.vendor_id, self.product_id))
        # the LightCrafter 4500's command interface is interface 0
        found = [d for d in found if d.get("interface_number", 0) in (0, -1)] or found
        candidates = [d for d in found if not self.serial or (d.get("serial_number") or "") == self.serial]
        if not candidates:
            others = ", ".join(sorted(str(d.get("serial_number") or "?") for d in found))
            where = f"; projectors found: serial {others}" if others else \
                ". Is the LightCrafter 4500 powered and its USB cable plugged in? `rig devices` lists the USB " \
                "devices this machine sees"
            raise DeviceNotFound(f"{self.description}: not found{where}")
        info = candidates[0]
        try:
            if hasattr(hid, "device"):  # cython-hidapi
                device = hid.device()
                device.open_path(info["path"])
            else:  # the ctypes "hid" package
                device = hid.Device(path=info["path"])
        except (OSError, IOError) as exc:
            raise _open_failure(self.description, info.get("path", b""), exc) from exc
        self._device, self._info = device, info

    def close(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            device.close()

    def _require(self):
        if self._device is None:
            raise DeviceDisconnected(f"{self.description}: not open")
        return self._device

    def write(self, report: bytes) -> None:
        device = self._require()
        try:
            n = device.write(bytes(report))
        except (OSError, IOError, ValueError) as exc:
            self.close()
            raise DeviceDisconnected(f"{self.description}: write failed ({exc}); was it unplugged?") from exc
        if n is not None and n < 0:
            self.close()
            raise DeviceDisconnected(f"{self.description}: write failed; was it unplugged?")

    def read(self, timeout_s: float) -> bytes | None:
        device = self._require()
        ms = max(1, int(math.ceil(timeout_s * 1000)))
        try:
            data = device.read(REPORT_SIZE, ms)  # both hidapi bindings: (max_length, timeout in ms)
        except (OSError, IOError, ValueError) as exc:
            self.close()
            raise DeviceDisconnected(f"{self.description}: read failed ({exc}); was it unplugged?") from exc
        if not data:
            return None
        return bytes(data)

    def reset(self) -> None:
        from rig.hardware.usb import reset_usb_device  # noqa: PLC0415 (pyusb is optional)

        self.close()
        reset_usb_device(self.vendor_id, self.product_id, serial=self.serial)


def _open_failure(description: str, path, exc: Exception) -> DeviceError:
    """The error for a device that enumerates but won't open: permissions, or busy."""
    from rig.hardware.usb import node_access  # noqa: PLC0415

    path = path if isinstance(path, bytes) else str(path).encode()
    nodes = []
    m = _LIBUSB_PATH.match(path)
    if m:
        nodes.append(f"/dev/bus/usb/{int(m.group(1), 16):03d}/{int(m.group(2), 16):03d}")
    elif path.startswith(b"/dev/"):
        nodes.append(path.decode(errors="replace"))
    denied = [n for n in nodes if node_access(n).exists and not node_access(n).read_write]
    if denied:
        return DevicePermissionError(f"{description}: permission denied on {', '.join(denied)}: {UDEV_HINT}")
    if isinstance(exc, PermissionError) or "ermission" in str(exc):
        return DevicePermissionError(f"{description}: permission denied: {UDEV_HINT}")
    return DeviceError(f"{description}: could not open it ({exc}). Another program (TI's LightCrafter GUI, "
                       f"another rig process) may hold it; if not, this user may lack access: {UDEV_HINT}")
