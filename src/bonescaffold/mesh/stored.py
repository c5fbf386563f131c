"""The geometry a mesh file holds: coordinates as stored (float32 for binary STL, the printed
decimals for 3MF) and the shortest edge after that rounding, which every written file must
keep above the 0.001 mm floor.

Conventions: millimetres; an edge is measured in float64 between the stored coordinates.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import BonescaffoldError
from .core import Mesh
from .exchange.common import PathLike

#: shortest edge (mm) :func:`write_mesh` lets into a file by default (the paper's 0.001 mm)
MIN_EDGE_MM = 1e-3


def stored_vertices(mesh: Mesh, fmt: str) -> np.ndarray:
    """The vertex coordinates (mm, float64) that a reader of the written file gets.

    Parameters
    ----------
    mesh : Mesh
        Vertices in mm.
    fmt : {"stl", "3mf", "float32"}
        ``"stl"`` and ``"float32"``: rounded to float32, all a binary STL can hold (and how
        single-precision readers such as lib3mf and most slicers load 3MF coordinates).
        ``"3mf"``: the float64 coordinates themselves; :func:`write_3mf` prints each with
        ``%r``, the shortest text that parses back to exactly that float64.

    Returns
    -------
    (n, 3) float64 array (``mesh.vertices`` itself for ``"3mf"``).
    """
    if fmt in ("stl", "float32"):
        return mesh.vertices.astype(np.float32).astype(np.float64)
    if fmt == "3mf":
        return mesh.vertices
    raise ValueError(f"unknown stored format {fmt!r}; expected 'stl', '3mf' or 'float32'")


def as_stored(mesh: Mesh) -> Mesh:
    """``mesh`` with its vertices rounded to float32: the geometry a binary STL holds, which
    the 3MF writer then prints exactly too. Checking this mesh proves the files as written
    (edges, degeneracies and self-intersections after the rounding, not before)."""
    v = stored_vertices(mesh, "float32")
    if np.array_equal(v, mesh.vertices):
        return mesh
    return Mesh(v, mesh.faces, lattice_voxel=mesh.lattice_voxel)


def shortest_edge(vertices: np.ndarray, faces: np.ndarray, *, float32: bool = False) -> float:
    """Length (mm) of the shortest edge of ``faces`` over ``vertices``; inf without faces.

    ``float32``: measure the vertices rounded to float32 (as a binary STL stores them). The
    lengths are computed in float64 either way, in parallel and without temporaries.
    """
    if len(faces) == 0:
        return float("inf")
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    n_chunks = max(1, min(64, len(f) // 4096))
    return float(np.sqrt(_shortest_edge2(v, f, n_chunks, bool(float32)).min()))


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def _shortest_edge2(verts, faces, n_chunks, float32):  # pragma: no cover - jitted
    """Squared shortest edge of ``faces`` per chunk of faces: the coordinates (rounded to
    float32 if ``float32``) subtracted, squared and summed in float64, x then y then z."""
    m = faces.shape[0]
    step = (m + n_chunks - 1) // n_chunks
    out = np.full(n_chunks, np.inf)
    for c in prange(n_chunks):
        best = np.inf
        for t in range(c * step, min(m, (c + 1) * step)):
            for e in range(3):
                a, b = faces[t, e], faces[t, (e + 1) % 3]
                s = 0.0
                for k in range(3):
                    p, q = verts[a, k], verts[b, k]
                    if float32:
                        p, q = np.float64(np.float32(p)), np.float64(np.float32(q))
                    d = p - q
                    s += d * d
                best = min(best, s)
        out[c] = best
    return out


def min_edge_as_stored(mesh: Mesh, fmt: str) -> tuple[float, str]:
    """Shortest edge (mm) of ``mesh`` as the written file holds it, and how it was measured.

    ``fmt`` is ``"stl"`` or ``"3mf"``. STL: after float32 rounding. 3MF: the shorter of the
    file's exact coordinates and their float32 rounding (what a single-precision reader
    builds), so the floor holds for every reader. The second item names the view that gave
    the minimum (``"after float32 rounding"`` or ``"as written"``), for messages.
    """
    if fmt == "stl":
        return shortest_edge(mesh.vertices, mesh.faces, float32=True), "after float32 rounding"
    if fmt == "3mf":
        short32 = shortest_edge(mesh.vertices, mesh.faces, float32=True)
        short64 = shortest_edge(mesh.vertices, mesh.faces)
        if short64 <= short32:
            return short64, "as written"
        return short32, "after float32 rounding"
    raise ValueError(f"unknown mesh format {fmt!r}; expected 'stl' or '3mf'")


def check_min_edge(mesh: Mesh, fmt: str, min_edge: float | None, path: PathLike) -> None:
    """Refuse (before anything is written) a mesh whose stored edges undercut ``min_edge``
    (mm; None: no floor), naming ``path`` in the error."""
    if min_edge is None:
        return
    short, how = min_edge_as_stored(mesh, fmt)
    if short < min_edge:
        raise BonescaffoldError(
            f"shortest edge {short:.6g} mm {how} is below the {min_edge:g} mm floor; nothing "
            "written (mesh the level set with levelset_to_mesh, which keeps the floor as "
            "stored, or pass a smaller min_edge)",
            path,
        )
