"""The generic face, built in code from an analytic height field.

The face is a smooth height field over an elliptical domain (about 140 mm
wide and 190 mm tall, forehead to under the chin) with the forms that drive
tracking: the forehead and brow ridges, eye sockets with the eyeballs, the nose
(bridge, tip, alae), cheekbones, the maxilla, the upper and lower lips with the
mouth line, the mentolabial sulcus and the chin. It is sampled on a hexagonal
grid of about 1.05K nodes (4.8 mm apart), the coarse mesh of the hierarchy;
two Loop subdivisions give the ~16K-node fine mesh.

The model frame is the camera's convention with the face looking at the
camera: x to the image right (the subject's left), y down, z away from the
camera (into the face); millimetres, origin between the eyes at the depth of
the cheeks. Landmarks follow the iBUG-68 numbering (1-based), with the
subject's right side (iBUG 1-17 start, 18-22, 37-42, 49) at negative x.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay

__all__ = [
    "GENERIC_SPACING_MM",
    "generic_height",
    "generic_landmarks_2d",
    "generic_regions",
    "generic_coarse_mesh",
    "REGION_NAMES",
]

GENERIC_SPACING_MM = 4.8
_DOMAIN_CENTER_Y = 10.0  # "up" coordinate of the domain ellipse's centre
_DOMAIN_A = 70.0  # half width
_DOMAIN_B = 95.0  # half height

REGION_NAMES = (
    "rigid",
    "forehead",
    "brow_right",
    "brow_left",
    "eyelid_right",
    "eyelid_left",
    "nose",
    "cheek_right",
    "cheek_left",
    "upper_lip",
    "lower_lip",
    "jaw",
)


def _gauss(x, y, cx, cy, sx, sy, amp):
    return amp * np.exp(-(((x - cx) / sx) ** 2) - ((y - cy) / sy) ** 2)


def generic_height(x: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Protrusion of the generic face towards the camera.

    Parameters
    ----------
    x : array, mm, to the image right
    up : array, mm, upwards (``-y`` of the model frame)

    Returns
    -------
    array of the same shape, mm: how far the skin stands out towards the
    camera (``z = -height`` in the model frame).
    """
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(up, dtype=np.float64)
    h = 62.0 * (np.sqrt(np.clip(1.0 - (x / 90.0) ** 2, 0.02, 1.0)) - 1.0)
    h += 34.0 * (np.sqrt(np.clip(1.0 - ((u - 5.0) / 140.0) ** 2, 0.02, 1.0)) - 1.0)
    # Nose: a ridge from the nasion (up=31) to the tip (up=-5), its columella and alae.
    t = np.clip((31.0 - u) / 36.0, 0.0, 1.0)
    amp = np.where(u >= 31.0, 6.0 * np.exp(-(((u - 31.0) / 9.0) ** 2)),
                   np.where(u >= -5.0, 6.0 + 19.0 * t ** 1.6, 25.0 * np.exp(-(((u + 5.0) / 5.5) ** 2))))
    width = np.where(u >= -5.0, 5.5 + 4.5 * t, 10.0 - 0.4 * np.clip(-5.0 - u, 0, 10))
    h += amp * np.exp(-((x / width) ** 2))
    h += _gauss(x, u, 0.0, -4.0, 6.0, 5.0, 2.5)
    for s in (-1.0, 1.0):
        h += _gauss(x, u, s * 13.5, -8.5, 5.5, 5.0, 8.0)  # alae
        h += _gauss(x, u, s * 31.0, 30.0, 14.0, 9.5, -10.0)  # eye socket
        h += _gauss(x, u, s * 31.0, 29.5, 9.5, 5.5, 5.0)  # eyeball under the lids
        h += _gauss(x, u, s * 29.0, 44.0, 20.0, 6.0, 4.5)  # brow ridge
        h += _gauss(x, u, s * 43.0, 12.0, 16.0, 13.0, 7.0)  # cheekbone
        h += _gauss(x, u, s * 30.0, -22.0, 7.0, 14.0, -1.5)  # nasolabial groove
    h += _gauss(x, u, 0.0, 40.0, 9.0, 8.0, 3.0)  # glabella
    h += _gauss(x, u, 0.0, -30.0, 29.0, 19.0, 9.0)  # maxilla and mandible under the lips
    h += _gauss(x, u, 0.0, -24.5, 19.0, 6.0, 6.0)  # upper lip
    h += _gauss(x, u, 0.0, -37.0, 16.0, 5.5, 5.5)  # lower lip
    h += -2.5 * np.exp(-((x / 21.0) ** 4) - ((u + 30.5) / 1.8) ** 2)  # mouth line
    h += _gauss(x, u, 0.0, -47.0, 15.0, 4.0, -3.0)  # mentolabial sulcus
    h += _gauss(x, u, 0.0, -63.0, 18.0, 11.0, 7.5)  # chin
    return h


