"""Fringe orders of the components the marker doesn't reach (rig.decode.components), and the face's
coverage with them, against the simulator's ground truth."""

import numpy as np
import pytest

from rig.decode import UnwrapSettings, unwrap_phase
from rig.decode.components import AnchorSettings, anchor_components
from rig.patterns import fringe_patterns
from rig.sim.face import face_mesh
from rig.sim.render import Renderer
from rig.sim.scenes import face_scene, head_pose

H, W = 120, 240


def _pad(a, dtype):
    out = np.zeros((H + 2, W + 2), dtype)
    out[1:-1, 1:-1] = a
    return out


def _shadow_scene(gap_dn):
    """Two surfaces along the rows with a 20-pixel shadow between them: the projector coordinate (the
    true phase) is the same at both ends of the shadow, as behind any occluder's edge."""
    x = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    y = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    phase = 0.26 * x + 0.002 * (y - 60) ** 2 + 1.0
    right = x >= 120
    phase = np.where(right, phase - 0.26 * 20, phase)  # the 20 shadow columns take no projector columns
    shadow = (x >= 100) & (x < 120)
    rng = np.random.default_rng(5)
    wrapped = np.angle(np.exp(1j * (phase + rng.normal(0, 0.03, phase.shape)))).astype(np.float32)
    average = np.where(shadow, gap_dn, 60.0).astype(np.float32)
    modulation = np.where(shadow, 0.8, 45.0).astype(np.float32)
    return phase, wrapped, average, modulation, ~shadow


@pytest.mark.parametrize("gap_dn, anchored", [(12.0, True), (0.5, False)])
def test_a_component_behind_a_projector_shadow_gets_its_true_order(gap_dn, anchored):
    """A shadow (the gap sees a surface under room light, without fringes) fixes the order across it; a gap
    that sees nothing (darker than shadow_min_dn) tells nothing and leaves the component out."""
    phase, wrapped, average, modulation, valid = _shadow_scene(gap_dn)
    r = unwrap_phase(wrapped, valid, ordering=1, settings=UnwrapSettings(erode_open_borders=False))
    assert len(r.component_sizes) - 1 == 2
    true_k = {c: int(np.median(np.rint((phase - r.unwrapped_phase(wrapped))[r.labels == c] / (2 * np.pi))))
              for c in (1, 2)}
    left = int(r.labels[60, 50])
    right = 3 - left
    a = anchor_components(_pad(wrapped, np.float32), _pad(modulation, np.float32), _pad(average, np.float32),
                          _pad(valid, np.uint8), _pad(r.labels, np.int32), _pad(r.fringe_order, np.int32), 2, left,
                          true_k[left], 1, 1, AnchorSettings())
    assert a.anchored[left] and a.offsets[left] == true_k[left]
    assert bool(a.anchored[right]) is anchored
    if anchored:
        assert a.offsets[right] == true_k[right]
        assert a.votes[right] >= 100 and a.dissent[right] == 0 and a.residual[right] < 0.05


def test_anchor_settings_are_checked():
    phase, wrapped, average, modulation, valid = _shadow_scene(12.0)
    args = (_pad(wrapped, np.float32), _pad(modulation, np.float32), _pad(average, np.float32), _pad(valid, np.uint8),
            np.zeros((H + 2, W + 2), np.int32), np.zeros((H + 2, W + 2), np.int32), 1)
    with pytest.raises(Exception, match="tolerance"):
        anchor_components(*args, 1, 0, 1, 1, AnchorSettings(tolerance=0.7))
    with pytest.raises(Exception, match="anchor"):
        anchor_components(*args, 3, 0, 1, 1)


TIMES = [0.0, 1 / 120, 2 / 120]

#: Head poses of the coverage check, and a floor for the coverage of the lit pixels: measured 0.931-0.948
#: with the neck anchored through the chin's shadow and the eyes and lips filled in (0.72-0.92 with the
#: marker's component alone, Decoder(anchor=None)); each floor is just under that pose's figure. The
#: issue's 95 % is not reached yet: the rest is the grazing sides of the head, the jaw line and the
#: rings around the lips and nostrils.
POSES = {
    "frontal": ({}, 0.94),
    "yaw +10 roll +8": ({"yaw_deg": 10, "roll_deg": 8}, 0.92),
    "at 950 mm": ({"distance_mm": 950}, 0.94),
    "yaw -20 pitch -8": ({"yaw_deg": -20, "pitch_deg": -8}, 0.93),
    "yaw 10 pitch -8": ({"yaw_deg": 10, "pitch_deg": -8}, 0.93),
    "yaw 20 pitch -10": ({"yaw_deg": 20, "pitch_deg": -10}, 0.93),
    "at 750 mm": ({"distance_mm": 750}, 0.93),
    "yaw 15 pitch -5 roll 10": ({"yaw_deg": 15, "pitch_deg": -5, "roll_deg": 10}, 0.93),
}


