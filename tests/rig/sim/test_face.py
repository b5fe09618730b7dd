"""The parametric face: an anatomically plausible surface with landmarks that follow it."""

import numpy as np
import pytest

from rig.sim.face import (
    EXPRESSIONS,
    FaceIdentity,
    SurfacePoints,
    closest_surface_points,
    expression_displacement,
    face_mesh,
)


@pytest.fixture(scope="module")
def face():
    return face_mesh(resolution_mm=1.0)


def _lm(face, k):
    return face.landmarks[k]


def _triangle_normals(v, f):
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def test_mesh_is_well_formed(face):
    v, f = face.vertices, face.faces
    assert v.dtype == np.float64 and v.shape[1] == 3
    assert f.dtype == np.int32 and f.shape[1] == 3 and f.min() >= 0 and f.max() < len(v)
    assert face.albedo.shape == (len(v),) and 0 <= face.albedo.min() and face.albedo.max() <= 1
    # about 100k-150k triangles at 1 mm
    assert 80_000 < len(f) < 200_000
    areas = np.linalg.norm(_triangle_normals(v, f), axis=1) / 2
    assert areas.min() > 1e-6


def test_normals_point_towards_the_viewer(face):
    """Consistent orientation: every triangle of the face's front faces -z (the camera)."""
    v, f = face.vertices, face.faces
    n = _triangle_normals(v, f)
    centroid = v[f].mean(axis=1)
    front = (np.abs(centroid[:, 0]) < 55) & (centroid[:, 1] > -110) & (centroid[:, 1] < 60)
    assert np.all(n[front, 2] < 0)
    # and everywhere, round to the sides of the head, the normals point out of the head
    # (away from its vertical axis)
    axis = np.stack([np.zeros(len(f)), centroid[:, 1], np.full(len(f), 100.0)], 1)
    outward = np.einsum("ij,ij->i", n, centroid - axis)
    assert np.mean(outward > 0) > 0.995


def test_origin_is_the_nose_tip_the_point_nearest_a_frontal_camera(face):
    tip = _lm(face, 31)
    np.testing.assert_allclose(tip, [0, 0, 0], atol=1e-9)
    assert face.vertices[:, 2].min() >= -1e-9
    # the nearest vertex to the camera is within 1 mm of the tip
    nearest = face.vertices[np.argmin(face.vertices[:, 2])]
    assert np.linalg.norm(nearest[:2]) < 1.0


def test_landmarks_lie_on_the_surface(face):
    """Each landmark lies inside (the frontal projection of) some triangle and on that triangle's plane."""
    assert sorted(face.landmarks) == list(range(1, 69))
    v, f = face.vertices, face.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    for k, p in face.landmarks.items():
        near = np.linalg.norm(a - p, axis=1) < 5.0
        plane_dist = np.abs(np.einsum("ij,ij->i", normal[near], p - a[near]))
        # barycentric coordinates of p in the triangles' planes
        e0, e1, q = b[near] - a[near], c[near] - a[near], p - a[near]
        d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
        d20, d21 = (q * e0).sum(1), (q * e1).sum(1)
        den = d00 * d11 - d01 * d01
        w1 = (d11 * d20 - d01 * d21) / den
        w2 = (d00 * d21 - d01 * d20) / den
        inside = (w1 >= -1e-9) & (w2 >= -1e-9) & (w1 + w2 <= 1 + 1e-9)
        assert inside.any() and plane_dist[inside].min() < 1e-9, f"landmark {k} is off the surface"


def test_landmarks_are_in_anatomically_sensible_places(face):
    L = {k: _lm(face, k) for k in range(1, 69)}
    # iBUG 1 at the image left, 17 at the right, the chin (9) on the midline and lowest
    assert L[1][0] < -50 and L[17][0] > 50 and abs(L[9][0]) < 1e-6
    assert L[9][1] == max(L[k][1] for k in range(1, 18))
    # brows above the eyes, eyes above the nose tip, mouth below it
    eye_r = np.mean([L[k] for k in range(37, 43)], axis=0)
    eye_l = np.mean([L[k] for k in range(43, 49)], axis=0)
    assert eye_r[0] < -20 and eye_l[0] > 20
    assert all(L[k][1] < eye_r[1] - 8 for k in range(18, 28))
    assert eye_r[1] < -20 and eye_l[1] < -20
    assert L[49][0] < -15 and L[55][0] > 15 and L[49][1] > 20 and L[55][1] > 20
    assert abs(L[49][1] - L[55][1]) < 1e-6  # symmetric
    # interpupillary distance near the identity's eye spacing; eyes set back from the nose tip
    assert abs((eye_l[0] - eye_r[0]) - 63) < 6
    assert 20 < eye_r[2] < 50
    # upper lip above the lower lip, both in front of the mouth corners
    assert L[52][1] < L[58][1] and L[52][2] < L[49][2] and L[58][2] < L[49][2]
    # nose bridge (28 -> 31) descends towards the camera
    assert all(L[k][1] < L[k + 1][1] and L[k][2] > L[k + 1][2] for k in range(28, 31))


