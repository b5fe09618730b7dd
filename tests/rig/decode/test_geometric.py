"""Absolute phase without the marker: the geometric constraint (An, Hyun & Zhang 2016), simulated rig.

The simulated rig's fringe period is about 43 mm of depth at 800 mm, so a slab of 30 mm is less
than one fringe deep along every ray.
"""

import numpy as np
import pytest

from rig.calibration import from_projection_matrices
from rig.decode import DecodeError, Decoder
from rig.decode.geometric import absolute_phase, depth_slab, geometric_constraint
from rig.patterns import PatternSpec, fringe_patterns
from rig.sim.render import Renderer
from rig.sim.scenes import merge_meshes, plane_scene, sphere_mesh, MeshScene

TIMES = [0.0, 1 / 120, 2 / 120]
SLAB = (785.0, 815.0)


@pytest.fixture(scope="module")
def no_marker():
    return PatternSpec(marker=None)


@pytest.fixture(scope="module")
def geometric_decoder(calibration, no_marker):
    return Decoder(calibration, no_marker, absolute_phase="geometric", depth_range=SLAB)


def _true_phase(rendered, spec):
    return 2 * np.pi * rendered.truth.projector_uv[..., 0].astype(np.float64) / spec.pitch


def test_the_minimum_phase_map_is_the_phase_of_the_nearest_plane(calibration, no_marker):
    constraint = geometric_constraint(calibration, no_marker, SLAB)
    rendered = Renderer(calibration).render_set(plane_scene(distance=SLAB[0]), fringe_patterns(no_marker), TIMES,
                                                rng=0)
    seen = rendered.truth.lit & constraint.usable
    truth = _true_phase(rendered, no_marker)
    # the projector column grows with depth on this rig: the nearest plane has the smallest phase
    np.testing.assert_allclose(constraint.minimum_phase[seen], truth[seen], atol=2e-3)
    span = constraint.phase_span[seen] / (2 * np.pi)
    assert 0.5 < span.min() and span.max() < 0.9


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (3.0, -2.0)])
def test_a_plane_in_the_range_decodes_without_a_marker(calibration, no_marker, geometric_decoder, tilt):
    rendered = Renderer(calibration).render_set(plane_scene(distance=800.0, tilt_deg=tilt),
                                                fringe_patterns(no_marker), TIMES, rng=1)
    scan = geometric_decoder.decode(rendered.images)
    assert scan.status.ok
    lit = rendered.truth.lit
    assert (scan.mask & lit).sum() >= 0.98 * lit.sum()
    m = scan.mask
    # every fringe order right: the absolute phase within noise of the truth
    err = scan.absolute_phase[m] - _true_phase(rendered, no_marker)[m]
    assert np.max(np.abs(err)) < 0.5
    depth = np.linalg.norm(scan.xyz[m] - rendered.truth.xyz[m], axis=1)
    assert np.sqrt(np.mean(depth ** 2)) < 0.2


def test_disconnected_surfaces_decode_pixel_by_pixel(calibration, no_marker, geometric_decoder):
    """A sphere cap in front of a plane, both inside the range: no spatial path is needed
    between them, where the marker could anchor only one of them."""
    ball = sphere_mesh(center=(-40.0, 0.0, 830.0), radius=30.0, resolution_mm=2.0)
    wall = plane_scene(distance=808.0).mesh_at(0.0)
    scene = MeshScene(merge_meshes(ball, wall))
    rendered = Renderer(calibration).render_set(scene, fringe_patterns(no_marker), TIMES, rng=2)
    scan = geometric_decoder.decode(rendered.images)
    truth = rendered.truth
    in_range = truth.lit & (truth.xyz[..., 2] > SLAB[0] + 1) & (truth.xyz[..., 2] < SLAB[1] - 1)
    ball_pixels = in_range & (truth.xyz[..., 2] < 805)
    assert ball_pixels.sum() > 1000
    assert (scan.mask & ball_pixels).sum() >= 0.95 * ball_pixels.sum()
    m = scan.mask & in_range
    depth = np.linalg.norm(scan.xyz[m] - truth.xyz[m], axis=1)
    assert np.percentile(depth, 99.9) < 1.0


