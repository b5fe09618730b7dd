"""``rig bench robustness`` (rig.bench_robustness): its scoring against hand-made truth, the cases it
draws, and a two-case run whose figures are checked against the saved truth.

The run needs the ICT-FaceKit head model: skipped, with the reason, when FACETRACK_DATA does not
name the data folder holding ict-facekit/ict_head.npz.
"""

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rig.bench_robustness import (MAIN_EXPRESSIONS, BenchError, CaseTruth, add_parser, draw_expression, draw_placement,
                                  heads_path_from, load_case, run_robustness, score_scan)
from rig.sim.heads import REGIONS
from tests.data import ict_head_path

FACE, NECK = REGIONS.index("face"), REGIONS.index("neck")


# --------------------------------------------------------------------------- the head model's path


def test_without_heads_the_error_names_both_ways(monkeypatch):
    monkeypatch.delenv("FACETRACK_DATA", raising=False)
    with pytest.raises(BenchError, match="--heads.*FACETRACK_DATA"):
        heads_path_from(None)


def test_a_data_folder_without_the_model_is_named(monkeypatch, tmp_path):
    monkeypatch.setenv("FACETRACK_DATA", str(tmp_path))
    with pytest.raises(BenchError, match=f"FACETRACK_DATA={tmp_path}.*ict-facekit/ict_head.npz"):
        heads_path_from(None)
    with pytest.raises(BenchError, match="--heads: no such file"):
        heads_path_from(tmp_path / "nothing.npz")
    model = tmp_path / "ict-facekit" / "ict_head.npz"
    model.parent.mkdir()
    model.write_bytes(b"")
    assert heads_path_from(None) == model


# --------------------------------------------------------------------------- scoring


def _truth():
    """A 2 x 4 image, 3 x 3 subpixels. Pixel (0, 0): face, phase 10. (0, 1): face, phase 20.
    (0, 2): face at its centre (phase 30) and its lower row of subpixels on a surface behind (phase 60).
    (0, 3): nothing lit. (1, 0): face, phase 40, not decoded. (1, 1): neck, phase 50."""
    h, w = 2, 4
    phase = np.full((h, w), np.nan)
    phase[0, :3] = (10.0, 20.0, 30.0)
    phase[1, :2] = (40.0, 50.0)
    sub = np.repeat(phase[None].astype(np.float32), 9, axis=0)
    sub[6:9, 0, 2] = 60.0
    region = np.full((h, w), -1, np.int8)
    region[0, :3] = FACE
    region[1, 0] = FACE
    region[1, 1] = NECK
    lit = np.isfinite(phase)
    xyz = np.full((h, w, 3), np.nan, np.float32)
    xyz[lit] = (0.0, 0.0, 700.0)
    return CaseTruth(true_phase=phase, subpixel_phase=sub, region=region, lit=lit, xyz=xyz)


def test_the_score_counts_wrong_orders_against_the_lit_surfaces_in_each_pixel():
    truth = _truth()
    mask = np.zeros((2, 4), bool)
    absolute = np.full((2, 4), np.nan)
    xyz = np.full((2, 4, 3), np.nan)
    decoded = {(0, 0): (10.3, 700.1),  # right
               (0, 1): (20.0 + 2 * np.pi, 712.0),  # one fringe off: wrong
               (0, 2): (60.2, 760.0),  # the surface behind, seen by a third of the pixel: not a wrong order
               (0, 3): (5.0, 650.0),  # no projector light reached it: wrong
               (1, 1): (50.0 - 0.5, 700.2)}  # right, on the neck
    for (i, j), (phi, z) in decoded.items():
        mask[i, j], absolute[i, j], xyz[i, j] = True, phi, (0.0, 0.0, z)
    s = score_scan(xyz, absolute, mask, truth)
    assert s.n_points == 5
    assert s.wrong_order_pixels == 2
    assert s.wrong_order_pixels_centre == 3  # the mixed pixel too
    assert s.wrong_by_region == {"face": 1, "background": 1}
    assert s.lit_by_region["face"] == 4 and s.covered_by_region["face"] == 2
    assert s.face_coverage == pytest.approx(0.5)
    assert s.neck_coverage == pytest.approx(1.0)
    assert math.isnan(s.ears_coverage)
    # depth over the face's right-order points: (0, 0) +0.1 mm and the mixed pixel +60 mm
    assert s.n_depth == 2
    assert s.depth_rms_mm == pytest.approx(math.sqrt((0.1 ** 2 + 60.0 ** 2) / 2), rel=1e-4)


def test_the_score_rejects_a_scan_of_another_size():
    with pytest.raises(ValueError, match="mask"):
        score_scan(np.zeros((3, 3, 3)), np.zeros((3, 3)), np.zeros((3, 3), bool), _truth())


# --------------------------------------------------------------------------- drawing cases


def test_expressions_mostly_hold_a_main_shape():
    names = [f"{n}_L" for n in ("mouthSmile", "cheekPuff", "browDown")] + \
            [f"{n}_R" for n in ("mouthSmile", "cheekPuff", "browDown")] + \
            ["jawOpen", "mouthPucker", "mouthFunnel", "eyeLookIn_L", "noseSneer_L"]
    rng = np.random.default_rng(0)
    draws = [draw_expression(names, rng) for _ in range(300)]
    neutral = sum(not d for d in draws)
    assert 10 < neutral < 60
    for d in draws:
        assert set(d) <= set(names) and all(0.0 <= w <= 1.0 for w in d.values())
        assert not any(k.startswith("eyeLook") for k in d)
        if d:
            assert any(k.startswith(m) and w >= 0.3 * 0.6 for k, w in d.items() for m in MAIN_EXPRESSIONS)
    for main in MAIN_EXPRESSIONS:
        assert sum(any(k.startswith(main) for k in d) for d in draws) > 20, main


