"""The ``rig calibrate`` command (its parser is added to ``rig`` by rig.cli)."""

import argparse
import json

import cv2
import numpy as np
import pytest

from rig.calibrate.capture import CalibrationPatterns, CaptureError, calibration_pattern_images, save_captures
from rig.cli.calibrate import add_parser
from rig.calibration import load_calibration


def _run(argv):
    parser = argparse.ArgumentParser(prog="rig")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["calibrate", *argv])
    return args.func(args)


def test_write_patterns_writes_the_sequence_in_order(tmp_path, capsys):
    assert _run(["--write-patterns", str(tmp_path)]) == 0
    want = calibration_pattern_images(CalibrationPatterns())
    files = sorted(tmp_path.glob("*.png"))
    assert [f.name for f in files] == [f"{k:02d}.png" for k in range(len(want))]
    for f, image in zip(files, want):
        np.testing.assert_array_equal(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), image)
    assert "wrote 24 projector images" in capsys.readouterr().out


def test_calibrating_a_capture_folder_writes_the_file_and_the_report(tmp_path, simulated, capsys):
    folder = tmp_path / "captures"
    save_captures(simulated.captures[:6], folder)
    out = tmp_path / "rig.yaml"
    assert _run(["--captures", str(folder), "--out", str(out), "--exclude", "pose_03"]) == 0
    cal = load_calibration(out)
    truth = simulated.calibration
    fx_fy_cx_cy = ([0, 1, 0, 1], [0, 1, 2, 2])
    for device in ("camera", "projector"):  # five poses: looser than the twelve-pose figure
        got, want = getattr(cal, f"{device}_matrix"), getattr(truth, f"{device}_matrix")
        assert np.abs(got[fx_fy_cx_cy] / want[fx_fy_cx_cy] - 1).max() < 0.005, device
    report = json.loads(out.with_suffix(".json").read_text())
    statuses = {p["name"]: p["status"] for p in report["poses"]}
    assert statuses == {f"pose_{k:02d}": ("excluded" if k == 3 else "ok") for k in range(6)}
    printed = capsys.readouterr().out
    assert "pose_03" in printed and "excluded" in printed and f"wrote {out}" in printed


@pytest.mark.parametrize("argv, words", [
    (["--simulate", "2", "--out", "x.yaml"], "--simulate: expected at least 3 poses"),
    (["--simulate", "5"], "--out: expected the calibration file"),
])
def test_bad_arguments_raise_clear_errors(argv, words):
    with pytest.raises(CaptureError, match=words):
        _run(argv)


def test_an_empty_capture_folder_is_refused(tmp_path):
    with pytest.raises(CaptureError, match="one sub-folder of images per target pose"):
        _run(["--captures", str(tmp_path), "--out", str(tmp_path / "c.yaml")])


def test_sources_are_mutually_exclusive(capsys):
    with pytest.raises(SystemExit):
        _run(["--simulate", "3", "--captures", "x", "--out", "c.yaml"])
    assert "not allowed with" in capsys.readouterr().err
