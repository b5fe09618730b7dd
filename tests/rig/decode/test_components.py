"""Fringe orders of the components the marker doesn't reach (rig.decode.components), and the face's
coverage with them, against the simulator's ground truth."""

import numpy as np
import pytest

from rig.decode import FACE_UNWRAP, Decoder, UnwrapSettings, unwrap_phase
from rig.decode._workspace import Workspace
from rig.decode.components import AnchorSettings, anchor_components, fill_holes
from rig.decode.components._sweep import _evidence
from rig.decode.errors import DecodeError
from rig.decode.unwrap import _unwrap_regions
from rig.patterns import MarkerSpec, PatternSpec, fringe_patterns
from rig.sim.scenes import face_scene, head_pose

H, W = 120, 240


def _pad(a, dtype):
    out = np.zeros((H + 2, W + 2), dtype)
    out[1:-1, 1:-1] = a
    return out


def _shadow_scene(gap_dn):
    """Two surfaces along the rows with a 20-pixel shadow between them: the projector coordinate (the
    true phase) is the same at both ends of the shadow, as behind any occluder's edge."""
    x = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    y = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    phase = 0.26 * x + 0.002 * (y - 60) ** 2 + 1.0
    right = x >= 120
    phase = np.where(right, phase - 0.26 * 20, phase)  # the 20 shadow columns take no projector columns
    shadow = (x >= 100) & (x < 120)
    rng = np.random.default_rng(5)
    wrapped = np.angle(np.exp(1j * (phase + rng.normal(0, 0.03, phase.shape)))).astype(np.float32)
    average = np.where(shadow, gap_dn, 60.0).astype(np.float32)
    modulation = np.where(shadow, 0.8, 45.0).astype(np.float32)
    return phase, wrapped, average, modulation, ~shadow


@pytest.mark.parametrize("gap_dn, anchored", [(12.0, True), (0.5, False)])
def test_a_component_behind_a_projector_shadow_gets_its_true_order(gap_dn, anchored):
    """A shadow (the gap sees a surface under room light, without fringes) fixes the order across it; a gap
    that sees nothing (darker than shadow_min_dn) tells nothing and leaves the component out."""
    phase, wrapped, average, modulation, valid = _shadow_scene(gap_dn)
    r = unwrap_phase(wrapped, valid, ordering=1, settings=UnwrapSettings(erode_open_borders=False))
    assert len(r.component_sizes) - 1 == 2
    true_k = {c: int(np.median(np.rint((phase - r.unwrapped_phase(wrapped))[r.labels == c] / (2 * np.pi))))
              for c in (1, 2)}
    left = int(r.labels[60, 50])
    right = 3 - left
    a = anchor_components(_pad(wrapped, np.float32), _pad(modulation, np.float32), _pad(average, np.float32),
                          _pad(valid, np.uint8), _pad(r.labels, np.int32), _pad(r.fringe_order, np.int32), 2, left,
                          true_k[left], 1, 1, AnchorSettings())
    assert a.anchored[left] and a.offsets[left] == true_k[left]
    assert bool(a.anchored[right]) is anchored
    if anchored:
        assert a.offsets[right] == true_k[right]
        assert a.votes[right] >= 100 and a.dissent[right] == 0 and a.residual[right] < 0.05


def test_anchor_settings_are_checked():
    phase, wrapped, average, modulation, valid = _shadow_scene(12.0)
    args = (_pad(wrapped, np.float32), _pad(modulation, np.float32), _pad(average, np.float32), _pad(valid, np.uint8),
            np.zeros((H + 2, W + 2), np.int32), np.zeros((H + 2, W + 2), np.int32), 1)
    with pytest.raises(Exception, match="tolerance"):
        anchor_components(*args, 1, 0, 1, 1, AnchorSettings(tolerance=0.7))
    with pytest.raises(Exception, match="anchor"):
        anchor_components(*args, 3, 0, 1, 1)


TIMES = [0.0, 1 / 120, 2 / 120]

