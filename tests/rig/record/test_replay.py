"""Replay: a recording gives back the frames the camera delivered, so the scans are the live ones."""

import numpy as np
import pytest

from rig.capture import CaptureLoop, SetAssembler
from rig.decode import Decoder
from rig.devices import Frame
from rig.patterns import PatternSpec
from rig.record import Recorder, Recording
from rig.record.replay import replay_frames
from rig.sim.clock import SimulatedClock
from rig.sim.devices import SimulatedRig
from rig.sim.scenes import face_scene


def test_replay_of_a_live_capture_gives_the_live_scans(tmp_path):
    rig = SimulatedRig(face_scene(), rng=21)
    decoder = Decoder(rig.calibration, PatternSpec())
    path = tmp_path / "live.h5"
    live_scans = []
    with Recorder(path, rig.calibration, PatternSpec(), flush_every=4) as rec:
        with CaptureLoop(rig.projector, rig.camera) as loop:
            for step in loop.steps(9):
                rec.write(step.frame, step.host_time)
                live_scans.extend((s.index, decoder.decode(s.images)) for s in step.sets)
    assert [i for i, _ in live_scans] == [0, 1, 2]
    assembler = SetAssembler(3, PatternSpec().shifts)
    replayed = [(s.index, decoder.decode(s.images)) for f in replay_frames(path) for s in assembler.push(f)]
    assert [i for i, _ in replayed] == [0, 1, 2]
    for (_, a), (_, b) in zip(live_scans, replayed):
        assert a.status.ok and b.status.ok
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.texture, b.texture)
        np.testing.assert_array_equal(a.quality, b.quality)


@pytest.fixture
def recording(tmp_path):
    from rig.sim.calibration import simulated_calibration

    rng = np.random.default_rng(22)
    times = np.cumsum(rng.uniform(0.005, 0.02, 20))  # irregular frame times
    path = tmp_path / "rec.h5"
    images = rng.integers(0, 256, (20, 480, 640), dtype=np.uint8)
    with Recorder(path, simulated_calibration(), PatternSpec(), flush_every=7) as rec:
        for t in range(20):
            rec.write(Frame(images[t], t, float(times[t]), 8000.0, t % 3))
    return path, images, times


def test_as_fast_as_possible_gives_every_frame_unchanged(recording):
    path, images, times = recording
    frames = list(replay_frames(path))
    assert [f.trigger_index for f in frames] == list(range(20))
    for f in frames:
        np.testing.assert_array_equal(f.image, images[f.trigger_index])
        assert f.timestamp == times[f.trigger_index] and f.pattern_index == f.trigger_index % 3
        assert not f.image.flags.writeable


@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_realtime_replay_keeps_the_recorded_timing(recording, speed):
    path, _, times = recording
    clock = SimulatedClock(start=100.0)
    seen = []
    with Recording.open(path) as rec:
        for f in replay_frames(rec, realtime=True, clock=clock, start=3, speed=speed):
            seen.append((clock.now(), f.timestamp))
    got = np.array(seen)
    np.testing.assert_allclose(got[:, 0] - 100.0, (times[3:] - times[3]) / speed, atol=1e-9)
    np.testing.assert_array_equal(got[:, 1], times[3:])


def test_bad_replay_arguments_are_refused(recording):
    path, _, _ = recording
    with pytest.raises(ValueError, match="speed: expected a positive finite factor, got 0"):
        next(replay_frames(path, realtime=True, speed=0))
    with pytest.raises(TypeError, match="clock: expected a Clock"):
        next(replay_frames(path, realtime=True, clock=object()))
