"""The temporal fringe-order tracker (rig.decode.temporal) against the simulated rig's ground truth.

A ball of 30 mm radius in front of a wall, patterns without a marker. The declared depth range
(767-803 mm, less than one fringe: the rig's fringe is about 43 mm of depth at 800 mm) holds the
ball in the first set only; the ball then comes 5 mm nearer per set, 115 mm (about 2.7 fringes)
over 24 sets, and drifts sideways. The wall, 107 mm behind the range, is never in it (a second
sequence; the first has the ball alone).
"""

import math

import numpy as np
import pytest

from rig.decode import DecodeError, Decoder
from rig.decode.temporal import SequenceDecoder
from rig.patterns import PatternSpec, fringe_patterns
from rig.sim.render import Renderer
from rig.sim.scenes import MeshScene, merge_meshes, plane_scene, sphere_mesh

RANGE = (767.0, 803.0)  # camera z, mm: the ball at the first set (770-800 mm), 0.8 fringe deep
STEP = (0.8, 0.0, -5.0)  # mm per set: sideways and towards the camera
N_SETS = 24
WALL = 910.0  # mm: its phase falls outside the range's (a wall some fringes behind can alias into it)
SET_RATE = 40.0  # sets per second


@pytest.fixture(scope="module")
def no_marker():
    return PatternSpec(marker=None)


def _render(calibration, spec, with_wall: bool):
    """The sets of the sequence, rendered with noise (the ball moves during each set)."""
    ball = sphere_mesh(center=(-20.0, 0.0, 800.0), radius=30.0, resolution_mm=2.0)
    meshes = [ball, plane_scene(distance=WALL).mesh_at(0.0)] if with_wall else [ball]
    mesh = merge_meshes(*meshes)
    n_ball = len(ball.vertices)
    step = np.asarray(STEP)

    def motion(t):
        d = np.zeros((len(mesh.vertices), 3))
        d[:n_ball] = step * t * SET_RATE
        return d

    scene = MeshScene(mesh, deformation=motion)
    renderer = Renderer(calibration)
    patterns = fringe_patterns(spec)
    return [renderer.render_set(scene, patterns, (n + np.array([-0.05, 0.0, 0.05])) / SET_RATE, rng=n)
            for n in range(N_SETS)]


@pytest.fixture(scope="module")
def rendered(calibration, no_marker):
    """The ball alone."""
    return _render(calibration, no_marker, with_wall=False)


@pytest.fixture(scope="module")
def rendered_wall(calibration, no_marker):
    """The ball in front of the wall."""
    return _render(calibration, no_marker, with_wall=True)


def _true_phase(r, spec):
    return 2 * np.pi * r.truth.projector_uv[..., 0].astype(np.float64) / spec.pitch


def _ball(r):
    return r.truth.lit & (r.truth.xyz[..., 2] < WALL - 5)


def _run(decoder, rendered):
    seq = SequenceDecoder(decoder)
    out = []
    for r in rendered:
        out.append((seq.decode(r.images), seq.last_report))
    return out


def _unwrapped(calibration, spec):
    return Decoder(calibration, spec, absolute_phase="geometric-unwrapped", depth_range=RANGE)


@pytest.fixture(scope="module")
def decoder(calibration, no_marker):
    """The decoder of the first set (a SequenceDecoder keeps its state apart from it)."""
    return _unwrapped(calibration, no_marker)


@pytest.fixture(scope="module")
def tracked(decoder, rendered):
    return _run(decoder, rendered)


def _wrong_orders(scan, r, spec) -> tuple[int, int]:
    """(points with a wrong fringe order, points where the camera sees no lit surface): a wrong
    order is 2 pi off, more than pi; the second kind are mixed pixels at the silhouette, whose
    truth (of the middle exposure) is background. Also checks that the phase is right, not only
    its order: 99.9 % of the points within 0.5 rad of the truth."""
    m = scan.mask & r.truth.lit
    error = np.abs(scan.absolute_phase[m] - _true_phase(r, spec)[m])
    if error.size:
        assert np.percentile(error, 99.9) < 0.5
    return int(np.sum(~(error < np.pi))), int((scan.mask & ~r.truth.lit).sum())


def test_the_scene_leaves_the_range_by_more_than_two_fringes(decoder, no_marker, rendered):
    """The premise: the last set's ball is 2.7 fringes nearer, so the range alone decodes none of it right."""
    first, last = rendered[0], rendered[-1]
    travel = (_true_phase(first, no_marker) - _true_phase(last, no_marker))[_ball(first) & _ball(last)]
    assert np.median(travel) / (2 * np.pi) > 2.0
    fixed = decoder.decode(last.images)
    right = fixed.mask & _ball(last) & (np.abs(fixed.absolute_phase - _true_phase(last, no_marker)) < 1.0)
    assert right.sum() < 0.05 * _ball(last).sum()


def test_no_wrong_fringe_order_over_the_sequence(no_marker, rendered, tracked):
    wrong = []
    for n, (r, (scan, report)) in enumerate(zip(rendered, tracked)):
        assert report.source == ("depth range" if n == 0 else "tracked"), n
        n_wrong, n_unlit = _wrong_orders(scan, r, no_marker)
        wrong.append(n_wrong)
        assert n_unlit <= 10, (n, n_unlit)
        ball = _ball(r)
        assert (scan.mask & ball).sum() >= 0.95 * ball.sum(), (n, (scan.mask & ball).sum() / ball.sum())
    assert wrong == [0] * N_SETS


