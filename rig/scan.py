"""A decoded 3-D scan: the organized point cloud of one phase-shift set, and its files.

Files (shared/DESIGN.md):

* ``.npz``: ``xyz`` (H, W, 3) float32 mm, camera frame, NaN where invalid;
  ``texture`` (H, W) float32; ``quality`` (H, W) float32; and, beyond the
  fixed keys, ``mask``, ``wrapped_phase``, ``absolute_phase`` and ``status``
  (a JSON string). Written with ``np.savez_compressed``; no pickled objects.
* ``.ply``: the valid points, binary little-endian, one vertex per point with
  ``float x, y, z`` (mm, camera frame) as any PLY reader (trimesh, Open3D)
  expects, then ``float quality``, ``float texture`` and ``int row, col`` (the
  pixel of each point). Header comments carry the image size
  (``comment facetrack organized W H``) and the status as JSON
  (``comment facetrack status {...}``), so :func:`load_scan` restores the
  organized arrays. A PLY from elsewhere (no pixel indices) loads as a 1 x N
  "image" of points.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Scan", "ScanStatus", "ScanFileError", "load_scan"]


class ScanFileError(ValueError):
    """A scan file that can't be written or read."""


@dataclass(frozen=True)
class ScanStatus:
    """How the decoding of one set went.

    Attributes
    ----------
    ok : bool, a point cloud was produced (the marker anchored a component)
    marker_found : bool
    marker_pixel : (x, y) camera pixel of the marker centre, NaN when not found
    marker_score : float, 1 for a perfect cross, 0 for none (see rig.decode.marker)
    fringe_offset : int, ``k`` of ``absolute = unwrapped + 2 pi k`` for the anchored component
    n_points : int, valid points of the cloud
    n_usable : int, pixels with usable fringes (modulation above the threshold, not saturated)
    n_saturated : int, pixels where an image reached the saturation level (excluded)
    n_components : int, unwrapped components (before anchoring)
    n_components_dropped : int, components the marker could not anchor, dropped
    pixels_dropped : int, unwrapped pixels of the dropped components
    n_rejected : int, pixels the unwrapping refused (neighbours disagreed on their fringe order)
    n_marker_anchored : int, components anchored through a further cross of the marker (the
        surfaces the main cross and the links between components miss, such as the neck)
    n_contradicted : int, anchored components whose fringe order a cross of the marker contradicts
        (left out, or cut down to the part the crosses confirm; the warnings name each)
    pixels_contradicted : int, their pixels left out
    warnings : tuple of str, what went wrong or needs attention, in words
    """

    ok: bool = False
    marker_found: bool = False
    marker_pixel: tuple[float, float] = (math.nan, math.nan)
    marker_score: float = math.nan
    fringe_offset: int = 0
    n_points: int = 0
    n_usable: int = 0
    n_saturated: int = 0
    n_components: int = 0
    n_components_dropped: int = 0
    pixels_dropped: int = 0
    n_rejected: int = 0
    n_marker_anchored: int = 0
    n_contradicted: int = 0
    pixels_contradicted: int = 0
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def to_json(self) -> str:
        d = asdict(self)
        d["marker_pixel"] = [None if not math.isfinite(v) else v for v in self.marker_pixel]
        d["marker_score"] = None if not math.isfinite(self.marker_score) else self.marker_score
        d["warnings"] = list(self.warnings)
        return json.dumps(d, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> "ScanStatus":
        d = json.loads(text)
        if not isinstance(d, dict):
            raise ScanFileError(f"status: expected a JSON object, got {text[:60]!r}")
        known = {f for f in cls.__dataclass_fields__}
        d = {k: v for k, v in d.items() if k in known}
        if "marker_pixel" in d:
            d["marker_pixel"] = tuple(math.nan if v is None else float(v) for v in d["marker_pixel"])
        if d.get("marker_score", 0) is None:
            d["marker_score"] = math.nan
        if "warnings" in d:
            d["warnings"] = tuple(str(w) for w in d["warnings"])
        return cls(**d)


@dataclass(frozen=True)
class Scan:
    """One decoded phase-shift set, organized like the camera image.

    Attributes
    ----------
    xyz : (H, W, 3) float32, mm, camera frame (OpenCV: x right, y down, z forward); NaN where invalid
    texture : (H, W) float32, DN, the fringe-free image ``A + B`` (what a full-white projection
        would give; slightly darker inside the marker cross, whose modulation is lower)
    quality : (H, W) float32, DN, the fringe modulation ``B`` of each valid point (the phase noise
        is ``sqrt(2/3) sigma / B`` for camera noise ``sigma``); 0 where invalid
    mask : (H, W) bool, valid points
    wrapped_phase : (H, W) float32, rad, in [-pi, pi]
    absolute_phase : (H, W) float32, rad, NaN where invalid
    status : ScanStatus
    """

    xyz: np.ndarray
    texture: np.ndarray
    quality: np.ndarray
    mask: np.ndarray
    wrapped_phase: np.ndarray
    absolute_phase: np.ndarray
    status: ScanStatus

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the organized arrays."""
        return self.mask.shape

    @property
    def points(self) -> np.ndarray:
        """(N, 3) float32, mm: the valid points, in row-major pixel order."""
        return self.xyz[self.mask]

    def summary(self) -> str:
        """A few lines on what the decoding measured, for people."""
        s = self.status
        h, w = self.shape
        lines = []
        if s.ok:
            z = self.xyz[self.mask, 2]
            lines.append(f"scan {w}x{h}: {s.n_points} points ({100 * s.n_points / (w * h):.1f}% of the pixels), "
                         f"depth {float(z.min()):.1f}-{float(z.max()):.1f} mm")
        else:
            lines.append(f"scan {w}x{h}: NO POINT CLOUD")
        if s.marker_found:
            lines.append(f"marker at ({s.marker_pixel[0]:.1f}, {s.marker_pixel[1]:.1f}) px, score {s.marker_score:.2f}, "
                         f"fringe offset {s.fringe_offset}"
                         + (f"; its further crosses anchor {s.n_marker_anchored} more components"
                            if s.n_marker_anchored else ""))
        else:
            lines.append("marker NOT found")
        lines.append(f"usable fringes {s.n_usable} px, saturated {s.n_saturated} px, components {s.n_components} "
                     f"(dropped {s.n_components_dropped}: {s.pixels_dropped} px), rejected {s.n_rejected} px")
        lines.extend(f"warning: {m}" for m in s.warnings)
        return "\n".join(lines)

    def save(self, path: str | Path) -> None:
        """Write ``.npz`` (organized arrays) or ``.ply`` (valid points) by the suffix of ``path``."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix == ".npz":
            np.savez_compressed(path, xyz=self.xyz, texture=self.texture, quality=self.quality, mask=self.mask,
                                wrapped_phase=self.wrapped_phase, absolute_phase=self.absolute_phase,
                                status=np.array(self.status.to_json()))
        elif suffix == ".ply":
            _write_ply(self, path)
        else:
            raise ScanFileError(f"path: expected a .ply or .npz file name, got {path.name!r}")


# --------------------------------------------------------------------------- PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _write_ply(scan: Scan, path: Path) -> None:
    rows, cols = np.nonzero(scan.mask)
    n = rows.size
    vertex = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("quality", "<f4"),
                                ("texture", "<f4"), ("row", "<i4"), ("col", "<i4")])
    pts = scan.xyz[rows, cols]
    vertex["x"], vertex["y"], vertex["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    vertex["quality"] = scan.quality[rows, cols]
    vertex["texture"] = scan.texture[rows, cols]
    vertex["row"], vertex["col"] = rows, cols
    h, w = scan.shape
    header = "\n".join([
        "ply", "format binary_little_endian 1.0",
        "comment facetrack scan: x y z in mm, camera frame",
        f"comment facetrack organized {w} {h}",
        f"comment facetrack status {scan.status.to_json()}",
        f"element vertex {n}",
        "property float x", "property float y", "property float z",
        "property float quality", "property float texture", "property int row", "property int col",
        "end_header",
    ]) + "\n"
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vertex.tobytes())


