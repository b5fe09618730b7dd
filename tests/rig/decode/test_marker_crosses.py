"""The further crosses of the marker anchor the surfaces the main cross misses (rig.decode.marker).

Turned 20 degrees towards the projector, the simulated head's chin casts no shadow on its neck, and
the jaw line cuts the neck off the face with a depth step the phase can't see: with the main cross
alone the neck is left out. The default pattern's crosses on the neck give it its own fringe
order. Known answers from the simulator: the true absolute phase ``2 pi u / pitch`` of the
projector column each pixel sees.
"""

import dataclasses

import numpy as np
import pytest

import rig.decode.decoder as decoder_module
from rig.decode import DecodeError, Decoder
from rig.decode.marker import VIA_CROSS, anchor_with_crosses, find_component_markers, marker_search
from rig.patterns import MarkerSpec, PatternSpec, fringe_patterns
from rig.sim.render import Renderer, RenderSettings
from rig.sim.scenes import face_scene, head_pose

TIMES = [0.0, 1 / 120, 2 / 120]
SINGLE = PatternSpec(marker=MarkerSpec(extra_centers=()))


def _capture(face, renderer, spec, rng, **pose):
    scene = face_scene(face=face, pose=head_pose(head_center=face.head_center, **pose))
    captured = renderer.render_set(scene, fringe_patterns(spec), TIMES, rng=rng)
    geometry = renderer.geometry(scene.mesh_at(TIMES[1]))
    seen = geometry.triangle >= 0
    neck = np.zeros(seen.shape, bool)
    neck[seen] = face.regions["neck"][face.faces[geometry.triangle[seen]]].mean(axis=1) > 0.5
    return captured, neck & captured.truth.lit


@pytest.fixture(scope="module")
def turned(face, renderer, spec):
    """Yaw +20: the default pattern (with the neck crosses) and the main cross alone, same noise."""
    return (_capture(face, renderer, spec, 2, yaw_deg=20), _capture(face, renderer, SINGLE, 2, yaw_deg=20))


def _wrong_orders(scan, truth, spec):
    true = 2 * np.pi * truth.projector_uv[..., 0] / spec.pitch
    m = scan.mask
    return int((np.abs(scan.absolute_phase[m] - true[m]) >= np.pi).sum())


def _arguments_of_anchor_with_crosses(monkeypatch, decoder, images):
    """The decoder's call of anchor_with_crosses on ``images`` (its arrays copied), and its result."""
    seen = {}

    def spy(*args, **kwargs):
        args = tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args)
        seen["call"] = (args, kwargs)
        seen["result"] = anchor_with_crosses(*args, **kwargs)
        return seen["result"]

    monkeypatch.setattr(decoder_module, "anchor_with_crosses", spy)
    decoder.decode(images)
    monkeypatch.undo()
    return seen["call"], seen["result"]


def test_each_further_cross_gets_its_own_epipolar_curve(calibration, spec):
    search = marker_search(calibration, spec, (400.0, 1600.0))
    # the crosses the camera can see, in the spec's order (the lattice's corners may lie off its view)
    kept = [c.center for c in search.extra]
    assert kept == [c for c in spec.marker.extra_centers if c in kept] and len(kept) >= 0.75 * len(spec.marker.extra_centers)
    for cross in search.extra:
        u, v = cross.center
        assert cross.marker_phase == pytest.approx(2 * np.pi * u / spec.pitch)
        # known answer: a point on the cross's projector ray, seen by the camera, lies on the curve
        ray = np.linalg.solve(calibration.projector_matrix, [u, v, 1.0])
        for z_proj in (600.0, 800.0, 1200.0):
            point = calibration.R.T @ (z_proj * ray / ray[2] - calibration.T.ravel())
            if not 400.0 <= point[2] <= 1600.0:
                continue
            # the projector's lens distortion bends the ray a little off the pinhole one: < 2 px at 800 mm
            pixel = calibration.project_to_camera(point[None, :])[0]
            if not (0 <= pixel[0] <= calibration.camera_size[0] - 1 and 0 <= pixel[1] <= calibration.camera_size[1] - 1):
                continue  # off the camera's view: the curve keeps what the camera sees
            assert np.hypot(*(cross.curve - pixel).T).min() < 3.0
        # the box of the cross: about 33 projector columns (~29 camera px) by 33 rows (~15 px) at 800 mm
        at_800 = np.argmin(np.abs(cross.curve_depth - 800.0))
        assert 11 < cross.half_extent[at_800, 0] < 18 and 5 < cross.half_extent[at_800, 1] < 10
    # a cross whose ray passes above the camera's view anchors nothing, and is no error
    above = PatternSpec.model_validate({"marker": {"extra_centers": [[456, 20]]}})
    assert marker_search(calibration, above, (400.0, 1600.0)).extra == ()
    with pytest.raises(DecodeError, match="min_component: expected a positive number of pixels, got 0"):
        marker_search(calibration, spec, (400.0, 1600.0), min_component=0)


