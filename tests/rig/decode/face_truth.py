"""The simulated face captured at a pose, and what its ground truth says of a scan (shared by the tests)."""

import numpy as np

from rig.patterns import fringe_patterns, marker_mask
from rig.sim.scenes import face_scene, head_pose

#: Capture times of the three patterns (s): a 120 Hz camera
TIMES = [0.0, 1 / 120, 2 / 120]


def capture_face(face, renderer, spec, pose: dict, seed: int):
    """(scene, captured set) of ``face`` at ``pose`` (head_pose keywords), noise from ``seed``."""
    scene = face_scene(face=face, pose=head_pose(head_center=face.head_center, **pose))
    return scene, renderer.render_set(scene, fringe_patterns(spec), TIMES, rng=seed)


def true_phase(truth, spec) -> np.ndarray:
    """(H, W) float64 rad: the absolute phase 2 pi u / pitch of the projector column each pixel sees."""
    return 2 * np.pi * truth.projector_uv[..., 0].astype(np.float64) / spec.pitch


def wrong_orders(scan, truth, spec) -> int:
    """Pixels of the scan's mask whose absolute phase is a fringe (pi or more) off the truth."""
    m = scan.mask
    return int((np.abs(scan.absolute_phase[m] - true_phase(truth, spec)[m]) >= np.pi).sum())


def neck_pixels(face, renderer, scene) -> np.ndarray:
    """(H, W) bool: the camera pixels that see the neck (at the middle pattern's time)."""
    geometry = renderer.geometry(scene.mesh_at(TIMES[1]))
    seen = geometry.triangle >= 0
    neck = np.zeros(seen.shape, bool)
    neck[seen] = face.regions["neck"][face.faces[geometry.triangle[seen]]].mean(axis=1) > 0.5
    return neck


def assert_decoded_right(scan, truth, spec) -> None:
    """The scan is made, from the marker, with points only where the projector lights the surface and
    no fringe order wrong."""
    assert scan.status.ok and scan.status.marker_found, scan.status.warnings
    assert not (scan.mask & ~truth.lit).any()
    assert wrong_orders(scan, truth, spec) == 0


def cross_pixels(truth, spec, mask):
    """(on a cross, within 1.5 projector px of one) of the scan's pixels, from the true projector point."""
    uv = truth.projector_uv
    seen = mask & np.isfinite(uv[..., 0])
    u = np.clip(np.nan_to_num(np.round(uv[..., 0])).astype(int), 0, spec.width - 1)
    v = np.clip(np.nan_to_num(np.round(uv[..., 1])).astype(int), 0, spec.height - 1)
    on = seen & marker_mask(spec)[v, u]
    near = np.zeros_like(seen)
    half_len, half_w = spec.marker.arm_length / 2 + 1.5, spec.marker.arm_width / 2 + 1.5
    with np.errstate(invalid="ignore"):
        for cu, cv in spec.marker_centers():
            du, dv = np.abs(uv[..., 0] - cu), np.abs(uv[..., 1] - cv)
            near |= ((du < half_len) & (dv < half_w)) | ((du < half_w) & (dv < half_len))
    return on, near & seen
