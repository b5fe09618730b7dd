"""Report framing of the DLPC350's USB HID protocol (DLPU010 section 1.2, "USB interface").

Every transfer is one 64-byte HID report; hidapi's ``write`` takes the report
ID (always 0) in front, so an output report is 65 bytes. A request is::

    byte 0      flags     bit 7: 1 = read, 0 = write
                          bit 6: 1 = the host wants a reply
                          bit 5: error (set by the controller in a reply)
                          bits 4..3 reserved, bits 2..0 destination (0 = projector control)
    byte 1      sequence  echoed in the reply
    bytes 2..3  length    of the payload, little-endian
    bytes 4..   payload   the 16-bit command CMD2 << 8 | CMD3, least significant byte first
                          (so CMD3, then CMD2), then the command's data

A payload longer than 60 bytes continues in further 64-byte reports of raw
payload bytes (no header). A reply has the same header (flags as sent, plus
the error bit; the sequence as sent; the length of its data) followed by the
data; writes sent with the reply bit get an acknowledgement whose error bit
says whether the command failed. Multi-byte parameters are little-endian.
"""

from __future__ import annotations

from dataclasses import dataclass

from rig.devices import DeviceError
from rig.hardware.dlpc350.commands import Command

__all__ = ["VENDOR_ID", "PRODUCT_ID", "REPORT_SIZE", "FLAG_READ", "FLAG_REPLY", "FLAG_ERROR", "DLPC350ProtocolError",
           "Reply", "encode_request", "decode_reply_header"]

VENDOR_ID = 0x0451  #: Texas Instruments
PRODUCT_ID = 0x6401  #: DLPC350 (LightCrafter 4500)
REPORT_SIZE = 64  #: bytes of one HID report, without the report ID

FLAG_READ = 0x80
FLAG_REPLY = 0x40
FLAG_ERROR = 0x20
_FIRST_PAYLOAD = REPORT_SIZE - 4  # payload bytes in the first report, after the 4-byte header


class DLPC350ProtocolError(DeviceError):
    """A reply that doesn't fit the protocol (wrong sequence byte, short packet, bad length)."""


def encode_request(command: Command, data: bytes = b"", *, read: bool, reply: bool = True,
                   sequence: int = 0) -> list[bytes]:
    """The HID output reports of one request.

    Parameters
    ----------
    command : Command
    data : bytes, the command's parameters (for a read, any it takes).
    read : True for a read, False for a write.
    reply : ask the controller to answer (reads always do).
    sequence : 0..255, echoed in the reply.

    Returns
    -------
    list of bytes, each 65 long: report ID 0, then the 64-byte report.
    """
    data = bytes(data)
    if not 0 <= sequence <= 0xFF:
        raise ValueError(f"sequence: expected 0..255, got {sequence}")
    payload = bytes([command.cmd3, command.cmd2]) + data
    if len(payload) > 0xFFFF:
        raise ValueError(f"data: expected at most {0xFFFF - 2} bytes, got {len(data)}")
    flags = (FLAG_READ if read else 0) | (FLAG_REPLY if (reply or read) else 0)
    header = bytes([flags, sequence, len(payload) & 0xFF, len(payload) >> 8])
    chunks = [header + payload[:_FIRST_PAYLOAD]]
    rest = payload[_FIRST_PAYLOAD:]
    chunks += [rest[i:i + REPORT_SIZE] for i in range(0, len(rest), REPORT_SIZE)]
    return [b"\x00" + c.ljust(REPORT_SIZE, b"\x00") for c in chunks]


@dataclass(frozen=True)
class Reply:
    """A decoded reply: its flags, sequence byte and data."""

    flags: int
    sequence: int
    data: bytes

    @property
    def error(self) -> bool:
        return bool(self.flags & FLAG_ERROR)


def decode_reply_header(report: bytes) -> tuple[int, int, int]:
    """(flags, sequence, length) of the first report of a reply (64 bytes, no report ID)."""
    report = bytes(report)
    if len(report) < 4:
        raise DLPC350ProtocolError(f"reply: expected a {REPORT_SIZE}-byte report, got {len(report)} bytes")
    return report[0], report[1], report[2] | (report[3] << 8)
