"""Fringe patterns, the marker, the specification file and DLPC350 packing."""

import json
import math

import numpy as np
import pytest

from rig.patterns import (
    MarkerSpec,
    Orientation,
    PatternSpec,
    PatternSpecError,
    default_extra_centers,
    fringe_patterns,
    load_spec,
    marker_mask,
    pack_dlpc350,
    unpack_dlpc350,
)


def _fit(patterns, spec):
    """Least-squares A, B, phase per projector pixel, independent of the code under test."""
    i = patterns.reshape(len(spec.shifts), -1).astype(np.float64)
    d = np.asarray(spec.shifts)
    m = np.stack([np.ones_like(d), np.cos(d), -np.sin(d)], axis=1)
    a, bc, bs = np.linalg.lstsq(m, i, rcond=None)[0]
    shape = patterns.shape[1:]
    return a.reshape(shape), np.hypot(bc, bs).reshape(shape), np.arctan2(bs, bc).reshape(shape)


def test_default_set_is_three_step_with_the_issue_shifts():
    spec = PatternSpec()
    patterns = fringe_patterns(spec)
    assert patterns.shape == (3, 1140, 912) and patterns.dtype == np.uint8
    np.testing.assert_allclose(spec.shifts, [-2 * math.pi / 3, 0, 2 * math.pi / 3])


@pytest.mark.parametrize("orientation", [Orientation.vertical, Orientation.horizontal])
def test_phase_follows_the_projector_coordinate(orientation):
    spec = PatternSpec(pitch=18.5, orientation=orientation, marker=None)
    a, b, phase = _fit(fringe_patterns(spec), spec)
    u, v = np.meshgrid(np.arange(spec.width), np.arange(spec.height))
    coord = u if orientation is Orientation.vertical else v
    error = np.angle(np.exp(1j * (phase - 2 * np.pi * coord / 18.5)))
    # 8-bit quantization of a 127.5 DN modulation: < 0.01 rad.
    assert np.abs(error).max() < 0.01
    np.testing.assert_allclose(a, 127.5, atol=0.5)
    np.testing.assert_allclose(b, 127.5, atol=0.8)


def test_any_three_shifts_encode_the_same_phase():
    spec = PatternSpec(shifts=(0.0, math.pi / 2, math.pi), marker=None, width=64, height=8)
    _, _, phase = _fit(fringe_patterns(spec), spec)
    expected = 2 * np.pi * np.arange(64) / spec.pitch
    assert np.abs(np.angle(np.exp(1j * (phase[0] - expected)))).max() < 0.01


def _cross(spec, center):
    """(height, width) bool: the projector pixels of one cross, from its definition."""
    u, v = np.meshgrid(np.arange(spec.width), np.arange(spec.height))
    du, dv = np.abs(u - center[0]), np.abs(v - center[1])
    half_len, half_w = spec.marker.arm_length / 2, spec.marker.arm_width / 2
    return ((du < half_len) & (dv < half_w)) | ((dv < half_len) & (du < half_w))


def test_marker_lowers_modulation_only():
    spec = PatternSpec()
    a, b, phase = _fit(fringe_patterns(spec), spec)
    inside = marker_mask(spec)
    # thin crosses (the main one and the lattice of further ones), apart: 33 x 5 twice, less the
    # shared middle, each, of the 1M projector pixels
    assert inside.sum() == len(spec.marker_centers()) * (33 * 5 * 2 - 25)
    np.testing.assert_allclose(b[inside], 0.5 * 127.5, atol=0.8)
    np.testing.assert_allclose(a[inside], 127.5, atol=0.5)
    u = np.broadcast_to(np.arange(spec.width), inside.shape)[inside]
    assert np.abs(np.angle(np.exp(1j * (phase[inside] - 2 * np.pi * u / spec.pitch)))).max() < 0.02
    cu, cv = spec.marker.center
    assert inside[int(cv), int(cu)] and not inside[int(cv) + 20, int(cu) + 20]
    assert spec.marker_absolute_phase() == pytest.approx(2 * np.pi * cu / spec.pitch)