@pytest.fixture(scope="module")
def face():
    return face_mesh()


@pytest.fixture(scope="module")
def renderer(calibration):
    return Renderer(calibration)


@pytest.mark.slow
@pytest.mark.parametrize("pose", list(POSES))
def test_face_coverage_with_the_neck_anchored_and_no_wrong_order(pose, face, renderer, decoder, spec):
    kwargs, floor = POSES[pose]
    scene = face_scene(face=face, pose=head_pose(head_center=face.head_center, **kwargs))
    captured = renderer.render_set(scene, fringe_patterns(spec), TIMES, rng=200 + list(POSES).index(pose))
    scan = decoder.decode(captured.images)
    truth = captured.truth
    assert scan.status.ok, scan.status.warnings
    m = scan.mask
    err = scan.absolute_phase[m] - 2 * np.pi * truth.projector_uv[..., 0][m] / spec.pitch
    assert np.abs(err).max() < np.pi, f"{int((np.abs(err) >= np.pi).sum())} pixels with a wrong fringe order"
    assert scan.status.n_components_dropped == 0, scan.status.warnings
    assert (m & truth.lit).sum() >= floor * truth.lit.sum()


def _albedo_scene(shape):
    """A smooth surface (no depth step) with a darker albedo band that the unwrapping's texture test cuts
    at: a ring around a disc (an island of the surface) or a band across the whole image."""
    x = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    y = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    phase = 0.26 * x + 0.002 * (y - 60) ** 2 + 1.0
    if shape == "ring":
        r = np.hypot(x - 120, y - 60)
        dark = (r >= 18) & (r < 25)
    else:
        dark = (y >= 50) & (y < 57)
    rng = np.random.default_rng(6)
    wrapped = np.angle(np.exp(1j * (phase + rng.normal(0, 0.03, phase.shape)))).astype(np.float32)
    average = np.where(dark, 25.0, 60.0).astype(np.float32)
    modulation = 0.75 * average
    return phase, wrapped, average, modulation


@pytest.mark.parametrize("shape, anchored", [("ring", True), ("band", False)])
def test_an_island_of_the_same_surface_is_anchored_across_its_albedo_edge_and_nothing_else(shape, anchored):
    """Across an albedo edge the phase runs on (the chained wrapped steps give the order), but so it
    does across a depth step of a whole fringe: the surface gaps count only for a component enclosed by
    the anchored one (an island: eyes, lips, nostrils), never for one that reaches elsewhere (the neck)."""
    phase, wrapped, average, modulation = _albedo_scene(shape)
    r = unwrap_phase(wrapped, average=average, ordering=1,
                     settings=UnwrapSettings(texture_step=0.2, texture_min_dn=8.0, erode_open_borders=False))
    assert len(r.component_sizes) - 1 == 2
    true_k = {c: int(np.median(np.rint((phase - r.unwrapped_phase(wrapped))[r.labels == c] / (2 * np.pi))))
              for c in (1, 2)}
    big, small = (1, 2) if r.component_sizes[1] >= r.component_sizes[2] else (2, 1)
    a = anchor_components(_pad(wrapped, np.float32), _pad(modulation, np.float32), _pad(average, np.float32),
                          np.ones((H + 2, W + 2), np.uint8) * _pad(np.ones((H, W)), np.uint8), _pad(r.labels, np.int32),
                          _pad(r.fringe_order, np.int32), 2, big, true_k[big], 1, 1)
    assert bool(a.anchored[small]) is anchored
    if anchored:
        assert a.offsets[small] == true_k[small] and a.via[small] == 0


@pytest.mark.slow
def test_a_neck_without_a_shadow_under_the_chin_is_left_out_not_guessed(face, renderer, decoder, spec):
    """Turned 20 degrees towards the projector, the chin casts no shadow on the neck: nothing fixes the
    neck's order (the phase runs on smoothly from the chin with a whole fringe missing), so it is left
    out and the status says so."""
    scene = face_scene(face=face, pose=head_pose(head_center=face.head_center, yaw_deg=20))
    captured = renderer.render_set(scene, fringe_patterns(spec), TIMES, rng=2)
    scan = decoder.decode(captured.images)
    m = scan.mask
    err = scan.absolute_phase[m] - 2 * np.pi * captured.truth.projector_uv[..., 0][m] / spec.pitch
    assert np.abs(err).max() < np.pi
    assert scan.status.n_components_dropped >= 1 and scan.status.pixels_dropped > 10_000
    assert any("can't be anchored" in w for w in scan.status.warnings)
