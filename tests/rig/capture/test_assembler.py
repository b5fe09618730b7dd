"""SetAssembler: frames grouped into phase-shift sets by trigger index, never by arrival order.

Each test frame's image encodes its own trigger index, so a set holding a frame of
another cycle (or window) would show it.
"""

import math
import time

import numpy as np
import pytest

from rig.capture import AssemblerMode, CaptureStats, PhaseSet, SetAssembler
from rig.devices import Frame

SHIFTS3 = (-2 * math.pi / 3, 0.0, 2 * math.pi / 3)
SHIFTS4 = tuple(-k * math.pi / 2 for k in range(4))


def frame(t: int, pattern_index: int = -1, tag: int = 0) -> Frame:
    """A 2x5 image: the trigger index's 8 bytes, then a tag byte and padding."""
    image = np.zeros((2, 5), np.uint8)
    image.ravel()[:8] = np.frombuffer(np.int64(t).tobytes(), np.uint8)
    image.ravel()[8] = tag
    return Frame(image=image, trigger_index=t, timestamp=t / 120.0, exposure_us=8000.0, pattern_index=pattern_index)


def encoded_index(image: np.ndarray) -> int:
    return int(np.frombuffer(image.ravel()[:8].tobytes(), np.int64)[0])


def push_all(assembler: SetAssembler, frames) -> list[PhaseSet]:
    out = []
    for f in frames:
        out.extend(assembler.push(f))
    out.extend(assembler.finish())
    return out


def check_well_formed(sets, n, mode, window, shifts):
    """Every set: consecutive indices of one cycle/window, images of those frames, projection order."""
    for s in sets:
        if mode == "set":
            expected = list(range(s.index * n, s.index * n + n))
        else:
            expected = sorted(range(s.index - window + 1, s.index + 1), key=lambda i: i % n)
        assert s.trigger_indices.tolist() == expected
        assert [encoded_index(im) for im in s.images] == expected
        assert s.pattern_indices.tolist() == [i % n for i in expected]
        assert s.pattern_indices.tolist() == sorted(s.pattern_indices.tolist())
        np.testing.assert_array_equal(s.shifts, np.asarray(shifts)[s.pattern_indices])
        np.testing.assert_allclose(s.timestamps, np.array(expected) / 120.0)
        assert s.time == pytest.approx(np.mean(np.array(expected) / 120.0))
        assert not s.images.flags.writeable
    indices = [s.index for s in sets]
    assert indices == sorted(set(indices)), "sets come out once each, in increasing index"


def test_in_order_stream_gives_one_set_per_cycle():
    a = SetAssembler(3, SHIFTS3)
    sets = push_all(a, [frame(t, t % 3) for t in range(30)])
    assert [s.index for s in sets] == list(range(10))
    check_well_formed(sets, 3, "set", 3, SHIFTS3)
    assert a.stats == CaptureStats(frames=30, sets=10)


def test_a_set_is_emitted_by_the_frame_that_completes_it():
    a = SetAssembler(3, SHIFTS3)
    assert a.push(frame(0)) == [] and a.push(frame(1)) == []
    (s,) = a.push(frame(2))
    assert s.index == 0 and a.pending == 0


def _stream(rng, total, p_drop, p_dup, displacement):
    """Frames 0..total-1 with drops and duplicates, each arriving at index + U(0, displacement)."""
    items = []
    for t in range(total):
        if rng.random() < p_drop:
            continue
        items.append((t + rng.uniform(0, displacement), t, 0))
        if rng.random() < p_dup:
            items.append((t + rng.uniform(0, displacement), t, 1))
    items.sort()
    return [(t, tag) for _, t, tag in items]


def _expected_counts(arrivals):
    seen, high, ooo, dups = set(), -1, 0, 0
    for t, _ in arrivals:
        if t in seen:
            dups += 1
            continue
        ooo += t < high
        seen.add(t)
        high = max(high, t)
    return seen, high, ooo, dups


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("mode,n,window,shifts", [("set", 3, 3, SHIFTS3), ("set", 4, 4, SHIFTS4),
                                                  ("sliding", 3, 3, SHIFTS3), ("sliding", 4, 3, SHIFTS4)])
