"""The pipeline's status: a typed model whose JSON form has the keys the events and reports carry."""

import json

import pytest

from rig.pipeline import ClockKind, DropFigures, Pipeline, PipelineError, PipelineStatus, SourceMode

KEYS = ["state", "error", "source", "elapsed_s", "frames_captured", "frames_recorded", "sets", "scans_sent",
        "untracked_sets", "tracking", "results", "failed_frames", "decode_failed", "fps", "fps_recent",
        "capture_fps", "decode_fps", "decode_ms_mean", "latency_ms", "residual_rms_mm", "drops", "scan_mb",
        "backlog", "unacked", "resent", "worker", "recording_path", "results_path", "hardware"]


def test_a_new_pipeline_reports_a_typed_status():
    s = Pipeline("simulated", clock="realtime").status()
    assert isinstance(s, PipelineStatus) and s.state == "created" and s.error is None
    assert s.source is SourceMode.simulated and s.frames_captured == 0 and s.tracking is True
    assert s.drops == DropFigures() and s.drops.lossless is None and s.latency_ms.p50 is None
    assert s.worker.pid is None and s.worker.restarts == 0 and s.worker.pids == ()


def test_the_json_form_keeps_the_keys_and_the_source_string():
    d = Pipeline("simulated").status().to_dict()
    assert list(d) == KEYS
    assert d["source"] == "live" and type(d["source"]) is str
    assert list(d["drops"]) == ["capture_dropped", "duplicated", "out_of_order", "incomplete_sets", "lossless",
                                "abandoned", "skipped_before_init", "preview", "preview_queue", "malformed",
                                "duplicate_results"]
    assert d["worker"] == {"pid": None, "restarts": 0, "pids": [], "stats": {}}
    json.dumps(d)


def test_clock_and_source_take_their_strings():
    assert Pipeline("simulated", clock="simulated")._config["clock"] is ClockKind.simulated
    with pytest.raises(PipelineError, match="clock: expected 'simulated' or 'realtime', got 'sundial'"):
        Pipeline("simulated", clock="sundial")


class _Result:
    """A result message as the supervisor gets it (kind result, its meta, no arrays)."""

    kind = "result"
    arrays: dict = {}

    def __init__(self, index: int):
        self.meta = {"set_index": index, "host_time": 0.0, "failed": False, "residual_rms_mm": 0.1}


def test_the_counts_never_say_fewer_scans_than_results():
    # The decoder's counts come with its heartbeats, the results at once: between two heartbeats the
    # results are ahead of the last count. A tracked scan was decoded and sent.
    p = Pipeline("simulated")
    p._on_heartbeat({"role": "decoder", "stats": {"sets": 2, "sent": 2}})
    for k in range(5):
        p._on_result(_Result(k), writer=None)
    s = p.status()
    assert s.results == 5 and s.scans_sent >= 5 and s.sets >= s.scans_sent
    p._on_heartbeat({"role": "decoder", "stats": {"sets": 9, "sent": 7}})
    s = p.status()
    assert (s.sets, s.scans_sent, s.results) == (9, 7, 5)
