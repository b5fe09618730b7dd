"""The decoder's shared numba helpers (rig.decode._kernels) and the cloud kernel that uses them.

The streaming stores must give exactly what plain assignment gives, for every alignment of the
range (whole cache lines in the middle, ordinary stores at the ends), and fall back to plain
stores on an array that is not aligned to its item size.
"""

import math

import numba
import numpy as np
import pytest

from rig.decode._kernels import store_fence, stream_copy, stream_fill, trailing_zeros
from rig.decode.decoder import _NO_SHIFT, _cloud_kernel
from rig.decode.triangulate import PhaseToDepth, triangulate


@numba.njit
def _fill(dst, start, stop, value):
    stream_fill(dst, start, stop, value)
    store_fence()


@numba.njit
def _copy(dst, start, src, src_start, n):
    stream_copy(dst, start, src, src_start, n)
    store_fence()


@numba.njit
def _tz(x):
    return trailing_zeros(x)


def test_trailing_zeros_counts_the_low_zero_bits():
    rng = np.random.default_rng(5)
    words = [1, 2, 3, 8, 12, 1 << 40, 1 << 63, (1 << 64) - 1] + [int(v) for v in rng.integers(1, 2 ** 63, 200)]
    for w in words:
        expected = (w & -w).bit_length() - 1
        assert _tz(np.uint64(w)) == expected, w
    assert _tz(np.uint64(0)) == 64 and _tz(np.int32(0)) == 32


RANGES = [(0, 0), (0, 1), (3, 5), (0, 16), (1, 17), (5, 300), (0, 1000), (7, 1000), (999, 1000), (13, 13)]


@pytest.mark.parametrize("dtype, value", [(np.float32, np.float32(np.nan)), (np.float32, np.float32(-2.5)),
                                          (np.uint8, np.uint8(7))])
@pytest.mark.parametrize("shift", [0, 1, 3, 15])
def test_stream_fill_is_assignment_at_any_alignment(dtype, value, shift):
    base = np.arange(1000 + shift).astype(dtype)
    for start, stop in RANGES:
        dst = base.copy()[shift:]  # the view starts `shift` items past an allocation
        expected = dst.copy()
        expected[start:stop] = value
        _fill(dst, start, stop, value)
        assert np.array_equal(dst, expected, equal_nan=True), (start, stop)


@pytest.mark.parametrize("dtype", [np.float32, np.uint8])
@pytest.mark.parametrize("shift, src_shift", [(0, 0), (1, 0), (0, 5), (3, 7)])
def test_stream_copy_is_assignment_at_any_alignment(dtype, shift, src_shift):
    rng = np.random.default_rng(3)
    src = (rng.uniform(0, 200, 1200)).astype(dtype)[src_shift:]
    before = src.copy()
    for start, stop in RANGES:
        n = stop - start
        dst = np.zeros(1000 + shift, dtype)[shift:]
        expected = dst.copy()
        expected[start:stop] = src[11:11 + n]
        _copy(dst, start, src, 11, n)
        assert np.array_equal(dst, expected), (start, stop)
    assert np.array_equal(src, before)


def test_an_array_not_aligned_to_its_items_gets_plain_stores():
    raw = np.zeros(4 * 600 + 1, np.uint8)
    dst = np.ndarray((600,), np.float32, buffer=raw.data, offset=1)  # misaligned by one byte
    assert not dst.flags.aligned
    _fill(dst, 2, 590, np.float32(1.5))
    assert np.all(dst[2:590] == 1.5) and dst[0] == 0 and dst[590:].max() == 0


