"""The decoder on the simulated rig's renderings (rig.sim), against its ground truth.

The issue's accuracy figures at the default rig settings: phase noise within 10 % of the
three-step floor sqrt(2/3) sigma / B, depth error <= 0.2 mm RMS on the plane and the sphere,
coverage of the lit pixels, the marker found at every pose, and no wrong fringe order on the face.
"""

import numpy as np
import pytest

from rig.patterns import fringe_patterns
from rig.sim.scenes import plane_scene, sphere_scene
from tests.rig.decode.face_truth import TIMES, assert_decoded_right, capture_face, neck_pixels, true_phase


def _modulation(images):
    """Three equal steps: B from the noiseless images, by the textbook formula (not the decoder's)."""
    i1, i2, i3 = images.astype(np.float64)
    return np.sqrt(3 * (i1 - i3) ** 2 + (2 * i2 - i1 - i3) ** 2) / 3


@pytest.fixture(scope="module", params=["plane", "plane tilted", "sphere"])
def scene_pair(request, renderer, spec):
    scene = {"plane": plane_scene(), "plane tilted": plane_scene(tilt_deg=(20.0, 10.0)),
             "sphere": sphere_scene()}[request.param]
    patterns = fringe_patterns(spec)
    return (request.param, renderer.render_set(scene, patterns, TIMES, rng=1),
            renderer.render_set(scene, patterns, TIMES, rng=2))


def test_phase_noise_is_within_10_percent_of_the_floor(scene_pair, decoder):
    """Noise from two captures of the same scene (half the variance of their difference), so a
    systematic error of the simulation would not hide in it."""
    name, a, b = scene_pair
    sa, sb = decoder.decode(a.images), decoder.decode(b.images)
    m = sa.mask & sb.mask
    diff = np.angle(np.exp(1j * (sa.wrapped_phase[m].astype(np.float64) - sb.wrapped_phase[m])))
    noise = np.sqrt(np.mean(diff ** 2) / 2)
    floor = np.sqrt(2 / 3) * a.truth.noise_std_rms[m] / _modulation(a.truth.images)[m]
    ratio = noise / np.sqrt(np.mean(floor ** 2))
    assert 0.9 < ratio < 1.1, (name, ratio)


def test_depth_error_is_within_0_2_mm_rms(scene_pair, decoder):
    name, a, _ = scene_pair
    scan = decoder.decode(a.images)
    m = scan.mask
    err = np.linalg.norm(scan.xyz[m].astype(np.float64) - a.truth.xyz[m], axis=1)
    assert np.sqrt(np.mean(err ** 2)) <= 0.2, name


def test_the_points_cover_the_lit_pixels_without_wrong_orders(scene_pair, decoder, spec):
    name, a, _ = scene_pair
    scan = decoder.decode(a.images)
    lit = a.truth.lit
    assert scan.status.marker_found, scan.status.warnings
    assert (scan.mask & lit).sum() >= 0.95 * lit.sum(), name
    assert not (scan.mask & ~lit).any()
    err = scan.absolute_phase[scan.mask] - true_phase(a.truth, spec)[scan.mask]
    assert np.abs(err).max() < np.pi


FACE_POSES = {
    "frontal": {}, "yaw +20": {"yaw_deg": 20}, "yaw -20": {"yaw_deg": -20}, "pitch +10": {"pitch_deg": 10},
    "pitch -10": {"pitch_deg": -10}, "at 700 mm": {"distance_mm": 700}, "at 950 mm": {"distance_mm": 950},
    "yaw +10 roll +8": {"yaw_deg": 10, "roll_deg": 8}, "yaw -30": {"yaw_deg": -30}, "yaw +30": {"yaw_deg": 30},
}


@pytest.mark.slow
@pytest.mark.parametrize("pose", list(FACE_POSES))
def test_face_no_wrong_fringe_order_marker_found(pose, face, renderer, decoder, spec):
    scene, captured = capture_face(face, renderer, spec, FACE_POSES[pose], list(FACE_POSES).index(pose) + 1)
    scan = decoder.decode(captured.images)
    truth = captured.truth
    assert_decoded_right(scan, truth, spec)
    m = scan.mask
    depth = np.linalg.norm(scan.xyz[m].astype(np.float64) - truth.xyz[m], axis=1)
    assert np.sqrt(np.mean(depth ** 2)) < 0.5
    # coverage of the face itself: the neck behind the jaw line is another surface, which the
    # marker's main cross on the face can't anchor (the chin's shadow links it, or the neck crosses)
    neck = neck_pixels(face, renderer, scene)
    face_lit = truth.lit & ~neck
    # the neck, with its own crosses where the chin casts no shadow on it: 0.930 (yaw +20) to 0.984 measured
    assert (m & truth.lit & neck).sum() >= 0.90 * (truth.lit & neck).sum(), "the neck is left out"
    assert (m & face_lit).sum() >= 0.95 * face_lit.sum()  # measured 0.951 (700 mm) to 0.987 (yaw +30)
    # the figure: the points cover 95 % of the pixels that both devices see, measured 0.952 (yaw
    # +20, 700 mm) to 0.986 (yaw +30); 0.936 (yaw +20) to 0.972 when every piece of a hole beside a
    # silhouette or an unreliable pixel was refused (fill_holes)
    assert (m & truth.lit).sum() >= 0.95 * truth.lit.sum()


#: Poses (with their render seeds) where the jaw line, seen at a slant, is a whole fringe step with a
#: one-pixel dark line between the chin and the neck whose two shading steps each pass the 20 % step
#: test: the unwrapping joined the neck to the face one fringe off there (11,500 wrong pixels) until
#: the texture test cut at such valleys (UnwrapSettings.texture_valleys).
JAW_VALLEY_POSES = {
    "random pose x33": ({"yaw_deg": 1.1041060479884592, "pitch_deg": -6.708669124225695,
                         "roll_deg": 6.895877195182358, "distance_mm": 705.7797500937364}, 533),
    "same pose rounded": ({"yaw_deg": 1.1, "pitch_deg": -6.7, "roll_deg": 6.9, "distance_mm": 706.0}, 1),
}


@pytest.mark.parametrize("case", list(JAW_VALLEY_POSES))
def test_a_slanted_jaw_line_does_not_join_the_neck_one_fringe_off(case, face, renderer, decoder, spec):
    kw, seed = JAW_VALLEY_POSES[case]
    _, captured = capture_face(face, renderer, spec, kw, seed)
    scan = decoder.decode(captured.images)
    truth = captured.truth
    assert_decoded_right(scan, truth, spec)
    m = scan.mask
    # measured 0.954 and 0.956 (0.957 and 0.959 with the neck joined one fringe off)
    assert (m & truth.lit).sum() >= 0.95 * truth.lit.sum()