#: Head poses of the coverage check, and a floor for the coverage of the lit pixels: measured 0.960-0.976
#: with the neck anchored through the chin's shadow and the eyes, lips and the bands along the silhouettes
#: and the jaw line filled in piece by piece (0.954-0.963 when every piece beside a silhouette or an
#: unreliable pixel was refused, 0.931-0.948 with the all-or-nothing hole filling, 0.72-0.92 with the
#: marker's component alone, Decoder(anchor=None)); each floor is about half a percent under that pose's
#: figure. The rest is the grazing sides of the head (fringes too faint) and the pixels beside phase cuts.
POSES = {
    "frontal": ({}, 0.96),
    "yaw +10 roll +8": ({"yaw_deg": 10, "roll_deg": 8}, 0.955),
    "at 950 mm": ({"distance_mm": 950}, 0.955),
    "yaw -20 pitch -8": ({"yaw_deg": -20, "pitch_deg": -8}, 0.97),
    "yaw 10 pitch -8": ({"yaw_deg": 10, "pitch_deg": -8}, 0.96),
    "yaw 20 pitch -10": ({"yaw_deg": 20, "pitch_deg": -10}, 0.955),
    "at 750 mm": ({"distance_mm": 750}, 0.96),
    "yaw 15 pitch -5 roll 10": ({"yaw_deg": 15, "pitch_deg": -5, "roll_deg": 10}, 0.96),
}


@pytest.mark.slow
@pytest.mark.parametrize("pose", list(POSES))
def test_face_coverage_with_the_neck_anchored_and_no_wrong_order(pose, face, renderer, decoder, spec):
    kwargs, floor = POSES[pose]
    scene = face_scene(face=face, pose=head_pose(head_center=face.head_center, **kwargs))
    captured = renderer.render_set(scene, fringe_patterns(spec), TIMES, rng=200 + list(POSES).index(pose))
    scan = decoder.decode(captured.images)
    truth = captured.truth
    assert scan.status.ok, scan.status.warnings
    m = scan.mask
    err = scan.absolute_phase[m] - 2 * np.pi * truth.projector_uv[..., 0][m] / spec.pitch
    assert np.abs(err).max() < np.pi, f"{int((np.abs(err) >= np.pi).sum())} pixels with a wrong fringe order"
    assert scan.status.n_components_dropped == 0, scan.status.warnings
    assert (m & truth.lit).sum() >= floor * truth.lit.sum()


def _albedo_scene(shape):
    """A smooth surface (no depth step) with a darker albedo band that the unwrapping's texture test cuts
    at: a ring around a disc (an island of the surface) or a band across the whole image."""
    x = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    y = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    phase = 0.26 * x + 0.002 * (y - 60) ** 2 + 1.0
    if shape == "ring":
        r = np.hypot(x - 120, y - 60)
        dark = (r >= 18) & (r < 25)
    else:
        dark = (y >= 50) & (y < 57)
    rng = np.random.default_rng(6)
    wrapped = np.angle(np.exp(1j * (phase + rng.normal(0, 0.03, phase.shape)))).astype(np.float32)
    average = np.where(dark, 25.0, 60.0).astype(np.float32)
    modulation = 0.75 * average
    return phase, wrapped, average, modulation


