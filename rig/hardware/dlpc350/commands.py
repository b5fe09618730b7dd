"""The DLPC350's USB commands: the CMD2 and CMD3 bytes of each (DLPU010 command table)."""

from __future__ import annotations

from typing import NamedTuple

from rig.devices import DeviceError

__all__ = ["Command", "Commands", "DLPC350CommandError"]


class Command(NamedTuple):
    """One DLPC350 USB command: the guide's CMD2 and CMD3 bytes."""

    name: str
    cmd2: int
    cmd3: int

    @property
    def code(self) -> int:
        """The 16-bit command, CMD2 << 8 | CMD3."""
        return (self.cmd2 << 8) | self.cmd3

    def __str__(self) -> str:
        return f"{self.name} (0x{self.cmd2:02X} 0x{self.cmd3:02X})"


class Commands:
    """The commands this driver uses (DLPU010 command table, USB CMD2 CMD3)."""

    POWER_CONTROL = Command("power control", 0x02, 0x00)
    VERSION = Command("version", 0x02, 0x05)
    SOFTWARE_RESET = Command("software reset", 0x08, 0x02)
    LED_CURRENT = Command("LED current", 0x0B, 0x01)
    INPUT_SOURCE = Command("input source selection", 0x1A, 0x00)
    LED_ENABLE = Command("LED enable", 0x1A, 0x07)
    HARDWARE_STATUS = Command("hardware status", 0x1A, 0x0A)
    SYSTEM_STATUS = Command("system status", 0x1A, 0x0B)
    MAIN_STATUS = Command("main status", 0x1A, 0x0C)
    LUT_VALIDATE = Command("pattern LUT validation", 0x1A, 0x1A)
    DISPLAY_MODE = Command("display mode selection", 0x1A, 0x1B)
    TRIGGER_OUT1 = Command("trigger out 1 control", 0x1A, 0x1D)
    TRIGGER_OUT2 = Command("trigger out 2 control", 0x1A, 0x1E)
    PATTERN_SOURCE = Command("pattern display data input source", 0x1A, 0x22)
    PATTERN_TRIGGER_MODE = Command("pattern trigger mode", 0x1A, 0x23)
    PATTERN_START_STOP = Command("pattern display start/stop", 0x1A, 0x24)
    EXPOSURE_FRAME_PERIOD = Command("pattern exposure and frame period", 0x1A, 0x29)
    LUT_CONTROL = Command("pattern display LUT control", 0x1A, 0x31)
    MAILBOX_ADDRESS = Command("pattern display LUT offset pointer", 0x1A, 0x32)
    MAILBOX_CONTROL = Command("pattern display LUT access control", 0x1A, 0x33)
    MAILBOX_DATA = Command("pattern display LUT data", 0x1A, 0x34)
    IMAGES_IN_FLASH = Command("number of images in flash", 0x1A, 0x42)
    FIRMWARE_TAG = Command("firmware tag", 0x1A, 0xFF)

    @classmethod
    def by_code(cls) -> dict[int, Command]:
        return {c.code: c for c in vars(cls).values() if isinstance(c, Command)}


class DLPC350CommandError(DeviceError):
    """The controller answered with the error flag: unknown command, or one that failed."""

    def __init__(self, command: Command, message: str):
        super().__init__(message)
        self.command = command
