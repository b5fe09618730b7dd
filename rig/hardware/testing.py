"""Test doubles of the hardware backends: what only tests need, kept out of the drivers.

:class:`FakeHidTransport` is the DLPC350's in-process transport
(:class:`~rig.hardware.dlpc350.emulator.EmulatedHidTransport`) with the faults
a test injects: a projector that isn't plugged in or may not be opened, a
cable pulled and plugged back, a controller that stops answering until one or
more USB resets (or for good), replies queued by hand, and a record of every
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
    :meth:`replug`, and :meth:`stop_answering` (the LightCrafter hang).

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
        self._hung_for: int | None = 0  # resets still needed to clear a hang (None: it never clears)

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

    def stop_answering(self, resets_needed: int | None = 1) -> None:
        """The LightCrafter 4500 hang, now: the controller answers nothing and shows no pattern.

        ``resets_needed`` USB port resets clear it (the controller then reboots, as after
        power-up); None: no reset does (it needs a power cycle).
        """
        if self.device is None or not hasattr(self.device, "stop_answering"):
            raise ValueError("device: stop_answering() needs an emulated controller behind the transport")
        if resets_needed is not None and resets_needed < 1:
            raise ValueError(f"resets_needed: expected an integer >= 1 or None, got {resets_needed!r}")
        self._hung_for = resets_needed
        self.device.stop_answering()

    def reset(self) -> None:
        if not self.present:
            raise DeviceNotFound(f"{self.description}: not found, nothing to reset")
        self.resets += 1
        hung = self.device is not None and getattr(self.device, "answering", True) is False
        if hung and self._hung_for is not None:
            self._hung_for = max(0, self._hung_for - 1)
        if hung and (self._hung_for is None or self._hung_for > 0):
            self._open = False  # the port was reset; the controller stays hung
            self._queued.clear()
            return
        super().reset()
