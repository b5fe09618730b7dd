"""The absolute-phase marker under a projector gamma (rig.decode.marker).

A gamma above 1 darkens the cross's average as well as its modulation, so its ``B/A`` ratio is
above the pattern's ``contrast`` (0.5): the search takes the expected ratio from the
calibration's ``projector_gamma``. Simulated face and sphere poses at gamma 1.0 to 2.5: the marker
is found with every fringe order right against the truth, and sets projected without the marker
never give one.
"""

import numpy as np
import pytest

from rig.decode import Decoder, analyze_fringes
from rig.decode.marker import expected_marker_ratios, marker_search
from rig.demo import scan_accuracy
from rig.patterns import PatternSpec, fringe_patterns
from rig.sim.render import Renderer, RenderSettings
from rig.sim.scenes import face_scene, head_pose, plane_scene, sphere_scene

TIMES = [0.0, 1 / 120, 2 / 120]
GAMMAS = [1.0, 1.8, 2.2, 2.5]
#: poses where the marker is found at every gamma of GAMMAS
POSES = {
    "sphere r 100, 800 mm": lambda: sphere_scene(),
    "sphere r 80, 700 mm, off-centre": lambda: sphere_scene(center=(30, -20, 700), radius=80),
    "face turned 25 deg": lambda: face_scene(pose=head_pose(yaw_deg=25)),
    "face tipped up 15 deg, 900 mm": lambda: face_scene(pose=head_pose(pitch_deg=15, distance_mm=900)),
    "face turned -20, rolled 10 deg, 750 mm": lambda: face_scene(pose=head_pose(yaw_deg=-20, roll_deg=10,
                                                                                distance_mm=750)),
    "face turned 10, tipped down 8 deg": lambda: face_scene(pose=head_pose(yaw_deg=10, pitch_deg=-8)),
}
#: the frontal face puts the cross on the nose tip: at gamma 2.5 its ratio measures above the model
#: in some noise draws, so not found is allowed there, a wrong anchor never
HARD_POSES = {
    "face frontal": lambda: face_scene(),
}


@pytest.fixture(scope="module")
def scenes():
    return {name: make() for name, make in {**POSES, **HARD_POSES}.items()}


@pytest.fixture(scope="module")
def rigs(calibration, spec):
    """Per gamma: a renderer with that projector gamma and a decoder whose calibration knows it."""
    return {g: (Renderer(calibration, RenderSettings(projector_gamma=g)),
                Decoder(calibration.replace(projector_gamma=g), spec)) for g in GAMMAS}


@pytest.mark.parametrize("gamma", [1.8, 2.2, 2.5])
def test_the_expected_ratio_is_the_one_the_simulated_rig_measures(calibration, spec, gamma):
    """Known answer from the renderer: the noiseless images of a frontal board (room light, 8-bit
    pattern levels, projector gamma), B/A inside the cross's projector pixels over B/A around it."""
    renderer = Renderer(calibration, RenderSettings(projector_gamma=gamma))
    rendered = renderer.render_set(plane_scene(distance=800.0), fringe_patterns(spec), TIMES, rng=0)
    f = analyze_fringes(rendered.truth.images, spec.shifts)
    uv = rendered.truth.projector_uv
    du, dv = np.abs(uv[..., 0] - spec.marker.center[0]), np.abs(uv[..., 1] - spec.marker.center[1])
    half_len, half_wid = spec.marker.arm_length / 2, spec.marker.arm_width / 2
    inside = ((du <= half_wid - 1) & (dv <= half_len - 1.5)) | ((dv <= half_wid - 1.5) & (du <= half_len - 1))
    near = (du < half_len + 8) & (dv < half_len + 8)
    outside = near & ~(((du <= half_wid + 2.5) & (dv <= half_len + 3.5)) | ((dv <= half_wid + 3.5)
                                                                            & (du <= half_len + 2.5)))
    q = f.modulation / f.average
    measured = q[inside].mean() / q[outside].mean()
    bins = np.clip(((f.wrapped_phase + np.pi) * (24 / (2 * np.pi))).astype(int), 0, 23)
    hist_in = np.bincount(bins[inside], minlength=24).astype(float)
    hist_out = np.bincount(bins[outside], minlength=24).astype(float)
    search = marker_search(calibration, spec, (400.0, 1600.0), projector_gamma=gamma)
    r0, rm = expected_marker_ratios(hist_in, hist_out, float(q[outside].mean()), gamma, search)
    assert measured > 0.55  # well above the contrast: the gamma darkens the cross's average too
    assert rm == pytest.approx(measured, abs=0.02)
    # without the cross, the same footprint would measure its own phase-dependent B/A


def test_a_linear_projector_expects_the_contrast(calibration, spec):
    search = marker_search(calibration, spec, (400.0, 1600.0), projector_gamma=1.0)
    rng = np.random.default_rng(0)
    for mean_out in (0.5, 0.8, 0.95):
        r0, rm = expected_marker_ratios(rng.uniform(0, 5, 24), rng.uniform(0, 5, 24), mean_out, 1.0, search)
        assert r0 == pytest.approx(1.0, abs=0.005) and rm == pytest.approx(spec.marker.contrast, abs=0.005)


