"""Test doubles of the hardware backends: what only tests need, kept out of the drivers.

:class:`FakeHidTransport` is the DLPC350's in-process transport
(:class:`~rig.hardware.dlpc350.emulator.EmulatedHidTransport`) with the faults
a test injects: a projector that isn't plugged in or may not be opened, a
cable pulled and plugged back, replies queued by hand, and a record of every
report written. Runtime code (the factory's dry runs) uses the emulated
transport itself.
"""

from __future__ import annotations

from rig.hardware.dlpc350.emulator import EmulatedHidTransport
from rig.hardware.errors import UDEV_HINT, DeviceNotFound, DevicePermissionError

__all__ = ["FakeHidTransport"]


class FakeHidTransport(EmulatedHidTransport):
    """A DLPC350 transport without hardware, with faults to inject.

    It records every output report in :attr:`written`. Replies come from
    ``device`` (an object with ``handle(report) -> list of reports`` and
    ``reset()``, such as :class:`rig.hardware.dlpc350.EmulatedDLPC350`) or,
    without one, from :meth:`queue_reply`. Faults: ``present=False`` (not
    plugged in), ``permitted=False`` (no access), :meth:`unplug`,
    :meth:`replug`, and a device that stops answering.

    Attributes
    ----------
    written : list of bytes, the output reports (65 bytes each) in order.
    opens, resets : int, how often it was opened and reset.
    """

    _kind = "fake"

    def __init__(self, device=None, *, present: bool = True, permitted: bool = True, serial: str | None = None):
        super().__init__(device, serial=serial)
        self.present, self.permitted = present, permitted
        self.written: list[bytes] = []
        self.resets = 0
        self.opens = 0

    def open(self) -> None:
        if not self.present:
            raise DeviceNotFound(
                f"{self.description}: not found. Is the LightCrafter 4500 powered and its USB cable plugged in? "
                "`rig devices` lists the USB devices this machine sees")
        if not self.permitted:
            raise DevicePermissionError(f"{self.description}: permission denied on /dev/bus/usb/001/002: {UDEV_HINT}")
        super().open()
        self.opens += 1

    def unplug(self) -> None:
        """The cable is pulled: I/O fails and the device can't be opened until :meth:`replug`."""
        self.present = False
        self.close()

    def replug(self) -> None:
        self.present = True
        if self.device is not None and hasattr(self.device, "power_on"):
            self.device.power_on()

    def queue_reply(self, report: bytes) -> None:
        """Answer the next read with ``report`` (64 bytes, or shorter, zero-padded)."""
        self._queue(report)

    def write(self, report: bytes) -> None:
        super().write(report)
        self.written.append(bytes(report))

    def reset(self) -> None:
        if not self.present:
            raise DeviceNotFound(f"{self.description}: not found, nothing to reset")
        self.resets += 1
        super().reset()
