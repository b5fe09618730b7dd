"""The scan surface: preparation, the projective closest-point search, the pinhole fit."""

import dataclasses

import numpy as np
import pytest

from rig.sim.subject import sample_scan
from tracker.model import generic_face
from tracker.registration import ScanError, closest_points, prepare_scan
from tracker.registration.surface import projective_nearest


@pytest.fixture(scope="module")
def face_surface():
    tpl = generic_face()
    rng = np.random.default_rng(31)
    scan = sample_scan(tpl.fine_vertices + np.array([0.0, 0.0, 800.0]), tpl.fine_faces, rng=rng)
    return prepare_scan(scan.xyz, scan.texture, stride=2), tpl


def _window_brute_force(surface, query, max_distance):
    """The nearest kept point among all cells of the search window (what the ring search must give)."""
    fx, fy, cx, cy = surface.projection
    hs, ws = surface.grid.shape
    win = surface.window
    idx = np.zeros(len(query), dtype=np.int64)
    dist = np.full(len(query), np.inf)
    for i, (x, y, z) in enumerate(query):
        gc = int(np.floor((fx * x / z + cx) / surface.stride + 0.5))
        gr = int(np.floor((fy * y / z + cy) / surface.stride + 0.5))
        cells = surface.grid[max(gr - win, 0):min(gr + win + 1, hs), max(gc - win, 0):min(gc + win + 1, ws)].ravel()
        cells = cells[cells >= 0]
        if cells.size == 0:
            continue
        d = np.linalg.norm(surface.points[cells] - [x, y, z], axis=1)
        k = np.argmin(d)
        if d[k] < max_distance:
            idx[i], dist[i] = cells[k], d[k]
    return idx, dist


def test_projective_search_stops_early_but_finds_the_nearest_point_of_its_whole_window(face_surface):
    surface, tpl = face_surface
    rng = np.random.default_rng(32)
    base = tpl.fine_vertices[rng.choice(tpl.n_fine, 600, replace=False)] + np.array([0.0, 0.0, 800.0])
    # near the surface (the tracking case) and up to several mm off it, along and across
    query = np.concatenate([base + rng.normal(0.0, 0.3, base.shape), base + rng.normal(0.0, 3.0, base.shape)])
    idx, dist = projective_nearest(surface, np.ascontiguousarray(query), max_distance=8.0)
    ref_idx, ref_dist = _window_brute_force(surface, query, 8.0)
    found = np.isfinite(ref_dist)
    assert found.mean() > 0.9
    assert np.array_equal(np.isfinite(dist), found)
    assert np.allclose(dist[found], ref_dist[found], rtol=0, atol=1e-12)


def test_projective_closest_points_match_the_kd_tree_near_the_surface(face_surface):
    surface, tpl = face_surface
    rng = np.random.default_rng(33)
    q = tpl.fine_vertices[::7] + np.array([0.0, 0.0, 800.0]) + rng.normal(0.0, 0.3, (len(tpl.fine_vertices[::7]), 3))
    fast = closest_points(surface, q, max_distance=3.0)
    exact = closest_points(surface, q, max_distance=3.0, exact=True)
    both = fast.valid & exact.valid
    assert both.mean() > 0.9
    # the projective window holds the true closest point for points this near the surface
    assert np.mean(fast.index[both] == exact.index[both]) > 0.99


def test_the_fitted_pinhole_is_the_camera_and_its_error_bounds_every_kept_point(face_surface):
    surface, _ = face_surface
    fx, fy, cx, cy = surface.projection
    # sample_scan's camera: f = 1600 px, principal point (322.5, 237)
    assert abs(fx - 1600.0) < 0.5 and abs(fy - 1600.0) < 0.5
    assert abs(cx - 322.5) < 0.1 and abs(cy - 237.0) < 0.1
    p = surface.points
    col = fx * p[:, 0] / p[:, 2] + cx
    row = fy * p[:, 1] / p[:, 2] + cy
    err = np.maximum(np.abs(col - surface.pixels[:, 1]), np.abs(row - surface.pixels[:, 0]))
    assert err.max() <= surface.pinhole_error_px + 1e-9


