"""deploy/udev/60-facetrack.rules: well-formed rules that give the rig's devices to group plugdev.

There is no udevadm here to test the rules on devices, so this parses them
with the rule grammar of udev(7) and evaluates their match keys against
device properties; `udevadm verify` is run too where udevadm has it.
"""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from rig.hardware.usb import CAMERA_VENDORS, DLPC350_ID

RULES = Path(__file__).resolve().parents[2] / "deploy" / "udev" / "60-facetrack.rules"
TOKEN = re.compile(r'\s*([A-Z_]+(?:\{[^}]+\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(,|$)')
MATCH_KEYS = {"SUBSYSTEM", "SUBSYSTEMS", "KERNEL", "KERNELS", "ACTION", "DRIVER", "DRIVERS"}
ASSIGN_KEYS = {"MODE", "GROUP", "OWNER", "TAG", "SYMLINK", "RUN", "ENV"}


def parse(text: str) -> list[list[tuple[str, str, str]]]:
    rules = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pos, tokens = 0, []
        while pos < len(line):
            m = TOKEN.match(line, pos)
            assert m, f"line {number}: can't parse from column {pos}: {line[pos:]!r}"
            tokens.append(m.group(1, 2, 3))
            pos = m.end()
        rules.append(tokens)
    return rules


def key_name(key: str) -> str:
    return key.split("{")[0]


def test_every_rule_is_well_formed():
    rules = parse(RULES.read_text())
    assert len(rules) >= 3
    for tokens in rules:
        for key, op, value in tokens:
            name = key_name(key)
            if name in ("ATTR", "ATTRS") or name in MATCH_KEYS:
                assert op in ("==", "!="), f"{key}{op}: a match key takes == or !="
            else:
                assert name in ASSIGN_KEYS, f"unknown key {key}"
                assert op in ("=", "+=", ":="), f"{key}{op}: an assignment takes =, += or :="
            if name == "MODE":
                assert re.fullmatch(r"0[0-7]{3}", value) and value == "0660", value
            if name in ("ATTR", "ATTRS") and key.endswith(("{idVendor}", "{idProduct}")):
                assert re.fullmatch(r"[0-9a-f]{4}", value), f"{key}: 4 lower-case hex digits, got {value}"
        assert any(key_name(k) in ("MODE", "GROUP", "TAG") for k, _, _ in tokens), "a rule that assigns nothing"


def apply(rules, device: dict[str, str]) -> dict[str, list[str]]:
    """The assignments of the rules whose match keys all match ``device`` (ATTRS: of the device or a parent)."""
    out: dict[str, list[str]] = {}
    for tokens in rules:
        ok = True
        for key, op, value in tokens:
            if op not in ("==", "!="):
                continue
            lookup = key.replace("ATTRS{", "ATTR{")
            actual = device.get(lookup) if key_name(key) in ("ATTR", "ATTRS") else device.get(key)
            hit = actual is not None and re.fullmatch(value.replace("*", ".*"), actual) is not None
            ok &= hit if op == "==" else not hit
        if ok:
            for key, op, value in tokens:
                if op in ("=", ":=", "+="):
                    out.setdefault(key, []).append(value)
    return out


def test_the_projector_usb_and_hidraw_nodes_go_to_plugdev():
    rules = parse(RULES.read_text())
    vid, pid = (f"{v:04x}" for v in DLPC350_ID)
    usb = {"SUBSYSTEM": "usb", "ATTR{idVendor}": vid, "ATTR{idProduct}": pid, "KERNEL": "1-2"}
    hidraw = {"SUBSYSTEM": "hidraw", "KERNEL": "hidraw3", "ATTR{idVendor}": vid, "ATTR{idProduct}": pid}
    for device in (usb, hidraw):
        got = apply(rules, device)
        assert got["MODE"] == ["0660"] and got["GROUP"] == ["plugdev"] and "uaccess" in got["TAG"]
    other = {"SUBSYSTEM": "usb", "ATTR{idVendor}": "0451", "ATTR{idProduct}": "8142"}  # another TI device
    assert apply(rules, other) == {}


def test_the_camera_vendors_are_those_rig_devices_lists():
    rules = parse(RULES.read_text())
    vendors = {int(v, 16) for tokens in rules for k, op, v in tokens if k == "ATTR{idVendor}"}
    assert vendors == set(CAMERA_VENDORS) | {DLPC350_ID[0]}
    basler = {"SUBSYSTEM": "usb", "ATTR{idVendor}": "2676", "ATTR{idProduct}": "ba02"}
    assert apply(rules, basler)["GROUP"] == ["plugdev"]


def test_the_rules_run_before_systemds_uaccess_rules():
    assert int(RULES.name.split("-")[0]) < 73  # 73-seat-late.rules applies the uaccess tag


def test_udevadm_verify():
    udevadm = shutil.which("udevadm")
    if udevadm is None:
        pytest.skip("udevadm is not installed")
    probe = subprocess.run([udevadm, "verify", "--help"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip("this udevadm has no verify command (systemd < 254)")
    done = subprocess.run([udevadm, "verify", str(RULES)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
