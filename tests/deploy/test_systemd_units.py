"""deploy/systemd: the units parse, name the installed commands, and pass `systemd-analyze verify`."""

import configparser
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNITS = ROOT / "deploy" / "systemd"
VENV_BIN = "/opt/facetrack/venv/bin/"


def unit(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    cp.optionxform = str  # systemd keys are case-sensitive
    cp.read_string((UNITS / name).read_text())
    return cp


def scripts() -> set[str]:
    return set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


def test_the_unit_runs_the_installed_command_as_the_facetrack_user():
    name, command = "facetrack-rig.service", "rig"
    u = unit(name)
    assert set(u.sections()) == {"Unit", "Service", "Install"}
    s = u["Service"]
    exec_start = s["ExecStart"].split()
    assert exec_start[0] == VENV_BIN + command and command in scripts()
    assert s["User"] == "facetrack" and s["Group"] == "facetrack"
    assert s["StateDirectory"] == "facetrack" and s["WorkingDirectory"] == "/var/lib/facetrack"
    assert s["ProtectSystem"] == "strict" and "/var/lib/facetrack" in s["ReadWritePaths"].split()
    assert u["Install"]["WantedBy"] == "multi-user.target"


def test_the_rig_service_can_reach_the_devices():
    s = unit("facetrack-rig.service")["Service"]
    assert s["ExecStart"].split()[1:] == ["serve", "--config", "/etc/facetrack/rig.yaml"]
    assert {"plugdev", "video"} <= set(s["SupplementaryGroups"].split())  # the groups of the udev rules
    assert "PrivateDevices" not in s and "DevicePolicy" not in s
    assert "MemoryDenyWriteExecute" not in s  # numba compiles at run time


def test_the_service_is_restarted_and_its_worker_needs_no_unit_of_its_own():
    """The tracking worker is a child process of the service (supervised by its pipeline): it stops
    with the service's unit, and a dead service comes back."""
    s = unit("facetrack-rig.service")["Service"]
    assert s["Restart"] in ("on-failure", "always")
    assert sorted(p.name for p in UNITS.glob("*.service")) == ["facetrack-rig.service"]
    assert "tracker worker" in (ROOT / "deploy" / "README.md").read_text()


def test_sysusers_creates_the_account_in_the_device_groups():
    lines = [ln.split() for ln in (UNITS / "facetrack.sysusers.conf").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    assert lines[0][:2] == ["u", "facetrack"] and lines[0][-1] == "/var/lib/facetrack"
    assert {tuple(ln) for ln in lines[1:]} == {("m", "facetrack", "plugdev"), ("m", "facetrack", "video")}


def test_systemd_analyze_verify(tmp_path):
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    # verify checks that ExecStart's program exists: point the units at stand-ins
    for command in ("rig",):
        stub = tmp_path / command
        stub.write_text("#!/bin/sh\nexit 0\n")
        stub.chmod(0o755)
    paths = []
    for name in ("facetrack-rig.service",):
        text = (UNITS / name).read_text().replace(VENV_BIN, f"{tmp_path}/")
        (tmp_path / name).write_text(text)
        paths.append(str(tmp_path / name))
    done = subprocess.run([analyze, "verify", *paths], capture_output=True, text=True, timeout=60)
    complaints = [ln for ln in (done.stdout + done.stderr).splitlines() if "facetrack-" in ln]
    assert done.returncode == 0 and complaints == [], done.stdout + done.stderr