def test_drops_duplicates_and_reordering_are_counted_and_never_misgrouped(seed, mode, n, window, shifts):
    rng = np.random.default_rng(seed)
    max_pending = 4
    arrivals = _stream(rng, 600, p_drop=0.03, p_dup=0.03, displacement=max_pending)
    a = SetAssembler(n, shifts, mode, window=window, max_pending=max_pending)
    sets = push_all(a, [frame(t, t % n, tag) for t, tag in arrivals])
    check_well_formed(sets, n, mode, window, shifts)

    received, high, out_of_order, duplicated = _expected_counts(arrivals)
    if mode == "set":
        candidates = range((high + 1) // n)
        members = {g: range(g * n, g * n + n) for g in candidates}
    else:
        candidates = range(window - 1, high + 1)
        members = {g: range(g - window + 1, g + 1) for g in candidates}
    complete = [g for g in candidates if all(i in received for i in members[g])]
    assert [s.index for s in sets] == complete
    st = a.stats
    assert st.frames == len(received)
    assert st.duplicated == duplicated > 0
    assert st.out_of_order == out_of_order > 0
    assert st.dropped == (high + 1) - len(received) > 0
    assert st.late == 0
    assert st.incomplete_sets == len(candidates) - len(complete) > 0
    assert st.sets == len(sets)


def test_sliding_window_of_three_in_a_four_step_cycle_has_the_shifts_of_its_frames():
    a = SetAssembler(4, SHIFTS4, "sliding", window=3)
    sets = push_all(a, [frame(t, t % 4) for t in range(8)])
    assert [s.index for s in sets] == [2, 3, 4, 5, 6, 7]
    by_index = {s.index: s for s in sets}
    # frames 3, 4, 5 show patterns 3, 0, 1: projection order 4, 5, 3
    assert by_index[5].trigger_indices.tolist() == [4, 5, 3]
    np.testing.assert_allclose(by_index[5].shifts, [0.0, -math.pi / 2, -3 * math.pi / 2])


def test_sliding_mode_gives_a_set_for_every_frame_once_the_window_is_full():
    a = SetAssembler(3, SHIFTS3, "sliding")
    got = [[s.index for s in a.push(frame(t))] for t in range(6)]
    assert got == [[], [], [2], [3], [4], [5]]


def test_a_frame_later_than_the_reordering_window_is_counted_late_and_its_set_dropped():
    a = SetAssembler(3, SHIFTS3, max_pending=2)
    order = [0, 2, 3, 4, 1, 5, 6, 7, 8]  # frame 1 comes 3 indices late: given up at frame 3
    sets = push_all(a, [frame(t) for t in order])
    assert [s.index for s in sets] == [1, 2]
    st = a.stats
    assert (st.late, st.dropped, st.incomplete_sets, st.frames) == (1, 1, 1, 8)


def test_a_duplicate_keeps_the_first_frame():
    a = SetAssembler(3, SHIFTS3)
    sets = push_all(a, [frame(0, tag=1), frame(1, tag=1), frame(1, tag=2), frame(2, tag=1), frame(2, tag=3)])
    assert len(sets) == 1 and [im.ravel()[8] for im in sets[0].images] == [1, 1, 1]
    assert a.stats.duplicated == 2


def test_a_frame_whose_pattern_contradicts_its_trigger_index_is_discarded():
    a = SetAssembler(3, SHIFTS3)
    sets = push_all(a, [frame(0, 0), frame(1, 2), frame(2, 2), frame(3, 0), frame(4, 1), frame(5, 2)])
    assert [s.index for s in sets] == [1]
    assert a.stats.pattern_mismatch == 1 and a.stats.dropped == 1 and a.stats.incomplete_sets == 1


def test_a_long_gap_costs_no_loop_per_missing_set():
    a = SetAssembler(3, SHIFTS3)
    gap = 3_000_000_000
    t0 = time.perf_counter()
    sets = push_all(a, [frame(t) for t in (0, 1, 2, gap, gap + 1, gap + 2)])
    assert time.perf_counter() - t0 < 1.0
    assert [s.index for s in sets] == [0, gap // 3]
    assert a.stats.dropped == gap - 3
    assert a.stats.incomplete_sets == gap // 3 - 1


def test_first_index_none_starts_at_the_first_frame():
    a = SetAssembler(3, SHIFTS3, first_index=None)
    sets = push_all(a, [frame(t) for t in range(300, 309)])
    assert [s.index for s in sets] == [100, 101, 102]
    assert a.stats.dropped == 0
    b = SetAssembler(3, SHIFTS3, first_index=None)  # a replay that starts mid-set
    sets = push_all(b, [frame(t) for t in range(301, 309)])
    assert [s.index for s in sets] == [101, 102]
    assert b.stats.dropped == 0 and b.stats.incomplete_sets == 1


def test_frames_before_first_index_are_late():
    a = SetAssembler(3, SHIFTS3, first_index=3)
    sets = push_all(a, [frame(t) for t in range(0, 6)])
    assert [s.index for s in sets] == [1]
    assert a.stats.late == 3


def test_finish_gives_up_missing_frames_at_the_end():
    a = SetAssembler(3, SHIFTS3, max_pending=4)
    for t in (0, 1, 2, 3, 5):
        a.push(frame(t))
    assert a.stats.dropped == 0  # 4 may still come
    assert a.finish() == []
    assert a.stats.dropped == 1 and a.stats.incomplete_sets == 1


@pytest.mark.parametrize("kwargs,message", [
    (dict(n_patterns=2, shifts=(0, 1)), "n_patterns: expected an integer >= 3"),
    (dict(n_patterns=3, shifts=(0, 1)), "shifts: expected 3 finite phase shifts"),
    (dict(n_patterns=3, shifts=SHIFTS3, mode="window"), "mode: expected 'set' or 'sliding', got 'window'"),
    (dict(n_patterns=3, shifts=SHIFTS3, mode="sliding", window=4), "window: expected at most n_patterns"),
    (dict(n_patterns=4, shifts=SHIFTS4, mode="set", window=3), "window: 'set' mode takes whole cycles"),
    (dict(n_patterns=3, shifts=SHIFTS3, max_pending=0), "max_pending: expected an integer >= 1"),
])
def test_bad_parameters_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SetAssembler(**kwargs)


def test_bad_frames_are_refused():
    a = SetAssembler(3, SHIFTS3)
    with pytest.raises(TypeError, match="frame: expected a rig.devices.Frame"):
        a.push((np.zeros((2, 5), np.uint8), 0))
    a.push(frame(0))
    with pytest.raises(ValueError, match=r"frame.image: expected \(2, 5\) uint8 like the first frame, got \(3, 5\)"):
        a.push(Frame(np.zeros((3, 5), np.uint8), 1, 0.0, 8000.0))
    with pytest.raises(ValueError, match="frame.trigger_index: expected an integer >= 0, got -1"):
        a.push(Frame(np.zeros((2, 5), np.uint8), -1, 0.0, 8000.0))


def test_frames_for_sets_in_either_mode():
    from rig.capture import frames_for_sets

    # "set": each set takes its own cycle of three; "sliding": every frame after the first two ends a set
    assert frames_for_sets(4, 3, "set") == 12 and frames_for_sets(4, 3, "sliding") == 6
    assert frames_for_sets(None, 3, "set") is None
    assert frames_for_sets(4, 3, AssemblerMode.set) == 12 and frames_for_sets(4, 3, AssemblerMode.sliding) == 6


def test_the_mode_is_an_enum_named_by_its_string():
    assert SetAssembler(3, SHIFTS3, "sliding").mode is AssemblerMode.sliding
    assert SetAssembler(3, SHIFTS3).mode is AssemblerMode.set and AssemblerMode.set == "set"
    assert SetAssembler(3, SHIFTS3, AssemblerMode.sliding).mode is AssemblerMode.sliding
