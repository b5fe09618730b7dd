"""Camera images from files: one reader, so every command checks them alike.

The decoder takes 8- or 16-bit grayscale images (:mod:`rig.decode.fringe`); a
camera tool may save gray as three equal colour channels, which is accepted.
"""

from __future__ import annotations

import os
from typing import Iterable

import cv2
import numpy as np

__all__ = ["read_gray", "read_gray_stack"]


def read_gray(path: str | os.PathLike, error: type[Exception]) -> np.ndarray:
    """(H, W) uint8 or uint16 grayscale image from ``path``.

    Raises ``error`` naming the file when it is missing, unreadable, in colour (three channels that
    differ) or not of 8- or 16-bit pixels.
    """
    if not os.path.isfile(path):
        raise error(f"image {path}: no such file")
    image = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise error(f"image {path}: not an image OpenCV can read")
    if image.ndim == 3:
        if image.shape[2] in (3, 4) and all(np.array_equal(image[..., 0], image[..., c]) for c in (1, 2)):
            image = image[..., 0]  # gray stored as RGB
        else:
            raise error(f"image {path}: expected a grayscale camera image, got {image.shape[2]} channels")
    if image.dtype not in (np.uint8, np.uint16):
        raise error(f"image {path}: expected 8- or 16-bit pixels, got {image.dtype}")
    return np.ascontiguousarray(image)


def read_gray_stack(files: Iterable[str | os.PathLike], error: type[Exception]) -> np.ndarray:
    """(N, H, W) grayscale images from ``files``, in that order, by :func:`read_gray`.

    Raises ``error`` also for an image of another size or pixel type than the first.
    """
    images: list[np.ndarray] = []
    for f in files:
        im = read_gray(f, error)
        if images and (im.shape != images[0].shape or im.dtype != images[0].dtype):
            raise error(f"image {f}: expected {images[0].shape[1]}x{images[0].shape[0]} {images[0].dtype} like the "
                        f"first image, got {im.shape[1]}x{im.shape[0]} {im.dtype}")
        images.append(im)
    if not images:
        raise error("images: none given")
    return np.stack(images)
