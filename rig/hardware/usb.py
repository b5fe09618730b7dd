"""USB discovery of the rig's devices, their permissions, and a USB reset (pyusb).

:func:`list_usb_devices` finds the DLPC350 projector (0451:6401) and the
cameras (by vendor, and by interface class: USB3 Vision, UVC) and tells for
each whether this user may open its device node. :func:`reset_usb_device`
resets a device's USB port, for the LightCrafter 4500 that stops answering
HID commands until it is reset. :func:`devices_command` is ``rig devices``.

pyusb, hidapi and ``libusb-package`` (a libusb 1.0 built for pip) are core
dependencies; a system libusb (``apt install libusb-1.0-0``) is used first
when there is one. Nothing is imported until it is used, and ``rig devices``
turns every way USB can't be read (pyusb missing, no libusb, libusb refusing
to enumerate) into one line that names the fix.
"""

from __future__ import annotations

import argparse
import errno
import grp
import json
import os
import pwd
import stat
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from rig.devices import DeviceError
from rig.hardware.errors import UDEV_HINT, DeviceNotFound, DevicePermissionError, MissingBackend

__all__ = [
    "DLPC350_ID",
    "CAMERA_VENDORS",
    "NodeAccess",
    "UsbDeviceInfo",
    "node_access",
    "classify",
    "list_usb_devices",
    "reset_usb_device",
    "add_devices_arguments",
    "devices_command",
]

DLPC350_ID = (0x0451, 0x6401)  #: TI DLP LightCrafter 4500 (DLPC350)

#: USB vendor ids of machine-vision camera makers (the udev rules in deploy/ cover the same list).
CAMERA_VENDORS = {
    0x2676: "Basler",
    0x1E10: "FLIR (Point Grey)",
    0x1409: "IDS Imaging",
    0x199E: "The Imaging Source",
    0x1AB2: "Allied Vision",
    0x20F7: "XIMEA",
    0x2BA2: "Daheng Imaging",
    0x2BDF: "Hikrobot",
    0x2E03: "Dahua",
}

_USB3_VISION = (0xEF, 0x05)  # interface class, subclass
_VIDEO_CLASS = 0x0E  # UVC


@dataclass(frozen=True)
class NodeAccess:
    """A device node and whether this user may open it for reading and writing."""

    path: str
    exists: bool
    read_write: bool
    mode: str = ""
    owner: str = ""
    group: str = ""

    def describe(self) -> str:
        if not self.exists:
            return f"{self.path} (missing)"
        return f"{self.path} ({self.mode} {self.owner}:{self.group})"


def _name(table, key) -> str:
    try:
        return table(key)[0]
    except KeyError:
        return str(key)