def _lattice_holds(spec: PatternSpec) -> None:
    """The default crosses' rules: inside the projector, apart, no two on one row or one column."""
    centres = np.array(spec.marker_centers())
    half = spec.marker.arm_length / 2
    assert np.all((centres[:, 0] >= half) & (centres[:, 0] <= spec.width - 1 - half))
    assert np.all((centres[:, 1] >= half) & (centres[:, 1] <= spec.height - 1 - half))
    assert len(set(centres[:, 0])) == len(centres) and len(set(centres[:, 1])) == len(centres)
    gap = np.max(np.abs(centres[:, None] - centres[None]), axis=2) + np.eye(len(centres)) * 1e9
    assert gap.min() > spec.marker.arm_length  # their boxes apart


@pytest.mark.parametrize("bits", [1, 4, 7])
def test_bit_depth_limits_the_levels(bits):
    spec = PatternSpec(bit_depth=bits, marker=None)
    levels = np.unique(fringe_patterns(spec))
    assert len(levels) <= 2**bits
    assert levels.min() == 0 and levels.max() == 255


def test_spec_files_json_and_yaml(tmp_path):
    (tmp_path / "s.json").write_text(json.dumps({"pitch": 30, "orientation": "horizontal", "marker": None}))
    (tmp_path / "s.yaml").write_text("pitch: 30\nshifts: [0, 1.5707963, 3.1415926]\nmarker:\n  contrast: 0.6\n")
    js, ys = load_spec(tmp_path / "s.json"), load_spec(tmp_path / "s.yaml")
    assert js.pitch == 30 and js.orientation is Orientation.horizontal and js.marker is None
    assert ys.shifts[1] == pytest.approx(math.pi / 2) and ys.marker.contrast == 0.6
    assert ys.marker.extra_centers == PatternSpec().marker.extra_centers  # the default layout
    assert load_spec(None) == PatternSpec()


def test_the_default_crosses_are_a_lattice_over_the_whole_frame():
    spec = PatternSpec()
    assert spec.marker.center == (456.0, 570.0)
    assert len(spec.marker.extra_centers) == 32
    _lattice_holds(spec)
    # one cross in every 1/33 of the height, and every quarter of the frame (4 x 4) holds one
    centres = np.array(spec.marker_centers())
    rows = np.sort(centres[:, 1])
    assert np.diff(rows).max() < 1.2 * spec.height / 33
    cells = {(int(4 * u / spec.width), int(4 * v / spec.height)) for u, v in centres}
    assert len(cells) == 16
    mask = marker_mask(spec)
    expected = np.zeros_like(mask)
    for c in spec.marker_centers():
        expected |= _cross(spec, c)
    np.testing.assert_array_equal(mask, expected)
    # every cross lowers the modulation by the contrast, at the average level and the right phase
    a, b, phase = _fit(fringe_patterns(spec), spec)
    for c in spec.marker.extra_centers:
        one = _cross(spec, c)
        assert one.sum() == 33 * 5 * 2 - 25
        np.testing.assert_allclose(b[one], 0.5 * 127.5, atol=0.8)
        np.testing.assert_allclose(a[one], 127.5, atol=0.5)
    # the same cross's shape and contrast, and the fringes untouched between the crosses
    between = ~np.zeros_like(mask)
    for c in spec.marker_centers():
        between &= ~_cross(spec, c)
    np.testing.assert_allclose(b[between], 127.5, atol=0.8)


