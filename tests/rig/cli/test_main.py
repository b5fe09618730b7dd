"""The ``rig`` command as a user runs it: patterns, decode, demo, replay."""

import json

import cv2
import h5py
import numpy as np
import pytest

from rig.calibration import save_calibration
from rig.cli import main
from rig.decode import Decoder
from rig.patterns import PatternSpec, fringe_patterns, unpack_dlpc350
from rig.record import Recording
from rig.scan import load_scan
from rig.sim.devices import SimulatedRig
from rig.sim.scenes import plane_scene


def test_patterns_writes_the_set_in_projection_order(tmp_path, capsys):
    spec_file = tmp_path / "spec.yaml"
    spec_file.write_text("pitch: 18\norientation: horizontal\nwidth: 640\nheight: 400\n")
    assert main(["patterns", "--out", str(tmp_path / "p"), "--spec", str(spec_file),
                 "--dlpc350", str(tmp_path / "frame.png")]) == 0
    expected = fringe_patterns(PatternSpec(pitch=18, orientation="horizontal", width=640, height=400))
    written = [cv2.imread(str(tmp_path / "p" / f"{k:02d}.png"), cv2.IMREAD_UNCHANGED) for k in range(3)]
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == ["00.png", "01.png", "02.png"]
    for k in range(3):
        assert written[k].dtype == np.uint8 and written[k].shape == (400, 640)
        np.testing.assert_array_equal(written[k], expected[k])
    frame = cv2.imread(str(tmp_path / "frame.png"), cv2.IMREAD_COLOR)[..., ::-1]  # BGR on disk -> RGB
    np.testing.assert_array_equal(unpack_dlpc350(np.ascontiguousarray(frame)), expected)
    assert "3 patterns of 640x400" in capsys.readouterr().out


def test_patterns_bad_spec_is_a_clear_error(tmp_path, capsys):
    spec_file = tmp_path / "spec.json"
    spec_file.write_text('{"pitch": -3}')
    assert main(["patterns", "--out", str(tmp_path), "--spec", str(spec_file)]) == 2
    assert "pitch" in capsys.readouterr().err


@pytest.fixture(scope="module")
def captured_plane(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plane")
    rig = SimulatedRig(plane_scene(distance=820.0, tilt_deg=(10.0, -15.0)), rng=3)
    captured = rig.capture_set()
    paths = []
    for k, image in enumerate(captured.images):
        paths.append(folder / f"cam_{k}.png")
        cv2.imwrite(str(paths[-1]), image)
    save_calibration(rig.calibration, folder / "cal.yaml")
    return folder, paths, captured, rig.calibration


@pytest.mark.parametrize("suffix", [".npz", ".ply"])
def test_decode_writes_what_the_decoder_measured(captured_plane, suffix, capsys):
    folder, paths, captured, calibration = captured_plane
    out = folder / f"scan{suffix}"
    assert main(["decode", "--calibration", str(folder / "cal.yaml"), *map(str, paths), "--out", str(out)]) == 0
    expected = Decoder(calibration, PatternSpec()).decode(captured.images)
    loaded = load_scan(out)
    if suffix == ".npz":
        with np.load(out) as npz:
            assert npz["xyz"].shape == (480, 640, 3) and npz["xyz"].dtype == np.float32
            assert npz["texture"].shape == (480, 640) and npz["quality"].shape == (480, 640)
            np.testing.assert_array_equal(np.isnan(npz["xyz"][..., 2]), ~expected.mask)
    np.testing.assert_allclose(loaded.points, expected.points, atol=1e-4)
    # The plane is where the simulator put it.
    truth = captured.truth.xyz[expected.mask]
    assert np.sqrt(np.mean(np.sum((loaded.points - truth) ** 2, axis=1))) < 0.2
    assert "points" in capsys.readouterr().out


def test_decode_bad_inputs_name_the_problem(captured_plane, tmp_path, capsys):
    folder, paths, _, _ = captured_plane
    cal = str(folder / "cal.yaml")
    assert main(["decode", "--calibration", cal, *map(str, paths[:2]), "--out", str(tmp_path / "a.ply")]) == 2
    assert "3" in capsys.readouterr().err
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 10), np.uint8))
    assert main(["decode", "--calibration", cal, str(paths[0]), str(paths[1]), str(small),
                 "--out", str(tmp_path / "b.ply")]) == 2
    assert "small.png: expected 640x480 uint8 like the first image, got 10x10" in capsys.readouterr().err
    assert main(["decode", "--calibration", cal, *map(str, paths), "--out", str(tmp_path / "c.txt")]) == 2
    assert ".ply or .npz" in capsys.readouterr().err
    assert main(["decode", "--calibration", str(tmp_path / "none.yaml"), *map(str, paths),
                 "--out", str(tmp_path / "d.ply")]) == 2
    assert "no such file" in capsys.readouterr().err
    dark = [tmp_path / f"dark{k}.png" for k in range(3)]
    for p in dark:
        cv2.imwrite(str(p), np.zeros((480, 640), np.uint8))
    assert main(["decode", "--calibration", cal, *map(str, dark), "--out", str(tmp_path / "e.ply")]) == 2
    assert "no usable fringes" in capsys.readouterr().err
    assert not (tmp_path / "e.ply").exists()


