"""STL: binary and ASCII STL in, binary STL out.

STL has no unit field: coordinates are read as the caller's unit and written in mm (the
header we write says so). A binary file is an 80-byte free-form header, a little-endian
uint32 triangle count and one 50-byte record per triangle (float32 normal, three float32
corners, a uint16 attribute word); it is told from ASCII by its size. STL is a triangle
soup, so the reader welds corners with exactly equal coordinates into shared vertices.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numba import njit, prange

from ...atomic import atomic_open
from ...errors import InputError
from ..core import Mesh
from ..weld import weld_corners
from .common import CHUNK, PathLike, check_writable

_STL_HEADER = b"bonescaffold binary STL, units: mm".ljust(80, b" ")
_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])


def read_stl(data: bytes, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Binary or ASCII STL, welded on exactly-equal coordinates.

    Binary is recognised by its size (84 + 50 * count bytes), which also catches binary
    files whose free-form header starts with "solid"; text never contains NUL bytes.
    """
    size = len(data)
    count = int.from_bytes(data[80:84], "little") if size >= 84 else -1
    expected = 84 + 50 * count
    if size == expected:
        records = np.frombuffer(data, dtype=_STL_RECORD, count=count, offset=84)
        return weld_corners(records["corners"].reshape(-1, 3))
    if data.lstrip()[:5].lower() == b"solid" and b"\0" not in data:
        return weld_corners(_stl_ascii_corners(data, path))
    if size < 84:
        raise InputError(
            f"not a valid binary or ASCII STL: {size} bytes is shorter than a binary header "
            "(not an STL)",
            path,
        )
    if size < expected:
        raise InputError(
            f"truncated binary STL (or not an STL): the header says {count} triangles "
            f"({expected} bytes) but the file has only {size} bytes",
            path,
        )
    raise InputError(
        f"not a valid binary or ASCII STL: the header says {count} triangles "
        f"({expected} bytes) but the file has {size} bytes",
        path,
    )


def _stl_ascii_corners(data: bytes, path: Path) -> np.ndarray:
    """(3m, 3) corner coordinates of an ASCII STL, every facet checked for 3 vertices."""
    tokens = data.lower().split()
    if b"endsolid" not in tokens:
        raise InputError("truncated ASCII STL: no 'endsolid'", path)
    vert = np.array([i for i, t in enumerate(tokens) if t == b"vertex"], dtype=np.int64)
    facet = np.array([i for i, t in enumerate(tokens) if t == b"facet"], dtype=np.int64)
    n_end = tokens.count(b"endfacet")
    if len(facet) == 0:
        raise InputError("contains no triangles (ASCII STL without facets)", path)
    if n_end != len(facet):
        raise InputError(
            f"not a valid ASCII STL: {len(facet)} 'facet' but {n_end} 'endfacet'", path
        )
    owner = np.searchsorted(facet, vert, side="right") - 1
    per_facet = np.bincount(owner[owner >= 0], minlength=len(facet))
    if len(vert) != 3 * len(facet) or (owner < 0).any() or (per_facet != 3).any():
        bad = int(np.argmax(per_facet != 3)) if (per_facet != 3).any() else 0
        raise InputError(
            f"not a valid ASCII STL: facet {bad} does not have exactly 3 vertices", path
        )
    if vert[-1] + 3 >= len(tokens):
        raise InputError("truncated ASCII STL: the last vertex lacks coordinates", path)
    picks = (vert[:, None] + np.arange(1, 4)).ravel()
    try:
        return np.array([tokens[i] for i in picks], dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise InputError(
            "not a valid ASCII STL: a vertex coordinate is not a number", path
        ) from None


def write_stl(
    mesh: Mesh,
    path: PathLike,
    *,
    protect: tuple[PathLike, ...] = (),
    before_write: Callable[[], None] | None = None,
) -> None:
    """Write a binary STL (coordinates in mm, float32), byte-identical for the same mesh.

    The 80-byte header is fixed, normals are recomputed from the stored float32 corners
    (unit length, zero for degenerate triangles) and the attribute word is 0.

    Parameters
    ----------
    mesh : Mesh
        Vertices in mm.
    path : str or Path
        Output file; written to a temporary file and renamed, so it appears whole or not
        at all.
    protect : tuple of paths
        Input files that must never be overwritten.
    before_write : callable or None
        Called once the mesh is known to fit a binary STL and before the file is opened;
        whatever it raises leaves nothing written (:func:`bonescaffold.mesh.io.write_stl`
        checks the shortest edge as stored here).

    Raises
    ------
    ValueError
        The mesh has NaN or infinite coordinates, dangling face indices, coordinates beyond
        float32 or too many triangles for the format.
    """
    check_writable(mesh)
    if np.abs(mesh.vertices).max(initial=0.0) > np.finfo(np.float32).max:
        raise ValueError("coordinates too large for float32 STL")
    if mesh.n_faces >= 2**32:
        raise ValueError("binary STL holds at most 2**32 - 1 triangles")
    if before_write is not None:
        before_write()
    with atomic_open(path, protect=protect) as fh:
        fh.write(_STL_HEADER)
        fh.write(struct.pack("<I", mesh.n_faces))
        for start in range(0, mesh.n_faces, CHUNK):
            fh.write(_stl_records(mesh.vertices, mesh.faces[start : start + CHUNK]).view(np.uint8))


def _stl_records(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Binary STL records of ``faces`` (normal, 3 corners, attribute 0)."""
    rec = np.empty(len(faces), dtype=_STL_RECORD)
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    _fill_records(v, f, rec.view(np.uint8))
    return rec


@njit(cache=True, nogil=True, parallel=True)
def _fill_records(vertices, faces, out):  # pragma: no cover - jitted
    """Write the 50-byte record of every face into ``out`` (uint8, 50 m bytes).

    The corners are rounded to float32; the normal is that of the triangle as stored: the
    float64 cross product of the rounded corners' edges (the operations of ``numpy.cross``,
    in its order, and ``numpy.linalg.norm``'s sum of squares), divided by its length and
    rounded to float32; zero for a degenerate triangle. The attribute word is 0.
    """
    m = faces.shape[0]
    block = 4096
    for b in prange((m + block - 1) // block):
        vals = np.empty(12, np.float32)  # normal, then the three corners
        raw = vals.view(np.uint8)
        c = np.empty((3, 3))
        for t in range(b * block, min(m, (b + 1) * block)):
            for k in range(3):
                for d in range(3):
                    x = np.float32(vertices[faces[t, k], d])
                    vals[3 + 3 * k + d] = x
                    c[k, d] = np.float64(x)
            a0, a1, a2 = c[1, 0] - c[0, 0], c[1, 1] - c[0, 1], c[1, 2] - c[0, 2]
            b0, b1, b2 = c[2, 0] - c[0, 0], c[2, 1] - c[0, 1], c[2, 2] - c[0, 2]
            n0 = a1 * b2 - a2 * b1
            n1 = a2 * b0 - a0 * b2
            n2 = a0 * b1 - a1 * b0
            length = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            if length > 0.0:
                vals[0], vals[1], vals[2] = n0 / length, n1 / length, n2 / length
            else:
                vals[0], vals[1], vals[2] = 0.0, 0.0, 0.0
            base = 50 * t
            for i in range(48):
                out[base + i] = raw[i]
            out[base + 48] = 0
            out[base + 49] = 0