def test_the_neck_cross_gives_the_neck_its_fringe_order(turned, decoder, spec):
    (captured, neck), _ = turned
    scan = decoder.decode(captured.images)
    s = scan.status
    assert s.ok and s.n_marker_anchored >= 1, s.warnings
    assert _wrong_orders(scan, captured.truth, spec) == 0
    assert s.n_components_dropped == 0, s.warnings
    # measured about 0.9 (0 without the neck crosses, below)
    assert (scan.mask & neck).sum() >= 0.85 * neck.sum()
    # and the whole: 0.78 of the lit pixels with the main cross alone
    assert (scan.mask & captured.truth.lit).sum() >= 0.92 * captured.truth.lit.sum()


def test_with_the_main_cross_alone_the_neck_is_left_out(turned, calibration, spec):
    _, (captured, neck) = turned
    scan = Decoder(calibration, SINGLE).decode(captured.images)
    assert scan.status.n_marker_anchored == 0 and scan.status.n_components_dropped >= 1
    assert not (scan.mask & neck).any()
    assert _wrong_orders(scan, captured.truth, spec) == 0


def test_a_set_without_the_further_crosses_is_not_anchored_by_them(turned, decoder, spec):
    """The default decoder looks for crosses the projector did not show: no false anchor, and (they are
    absent where the marker's fringe order puts them) the order is not trusted."""
    _, (captured, neck) = turned
    unverified = Decoder(decoder.calibration, spec, verify=False).decode(captured.images)
    assert unverified.status.marker_found and unverified.status.n_marker_anchored == 0
    assert not (unverified.mask & neck).any()
    assert _wrong_orders(unverified, captured.truth, spec) == 0
    scan = decoder.decode(captured.images)
    assert not scan.status.ok and not scan.mask.any()
    assert "the marker's fringe order is contradicted" in scan.status.warnings[-1]


def test_the_cross_found_on_the_neck_scores_clear_of_the_wrong_orders(monkeypatch, turned, decoder):
    """Known answer: the neck's true fringe offset from the simulator, against the one the cross gives."""
    (captured, neck), _ = turned
    (args, kwargs), result = _arguments_of_anchor_with_crosses(monkeypatch, decoder, captured.images)
    search, phase_to_depth, phi, mod, avg, valid, comp, order, n = args[:9]
    assert result.markers.components.size == 1
    c = int(result.markers.components[0])
    cross = result.markers.results[0]
    truth = captured.truth
    relative = phi[1:-1, 1:-1] + 2 * np.pi * order[1:-1, 1:-1]
    mine = (comp[1:-1, 1:-1] == c) & truth.lit
    assert (mine & neck).sum() > 0.9 * mine.sum()  # the component the cross anchors is the neck
    true_k = np.rint((2 * np.pi * truth.projector_uv[..., 0][mine] / search.pitch - relative[mine]) / (2 * np.pi))
    assert np.all(true_k == cross.fringe_offset)
    assert result.anchors.anchored[c] and result.anchors.offsets[c] == cross.fringe_offset
    assert result.anchors.via[c] == VIA_CROSS
    # measured on 34 poses: right hypotheses 0.96-1.10, wrong ones -0.10-0.32
    assert cross.score > 0.9 and not cross.runner_up_score > 0.4
    # searched alone, the same component gives the same answer; the main cross's component has no
    # further cross to give
    alone = find_component_markers(search, phase_to_depth, phi, mod, avg, comp, order, np.arange(n + 1, dtype=np.int32),
                                   np.zeros(n + 1, np.int32), valid, [c], 1.0)
    assert alone.components.tolist() == [c] and alone.offsets.tolist() == [cross.fringe_offset]
    with pytest.raises(DecodeError, match="gamma: expected the positive projector gamma"):
        find_component_markers(search, phase_to_depth, phi, mod, avg, comp, order, np.arange(n + 1, dtype=np.int32),
                               np.zeros(n + 1, np.int32), valid, [c], 0.0)


