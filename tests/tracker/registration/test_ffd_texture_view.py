"""The photometric term leaves out what the camera sees at a grazing angle."""

import numpy as np
from scipy.ndimage import gaussian_filter

from tracker.registration import prepare_scan
from tracker.registration.ffd import local_registration
from tracker.registration.texture import TextureTerm, sample_texture, texture_pyramid, vertex_pixels

F, CX, CY, Z = 1600.0, 320.0, 240.0, 800.0
TILT = np.deg2rad(70.0)  # the plane's normal is 70 degrees off the optical axis


def _tilted_plane(h=480, w=640):
    """Organized scan of the plane z = Z + x tan(TILT), seen by a pinhole camera."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rx, ry = (u - CX) / F, (v - CY) / F
    z = Z / (1.0 - np.tan(TILT) * rx)
    return np.stack([rx * z, ry * z, z], axis=2)


def _points(rows, cols):
    rx, ry = (cols - CX) / F, (rows - CY) / F
    z = Z / (1.0 - np.tan(TILT) * rx)
    return np.stack([rx * z, ry * z, z], axis=1)


def test_texture_samples_seen_beyond_the_limit_exert_no_pull():
    rng = np.random.default_rng(4)
    noise = gaussian_filter(rng.normal(size=(480, 640)), 2.5)
    tex = 0.6 * (1.0 + 0.1 * noise / noise.std())
    surface = prepare_scan(_tilted_plane().astype(np.float32), stride=2)
    pyramid = texture_pyramid(tex, (4.0, 2.0, 1.0), 3.0)
    gy, gx = np.mgrid[150:330:3, 250:390:3].astype(np.float64)
    material = _points(gy.ravel(), gx.ravel())
    vp = vertex_pixels(surface, material)
    carried = np.stack([sample_texture(pyramid, k, vp.pixels).value for k in range(3)])
    shift = np.array([0.0, 1.5, 0.0])  # mm, vertical: along the plane
    start = material + shift
    term = TextureTerm(pyramid=pyramid, index=np.arange(len(start)), carried=carried, weight=1.0)
    kw = dict(spacings=(16.0, 8.0, 4.0), iterations=(4, 4, 4), band=(3.0, 3.0, 2.0))
    geometry = local_registration(surface, start, **kw).vertices
    seen = local_registration(surface, start, texture=term, texture_max_view_deg=80.0, **kw).vertices
    grazing = local_registration(surface, start, texture=term, texture_max_view_deg=60.0, **kw).vertices
    # within the limit (70 < 80 degrees) the texture brings the slide back that geometry can't see
    assert np.allclose(geometry - material, shift, atol=0.05)
    assert np.median(np.linalg.norm(seen - material, axis=1)) < 0.5
    # beyond it (70 > 60 degrees) the texture takes no part: geometry alone
    np.testing.assert_allclose(grazing, geometry, atol=1e-9)