@pytest.mark.slow
def test_demo_records_and_tracks_a_smile_live(tmp_path, capsys):
    """The README's main command, shortened to 10 3D frames: everything it promises is there and sound."""
    assert main(["demo", "--out", str(tmp_path), "--seconds", "0.25"]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    with Recording.open(tmp_path / "recording.h5") as recording:
        assert recording.complete and recording.n_frames == 30 == report["frames_recorded"]
        assert recording.trigger_indices.tolist() == list(range(30))
    meshes = np.load(tmp_path / "meshes.npz")
    assert meshes["vertices"].shape[0] == 10 and meshes["faces"].max() < meshes["vertices"].shape[1]
    assert report["tracked"] == 10 and report["pipeline"]["drops"]["lossless"] == 0
    assert report["marker_rms_mm"] < 1.5  # the paper's markers: about 1 mm
    assert len(report["marker_rms_per_marker_mm"]) >= 4
    first = report["first_set"]
    # a wrong fringe order is a depth error of a whole fringe (about 43 mm at 800 mm): none anywhere
    assert first["wrong_fringe_orders"] == 0 and first["coverage"] >= 0.9
    # The RMS covers every decoded point: since the lips, eyes and neck are decoded too (coverage 72.7 ->
    # 91.9 %), dim grazing pixels whose noise grows as 1/B (1.3 mm RMS at B < 10 DN, 0.36 mm at B >= 50 DN,
    # on a subject that moves between the three exposures) bring it from below 0.4 to 0.44 mm.
    assert first["depth_rms_mm"] < 0.5
    scan = load_scan(tmp_path / "scan.npz")
    assert scan.mask.sum() == report["first_set"]["n_points"] > 50_000
    for name in ("report/marker_errors.png", "report/markers_mouth_corner_left.png", "camera_00.png",
                 "calibration.yaml", "spec.json", "scan.ply", "texture.png", "depth.png"):
        assert (tmp_path / name).stat().st_size > 0
    printed = capsys.readouterr().out
    assert "wrong fringe orders: 0" in printed and str(tmp_path / "recording.h5") in printed

    # rig replay: the recording through the same path again gives the same meshes
    assert main(["replay", str(tmp_path / "recording.h5"), "--results", str(tmp_path / "replay.h5")]) == 0
    assert "10 tracked (0 failed), lossless drops 0" in capsys.readouterr().out
    with h5py.File(tmp_path / "replay.h5", "r") as f:
        order = np.argsort(f["frame_index"][()])
        np.testing.assert_allclose(f["vertices"][()][order], meshes["vertices"], atol=0.05)
    assert main(["replay", str(tmp_path / "missing.h5"), "--results", str(tmp_path / "r.h5")]) == 2


@pytest.mark.parametrize("settings, given, expected", [
    ({"source": "simulated", "subject": {"kind": "smile", "n_frames": 10}}, None, "scene"),
    ({"source": "hardware"}, None, "auto"),  # a real rig's recording: the tracker finds the face
    ({"source": "simulated", "subject": {"kind": "smile", "n_frames": 10}}, "auto", "auto"),
])
def test_replay_tracks_from_the_subject_or_the_face_it_finds(tmp_path, settings, given, expected):
    from rig.cli.replay import _landmarks
    from rig.devices import Frame
    from rig.patterns import PatternSpec
    from rig.record import Recorder
    from rig.sim.calibration import simulated_calibration

    path = tmp_path / "rec.h5"
    with Recorder(path, simulated_calibration(), PatternSpec(), settings) as rec:
        rec.write(Frame(np.zeros((480, 640), np.uint8), 0, 0.0, 8000.0, 0))
    assert _landmarks(path, given, load=lambda p: pytest.fail("no file to load")) == expected
    assert _landmarks(path, "lm.json", load=lambda p: {"loaded": p}) == {"loaded": "lm.json"}