def test_a_cross_must_agree_with_the_links_or_neither_is_trusted(monkeypatch, face, renderer, calibration, spec):
    """Frontal: the chin's shadow links the neck to the face. With ``check_anchored`` the neck's cross
    confirms that link; a link that says another order (tampered with here) leaves the neck out."""
    captured, neck = _capture(face, renderer, spec, 1)
    decoder = Decoder(calibration, spec)
    decoder.marker = dataclasses.replace(decoder.marker, check_anchored=True)
    (args, kwargs), result = _arguments_of_anchor_with_crosses(monkeypatch, decoder, captured.images)
    anchors = args[9]
    assert result.n_confirmed >= 1 and result.n_conflicts == 0 and result.n_marker_anchored == 0
    confirmed = [int(c) for c in result.markers.components]
    assert all(anchors.anchored[c] for c in confirmed)
    c = confirmed[0]
    wrong = anchors._replace(offsets=anchors.offsets + np.where(np.arange(anchors.offsets.size) == c, 1, 0)
                             .astype(anchors.offsets.dtype))
    tampered = anchor_with_crosses(*args[:9], wrong, *args[10:], **kwargs)
    assert tampered.n_conflicts == 1 and tampered.n_confirmed == len(confirmed) - 1
    assert not tampered.anchors.anchored[c]
    # without the check (the default), the links are taken as they are
    plain = anchor_with_crosses(dataclasses.replace(args[0], check_anchored=False), *args[1:9], wrong, *args[10:],
                                **kwargs)
    assert plain.n_conflicts == 0 and plain.anchors.anchored[c] and plain.markers.n_searched == 0


def test_the_neck_cross_is_found_under_a_projector_gamma(face, calibration, spec):
    """Gamma 2.5, not calibrated: the further crosses are judged with the gamma the main cross was
    found with."""
    renderer = Renderer(calibration, RenderSettings(projector_gamma=2.5))
    captured, neck = _capture(face, renderer, spec, 3, yaw_deg=20)
    scan = Decoder(calibration, spec).decode(captured.images)
    assert scan.status.n_marker_anchored >= 1, scan.status.warnings
    assert _wrong_orders(scan, captured.truth, spec) == 0
    assert (scan.mask & neck).sum() >= 0.8 * neck.sum()


def test_the_status_counts_the_components_the_crosses_anchor(turned, decoder):
    (captured, _), _ = turned
    scan = decoder.decode(captured.images)
    n = scan.status.n_marker_anchored
    assert n >= 1 and f"its further crosses anchor {n} more components" in scan.summary()
    assert type(scan.status).from_json(scan.status.to_json()).n_marker_anchored == n


@pytest.mark.slow
def test_random_head_poses_get_the_neck_and_no_wrong_order_from_the_crosses(monkeypatch, face, renderer, decoder,
                                                                            spec):
    """12 random poses (yaw -30..30, pitch -12..12, roll -10..10, 700..950 mm): the neck covered at every
    pose, by its shadow link or its own cross, and every pixel of the components the crosses anchor
    at the right fringe order against the truth. (Two of these poses have one pixel with a wrong
    order on the neck linked by its shadow, with the main cross alone as well: not the crosses' doing.)"""
    rng = np.random.default_rng(2026)
    n_by_cross = 0
    for i in range(12):
        pose = dict(yaw_deg=rng.uniform(-30, 30), pitch_deg=rng.uniform(-12, 12), roll_deg=rng.uniform(-10, 10),
                    distance_mm=rng.uniform(700, 950))
        captured, neck = _capture(face, renderer, spec, 300 + i, **pose)
        (args, _), result = _arguments_of_anchor_with_crosses(monkeypatch, decoder, captured.images)
        scan = decoder.decode(captured.images)
        assert scan.status.ok, (pose, scan.status.warnings)
        assert (scan.mask & neck).sum() >= 0.8 * neck.sum(), (pose, scan.status.warnings)
        by_cross = result.anchors.anchored & ~args[9].anchored
        pixels = by_cross[np.maximum(args[6][1:-1, 1:-1], 0)] & scan.mask
        true = 2 * np.pi * captured.truth.projector_uv[..., 0] / spec.pitch
        assert not (np.abs(scan.absolute_phase[pixels] - true[pixels]) >= np.pi).any(), pose
        assert pixels.any() == (scan.status.n_marker_anchored > 0)
        n_by_cross += pixels.any()
    assert n_by_cross >= 3  # measured 5 of the 12: the chin shadows the neck at the others