def _cloud_case(calibration, spec, rows, cols, rng):
    """A window of the simulated rig's depth table, phases and labels of a surface at 600-1000 mm."""
    from rig.decode.triangulate import phase_to_depth_table

    full = phase_to_depth_table(calibration, spec, (400.0, 1600.0))
    table = np.ascontiguousarray(full.table[rows, cols])
    h, w = table.shape[:2]
    ptd = PhaseToDepth(table=table, depth_range=full.depth_range, pitch=full.pitch, fit_error_mm=full.fit_error_mm,
                       orientation=full.orientation)
    # absolute phases of points at random depths along each pixel's ray, from the table's own curve
    t = rng.uniform(-0.9, 0.9, (h, w)).astype(np.float32)
    coord = t / table[..., 6] + table[..., 5]
    absolute = (2 * np.pi * coord / spec.pitch).astype(np.float32)
    order = np.floor((absolute + np.pi) / (2 * np.pi)).astype(np.int32)
    offset = 3
    phi = (absolute - 2 * np.pi * order).astype(np.float32)
    order -= offset
    comp = rng.choice([0, 1, 2], size=(h, w), p=[0.2, 0.6, 0.2]).astype(np.int32)
    comp[h // 2] = 0  # a row without any pixel
    mod = rng.uniform(5, 60, (h, w)).astype(np.float32)

    def pad(a):
        out = np.zeros((h + 2, w + 2), a.dtype)
        out[1:-1, 1:-1] = a
        return out

    row_lo = np.full(h + 2, w + 2, np.int64)
    row_hi = np.full(h + 2, w + 1, np.int64)
    for i in range(h):
        j = np.flatnonzero(comp[i] > 0)
        if j.size:
            row_lo[i + 1], row_hi[i + 1] = j[0] + 1, j[-1] + 1
    return ptd, pad(phi), pad(mod), pad(comp), pad(order), offset, row_lo, row_hi, phi, comp


@pytest.mark.parametrize("cols", [slice(200, 264), slice(101, 238)])  # rows of 64 px, and of 137 px
def test_the_cloud_kernel_triangulates_the_anchored_component(calibration, spec, cols):
    rng = np.random.default_rng(11)
    ptd, phi_pad, mod_pad, comp_pad, ord_pad, offset, row_lo, row_hi, phi, comp = _cloud_case(
        calibration, spec, slice(150, 181), cols, rng)
    h, w = phi.shape
    # pixels of the component without parallax (a table row of zeros, as phase_to_depth_table
    # leaves them): no point, and no division by zero
    table = ptd.table.copy()
    no_parallax = np.zeros((h, w), bool)
    no_parallax[3, 5:9] = no_parallax[10, -3:] = True
    no_parallax &= comp == 1
    assert no_parallax.sum() >= 3
    table[no_parallax, :7] = 0
    table.setflags(write=False)
    ptd = PhaseToDepth(table=table, depth_range=ptd.depth_range, pitch=ptd.pitch, fit_error_mm=ptd.fit_error_mm,
                       orientation=ptd.orientation)
    xyz = np.full((h, w, 3), 7.0, np.float32)  # stale values: all must be overwritten
    absolute = np.full((h, w), 7.0, np.float32)
    wrapped = np.full((h, w), 7.0, np.float32)
    quality = np.full((h, w), 7.0, np.float32)
    mask = np.ones((h, w), bool)
    n_points, n_other = _cloud_kernel(phi_pad, mod_pad, comp_pad, ord_pad, 1, offset, np.full(1, _NO_SHIFT, np.int32),
                                      ptd.table, float(spec.pitch), row_lo, row_hi, xyz, absolute, wrapped, quality,
                                      mask)
    expected_phase = np.where(comp == 1, phi + 2 * np.pi * (ord_pad[1:-1, 1:-1] + offset), np.nan)
    expected_xyz = triangulate(ptd, expected_phase)
    expected_mask = np.isfinite(expected_xyz).all(axis=-1)
    assert expected_mask.sum() > 0.5 * (comp == 1).sum() and not expected_mask[no_parallax].any()
    assert np.array_equal(mask, expected_mask)
    assert n_points == expected_mask.sum() and n_other == (comp == 2).sum()
    assert np.array_equal(wrapped, phi)
    assert np.isnan(xyz[~mask]).all() and np.isnan(absolute[~mask]).all() and (quality[~mask] == 0).all()
    assert np.abs(absolute[mask] - expected_phase[mask]).max() < 1e-4
    assert np.array_equal(quality[mask], mod_pad[1:-1, 1:-1][mask])
    # float32 Horner against the float64 reference: well under a micrometre per mm of depth
    assert np.abs(xyz[mask] - expected_xyz[mask]).max() < 1e-5 * np.abs(expected_xyz[mask]).max()
    assert math.isclose(float(np.nanmax(xyz[..., 2])), float(np.nanmax(expected_xyz[..., 2])), rel_tol=1e-5)


def test_the_cloud_kernel_folds_the_shifted_components_into_the_anchored_one(calibration, spec):
    """Component 2 with its orders 5 fringes off (its own frame) and ``shift[2] = 5``: triangulated as
    part of component 1, exactly as if its pixels had been relabelled; a component beyond ``shift``
    (3) and one marked _NO_SHIFT count as other pixels."""
    rng = np.random.default_rng(12)
    ptd, phi_pad, mod_pad, comp_pad, ord_pad, offset, row_lo, row_hi, phi, comp = _cloud_case(
        calibration, spec, slice(150, 181), slice(101, 238), rng)
    h, w = phi.shape
    merged_comp = np.where(comp_pad == 2, 1, comp_pad).astype(np.int32)  # the relabelled reference
    shifted_ord = np.where(comp_pad == 2, ord_pad - 5, ord_pad).astype(np.int32)
    comp_3 = comp_pad.copy()
    comp_3[1:-1, 1:-1][(comp == 1) & (rng.random((h, w)) < 0.1)] = 3

    def cloud(c_pad, o_pad, shift):
        out = (np.empty((h, w, 3), np.float32), np.empty((h, w), np.float32), np.empty((h, w), np.float32),
               np.empty((h, w), np.float32), np.empty((h, w), bool))
        n = _cloud_kernel(phi_pad, mod_pad, c_pad, o_pad, 1, offset, shift, ptd.table, float(spec.pitch), row_lo,
                          row_hi, *out)
        return n, out

    (n_ref, other_ref), ref = cloud(merged_comp, ord_pad, np.full(1, _NO_SHIFT, np.int32))
    (n_fold, other_fold), folded = cloud(comp_pad, shifted_ord, np.array([_NO_SHIFT, _NO_SHIFT, 5], np.int32))
    assert other_ref == 0 and other_fold == 0 and n_fold == n_ref > 0.5 * (comp > 0).sum()
    for a, b in zip(ref, folded):
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    (n3, other3), _ = cloud(comp_3, shifted_ord, np.array([_NO_SHIFT, _NO_SHIFT, 5], np.int32))
    (n_none, other_none), _ = cloud(comp_pad, shifted_ord, np.array([_NO_SHIFT, _NO_SHIFT, _NO_SHIFT], np.int32))
    assert other3 == (comp_3 == 3).sum() > 0 and n3 < n_ref
    assert other_none == (comp == 2).sum()


@pytest.mark.parametrize("per_pixel_scale", [False, True])
def test_the_phase_correction_kernel_matches_the_numpy_reference(per_pixel_scale):
    """rig.decode.lut's kernel (in place, over the row spans) against correct_phase / correct_texture,
    with phases at and next to -pi and pi (the first and last bins, which wrap)."""
    from rig.decode.lut import PhaseErrorTable, _correct_kernel, correct_phase, correct_texture

    rng = np.random.default_rng(8)
    h, w = 30, 45
    phi = rng.uniform(-np.pi, np.pi, (h, w)).astype(np.float32)
    phi[:, :3] = np.float32(-np.pi)
    phi[:, 3:6] = np.nextafter(np.float32(np.pi), np.float32(0))
    phi[:, 6:9] = np.float32(np.pi)
    table = PhaseErrorTable(0.2 * np.sin(3 * np.linspace(-np.pi, np.pi, 96, endpoint=False)) + 0.05,
                            (-2 * np.pi / 3, 0.0, 2 * np.pi / 3))
    gain = 1 + 0.3 * np.cos(np.linspace(-np.pi, np.pi, 40, endpoint=False)) ** 2
    scale = rng.uniform(0.5, 1.5, (h, w)).astype(np.float32) if per_pixel_scale else np.full((1, 1), 0.8, np.float32)
    avg = rng.uniform(20, 200, (h, w)).astype(np.float32)
    mod = rng.uniform(5, 80, (h, w)).astype(np.float32)

    def pad(a):
        out = np.zeros((h + 2, w + 2), np.float32)
        out[1:-1, 1:-1] = a
        return out

    phi_pad, avg_pad, mod_pad = pad(phi), pad(avg), pad(mod)
    row_lo = np.full(h + 2, w + 2, np.int64)
    row_hi = np.full(h + 2, w + 1, np.int64)
    row_lo[1:-1], row_hi[1:-1] = 1, w
    row_lo[5], row_hi[5] = 10, 20  # a row corrected over columns 9-19 only
    row_lo[6], row_hi[6] = w + 2, w + 1  # a row without usable pixels
    texture = np.full((h, w), -1.0, np.float32)
    _correct_kernel(phi_pad, avg_pad, mod_pad, row_lo, row_hi, table.error, scale, gain, texture)

    inside = np.ones((h, w), bool)
    inside[4] = False
    inside[4, 9:20] = True
    inside[5] = False
    expected = correct_phase(phi, table, scale if per_pixel_scale else float(scale[0, 0]))
    got = phi_pad[1:-1, 1:-1]
    assert np.abs(np.angle(np.exp(1j * (got[inside].astype(np.float64) - expected[inside])))).max() < 2e-6
    assert (got[inside] >= -np.pi).all() and (got[inside] < np.pi).all()
    assert np.array_equal(got[~inside], phi[~inside])
    assert np.allclose(texture[inside], correct_texture(avg, mod, got, gain)[inside], rtol=1e-6, atol=1e-4)
    assert (texture[~inside] == -1).all()