def node_access(path: str | os.PathLike, uid: int | None = None, gids: Iterable[int] | None = None) -> NodeAccess:
    """Whether ``path`` can be opened read-write.

    With ``uid`` None it asks the kernel for this process (``os.access``, so
    ACLs such as udev's ``uaccess`` count); with ``uid`` and ``gids`` it reads
    the mode bits for that user (root may always).
    """
    path = str(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return NodeAccess(path, False, False)
    except PermissionError:
        return NodeAccess(path, True, False)
    if uid is None:
        ok = os.access(path, os.R_OK | os.W_OK)
    elif uid == 0:
        ok = True
    else:
        gids = set(gids or ())
        if st.st_uid == uid:
            need = stat.S_IRUSR | stat.S_IWUSR
        elif st.st_gid in gids:
            need = stat.S_IRGRP | stat.S_IWGRP
        else:
            need = stat.S_IROTH | stat.S_IWOTH
        ok = (st.st_mode & need) == need
    return NodeAccess(path, True, ok, stat.filemode(st.st_mode), _name(pwd.getpwuid, st.st_uid),
                      _name(grp.getgrgid, st.st_gid))


@dataclass(frozen=True)
class UsbDeviceInfo:
    """One USB device as ``rig devices`` shows it."""

    bus: int
    address: int
    vendor_id: int
    product_id: int
    kind: str  #: "projector", "camera" or "other"
    name: str
    serial: str | None
    node: NodeAccess
    hidraw: tuple[NodeAccess, ...] = field(default=())

    @property
    def id(self) -> str:
        return f"{self.vendor_id:04x}:{self.product_id:04x}"

    @property
    def is_rig_device(self) -> bool:
        return self.kind in ("projector", "camera")

    @property
    def accessible(self) -> bool:
        return self.node.read_write and all(h.read_write for h in self.hidraw)


def _interface_classes(dev) -> set[tuple[int, int]]:
    out = set()
    try:
        for cfg in dev:
            for intf in cfg:
                out.add((int(intf.bInterfaceClass), int(intf.bInterfaceSubClass)))
    except (OSError, ValueError, NotImplementedError):  # pyusb's USBError: a device we may not read
        return out
    return out


def classify(vendor_id: int, product_id: int, interface_classes: set[tuple[int, int]]) -> tuple[str, str]:
    """(kind, name) of a USB device: the projector, a camera, or other."""
    if (vendor_id, product_id) == DLPC350_ID:
        return "projector", "TI DLP LightCrafter 4500 (DLPC350)"
    if _USB3_VISION in interface_classes:
        return "camera", f"{CAMERA_VENDORS.get(vendor_id, 'USB3 Vision')} camera (USB3 Vision)"
    if vendor_id in CAMERA_VENDORS:
        return "camera", f"{CAMERA_VENDORS[vendor_id]} camera"
    if any(c == _VIDEO_CLASS for c, _ in interface_classes):
        return "camera", "UVC camera (no trigger input)"
    return "other", ""


#: What to do when pyusb or its libusb can't be loaded.
PYUSB_HINT = "reinstall facetrack (pip install -e .), or pip install pyusb libusb-package"


def _libusb_backend():
    try:
        import usb.backend.libusb1  # noqa: PLC0415 (imported when used)
    except ImportError as exc:
        raise MissingBackend(f"USB discovery needs pyusb, which isn't installed ({exc}): {PYUSB_HINT}") from exc
    backend = usb.backend.libusb1.get_backend()
    if backend is None:
        try:
            import libusb_package  # noqa: PLC0415

            backend = usb.backend.libusb1.get_backend(find_library=libusb_package.find_library)
        except ImportError:
            backend = None
    if backend is None:
        raise MissingBackend("pyusb found no libusb 1.0 library: apt install libusb-1.0-0 "
                             "(or pip install libusb-package)")
    return backend


def _find_all(find: Callable | None):
    """Every device on the buses: ``find()``, or pyusb's ``usb.core.find`` on libusb.

    Raises :class:`MissingBackend` (pyusb or libusb missing),
    :class:`DevicePermissionError` (libusb may not enumerate) or
    :class:`DeviceError` (libusb can't read the buses, such as a container without
    ``/dev/bus/usb``) with what to do, never pyusb's own errors.
    """
    if find is not None:
        return list(find())
    backend = _libusb_backend()  # first: it turns a missing pyusb into MissingBackend
    import usb.core  # noqa: PLC0415

    try:
        return list(usb.core.find(find_all=True, backend=backend))
    except usb.core.NoBackendError as exc:
        raise MissingBackend(f"pyusb found no usable libusb 1.0 ({exc}): apt install libusb-1.0-0 "
                             "(or pip install libusb-package)") from exc
    except usb.core.USBError as exc:
        code = getattr(exc, "backend_error_code", None)
        if code == -3 or getattr(exc, "errno", None) in (errno.EACCES, errno.EPERM):  # LIBUSB_ERROR_ACCESS
            raise DevicePermissionError(f"libusb: permission denied listing the USB buses ({exc}): {UDEV_HINT}") \
                from exc
        raise DeviceError(f"libusb can't read the USB buses ({exc}): is /dev/bus/usb there? (in a container, "
                          "pass it through: docker run --device /dev/bus/usb)") from exc


def _serial(dev) -> str | None:
    index = getattr(dev, "iSerialNumber", 0)
    if not index:
        return None
    try:
        import usb.util  # noqa: PLC0415

        return usb.util.get_string(dev, index)
    except ImportError:  # no pyusb: a serial isn't worth a traceback
        return None
    except (OSError, ValueError, NotImplementedError):  # reading a string needs the device open: no access, busy
        return None


def _hidraw_nodes(bus: int, address: int, sysfs_root: Path, dev_root: Path, uid, gids) -> tuple[NodeAccess, ...]:
    """The /dev/hidrawN nodes of the USB device at ``bus``:``address`` (from sysfs)."""
    out = []
    base = sysfs_root / "class" / "hidraw"
    if not base.is_dir():
        return ()
    for entry in sorted(base.iterdir()):
        try:
            d = (entry / "device").resolve()
        except OSError:
            continue
        for parent in (d, *d.parents):
            b, a = parent / "busnum", parent / "devnum"
            if b.is_file() and a.is_file():
                if int(b.read_text()) == bus and int(a.read_text()) == address:
                    out.append(node_access(dev_root / entry.name, uid, gids))
                break
    return tuple(out)


def list_usb_devices(*, find: Callable | None = None, dev_root: str | os.PathLike = "/dev",
                     sysfs_root: str | os.PathLike = "/sys", uid: int | None = None,
                     gids: Iterable[int] | None = None, read_serial: Callable | None = None) -> list[UsbDeviceInfo]:
    """Every USB device, classified, with the access this user has to its nodes.

    Parameters
    ----------
    find : callable returning pyusb devices (default ``usb.core.find(find_all=True)``).
    dev_root, sysfs_root : where the device nodes and sysfs are (tests point them elsewhere).
    uid, gids : judge access for this user instead of asking the kernel (see :func:`node_access`).
    read_serial : callable(dev) -> serial or None (default reads the USB string descriptor).
    """
    dev_root, sysfs_root = Path(dev_root), Path(sysfs_root)
    read_serial = read_serial or _serial
    out = []
    for dev in _find_all(find):
        vid, pid = int(dev.idVendor), int(dev.idProduct)
        bus, address = int(dev.bus), int(dev.address)
        kind, name = classify(vid, pid, _interface_classes(dev))
        node = node_access(dev_root / "bus" / "usb" / f"{bus:03d}" / f"{address:03d}", uid, gids)
        hidraw = _hidraw_nodes(bus, address, sysfs_root, dev_root, uid, gids) if kind == "projector" else ()
        out.append(UsbDeviceInfo(bus, address, vid, pid, kind, name, read_serial(dev) if kind != "other" else None,
                                 node, hidraw))
    out.sort(key=lambda d: (d.kind == "other", d.kind != "projector", d.bus, d.address))
    return out


def reset_usb_device(vendor_id: int, product_id: int, serial: str | None = None, *, find: Callable | None = None,
                     read_serial: Callable | None = None, wait_s: float = 10.0, dev_root: str | os.PathLike = "/dev",
                     sleep: Callable[[float], None] = time.sleep) -> None:
    """Reset the USB port of a device and wait until it is back.

    Raises :class:`DeviceNotFound` if no such device (or it doesn't come
    back), :class:`DevicePermissionError` if its node can't be opened.
    """
    read_serial = read_serial or _serial
    ident = f"{vendor_id:04x}:{product_id:04x}" + (f" serial {serial}" if serial else "")

    def matching():
        devs = [d for d in _find_all(find) if int(d.idVendor) == vendor_id and int(d.idProduct) == product_id]
        if serial:
            devs = [d for d in devs if read_serial(d) == serial]
        return devs

    devs = matching()
    if not devs:
        raise DeviceNotFound(f"USB {ident}: not found, nothing to reset (is it plugged in and powered?)")
    dev = devs[0]
    node = node_access(Path(dev_root) / "bus" / "usb" / f"{int(dev.bus):03d}" / f"{int(dev.address):03d}")
    if node.exists and not node.read_write:
        raise DevicePermissionError(f"USB {ident}: permission denied on {node.describe()}: {UDEV_HINT}")
    try:
        dev.reset()
    except OSError as exc:  # pyusb's USBError; the device vanishing mid-reset is success
        code = getattr(exc, "errno", None) or getattr(exc, "backend_error_code", None)
        if code not in (errno.ENODEV, -4):  # ENODEV, LIBUSB_ERROR_NO_DEVICE: it is re-enumerating
            if code in (errno.EACCES, errno.EPERM, -3):
                raise DevicePermissionError(f"USB {ident}: reset not permitted: {UDEV_HINT}") from exc
            raise DeviceError(f"USB {ident}: reset failed ({exc})") from exc
    steps = max(1, int(wait_s / 0.25))
    for _ in range(steps):
        sleep(0.25)
        if matching():
            return
    raise DeviceNotFound(f"USB {ident}: did not come back within {wait_s:g} s of the reset; unplug and replug it")


# ---------------------------------------------------------------- rig devices


def add_devices_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of ``rig devices``."""
    parser.add_argument("--all", action="store_true", help="list every USB device, not only the rig's")
    parser.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    parser.add_argument("--reset-projector", action="store_true",
                        help="reset the LightCrafter 4500's USB port (when it stopped answering) and wait for it")
    parser.add_argument("--serial", help="which projector to reset, by USB serial number (default: the only one)")
    return parser


def _row(d: UsbDeviceInfo) -> list[str]:
    nodes = [d.node, *d.hidraw]
    access = "ok" if d.accessible else "DENIED"
    return [f"{d.bus:03d}:{d.address:03d}", d.id, d.kind, d.name or "-", d.serial or "-", access,
            ", ".join(n.describe() for n in nodes)]


def _bus_lines(devices: list[UsbDeviceInfo], dev_root: Path) -> list[str]:
    """One line per USB bus: how many devices it has, how many of them the rig's."""
    if not devices:
        usbfs = dev_root / "bus" / "usb"
        why = "" if usbfs.is_dir() else f": {usbfs} is missing (in a container, pass it through: --device {usbfs})"
        return [f"no USB bus visible{why}"]
    lines = []
    for bus in sorted({d.bus for d in devices}):
        on_bus = [d for d in devices if d.bus == bus]
        rig = sum(d.is_rig_device for d in on_bus)
        lines.append(f"bus {bus:03d}: {len(on_bus)} USB device{'s' if len(on_bus) != 1 else ''}, "
                     f"{rig or 'none'} of the rig's")
    return lines


def devices_command(args, *, out=None, err=None, find: Callable | None = None, **listing) -> int:
    """``rig devices``: list the rig's USB devices and their permissions; optionally reset the projector.

    The table of rig devices is followed by one line per USB bus (how many
    devices, how many of them the rig's). Returns 0 when every rig device
    listed is accessible (and a requested reset succeeded), 1 when one isn't
    (or the reset failed), 2 when USB can't be read at all (pyusb or libusb
    missing, libusb refusing to enumerate), each problem one line on ``err``
    that names the fix.
    """
    out = out or sys.stdout
    err = err or sys.stderr
    try:
        if getattr(args, "reset_projector", False):
            print(f"resetting the USB port of the DLPC350 ({DLPC350_ID[0]:04x}:{DLPC350_ID[1]:04x})...", file=out)
            try:
                reset_usb_device(*DLPC350_ID, serial=getattr(args, "serial", None), find=find,
                                 read_serial=listing.get("read_serial"),
                                 dev_root=listing.get("dev_root", "/dev"), sleep=listing.get("sleep", time.sleep))
            except MissingBackend:
                raise
            except (DeviceNotFound, DevicePermissionError, DeviceError) as exc:
                print(f"rig devices: {exc}", file=err)
                return 1
            print("the projector is back on the bus", file=out)
        devices = list_usb_devices(find=find, **{k: v for k, v in listing.items() if k != "sleep"})
    except (MissingBackend, DevicePermissionError, DeviceError) as exc:
        print(f"rig devices: {exc}", file=err)
        return 2
    shown = devices if getattr(args, "all", False) else [d for d in devices if d.is_rig_device]
    if getattr(args, "json", False):
        print(json.dumps([{**asdict(d), "id": d.id, "accessible": d.accessible} for d in shown], indent=2), file=out)
    elif shown:
        rows = [["BUS:ADDR", "ID", "KIND", "NAME", "SERIAL", "ACCESS", "NODES"]] + [_row(d) for d in shown]
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
        for r in rows:
            print("  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[-1], file=out)
    else:
        print("no rig device found (DLPC350 projector 0451:6401, USB3 Vision or UVC camera)", file=out)
    if not getattr(args, "json", False):
        for line in _bus_lines(devices, Path(listing.get("dev_root", "/dev"))):
            print(line, file=out)
    if not any(d.kind == "projector" for d in devices):
        print("no DLPC350 projector on USB: is the LightCrafter 4500 powered and plugged in?", file=err)
    denied = [d for d in devices if d.is_rig_device and not d.accessible]
    for d in denied:
        print(f"rig devices: {d.name} at {d.bus:03d}:{d.address:03d}: this user can't open "
              f"{', '.join(n.path for n in (d.node, *d.hidraw) if not n.read_write)}: {UDEV_HINT}", file=err)
    return 1 if denied else 0
