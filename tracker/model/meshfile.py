"""Reading and writing meshes and point clouds: Wavefront OBJ and PLY.

Small readers and writers for what the tracker exchanges with other tools:
triangle meshes (OBJ, PLY ascii / binary little and big endian) and point clouds (PLY vertices
only). Polygons are fan-triangulated.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["MeshFileError", "read_mesh", "read_ply", "write_obj", "write_ply"]


class MeshFileError(ValueError):
    """A mesh or point-cloud file that can't be read."""


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _fan(poly: list[int]) -> list[tuple[int, int, int]]:
    return [(poly[0], poly[k], poly[k + 1]) for k in range(1, len(poly) - 1)]


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    verts, faces = [], []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                if parts[0] == "v":
                    verts.append([float(p) for p in parts[1:4]])
                elif parts[0] == "f":
                    idx = [int(p.split("/")[0]) for p in parts[1:]]
                    idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                    faces.extend(_fan(idx))
            except ValueError as exc:
                raise MeshFileError(f"{path}: line {lineno}: can't parse {line.strip()!r}") from exc
    v = np.array(verts, dtype=np.float64).reshape(-1, 3)
    f = np.array(faces, dtype=np.int64).reshape(-1, 3)
    return v, f


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY file's vertices and (optional) faces.

    Returns
    -------
    vertices : (N, 3) float64, the x, y, z properties
    faces : (F, 3) int64, empty (0, 3) for a point cloud
    """
    path = Path(path)
    data = path.read_bytes()
    fmt, elements, body_start = _ply_header(path, data)
    if fmt == "ascii":
        return _read_ascii_body(data[body_start:].split(), elements)
    return _read_binary_body(data, body_start, elements, "<" if fmt == "binary_little_endian" else ">")


def _ply_header(path: Path, data: bytes) -> tuple[str, list[tuple[str, int, list]], int]:
    """A PLY file's format, its elements as ``(name, count, properties)`` and where its body starts.

    A property is ``("scalar", name, dtype)`` or ``("list", name, count dtype, item dtype)``.
    """
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshFileError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    body_start = data.index(b"\n", end) + 1
    fmt = None
    elements: list[tuple[str, int, list]] = []
    for line in header:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property" and elements and parts[1] == "list":
            elements[-1][2].append(("list", parts[4], _PLY_TYPES[parts[2]], _PLY_TYPES[parts[3]]))
        elif parts[0] == "property" and elements:
            elements[-1][2].append(("scalar", parts[2], _PLY_TYPES[parts[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshFileError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, body_start


def _read_ascii_body(tokens: list[bytes], elements) -> tuple[np.ndarray, np.ndarray]:
    """The vertices and (fan-triangulated) faces of an ascii PLY body split into tokens."""
    vertices = np.zeros((0, 3))
    faces = np.zeros((0, 3), dtype=np.int64)
    pos = 0
    for name, count, props in elements:
        if all(p[0] == "scalar" for p in props):
            n = len(props)
            arr = np.array(tokens[pos:pos + n * count], dtype=np.float64).reshape(count, n)
            pos += n * count
            if name == "vertex":
                names = [p[1] for p in props]
                vertices = arr[:, [names.index(c) for c in "xyz"]]
            continue
        rows = []
        for _ in range(count):
            row, pos = _ascii_list_row(tokens, pos, props)
            rows.extend(_fan(row))
        if name == "face":
            faces = np.array(rows, dtype=np.int64).reshape(-1, 3)
    return vertices, faces


def _ascii_list_row(tokens: list[bytes], pos: int, props) -> tuple[list[int], int]:
    """One ascii element with a list property from token ``pos``: the (last) list's items and the next
    token's position."""
    row = []
    for p in props:
        if p[0] == "scalar":
            pos += 1
        else:
            k = int(tokens[pos])
            row = [int(t) for t in tokens[pos + 1:pos + 1 + k]]
            pos += 1 + k
    return row, pos


def _read_binary_body(data: bytes, pos: int, elements, order: str) -> tuple[np.ndarray, np.ndarray]:
    """The vertices and (fan-triangulated) faces of a binary PLY body starting at byte ``pos``, byte order
    ``order`` ("<" or ">")."""
    vertices = np.zeros((0, 3))
    faces = np.zeros((0, 3), dtype=np.int64)
    for name, count, props in elements:
        if all(p[0] == "scalar" for p in props):
            dt = np.dtype([(p[1], order + p[2]) for p in props])
            arr = np.frombuffer(data, dtype=dt, count=count, offset=pos)
            pos += dt.itemsize * count
            if name == "vertex":
                vertices = np.stack([arr[c].astype(np.float64) for c in "xyz"], axis=1)
            continue
        rows, pos = _binary_list_rows(data, pos, count, props, order)
        if name == "face":
            faces = np.asarray(rows, dtype=np.int64).reshape(-1, 3)
    return vertices, faces


def _binary_list_rows(data: bytes, pos: int, count: int, props, order: str):
    """``count`` binary elements with a list property from byte ``pos``: the fan triangles of their (last)
    lists and the next element's position. One list property of triangles is read in one piece."""
    if len(props) == 1 and props[0][0] == "list":
        ct, it = np.dtype(order + props[0][2]), np.dtype(order + props[0][3])
        dt = np.dtype([("n", ct), ("i", it, (3,))])
        arr = np.frombuffer(data, dtype=dt, count=count, offset=pos)
        if count == 0 or np.all(arr["n"] == 3):
            return arr["i"].astype(np.int64), pos + dt.itemsize * count
    rows = []
    for _ in range(count):
        row = []
        for p in props:
            if p[0] == "scalar":
                pos += np.dtype(p[2]).itemsize
                continue
            ct, it = np.dtype(order + p[2]), np.dtype(order + p[3])
            k = int(np.frombuffer(data, ct, 1, pos)[0])
            pos += ct.itemsize
            row = np.frombuffer(data, it, k, pos).astype(int).tolist()
            pos += it.itemsize * k
        rows.extend(_fan(row))
    return rows, pos


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh from an OBJ or PLY file.

    Returns
    -------
    vertices : (N, 3) float64
    faces : (F, 3) int64
    """
    path = Path(path)
    if not path.is_file():
        raise MeshFileError(f"mesh {path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".obj":
        return _read_obj(path)
    if suffix == ".ply":
        return read_ply(path)
    raise MeshFileError(f"mesh {path}: expected an .obj or .ply file, got {suffix or 'no suffix'!r}")


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh as Wavefront OBJ (vertices in mm)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3) + 1
    with open(path, "w", encoding="ascii") as fh:
        fh.write("# facetrack tracked mesh, mm, camera frame\n")
        np.savetxt(fh, v, fmt="v %.5f %.5f %.5f")
        np.savetxt(fh, f, fmt="f %d %d %d")


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray | None = None) -> None:
    """Write vertices (and triangles, if given) as binary little-endian PLY."""
    v = np.ascontiguousarray(np.asarray(vertices, dtype="<f4").reshape(-1, 3))
    f = None if faces is None else np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(v)}",
              "property float x", "property float y", "property float z"]
    if f is not None:
        header += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(v.tobytes())
        if f is not None:
            rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
            rec["n"] = 3
            rec["i"] = f
            fh.write(rec.tobytes())