def test_placements_stay_in_the_issue_ranges_near_the_working_distance():
    rng = np.random.default_rng(1)
    for wd in (450.0, 620.0, 800.0):
        ps = [draw_placement(wd, rng) for _ in range(200)]
        d = np.array([p.distance_mm for p in ps])
        assert d.min() >= max(450, wd - 100) and d.max() <= min(800, wd + 100)
        assert max(abs(p.yaw_deg) for p in ps) <= 30 and max(abs(p.yaw_deg) for p in ps) > 25
        assert max(abs(p.pitch_deg) for p in ps) <= 15 and max(abs(p.roll_deg) for p in ps) <= 10


def test_the_command_line():
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="what"))
    args = parser.parse_args(["robustness", "--cases", "7", "--seed", "3", "--cases-per-rig", "2", "--workers", "1",
                              "--heads", "h.npz", "--save", "out"])
    assert (args.cases, args.seed, args.cases_per_rig, args.workers, args.heads, args.save) == \
        (7, 3, 2, 1, "h.npz", "out")
    defaults = parser.parse_args(["robustness"])
    assert (defaults.cases, defaults.cases_per_rig, defaults.workers, defaults.heads) == (300, 10, 2, None)


def test_bad_counts_are_refused():
    with pytest.raises(BenchError, match="--cases"):
        run_robustness(cases=0, heads_path="unused")


# --------------------------------------------------------------------------- a run


@pytest.fixture(scope="module")
def heads():
    path = ict_head_path()
    return path


@pytest.fixture(scope="module")
def two_cases(heads, tmp_path_factory):
    save = tmp_path_factory.mktemp("robustness")
    lines = []
    summary = run_robustness(cases=2, seed=4, cases_per_rig=2, heads_path=heads, workers=1, save=save,
                             out=lines.append)
    return summary, lines, save


@pytest.mark.slow
def test_a_run_ends_with_the_json_of_its_figures(two_cases):
    summary, lines, _ = two_cases
    last = json.loads(lines[-1])
    assert last == json.loads(json.dumps(summary))
    for key in ("cases", "wrong_order_pixels", "cases_with_wrong_orders", "face_coverage_median", "face_coverage_p5",
                "depth_rms_mm_median", "calibration", "neck_coverage_median", "ears_coverage_median", "seconds"):
        assert key in last, key
    assert last["cases"] == 2 and last["calibration"] == "estimated"
    assert 0.0 <= last["face_coverage_p5"] <= last["face_coverage_median"] <= 1.0
    assert 0 <= last["cases_with_wrong_orders"] <= 2
    assert (last["cases_with_wrong_orders"] > 0) == (last["wrong_order_pixels"] > 0)
    assert last["wrong_order_pixels"] <= last["wrong_order_pixels_centre"]
    assert sum(1 for line in lines if line.startswith("case ")) == 2
    # the peer in the same run: the same sets without the crosses' check, which only ever takes out
    peer = last["unverified"]
    assert peer["decoder"] == "Decoder(verify=False)"
    assert peer["wrong_order_pixels"] >= last["wrong_order_pixels"]
    assert peer["face_coverage_median"] >= last["face_coverage_median"] - 1e-12


@pytest.mark.slow
def test_the_figures_agree_with_the_saved_truth(two_cases):
    """Decode each saved case again and count from truth.npz directly: the wrong orders against the
    pixel centres' projector coordinates, the face coverage from the regions."""
    from rig.decode import Decoder

    summary, _, save = two_cases
    total_centre, coverages = 0, []
    for folder in sorted(Path(save).glob("case_*")):
        images, truth, calibration, spec, record = load_case(folder)
        assert calibration.phase_lut is not None  # the lab's table, with the estimated geometry
        scan = Decoder(calibration, spec).decode(images)
        with np.load(folder / "truth.npz") as raw:
            uv, lit, region = raw["projector_uv"], raw["lit"], raw["region"]
        coordinate = uv[..., 0] if spec.orientation.value == "vertical" else uv[..., 1]
        true = 2 * np.pi * coordinate.astype(np.float64) / spec.pitch
        with np.errstate(invalid="ignore"):
            off = scan.mask & ~(lit & (np.abs(scan.absolute_phase - true) < np.pi))
        assert int(off.sum()) == record["wrong_order_pixels_centre"]
        assert record["wrong_order_pixels"] <= record["wrong_order_pixels_centre"]
        face = lit & (region == FACE)
        assert face.sum() > 1000
        right = scan.mask & ~off  # right against the centre: at most the bench's right (subpixel) pixels
        assert (face & right).sum() / face.sum() <= record["face_coverage"] + 1e-12
        assert record["face_coverage"] <= (face & scan.mask).sum() / face.sum() + 1e-12
        total_centre += record["wrong_order_pixels_centre"]
        coverages.append(record["face_coverage"])
    assert total_centre == summary["wrong_order_pixels_centre"]
    assert summary["face_coverage_median"] == pytest.approx(np.median(coverages))
