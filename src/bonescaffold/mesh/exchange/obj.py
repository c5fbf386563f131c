"""Wavefront OBJ in: vertex positions and polygon faces.

OBJ has no unit field: coordinates are read as the caller's unit. Indices are 1-based, or
negative to count back from the last vertex defined so far; polygons are fan-triangulated
in the stored order. Texture coordinates, normals, groups and materials are ignored.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import InputError
from .common import MAX_INDEX, fan


def read_obj(data: bytes, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Wavefront OBJ: ``v`` positions and ``f`` polygons; everything else is ignored.

    Texture and normal indices (``f 1/2/3``) are dropped without splitting vertices, so
    UV seams and material groups stay connected. Negative indices count back from the
    last vertex defined so far; lines ending in a backslash continue on the next line.
    """
    text = data.decode("utf-8", errors="replace")
    coords: list[str] = []
    lengths: list[int] = []
    flat: list[int] = []
    pending = ""
    for lineno, raw in enumerate(text.splitlines(), 1):
        if raw.rstrip().endswith("\\"):
            pending += raw.rstrip()[:-1] + " "
            continue
        tok = (pending + raw).split()
        pending = ""
        if not tok:
            continue
        if tok[0] == "v":
            if len(tok) < 4:
                raise InputError(f"line {lineno}: a vertex needs 3 coordinates", path)
            coords.extend(tok[1:4])
        elif tok[0] == "f":
            flat.extend(_obj_face(tok[1:], len(coords) // 3, lineno, path))
            lengths.append(len(tok) - 1)
    if not coords and not lengths:
        raise InputError("not a valid OBJ file: no 'v' or 'f' lines", path)
    try:
        vertices = np.array(coords, dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise InputError(
            f"vertex {_first_non_number(coords) // 3 + 1} has a coordinate that is not a number",
            path,
        ) from None
    return vertices, fan(np.array(lengths), np.array(flat), path)


def _obj_face(tokens: list[str], n_vertices: int, lineno: int, path: Path) -> list[int]:
    """0-based vertex indices of one ``f`` line."""
    try:
        idx = [int(t.split("/", 1)[0]) for t in tokens]
    except ValueError:
        raise InputError(f"line {lineno}: a face index is not an integer", path) from None
    if 0 in idx:
        raise InputError(f"line {lineno}: face index 0 (OBJ indices start at 1)", path)
    if max(map(abs, idx), default=0) >= MAX_INDEX:
        raise InputError(f"line {lineno}: a face index is too large to be a vertex index", path)
    return [i - 1 if i > 0 else n_vertices + i for i in idx]


def _first_non_number(values: list[str]) -> int:
    for i, v in enumerate(values):
        try:
            float(v)
        except ValueError:
            return i
    return 0