def test_a_range_deeper_than_a_fringe_is_refused(calibration, no_marker):
    with pytest.raises(DecodeError, match="fringes along the camera rays"):
        Decoder(calibration, no_marker, absolute_phase="geometric", depth_range=(700.0, 900.0))
    with pytest.raises(DecodeError, match="absolute_phase"):
        Decoder(calibration, no_marker, absolute_phase="magic")
    with pytest.raises(DecodeError, match="world_to_camera"):
        Decoder(calibration, no_marker, absolute_phase="geometric", depth_range=SLAB, depth_frame="world")


def test_a_world_frame_range_is_the_same_slab(calibration, no_marker):
    """A world frame rotated and shifted against the camera: its z planes, mapped into the camera."""
    angle = np.radians(12.0)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    world_to_camera = np.eye(4)
    world_to_camera[:3, :3], world_to_camera[:3, 3] = rot, [10.0, -5.0, 800.0]
    cal = calibration.replace(world_to_camera=world_to_camera)
    slab = depth_slab(cal, (-15.0, 15.0), "world")
    rng = np.random.default_rng(0)
    for z, level in ((-15.0, slab.low), (15.0, slab.high)):
        world = np.column_stack([rng.uniform(-100, 100, (20, 2)), np.full(20, z), np.ones(20)])
        cam = (world_to_camera @ world.T).T[:, :3]
        np.testing.assert_allclose(cam @ slab.normal, level, atol=1e-9)
    # the world slab tilted by 12 degrees: a plane of the same tilt inside it decodes
    decoder = Decoder(cal, no_marker, absolute_phase="geometric", depth_range=(-12.0, 12.0), depth_frame="world")
    normal_world_z = rot[:, 2]
    tilt = plane_scene(distance=800.0, tilt_deg=(0.0, 12.0))
    rendered = Renderer(cal).render_set(tilt, fringe_patterns(no_marker), TIMES, rng=3)
    scan = decoder.decode(rendered.images)
    lit = rendered.truth.lit
    world_z = (rendered.truth.xyz.reshape(-1, 3).astype(np.float64) - world_to_camera[:3, 3]) @ normal_world_z
    inside = lit & (np.abs(world_z.reshape(lit.shape)) < 11.0)
    assert inside.sum() > 0.5 * lit.sum()
    assert (scan.mask & inside).sum() >= 0.97 * inside.sum()
    m = scan.mask & inside
    assert np.sqrt(np.mean(np.sum((scan.xyz[m] - rendered.truth.xyz[m]) ** 2, axis=1))) < 0.2


def test_absolute_phase_function_matches_the_decoder(calibration, no_marker, geometric_decoder):
    rendered = Renderer(calibration).render_set(plane_scene(distance=795.0), fringe_patterns(no_marker), TIMES,
                                                rng=4)
    scan = geometric_decoder.decode(rendered.images)
    phase = absolute_phase(scan.wrapped_phase, geometric_decoder.geometric, valid=scan.mask)
    # the same fringe orders (the decoder's phase is smoothed after: within its noise of the pixel's own)
    orders = np.rint((scan.absolute_phase[scan.mask] - phase[scan.mask]) / (2 * np.pi))
    assert not orders.any()
    assert np.abs(scan.absolute_phase[scan.mask] - phase[scan.mask]).max() < 0.2
    unsmoothed = Decoder(calibration, no_marker, absolute_phase="geometric", depth_range=SLAB,
                         phase_smoothing_px=0).decode(rendered.images)
    np.testing.assert_allclose(phase[scan.mask], unsmoothed.absolute_phase[scan.mask], atol=1e-4)


def test_projection_matrices_with_a_world_range(calibration):
    """from_projection_matrices keeps the world frame, which a geometric range can be given in."""
    world_to_camera = np.eye(4)
    world_to_camera[2, 3] = 800.0
    k_c, k_p = calibration.camera_matrix, calibration.projector_matrix
    p_cam = k_c @ world_to_camera[:3]
    p_proj = k_p @ np.hstack([calibration.R, (calibration.R @ world_to_camera[:3, 3] + calibration.T)[:, None]])
    cal = from_projection_matrices(p_cam, p_proj, calibration.camera_size, calibration.projector_size)
    slab = depth_slab(cal, (-15.0, 15.0), "world")
    np.testing.assert_allclose(slab.normal, [0, 0, 1], atol=1e-9)
    assert slab.low == pytest.approx(785.0) and slab.high == pytest.approx(815.0)