def generic_landmarks_2d() -> dict[int, tuple[float, float]]:
    """iBUG-68 landmark positions on the generic face, as (x, up) in mm."""
    lm: dict[int, tuple[float, float]] = {}
    for k in range(17):  # jaw line, from the subject's right ear to the left
        s = -1.0 + 2.0 * k / 16.0
        lm[1 + k] = (66.0 * np.sin(s * np.pi / 2), -80.0 + 105.0 * (1.0 - np.cos(s * np.pi / 2)))
    right_brow = [(-52.0, 41.0), (-44.0, 46.0), (-35.0, 48.0), (-25.0, 48.0), (-15.0, 46.0)]
    for k, p in enumerate(right_brow):
        lm[18 + k] = p
        lm[27 - k] = (-p[0], p[1])
    for k, up in enumerate((31.0, 19.0, 7.0, -5.0)):
        lm[28 + k] = (0.0, up)
    for k, p in enumerate([(-11.0, -12.0), (-6.0, -14.0), (0.0, -15.0), (6.0, -14.0), (11.0, -12.0)]):
        lm[32 + k] = p
    right_eye = [(-45.0, 29.0), (-37.0, 33.0), (-25.0, 33.0), (-17.0, 29.0), (-25.0, 26.0), (-37.0, 26.0)]
    left_eye = [(17.0, 29.0), (25.0, 33.0), (37.0, 33.0), (45.0, 29.0), (37.0, 26.0), (25.0, 26.0)]
    for k in range(6):
        lm[37 + k] = right_eye[k]
        lm[43 + k] = left_eye[k]
    outer = [(-25.0, -31.0), (-16.0, -26.0), (-6.0, -23.0), (0.0, -24.0), (6.0, -23.0), (16.0, -26.0),
             (25.0, -31.0), (16.0, -36.0), (7.0, -39.0), (0.0, -40.0), (-7.0, -39.0), (-16.0, -36.0)]
    for k, p in enumerate(outer):
        lm[49 + k] = p
    inner = [(-21.0, -31.0), (-8.0, -29.5), (0.0, -29.5), (8.0, -29.5), (21.0, -31.0), (8.0, -32.0),
             (0.0, -32.0), (-8.0, -32.0)]
    for k, p in enumerate(inner):
        lm[61 + k] = p
    return {k: (float(x), float(u)) for k, (x, u) in lm.items()}


def generic_regions(x: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Region label (index into :data:`REGION_NAMES`) of points (x, up) on the generic face."""
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(up, dtype=np.float64)
    label = np.zeros(x.shape, dtype=np.int64)  # rigid
    name = {n: i for i, n in enumerate(REGION_NAMES)}
    side_left = x > 0
    cheek = (u < 24.0) & (u >= -34.0) & (np.abs(x) >= 10.0)
    label[cheek & ~side_left] = name["cheek_right"]
    label[cheek & side_left] = name["cheek_left"]
    label[u < -34.0] = name["jaw"]
    nose = (u >= -17.0) & (u < 34.0) & (np.abs(x) < 7.0 + (34.0 - u) / 51.0 * 13.0)
    label[nose] = name["nose"]
    upper_lip = (u >= -31.0) & (u < -17.0) & (np.abs(x) < 27.0)
    label[upper_lip] = name["upper_lip"]
    lower_lip = (u < -31.0) & (u >= -44.0) & (np.abs(x) < 27.0)
    label[lower_lip] = name["lower_lip"]
    for s, n in ((-1.0, "eyelid_right"), (1.0, "eyelid_left")):
        lid = ((x - s * 31.0) / 17.0) ** 2 + ((u - 33.0) / 7.0) ** 2 < 1.0
        label[lid & (u >= 29.0)] = name[n]
    brow = (u >= 38.0) & (u < 56.0) & (np.abs(x) >= 6.0)
    label[brow & ~side_left] = name["brow_right"]
    label[brow & side_left] = name["brow_left"]
    label[u >= 56.0] = name["forehead"]
    return label


def generic_coarse_mesh(spacing: float = GENERIC_SPACING_MM) -> tuple[np.ndarray, np.ndarray]:
    """The coarse generic face mesh.

    Parameters
    ----------
    spacing : float, mm
        Node spacing of the hexagonal grid (4.8 mm gives about 1.05K nodes).

    Returns
    -------
    vertices : (N, 3) float64, mm, model frame
    faces : (F, 3) int64, counter-clockwise seen from the camera (normals
        point towards the camera, -z)
    """
    dy = spacing * np.sqrt(3.0) / 2.0
    ups = np.arange(-_DOMAIN_B, _DOMAIN_B + dy, dy) + _DOMAIN_CENTER_Y
    pts = []
    for r, u in enumerate(ups):
        xs = np.arange(-_DOMAIN_A - spacing, _DOMAIN_A + spacing, spacing) + (spacing / 2.0 if r % 2 else 0.0)
        pts.append(np.stack([xs, np.full_like(xs, u)], axis=1))
    pts = np.concatenate(pts)
    inside = (pts[:, 0] / _DOMAIN_A) ** 2 + ((pts[:, 1] - _DOMAIN_CENTER_Y) / _DOMAIN_B) ** 2 <= 1.0
    pts = pts[inside]
    tri = Delaunay(pts).simplices
    # Drop the hull's slivers: keep triangles whose edges are all grid edges.
    e = np.stack([np.linalg.norm(pts[tri[:, a]] - pts[tri[:, b]], axis=1)
                  for a, b in ((0, 1), (1, 2), (2, 0))], axis=1)
    tri = tri[e.max(axis=1) < 1.2 * spacing]
    used = np.unique(tri)
    remap = np.full(len(pts), -1)
    remap[used] = np.arange(len(used))
    pts = pts[used]
    tri = remap[tri]
    # Orientation: counter-clockwise in (x, up) = clockwise in (x, y-down) -> normal towards -z.
    a, b, c = (pts[tri[:, k]] for k in range(3))
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = np.where((cross < 0)[:, None], tri[:, [0, 2, 1]], tri)
    vertices = np.stack([pts[:, 0], -pts[:, 1], -generic_height(pts[:, 0], pts[:, 1])], axis=1)
    # In (x, y-down, z-into-face) the winding that is CCW in (x, up) gives normals towards -z.
    return vertices, tri.astype(np.int64)