def _read_ply(path: Path) -> Scan:
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ScanFileError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    nl = data.find(b"\n", end)
    header = data[:nl].decode("ascii", errors="replace").splitlines()
    body = data[nl + 1:]
    fmt = None
    organized = None
    status = ScanStatus()
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in header[1:]:
        words = line.split()
        if not words:
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "comment" and words[1:3] == ["facetrack", "organized"]:
            organized = (int(words[3]), int(words[4]))
        elif words[0] == "comment" and words[1:3] == ["facetrack", "status"]:
            status = ScanStatus.from_json(line.split("status", 1)[1].strip())
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise ScanFileError(f"{path}: property before any element")
            if words[1] == "list":
                elements[-1][2].append((words[-1], "list"))
            else:
                if words[1] not in _PLY_TYPES:
                    raise ScanFileError(f"{path}: unknown PLY property type {words[1]!r}")
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
    if fmt not in ("binary_little_endian", "ascii"):
        raise ScanFileError(f"{path}: expected a binary_little_endian or ascii PLY, got format {fmt!r}")
    if not elements or elements[0][0] != "vertex":
        raise ScanFileError(f"{path}: expected the vertex element first, got {[e[0] for e in elements]}")
    _, n, props = elements[0]
    if any(t == "list" for _, t in props):
        raise ScanFileError(f"{path}: list properties in the vertex element are not supported")
    names = [p for p, _ in props]
    if not {"x", "y", "z"} <= set(names):
        raise ScanFileError(f"{path}: the vertex element has no x, y, z properties (got {names})")
    if fmt == "binary_little_endian":
        dtype = np.dtype([(p, "<" + t) for p, t in props])
        if len(body) < n * dtype.itemsize:
            raise ScanFileError(f"{path}: truncated: {n} vertices need {n * dtype.itemsize} bytes, got {len(body)}")
        vertex = np.frombuffer(body, dtype=dtype, count=n)
    else:
        rows = body.decode("ascii").split("\n")[:n]
        table = np.array([r.split() for r in rows], dtype=np.float64).reshape(n, len(props))
        vertex = {p: table[:, i] for i, p in enumerate(names)}
    pts = np.stack([np.asarray(vertex["x"], np.float32), np.asarray(vertex["y"], np.float32),
                    np.asarray(vertex["z"], np.float32)], axis=1)
    q = np.asarray(vertex["quality"], np.float32) if "quality" in names else np.zeros(n, np.float32)
    tex = np.asarray(vertex["texture"], np.float32) if "texture" in names else np.full(n, np.nan, np.float32)
    if organized is not None and "row" in names and "col" in names:
        w, h = organized
        r = np.asarray(vertex["row"], np.int64)
        c = np.asarray(vertex["col"], np.int64)
        if n and (r.min() < 0 or c.min() < 0 or r.max() >= h or c.max() >= w):
            raise ScanFileError(f"{path}: pixel indices outside the {w}x{h} image")
    else:
        h, w = 1, n
        r = np.zeros(n, np.int64)
        c = np.arange(n)
    xyz = np.full((h, w, 3), np.nan, np.float32)
    quality = np.zeros((h, w), np.float32)
    texture = np.full((h, w), np.nan, np.float32)
    mask = np.zeros((h, w), bool)
    xyz[r, c] = pts
    quality[r, c] = q
    texture[r, c] = tex
    mask[r, c] = True
    nan = np.full((h, w), np.nan, np.float32)
    return Scan(xyz=xyz, texture=texture, quality=quality, mask=mask, wrapped_phase=nan,
                absolute_phase=nan.copy(), status=status)


