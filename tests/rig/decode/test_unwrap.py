"""Spatial phase unwrapping (rig.decode.unwrap): known phase fields, their wrapped versions, and back."""

import numpy as np
import pytest

from rig.decode import DecodeError, UnwrapSettings, unwrap_phase
from rig.decode.unwrap import infer_ordering

H, W = 240, 320


def _field(rng, noise=0.05):
    """A smooth phase increasing along the rows (like vertical fringes on a curved surface)."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    phase = 0.3 * x + 0.0004 * (x - 160) ** 2 + 2.0 * np.sin(y / 30.0) + 1.0
    wrapped = np.angle(np.exp(1j * (phase + rng.normal(0, noise, phase.shape))))
    return phase, wrapped.astype(np.float32)


def _offsets(result, truth, wrapped):
    """Per component: the set of 2 pi offsets between the truth and the unwrapped phase."""
    u = result.unwrapped_phase(wrapped)
    off = np.rint((truth - u) / (2 * np.pi))
    return {int(c): set(np.unique(off[result.labels == c]).astype(int).tolist())
            for c in range(1, len(result.component_sizes))}


def test_a_smooth_field_unwraps_to_the_truth_up_to_one_constant():
    truth, wrapped = _field(np.random.default_rng(0))
    r = unwrap_phase(wrapped)
    assert r.labels.dtype == np.int32 and r.fringe_order.dtype == np.int32
    assert r.component_sizes[1] >= 0.99 * H * W
    offsets = _offsets(r, truth, wrapped)
    assert all(len(v) == 1 for v in offsets.values()), offsets
    u = r.unwrapped_phase(wrapped)
    assert np.isnan(u[r.labels == 0]).all()


def test_shadows_and_holes_give_separate_consistent_components():
    truth, wrapped = _field(np.random.default_rng(1))
    valid = np.ones((H, W), bool)
    valid[:, 150:170] = False  # a shadow from top to bottom: two components
    yy, xx = np.mgrid[0:H, 0:W]
    valid[(yy - 120) ** 2 + (xx - 60) ** 2 < 20 ** 2] = False  # a hole
    r = unwrap_phase(wrapped, valid)
    assert len(r.component_sizes) - 1 == 2
    assert not (r.labels[~valid] > 0).any()
    offsets = _offsets(r, truth, wrapped)
    assert all(len(v) == 1 for v in offsets.values()), offsets
    assert (r.labels > 0).sum() >= 0.97 * valid.sum()


def test_a_whole_fringe_jump_against_the_order_is_cut_not_bridged():
    """A discontinuity of 3 fringes minus 0.4 rad: locally a wrapped step of -0.4 rad, which the
    ordering test (the phase grows along the rows on any surface both devices see) refuses."""
    truth, _ = _field(np.random.default_rng(2), noise=0.0)
    truth = truth + np.where(np.arange(W)[None, :] >= 200, 3 * 2 * np.pi - 0.4 - 0.3, 0.0)
    wrapped = np.angle(np.exp(1j * (truth + np.random.default_rng(3).normal(0, 0.03, truth.shape)))).astype(np.float32)
    r = unwrap_phase(wrapped, ordering=1)
    offsets = _offsets(r, truth, wrapped)
    assert all(len(v) == 1 for v in offsets.values()), offsets
    left = r.labels[:, 100][r.labels[:, 100] > 0]
    right = r.labels[:, 260][r.labels[:, 260] > 0]
    assert set(left.tolist()).isdisjoint(right.tolist())


def test_a_whole_fringe_jump_at_a_shading_step_is_cut():
    """A jump of exactly one fringe along a row boundary (a jaw line over the neck) is invisible in
    the phase; the step of the average intensity cuts it."""
    truth, _ = _field(np.random.default_rng(4), noise=0.0)
    below = np.arange(H)[:, None] >= 150
    truth = truth + np.where(below, 2 * np.pi, 0.0)
    rng = np.random.default_rng(5)
    wrapped = np.angle(np.exp(1j * (truth + rng.normal(0, 0.03, truth.shape)))).astype(np.float32)
    average = np.where(below, 60.0, 100.0) + rng.normal(0, 1.0, truth.shape)
    r = unwrap_phase(wrapped, average=average, ordering=1)
    offsets = _offsets(r, truth, wrapped)
    assert all(len(v) == 1 for v in offsets.values()), offsets
    assert set(r.labels[100][r.labels[100] > 0].tolist()).isdisjoint(r.labels[200][r.labels[200] > 0].tolist())


@pytest.mark.parametrize("valleys", [True, False])
def test_a_whole_fringe_jump_under_a_faint_one_pixel_dark_line_is_cut(valleys):
    """A jaw line seen at a slant: both sides equally bright, the phase continuous (a jump of exactly
    one fringe), only a one-pixel line 15 % darker than both sides between them. Each of its two
    steps passes the 20 % step test; together they are deeper than the texture step, which cuts
    (without the valley test the two surfaces are joined one fringe off)."""
    truth, _ = _field(np.random.default_rng(6), noise=0.0)
    below = np.arange(H)[:, None] >= 150
    truth = truth + np.where(below, 2 * np.pi, 0.0)
    rng = np.random.default_rng(7)
    wrapped = np.angle(np.exp(1j * (truth + rng.normal(0, 0.03, truth.shape)))).astype(np.float32)
    average = np.full((H, W), 80.0)
    average[150] = 68.0  # the first row of the lower surface
    average += rng.normal(0, 0.5, truth.shape)
    settings = UnwrapSettings(texture_step=0.2, texture_min_dn=8.0, texture_valleys=valleys)
    r = unwrap_phase(wrapped, average=average, ordering=1, settings=settings)
    offsets = _offsets(r, truth, wrapped)
    above_labels = set(r.labels[100][r.labels[100] > 0].tolist())
    below_labels = set(r.labels[200][r.labels[200] > 0].tolist())
    if valleys:
        assert all(len(v) == 1 for v in offsets.values()), offsets
        assert above_labels.isdisjoint(below_labels)
        assert (r.labels > 0).sum() >= 0.95 * H * W
    else:  # the failure the valley test removes
        assert above_labels == below_labels and len(above_labels) == 1
        assert len(offsets[above_labels.pop()]) == 2


def test_every_reliable_edge_inside_a_component_is_consistent_around_a_phase_vortex():
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    field = 0.3 * x + np.arctan2(y - 120, x - 160)  # a residue: no consistent unwrapping exists around it
    wrapped = np.angle(np.exp(1j * field)).astype(np.float32)
    r = unwrap_phase(wrapped, ordering=0)
    u = r.unwrapped_phase(wrapped)
    assert r.component_sizes[1] > 0.5 * H * W
    for axis in (0, 1):
        du = np.diff(u, axis=axis)
        dw = np.angle(np.exp(1j * np.diff(wrapped.astype(np.float64), axis=axis)))
        a = r.labels.take(range(0, r.labels.shape[axis] - 1), axis=axis)
        b = r.labels.take(range(1, r.labels.shape[axis]), axis=axis)
        same = (a > 0) & (a == b) & (np.abs(dw) <= UnwrapSettings().max_jump)
        assert np.abs(du[same] - dw[same]).max() < 1e-4


def test_tiny_components_are_dropped():
    truth, wrapped = _field(np.random.default_rng(6))
    valid = np.zeros((H, W), bool)
    valid[10:200, 10:200] = True
    valid[220:228, 250:258] = True  # 64 px: below min_component
    r = unwrap_phase(wrapped, valid)
    assert len(r.component_sizes) - 1 == 1
    assert not (r.labels[220:228, 250:258] > 0).any()
    assert r.n_dropped >= 64


def test_the_ordering_is_inferred_from_the_data():
    truth, wrapped = _field(np.random.default_rng(7))
    valid = np.ones((H, W), bool)
    assert infer_ordering(wrapped, valid) == 1
    assert infer_ordering(-wrapped, valid) == -1
    noise = np.random.default_rng(8).uniform(-np.pi, np.pi, (H, W)).astype(np.float32)
    assert infer_ordering(noise, valid) == 0


@pytest.mark.parametrize("kwargs, expected", [
    (dict(settings=UnwrapSettings(max_jump=3.5)), "max_jump"),
    (dict(settings=UnwrapSettings(max_curvature=0.0)), "max_curvature"),
    (dict(settings=UnwrapSettings(min_component=0)), "min_component"),
    (dict(settings=UnwrapSettings(cut_margin=-1)), "cut_margin"),
    (dict(valid=np.ones((3, 3), bool)), "valid"),
    (dict(average=np.ones((3, 3))), "average"),
    (dict(ordering="sideways"), "ordering"),
])
def test_bad_arguments_are_named(kwargs, expected):
    _, wrapped = _field(np.random.default_rng(9))
    with pytest.raises(DecodeError, match=expected):
        unwrap_phase(wrapped, **kwargs)


def test_the_wrapped_phase_must_be_a_float_image():
    with pytest.raises(DecodeError, match="wrapped_phase"):
        unwrap_phase(np.zeros((4, 4), np.int32))


@pytest.mark.parametrize("excess, kept", [(0.0, True), (0.75, False)])
def test_the_tip_of_a_one_pixel_spur_needs_a_straight_continuation(excess, kept):
    # a ramp of 0.3 rad per column; one usable pixel sticks out of its right border, with no usable
    # pixel above, below or to its right (a silhouette): no centred second difference checks it.
    # On the surface it continues the ramp; a mixed pixel of the near surface and one a fringe
    # farther (the jaw over the neck) steps 1.05 rad: its neighbour passes the curvature test (over two
    # directions), the step is below max_jump, the tip must be left out.
    y, x = np.mgrid[0:60, 0:80].astype(np.float64)
    truth = 0.3 * x + 0.01 * y + 0.5
    valid = (x >= 10) & (x <= 60) & (y >= 10) & (y <= 50)
    tip = (30, 61)
    valid[tip] = True
    wrapped = np.angle(np.exp(1j * truth))
    wrapped[tip] = np.angle(np.exp(1j * (truth[tip] + excess)))
    r = unwrap_phase(wrapped.astype(np.float32), valid, ordering=1)
    u = r.unwrapped_phase(wrapped.astype(np.float32))
    inside = r.labels == 1
    off = np.rint((truth - u)[inside] / (2 * np.pi))
    assert inside.sum() >= 0.95 * (valid.sum() - 1) and np.unique(off).size == 1
    assert bool(r.labels[tip] == 1) is kept
    if kept:
        assert abs(u[tip] + 2 * np.pi * off[0] - truth[tip]) < 1e-4


@pytest.mark.parametrize("radius", [1, 2, 3])
def test_the_cut_dilation_reaches_exactly_the_pixels_within_the_manhattan_radius(radius):
    """Known answer: the pixels at taxicab distance <= radius of a cut pixel, image borders included
    (nothing dilates in from outside the image)."""
    from scipy import ndimage

    from rig.decode.unwrap._dilate import _manhattan_dilate

    rng = np.random.default_rng(radius)
    cut = (rng.random((60, 80)) < 0.01).astype(np.uint8)
    cut[0, 5] = cut[59, 79] = cut[30, 0] = 1  # on the borders and in a corner
    before = cut.copy()
    distance = ndimage.distance_transform_cdt(cut == 0, metric="taxicab")
    out = np.full_like(cut, 7)
    result = _manhattan_dilate(cut, radius, out)
    assert result is out
    np.testing.assert_array_equal(out, (distance <= radius).astype(np.uint8))
    np.testing.assert_array_equal(cut, before)


@pytest.mark.parametrize("radius", [0, 1, 2, 3, 4])
def test_the_phase_cut_dilation_reaches_exactly_the_pixels_within_the_manhattan_radius(radius):
    """Known answer: inside the box, 1 at the pixels within taxicab distance ``radius`` of a pixel with
    a flag of the mask (cut pixels with other flags only don't count), image borders included; outside
    the box, 0 (``whole``) or left as it was."""
    from scipy import ndimage

    from rig.decode.unwrap._dilate import _dilate_cuts

    rng = np.random.default_rng(radius)
    cut = np.where(rng.random((60, 80)) < 0.02, rng.integers(1, 4, (60, 80)), 0).astype(np.uint8)
    cut[0, 5] = cut[59, 79] = cut[30, 0] = 1  # phase cuts on the borders and in a corner
    before = cut.copy()
    row_cut = np.bitwise_or.reduce(cut, axis=1)
    distance = ndimage.distance_transform_cdt((cut & 1) == 0, metric="taxicab")
    truth = (distance <= radius).astype(np.uint8)
    out = np.full_like(cut, 7)
    _dilate_cuts(cut, row_cut, 1, radius, out, 0, 59, 0, 79, True)
    np.testing.assert_array_equal(out, truth)
    out = np.full_like(cut, 7)
    _dilate_cuts(cut, row_cut, 1, radius, out, 10, 40, 20, 50, False)  # a box: the rest is left alone
    np.testing.assert_array_equal(out[10:41, 20:51], truth[10:41, 20:51])
    inside = np.zeros(cut.shape, bool)
    inside[10:41, 20:51] = True
    assert (out[~inside] == 7).all()
    out = np.full_like(cut, 7)
    _dilate_cuts(cut, row_cut, 1, radius, out, 10, 40, 20, 50, True)
    np.testing.assert_array_equal(out[10:41, 20:51], truth[10:41, 20:51])
    assert (out[~inside] == 0).all()
    np.testing.assert_array_equal(cut, before)


def test_components_are_numbered_by_decreasing_size_and_small_roots_dropped():
    """Known answer: roots of >= min_component pixels become 1, 2, ... by size, ties in root order;
    every provisional label follows its root; the dropped roots' pixels are counted."""
    from rig.decode.unwrap._core import _rank_components

    root_size = np.array([0, 5, 300, 250, 300, 0, 0], np.int64)  # labels 5, 6 point at roots 2 and 1
    root_of = np.array([0, 1, 2, 3, 4, 2, 1], np.int32)
    comp_of = np.full(7, -9, np.int32)
    sizes = np.full(7, -9, np.int64)
    n, dropped = _rank_components(root_size, root_of, 200, comp_of, sizes)
    assert (n, dropped) == (3, 5)
    np.testing.assert_array_equal(comp_of, [0, 0, 1, 3, 2, 1, 0])
    np.testing.assert_array_equal(sizes[:4], [0, 300, 300, 250])