def test_spec_files_without_extra_centers_get_the_default_layout_and_can_ask_for_one_cross(tmp_path):
    """A specification written before the further crosses (no extra_centers) still loads, with the
    default layout for its projector and its marker's centre; an empty list keeps the main cross alone."""
    (tmp_path / "old.json").write_text(json.dumps(
        {"pitch": 18, "width": 800, "height": 600, "marker": {"center": [400, 300], "contrast": 0.4}}))
    (tmp_path / "one.yaml").write_text("marker:\n  extra_centers: []\n")
    (tmp_path / "mine.yaml").write_text("marker:\n  extra_centers: [[456, 900], [300, 570]]\n")
    old, one, mine = (load_spec(tmp_path / n) for n in ("old.json", "one.yaml", "mine.yaml"))
    assert old.marker.extra_centers == default_extra_centers((400, 300), old.marker.arm_length, 800, 600)
    assert len(old.marker.extra_centers) >= 20
    _lattice_holds(old)
    assert one.marker_centers() == ((456.0, 570.0),)
    assert mine.marker_centers() == ((456.0, 570.0), (456.0, 900.0), (300.0, 570.0))
    assert marker_mask(one).sum() == 33 * 5 * 2 - 25
    assert PatternSpec(marker=None).marker_centers() == ()
    # a MarkerSpec without extra_centers, in code, gets the lattice around its centre too
    moved = PatternSpec(marker=MarkerSpec(center=(400.0, 600.0)))
    assert moved.marker.extra_centers == default_extra_centers((400.0, 600.0), 33, 912, 1140)
    _lattice_holds(moved)
    # the specification round-trips through its JSON with the crosses it resolved
    for spec in (old, one, mine):
        path = tmp_path / "again.json"
        path.write_text(spec.model_dump_json())
        assert load_spec(path) == spec


def test_a_small_projector_gets_only_the_crosses_that_fit():
    # 8 rows: no room for another cross
    assert PatternSpec(width=64, height=8).marker.extra_centers == ()
    spec = PatternSpec(width=640, height=400, orientation="horizontal")
    assert len(spec.marker.extra_centers) >= 12
    _lattice_holds(spec)


@pytest.mark.parametrize(
    "content, message",
    [
        ('{"pitch": 1}', "pitch"),
        ('{"shifts": [0, 1]}', "at least 3 phase shifts"),
        ('{"shifts": [0, 0, 6.283185307179586]}', "don't determine the phase"),
        ('{"offset": 0.8, "modulation": 0.5}', "offset, modulation"),
        ('{"marker": {"center": [5000, 10]}}', "marker.center"),
        ('{"marker": {"extra_centers": [[456, 2000]]}}', r"marker\.extra_centers\[0\]: expected inside the 912x1140"),
        ('{"marker": {"extra_centers": [[456, 600]]}}',
         r"marker\.extra_centers\[0\]: expected at least 66 projector pixels .* against marker\.center"),
        ('{"marker": {"extra_centers": [[456, 900], [480, 930]]}}',
         r"marker\.extra_centers\[1\]: .* against marker\.extra_centers\[0\]"),
        ('{"marker": {"extra_centers": [[456]]}}', "extra_centers"),
        ('{"pich": 24}', "pich"),
        ('[1, 2]', "expected a mapping"),
        ('{"pitch": ', r"spec\.json: not valid JSON"),
    ],
)
def test_bad_spec_files_name_the_field(tmp_path, content, message):
    path = tmp_path / "spec.json"
    path.write_text(content)
    with pytest.raises(PatternSpecError, match=message):
        load_spec(path)


def test_dlpc350_packing_is_green_red_blue():
    rng = np.random.default_rng(1)
    patterns = rng.integers(0, 256, size=(3, 4, 5), dtype=np.uint8)
    frame = pack_dlpc350(patterns)
    assert frame.shape == (4, 5, 3)
    np.testing.assert_array_equal(frame[..., 1], patterns[0])  # G0-G7: first pattern
    np.testing.assert_array_equal(frame[..., 0], patterns[1])  # R0-R7
    np.testing.assert_array_equal(frame[..., 2], patterns[2])  # B0-B7
    np.testing.assert_array_equal(unpack_dlpc350(frame), patterns)
    with pytest.raises(ValueError, match=r"patterns: expected \(3, H, W\) uint8"):
        pack_dlpc350(patterns[:2])
