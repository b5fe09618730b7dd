"""Hardware backends of the rig's devices (see :mod:`rig.devices` for the interface).

- :mod:`rig.hardware.dlpc350`: the TI DLP LightCrafter 4500 (DLPC350
  controller) over USB HID: report framing, commands, status, the hidapi
  transport, the command client, the projector, and a model of the
  controller with an in-process transport to it (dry runs).
- :mod:`rig.hardware.genicam`: GenICam cameras through harvesters and a
  GenTL producer (extra ``genicam``).
- :mod:`rig.hardware.basler`: Basler cameras through pypylon (extra ``basler``).
- :mod:`rig.hardware.uvc`: UVC webcams through OpenCV; no trigger input
  (extra ``uvc``: nothing beyond the base install).
- :mod:`rig.hardware.display`: a projector driven as a display (Linux
  framebuffer), for software-synchronized capture.
- :mod:`rig.hardware.usb`: USB discovery, permissions and reset (pyusb),
  and the ``rig devices`` command.
- :mod:`rig.hardware.factory`: :func:`~rig.hardware.factory.open_devices`,
  the one place where a rig configuration (:mod:`rig.config`) becomes a
  projector and a camera, simulated or real.
- :mod:`rig.hardware.testing`: test doubles (a DLPC350 transport with
  faults to inject); runtime code doesn't import it.

Nothing here imports a vendor library at import time: each backend imports
its library when a device is made and says what to install when it is
missing.
"""