def test_the_region_of_interest_keeps_only_points_inside_it(face_surface):
    surface, tpl = face_surface
    lo, hi = np.array([-30.0, -40.0, 700.0]), np.array([30.0, 20.0, 900.0])
    scan = sample_scan(tpl.fine_vertices + np.array([0.0, 0.0, 800.0]), tpl.fine_faces,
                       rng=np.random.default_rng(31))
    cropped = prepare_scan(scan.xyz, scan.texture, stride=2, roi=(lo, hi))
    assert np.all((cropped.points >= lo) & (cropped.points <= hi))
    inside = np.all((surface.points >= lo) & (surface.points <= hi), axis=1)
    assert cropped.n_points == int(inside.sum())
    assert np.allclose(np.sort(cropped.texture), np.sort(surface.texture[inside]))
    with pytest.raises(ScanError, match="near the face"):
        prepare_scan(scan.xyz, stride=2, roi=(lo, lo + 1.0))


def test_closest_points_pair_each_query_with_its_nearest_kept_point_and_reject_border_and_tilted_normals(
        face_surface):
    surface, tpl = face_surface
    rng = np.random.default_rng(34)
    base = tpl.fine_vertices[rng.choice(tpl.n_fine, 800, replace=False)] + np.array([0.0, 0.0, 800.0])
    q = base + rng.normal(0.0, 0.5, base.shape)
    near_idx, near_dist = projective_nearest(surface, np.ascontiguousarray(q), max_distance=3.0)
    found = np.isfinite(near_dist)
    # query normals: the scan's own at the nearest point for half, turned by 75 degrees for the other half
    n = surface.normals[near_idx]
    side = np.cross(n, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    tilted = np.cos(np.deg2rad(75.0)) * n + np.sin(np.deg2rad(75.0)) * side
    turn = np.arange(len(q)) % 2 == 1
    qn = np.where(turn[:, None], tilted, n)
    c = closest_points(surface, q, qn, max_distance=3.0, max_angle_deg=60.0)
    assert found.mean() > 0.9
    assert np.array_equal(c.index[found], near_idx[found])
    assert np.array_equal(c.points[found], surface.points[near_idx[found]])
    assert np.array_equal(c.normals[found], surface.normals[near_idx[found]])
    assert np.allclose(c.distance[found], np.linalg.norm(q - surface.points[near_idx], axis=1)[found], atol=1e-12)
    assert np.all(np.isinf(c.distance[~found]))
    signed = np.einsum("ij,ij->i", q - c.points, c.normals)
    assert np.allclose(c.signed_distance, signed, rtol=0, atol=1e-12)
    expected_valid = found & ~surface.border[near_idx] & ~turn
    assert np.array_equal(c.valid, expected_valid)
    assert expected_valid.sum() > 0.3 * len(q)


def test_the_pixel_grids_hold_each_kept_point_in_its_cell(face_surface):
    surface, _ = face_surface
    s = surface.stride
    cells = surface.pixels // s
    assert np.array_equal(surface.grid[cells[:, 0], cells[:, 1]], np.arange(surface.n_points))
    assert (surface.grid >= 0).sum() == surface.n_points
    assert np.array_equal(surface.grid_points[cells[:, 0], cells[:, 1]], surface.points)
    assert np.all(np.isnan(surface.grid_points[surface.grid < 0]))


def test_a_float32_scan_keeps_its_grid_of_points_in_float32_and_finds_the_same_closest_points():
    tpl = generic_face()
    scan = sample_scan(tpl.fine_vertices + np.array([0.0, 0.0, 800.0]), tpl.fine_faces, rng=np.random.default_rng(32))
    xyz32 = scan.xyz.astype(np.float32)
    s32 = prepare_scan(xyz32, stride=2)
    assert s32.grid_points.dtype == np.float32
    assert prepare_scan(xyz32.astype(np.float64), stride=2).grid_points.dtype == np.float64
    # the same surface with its grid of points in float64: the same values, the same answers
    s64 = dataclasses.replace(s32, grid_points=s32.grid_points.astype(np.float64))
    cells = s32.pixels // s32.stride
    assert np.array_equal(s32.grid_points[cells[:, 0], cells[:, 1]], s32.points)
    rng = np.random.default_rng(33)
    q = s32.points[rng.choice(s32.n_points, 3000)] + rng.normal(0.0, 1.5, (3000, 3))
    c32, c64 = closest_points(s32, q, max_distance=4.0), closest_points(s64, q, max_distance=4.0)
    assert c64.valid.mean() > 0.5
    for name in ("index", "points", "normals", "distance", "signed_distance", "valid"):
        assert np.array_equal(getattr(c32, name), getattr(c64, name)), name


def test_a_stride_below_one_is_rejected():
    xyz = np.zeros((40, 40, 3)) + [0.0, 0.0, 800.0]
    with pytest.raises(ValueError, match="stride: expected a positive integer, got 0"):
        prepare_scan(xyz, stride=0)
