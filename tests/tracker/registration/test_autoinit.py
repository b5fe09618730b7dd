"""Automatic initialisation: the face and its landmarks found in a scan, and "no face" where there is none."""

import numpy as np
import pytest

from rig.sim.subject import make_sequence
from tests.data import ict_head_path
from tracker.cli import main
from tracker.model.deformation import DEFAULT_PARAMETERS
from tracker.model.template import generic_face
from tracker.registration.autoinit import find_face, protrusion
from tracker.registration.hierarchy import NoFaceError, Tracker

F_PX, W, H = 1000.0, 640, 480  # a pinhole like the rig's camera (0.5-0.8 mm per pixel at 450-800 mm)


def _rays():
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(u - W / 2) / F_PX, (v - H / 2) / F_PX, np.ones_like(u)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _sphere(centre, radius):
    """An organized scan of a sphere (mm, camera frame, NaN off it)."""
    d, c = _rays(), np.asarray(centre, dtype=np.float64)
    b = d @ c
    disc = b ** 2 - (c @ c - radius ** 2)
    t = b - np.sqrt(np.where(disc > 0, disc, np.nan))
    return (d * t[..., None]).astype(np.float32)


def _plane(depth_mm, slope):
    d = _rays()
    t = depth_mm / (d[..., 2] - slope * d[..., 0])
    return (d * t[..., None]).astype(np.float32)


def _errors(landmarks, truth):
    return np.array([np.linalg.norm(np.asarray(p) - np.asarray(truth[n])) for n, p in landmarks.items()])


NOT_FACES = {
    "a wall": lambda: _plane(600.0, 0.2),
    "a head-sized ball": lambda: _sphere((0.0, 0.0, 700.0), 100.0),
    "a hand-sized ball": lambda: _sphere((20.0, -10.0, 500.0), 45.0),
    "an empty frame": lambda: np.full((H, W, 3), np.nan, np.float32),
}


@pytest.mark.parametrize("name", sorted(NOT_FACES))
def test_no_face_is_reported_never_a_fit(name):
    det = find_face(NOT_FACES[name](), generic_face(), DEFAULT_PARAMETERS)
    assert not det.found and det.message.startswith("no face")
    assert len(det.landmarks) == 0 and det.confidence == 0.0


def test_initialize_without_landmarks_on_no_face_names_why():
    with pytest.raises(NoFaceError, match="no face"):
        Tracker().initialize(_plane(600.0, 0.0))


def test_protrusion_of_a_sphere_is_its_cap_height_over_the_plane_of_its_neighbours():
    # points on a sphere of radius R around the pole: the centroid of a cap of radius r lies
    # R - sqrt(R^2 - r^2) / 2 ... below the pole; the plane fit through them puts the pole about half the sagitta above
    rng = np.random.default_rng(0)
    radius, cap = 200.0, 30.0
    xy = rng.uniform(-60, 60, (20000, 2))
    z = 500.0 - np.sqrt(radius ** 2 - (xy ** 2).sum(1)) + radius  # the pole at z = 500, facing the camera
    pts = np.column_stack([xy, z])
    h = protrusion(pts, np.array([[0.0, 0.0, 500.0]]), cap)[0]
    sagitta = radius - np.sqrt(radius ** 2 - cap ** 2)
    assert h == pytest.approx(sagitta / 2, rel=0.1)
    flat = protrusion(np.column_stack([xy, np.full(len(xy), 500.0)]), np.array([[0.0, 0.0, 500.0]]), cap)[0]
    assert abs(flat) < 0.05


def test_the_synthetic_subject_s_face_and_landmarks_are_found():
    seq = make_sequence("neutral", 1, rng=15)
    scan = seq.scan(0)
    det = find_face(scan.xyz, generic_face(), DEFAULT_PARAMETERS, scan.texture)
    assert det.found and 0.0 < det.confidence <= 1.0
    err = _errors(det.landmarks, seq.landmarks(0))
    # the template's own landmarks fit this subject's to 4.0 mm at best (median, by one similarity)
    assert len(err) >= 30 and np.median(err) < 6.5


def test_an_ict_head_s_face_and_landmarks_are_found():
    from rig.sim.head_sequence import make_head_sequence
    from rig.sim.heads import HeadModel

    model = HeadModel(ict_head_path())
    for seed in (201, 202):
        seq = make_head_sequence(model, "smile", 1, rng=seed, yaw_deg=25.0, pitch_deg=15.0)
        scan = seq.scan(0)
        det = find_face(scan.xyz, generic_face(), DEFAULT_PARAMETERS, scan.texture)
        assert det.found, det.message
        truth = {n: p for n, p in enumerate(seq.true_landmarks(0), start=1)}
        err = _errors(det.landmarks, truth)
        assert len(err) >= 25 and np.median(err) < 12.0, (seed, np.median(err))


def test_tracker_track_without_landmarks_writes_the_results(tmp_path, capsys):
    seq = make_sequence("smile", 2, rng=4, period_frames=20)
    paths = []
    for t in range(2):
        s = seq.scan(t)
        paths.append(tmp_path / f"scan_{t}.npz")
        np.savez(paths[-1], xyz=s.xyz, texture=s.texture)
    out = tmp_path / "out.npz"
    assert main(["track", *map(str, paths), "--out", str(out)]) == 0
    assert "automatic landmarks: face found" in capsys.readouterr().err
    with np.load(out) as z:
        assert z["vertices"].shape[:2] == (2, generic_face().n_fine) and not z["failed"].any()
        assert np.all(z["residual_rms_mm"] < 0.5)


def test_quadric_relief_tells_a_face_from_a_ball_or_a_plate():
    from tracker.registration.autoinit import quadric_relief

    rng = np.random.default_rng(1)
    xy = rng.uniform(-50, 50, (3000, 2))
    ball = np.column_stack([xy, np.sqrt(100.0 ** 2 - (xy ** 2).sum(1))])
    plate = np.column_stack([xy, 0.3 * xy[:, 0] + rng.normal(0, 0.2, len(xy))])
    face = generic_face().fine_vertices
    face = face[(np.abs(face[:, 0]) < 50) & (np.abs(face[:, 1] + 5) < 50)]
    assert quadric_relief(ball) < 0.3 and quadric_relief(plate) < 0.25
    assert quadric_relief(face) > 3.0  # the nose, the eye sockets, the mouth