@pytest.mark.parametrize("use_columns", [True, False])
def test_the_evidence_sweep_gives_every_exit_and_the_true_offset_across_a_gap(use_columns):
    """Known answer: a 20x20 component with a 4x4 island one unlabelled (usable) pixel inside it, the
    island's orders two fringes off. Along each line (the rows, and with ``use_columns`` the columns):
    the island's 8 run ends meet the component, the component's 8 run ends beside the gap meet the
    island and its 40 outer ones nothing; each of the 8 steps across the gap estimates the island's
    offset, +2 (-2 going back)."""
    hp = wp = 32
    x = np.arange(wp, dtype=np.float64)[None, :].repeat(hp, 0)
    phase = 0.3 * x + 0.5  # along the rows; none along the columns
    wrapped = np.angle(np.exp(1j * phase)).astype(np.float32)
    order = np.rint((phase - wrapped) / (2 * np.pi)).astype(np.int32)
    lab = np.zeros((hp, wp), np.int32)
    lab[5:25, 5:25] = 1
    lab[11:17, 11:17] = 0  # the gap
    lab[12:16, 12:16] = 2
    order = np.where(lab == 2, order - 2, np.where(lab == 1, order, 0)).astype(np.int32)
    valid = np.zeros((hp, wp), np.uint8)
    valid[5:25, 5:25] = 1
    avg = np.where(valid > 0, 60.0, 0.0).astype(np.float32)
    mod = 0.7 * avg
    lo = np.full(hp, 5, np.int64)
    hi = np.full(hp, 24, np.int64)
    lo[[*range(5), *range(25, hp)]] = wp
    hi[[*range(5), *range(25, hp)]] = -1
    s = AnchorSettings()
    cap = 4096
    ea, eb, ek = np.empty(cap, np.int32), np.empty(cap, np.int32), np.empty(cap, np.int8)
    ee = np.empty(cap, np.float64)
    xf, xt = np.empty(2 * cap, np.int32), np.empty(2 * cap, np.int32)
    m, mx = _evidence(wrapped, mod, avg, valid, lab, order, s.max_gap, s.max_jump, s.linear_tolerance,
                      s.shadow_min_dn, s.shadow_ratio, 1, 1, s.sharp_ratio, s.min_shadow_px, use_columns, lo, hi,
                      ea, eb, ee, ek, xf, xt)
    lines = 2 if use_columns else 1  # rows, and columns
    exits = {(int(a), int(b)): int(n) for (a, b), n in zip(*np.unique(np.stack([xf[:mx], xt[:mx]], 1), axis=0,
                                                                     return_counts=True))}
    assert exits == {(2, 1): 8 * lines, (1, 2): 8 * lines, (1, 0): 40 * lines}
    assert m == 8 * lines
    np.testing.assert_allclose(ee[:m], np.where(ea[:m] == 1, 2.0, -2.0), atol=1e-4)
    assert set(zip(ea[:m].tolist(), eb[:m].tolist())) == {(1, 2), (2, 1)}


@pytest.mark.parametrize("shape, anchored", [("ring", True), ("band", False)])
def test_an_island_of_the_same_surface_is_anchored_across_its_albedo_edge_and_nothing_else(shape, anchored):
    """Across an albedo edge the phase runs on (the chained wrapped steps give the order), but so it
    does across a depth step of a whole fringe: the surface gaps count only for a component enclosed by
    the anchored one (an island: eyes, lips, nostrils), never for one that reaches elsewhere (the neck)."""
    phase, wrapped, average, modulation = _albedo_scene(shape)
    r = unwrap_phase(wrapped, average=average, ordering=1,
                     settings=UnwrapSettings(texture_step=0.2, texture_min_dn=8.0, erode_open_borders=False))
    assert len(r.component_sizes) - 1 == 2
    true_k = {c: int(np.median(np.rint((phase - r.unwrapped_phase(wrapped))[r.labels == c] / (2 * np.pi))))
              for c in (1, 2)}
    big, small = (1, 2) if r.component_sizes[1] >= r.component_sizes[2] else (2, 1)
    a = anchor_components(_pad(wrapped, np.float32), _pad(modulation, np.float32), _pad(average, np.float32),
                          np.ones((H + 2, W + 2), np.uint8) * _pad(np.ones((H, W)), np.uint8), _pad(r.labels, np.int32),
                          _pad(r.fringe_order, np.int32), 2, big, true_k[big], 1, 1)
    assert bool(a.anchored[small]) is anchored
    if anchored:
        assert a.offsets[small] == true_k[small] and a.via[small] == 0


