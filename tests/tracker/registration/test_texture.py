"""The photometric term: shading-free texture, vertex -> pixel, and tangential motion that geometry can't see."""

import cv2
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from tracker.registration import prepare_scan
from tracker.registration.ffd import local_registration
from tracker.registration.texture import TextureTerm, sample_texture, texture_pyramid, vertex_pixels

F, CX, CY, Z = 1600.0, 320.0, 240.0, 800.0


def _plane(h=480, w=640):
    """Organized scan of the plane z = 800 mm seen by a pinhole camera (0.5 mm per pixel)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([(u - CX) / F * Z, (v - CY) / F * Z, np.full_like(u, Z)], axis=2)


def _skin(rng, h=480, w=640, sigma_px=2.5):
    noise = gaussian_filter(rng.normal(size=(h, w)), sigma_px)
    return 0.6 * (1.0 + 0.1 * noise / noise.std())


def test_shading_is_divided_out_and_the_albedo_detail_kept():
    rng = np.random.default_rng(0)
    albedo = _skin(rng)
    v, u = np.mgrid[0:480, 0:640]
    shading = 0.6 + 0.4 * u / 640.0  # irradiance varying slowly across the face
    a = texture_pyramid(albedo, (1.0,), 5.0).images[0]
    b = texture_pyramid(albedo * shading, (1.0,), 5.0).images[0]
    inner = (slice(40, -40), slice(40, -40))
    assert np.nanmax(np.abs(a[inner] - b[inner])) < 0.01  # shading gone
    assert np.nanstd(b[inner]) > 0.03  # skin detail (10% contrast) still there
    assert abs(np.nanmean(b[inner]) - 1.0) < 0.01


def test_vertex_pixels_round_trip_to_the_true_subpixel_position():
    surface = prepare_scan(_plane().astype(np.float32), stride=2)
    rng = np.random.default_rng(1)
    pix = np.stack([rng.uniform(100, 540, 200), rng.uniform(100, 380, 200)], axis=1)
    pts = np.stack([(pix[:, 0] - CX) / F * Z, (pix[:, 1] - CY) / F * Z, np.full(200, Z)], axis=1)
    vp = vertex_pixels(surface, pts)
    assert vp.visible.all()
    assert np.abs(vp.pixels - pix).max() < 0.05
    hidden = vertex_pixels(surface, pts + [0.0, 0.0, 10.0])  # 10 mm behind the scanned surface: occluded
    assert not hidden.visible.any()


def test_texture_recovers_a_tangential_shift_on_a_flat_surface():
    # on a plane the distance function can't see a slide along it; the texture can
    rng = np.random.default_rng(2)
    xyz = _plane()
    tex = _skin(rng)
    surface = prepare_scan(xyz.astype(np.float32), stride=2)
    pyramid = texture_pyramid(tex, (4.0, 2.0, 1.0), 5.0)
    gy, gx = np.mgrid[150:330:3, 220:420:3].astype(np.float64)
    material = np.stack([(gx.ravel() - CX) / F * Z, (gy.ravel() - CY) / F * Z, np.full(gx.size, Z)], axis=1)
    vp = vertex_pixels(surface, material)
    carried = np.stack([sample_texture(pyramid, k, vp.pixels).value for k in range(3)])
    shift = np.array([1.5, -1.0, 0.0])  # mm, in the plane
    start = material + shift
    term = TextureTerm(pyramid=pyramid, index=np.arange(len(start)), carried=carried, weight=1.0)
    with_texture = local_registration(surface, start, spacings=(16.0, 8.0, 4.0), iterations=(4, 4, 4),
                                      band=(3.0, 3.0, 2.0), texture=term)
    geometry_only = local_registration(surface, start, spacings=(16.0, 8.0, 4.0), iterations=(4, 4, 4),
                                       band=(3.0, 3.0, 2.0))
    err = np.linalg.norm(with_texture.vertices - material, axis=1)
    assert np.median(err) < 0.15 and np.percentile(err, 95) < 0.4
    assert np.abs(with_texture.vertices[:, 2] - Z).max() < 0.1  # still on the surface
    assert np.allclose(geometry_only.vertices - material, shift, atol=0.05)  # geometry alone can't tell


def _reference_pyramid(texture, sigmas, shading, valid):
    """The pyramid as its docstring defines it, written with NumPy and OpenCV on the whole frame."""
    def blur(img, sigma):
        k = int(2 * np.ceil(3 * sigma) + 1)
        return cv2.GaussianBlur(img, (k, k), sigma, borderType=cv2.BORDER_REPLICATE)

    tex = texture.astype(np.float32)
    ok = valid & np.isfinite(tex) & (tex > 0)
    m = ok.astype(np.float32)
    t0 = np.where(ok, tex, 0.0).astype(np.float32)
    low = blur(t0, shading) / np.maximum(blur(m, shading), 1e-6)
    norm = np.where(ok, t0 / np.maximum(low, 1e-6), 0.0).astype(np.float32)
    out = []
    for sigma in sigmas:
        wsum = blur(m, sigma)
        img = blur(norm, sigma) / np.maximum(wsum, 1e-6)
        good = cv2.erode((ok & (wsum > 0.98)).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        out.append((np.where(good, img, np.nan), cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=0.125),
                    cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)))
    return out


def test_the_pyramid_is_the_normalized_convolution_of_the_valid_pixels_on_its_bounding_box():
    rng = np.random.default_rng(5)
    tex = _skin(rng) * (0.7 + 0.3 * np.mgrid[0:480, 0:640][1] / 640.0)
    valid = np.zeros((480, 640), dtype=bool)
    valid[90:400, 150:520] = True  # the face
    valid[200:230, 300:360] = False  # a hole
    tex[valid & (rng.uniform(size=tex.shape) < 0.01)] = np.nan  # dropped pixels
    pyramid = texture_pyramid(tex, (4.0, 2.0, 1.0), 5.0, valid=valid)
    c0, r0 = pyramid.origin
    assert 0 < c0 < 150 and 0 < r0 < 90  # cropped to the valid box with a margin
    for level, (img, gx, gy) in enumerate(_reference_pyramid(tex, (4.0, 2.0, 1.0), 5.0, valid)):
        h, w = pyramid.images[level].shape
        ref = img[r0:r0 + h, c0:c0 + w]
        assert np.array_equal(np.isnan(pyramid.images[level]), np.isnan(ref))
        assert np.isnan(img).sum() == np.isnan(ref).sum() + (img.size - ref.size)  # nothing valid left out
        assert np.nanmax(np.abs(pyramid.images[level] - ref)) < 1e-6
        good = ~np.isnan(ref)
        assert np.abs(pyramid.grad_x[level][good] - gx[r0:r0 + h, c0:c0 + w][good]).max() < 1e-6
        assert np.abs(pyramid.grad_y[level][good] - gy[r0:r0 + h, c0:c0 + w][good]).max() < 1e-6


def test_a_valid_mask_of_another_shape_is_rejected():
    with pytest.raises(ValueError, match=r"valid: expected shape \(48, 64\)"):
        texture_pyramid(np.ones((48, 64)), (1.0,), 5.0, valid=np.ones((48, 60), dtype=bool))
