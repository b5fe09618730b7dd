"""The fringe orders checked against the marker's crosses (rig.decode.verify), on a random ICT head.

The case is case 297 of the robustness bench's seed 1 (rig 29: projector right of the camera,
baseline 266 mm, working distance 747 mm), rendered with integrating pixels and decoded with the
rig's true calibration. Unverified, the unwrapping joins the neck to the face across a depth step of
whole fringes and emits it 9 000 px strong with wrong orders (the neck link of issue 15). Needs the
ICT-FaceKit head model: skipped, with the reason, when FACETRACK_DATA does not hold it.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from rig.bench_robustness import BenchError, _seed, heads_path_from, render_case, score_scan
from rig.decode import Decoder
from rig.decode.marker import VIA_CROSS
from rig.decode.verify import ABSENT_SCORE, cross_evidence, cross_lookup
from rig.patterns import fringe_patterns
from rig.sim.heads import REGIONS

NECK = REGIONS.index("neck")


@pytest.fixture(scope="module")
def case():
    try:
        heads = heads_path_from(None)
    except BenchError as exc:
        pytest.skip(str(exc))
    from rig.sim.area import AreaRenderer
    from rig.sim.heads import HeadModel
    from rig.sim.rigs import random_rig

    rig = random_rig(np.random.default_rng(_seed(1, 29)))
    area = AreaRenderer(rig.calibration, rig.settings, 3)
    drawn = render_case(HeadModel(heads), rig, area, fringe_patterns(rig.spec), 1, 29, 297)
    return rig, drawn.rendered.images, drawn.truth


def _decode(case, **kwargs):
    rig, images, truth = case
    scan = Decoder(rig.calibration, rig.spec, **kwargs).decode(images)
    return scan, score_scan(scan.xyz, scan.absolute_phase, scan.mask, truth)


def test_the_neck_joined_across_whole_fringes_is_not_emitted(case):
    before, wrong_before = _decode(case, verify=False)
    assert wrong_before.wrong_by_region.get("neck", 0) > 2000  # the case shows the neck link
    scan, score = _decode(case)
    assert scan.status.ok
    assert score.wrong_order_pixels == 0, score.wrong_by_region
    assert score.face_coverage >= wrong_before.face_coverage - 0.01  # the face stays
    assert scan.status.n_contradicted >= 1 and scan.status.pixels_contradicted > 0


def test_a_contradicted_part_comes_out_nan_with_a_warning_naming_it(case):
    before, _ = _decode(case, verify=False)
    scan, _ = _decode(case)
    messages = [w for w in scan.status.warnings if "crosses of the marker are absent" in w]
    assert len(messages) == scan.status.n_contradicted
    found = re.search(r"the component of (\d+) px around pixel \((\d+), (\d+)\).* the (\d+) px off the confirmed "
                      r"part are left out", messages[0])
    assert found, messages
    size, x, y, left_out = map(int, found.groups())
    assert left_out == scan.status.pixels_contradicted and 0 < left_out < size
    assert before.mask[y, x]  # it names a place on the component, in camera pixels
    gone = before.mask & ~scan.mask
    assert gone.sum() >= 0.8 * left_out  # what was left out is NaN, not guessed
    assert np.isnan(scan.xyz[gone]).all() and np.isnan(scan.absolute_phase[gone]).all()


def test_with_no_stricter_unwrapping_a_lone_absent_cross_among_confirmed_ones_is_named_not_trusted(case):
    # Nothing parts the absent cross from the confirmed ones: they lie on one smooth surface, where a
    # cross can be hidden (motion, a crease) without a wrong order. The surface is kept, and named.
    rig, images, truth = case
    decoder = Decoder(rig.calibration, rig.spec)
    decoder._reunwrap = lambda mask, level: None
    scan = decoder.decode(images)
    assert scan.status.ok and scan.status.n_contradicted >= 1 and scan.status.pixels_contradicted == 0
    assert any(re.search(r"the component of \d+ px around pixel .* absent .* on one smooth surface with \d+ "
                         r"confirmed .*: kept", w) for w in scan.status.warnings), scan.status.warnings


def test_a_fringe_order_off_by_one_shows_no_cross_where_it_puts_them(case):
    # The physical check itself, on the components as the decoder anchored them: with their orders
    # the crosses are where the orders put them; a whole fringe off either way, none is, and some
    # footprints show no drop at all.
    rig, images, _ = case
    decoder = Decoder(rig.calibration, rig.spec)
    lookup = cross_lookup(decoder.marker, rig.calibration.projector_size)
    seen = {}
    verify = decoder._verify_anchors

    def spy(f, reg, anchors, gamma):
        for off in (-1, 0, 1):
            offsets = np.where(anchors.anchored, anchors.offsets + off, 0)
            seen[off] = cross_evidence(decoder.marker, decoder._table, f.phi_pad, f.mod_pad, f.avg_pad, reg.lab_pad,
                                       reg.ord_pad, offsets, anchors.anchored, gamma, lookup)
        return verify(f, reg, anchors, gamma)

    decoder._verify_anchors = spy
    assert decoder.decode(images).status.ok
    main = int(seen[0].confirmed.argmax())
    assert seen[0].confirmed[main] >= 3 and seen[0].absent[main] <= 1  # (the neck link's one)
    for off in (-1, 1):  # at most the neck's cross (its part is a fringe off the face's) comes back
        assert seen[off].confirmed[main] <= seen[0].absent[main]
        assert seen[off].absent[main] >= 3
        assert np.nanmedian(seen[off].score[main]) <= ABSENT_SCORE
        assert np.nanmedian(seen[0].score[main]) >= decoder.marker.min_score
    assert ABSENT_SCORE < decoder.marker.min_score


def test_a_further_cross_anchor_that_no_whole_cross_confirms_is_left_out(case):
    # A small component given an order "by a further cross" (here made up: the unwrapping's largest
    # unanchored component, offset like the marker's) on which the check sees no cross whole: uncertain.
    rig, images, _ = case
    decoder = Decoder(rig.calibration, rig.spec)
    verify = decoder._verify_anchors
    picked = {}

    def spy(f, reg, anchors, gamma):
        free = np.flatnonzero(~anchors.anchored[1:]) + 1
        c = int(free[np.argmax(reg.sizes[free])])
        anchored, via, offsets = anchors.anchored.copy(), anchors.via.copy(), anchors.offsets.copy()
        anchored[c], via[c], offsets[c] = True, VIA_CROSS, offsets[int(np.argmax(reg.sizes))]
        picked.update(c=c, size=int((reg.lab_pad == c).sum()), mask=(reg.lab_pad == c)[1:-1, 1:-1].copy())
        out = verify(f, reg, anchors._replace(anchored=anchored, via=via, offsets=offsets), gamma)
        picked["tested"] = int(np.isfinite(out.evidence.score[c]).sum())
        return out

    decoder._verify_anchors = spy
    scan = decoder.decode(images)
    assert scan.status.ok and picked["size"] > 50 and picked["tested"] == 0
    assert not scan.mask[picked["mask"]].any() and np.isnan(scan.xyz[picked["mask"]]).all()
    assert any(f"the component of {picked['size']} px" in w and "is not seen whole" in w
               for w in scan.status.warnings), scan.status.warnings