def test_the_tracked_points_are_the_surface(rendered, tracked):
    for n in (1, N_SETS // 2, N_SETS - 1):
        scan, r = tracked[n][0], rendered[n]
        m = scan.mask & r.truth.lit
        distance = np.linalg.norm(scan.xyz[m] - r.truth.xyz[m], axis=1)
        assert np.sqrt(np.mean(distance ** 2)) < 0.3, n  # mm; the ball moves 0.5 mm during a set


@pytest.mark.slow  # a second sequence of 24 sets to render
def test_the_wall_outside_the_range_is_refused_not_guessed(decoder, no_marker, rendered_wall):
    """The wall has no prediction and lies outside the range: it is left out in every set, also in
    the gaps beside the ball (where the ball's depth would give it the ball's fringe order). What
    the unwrapping joins to the ball at its silhouette (mixed pixels, a few per set) goes with it."""
    for n, (scan, report) in enumerate(_run(decoder, rendered_wall)):
        r = rendered_wall[n]
        ball = _ball(r)
        error = scan.absolute_phase[scan.mask & ball] - _true_phase(r, no_marker)[scan.mask & ball]
        assert np.all(np.abs(error) < np.pi), n
        assert (scan.mask & ball).sum() >= 0.9 * ball.sum(), n
        assert (scan.mask & ~ball).sum() <= 10, (n, (scan.mask & ~ball).sum())
        assert report.n_refused >= 1, n


def test_a_jump_of_half_a_fringe_is_not_decided_wrong(decoder, no_marker, rendered):
    """Sets 0 and 4 in a row: the ball jumps by 20 mm, about half a fringe; whatever the tracker
    decides must be right (it may refuse)."""
    seq = SequenceDecoder(decoder)
    seq.decode(rendered[0].images)
    scan = seq.decode(rendered[4].images)
    assert _wrong_orders(scan, rendered[4], no_marker)[0] == 0


def test_reset_starts_again_from_the_range(decoder, rendered):
    seq = SequenceDecoder(decoder)
    seq.decode(rendered[0].images)
    assert seq.tracking
    seq.reset()
    assert not seq.tracking
    scan = seq.decode(rendered[0].images)
    assert seq.last_report.source == "depth range" and seq.last_report.index == 0 and scan.status.ok


def test_sets_without_points_keep_the_state_until_max_missed(decoder, no_marker, rendered):
    """Dark sets (the projector off) give no points and leave the prediction as it was; after
    max_missed of them in a row the tracker starts over from the range."""
    seq = SequenceDecoder(decoder, max_missed=2)
    seq.decode(rendered[0].images)
    dark = np.zeros_like(rendered[1].images)
    assert not seq.decode(dark).status.ok
    assert seq.tracking
    scan = seq.decode(rendered[1].images)  # tracked from set 0 across the dark set
    assert seq.last_report.source == "tracked" and _wrong_orders(scan, rendered[1], no_marker)[0] == 0
    assert scan.mask.sum() > 5000
    seq.decode(dark)
    seq.decode(dark)
    assert not seq.tracking


def test_other_shifts_are_decoded_with_their_own_copy(calibration, decoder, no_marker, rendered):
    """The same images given with their shifts in another order: decoded as a decoder built for
    those shifts decodes them."""
    order = [2, 0, 1]
    shifts = np.asarray(no_marker.shifts)[order]
    images = rendered[0].images[order]
    seq = SequenceDecoder(decoder)
    got = seq.decode(images, shifts=shifts)
    reordered = no_marker.model_copy(update={"shifts": tuple(float(v) for v in shifts)})
    expected = _unwrapped(calibration, reordered).decode(images)
    assert got.status.ok and got.mask.sum() > 5000
    np.testing.assert_array_equal(got.mask, expected.mask)
    np.testing.assert_array_equal(got.absolute_phase[got.mask], expected.absolute_phase[expected.mask])


def test_bad_arguments_are_refused(calibration, decoder, no_marker, rendered):
    geometric = decoder
    with pytest.raises(DecodeError, match="decoder: expected a Decoder with absolute_phase 'geometric-unwrapped'"):
        SequenceDecoder(Decoder(calibration))
    with pytest.raises(DecodeError, match="got 'geometric'"):
        SequenceDecoder(Decoder(calibration, no_marker, absolute_phase="geometric", depth_range=RANGE))
    with pytest.raises(DecodeError, match="fill_tolerance"):
        SequenceDecoder(geometric, fill_tolerance=3.0)
    with pytest.raises(DecodeError, match="decoder: expected a Decoder, got str"):
        SequenceDecoder("decoder")
    with pytest.raises(DecodeError, match=r"margin: expected a value in \(0, pi/2\)"):
        SequenceDecoder(geometric, margin=2.0)
    with pytest.raises(DecodeError, match="tracked_share"):
        SequenceDecoder(geometric, tracked_share=0.4)
    with pytest.raises(DecodeError, match="min_tracked: expected an integer >= 1, got 0"):
        SequenceDecoder(geometric, min_tracked=0)
    seq = SequenceDecoder(geometric)
    with pytest.raises(DecodeError, match="shifts: expected at least 3 finite"):
        seq.decode(rendered[0].images, shifts=[0.0, math.nan, 1.0])
    with pytest.raises(DecodeError, match="images"):
        seq.decode(rendered[0].images[:2])
