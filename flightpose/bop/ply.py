"""PLY meshes (BOP's models/obj_NNNNNN.ply): ASCII and binary little- or big-endian, read with numpy.

:func:`load_ply` returns a :class:`PlyMesh` (vertices, triangles, optional colours and normals); a file
it cannot parse raises :class:`PlyFormatError`, a :class:`~flightpose.bop.layout.BopFormatError` naming
the header line, element or row.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightpose.bop.layout import BopFormatError, BopMissingFileError


class PlyFormatError(BopFormatError):
    """A PLY mesh cannot be parsed."""


_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


@dataclass(frozen=True)
class PlyMesh:
    """A triangle mesh: vertices (N, 3) float64 mm; faces (M, 3) int64, colors (N, 3) uint8 RGB, or None."""

    vertices: np.ndarray
    faces: np.ndarray | None = None
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None


@dataclass
class _Element:
    name: str
    count: int
    props: list[tuple[str, str, str | None]] = field(default_factory=list)  # (name, dtype, list count dtype)


def _parse_ply_header(path: Path, raw: bytes) -> tuple[str, list[_Element], int]:
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PlyFormatError(path, "header", "'ply' magic ... 'end_header'", raw[:20])
    nl = raw.find(b"\n", end)
    body_start = len(raw) if nl < 0 else nl + 1
    fmt = None
    elements: list[_Element] = []
    for n, line in enumerate(raw[:end].decode("ascii", "replace").splitlines()[1:], start=2):
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        where = f"header line {n}"
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise PlyFormatError(
                    path, where, "format ascii | binary_little_endian | binary_big_endian", line
                )
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise PlyFormatError(path, where, "'element NAME COUNT'", line)
            elements.append(_Element(tok[1], int(tok[2])))
        elif tok[0] == "property":
            if not elements:
                raise PlyFormatError(path, where, "a property after an element", line)
            if len(tok) == 5 and tok[1] == "list" and tok[2] in _PLY_TYPES and tok[3] in _PLY_TYPES:
                elements[-1].props.append((tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]]))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1].props.append((tok[2], _PLY_TYPES[tok[1]], None))
            else:
                raise PlyFormatError(
                    path, where, "'property TYPE NAME' or 'property list TYPE TYPE NAME'", line
                )
        else:
            raise PlyFormatError(path, where, "format / element / property / comment", line)
    if fmt is None:
        raise PlyFormatError(path, "header", "a 'format' line", "none")
    return fmt, elements, body_start


def _read_binary_element(path: Path, el: _Element, buf: bytes, pos: int, order: str) -> tuple[dict, int]:
    if all(c is None for _, _, c in el.props):
        dtype = np.dtype([(name, order + dt) for name, dt, _ in el.props])
        need = dtype.itemsize * el.count
        if pos + need > len(buf):
            raise PlyFormatError(
                path, f"element {el.name}", f"{el.count} rows ({need} bytes)", f"{len(buf) - pos} bytes left"
            )
        arr = np.frombuffer(buf, dtype=dtype, count=el.count, offset=pos)
        return {name: arr[name] for name, _, _ in el.props}, pos + need
    if len(el.props) == 1 and el.count > 0:
        # The common face layout: one list property. Try the fixed-length fast path first.
        name, dt, cdt = el.props[0]
        csize = np.dtype(cdt).itemsize
        if pos + csize > len(buf):
            raise PlyFormatError(path, f"element {el.name}", f"{el.count} rows", "end of file")
        k = int(np.frombuffer(buf, order + cdt, 1, pos)[0])
        row = np.dtype([("n", order + cdt), ("v", order + dt, (k,))])
        if pos + row.itemsize * el.count <= len(buf):
            arr = np.frombuffer(buf, row, el.count, pos)
            if np.all(arr["n"] == k):
                return {name: arr["v"].astype(np.int64)}, pos + row.itemsize * el.count
    out: dict[str, list] = {name: [] for name, _, _ in el.props}
    for r in range(el.count):
        for name, dt, cdt in el.props:
            try:
                if cdt is None:
                    out[name].append(np.frombuffer(buf, order + dt, 1, pos)[0])
                    pos += np.dtype(dt).itemsize
                else:
                    k = int(np.frombuffer(buf, order + cdt, 1, pos)[0])
                    pos += np.dtype(cdt).itemsize
                    out[name].append(np.frombuffer(buf, order + dt, k, pos).astype(np.int64))
                    pos += k * np.dtype(dt).itemsize
            except ValueError:
                raise PlyFormatError(
                    path, f"element {el.name} row {r}", "a complete row", "end of file"
                ) from None
    return {
        name: (out[name] if cdt is not None else np.asarray(out[name], dt)) for name, dt, cdt in el.props
    }, pos


def _read_ascii_elements(path: Path, elements: list[_Element], text: str) -> dict[str, dict]:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    data: dict[str, dict] = {}
    i = 0
    for el in elements:
        if i + el.count > len(lines):
            raise PlyFormatError(
                path, f"element {el.name}", f"{el.count} rows", f"{len(lines) - i} rows left"
            )
        rows = lines[i : i + el.count]
        i += el.count
        if all(c is None for _, _, c in el.props):
            try:
                arr = np.array([r.split() for r in rows], dtype=np.float64).reshape(el.count, len(el.props))
            except ValueError:
                bad = next((j for j, r in enumerate(rows) if len(r.split()) != len(el.props)), 0)
                raise PlyFormatError(
                    path, f"element {el.name} row {bad}", f"{len(el.props)} numbers", rows[bad]
                ) from None
            data[el.name] = {name: arr[:, j].astype(dt) for j, (name, dt, _) in enumerate(el.props)}
            continue
        cols: dict[str, list] = {name: [] for name, _, _ in el.props}
        for r, row in enumerate(rows):
            tok = row.split()
            p = 0
            try:
                for name, _dt, cdt in el.props:
                    if cdt is None:
                        cols[name].append(float(tok[p]))
                        p += 1
                    else:
                        k = int(tok[p])
                        vals = tok[p + 1 : p + 1 + k]
                        if len(vals) != k:
                            raise IndexError
                        cols[name].append(np.array(vals, dtype=np.int64))
                        p += 1 + k
            except (IndexError, ValueError):
                raise PlyFormatError(
                    path, f"element {el.name} row {r}", "values matching the header", row
                ) from None
        data[el.name] = {
            name: (cols[name] if cdt is not None else np.asarray(cols[name], dt))
            for name, dt, cdt in el.props
        }
    return data


def _triangles(path: Path, polygons) -> np.ndarray:
    if isinstance(polygons, np.ndarray) and polygons.ndim == 2:
        if polygons.shape[1] == 3:
            return polygons.astype(np.int64)
        polygons = list(polygons)
    tris = []
    for f, poly in enumerate(polygons):
        if len(poly) < 3:
            raise PlyFormatError(path, f"face {f}", "at least 3 vertex indices", len(poly))
        tris.extend((poly[0], poly[j], poly[j + 1]) for j in range(1, len(poly) - 1))  # fan
    return np.asarray(tris, np.int64).reshape(-1, 3)


def load_ply(path: str | Path) -> PlyMesh:
    """Read a PLY mesh (ASCII, binary little- or big-endian) with numpy.

    Returns vertices (x, y, z), faces as triangles (polygons fan-triangulated), optional vertex colours
    (red, green, blue) and normals (nx, ny, nz). Units are the file's (BOP: mm).
    """
    path = Path(path)
    if not path.is_file():
        raise BopMissingFileError(path)
    raw = path.read_bytes()
    fmt, elements, body = _parse_ply_header(path, raw)
    if fmt == "ascii":
        data = _read_ascii_elements(path, elements, raw[body:].decode("ascii", "replace"))
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        data, pos = {}, body
        for el in elements:
            data[el.name], pos = _read_binary_element(path, el, raw, pos, order)
    vertex = data.get("vertex")
    if vertex is None or not all(k in vertex for k in "xyz"):
        raise PlyFormatError(path, "element vertex", "properties x, y, z", sorted(vertex or {}))
    vertices = np.stack([np.asarray(vertex[k], np.float64) for k in "xyz"], axis=1)
    if not np.all(np.isfinite(vertices)):
        raise PlyFormatError(path, "element vertex", "finite coordinates", "NaN or infinity")
    colors = normals = faces = None
    if all(k in vertex for k in ("red", "green", "blue")):
        colors = np.stack([np.asarray(vertex[k]) for k in ("red", "green", "blue")], axis=1)
        colors = colors * 255 if colors.dtype.kind == "f" and colors.max(initial=0) <= 1.0 else colors
        colors = np.clip(colors, 0, 255).astype(np.uint8)
    if all(k in vertex for k in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(vertex[k], np.float64) for k in ("nx", "ny", "nz")], axis=1)
    face = data.get("face")
    if face:
        key = (
            "vertex_indices"
            if "vertex_indices" in face
            else ("vertex_index" if "vertex_index" in face else None)
        )
        if key is None:
            raise PlyFormatError(path, "element face", "a list property vertex_indices", sorted(face))
        faces = _triangles(path, face[key])
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise PlyFormatError(
                path,
                "element face",
                f"vertex indices in [0, {len(vertices) - 1}]",
                f"[{faces.min()}, {faces.max()}]",
            )
    return PlyMesh(vertices, faces, colors, normals)
