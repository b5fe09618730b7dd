"""USB discovery, permissions, the projector reset and `rig devices`, on fake pyusb devices and a fake /dev and /sys."""

import argparse
import errno
import io
import json
import os

import pytest

from rig.hardware.errors import DeviceNotFound, DevicePermissionError
from rig.hardware.usb import (
    add_devices_arguments,
    classify,
    devices_command,
    list_usb_devices,
    node_access,
    reset_usb_device,
)

UID, GIDS = 1000, [1000, 46]  # a lab user in plugdev (46)


class Intf:
    def __init__(self, cls, sub=0):
        self.bInterfaceClass, self.bInterfaceSubClass = cls, sub


class Dev:
    """The parts of a pyusb device the discovery reads."""

    def __init__(self, vid, pid, bus, address, interfaces=(), serial=None):
        self.idVendor, self.idProduct, self.bus, self.address = vid, pid, bus, address
        self._interfaces = [Intf(*i) for i in interfaces]
        self.serial = serial
        self.resets = 0

    def __iter__(self):
        return iter([self._interfaces])

    def reset(self):
        self.resets += 1


PROJECTOR = Dev(0x0451, 0x6401, 1, 5, [(0x03, 0)], serial="LCR-1")
BASLER = Dev(0x2676, 0xBA02, 2, 3, [(0xEF, 0x05), (0xEF, 0x05)], serial="24000001")
WEBCAM = Dev(0x046D, 0x0825, 1, 7, [(0x0E, 1), (0x0E, 2), (0x01, 1)], serial="WC")
HUB = Dev(0x1D6B, 0x0002, 1, 1, [(0x09, 0)])


def fake_system(tmp_path, modes):
    """A /dev with bus/usb nodes of the given modes (owner root, group plugdev=46) and a /sys with a hidraw."""
    dev = tmp_path / "dev"
    for (bus, address), mode in modes.items():
        node = dev / "bus" / "usb" / f"{bus:03d}" / f"{address:03d}"
        node.parent.mkdir(parents=True, exist_ok=True)
        node.write_bytes(b"")
        os.chown(node, 0, 46)
        os.chmod(node, mode)
    hidraw = dev / "hidraw2"
    hidraw.write_bytes(b"")
    os.chown(hidraw, 0, 0)
    os.chmod(hidraw, 0o600)
    usbdev = tmp_path / "sys" / "devices" / "pci0000:00" / "usb1" / "1-2"
    intf = usbdev / "1-2:1.0" / "0003:0451:6401.0001"
    intf.mkdir(parents=True)
    (usbdev / "busnum").write_text("1\n")
    (usbdev / "devnum").write_text("5\n")
    (tmp_path / "sys" / "class" / "hidraw" / "hidraw2").mkdir(parents=True)
    (tmp_path / "sys" / "class" / "hidraw" / "hidraw2" / "device").symlink_to(intf)
    return dict(dev_root=dev, sysfs_root=tmp_path / "sys", uid=UID, gids=GIDS, read_serial=lambda d: d.serial)


def test_classification_by_ids_and_interface_class():
    assert classify(0x0451, 0x6401, set()) == ("projector", "TI DLP LightCrafter 4500 (DLPC350)")
    assert classify(0x2676, 0xBA02, {(0xEF, 0x05)}) == ("camera", "Basler camera (USB3 Vision)")
    assert classify(0x1234, 0x0001, {(0xEF, 0x05)}) == ("camera", "USB3 Vision camera (USB3 Vision)")
    assert classify(0x1E10, 0x3300, set()) == ("camera", "FLIR (Point Grey) camera")
    assert classify(0x046D, 0x0825, {(0x0E, 1)}) == ("camera", "UVC camera (no trigger input)")
    assert classify(0x1D6B, 0x0002, {(0x09, 0)}) == ("other", "")


def test_node_access_from_the_mode_bits(tmp_path):
    node = tmp_path / "node"
    node.write_bytes(b"")
    os.chown(node, 0, 46)
    os.chmod(node, 0o660)
    assert node_access(node, UID, GIDS).read_write  # group plugdev may
    assert not node_access(node, UID, [1000]).read_write  # not in plugdev
    os.chmod(node, 0o664)
    assert not node_access(node, UID, [1000]).read_write  # others may only read
    os.chmod(node, 0o666)
    assert node_access(node, UID, [1000]).read_write
    assert node_access(node, 0, []).read_write  # root
    a = node_access(node, UID, GIDS)
    assert a.mode == "-rw-rw-rw-" and a.owner == "root" and a.describe().startswith(str(node))
    assert not node_access(tmp_path / "absent", UID, GIDS).exists


def test_listing_finds_the_rig_and_who_may_open_it(tmp_path):
    system = fake_system(tmp_path, {(1, 5): 0o664, (2, 3): 0o660, (1, 7): 0o660, (1, 1): 0o664})
    devices = list_usb_devices(find=lambda: [HUB, WEBCAM, BASLER, PROJECTOR], **system)
    kinds = [(d.kind, d.id, d.serial) for d in devices]
    assert kinds == [("projector", "0451:6401", "LCR-1"), ("camera", "046d:0825", "WC"),
                     ("camera", "2676:ba02", "24000001"), ("other", "1d6b:0002", None)]
    projector, basler = devices[0], devices[2]
    assert not projector.accessible  # the node is 664 (no udev rule) and the hidraw node 600
    assert [h.path for h in projector.hidraw] == [str(tmp_path / "dev" / "hidraw2")]
    assert basler.accessible and basler.node.path.endswith("bus/usb/002/003")


