"""Scenes: known geometry in the camera frame, moving and deforming in time."""

import numpy as np
import pytest

from rig.sim.face import face_mesh
from rig.sim.scenes import (
    Mesh,
    MeshScene,
    Scene,
    face_scene,
    head_pose,
    merge_meshes,
    plane_scene,
    rigid_transform,
    sphere_scene,
)


@pytest.fixture(scope="module")
def small_face():
    return face_mesh(resolution_mm=4.0)


def test_plane_lies_on_its_plane_and_tilts_as_documented():
    sc = plane_scene(distance=700.0, tilt_deg=(0.0, 20.0))
    v = sc.mesh_at(0.0).vertices
    n = np.array([-np.sin(np.radians(20)), 0.0, -np.cos(np.radians(20))])  # towards the camera
    np.testing.assert_allclose(sc.plane_normal, n, atol=1e-12)
    np.testing.assert_allclose((v - [0, 0, 700]) @ n, 0.0, atol=1e-9)
    right, left = v[v[:, 0] > 50], v[v[:, 0] < -50]
    assert right[:, 2].max() < 700 < left[:, 2].min()  # positive tilt about y brings +x nearer


def test_plane_checker_texture_alternates():
    sc = plane_scene(texture="checker", albedo=0.5, texture_period_mm=20.0, texture_contrast=0.4, cell_mm=1.0)
    m = sc.mesh_at(0.0)
    vals = np.unique(np.round(m.albedo, 6))
    np.testing.assert_allclose(vals, [0.3, 0.7])
    noisy = plane_scene(texture="noise", rng=3).mesh_at(0.0).albedo
    again = plane_scene(texture="noise", rng=3).mesh_at(0.0).albedo
    np.testing.assert_array_equal(noisy, again)
    assert 0.02 < noisy.std() < 0.3 and abs(noisy.mean() - 0.6) < 0.05


def test_sphere_vertices_on_the_sphere_and_facets_within_0_02_mm():
    sc = sphere_scene(center=(10.0, -5.0, 800.0), radius=90.0, resolution_mm=2.0)
    m = sc.mesh_at(0.0)
    r = np.linalg.norm(m.vertices - [10, -5, 800], axis=1)
    np.testing.assert_allclose(r, 90.0, atol=1e-9)
    # piecewise-planar error: a flat triangle is furthest from the sphere at its
    # circumcentre, by R - sqrt(R^2 - rho^2) for a circumradius rho
    f = m.faces
    a, b, c = (m.vertices[f[:, i]] for i in range(3))
    la, lb, lc = (np.linalg.norm(e, axis=1) for e in (b - c, c - a, a - b))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1) / 2
    rho = la * lb * lc / (4 * area)
    assert (90.0 - np.sqrt(90.0**2 - rho**2)).max() < 0.02
    # outward orientation
    assert np.all(np.einsum("ij,ij->i", np.cross(b - a, c - a), a - [10, -5, 800]) > 0)
    # covers the half facing the camera, nothing left open near the front
    assert (m.vertices[:, 2] - 800).min() == pytest.approx(-90.0, abs=1e-9)


def test_static_scene_returns_the_same_mesh():
    sc = plane_scene()
    assert isinstance(sc, Scene)
    assert sc.mesh_at(0.0) is sc.mesh_at(1.0)


def test_mesh_scene_applies_deformation_then_pose():
    m = Mesh(np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]]), np.array([[0, 1, 2]]), np.full(3, 0.5))

    def pose(t):
        return rigid_transform(translation=(0.0, 0.0, 800.0 + 100.0 * t))

    def deformation(t):
        return np.array([[0.0, 0, 0], [t, 0, 0], [0, 0, 0]])

    sc = MeshScene(m, pose=pose, deformation=deformation)
    v = sc.mesh_at(0.5).vertices
    np.testing.assert_allclose(v, [[0, 0, 850], [10.5, 0, 850], [0, 10, 850]])
    assert not sc.is_static


def test_mesh_validates_its_arrays():
    with pytest.raises(ValueError, match="faces"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 3]]), np.zeros(3))
    with pytest.raises(ValueError, match="albedo"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.full(3, 1.5))


def test_merge_meshes_keeps_each_part():
    a = plane_scene(size=(100, 100), cell_mm=50).mesh_at(0)
    b = sphere_scene(radius=20, resolution_mm=10).mesh_at(0)
    m = merge_meshes(a, b)
    assert len(m.vertices) == len(a.vertices) + len(b.vertices)
    np.testing.assert_array_equal(m.faces[len(a.faces):], b.faces + len(a.vertices))


def test_head_pose_turns_about_the_head_centre(small_face):
    c = small_face.head_center
    frontal = head_pose(head_center=c)
    np.testing.assert_allclose(frontal @ [0, 0, 0, 1], [0, 0, 800, 1], atol=1e-12)
    turned = head_pose(yaw_deg=20, head_center=c)
    # the centre doesn't move, the nose tip goes to the image right and away
    np.testing.assert_allclose(turned @ np.append(c, 1), frontal @ np.append(c, 1), atol=1e-9)
    tip = turned @ [0, 0, 0, 1]
    depth = -c[2]
    assert tip[0] == pytest.approx(-depth * np.sin(np.radians(20)), abs=1e-9)
    assert tip[0] > 0
    up = head_pose(pitch_deg=10, head_center=c) @ [0, 0, 0, 1]
    assert up[1] < 0


def test_face_scene_places_the_face_and_moves_landmarks(small_face):
    sc = face_scene(face=small_face)
    lm = sc.landmarks_at(0.0)
    np.testing.assert_allclose(lm[31], [0, 0, 800], atol=1e-9)
    assert sc.is_static

    moving = face_scene(face=small_face, expression=lambda t: {"smile": min(1.0, t)},
                        pose=lambda t: head_pose(translation_mm=(20.0 * t, 0, 0), head_center=small_face.head_center))
    a, b = moving.landmarks_at(0.0), moving.landmarks_at(1.0)
    np.testing.assert_allclose(b[31] - a[31], [20, 0, 0], atol=0.5)
    corner = b[55] - a[55] - (b[31] - a[31])
    assert np.linalg.norm(corner) > 8
    # the landmarks lie on the mesh at that time
    m = moving.mesh_at(1.0)
    pts = small_face.landmark_points.positions(m.vertices, m.faces)
    np.testing.assert_allclose(pts[54], b[55], atol=1e-9)
