"""PLY point clouds: a fast binary writer and a reader for the PLYs met in practice.

The writer emits binary little-endian PLY from one numpy structured array::

    element vertex N
    property float x / y / z
    [property float nx / ny / nz]
    [property uchar red / green / blue]

The reader accepts ``ascii``, ``binary_little_endian`` and ``binary_big_endian`` files with any
extra vertex properties (alpha, quality, ...) and other elements (faces, edges, ...), which it
skips - e.g. the DTU ground-truth ``stl*_total.ply`` and open3d / MeshLab output. Only the vertex
positions, colours and normals are returned.

Triangle meshes: :func:`write_mesh_ply` adds ``element face F`` / ``property list uchar int
vertex_indices`` after the vertices; :func:`read_ply_mesh` returns the vertices as
:func:`read_ply` does plus the faces (polygons split into triangles) when the header declares a
non-empty ``face`` element.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import RaymvsError
from .atomic import atomic_write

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
_COLOUR_NAMES = (
    ("red", "green", "blue"),
    ("r", "g", "b"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
)
_NORMAL_NAMES = ("nx", "ny", "nz")


def write_ply(
    path: str | os.PathLike,
    xyz: np.ndarray,
    rgb: np.ndarray | None = None,
    normals: np.ndarray | None = None,
) -> None:
    """Write points (N, 3) with optional uint8 colours (N, 3) and normals (N, 3), atomically.

    Positions and normals are stored as float32, colours as uchar.
    """
    write_ply_chunks(path, [(xyz, rgb, normals)])


def write_ply_chunks(
    path: str | os.PathLike,
    chunks: Sequence[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]],
) -> int:
    """:func:`write_ply` of the concatenation of ``(xyz, rgb, normals)`` chunks (one per view,
    say) without concatenating them in memory; every chunk must have the same attributes.
    Returns the number of points written."""
    path = Path(path)
    if not chunks:
        chunks = [(np.zeros((0, 3), np.float32), None, None)]
    has_rgb, has_normals = chunks[0][1] is not None, chunks[0][2] is not None
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if has_normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if has_rgb:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for _, rgb, normals in chunks:
        if (rgb is not None) != has_rgb or (normals is not None) != has_normals:
            raise ValueError(f"write_ply {path}: chunks must all have the same attributes")
    records = [_vertex_bytes(path, *c, np.dtype(fields).itemsize) for c in chunks]
    n = sum(len(r) for r in records)
    header = ["ply", "format binary_little_endian 1.0", "comment written by raymvs"]
    header.append(f"element vertex {n}")
    type_names = {"<f4": "float", "u1": "uchar"}
    header += [f"property {type_names[t]} {name}" for name, t in fields]
    header.append("end_header")
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            for r in records:
                r.tofile(f)
    return n


def write_mesh_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    rgb: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    comments: Sequence[str] = (),
) -> None:
    """Write a triangle mesh as binary PLY, atomically.

    Args:
        vertices: (V, 3) positions (stored as float32).
        faces: (F, 3) vertex indices in [0, V) (stored as int32, one ``uchar 3`` count per face).
        rgb: optional (V, 3) uint8 vertex colours.
        normals: optional (V, 3) vertex normals (float32).
        comments: extra header comment lines (one line each; :func:`read_ply_comments`).
    """
    path = Path(path)
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"write_mesh_ply {path}: faces must be (F, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"write_mesh_ply {path}: face indices outside [0, {len(vertices)})")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    records = _vertex_bytes(path, vertices, rgb, normals, np.dtype(fields).itemsize)
    tris = np.empty(len(faces), dtype=np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    tris["n"] = 3
    tris["v"] = faces
    type_names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by raymvs"]
    for text in comments:
        if "\n" in text or "\r" in text or not text.isascii():
            raise ValueError(f"write_mesh_ply {path}: a comment must be one ASCII line")
        header.append(f"comment {text}")
    header.append(f"element vertex {len(records)}")
    header += [f"property {type_names[t]} {name}" for name, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            records.tofile(f)
            tris.tofile(f)


def _vertex_bytes(
    path: Path,
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    normals: np.ndarray | None,
    itemsize: int,
) -> np.ndarray:
    """(N, itemsize) uint8 vertex records: xyz, normals as float32, colours as uchar. One block
    copy per attribute (field-by-field assignment into a structured array is ~3x slower)."""
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"write_ply {path}: xyz must be (N, 3), got {xyz.shape}")
    n = xyz.shape[0]
    blocks = [xyz]
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != (n, 3):
            raise ValueError(f"write_ply {path}: normals must be ({n}, 3), got {normals.shape}")
        blocks.append(normals)
    blocks = [np.ascontiguousarray(b, dtype="<f4").view(np.uint8) for b in blocks]
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3):
            raise ValueError(f"write_ply {path}: rgb must be ({n}, 3), got {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise ValueError(f"write_ply {path}: rgb must be uint8, got {rgb.dtype}")
        blocks.append(np.ascontiguousarray(rgb))
    out = np.empty((n, itemsize), np.uint8)
    col = 0
    for b in blocks:
        out[:, col : col + b.shape[1]] = b
        col += b.shape[1]
    return out


# ---- reading -------------------------------------------------------------------------------
@dataclass
class _Property:
    name: str
    dtype: str  # numpy type code without byte order, e.g. "f4"
    count_dtype: str | None = None  # set for list properties


@dataclass
class _Element:
    name: str
    count: int
    properties: list[_Property]

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype is not None for p in self.properties)


def _parse_header(path: Path, data: bytes) -> tuple[str, list[_Element], int]:
    """(format, elements, offset of the body) of a PLY file."""
    if not data.startswith(b"ply"):
        raise RaymvsError(f"{path}: not a PLY file (does not start with 'ply')")
    end = data.find(b"end_header")
    if end < 0:
        raise RaymvsError(f"{path}: PLY header has no 'end_header'")
    body = end + len(b"end_header")
    if data[body : body + 2] == b"\r\n":
        body += 2
    elif data[body : body + 1] in (b"\n", b"\r", b" "):
        body += 1
    fmt = None
    elements: list[_Element] = []
    lines = data[:end].decode("latin-1").splitlines()
    for lineno, raw in enumerate(lines[1:], start=2):
        tokens = raw.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        bad = RaymvsError(f"{path}, header line {lineno}: cannot parse {raw.strip()!r}")
        if tokens[0] == "format":
            if len(tokens) < 2 or tokens[1] not in (
                "ascii",
                "binary_little_endian",
                "binary_big_endian",
            ):
                raise bad
            fmt = tokens[1]
        elif tokens[0] == "element":
            if len(tokens) != 3:
                raise bad
            try:
                count = int(tokens[2])
            except ValueError:
                raise bad from None
            elements.append(_Element(tokens[1], count, []))
        elif tokens[0] == "property":
            if not elements:
                raise RaymvsError(f"{path}, header line {lineno}: property before any element")
            if len(tokens) == 5 and tokens[1] == "list":
                if tokens[2] not in _PLY_TYPES or tokens[3] not in _PLY_TYPES:
                    raise bad
                prop = _Property(tokens[4], _PLY_TYPES[tokens[3]], _PLY_TYPES[tokens[2]])
            elif len(tokens) == 3 and tokens[1] in _PLY_TYPES:
                prop = _Property(tokens[2], _PLY_TYPES[tokens[1]])
            else:
                raise bad
            elements[-1].properties.append(prop)
        else:
            raise bad
    if fmt is None:
        raise RaymvsError(f"{path}: PLY header has no 'format' line")
    return fmt, elements, body


def _skip_list_element(path: Path, data: bytes, offset: int, element: _Element, order: str) -> int:
    """Offset just past a binary element that has list properties (e.g. faces)."""
    if element.count == 0:
        return offset
    props = element.properties
    # Fast path: a single list property with the same length on every row (triangle meshes).
    if len(props) == 1 and props[0].count_dtype is not None:
        cdt = np.dtype(order + props[0].count_dtype)
        idt = np.dtype(order + props[0].dtype)
        if offset + cdt.itemsize > len(data):
            raise RaymvsError(f"{path}: truncated PLY ({element.name} data missing)")
        first = int(np.frombuffer(data, cdt, count=1, offset=offset)[0])
        stride = cdt.itemsize + first * idt.itemsize
        end = offset + stride * element.count
        if end <= len(data):
            counts = np.ndarray(
                (element.count,), dtype=cdt, buffer=data, offset=offset, strides=(stride,)
            )
            if np.all(counts == first):
                return end
    for _ in range(element.count):
        for prop in props:
            if prop.count_dtype is None:
                offset += np.dtype(prop.dtype).itemsize
                continue
            cdt = np.dtype(order + prop.count_dtype)
            if offset + cdt.itemsize > len(data):
                raise RaymvsError(f"{path}: truncated PLY ({element.name} data)")
            n = int(np.frombuffer(data, cdt, count=1, offset=offset)[0])
            offset += cdt.itemsize + n * np.dtype(prop.dtype).itemsize
    if offset > len(data):
        raise RaymvsError(f"{path}: truncated PLY ({element.name} data)")
    return offset


def _vertex_columns(path: Path, data: bytes, fmt: str, elements: list[_Element], body: int):
    """{property name: 1-D array} of the vertex element."""
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise RaymvsError(f"{path}: PLY file has no 'vertex' element")
    vertex = elements[names.index("vertex")]
    if vertex.has_lists:
        raise RaymvsError(f"{path}: PLY vertex element has list properties (unsupported)")

    if fmt == "ascii":
        lines = data[body:].decode("latin-1").splitlines()
        lines = [line for line in lines if line.strip()]
        start = 0
        for element in elements[: names.index("vertex")]:
            start += element.count  # one line per item in ASCII PLY
        rows = lines[start : start + vertex.count]
        if len(rows) < vertex.count:
            raise RaymvsError(
                f"{path}: truncated PLY (vertex {len(rows)} of {vertex.count} lines present)"
            )
        nprops = len(vertex.properties)
        try:
            table = np.array([row.split()[:nprops] for row in rows], dtype=np.float64)
        except ValueError:
            raise RaymvsError(
                f"{path}: PLY vertex data has non-numeric or missing values"
            ) from None
        if table.shape != (vertex.count, nprops) and vertex.count > 0:
            raise RaymvsError(f"{path}: PLY vertex rows do not have {nprops} values each")
        table = table.reshape(vertex.count, nprops)
        return {
            p.name: table[:, i].astype(np.dtype(p.dtype)) for i, p in enumerate(vertex.properties)
        }

    order = "<" if fmt == "binary_little_endian" else ">"
    offset = body
    for element in elements[: names.index("vertex")]:
        if element.has_lists:
            offset = _skip_list_element(path, data, offset, element, order)
        else:
            itemsize = sum(np.dtype(p.dtype).itemsize for p in element.properties)
            offset += itemsize * element.count
    dtype = np.dtype([(p.name, order + p.dtype) for p in vertex.properties])
    if offset + dtype.itemsize * vertex.count > len(data):
        raise RaymvsError(
            f"{path}: truncated PLY (vertex data needs {dtype.itemsize * vertex.count} bytes, "
            f"{max(0, len(data) - offset)} present)"
        )
    table = np.frombuffer(data, dtype=dtype, count=vertex.count, offset=offset)
    return {p.name: table[p.name] for p in vertex.properties}


def _colour_to_uint8(channel: np.ndarray) -> np.ndarray:
    if channel.dtype == np.uint8:
        return channel
    if channel.dtype == np.uint16:
        return (channel >> 8).astype(np.uint8)
    if channel.dtype.kind == "f":  # float colours are in [0, 1]
        return np.round(np.clip(channel, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.clip(channel, 0, 255).astype(np.uint8)


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the vertices of a PLY file.

    Returns:
        ``{"xyz": float32 (N, 3)}`` plus ``"rgb"`` uint8 (N, 3) when the vertices have colours
        (red/green/blue, r/g/b or diffuse_*; float colours are taken as [0, 1]) and ``"normals"``
        float32 (N, 3) when they have nx/ny/nz.
    Raises:
        RaymvsError naming the file: not a PLY, bad header, no vertex x/y/z, truncated data.
    """
    path = Path(path)
    data = _read_bytes(path)
    fmt, elements, body = _parse_header(path, data)
    return _vertices(path, data, fmt, elements, body)


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise RaymvsError(f"{path}: cannot read PLY file ({exc.strerror or exc})") from exc


