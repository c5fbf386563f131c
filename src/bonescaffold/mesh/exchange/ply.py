"""PLY in: ASCII, binary little-endian and binary big-endian, format 1.0.

PLY has no unit field: coordinates are read as the caller's unit. Vertices come from the
``vertex`` element (``x``, ``y``, ``z``), faces from the index list of the ``face`` element
(``vertex_indices``, ``vertex_index`` or its only list), polygons fan-triangulated. Other
elements and properties are parsed (the layout of later data depends on them) and dropped;
ASCII numbers are rounded to their declared type, as a binary file stores them.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from ...errors import InputError
from .common import MAX_INDEX, fan

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}

# One PLY property: (name, value dtype, list-length dtype or None for a scalar).
_PlyProperty = tuple[str, str, str | None]
# One element: (name, count, properties).
_PlyElement = tuple[str, int, list[_PlyProperty]]
# Parsed values: scalar -> (n,) float64; list -> (lengths (n,), concatenated values).
_PlyColumn = np.ndarray | tuple[np.ndarray, np.ndarray]


def read_ply(data: bytes, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """PLY, ASCII or binary, any extra elements and properties, polygons of any size.

    Every element is parsed (the layout of the later ones depends on the earlier ones), so
    a truncated file or data after the last element is reported instead of misread.
    """
    fmt, elements, start = _ply_header(data, path)
    parsed: dict[str, dict[str, _PlyColumn]] = {}
    if fmt == "ascii":
        try:
            values = np.array(data[start:].split(), dtype=np.float64)
        except ValueError:
            raise InputError(
                "not a valid PLY file: ASCII data that is not a number", path
            ) from None
        pos = 0
        for element in elements:
            columns, pos = _ply_ascii_element(values, pos, element, path)
            parsed[element[0]] = _as_declared(columns, element[2])
        if pos != len(values):
            raise InputError(
                f"not a valid PLY file: {len(values) - pos} values after the last element",
                path,
            )
    else:
        pos = start
        for element in elements:
            parsed[element[0]], pos = _ply_binary_element(data, pos, element, fmt, path)
        if data[pos:].strip():
            raise InputError(
                f"not a valid PLY file: {len(data) - pos} bytes after the last element", path
            )
    return _ply_mesh(parsed, path)


def _as_declared(
    columns: dict[str, _PlyColumn], props: list[_PlyProperty]
) -> dict[str, _PlyColumn]:
    """ASCII numbers as the declared type holds them ("property float x" -> float32), so an
    ASCII file and its binary twin give the same mesh (and the same as trimesh)."""
    for prop, value_type, count_type in props:
        if count_type is None and value_type == "f4" and prop in columns:
            columns[prop] = columns[prop].astype(np.float32).astype(np.float64)
    return columns


def _ply_header(data: bytes, path: Path) -> tuple[str, list[_PlyElement], int]:
    """Format ("ascii" or a byte order "<" / ">"), elements, and where the data starts."""
    end = data.find(b"end_header")
    if not re.match(rb"ply\r?\n", data) or end < 0:
        raise InputError("not a valid PLY file: no 'ply' ... 'end_header' header", path)
    newline = data.find(b"\n", end)
    start = len(data) if newline < 0 else newline + 1
    fmt = None
    elements: list[_PlyElement] = []
    lines = data[:end].decode("ascii", errors="replace").splitlines()[1:]
    for lineno, line in enumerate(lines, 2):
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format" and len(tok) == 3 and tok[1] in _PLY_FORMATS and tok[2] == "1.0":
            fmt = "ascii" if tok[1] == "ascii" else _PLY_FORMATS[tok[1]]
        elif tok[0] == "element" and len(tok) == 3 and tok[2].isdigit():
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements and len(tok) == 3 and tok[1] in _PLY_TYPES:
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]], None))
        elif (
            tok[0] == "property" and elements and len(tok) == 5 and tok[1] == "list"
            and tok[2] in _PLY_TYPES and tok[3] in _PLY_TYPES
        ):  # fmt: skip
            elements[-1][2].append((tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]]))
        else:
            raise InputError(f"not a valid PLY file: header line {lineno} {line.strip()!r}", path)
    if fmt is None:
        raise InputError("not a valid PLY file: no 'format' line", path)
    return fmt, elements, start


def _ply_truncated(element: str, path: Path) -> InputError:
    return InputError(f"truncated PLY: the data ends inside element {element!r}", path)


def _list_length(value: float, element: str, path: Path) -> int:
    if not np.isfinite(value) or value < 0 or value != int(value):
        raise InputError(f"not a valid PLY file: list length {value:g} in {element!r}", path)
    return int(value)


def _ply_ascii_element(
    values: np.ndarray, pos: int, element: _PlyElement, path: Path
) -> tuple[dict[str, _PlyColumn], int]:
    """Parse one element from the flat ASCII values; fast path when every row has the
    layout of the first one (the usual all-triangles face element)."""
    name, n, props = element
    if n == 0 or not props:  # an element without properties holds no data
        return {}, pos
    widths, p = [], pos
    for _, _, count_type in props:
        if p >= len(values):
            raise _ply_truncated(name, path)
        w = 1 if count_type is None else 1 + _list_length(values[p], name, path)
        widths.append(w)
        p += w
    row = p - pos
    fit = min(n, (len(values) - pos) // row)
    block = values[pos : pos + fit * row].reshape(fit, row)
    columns = _uniform_columns(block, props, widths)
    if columns is not None:
        if fit == n:
            return columns, pos + n * row
        # The rows left need at least one value per property: catch truncation without
        # the slow row-by-row walk.
        if (n - fit) * len(props) > len(values) - pos - fit * row:
            raise _ply_truncated(name, path)
    return _ply_ascii_rows(values, pos, element, path)


def _uniform_columns(
    block: np.ndarray, props: list[_PlyProperty], widths: list[int]
) -> dict[str, _PlyColumn] | None:
    """Columns of an (n, row) block, or None if some row's list lengths differ from row 0
    (if every row's lengths match row 0, every row has row 0's layout, by induction)."""
    columns: dict[str, _PlyColumn] = {}
    c = 0
    for (prop, _, count_type), w in zip(props, widths, strict=True):
        if count_type is None:
            columns[prop] = block[:, c]
        else:
            if not np.all(block[:, c] == w - 1):
                return None
            lengths = np.full(len(block), w - 1, dtype=np.int64)
            columns[prop] = (lengths, block[:, c + 1 : c + w].ravel())
        c += w
    return columns


def _ply_ascii_rows(
    values: np.ndarray, pos: int, element: _PlyElement, path: Path
) -> tuple[dict[str, _PlyColumn], int]:
    """Row-by-row fallback for lists whose length varies (mixed triangles and quads)."""
    name, n, props = element
    scalars: dict[str, list[float]] = {p[0]: [] for p in props if p[2] is None}
    lists: dict[str, tuple[list[int], list[np.ndarray]]] = {
        p[0]: ([], []) for p in props if p[2] is not None
    }
    size = len(values)
    for _ in range(n):
        for prop, _, count_type in props:
            if pos >= size:
                raise _ply_truncated(name, path)
            if count_type is None:
                scalars[prop].append(values[pos])
                pos += 1
                continue
            k = _list_length(values[pos], name, path)
            if pos + 1 + k > size:
                raise _ply_truncated(name, path)
            lists[prop][0].append(k)
            lists[prop][1].append(values[pos + 1 : pos + 1 + k])
            pos += 1 + k
    columns: dict[str, _PlyColumn] = {k: np.array(v) for k, v in scalars.items()}
    for k, (lengths, parts) in lists.items():
        columns[k] = (np.array(lengths, dtype=np.int64), np.concatenate(parts))
    return columns, pos


def _ply_binary_element(
    data: bytes, pos: int, element: _PlyElement, order: str, path: Path
) -> tuple[dict[str, _PlyColumn], int]:
    """Parse one binary element; a structured dtype when every row has row 0's layout."""
    name, n, props = element
    if n == 0 or not props:  # an element without properties holds no data
        return {}, pos
    fields, lengths, p = [], [], pos
    for i, (_, value_type, count_type) in enumerate(props):
        if count_type is None:
            fields.append((f"s{i}", order + value_type))
            p += np.dtype(value_type).itemsize
            lengths.append(None)
            continue
        ct = np.dtype(order + count_type)
        if p + ct.itemsize > len(data):
            raise _ply_truncated(name, path)
        k = _list_length(float(np.frombuffer(data, ct, 1, p)[0]), name, path)
        if p + ct.itemsize + k * np.dtype(value_type).itemsize > len(data):
            raise _ply_truncated(name, path)  # not even the first row fits
        fields.append((f"c{i}", ct))
        if k:
            fields.append((f"v{i}", order + value_type, (k,)))
        p += ct.itemsize + k * np.dtype(value_type).itemsize
        lengths.append(k)
    row = np.dtype(fields)
    fit = min(n, (len(data) - pos) // row.itemsize)
    rec = np.frombuffer(data, row, fit, pos)
    if all(k is None or np.all(rec[f"c{i}"] == k) for i, k in enumerate(lengths)):
        if fit == n:
            return _binary_columns(rec, props, lengths), pos + n * row.itemsize
        # Smallest possible row: scalars plus empty lists. Catches truncation without
        # the slow row-by-row walk.
        smallest = sum(np.dtype(c or v).itemsize for _, v, c in props)
        if (n - fit) * smallest > len(data) - pos - fit * row.itemsize:
            raise _ply_truncated(name, path)
    return _ply_binary_rows(data, pos, element, order, path)


def _binary_columns(
    rec: np.ndarray, props: list[_PlyProperty], lengths: list[int | None]
) -> dict[str, _PlyColumn]:
    columns: dict[str, _PlyColumn] = {}
    for i, ((prop, _, _), k) in enumerate(zip(props, lengths, strict=True)):
        if k is None:
            columns[prop] = rec[f"s{i}"].astype(np.float64)
        else:
            flat = rec[f"v{i}"].ravel() if k else np.zeros(0)
            columns[prop] = (np.full(len(rec), k, dtype=np.int64), flat)
    return columns


_STRUCT_CODES = {
    "i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"
}  # fmt: skip


def _ply_binary_rows(
    data: bytes, pos: int, element: _PlyElement, order: str, path: Path
) -> tuple[dict[str, _PlyColumn], int]:
    """Row-by-row fallback for binary lists whose length varies."""
    name, n, props = element
    scalars: dict[str, list[float]] = {p[0]: [] for p in props if p[2] is None}
    lists: dict[str, tuple[list[int], list[tuple]]] = {
        p[0]: ([], []) for p in props if p[2] is not None
    }
    try:
        for _ in range(n):
            for prop, value_type, count_type in props:
                code = _STRUCT_CODES[value_type]
                if count_type is None:
                    scalars[prop].append(struct.unpack_from(order + code, data, pos)[0])
                    pos += struct.calcsize(code)
                    continue
                (k,) = struct.unpack_from(order + _STRUCT_CODES[count_type], data, pos)
                k = _list_length(k, name, path)
                pos += struct.calcsize(_STRUCT_CODES[count_type])
                lists[prop][0].append(k)
                lists[prop][1].append(struct.unpack_from(f"{order}{k}{code}", data, pos))
                pos += k * struct.calcsize(code)
    except struct.error:
        raise _ply_truncated(name, path) from None
    columns: dict[str, _PlyColumn] = {k: np.array(v, dtype=np.float64) for k, v in scalars.items()}
    for k, (lens, parts) in lists.items():
        flat = np.fromiter((x for part in parts for x in part), dtype=np.float64)
        columns[k] = (np.array(lens, dtype=np.int64), flat)
    return columns, pos


def _ply_mesh(
    parsed: dict[str, dict[str, _PlyColumn]], path: Path
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices from element ``vertex`` (x, y, z), faces from element ``face``."""
    vertex = parsed.get("vertex", {})
    if all(isinstance(vertex.get(c), np.ndarray) for c in "xyz"):
        vertices = np.column_stack([vertex[c] for c in "xyz"]).astype(np.float64)
    elif "vertex" in parsed and not vertex:  # declared with count 0
        vertices = np.zeros((0, 3))
    else:
        raise InputError("not a valid PLY file: no vertex element with x, y, z", path)
    face = parsed.get("face", {})
    lists = {k: v for k, v in face.items() if isinstance(v, tuple)}
    key = next((k for k in ("vertex_indices", "vertex_index") if k in lists), None)
    if key is None and len(lists) == 1:
        key = next(iter(lists))
    if key is None:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    lengths, flat = lists[key]
    if not np.all(np.isfinite(flat)) or np.any(flat != np.round(flat)):
        raise InputError("not a valid PLY file: face indices are not integers", path)
    if flat.size and np.abs(flat).max() >= MAX_INDEX:
        raise InputError(
            "not a valid PLY file: a face index is too large to be a vertex index", path
        )
    return vertices, fan(lengths, flat.astype(np.int64), path)
