"""One reader of camera image files for every command."""

import cv2
import numpy as np
import pytest

from rig.image_files import read_gray, read_gray_stack


class Bad(Exception):
    pass


def _write(path, image):
    assert cv2.imwrite(str(path), image)
    return path


def test_gray_images_read_back_exactly(tmp_path):
    rng = np.random.default_rng(0)
    a8 = rng.integers(0, 256, (6, 5), dtype=np.uint8)
    a16 = rng.integers(0, 65536, (6, 5), dtype=np.uint16)
    np.testing.assert_array_equal(read_gray(_write(tmp_path / "a.png", a8), Bad), a8)
    np.testing.assert_array_equal(read_gray(_write(tmp_path / "b.png", a16), Bad), a16)
    stack = read_gray_stack([tmp_path / "a.png", _write(tmp_path / "c.png", a8[::-1])], Bad)
    assert stack.shape == (2, 6, 5) and stack.dtype == np.uint8
    np.testing.assert_array_equal(stack[1], a8[::-1])


def test_gray_saved_as_three_equal_channels_is_gray(tmp_path):
    a = np.arange(30, dtype=np.uint8).reshape(6, 5)
    np.testing.assert_array_equal(read_gray(_write(tmp_path / "rgb.png", np.dstack([a, a, a])), Bad), a)


@pytest.mark.parametrize("name, image, message", [
    ("colour.png", np.dstack([np.zeros((4, 4), np.uint8), np.ones((4, 4), np.uint8), np.zeros((4, 4), np.uint8)]),
     "expected a grayscale camera image, got 3 channels"),
    ("float.tiff", np.zeros((4, 4), np.float32), "expected 8- or 16-bit pixels, got float32"),
])
def test_what_is_not_a_camera_image_is_refused_by_name(tmp_path, name, image, message):
    path = _write(tmp_path / name, image)
    with pytest.raises(Bad, match=f"{name}: {message}"):
        read_gray(path, Bad)


def test_missing_unreadable_and_mismatched_files_are_named(tmp_path):
    with pytest.raises(Bad, match="nothing.png: no such file"):
        read_gray(tmp_path / "nothing.png", Bad)
    (tmp_path / "text.png").write_text("not a png")
    with pytest.raises(Bad, match="text.png: not an image OpenCV can read"):
        read_gray(tmp_path / "text.png", Bad)
    a = _write(tmp_path / "a.png", np.zeros((4, 4), np.uint8))
    b = _write(tmp_path / "b.png", np.zeros((4, 5), np.uint8))
    c = _write(tmp_path / "c.png", np.zeros((4, 4), np.uint16))
    with pytest.raises(Bad, match=r"b.png: expected 4x4 uint8 like the first image, got 5x4 uint8"):
        read_gray_stack([a, b], Bad)
    with pytest.raises(Bad, match=r"c.png: expected 4x4 uint8 like the first image, got 4x4 uint16"):
        read_gray_stack([a, c], Bad)
    with pytest.raises(Bad, match="none given"):
        read_gray_stack([], Bad)