def test_rig_devices_prints_the_table_and_the_fix(tmp_path):
    system = fake_system(tmp_path, {(1, 5): 0o664, (2, 3): 0o660, (1, 1): 0o664})
    args = add_devices_arguments(argparse.ArgumentParser()).parse_args([])
    out, err = io.StringIO(), io.StringIO()
    rc = devices_command(args, out=out, err=err, find=lambda: [HUB, BASLER, PROJECTOR], **system)
    assert rc == 1
    lines = [ln for ln in out.getvalue().splitlines() if not ln.startswith("bus ")]
    assert lines[0].split()[:3] == ["BUS:ADDR", "ID", "KIND"] and len(lines) == 3  # the hub isn't a rig device
    assert "001:005" in lines[1] and "DENIED" in lines[1] and "LCR-1" in lines[1]
    assert "002:003" in lines[2] and " ok " in lines[2]
    assert "deploy/udev/60-facetrack.rules" in err.getvalue() and "hidraw2" in err.getvalue()


def test_rig_devices_all_accessible_exits_0_and_lists_everything_with_all(tmp_path):
    system = fake_system(tmp_path, {(1, 5): 0o660, (1, 1): 0o664})
    os.chmod(tmp_path / "dev" / "hidraw2", 0o666)
    args = add_devices_arguments(argparse.ArgumentParser()).parse_args(["--all", "--json"])
    out, err = io.StringIO(), io.StringIO()
    assert devices_command(args, out=out, err=err, find=lambda: [HUB, PROJECTOR], **system) == 0
    listed = json.loads(out.getvalue())
    assert [d["id"] for d in listed] == ["0451:6401", "1d6b:0002"] and listed[0]["accessible"]


def test_rig_devices_says_when_there_is_no_projector(tmp_path):
    system = fake_system(tmp_path, {(2, 3): 0o660})
    out, err = io.StringIO(), io.StringIO()
    args = add_devices_arguments(argparse.ArgumentParser()).parse_args([])
    assert devices_command(args, out=out, err=err, find=lambda: [BASLER], **system) == 0
    assert "no DLPC350 projector on USB" in err.getvalue()


def test_reset_waits_for_the_projector_to_come_back(tmp_path):
    projector = Dev(0x0451, 0x6401, 1, 5, serial="LCR-1")
    present = [[projector], [], [], [Dev(0x0451, 0x6401, 1, 6, serial="LCR-1")]]
    calls = []

    def find():
        calls.append(1)
        return present[min(len(calls) - 1, len(present) - 1)]

    reset_usb_device(0x0451, 0x6401, serial="LCR-1", find=find, read_serial=lambda d: d.serial,
                     dev_root=tmp_path, sleep=lambda s: None)
    assert projector.resets == 1 and len(calls) == 4


def test_a_reset_that_loses_the_device_mid_call_is_fine(tmp_path):
    class Vanishing(Dev):
        def reset(self):
            exc = OSError("no device")
            exc.errno = errno.ENODEV
            raise exc

    dev = Vanishing(0x0451, 0x6401, 1, 5)
    reset_usb_device(0x0451, 0x6401, find=lambda: [dev], dev_root=tmp_path, sleep=lambda s: None)


def test_reset_errors(tmp_path):
    with pytest.raises(DeviceNotFound, match="0451:6401 serial X: not found, nothing to reset"):
        reset_usb_device(0x0451, 0x6401, serial="X", find=lambda: [PROJECTOR], read_serial=lambda d: d.serial,
                         dev_root=tmp_path)
    gone = iter([[PROJECTOR]] + [[]] * 100)
    with pytest.raises(DeviceNotFound, match="did not come back within 1 s"):
        reset_usb_device(0x0451, 0x6401, find=lambda: next(gone), dev_root=tmp_path, wait_s=1.0,
                         sleep=lambda s: None)

    class Refused(Dev):
        def reset(self):
            exc = OSError("access")
            exc.errno = errno.EACCES
            raise exc

    with pytest.raises(DevicePermissionError, match="deploy/udev"):
        reset_usb_device(0x0451, 0x6401, find=lambda: [Refused(0x0451, 0x6401, 1, 5)], dev_root=tmp_path)


def test_rig_devices_reset_projector(tmp_path):
    system = fake_system(tmp_path, {(1, 5): 0o666})
    os.chmod(tmp_path / "dev" / "hidraw2", 0o666)
    dev = Dev(0x0451, 0x6401, 1, 5, serial="LCR-1")
    args = add_devices_arguments(argparse.ArgumentParser()).parse_args(["--reset-projector"])
    out, err = io.StringIO(), io.StringIO()
    assert devices_command(args, out=out, err=err, find=lambda: [dev], sleep=lambda s: None, **system) == 0
    assert dev.resets == 1 and "back on the bus" in out.getvalue()
    args = add_devices_arguments(argparse.ArgumentParser()).parse_args(["--reset-projector", "--serial", "other"])
    assert devices_command(args, out=out, err=err, find=lambda: [dev], sleep=lambda s: None, **system) == 1
    assert "serial other: not found" in err.getvalue()