def test_face_has_human_proportions(face):
    v = face.vertices
    cheek_row = np.abs(v[:, 1] - (_lm(face, 40)[1] + 15)) < 0.6
    width = v[cheek_row, 0].max() - v[cheek_row, 0].min()
    assert 135 < width < 165
    chin_to_hairline = _lm(face, 9)[1] - v[:, 1].min()
    assert 195 < chin_to_hairline < 235
    # the nose stands about 20 mm in front of the upper lip and the cheeks
    assert 10 < _lm(face, 52)[2] < 22
    # steep nose sides: the surface beside the nose drops more than 10 mm within 10 mm sideways
    row = np.abs(v[:, 1] - (-10.0)) < 0.51
    side = row & (np.abs(v[:, 0]) < 20)
    xs, zs = v[side, 0], v[side, 2]
    assert zs[np.argmin(np.abs(xs - 15))] - zs[np.argmin(np.abs(xs))] > 10


def test_albedo_is_darker_on_brows_lips_and_pupils(face):
    pts = face.surface_points(np.array([
        [0.0, -90.0],                       # forehead
        [0.5 * (_lm(face, 19)[0] + _lm(face, 20)[0]), _lm(face, 19)[1] + 1.0],  # brow
        [0.0, _lm(face, 58)[1] - 3.0],      # lower lip
        [-31.5, -30.0],                     # right pupil
        [-45.0, 0.0],                       # cheek
    ]))
    f = face.faces[pts.triangles]
    alb = np.einsum("kj,kj->k", pts.barycentric, face.albedo[f])
    forehead, brow, lip, pupil, cheek = alb
    assert 0.5 < forehead < 0.7 and 0.5 < cheek < 0.7
    assert brow < 0.75 * forehead
    assert lip < 0.85 * cheek
    assert pupil < 0.15


def test_random_identities_are_reproducible_and_different():
    a, b = FaceIdentity.random(1), FaceIdentity.random(1)
    c = FaceIdentity.random(2)
    assert a == b and a != c
    fa, fc = face_mesh(a, resolution_mm=3.0), face_mesh(c, resolution_mm=3.0)
    eye = lambda f: np.mean([f.landmarks[k] for k in range(43, 49)], 0)[0] - np.mean(
        [f.landmarks[k] for k in range(37, 43)], 0)[0]
    assert abs(eye(fa) - a.eye_spacing) < 6 and abs(eye(fc) - c.eye_spacing) < 6
    assert not np.allclose(fa.landmark_array(), fc.landmark_array())


def test_identity_parameters_shape_the_face():
    narrow = face_mesh(FaceIdentity(nose_width=28.0, nose_height=16.0), resolution_mm=2.0)
    wide = face_mesh(FaceIdentity(nose_width=40.0, nose_height=25.0), resolution_mm=2.0)
    # the nose stands further in front of the upper lip when it is higher
    assert wide.landmarks[52][2] - narrow.landmarks[52][2] > 6
    assert wide.landmarks[36][0] - wide.landmarks[32][0] > narrow.landmarks[36][0] - narrow.landmarks[32][0] + 4


def test_identity_rejects_implausible_values():
    with pytest.raises(ValueError, match="face_width"):
        FaceIdentity(face_width=400.0)
    with pytest.raises(ValueError, match="resolution_mm"):
        face_mesh(resolution_mm=0.0)


def test_expressions_move_the_face_as_physically_expected(face):
    def moved(name, k):
        d = expression_displacement(face, {name: 1.0})
        return face.landmark_points.positions(face.vertices + d, face.faces)[k - 1] - face.landmarks[k]

    for corner, side in ((49, -1), (55, 1)):
        m = moved("smile", corner)
        assert 8 < np.linalg.norm(m) < 13  # ~10 mm in all
        assert m[1] < -4 and m[2] > 3 and side * m[0] > 2  # up, back, outwards
    for brow in (20, 25):
        m = moved("brows_up", brow)
        assert -9 < m[1] < -7 and abs(m[0]) < 1
    chin = moved("jaw_open", 9)
    assert 10 < np.linalg.norm(chin) < 16 and chin[1] > 8
    for name in EXPRESSIONS:
        assert np.linalg.norm(moved(name, 31)) < 0.5  # the nose tip stays
        np.testing.assert_array_equal(expression_displacement(face, {name: 0.0}), 0.0)
    half = expression_displacement(face, {"smile": 0.5})
    np.testing.assert_allclose(half, 0.5 * expression_displacement(face, {"smile": 1.0}), atol=1e-12)


def test_expression_weights_are_validated(face):
    with pytest.raises(ValueError, match="frown"):
        expression_displacement(face, {"frown": 1.0})
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        expression_displacement(face, {"smile": 1.5})


def test_surface_points_follow_the_vertices(face):
    rng = np.random.default_rng(0)
    pts = face.surface_points(rng.uniform([-40, -80], [40, 40], size=(20, 2)))
    angle = 0.3
    r = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([5.0, -3.0, 800.0])
    before = pts.positions(face.vertices, face.faces)
    after = pts.positions(face.vertices @ r.T + t, face.faces)
    np.testing.assert_allclose(after, before @ r.T + t, atol=1e-9)
    # frontal rays: the points keep the requested (x, y)
    np.testing.assert_allclose(pts.subset(slice(0, 3)).positions(face.vertices, face.faces)[:, :2],
                               before[:3, :2], atol=0)


def test_closest_surface_points_recovers_points_on_the_mesh(face):
    pts = SurfacePoints(np.array([1000, 50_000, 90_000]), np.array([[0.2, 0.3, 0.5], [1, 0, 0], [0.1, 0.1, 0.8]]))
    xyz = pts.positions(face.vertices, face.faces)
    back = closest_surface_points(face.vertices, face.faces, xyz)
    np.testing.assert_allclose(back.positions(face.vertices, face.faces), xyz, atol=1e-9)