@pytest.mark.slow
def test_a_neck_without_a_shadow_under_the_chin_is_left_out_not_guessed(face, renderer, calibration):
    """Turned 20 degrees towards the projector, the chin casts no shadow on the neck: nothing fixes the
    neck's order (the phase runs on smoothly from the chin with a whole fringe missing), so it is left
    out and the status says so. (Projected with the main cross alone: the default pattern's neck
    crosses anchor it, tests/rig/decode/test_marker_crosses.py.)"""
    spec = PatternSpec(marker=MarkerSpec(extra_centers=()))
    scene = face_scene(face=face, pose=head_pose(head_center=face.head_center, yaw_deg=20))
    captured = renderer.render_set(scene, fringe_patterns(spec), TIMES, rng=2)
    scan = Decoder(calibration, spec).decode(captured.images)
    m = scan.mask
    err = scan.absolute_phase[m] - 2 * np.pi * captured.truth.projector_uv[..., 0][m] / spec.pitch
    assert np.abs(err).max() < np.pi
    assert scan.status.n_components_dropped >= 1 and scan.status.pixels_dropped > 10_000
    assert any("can't be anchored" in w for w in scan.status.warnings)


# --------------------------------------------------------------------------- fill_holes


def _unwrapped(wrapped, valid, average):
    """The decoder's unwrapping (FACE_UNWRAP, ordering +1) on its padded work arrays."""
    ws = Workspace(H, W)
    ws.phi_pad[1:-1, 1:-1] = wrapped
    ws.valid_pad[1:-1, 1:-1] = valid
    return ws, _unwrap_regions(ws, _pad(average, np.float32), None, 1, FACE_UNWRAP)


def _fill(ws, reg, average, target):
    anchored = np.zeros(reg.n_components + 1, bool)
    anchored[target] = True
    comp, order = reg.lab_pad.copy(), reg.ord_pad.copy()
    n = fill_holes(ws.phi_pad, _pad(average, np.float32), ws.qbin_pad, ws.valid_pad, ws.kr_pad, ws.kd_pad,
                   ws.near_pad, comp, order, anchored, 1)
    return n, comp[1:-1, 1:-1], order[1:-1, 1:-1]


