"""The first frame's landmarks file: one reader for `tracker track` and `rig serve --landmarks`."""

import json

import pytest

from tracker.cli import main
from tracker.landmarks_file import read_landmarks


def test_landmarks_read_back_as_numbers_and_millimetres(tmp_path):
    path = tmp_path / "lm.json"
    path.write_text(json.dumps({"31": [1.5, -2, 800], "37": [0, 0, 790.25]}))
    assert read_landmarks(path) == {31: [1.5, -2.0, 800.0], 37: [0.0, 0.0, 790.25]}


@pytest.mark.parametrize("content, message", [
    (None, "no such file"),
    ("{", "can't read it as JSON"),
    ("[1, 2]", "expected an object iBUG number -> .x, y, z. mm, got list"),
    ('{"nose": [0, 0, 800]}', "expected iBUG numbers 1..68 as keys, got 'nose'"),
    ('{"69": [0, 0, 800]}', "expected iBUG numbers 1..68 as keys, got '69'"),
    ('{"31": [0, 800]}', r"31: expected \[x, y, z\] in mm \(3 finite numbers\), got \[0, 800\]"),
    ('{"31": [0, NaN, 800]}', r"31: expected \[x, y, z\] in mm"),
])
def test_bad_landmark_files_are_named_with_what_is_wrong(tmp_path, content, message):
    path = tmp_path / "lm.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ValueError, match=f"landmarks {path}: {message}"):
        read_landmarks(path)


def test_tracker_track_refuses_a_bad_landmarks_file_by_name(tmp_path, capsys):
    path = tmp_path / "lm.json"
    path.write_text('{"31": "nose"}')
    scan = tmp_path / "scan.npz"
    assert main(["track", str(scan), "--landmarks", str(path), "--out", str(tmp_path / "out.npz")]) == 2
    assert f"landmarks {path}: 31: expected [x, y, z] in mm" in capsys.readouterr().err
