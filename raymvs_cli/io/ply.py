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
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RaymvsError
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
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RaymvsError(f"{path}: cannot read PLY file ({exc.strerror or exc})") from exc
    fmt, elements, body = _parse_header(path, data)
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
