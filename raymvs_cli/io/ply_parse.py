"""Parsing of PLY files (ascii and binary, either byte order): the header, the vertex columns and
face lists of any element layout, for :mod:`raymvs_cli.io.ply`'s readers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import RaymvsError

PLY_TYPES = {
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


# ---- reading -------------------------------------------------------------------------------
@dataclass
class Property:
    name: str
    dtype: str  # numpy type code without byte order, e.g. "f4"
    count_dtype: str | None = None  # set for list properties


@dataclass
class Element:
    name: str
    count: int
    properties: list[Property]

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype is not None for p in self.properties)


def parse_header(path: Path, data: bytes) -> tuple[str, list[Element], int]:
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
    elements: list[Element] = []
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
            elements.append(Element(tokens[1], count, []))
        elif tokens[0] == "property":
            if not elements:
                raise RaymvsError(f"{path}, header line {lineno}: property before any element")
            if len(tokens) == 5 and tokens[1] == "list":
                if tokens[2] not in PLY_TYPES or tokens[3] not in PLY_TYPES:
                    raise bad
                prop = Property(tokens[4], PLY_TYPES[tokens[3]], PLY_TYPES[tokens[2]])
            elif len(tokens) == 3 and tokens[1] in PLY_TYPES:
                prop = Property(tokens[2], PLY_TYPES[tokens[1]])
            else:
                raise bad
            elements[-1].properties.append(prop)
        else:
            raise bad
    if fmt is None:
        raise RaymvsError(f"{path}: PLY header has no 'format' line")
    return fmt, elements, body


def skip_list_element(path: Path, data: bytes, offset: int, element: Element, order: str) -> int:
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


def vertex_columns(path: Path, data: bytes, fmt: str, elements: list[Element], body: int):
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
            offset = skip_list_element(path, data, offset, element, order)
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


def colour_to_uint8(channel: np.ndarray) -> np.ndarray:
    if channel.dtype == np.uint8:
        return channel
    if channel.dtype == np.uint16:
        return (channel >> 8).astype(np.uint8)
    if channel.dtype.kind == "f":  # float colours are in [0, 1]
        return np.round(np.clip(channel, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.clip(channel, 0, 255).astype(np.uint8)


FACE_LISTS = ("vertex_indices", "vertex_index")


def face_lists(
    path: Path, data: bytes, fmt: str, elements: list[Element], body: int, index: int
) -> list[np.ndarray]:
    """The face element's vertex index lists, grouped as (F_k, k) arrays per polygon size k."""
    face = elements[index]
    lists = [p for p in face.properties if p.count_dtype is not None]
    chosen = [p for p in lists if p.name in FACE_LISTS] or lists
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
        return group_polygons(polys)

    order = "<" if fmt == "binary_little_endian" else ">"
    offset = body
    for element in elements[:index]:
        if element.has_lists:
            offset = skip_list_element(path, data, offset, element, order)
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
    return group_polygons(polys)


def group_polygons(polys: list) -> list[np.ndarray]:
    """Index lists -> one (F_k, k) int64 array per polygon size k."""
    sizes: dict[int, list] = {}
    for poly in polys:
        sizes.setdefault(len(poly), []).append(poly)
    return [np.asarray(v, dtype=np.int64).reshape(len(v), k) for k, v in sizes.items()]


def triangulate(groups: list[np.ndarray]) -> np.ndarray:
    """(F, 3) triangles of (F_k, k) polygons: a fan around each polygon's first vertex."""
    tris = [np.zeros((0, 3), np.int64)]
    for poly in groups:
        k = poly.shape[1]
        for i in range(1, k - 1):
            tris.append(np.stack([poly[:, 0], poly[:, i], poly[:, i + 1]], axis=1))
    return np.concatenate(tris)
