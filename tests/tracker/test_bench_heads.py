"""``tracker bench --heads ict``: failed frames count, peers' settings in mm, and the tracker on a real head.

The tests on ICT heads need the ICT-FaceKit head model: skipped, with the reason, when FACETRACK_DATA
does not name the data folder holding ict-facekit/ict_head.npz.
"""

import json

import numpy as np
import pytest

from tests.data import ict_head_path
from tracker.bench_heads import held_vertices, pooled_rms, score_sequence


def _plane(n=6, spacing=10.0):
    """A flat grid mesh, z = 500 mm: (vertices (n*n, 3), faces)."""
    x, y = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    v = np.stack([x.ravel(), y.ravel(), np.full(n * n, 500.0)], axis=1)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            f += [(a, a + 1, a + n), (a + 1, a + n + 1, a + n)]
    return v, np.array(f)


def _moving_plane(n_frames=5, step=np.array([1.0, 0.0, 0.0])):
    v0, f = _plane()
    truth_v = np.stack([v0 + t * step for t in range(n_frames)])
    markers = np.stack([tv[[7, 14, 21]] + np.array([2.0, 3.0, 0.0]) for tv in truth_v])
    return truth_v, f, markers


def test_a_failed_frame_holds_the_last_tracked_mesh():
    truth_v, _, _ = _moving_plane()
    v = truth_v.copy()
    v[2] = np.nan
    held = held_vertices(v, [False, False, True, True, False])
    assert np.array_equal(held[2], truth_v[1]) and np.array_equal(held[3], truth_v[1])
    assert np.array_equal(held[4], truth_v[4])
    with pytest.raises(ValueError, match="first frame"):
        held_vertices(v, [True, False, False, False, False])
    with pytest.raises(ValueError, match="frame 2 is not failed"):
        held_vertices(v, [False, False, False, False, False])


def test_failed_frames_count_in_the_figure_not_dropped():
    truth_v, f, markers = _moving_plane()
    v = truth_v.copy()
    v[3] = np.nan  # the tracker failed on frame 3
    failed = np.array([False, False, False, True, False])
    score = score_sequence(v, failed, f, markers)
    # frame 3 is scored on frame 2's mesh: every marker 1 mm off; the other frames are exact
    assert score.n_failed == 1
    assert np.allclose(score.error[2], 1.0) and np.allclose(np.delete(score.error, 2, axis=0), 0.0, atol=1e-9)
    assert score.rms == pytest.approx(np.sqrt(1.0 / 4))
    # what a NaN-mean over the tracked frames alone would have said
    dropped = np.nanmean(np.where(failed[1:, None], np.nan, score.error) ** 2)
    assert dropped == pytest.approx(0.0, abs=1e-12) and score.rms > 0.4
    with pytest.raises(ValueError, match="non-finite"):
        pooled_rms([np.array([0.1, np.nan])])


def test_a_sequence_that_never_started_counts_its_markers_motion():
    _, f, markers = _moving_plane()
    score = score_sequence(None, np.zeros(5, bool), f, markers)
    assert not score.initialized and score.n_failed == 4
    assert np.allclose(score.error, np.arange(1, 5)[:, None])


def test_the_peers_thresholds_are_in_millimetres_of_the_face():
    from tracker.bench_heads import PEER_SETTINGS

    for name, s in PEER_SETTINGS.items():
        assert 1.0 <= s["distance_threshold_mm"] <= 20.0, name


@pytest.fixture(scope="module")
def heads_path():
    path = ict_head_path()
    return path


@pytest.mark.realdata
@pytest.mark.slow
def test_the_command_ends_with_the_json_of_its_figures(heads_path, capsys):
    from tracker.cli import main

    assert main(["bench", "--heads", "ict", "--heads-path", str(heads_path), "--scans", "direct", "--frames", "3",
                 "--sequences", "2", "--no-peers", "--seed", "11"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("marker_rms_mm", "landmark_noise_mm", "sequences", "failed_frames", "per_kind", "peers"):
        assert key in last, key
    assert last["sequences"] == 2 and last["landmark_noise_mm"] == 2.0 and last["calibration"] == "estimated"


def test_the_command_refuses_other_heads_and_a_missing_model(tmp_path, capsys, monkeypatch):
    from tracker.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["bench", "--heads", "bfm", "--no-peers"])
    assert exc.value.code == 2
    assert "'ict'" in capsys.readouterr().err  # argparse names the choice there is
    missing = tmp_path / "nothing.npz"
    assert main(["bench", "--heads", "ict", "--heads-path", str(missing), "--no-peers"]) == 2
    err = capsys.readouterr().err
    assert "tracker: error:" in err and str(missing) in err
    monkeypatch.delenv("FACETRACK_DATA", raising=False)
    assert main(["bench", "--heads", "ict", "--no-peers"]) == 2
    assert "FACETRACK_DATA" in capsys.readouterr().err


def test_the_command_refuses_bad_counts_with_a_clear_error(heads_path, capsys):
    from tracker.cli import main

    assert main(["bench", "--heads", "ict", "--heads-path", str(heads_path), "--frames", "1", "--no-peers"]) == 2
    assert "n_frames >= 2" in capsys.readouterr().err


def test_the_peers_rigid_prealignment_takes_out_a_head_motion():
    from tracker.bench_heads import _rigid_prealign

    rng = np.random.default_rng(0)
    surface = rng.uniform(-40, 40, (4000, 2))
    points = np.column_stack([surface, 500.0 + 0.02 * (surface ** 2).sum(1)])
    source = points[::8] + np.array([4.0, -3.0, 2.0])  # a mesh left where the head was a frame ago
    extra = np.column_stack([rng.uniform(60, 90, (100, 2)), np.full(100, 480.0)])  # past the scan's edge
    moved = _rigid_prealign(np.vstack([source, extra]), points, threshold_mm=6.0)
    assert np.abs(moved[: len(source)] - points[::8]).max() < 0.3
