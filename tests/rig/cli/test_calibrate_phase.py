"""``rig calibrate-phase`` end to end on simulated board captures with a projector gamma of 2.2.

The written calibration loads, holds the table and the gamma, and decoding a sphere with it cuts
the phase error against the simulator's truth at least 5x (issue 5); the marker is then found
with every fringe order right.
"""

import argparse

import cv2
import numpy as np
import pytest

from rig.cli.calibrate_phase import add_parser
from rig.calibration import load_calibration, save_calibration
from rig.decode import DecodeError, Decoder, analyze_fringes
from rig.demo import scan_accuracy
from rig.patterns import PatternSpec, fringe_patterns
from rig.sim.calibration import simulated_calibration
from rig.sim.render import Renderer, RenderSettings
from rig.sim.scenes import plane_scene, sphere_scene

TIMES = [0.0, 1 / 120, 2 / 120]
GAMMA = 2.2


def _run(argv):
    parser = argparse.ArgumentParser(prog="rig")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["calibrate-phase", *argv])
    return args.func(args)


def _wrap(x):
    return np.angle(np.exp(1j * np.asarray(x, np.float64)))


@pytest.fixture(scope="module")
def rig_files(tmp_path_factory):
    """The rig's calibration file and two board sets (frontal, tilted) as PNG folders."""
    root = tmp_path_factory.mktemp("phase")
    calibration = simulated_calibration()
    save_calibration(calibration, root / "rig.yaml")
    renderer = Renderer(calibration, RenderSettings(projector_gamma=GAMMA))
    patterns = fringe_patterns(PatternSpec())
    boards = []
    for i, (distance, tilt) in enumerate([(800.0, (0.0, 0.0)), (760.0, (15.0, 5.0))]):
        rendered = renderer.render_set(plane_scene(distance=distance, tilt_deg=tilt), patterns, TIMES, rng=i)
        folder = root / f"board_{i}"
        folder.mkdir()
        for k, image in enumerate(rendered.images):
            cv2.imwrite(str(folder / f"{k:02d}.png"), image)
        boards.append(folder)
    return root, calibration, renderer, boards


@pytest.fixture(scope="module")
def written(rig_files):
    root, _, _, boards = rig_files
    out = root / "rig_with_table.yaml"
    parser_out = _run(["--calibration", str(root / "rig.yaml"), *map(str, boards), "--out", str(out)])
    return parser_out, out


def test_the_command_writes_a_calibration_with_the_table_and_the_gamma(written, rig_files, capsys):
    rc, out = written
    assert rc == 0
    cal = load_calibration(out)
    truth = rig_files[1]
    np.testing.assert_allclose(cal.camera_matrix, truth.camera_matrix)
    np.testing.assert_allclose(cal.R, truth.R)
    assert cal.projector_gamma == pytest.approx(GAMMA, abs=0.05)
    assert cal.phase_lut is not None and cal.phase_lut.size == 128
    np.testing.assert_allclose(cal.phase_lut_shifts, PatternSpec().shifts, atol=1e-9)
    # gamma 2.2 bends the three-step phase by about 0.2 rad RMS
    assert 0.15 < np.sqrt(np.mean(cal.phase_lut ** 2)) < 0.3


def test_the_command_prints_the_phase_error_before_and_after_and_the_gamma(rig_files, tmp_path, capsys):
    root, _, _, boards = rig_files
    assert _run(["--calibration", str(root / "rig.yaml"), str(boards[0]), "--out", str(tmp_path / "c.yaml")]) == 0
    text = capsys.readouterr().out
    line = next(ln for ln in text.splitlines() if ln.startswith("phase error"))
    before, after = [float(w) for w in line.split() if w.replace(".", "", 1).isdigit()][:2]
    assert before > 0.15 and before / after >= 5
    gamma_line = next(ln for ln in text.splitlines() if ln.startswith("projector gamma"))
    assert float(gamma_line.split()[2]) == pytest.approx(GAMMA, abs=0.05)


def test_a_sphere_decoded_with_the_written_calibration_has_5x_less_phase_error(written, rig_files):
    _, out = written
    _, calibration, renderer, _ = rig_files
    spec = PatternSpec()
    rendered = renderer.render_set(sphere_scene(), fringe_patterns(spec), TIMES, rng=11)
    truth = 2 * np.pi * rendered.truth.projector_uv[..., 0] / spec.pitch
    plain = Decoder(calibration, spec).decode(rendered.images)
    corrected = Decoder(load_calibration(out), spec).decode(rendered.images)
    m = analyze_fringes(rendered.images, spec.shifts, min_modulation=8.0).valid & rendered.truth.lit
    before = np.sqrt(np.mean(_wrap(plain.wrapped_phase - truth)[m] ** 2))
    after = np.sqrt(np.mean(_wrap(corrected.wrapped_phase - truth)[m] ** 2))
    assert before > 0.15
    assert before / after >= 5.0, (before, after)
    # and the calibration's gamma lets the marker be found: every fringe order right
    assert corrected.status.marker_found, corrected.status.warnings
    accuracy = scan_accuracy(corrected, rendered.truth, spec)
    assert accuracy.wrong_fringe_orders == 0
    assert accuracy.phase_rms_rad < 0.05


def test_a_board_set_with_the_wrong_number_of_images_is_refused(rig_files, tmp_path):
    root, _, _, boards = rig_files
    short = tmp_path / "short"
    short.mkdir()
    cv2.imwrite(str(short / "00.png"), cv2.imread(str(boards[0] / "00.png"), cv2.IMREAD_UNCHANGED))
    with pytest.raises(DecodeError, match="expected 3 images"):
        _run(["--calibration", str(root / "rig.yaml"), str(short), "--out", str(tmp_path / "c.yaml")])
    with pytest.raises(DecodeError, match="no such folder"):
        _run(["--calibration", str(root / "rig.yaml"), str(tmp_path / "missing"), "--out", str(tmp_path / "c.yaml")])