@pytest.mark.parametrize("gamma", GAMMAS)
@pytest.mark.parametrize("name", list(POSES))
def test_the_marker_is_found_under_a_projector_gamma_with_no_wrong_fringe_order(rigs, scenes, spec, name, gamma):
    renderer, decoder = rigs[gamma]
    rendered = renderer.render_set(scenes[name], fringe_patterns(spec), TIMES, rng=1)
    scan = decoder.decode(rendered.images)
    assert scan.status.ok and scan.status.marker_found, scan.status.warnings
    accuracy = scan_accuracy(scan, rendered.truth, spec)
    assert accuracy.wrong_fringe_orders == 0
    assert accuracy.coverage > 0.85


@pytest.mark.parametrize("gamma", GAMMAS)
@pytest.mark.parametrize("name", list(HARD_POSES))
def test_a_found_marker_is_never_a_wrong_anchor(rigs, scenes, spec, name, gamma):
    renderer, decoder = rigs[gamma]
    rendered = renderer.render_set(scenes[name], fringe_patterns(spec), TIMES, rng=1)
    scan = decoder.decode(rendered.images)
    if scan.status.marker_found:
        assert scan_accuracy(scan, rendered.truth, spec).wrong_fringe_orders == 0
    else:
        assert any("marker not found" in w for w in scan.status.warnings)


@pytest.mark.parametrize("gamma", GAMMAS)
def test_sets_without_the_marker_give_no_marker_at_any_gamma(rigs, scenes, spec, gamma):
    renderer, decoder = rigs[gamma]
    no_marker = fringe_patterns(PatternSpec(marker=None))
    for name, scene in scenes.items():
        scan = decoder.decode(renderer.render_set(scene, no_marker, TIMES, rng=2).images)
        assert not scan.status.marker_found, (name, scan.status.marker_score)
        assert not scan.mask.any()
        assert any("marker not found" in w for w in scan.status.warnings), scan.status.warnings


def test_a_bad_projector_gamma_is_refused(calibration, spec):
    from rig.decode import DecodeError

    for bad in (0.0, -1.0, float("nan"), "linear"):
        with pytest.raises(DecodeError, match="projector_gamma"):
            marker_search(calibration, spec, (400.0, 1600.0), projector_gamma=bad)


@pytest.mark.parametrize("gamma", [1.0, 2.5])
def test_without_a_calibrated_gamma_the_search_tries_the_plausible_range(calibration, spec, scenes, gamma):
    """A calibration without ``projector_gamma``: the search fits the gamma from GAMMA_RANGE that
    explains the darkest footprint. Found with every order right; never found without the marker."""
    assert calibration.projector_gamma is None
    decoder = Decoder(calibration, spec)
    assert decoder.marker.projector_gamma is None  # the search over GAMMA_RANGE
    renderer = Renderer(calibration, RenderSettings(projector_gamma=gamma))
    for name in ("sphere r 100, 800 mm", "face turned -20, rolled 10 deg, 750 mm"):
        rendered = renderer.render_set(scenes[name], fringe_patterns(spec), TIMES, rng=5)
        scan = decoder.decode(rendered.images)
        assert scan.status.marker_found, (name, scan.status.warnings)
        assert scan_accuracy(scan, rendered.truth, spec).wrong_fringe_orders == 0, name
        without = decoder.decode(renderer.render_set(scenes[name], fringe_patterns(PatternSpec(marker=None)),
                                                     TIMES, rng=6).images)
        assert not without.status.marker_found, (name, without.status.marker_score)


@pytest.mark.parametrize("gamma", [1.4, 2.2])
def test_the_cross_ratios_are_the_binned_model_at_the_room_light_that_explains_the_surround(calibration, spec,
                                                                                             gamma):
    """expected_cross_ratios against its definition, computed here the long way: the model's mean B/A
    per phase bin (a bin without samples: the mean of all), the room light found by bisection so the
    surround's histogram-weighted model equals the measured mean, and the footprints' ratios over it."""
    from rig.decode.marker import expected_cross_ratios, modulation_ratio_model

    search = marker_search(calibration, spec, (400.0, 1600.0), projector_gamma=gamma)
    assert not search.phase_corrected  # the bins are the N-step formula's phase, no table taken off
    nb = 24

    def binned(levels, a):
        be, ae, ph = modulation_ratio_model(levels, search.pseudo_inverse, gamma)
        b = np.clip(((np.angle(np.exp(1j * ph)) + np.pi) * (nb / (2 * np.pi))).astype(int), 0, nb - 1)
        q = be / (a + ae)
        n = np.bincount(b, minlength=nb)
        return np.where(n > 0, np.bincount(b, weights=q, minlength=nb) / np.maximum(n, 1), q.mean())

    rng = np.random.default_rng(4)
    for _ in range(5):
        arms = rng.integers(0, 30, (2, nb)).astype(float)
        arms[:, rng.random(nb) < 0.4] = 0  # bins the footprint doesn't reach
        arms[:, 0] += 1
        out = rng.integers(1, 60, nb).astype(float)
        mean_out = float(rng.uniform(0.3, 0.8))
        w_out = out / out.sum()
        a = 0.0  # no room light when even none gives a surround darker than measured
        if w_out @ binned(search.levels_out, 0.0) > mean_out:
            lo, hi = 0.0, 100.0
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if w_out @ binned(search.levels_out, mid) > mean_out else (lo, mid)
            a = 0.5 * (lo + hi)
        ref = w_out @ binned(search.levels_out, a)
        feet = np.concatenate([arms.sum(axis=0)[None], arms])
        want = [[f / f.sum() @ binned(search.levels_out, a) / ref, f / f.sum() @ binned(search.levels_in, a) / ref]
                for f in feet]
        np.testing.assert_allclose(expected_cross_ratios(feet, out, mean_out, gamma, search), want, atol=1e-6)
