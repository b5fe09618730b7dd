"""The ChArUco target: its geometry, its description files, and its corners found in an image."""

import json

import numpy as np
import pytest

from rig.calibrate.target import ChArUcoTarget, TargetError, detect_target, load_target
from rig.sim.calibration import simulated_calibration
from rig.sim.render import Renderer
from rig.sim.target import target_poses, target_scene


def test_object_points_are_the_opencv_board_corners_in_id_order():
    t = ChArUcoTarget()
    np.testing.assert_allclose(t.object_points(), t.board().getChessboardCorners(), atol=1e-6)
    assert t.n_corners == (t.squares_x - 1) * (t.squares_y - 1) == len(t.object_points())


def test_corners_found_in_the_print_sit_where_the_board_frame_says():
    """Print pixel (col, row) has its centre at board ((col + 0.5) / s, (row + 0.5) / s) mm."""
    t = ChArUcoTarget()
    s = 10.0
    image = np.rint(t.print_image(s) * 255).astype(np.uint8)
    d = detect_target(image, t)
    assert len(d.ids) == t.n_corners
    mm = (d.image_points + 0.5) / s
    np.testing.assert_allclose(mm, t.object_points()[d.ids, :2], atol=0.01)


@pytest.fixture(scope="module")
def renderer():
    return Renderer(simulated_calibration())


@pytest.mark.parametrize("pose_index", [0, 3, 8])
def test_corners_in_a_rendered_image_are_within_0_05_px_of_the_truth(renderer, pose_index):
    """Known answer: the board's corners projected with the true camera model."""
    t = ChArUcoTarget()
    pose = target_poses(12, t, rng=1)[pose_index]
    scene = target_scene(t, pose)
    albedo = renderer.geometry(scene.mesh_at(0.0)).albedo
    d = detect_target((albedo * 400).astype(np.float32), t)
    truth = renderer.calibration.project_to_camera(scene.corners)
    assert len(d.ids) >= 0.5 * t.n_corners
    err = d.image_points - truth[d.ids]
    assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.05


def test_no_board_gives_the_reason_not_an_exception():
    t = ChArUcoTarget()
    rng = np.random.default_rng(0)
    d = detect_target(rng.uniform(90, 110, (480, 640)), t)
    assert not d.found and d.reason.startswith("target not found")
    d = detect_target(np.zeros((480, 640)), t)
    assert not d.found and "uniform" in d.reason


@pytest.mark.parametrize("bad, words", [
    (np.zeros((480, 640, 3)), "2-D grayscale"),
    (np.full((480, 640), np.nan), "finite"),
    (np.zeros((8, 8)), "at least 16x16"),
])
def test_bad_texture_images_raise_naming_the_argument(bad, words):
    with pytest.raises(TargetError, match="texture") as info:
        detect_target(bad, ChArUcoTarget())
    assert words in str(info.value)


def test_target_files_load_and_bad_ones_say_what_is_wrong(tmp_path):
    good = tmp_path / "board.json"
    good.write_text(json.dumps({"squares_x": 9, "squares_y": 6, "square_mm": 25.0, "marker_mm": 15.0}))
    t = load_target(good)
    assert (t.squares_x, t.squares_y, t.square_mm, t.marker_mm) == (9, 6, 25.0, 15.0)
    assert load_target(None) == ChArUcoTarget()
    cases = {
        "missing.yaml": (None, "no such file"),
        "broken.yaml": ("squares_x: [1, 2", "not valid JSON/YAML"),
        "list.yaml": ("- 1\n- 2\n", "expected a mapping"),
        "marker.yaml": ("square_mm: 10\nmarker_mm: 12\n", "marker_mm: expected less than square_mm"),
        "dict.yaml": ("dictionary: DICT_NOPE\n", "dictionary"),
        "small.yaml": ("squares_x: 20\nsquares_y: 20\ndictionary: DICT_4X4_50\n", "holds 50 markers"),
        "extra.yaml": ("colour: red\n", "colour"),
    }
    for name, (text, words) in cases.items():
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        with pytest.raises(TargetError, match="target description") as info:
            load_target(path)
        assert words in str(info.value), (name, str(info.value))


def test_print_resolution_must_give_whole_pixels():
    with pytest.raises(TargetError, match="px_per_mm"):
        ChArUcoTarget().print_image(0.0)
    with pytest.raises(TargetError, match="whole number"):
        ChArUcoTarget(square_mm=18.05, marker_mm=10.0).print_image(10.0)
