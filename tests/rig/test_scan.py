"""Scan files (rig.scan): .npz and .ply round trips, and what other tools read from them."""

import json
import math

import numpy as np
import pytest

from rig.scan import Scan, ScanFileError, ScanStatus, load_scan


@pytest.fixture
def scan():
    rng = np.random.default_rng(0)
    h, w = 30, 40
    mask = rng.random((h, w)) > 0.3
    xyz = np.full((h, w, 3), np.nan, np.float32)
    xyz[mask] = rng.normal((0, 0, 800), (50, 40, 20), (mask.sum(), 3)).astype(np.float32)
    quality = np.where(mask, rng.uniform(10, 90, (h, w)), 0).astype(np.float32)
    texture = rng.uniform(0, 255, (h, w)).astype(np.float32)
    wrapped = rng.uniform(-np.pi, np.pi, (h, w)).astype(np.float32)
    absolute = np.where(mask, wrapped + 20.0, np.nan).astype(np.float32)
    status = ScanStatus(ok=True, marker_found=True, marker_pixel=(12.5, 7.25), marker_score=0.93, fringe_offset=16,
                        n_points=int(mask.sum()), n_usable=int(mask.sum()) + 5, n_components=2,
                        n_components_dropped=1, pixels_dropped=5, warnings=("1 unwrapped components (5 px) left out",))
    return Scan(xyz=xyz, texture=texture, quality=quality, mask=mask, wrapped_phase=wrapped, absolute_phase=absolute,
                status=status)


def test_npz_round_trip_keeps_every_array_and_the_status(scan, tmp_path):
    path = tmp_path / "scan.npz"
    scan.save(path)
    with np.load(path, allow_pickle=False) as z:  # the fixed keys of shared/DESIGN.md, no pickles
        assert z["xyz"].shape == (30, 40, 3) and z["xyz"].dtype == np.float32
        assert z["texture"].shape == (30, 40) and z["quality"].shape == (30, 40)
        assert json.loads(str(z["status"]))["fringe_offset"] == 16
    back = load_scan(path)
    for name in ("xyz", "texture", "quality", "mask", "wrapped_phase", "absolute_phase"):
        assert np.array_equal(getattr(back, name), getattr(scan, name), equal_nan=True), name
    assert back.status == scan.status


def test_ply_round_trip_restores_the_organized_scan(scan, tmp_path):
    path = tmp_path / "scan.ply"
    scan.save(path)
    back = load_scan(path)
    assert back.shape == scan.shape
    assert np.array_equal(back.mask, scan.mask)
    assert np.array_equal(back.xyz, scan.xyz, equal_nan=True)
    assert np.array_equal(back.quality[scan.mask], scan.quality[scan.mask])
    assert np.array_equal(back.texture[scan.mask], scan.texture[scan.mask])
    assert back.status.marker_pixel == (12.5, 7.25) and back.status.warnings == scan.status.warnings


def test_the_ply_is_a_plain_binary_point_cloud_for_other_readers(scan, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    path = tmp_path / "scan.ply"
    scan.save(path)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    cloud = trimesh.load(path)
    assert np.allclose(np.asarray(cloud.vertices), scan.points, atol=1e-4)


def test_a_foreign_ply_loads_as_a_row_of_points(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    pts = np.random.default_rng(1).normal(size=(25, 3))
    path = tmp_path / "other.ply"
    trimesh.PointCloud(pts).export(path)
    back = load_scan(path)
    assert back.shape == (1, 25) and back.mask.all()
    assert np.allclose(back.points, pts, atol=1e-5)
    assert np.isnan(back.absolute_phase).all()


def test_an_ascii_ply_loads(tmp_path):
    path = tmp_path / "ascii.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\n1 2 3\n4 5 6\n")
    assert np.array_equal(load_scan(path).points, [[1, 2, 3], [4, 5, 6]])


def test_an_empty_scan_saves_and_loads(tmp_path):
    h, w = 4, 5
    empty = Scan(xyz=np.full((h, w, 3), np.nan, np.float32), texture=np.zeros((h, w), np.float32),
                 quality=np.zeros((h, w), np.float32), mask=np.zeros((h, w), bool),
                 wrapped_phase=np.zeros((h, w), np.float32), absolute_phase=np.full((h, w), np.nan, np.float32),
                 status=ScanStatus(warnings=("marker not found",)))
    for suffix in (".ply", ".npz"):
        empty.save(tmp_path / f"e{suffix}")
        back = load_scan(tmp_path / f"e{suffix}")
        assert back.shape == (h, w) and not back.mask.any() and not back.status.ok
        assert math.isnan(back.status.marker_score)
    assert "NO POINT CLOUD" in empty.summary() and "marker not found" in empty.summary()


@pytest.mark.parametrize("content, expected", [
    (b"not a ply", "not a PLY"),
    (b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n", "binary_little_endian"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float a\nend_header\n", "x, y, z"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n\x00\x00", "truncated"),
])
def test_bad_ply_files_are_named(tmp_path, content, expected):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(ScanFileError, match=expected):
        load_scan(path)


def test_unknown_suffix_and_missing_file(scan, tmp_path):
    with pytest.raises(ScanFileError, match=".ply or .npz"):
        scan.save(tmp_path / "scan.txt")
    with pytest.raises(ScanFileError, match="no such file"):
        load_scan(tmp_path / "missing.npz")
    np.savez(tmp_path / "partial.npz", xyz=np.zeros((2, 2, 3), np.float32))
    with pytest.raises(ScanFileError, match="missing arrays texture, quality"):
        load_scan(tmp_path / "partial.npz")