def load_scan(path: str | Path) -> Scan:
    """Read a scan written by :meth:`Scan.save` (``.npz`` or ``.ply``), or a PLY point cloud.

    A PLY without facetrack's pixel indices loads as a 1 x N image of points; the
    phases, unknown then, are NaN.
    """
    path = Path(path)
    if not path.is_file():
        raise ScanFileError(f"scan file {path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return _read_ply(path)
    if suffix != ".npz":
        raise ScanFileError(f"scan file {path}: expected a .ply or .npz file")
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in ("xyz", "texture", "quality") if k not in z]
        if missing:
            raise ScanFileError(f"scan file {path}: missing arrays {', '.join(missing)}")
        xyz = np.asarray(z["xyz"], np.float32)
        if xyz.ndim != 3 or xyz.shape[2] != 3:
            raise ScanFileError(f"scan file {path}: xyz: expected (H, W, 3), got {xyz.shape}")
        h, w = xyz.shape[:2]
        mask = np.asarray(z["mask"], bool) if "mask" in z else np.isfinite(xyz).all(axis=2)
        nan = np.full((h, w), np.nan, np.float32)
        wrapped = np.asarray(z["wrapped_phase"], np.float32) if "wrapped_phase" in z else nan
        absolute = np.asarray(z["absolute_phase"], np.float32) if "absolute_phase" in z else nan.copy()
        status = ScanStatus.from_json(str(z["status"])) if "status" in z else ScanStatus(
            ok=bool(mask.any()), n_points=int(mask.sum()))
        texture = np.asarray(z["texture"], np.float32)
        quality = np.asarray(z["quality"], np.float32)
    for name, arr in (("texture", texture), ("quality", quality), ("mask", mask)):
        if arr.shape != (h, w):
            raise ScanFileError(f"scan file {path}: {name}: expected shape {(h, w)} like xyz, got {arr.shape}")
    return Scan(xyz=xyz, texture=texture, quality=quality, mask=mask, wrapped_phase=wrapped,
                absolute_phase=absolute, status=status)