def _vertices(
    path: Path, data: bytes, fmt: str, elements: list[_Element], body: int
) -> dict[str, np.ndarray]:
    """The body of :func:`read_ply` once the file is read and its header parsed."""
    columns = _vertex_columns(path, data, fmt, elements, body)
    if not all(c in columns for c in ("x", "y", "z")):
        raise RaymvsError(f"{path}: PLY vertices have no x, y, z properties")
    out = {"xyz": np.stack([columns[c] for c in "xyz"], axis=1).astype(np.float32)}
    for names in _COLOUR_NAMES:
        if all(c in columns for c in names):
            out["rgb"] = np.stack([_colour_to_uint8(columns[c]) for c in names], axis=1)
            break
    if all(c in columns for c in _NORMAL_NAMES):
        out["normals"] = np.stack([columns[c] for c in _NORMAL_NAMES], axis=1).astype(np.float32)
    return out


# ---- meshes --------------------------------------------------------------------------------
def read_ply_comments(path: str | os.PathLike, limit: int = 1 << 20) -> list[str]:
    """The ``comment`` lines of a PLY header (text after ``comment ``), reading only the header
    (at most ``limit`` bytes). Raises RaymvsError for an unreadable file or a missing header."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(limit)
    except OSError as exc:
        raise RaymvsError(f"{path}: cannot read PLY file ({exc.strerror or exc})") from exc
    if not head.startswith(b"ply") or b"end_header" not in head:
        raise RaymvsError(f"{path}: not a PLY file (no header)")
    lines = head[: head.index(b"end_header")].decode("latin-1").splitlines()
    return [line[len("comment ") :].strip() for line in lines if line.startswith("comment ")]


_FACE_LISTS = ("vertex_indices", "vertex_index")


def read_ply_mesh(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a PLY file's vertices (as :func:`read_ply`) and, if it has any, its faces.

    Returns:
        :func:`read_ply`'s dict, plus ``"faces"``: int64 (F, 3) vertex indices when the header
        declares a ``face`` element with at least one face (polygons are split into triangles
        around their first vertex; faces with fewer than 3 vertices are dropped).
    Raises:
        RaymvsError naming the file: as :func:`read_ply`, or faces without a vertex index list,
        truncated face data, indices outside the vertex range.
    """
    path = Path(path)
    data = _read_bytes(path)
    fmt, elements, body = _parse_header(path, data)
    out = _vertices(path, data, fmt, elements, body)
    names = [e.name for e in elements]
    if "face" not in names or elements[names.index("face")].count == 0:
        return out
    polygons = _face_lists(path, data, fmt, elements, body, names.index("face"))
    faces = _triangulate(polygons)
    n = len(out["xyz"])
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        bad = int(faces.max() if faces.max() >= n else faces.min())
        raise RaymvsError(f"{path}: PLY face refers to vertex {bad} but there are {n} vertices")
    out["faces"] = faces
    return out


