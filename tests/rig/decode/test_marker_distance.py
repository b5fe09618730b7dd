"""The absolute phase from a further cross when the main one falls off the face (rig.decode.marker).

The projector's axis crosses the camera's at 800 mm and sweeps about 50 mm across the face per
200 mm of depth: at 1000 mm the main cross (projector (456, 570)) lands on the face's left
silhouette, where the grazing light leaves its vertical arm without usable fringes, and the
marker used to be "not found" with nothing decoded. A further cross seen whole on a component
(the forehead's, or the neck's at (536, 998)) now anchors it, and the others are linked to it as to
the main cross's. Known answers from the simulator: the true absolute phase ``2 pi u / pitch`` of
the projector column each pixel sees.
"""

import numpy as np
import pytest

from rig.decode import DecodeError
from rig.decode.marker import find_further_marker
from tests.rig.decode.face_truth import assert_decoded_right, capture_face, neck_pixels, wrong_orders

#: Poses (with their render seeds) at which the main cross is not found (on the face's silhouette)
#: and the forehead's cross is seen whole on the face
FAR_POSES = {
    "frontal at 1000 mm": ({"distance_mm": 1000.0}, 6000),
    "small turn at 1000 mm": ({"distance_mm": 1000.0, "yaw_deg": -0.53, "pitch_deg": -4.99, "roll_deg": 2.12}, 6001),
}

#: The pose of the issue's report (999 mm): the forehead's cross falls on the silhouette too, the jaw
#: line runs along the epipolar lines (no projector shadow links the face to the neck): only the
#: neck's cross is seen whole
REPORTED_POSE = ({"yaw_deg": -2.6043212265630586, "pitch_deg": 1.9721665362520788, "roll_deg": -4.31883039937342,
                  "distance_mm": 999.0969512078734}, 924)


@pytest.mark.parametrize("case", list(FAR_POSES))
def test_a_further_cross_anchors_the_face_when_the_main_one_is_on_its_silhouette(case, face, renderer, decoder, spec):
    kw, seed = FAR_POSES[case]
    _, captured = capture_face(face, renderer, spec, kw, seed)
    truth = captured.truth
    scan = decoder.decode(captured.images)
    assert_decoded_right(scan, truth, spec)
    assert any("main cross is not seen whole" in w for w in scan.status.warnings), scan.status.warnings
    m = scan.mask
    # the figure: 95 % of the pixels both devices see; measured 0.956 and 0.960
    assert (m & truth.lit).sum() >= 0.95 * truth.lit.sum()


def test_the_reported_pose_decodes_the_neck_by_its_cross_and_flags_the_face(face, renderer, decoder, spec):
    kw, seed = REPORTED_POSE
    scene, captured = capture_face(face, renderer, spec, kw, seed)
    truth = captured.truth
    scan = decoder.decode(captured.images)
    assert_decoded_right(scan, truth, spec)
    m = scan.mask
    neck = neck_pixels(face, renderer, scene)
    assert (m & truth.lit & neck).sum() >= 0.90 * (truth.lit & neck).sum(), "the neck is left out"
    # what no cross anchors is left out, and said so (never a silent partial cloud)
    if (m & truth.lit).sum() < 0.95 * truth.lit.sum():
        assert scan.status.n_components_dropped > 0 and scan.status.pixels_dropped > 0
        assert any("can't be anchored" in w for w in scan.status.warnings), scan.status.warnings


def test_beyond_the_crosses_reach_the_scan_is_right_or_flagged(face, renderer, decoder, spec):
    # at 1100 mm every cross falls off the surfaces or on their silhouettes (measured: not found)
    _, captured = capture_face(face, renderer, spec, {"distance_mm": 1100.0}, 6100)
    scan = decoder.decode(captured.images)
    if scan.status.marker_found:
        assert wrong_orders(scan, captured.truth, spec) == 0
    else:
        assert not scan.status.ok and not scan.mask.any()
        assert "marker not found" in " ".join(scan.status.warnings)


def test_find_further_marker_checks_the_component_sizes(decoder):
    pad = np.zeros((10, 12), np.float32)
    lab = np.zeros((10, 12), np.int32)
    with pytest.raises(DecodeError, match=r"sizes: expected \(3,\)"):
        find_further_marker(decoder.marker, decoder.phase_to_depth, pad, pad, pad, np.zeros((10, 12), np.uint8), lab,
                            lab, 2, np.zeros(5, np.int64))
