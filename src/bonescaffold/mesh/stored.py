"""The geometry a mesh file holds: coordinates as stored (float32 for binary STL, the printed
decimals for 3MF) and the shortest edge after that rounding, which every written file must
keep above the 0.001 mm floor.

Conventions: millimetres; an edge is measured in float64 between the stored coordinates.
"""

from __future__ import annotations

import numpy as np

from ..errors import BonescaffoldError
from .core import Mesh
from .exchange.common import CHUNK, PathLike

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
    lengths are computed in float64 either way. Vectorised per coordinate over blocks of
    faces (bounded memory).
    """
    return _shortest_edges(vertices, faces, (float32,))[0]


def _shortest_edges(
    vertices: np.ndarray, faces: np.ndarray, float32_views: tuple[bool, ...]
) -> list[float]:
    """:func:`shortest_edge` for several views (float32-rounded or not) in one pass."""
    v = np.asarray(vertices, dtype=np.float64)
    # per view its coordinate columns as stored; float32 ones are gathered as float32 (half the
    # memory traffic) and widened exactly
    views = [
        [v[:, k].astype(np.float32) if r32 else np.ascontiguousarray(v[:, k]) for k in range(3)]
        for r32 in float32_views
    ]
    best = [np.inf] * len(views)
    for s in range(0, len(faces), CHUNK):
        f = faces[s : s + CHUNK]
        idx = (f[:, 0], f[:, 1], f[:, 2])
        d = np.empty(len(f))
        for n, cols in enumerate(views):
            sq = np.zeros((3, len(f)))  # squared length of edges 01, 12, 20
            for x in cols:  # one coordinate at a time: small gathers, no (m, 3, 3) temporaries
                a, b, c = [x[i].astype(np.float64, copy=False) for i in idx]
                for e, (p, q) in enumerate(((a, b), (b, c), (c, a))):
                    np.subtract(p, q, out=d)
                    np.multiply(d, d, out=d)
                    np.add(sq[e], d, out=sq[e])
            best[n] = min(best[n], float(sq.min(initial=np.inf)))
    return [float(np.sqrt(m)) for m in best]


def min_edge_as_stored(mesh: Mesh, fmt: str) -> tuple[float, str]:
    """Shortest edge (mm) of ``mesh`` as the written file holds it, and how it was measured.

    ``fmt`` is ``"stl"`` or ``"3mf"``. STL: after float32 rounding. 3MF: the shorter of the
    file's exact coordinates and their float32 rounding (what a single-precision reader
    builds), so the floor holds for every reader. The second item names the view that gave
    the minimum (``"after float32 rounding"`` or ``"as written"``), for messages.
    """
    if fmt == "stl":
        return _shortest_edges(mesh.vertices, mesh.faces, (True,))[0], "after float32 rounding"
    if fmt == "3mf":
        short32, short64 = _shortest_edges(mesh.vertices, mesh.faces, (True, False))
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
