"""The TI DLP LightCrafter 4500 (DLPC350 controller) over USB HID.

The protocol follows TI's *DLPC350 Programmer's Guide* (DLPU010), section 1.2
"USB interface", cross-checked with TI's LightCrafter 4500 control software
(``dlpc350_api.cpp``, ``dlpc350_usb.cpp``). From the wire up:

- :mod:`~rig.hardware.dlpc350.commands`: the command table (:class:`Command`, :class:`Commands`);
- :mod:`~rig.hardware.dlpc350.framing`: a request as 64-byte HID reports, and the reply's header;
- :mod:`~rig.hardware.dlpc350.registers`: the settings the commands carry (pattern LUT entries,
  trigger outputs, LUT control, the enums);
- :mod:`~rig.hardware.dlpc350.status`: the status bytes and the LUT validation result, decoded;
- :mod:`~rig.hardware.dlpc350.transport`: :class:`HidTransport`, and hidapi's (:class:`HidapiTransport`);
- :mod:`~rig.hardware.dlpc350.client`: :class:`DLPC350`, the commands over a transport;
- :mod:`~rig.hardware.dlpc350.projector`: :class:`DLPC350Projector`, the controller as a
  :class:`rig.devices.Projector`;
- :mod:`~rig.hardware.dlpc350.emulator`: :class:`EmulatedDLPC350`, a model of the controller, and
  :class:`EmulatedHidTransport`, the in-process transport to it (dry runs and tests).

The DLPC350 shows one 24-bit frame (912 x 1140, from its flash or from the
video port) as a sequence of bit planes. Three 8-bit patterns take the green,
red and blue planes in that order (pattern numbers 0, 1, 2 of the pattern
LUT; :func:`rig.patterns.pack_dlpc350` packs them). Each pattern has its own
LUT entry, so TRIG_OUT_1 pulses at the start of every pattern; TRIG_OUT_2
pulses once per sequence.

Examples
--------
With the emulated controller:

>>> from rig.patterns import PatternSpec, fringe_patterns
>>> from rig.devices import PatternSequence
>>> device = EmulatedDLPC350()
>>> with DLPC350Projector(EmulatedHidTransport(device), flash_images=(0,)) as projector:
...     projector.configure(fringe_patterns(PatternSpec()), PatternSequence())
...     projector.start()
...     device.main_status & 0x02  # sequencer running
2
"""

from rig.hardware.dlpc350.client import DLPC350
from rig.hardware.dlpc350.commands import Command, Commands, DLPC350CommandError
from rig.hardware.dlpc350.emulator import EmulatedDLPC350, EmulatedHidTransport, ShownPattern
from rig.hardware.dlpc350.framing import (
    PRODUCT_ID,
    REPORT_SIZE,
    VENDOR_ID,
    DLPC350ProtocolError,
    Reply,
    decode_reply_header,
    encode_request,
)
from rig.hardware.dlpc350.projector import DLPC350Projector, pattern_lut
from rig.hardware.dlpc350.registers import (
    BLACK_FILL_US,
    DMD_SIZE,
    MIN_EXPOSURE_US,
    DisplayMode,
    InputSource,
    Leds,
    LutControl,
    LutTrigger,
    PatternLutEntry,
    PatternSource,
    PatternTriggerMode,
    PortWidth,
    SequenceAction,
    TriggerOutput,
)
from rig.hardware.dlpc350.status import HardwareStatus, MainStatus, Status, SystemStatus, ValidationResult
from rig.hardware.dlpc350.transport import HidapiTransport, HidTransport

__all__ = [
    "VENDOR_ID",
    "PRODUCT_ID",
    "REPORT_SIZE",
    "DMD_SIZE",
    "MIN_EXPOSURE_US",
    "BLACK_FILL_US",
    "Command",
    "Commands",
    "DLPC350CommandError",
    "DLPC350ProtocolError",
    "Reply",
    "encode_request",
    "decode_reply_header",
    "DisplayMode",
    "InputSource",
    "PortWidth",
    "PatternSource",
    "PatternTriggerMode",
    "LutTrigger",
    "Leds",
    "SequenceAction",
    "PatternLutEntry",
    "TriggerOutput",
    "LutControl",
    "HardwareStatus",
    "SystemStatus",
    "MainStatus",
    "Status",
    "ValidationResult",
    "HidTransport",
    "HidapiTransport",
    "DLPC350",
    "DLPC350Projector",
    "pattern_lut",
    "EmulatedDLPC350",
    "EmulatedHidTransport",
    "ShownPattern",
]
