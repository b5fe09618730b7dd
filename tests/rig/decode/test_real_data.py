"""Unwrapping real captures (shared/data, see its README): no fringe-order error on the CPSD bust.

Skipped, with the reason, when FACETRACK_DATA does not name the data folder.
"""


import cv2
import numpy as np
import pytest

from rig.decode import analyze_fringes, unwrap_phase
from tests.data import data_path

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def bust():
    folder = data_path("cpsd/bust/") / "cpsd" / "bust"
    steps = [cv2.imread(str(folder / f"f4_s{j:02d}.png"), cv2.IMREAD_GRAYSCALE) for j in (1, 5, 9)]
    reference = np.load(folder / "reference_unwrapped_phase.npy")
    mask = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    return np.stack(steps), reference, mask


def test_the_bust_unwraps_without_fringe_order_errors(bust):
    """The bust's silhouette against the wall has stretches where the phase jumps by whole
    fringes (invisible in the phase); the shading test and the ordering test cut them."""
    steps, reference, mask = bust
    fringes = analyze_fringes(steps, 2 * np.pi * np.array([0, 4, 8]) / 12, min_modulation=20)
    result = unwrap_phase(fringes.wrapped_phase, fringes.valid, average=fringes.average)
    unwrapped = result.unwrapped_phase(fringes.wrapped_phase)
    order_offset = np.rint((reference - np.pi - unwrapped) / (2 * np.pi))  # reference: the authors' phase + pi
    checked = mask & (result.labels > 0)
    for label in np.unique(result.labels[checked]):
        offsets, counts = np.unique(order_offset[checked & (result.labels == label)], return_counts=True)
        assert len(offsets) == 1, f"component {label}: fringe orders off by {dict(zip(offsets, counts))}"
    assert checked.sum() / mask.sum() > 0.90


def test_without_the_shading_test_the_silhouette_is_bridged(bust):
    """What the shading test is for: the phase alone joins the bust to the wall with a wrong order."""
    steps, reference, mask = bust
    fringes = analyze_fringes(steps, 2 * np.pi * np.array([0, 4, 8]) / 12, min_modulation=20)
    result = unwrap_phase(fringes.wrapped_phase, fringes.valid)
    unwrapped = result.unwrapped_phase(fringes.wrapped_phase)
    order_offset = np.rint((reference - np.pi - unwrapped) / (2 * np.pi))
    largest = mask & (result.labels == 1)
    assert len(np.unique(order_offset[largest])) > 1