# ------------------------------------------------- rig devices without a working USB stack: a line, never a traceback


def _without_pyusb(monkeypatch):
    """Make ``import usb...`` fail as it does where pyusb isn't installed."""
    import builtins
    import sys

    for name in [m for m in sys.modules if m == "usb" or m.startswith("usb.")]:
        monkeypatch.delitem(sys.modules, name)
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "usb" or name.startswith("usb."):
            raise ModuleNotFoundError(f"No module named {name.split('.')[0]!r}", name=name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)


def _run_devices(argv=()):
    args = add_devices_arguments(argparse.ArgumentParser()).parse_args(list(argv))
    out, err = io.StringIO(), io.StringIO()
    rc = devices_command(args, out=out, err=err)
    return rc, out.getvalue(), err.getvalue()


@pytest.mark.parametrize("argv", [[], ["--all"], ["--json"], ["--reset-projector"]])
def test_rig_devices_without_pyusb_is_one_line_that_names_the_fix(monkeypatch, argv):
    _without_pyusb(monkeypatch)
    rc, out, err = _run_devices(argv)
    assert rc == 2 and "Traceback" not in out + err
    lines = [ln for ln in err.splitlines() if ln.startswith("rig devices:")]
    assert len(lines) == 1 and "pyusb" in lines[0] and "pip install" in lines[0]


def test_rig_devices_without_a_libusb_library_names_the_fix(monkeypatch):
    pytest.importorskip("usb.backend.libusb1", reason="pyusb is not installed")
    import usb.backend.libusb1

    monkeypatch.setattr(usb.backend.libusb1, "get_backend", lambda *a, **k: None)
    rc, out, err = _run_devices()
    assert rc == 2 and "Traceback" not in err
    assert "libusb" in err and "apt install libusb-1.0-0" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("code, expected", [(-3, "permission denied"), (-99, "can't read the USB buses")])
def test_rig_devices_when_libusb_fails_is_one_line(monkeypatch, code, expected):
    """libusb refusing the enumeration (no access to /dev/bus/usb, a container) is a line, not a USBError."""
    usb_core = pytest.importorskip("usb.core", reason="pyusb is not installed")
    import rig.hardware.usb as rig_usb

    def refuse(*args, **kwargs):
        raise usb_core.USBError("libusb said no", error_code=code)

    monkeypatch.setattr(rig_usb, "_libusb_backend", lambda: object())
    monkeypatch.setattr(usb_core, "find", refuse)
    rc, out, err = _run_devices()
    assert rc == 2 and "Traceback" not in err
    (line,) = err.strip().splitlines()
    assert expected in line and ("deploy/udev" in line if code == -3 else "/dev/bus/usb" in line)


def test_the_default_serial_reader_without_pyusb_is_none(monkeypatch):
    from rig.hardware.usb import _serial

    _without_pyusb(monkeypatch)
    dev = Dev(0x0451, 0x6401, 1, 5)
    dev.iSerialNumber = 3
    assert _serial(dev) is None


def test_rig_devices_prints_one_line_per_bus(tmp_path):
    system = fake_system(tmp_path, {(1, 5): 0o666, (2, 3): 0o660, (1, 1): 0o664, (1, 7): 0o664})
    os.chmod(tmp_path / "dev" / "hidraw2", 0o666)
    out, err = io.StringIO(), io.StringIO()
    args = add_devices_arguments(argparse.ArgumentParser()).parse_args([])
    assert devices_command(args, out=out, err=err, find=lambda: [HUB, WEBCAM, BASLER, PROJECTOR], **system) == 0
    buses = [ln for ln in out.getvalue().splitlines() if ln.startswith("bus ")]
    assert buses == ["bus 001: 3 USB devices, 2 of the rig's", "bus 002: 1 USB device, 1 of the rig's"]


def test_rig_devices_with_no_bus_visible_says_so_and_exits_0(tmp_path):
    out, err = io.StringIO(), io.StringIO()
    args = add_devices_arguments(argparse.ArgumentParser()).parse_args([])
    assert devices_command(args, out=out, err=err, find=lambda: [], dev_root=tmp_path / "dev") == 0
    assert "no USB bus visible" in out.getvalue() and "/dev/bus/usb" in out.getvalue()


def test_the_usb_stack_is_in_the_core_dependencies():
    """A plain `pip install -e .` brings pyusb, a libusb for it from the package index, and hidapi."""
    import re
    import tomllib
    from pathlib import Path

    project = tomllib.loads((Path(__file__).parents[3] / "pyproject.toml").read_text())["project"]
    core = {re.split(r"[<>=\[ ;]", d, maxsplit=1)[0].lower() for d in project["dependencies"]}
    assert {"pyusb", "libusb-package", "hidapi"} <= core
