"""The rig configuration: the example in deploy/ is valid, and bad files get errors that name the field."""

import json
from pathlib import Path

import pytest

from rig.config import (
    CameraBackend,
    ProjectorBackend,
    RigConfig,
    RigConfigError,
    SyncMode,
    load_rig_config,
    parse_rig_config,
)
from rig.devices import TriggerMode

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "rig.example.yaml"


def hardware(**sections):
    data = {"calibration": "cal.yaml", "projector": {"backend": "dlpc350"}, "camera": {"backend": "basler"}}
    for k, v in sections.items():
        data[k] = {**data.get(k, {}), **v} if isinstance(v, dict) else v
    return data


def test_the_deployed_example_is_valid():
    config = load_rig_config(EXAMPLE, check_files=False)
    assert config.projector.backend is ProjectorBackend.dlpc350 and config.camera.backend is CameraBackend.basler
    assert config.projector.flash_images == [0] and config.trigger.camera_line == "Line1"
    assert config.calibration == Path("/etc/facetrack/calibration.yaml")
    seq, cam = config.pattern_sequence(), config.camera_settings()
    assert (seq.exposure_us, seq.period_us, seq.trigger_mode) == (8333, 8333, TriggerMode.internal)
    assert (cam.exposure_us, cam.trigger_mode) == (8000.0, TriggerMode.external)


def test_the_example_names_its_missing_files():
    with pytest.raises(RigConfigError, match=r"calibration: no such file /etc/facetrack/calibration.yaml"):
        load_rig_config(EXAMPLE)


def test_relative_paths_are_relative_to_the_file(tmp_path):
    (tmp_path / "cal.yaml").write_text("%YAML:1.0\n")
    (tmp_path / "spec.json").write_text("{}")
    f = tmp_path / "rig.json"
    f.write_text(json.dumps({"calibration": "cal.yaml", "patterns": "spec.json"}))
    config = load_rig_config(f)
    assert config.calibration == tmp_path / "cal.yaml" and config.patterns == tmp_path / "spec.json"


@pytest.mark.parametrize("data, message", [
    (hardware(camera={"exposure_us": 9000}), r"camera\.exposure_us: expected at most projector\.exposure_us \(8333"),
    (hardware(camera={"exposur_us": 10}), r"camera\.exposur_us: Extra inputs are not permitted"),
    (hardware(projector={"bit_depth": 6}), r"projector\.bit_depth: Input should be 7 or 8, got 6"),
    (hardware(projector={"exposure_us": 8333, "period_us": 8400}),
     r"projector\.exposure_us: expected equal to period_us \(8400\) or at least 230 µs shorter"),
    (hardware(projector={"exposure_us": 5000, "period_us": 5000}),
     r"projector\.exposure_us: the DLPC350 shows 8-bit patterns for at least 8333 µs, got 5000"),
    (hardware(projector={"source": "video"}), r"projector\.framebuffer: .*got none"),
    (hardware(projector={"flash_images": [300]}), r"projector\.flash_images\.0: Input should be less than or equal"),
    (hardware(camera={"backend": "genicam"}), r"camera\.gentl_producer: the genicam backend needs"),
    (hardware(camera={"backend": "uvc"}), r"trigger\.mode: a UVC camera has no trigger input"),
    (hardware(trigger={"mode": "software"}), r"projector\.backend: software-synchronized capture drives the projector"),
    (hardware(camera={"backend": "simulated"}), r"camera\.backend: the simulated camera only sees"),
    (hardware(trigger={"delay_us": 5}), r"trigger\.delay_us: Input should be less than or equal to 2\.787"),
    (hardware(trigger={"camera_line": ""}), r"trigger\.camera_line: String should have at least 1 character"),
    (hardware(camera={"pixel_format": "BayerRG8"}), r"camera\.pixel_format: Input should be"),
    ({"projector": {}}, r"calibration: Field required"),
    ([1, 2], r"expected a mapping of sections, got list"),
])
def test_bad_configurations_name_the_field(data, message):
    with pytest.raises(RigConfigError, match=message):
        parse_rig_config(data)


def test_a_uvc_rig_is_a_display_with_software_sync():
    config = parse_rig_config({"calibration": "c.yaml", "projector": {"backend": "display", "framebuffer": "/dev/fb1"},
                               "camera": {"backend": "uvc", "device": 2}, "trigger": {"mode": "software"}})
    assert config.pattern_sequence().trigger_mode is TriggerMode.software
    assert config.camera_settings().trigger_mode is TriggerMode.software
    assert config.trigger.mode is SyncMode.software and config.model_dump(mode="json")["trigger"]["mode"] == "software"


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(RigConfigError, match="no such file"):
        load_rig_config(tmp_path / "absent.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("projector: [unclosed\n")
    with pytest.raises(RigConfigError, match=r"bad\.yaml: not valid YAML"):
        load_rig_config(bad)
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("calibration: c.yaml\ncamera:\n  gain: 100\n")
    with pytest.raises(RigConfigError, match=r"wrong\.yaml: camera\.gain: Input should be less than or equal to 64"):
        load_rig_config(wrong, check_files=False)


def test_defaults_are_the_simulated_rig():
    config = RigConfig(calibration="c.yaml")
    assert config.projector.backend is ProjectorBackend.simulated and config.camera.backend is CameraBackend.simulated
