"""The simulated calibration target (rig.sim.target): its print, its poses and its captures."""

import math

import numpy as np
import pytest

from rig.calibrate.capture import CalibrationPatterns
from rig.calibrate.target import ChArUcoTarget
from rig.sim.calibration import simulated_calibration
from rig.sim.render import Renderer
from rig.sim.scenes import rigid_transform
from rig.sim.target import simulate_captures, target_mesh, target_poses, target_scene


def _albedo_at(mesh, x, y):
    i = np.argmin(np.hypot(mesh.vertices[:, 0] - x, mesh.vertices[:, 1] - y))
    return mesh.albedo[i]


def test_the_print_is_dark_on_black_squares_and_light_on_paper():
    t = ChArUcoTarget()
    mesh = target_mesh(t, light=0.6, dark=0.1)
    q = t.square_mm
    assert _albedo_at(mesh, q / 2, q / 2) == pytest.approx(0.1, abs=1e-3)  # square (0, 0) is black
    assert _albedo_at(mesh, 1.5 * q, 0.1 * q) == pytest.approx(0.6, abs=1e-3)  # white square's margin
    assert _albedo_at(mesh, -6.0, -6.0) == pytest.approx(0.6, abs=1e-3)  # the white border
    assert _albedo_at(mesh, q, q) == pytest.approx(0.35, abs=0.02)  # a corner: half way
    assert np.all(mesh.vertices[:, 2] == 0)


def test_the_rendered_board_lies_where_its_pose_puts_it():
    t = ChArUcoTarget()
    pose = target_poses(5, t, rng=2)[3]
    scene = target_scene(t, pose)
    np.testing.assert_allclose(scene.corners, t.object_points() @ pose[:3, :3].T + pose[:3, 3])
    r = Renderer(simulated_calibration())
    g = r.geometry(scene.mesh_at(0.0))
    normal = pose[:3, 2]
    dist = (g.xyz[g.seen] - pose[:3, 3]) @ normal
    assert np.abs(dist).max() < 1e-6
    assert g.lit.sum() > 0.4 * g.lit.size


def test_poses_are_spread_tilted_and_reproducible():
    t = ChArUcoTarget()
    poses = target_poses(12, t, rng=4)
    np.testing.assert_array_equal(poses, target_poses(12, t, rng=4))
    np.testing.assert_allclose(poses[0][:3, :3], np.eye(3))
    centre = np.array([*np.array(t.size_mm) / 2, 0.0])
    np.testing.assert_allclose(poses[0][:3, :3] @ centre + poses[0][:3, 3], [0, 0, 800])
    tilts = [math.degrees(math.acos(p[2, 2])) for p in poses[1:]]
    assert 20 < min(tilts) and max(tilts) < 45
    for p in poses:
        np.testing.assert_allclose(p[:3, :3] @ p[:3, :3].T, np.eye(3), atol=1e-12)
        assert 650 < (p[:3, :3] @ centre + p[:3, 3])[2] < 950
    normals = np.array([p[:3, 2] for p in poses[1:]])
    # tilted towards all sides: the normals' sideways parts point round the circle
    azimuths = np.degrees(np.arctan2(normals[:, 1], normals[:, 0]))
    assert np.ptp(np.sort(azimuths)) > 270


def test_simulated_captures_have_the_sequence_and_bad_input_is_refused():
    sim = simulate_captures(1, rng=0)
    assert [c.name for c in sim.captures] == ["pose_00"]
    assert sim.captures[0].images.shape == (24, 480, 640) and sim.captures[0].images.dtype == np.uint8
    with pytest.raises(ValueError, match="poses: expected \\(P, 4, 4\\)"):
        simulate_captures(1, poses=np.eye(4))
    with pytest.raises(ValueError, match="patterns: expected the projector's size"):
        simulate_captures(1, patterns=CalibrationPatterns(width=800))
    with pytest.raises(ValueError, match="light, dark"):
        target_mesh(ChArUcoTarget(), light=0.2, dark=0.3)
    with pytest.raises(ValueError, match="board_to_camera"):
        target_scene(ChArUcoTarget(), rigid_transform(None, (0, 0, 800))[:3])