def _lips_scene():
    """A smooth surface with lips: an ellipse of darker albedo, striped (a shading step every 4 rows, and
    one 14-row band that the unwrapping makes a component of its own), with an unusable mouth line."""
    x = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    y = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    phase = 0.26 * x + 0.002 * (y - 60) ** 2 + 1.0
    lips = ((x - 120) / 70) ** 2 + ((y - 60) / 30) ** 2 <= 1
    stripes = np.where((y // 4) % 2 == 0, 36.0, 26.0)
    stripes[(y >= 36) & (y < 50)] = 36.0
    average = np.where(lips, stripes, 60.0)
    mouth = lips & (np.abs(y - 60) <= 1)
    average[mouth] = 12.0
    rng = np.random.default_rng(7)
    wrapped = np.angle(np.exp(1j * (phase + rng.normal(0, 0.03, phase.shape)))).astype(np.float32)
    return phase, wrapped, ~mouth, average.astype(np.float32), lips


def test_the_lips_are_filled_piece_by_piece_with_their_true_orders():
    """The shading steps cut the lips into slivers and a component without order of their own; the pieces
    between the face, the slivers and the mouth line all get the face's order (measured: all of the usable
    lip pixels; the old all-or-nothing hole filling kept 54 %: not the hole that touched the lip component)."""
    phase, wrapped, valid, average, lips = _lips_scene()
    ws, reg = _unwrapped(wrapped, valid, average)
    target = int(reg.lab_pad[10 + 1, 10 + 1])
    labels = reg.lab_pad[1:-1, 1:-1]
    assert target > 0 and len(set(np.unique(labels[lips])) - {0, target}) >= 1  # an unanchored lip component
    k = np.rint((phase - wrapped - 2 * np.pi * reg.ord_pad[1:-1, 1:-1]) / (2 * np.pi))
    k_target = int(np.median(k[labels == target]))
    n, comp, order = _fill(ws, reg, average, target)
    filled = comp == target
    usable = lips & valid
    assert n > 0 and (filled & usable).sum() >= 0.95 * usable.sum()
    err = wrapped + 2 * np.pi * (order + k_target) - phase
    assert np.abs(err[filled]).max() < np.pi


def test_a_refused_component_is_never_filled_and_blocks_its_hole():
    """The lips' own component, its fringe order refused (a cross contradicted it): it stays out, whatever
    its size, and the pieces that touch it are not filled either (a hole touching a component without order)."""
    phase, wrapped, valid, average, lips = _lips_scene()
    ws, reg = _unwrapped(wrapped, valid, average)
    target = int(reg.lab_pad[10 + 1, 10 + 1])
    labels = reg.lab_pad[1:-1, 1:-1]
    lip = [c for c in np.unique(labels[lips]) if c not in (0, target)]
    anchored = np.zeros(reg.n_components + 1, bool)
    anchored[target] = True
    refused = np.zeros_like(anchored)
    refused[lip] = True
    comp, order = reg.lab_pad.copy(), reg.ord_pad.copy()
    fill_holes(ws.phi_pad, _pad(average, np.float32), ws.qbin_pad, ws.valid_pad, ws.kr_pad, ws.kd_pad,
               ws.near_pad, comp, order, anchored, 1, refused=refused)
    comp = comp[1:-1, 1:-1]
    was = np.isin(labels, lip)
    assert was.any() and not (comp[was] == target).any()
    _, plain, _ = _fill(ws, reg, average, target)
    assert (plain[was] == target).any()  # (not refused, it is filled)


def test_a_piece_beside_nothing_is_left_out_though_its_links_agree():
    """The jaw line over the neck at the silhouette: a brighter patch one whole fringe off (invisible in
    the wrapped phase) reaches the background. Every link from the face gives it the same wrong order, so
    only the rule that a piece beside nothing can't be vouched for keeps it out; an eye (a darker disc)
    in the same face is filled."""
    x = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    y = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    phase = 0.26 * x + 0.002 * (y - 60) ** 2 + 1.0
    background = x >= 200
    neck = (y >= 70) & (y < 90) & (x >= 150) & ~background
    eye = np.hypot(x - 60, y - 40) <= 12
    phase = np.where(neck, phase + 2 * np.pi, phase)
    average = np.where(background, 0.0, np.where(neck, 90.0, np.where(eye, 35.0, 60.0))).astype(np.float32)
    rng = np.random.default_rng(8)
    wrapped = np.angle(np.exp(1j * (phase + rng.normal(0, 0.03, phase.shape)))).astype(np.float32)
    ws, reg = _unwrapped(wrapped, ~background, average)
    target = int(reg.lab_pad[10 + 1, 10 + 1])
    labels = reg.lab_pad[1:-1, 1:-1]
    assert not (labels[neck] == target).any() and (labels[eye] != target).sum() > 100
    k = np.rint((phase - wrapped - 2 * np.pi * reg.ord_pad[1:-1, 1:-1]) / (2 * np.pi))
    k_target = int(np.median(k[labels == target]))
    n, comp, order = _fill(ws, reg, average, target)
    filled = comp == target
    assert filled[eye].all() and not (filled & neck).any()
    err = wrapped + 2 * np.pi * (order + k_target) - phase
    assert np.abs(err[filled]).max() < np.pi


def test_fill_holes_checks_its_arrays():
    phase, wrapped, valid, average, lips = _lips_scene()
    ws, reg = _unwrapped(wrapped, valid, average)
    with pytest.raises(DecodeError, match="kd_pad"):
        fill_holes(ws.phi_pad, _pad(average, np.float32), ws.qbin_pad, ws.valid_pad, ws.kr_pad, ws.kd_pad[1:],
                   ws.near_pad, reg.lab_pad, reg.ord_pad, np.ones(reg.n_components + 1, bool), 1)
    with pytest.raises(DecodeError, match="min_links"):
        fill_holes(ws.phi_pad, _pad(average, np.float32), ws.qbin_pad, ws.valid_pad, ws.kr_pad, ws.kd_pad,
                   ws.near_pad, reg.lab_pad, reg.ord_pad, np.ones(reg.n_components + 1, bool), 1, min_links=0)
    with pytest.raises(DecodeError, match="between_links"):
        fill_holes(ws.phi_pad, _pad(average, np.float32), ws.qbin_pad, ws.valid_pad, ws.kr_pad, ws.kd_pad,
                   ws.near_pad, reg.lab_pad, reg.ord_pad, np.ones(reg.n_components + 1, bool), 1, between_links=0)


def _crease_scene(reach_background):
    """A darker disc (an albedo edge all round: a hole of its own) with a crease across its middle: a
    3-row band whose phase zigzags by +-1.2 rad, usable but too steep to be reliable. Enclosed by the
    disc, or running on to the silhouette."""
    x = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    y = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    phase = 0.26 * x + 0.002 * (y - 60) ** 2 + 1.0
    background = x >= 200
    disc = np.hypot(x - 110, y - 60) <= 25
    crease = (np.abs(y - 60) <= 1) & ((x >= 102) & ~background if reach_background else (np.abs(x - 110) <= 8))
    phase = phase + np.where(crease, 1.2 * ((x.astype(int) % 2) * 2 - 1), 0.0)
    average = np.where(background, 0.0, np.where(disc, 35.0, 60.0)).astype(np.float32)
    rng = np.random.default_rng(9)
    wrapped = np.angle(np.exp(1j * (phase + rng.normal(0, 0.03, phase.shape)))).astype(np.float32)
    return phase, wrapped, ~background, average, disc, crease


@pytest.mark.parametrize("reach_background", [False, True])
def test_a_piece_beside_a_steep_crease_is_filled_only_when_the_crease_is_an_island(reach_background):
    """The line of the lips: a piece beside usable but unreliable pixels is filled when their blob lies
    inside the hole and the component (measured: 97.8 % of the disc, the rest near the crease); a crease
    that runs on to the silhouette may lead to another surface, so the pieces beside it stay out."""
    phase, wrapped, valid, average, disc, crease = _crease_scene(reach_background)
    ws, reg = _unwrapped(wrapped, valid, average)
    assert (ws.qbin_pad[1:-1, 1:-1][crease] == 255).mean() > 0.99
    target = int(reg.lab_pad[10 + 1, 10 + 1])
    labels = reg.lab_pad[1:-1, 1:-1]
    assert target > 0 and not (labels[disc] == target).any()
    k = np.rint((phase - wrapped - 2 * np.pi * reg.ord_pad[1:-1, 1:-1]) / (2 * np.pi))
    k_target = int(np.median(k[labels == target]))
    n, comp, order = _fill(ws, reg, average, target)
    filled = comp == target
    if reach_background:
        assert not (filled & disc).any()
    else:
        assert (filled & disc & ~crease).sum() >= 0.95 * (disc & ~crease).sum()
        assert not (filled & crease).any()
    err = wrapped + 2 * np.pi * (order + k_target) - phase
    assert np.abs(err[filled]).max() < np.pi


def test_a_hole_between_two_anchored_components_is_filled_in_one_frame_with_their_offsets():
    """A darker disc on the albedo edge between two components (say the face and a cheek anchored behind
    the nose's shadow): with the components' fringe-order offsets the hole is filled from both sides with
    the true orders; without them it touches two components and is left alone. (min_dn -1: the band
    along the albedo edge reaches the image border, which is no silhouette here.)"""
    x = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    y = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    phase = 0.26 * x + 0.002 * (y - 60) ** 2 + 1.0
    disc = np.hypot(x - 120, y - 60) <= 20
    average = np.where(disc, 35.0, np.where(x < 120, 60.0, 80.0)).astype(np.float32)
    rng = np.random.default_rng(10)
    wrapped = np.angle(np.exp(1j * (phase + rng.normal(0, 0.03, phase.shape)))).astype(np.float32)
    ws, reg = _unwrapped(wrapped, np.ones((H, W), bool), average)
    labels = reg.lab_pad[1:-1, 1:-1]
    left, right = int(labels[60, 10]), int(labels[60, 230])
    assert left > 0 and right > 0 and left != right and not np.isin(labels[disc], [left, right]).any()
    k = np.rint((phase - wrapped - 2 * np.pi * reg.ord_pad[1:-1, 1:-1]) / (2 * np.pi))
    offsets = np.zeros(reg.n_components + 1, np.int64)
    for c in (left, right):
        offsets[c] = int(np.median(k[labels == c]))
    assert offsets[left] != offsets[right]
    anchored = np.zeros(reg.n_components + 1, bool)
    anchored[[left, right]] = True
    for given in (None, offsets):
        comp, order = reg.lab_pad.copy(), reg.ord_pad.copy()
        n = fill_holes(ws.phi_pad, _pad(average, np.float32), ws.qbin_pad, ws.valid_pad, ws.kr_pad, ws.kd_pad,
                       ws.near_pad, comp, order, anchored, 1, min_dn=-1.0, offsets=given)
        comp, order = comp[1:-1, 1:-1], order[1:-1, 1:-1]
        filled = np.isin(comp, [left, right]) & ~np.isin(labels, [left, right])
        if given is None:
            assert n == 0 and not filled.any()
        else:
            assert n == filled.sum() and filled[disc].all()
            err = wrapped + 2 * np.pi * (order + offsets[comp]) - phase
            assert np.abs(err[filled]).max() < np.pi
    with pytest.raises(DecodeError, match="offsets"):
        fill_holes(ws.phi_pad, _pad(average, np.float32), ws.qbin_pad, ws.valid_pad, ws.kr_pad, ws.kd_pad,
                   ws.near_pad, reg.lab_pad.copy(), reg.ord_pad.copy(), anchored, 1, offsets=offsets[1:])


@pytest.mark.parametrize("opening, filled_expected", [(31, True), (20, False)])
def test_a_piece_beside_the_silhouette_is_filled_when_joined_along_more_than_it_meets_nothing(opening,
                                                                                             filled_expected):
    """The band the unwrapping leaves along a silhouette (here: a 31 x 10 patch of the surface taken out
    of the component, touching the background along 31 rows, walled off by a line of unusable pixels but
    for an opening). Joined to the component by reliable edges (no jump, ordering or shading step) along
    all 31 rows, more than its 31 edges to nothing and at least ``dark_links`` (16), it is filled with its
    true orders; through a 20-pixel opening (more links than ``dark_links``, fewer than its edges to
    nothing) it might be another surface that reaches round the silhouette, and is left out."""
    x = np.arange(W, dtype=np.float64)[None, :].repeat(H, 0)
    y = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    phase = 0.26 * x + 0.002 * (y - 60) ** 2 + 1.0
    background = x >= 200
    patch = (y >= 40) & (y <= 70) & (x >= 190) & ~background
    wall = ((y >= 39) & (y <= 71) & (x == 189)) | (((y == 39) | (y == 71)) & (x >= 189) & ~background)
    wall &= ~((x == 189) & (y >= 40) & (y < 40 + opening))
    average = np.where(background, 0.0, 60.0).astype(np.float32)
    rng = np.random.default_rng(11)
    wrapped = np.angle(np.exp(1j * (phase + rng.normal(0, 0.03, phase.shape)))).astype(np.float32)
    ws, reg = _unwrapped(wrapped, ~background & ~wall, average)
    target = int(reg.lab_pad[10 + 1, 10 + 1])
    labels = reg.lab_pad[1:-1, 1:-1]
    k = np.rint((phase - wrapped - 2 * np.pi * reg.ord_pad[1:-1, 1:-1]) / (2 * np.pi))
    k_target = int(np.median(k[labels == target]))
    labels[patch] = 0  # (a view: the pixels the unwrapping left out along the silhouette)
    assert target > 0 and (labels[~patch & ~background & ~wall] == target).mean() > 0.97
    n, comp, order = _fill(ws, reg, average, target)
    filled = (comp == target) & (labels == 0)
    if filled_expected:
        assert filled[patch].mean() > 0.99
    else:
        assert not (filled & patch).any()
    err = wrapped + 2 * np.pi * (order + k_target) - phase
    assert np.abs(err[comp == target]).max() < np.pi
