"""``rig bench batch``: its command line and the recordings it cuts (its figures come from a run, not a test)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from rig.batch.bench import split_recording
from rig.cli.batch import add_bench_parser as add_parser
from rig.cli.batch import bench_command
from rig.cli import main


def test_add_parser_makes_the_batch_subcommand():
    parser = argparse.ArgumentParser(prog="rig bench")
    add_parser(parser.add_subparsers(dest="what", required=True))
    args = parser.parse_args(["batch", "--recordings", "6", "--sets", "10", "--no-replay"])
    assert (args.recordings, args.sets, args.no_replay, args.func) == (6, 10, True, bench_command)


def test_too_small_a_benchmark_is_refused(capsys):
    assert main(["bench", "batch", "--recordings", "1"]) == 2
    assert "--recordings, --sets: expected at least 2 each, got 1, 6" in capsys.readouterr().err


def test_a_recording_is_cut_into_recordings_of_whole_sets(tmp_path):
    from rig.devices import Frame
    from rig.patterns import PatternSpec
    from rig.record import Recorder, Recording
    from rig.sim.calibration import simulated_calibration

    rng = np.random.default_rng(5)
    images = rng.integers(0, 256, (15, 480, 640), dtype=np.uint8)
    settings = {"source": "simulated", "subject": {"kind": "smile"}, "camera_settings": {"exposure_us": 8000.0}}
    with Recorder(tmp_path / "whole.h5", simulated_calibration(), PatternSpec(), settings, flush_every=3) as rec:
        for t in range(15):
            rec.write(Frame(images[t], 100 + t, 0.00833 * t, 8000.0, t % 3))
    parts = split_recording(tmp_path / "whole.h5", tmp_path, 2, prefix="part")
    assert [p.name for p in parts] == ["part_00.h5", "part_01.h5"]
    rows = []
    for p in parts:
        with Recording.open(p) as r:
            assert r.complete and r.settings == settings and r.spec == PatternSpec()
            rows.append(r.trigger_indices.tolist())
            np.testing.assert_array_equal(r.frames[()], images[r.trigger_indices - 100])
            np.testing.assert_allclose(r.timestamps, 0.00833 * (r.trigger_indices - 100))
    assert rows == [list(range(100, 106)), list(range(106, 115))]  # 5 sets: 2 and 3
    with pytest.raises(ValueError, match=r"n_parts: expected 1..5 \(the recording's sets\), got 6"):
        split_recording(tmp_path / "whole.h5", tmp_path / "x", 6)
