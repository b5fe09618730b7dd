"""``rig record``, ``rig import`` and ``rig recording`` through their argparse parsers."""

import argparse
import json

import numpy as np
import pytest

from rig.record import Recording
from rig.record.bench import record_benchmark
from rig.cli.record import add_parser
from tests.data import data_path


def run(argv) -> int:
    parser = argparse.ArgumentParser(prog="rig")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(argv)
    return args.func(args)


def test_record_the_simulated_rig(tmp_path, capsys):
    out = tmp_path / "plane.h5"
    assert run(["record", "--out", str(out), "--seconds", "0.05", "--scene", "plane", "--flush-every", "4"]) == 0
    printed = capsys.readouterr().out
    with Recording.open(out) as r:
        # frames starting within 0.05 s at 120 Hz: trigger indices 0..6 (frame 6 starts at 0.049998 s)
        assert r.complete and r.n_frames == 7
        np.testing.assert_array_equal(r.trigger_indices, np.arange(7))
        np.testing.assert_allclose(np.diff(r.timestamps), 8333e-6, atol=1e-9)
        assert r.settings["command"] == "rig record" and r.settings["sequence"]["period_us"] == 8333
    assert "recorded 7 frames (2 sets, 0 dropped" in printed and str(out) in printed
    assert run(["recording", "info", str(out)]) == 0
    assert "7 frames of 640x480 uint8, complete" in capsys.readouterr().out


def test_record_refuses_an_unwritable_path(tmp_path, capsys):
    assert run(["record", "--out", str(tmp_path / "no" / "x.h5"), "--seconds", "0.01"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rig record: recording ") and "does not exist" in err


def test_import_needs_a_calibration_or_bsc_hand(tmp_path, capsys):
    (tmp_path / "frames").mkdir()
    assert run(["import", str(tmp_path / "frames"), "--out", str(tmp_path / "x.h5")]) == 2
    assert "--calibration: importing a folder needs the rig's calibration file" in capsys.readouterr().err
    assert run(["recording", "info", str(tmp_path / "x.h5")]) == 2
    assert "x.h5: no such file" in capsys.readouterr().err


@pytest.mark.realdata
def test_import_bsc_hand(tmp_path, capsys):
    hand = data_path() / "bsc-hand"
    out = tmp_path / "hand.h5"
    assert run(["import", str(hand), "--bsc-hand", "--out", str(out)]) == 0
    assert "100 frames of 640x480 uint8, complete" in capsys.readouterr().out


def test_record_benchmark_measures_the_recorder_against_the_raw_rate(tmp_path):
    r = record_benchmark(tmp_path, n_frames=60)
    assert r.raw_mb_per_s == pytest.approx(640 * 480 * 120 / 1e6)
    assert r.ratio == pytest.approx(r.write_mb_per_s / r.raw_mb_per_s)
    assert r.write_mb_per_s > 0 and r.plain_file_mb_per_s > 0 and r.fsync
    assert list(tmp_path.iterdir()) == []  # its files are removed


def test_recording_bench_prints_a_json_last_line(tmp_path, capsys):
    assert run(["recording", "bench", "--dir", str(tmp_path), "--frames", "30"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["n_frames"] == 30 and {"write_mb_per_s", "raw_mb_per_s", "ratio"} <= set(last)
