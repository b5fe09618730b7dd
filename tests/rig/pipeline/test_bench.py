"""``rig bench pipeline``: its command line, and a tiny run's figures."""

import argparse
import json

import pytest

from rig.pipeline.bench import add_parser, bench_command, pipeline_benchmark

REQUIRED = ("fps", "latency_p50_ms", "latency_p99_ms", "dropped_lossless", "stream_mb_per_s")


def test_add_parser_makes_the_pipeline_subcommand():
    parser = argparse.ArgumentParser(prog="rig bench")
    add_parser(parser.add_subparsers(dest="what", required=True))
    args = parser.parse_args(["pipeline", "--sets", "12"])
    assert args.what == "pipeline" and args.sets == 12 and args.func is bench_command


@pytest.mark.slow
def test_a_short_run_tracks_every_set_and_reports_the_required_figures(capsys):
    figures = pipeline_benchmark(n_sets=3, log=lambda m: None)
    for key in REQUIRED:
        assert figures[key] is not None, key
    assert figures["dropped_lossless"] == 0 and figures["tracked_frames"] == 3
    assert figures["record_ratio"] > 0 and figures["stream_mb_per_s"] > 0
    assert json.loads(json.dumps(figures)) == figures  # plain JSON