def _face_lists(
    path: Path, data: bytes, fmt: str, elements: list[_Element], body: int, index: int
) -> list[np.ndarray]:
    """The face element's vertex index lists, grouped as (F_k, k) arrays per polygon size k."""
    face = elements[index]
    lists = [p for p in face.properties if p.count_dtype is not None]
    chosen = [p for p in lists if p.name in _FACE_LISTS] or lists
    if not chosen:
        raise RaymvsError(f"{path}: PLY face element has no vertex index list")
    target = chosen[0].name
    if fmt == "ascii":
        lines = [line for line in data[body:].decode("latin-1").splitlines() if line.strip()]
        start = sum(e.count for e in elements[:index])
        rows = lines[start : start + face.count]
        if len(rows) < face.count:
            raise RaymvsError(f"{path}: truncated PLY (face {len(rows)} of {face.count} lines)")
        polys = []
        for row in rows:
            tokens, k = row.split(), 0
            try:
                for prop in face.properties:
                    if prop.count_dtype is None:
                        k += 1
                        continue
                    m = int(float(tokens[k]))
                    if prop.name == target:
                        polys.append([int(float(t)) for t in tokens[k + 1 : k + 1 + m]])
                        if len(polys[-1]) != m:
                            raise IndexError
                    k += 1 + m
            except (ValueError, IndexError):
                raise RaymvsError(
                    f"{path}: PLY face line {row.strip()[:40]!r} unreadable"
                ) from None
        return _group(polys)

    order = "<" if fmt == "binary_little_endian" else ">"
    offset = body
    for element in elements[:index]:
        if element.has_lists:
            offset = _skip_list_element(path, data, offset, element, order)
        else:
            offset += sum(np.dtype(p.dtype).itemsize for p in element.properties) * element.count
    # fast path: one list property, the same length on every row (triangle or quad meshes)
    if len(lists) == 1:
        prop = lists[0]
        cdt = np.dtype(order + prop.count_dtype)
        before = 0
        for p in face.properties:
            if p is prop:
                break
            before += np.dtype(p.dtype).itemsize
        if offset + before + cdt.itemsize > len(data):
            raise RaymvsError(f"{path}: truncated PLY (face data missing)")
        k = int(np.frombuffer(data, cdt, count=1, offset=offset + before)[0])
        fields = []
        for i, p in enumerate(face.properties):
            if p is prop:
                fields += [("count", cdt), ("index", np.dtype(order + p.dtype), (k,))]
            else:
                fields.append((f"_{i}", np.dtype(order + p.dtype)))
        row = np.dtype(fields)
        if offset + row.itemsize * face.count <= len(data):
            table = np.frombuffer(data, row, count=face.count, offset=offset)
            if np.all(table["count"] == k):
                return [table["index"].astype(np.int64).reshape(face.count, k)]
    # general rows: walk them one by one
    polys = []
    for _ in range(face.count):
        for p in face.properties:
            if p.count_dtype is None:
                offset += np.dtype(p.dtype).itemsize
                continue
            cdt, idt = np.dtype(order + p.count_dtype), np.dtype(order + p.dtype)
            if offset + cdt.itemsize > len(data):
                raise RaymvsError(f"{path}: truncated PLY (face data)")
            m = int(np.frombuffer(data, cdt, count=1, offset=offset)[0])
            offset += cdt.itemsize
            if offset + m * idt.itemsize > len(data):
                raise RaymvsError(f"{path}: truncated PLY (face data)")
            if p.name == target:
                polys.append(np.frombuffer(data, idt, count=m, offset=offset).astype(np.int64))
            offset += m * idt.itemsize
    return _group(polys)


def _group(polys: list) -> list[np.ndarray]:
    """Index lists -> one (F_k, k) int64 array per polygon size k."""
    sizes: dict[int, list] = {}
    for poly in polys:
        sizes.setdefault(len(poly), []).append(poly)
    return [np.asarray(v, dtype=np.int64).reshape(len(v), k) for k, v in sizes.items()]


def _triangulate(groups: list[np.ndarray]) -> np.ndarray:
    """(F, 3) triangles of (F_k, k) polygons: a fan around each polygon's first vertex."""
    tris = [np.zeros((0, 3), np.int64)]
    for poly in groups:
        k = poly.shape[1]
        for i in range(1, k - 1):
            tris.append(np.stack([poly[:, 0], poly[:, i], poly[:, i + 1]], axis=1))
    return np.concatenate(tris)
