"""Self-intersections of a mesh contoured on a voxel lattice, found from its cells (exact).

A marching-cubes mesh (:func:`bonescaffold.kernel.volume_to_mesh.levelset_to_mesh` without
decimation) has structure that the general broad phase of :mod:`.intersection` ignores: every
vertex lies strictly inside a lattice edge (one vertex an edge) or strictly inside a cell,
and every triangle lies in the closed box of one cell. This module verifies that structure
exactly on the coordinates as given, and where it holds, only pairs of triangles of the same
cell can intersect (each tested with the exact predicates of :mod:`.intersection`); every
other pair can at most touch in a vertex or an edge the two share. Where it does not hold,
:func:`lattice_intersecting_pairs` returns None and the general test decides.

Why the other pairs cannot intersect
------------------------------------
The lattice planes along each axis are ``P(n) = n * h`` (mm, float64, as the mesher computes
them; rounded to float32 when the coordinates are, as a binary STL stores them), strictly
increasing in ``n``; cells are the closed boxes between consecutive planes. Verified here:

1. every vertex lies on exactly two planes (a lattice-edge vertex) or on none (a cell-centre
   vertex), and no lattice edge holds two vertices;
2. every triangle's vertices lie in the closed box of one cell, and not all three in one plane;
3. within every cell face, the mesh edges lying in it do not cross: with one vertex a side,
   two edges with four distinct ends cross exactly when each joins two opposite sides, one
   pair of sides and the other.

Let triangles ``T ⊂ A`` and ``U ⊂ B`` lie in different cells, ``G = A ∩ B`` (a face, an edge,
a corner, or empty). Then ``T ∩ U ⊂ G``, and ``T ∩ G`` is the hull of ``T``'s vertices in ``G``
(``G`` is a face of the convex box ``A``): a vertex or an edge of ``T`` by (2). Corners hold no
vertex and a lattice edge at most one (1), so for an edge ``G`` the two meet at most in a
shared vertex. For a face ``G``, its vertices sit inside its four sides, at most one a side:
a vertex never lies inside a segment joining two other sides (that runs through the open
face), two segments from one vertex to two different sides are not collinear, and two
segments between four distinct sides cross only if (3) fails. So ``T`` and ``U`` meet at most
in a vertex or an edge both have: what the checker's rules allow.

Conventions: mm; faces as in :mod:`.check`; results identical to
:func:`~bonescaffold.mesh.intersection.intersecting_pairs` on the meshes this accepts.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .intersection import pair_test, resolve_pairs
from .predicates import WS_SIZE

__all__ = ["lattice_intersecting_pairs"]


@njit(cache=True, nogil=True, inline="always")
def _plane(n, h, f32):  # pragma: no cover - jitted
    """Lattice plane ``n`` (mm) as the mesher computes it, float32-rounded when ``f32``."""
    x = np.float64(n) * h
    if f32:
        return np.float64(np.float32(x))
    return x


@njit(cache=True, nogil=True, parallel=True)
def _classify(V, h, f32):  # pragma: no cover - jitted
    """Per vertex and axis: the plane at or below the coordinate, whether it is on it; and the
    number of axes on a plane (0: in a cell, 2: in a lattice edge, else not a lattice mesh)."""
    nv = V.shape[0]
    base = np.empty((nv, 3), dtype=np.int64)
    on = np.zeros((nv, 3), dtype=np.bool_)
    kind = np.zeros(nv, dtype=np.int64)
    for v in prange(nv):
        k = 0
        for a in range(3):
            x = V[v, a]
            n = np.int64(math.floor(x / h))
            while _plane(n, h, f32) > x:
                n -= 1
            while _plane(n + 1, h, f32) <= x:
                n += 1
            base[v, a] = n
            if _plane(n, h, f32) == x:
                on[v, a] = True
                k += 1
        kind[v] = k
    return base, on, kind


@njit(cache=True, nogil=True, parallel=True)
def _cells(F, base, on):  # pragma: no cover - jitted
    """Per face the one cell whose closed box holds its three vertices (and False where there
    is none, or where all three lie in one plane)."""
    m = F.shape[0]
    cell = np.empty((m, 3), dtype=np.int64)
    ok = np.ones(m, dtype=np.bool_)
    for f in prange(m):
        for a in range(3):
            lo = -(2**62)
            hi = 2**62
            for c in range(3):
                v = F[f, c]
                n = base[v, a]
                lo = max(lo, n - 1 if on[v, a] else n)
                hi = min(hi, n)
            if lo != hi:
                ok[f] = False
            cell[f, a] = hi
    return cell, ok


@njit(cache=True, nogil=True, parallel=True)
def _keys(idx, lo, dims, extra, sel):  # pragma: no cover - jitted
    """Row-major int64 keys of integer triples ``idx`` (shifted by ``lo`` in a box of
    ``dims``), times ``extra`` plus ``sel`` (an axis number or 0)."""
    n = idx.shape[0]
    out = np.empty(n, dtype=np.int64)
    for r in prange(n):
        out[r] = (
            ((idx[r, 0] - lo[0]) * dims[1] + (idx[r, 1] - lo[1])) * dims[2] + (idx[r, 2] - lo[2])
        ) * extra + sel[r]
    return out


@njit(cache=True, nogil=True, parallel=True)
def _scan_cells(V, F, flagged, order, starts, write, out, offs):  # pragma: no cover - jitted
    """Test every pair of faces of each cell (``order[starts[g]:starts[g + 1]]``, ascending).
    Counting pass (``write`` False): found pairs per cell; writing pass: rows (i, j, code)."""
    ng = starts.shape[0] - 1
    found = np.zeros(ng, dtype=np.int64)
    nchunk = min(ng, 1024)
    for c in prange(nchunk):
        ws = np.empty(WS_SIZE)
        for g in range(c * ng // nchunk, (c + 1) * ng // nchunk):
            w = offs[g] if write else 0
            for x in range(starts[g], starts[g + 1]):
                for y in range(x + 1, starts[g + 1]):
                    i, j = order[x], order[y]
                    r = pair_test(V, F, flagged, i, j, ws)
                    if r == 0:
                        continue
                    if write:
                        out[w, 0] = i
                        out[w, 1] = j
                        out[w, 2] = r
                        w += 1
                    found[g] += 1
    return found


@njit(cache=True, nogil=True, parallel=True)
def _opposite_segments(F, base, on, cell, lo, dims):  # pragma: no cover - jitted
    """Keys of the cell faces holding a mesh edge that joins two opposite sides of the face:
    ``k02`` for edges between its two sides normal to its second axis, ``k13`` for those
    between the two normal to its first; -1 in the slots of other edges (three a triangle).

    A face's key is that of the cell above it along its normal axis ``a`` (the cell whose
    lower face it is), times 3, plus ``a``; ``lo``, ``dims``: the box of those cells."""
    m = F.shape[0]
    k02 = np.full(3 * m, -1, dtype=np.int64)
    k13 = np.full(3 * m, -1, dtype=np.int64)
    for f in prange(m):
        for e in range(3):
            u, v = F[f, e], F[f, (e + 1) % 3]
            for a in range(3):
                if not (on[u, a] and on[v, a] and base[u, a] == base[v, a]):
                    continue
                b, c = (a + 1) % 3, (a + 2) % 3
                if b > c:
                    b, c = c, b
                # u and v each lie on one more plane: along b (the face's left or right side)
                # or along c (its bottom or top); opposite sides when both along one axis
                i0 = base[u, a] if a == 0 else cell[f, 0]
                i1 = base[u, a] if a == 1 else cell[f, 1]
                i2 = base[u, a] if a == 2 else cell[f, 2]
                key = 3 * (((i0 - lo[0]) * dims[1] + (i1 - lo[1])) * dims[2] + (i2 - lo[2])) + a
                if on[u, b] and on[v, b]:
                    k13[3 * f + e] = key
                elif on[u, c] and on[v, c]:
                    k02[3 * f + e] = key
    return k02, k13


@njit(cache=True, nogil=True, inline="always")
def _hash_slot(key, mask):  # pragma: no cover - jitted
    return np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(20)) & mask


@njit(cache=True, nogil=True)
def _table(keys):  # pragma: no cover - jitted
    """Open-addressing set of the keys >= 0, and whether one of them came twice."""
    n = keys.shape[0]
    used = 0
    for r in range(n):
        used += keys[r] >= 0
    size = 1
    while size < 2 * used + 2:
        size *= 2
    mask = size - 1
    table = np.full(size, -1, dtype=np.int64)
    twice = False
    for r in range(n):
        k = keys[r]
        if k < 0:
            continue
        s = _hash_slot(k, mask)
        while table[s] != -1 and table[s] != k:
            s = (s + 1) & mask
        if table[s] == k:
            twice = True
        table[s] = k
    return table, twice


@njit(cache=True, nogil=True, parallel=True)
def _any_member(table, keys):  # pragma: no cover - jitted
    """Whether a key >= 0 of ``keys`` is in the :func:`_table` ``table``."""
    mask = table.shape[0] - 1
    n = keys.shape[0]
    nchunk = max(1, min(n, 256))
    hit = np.zeros(nchunk, dtype=np.bool_)
    for c in prange(nchunk):
        for r in range(c * n // nchunk, (c + 1) * n // nchunk):
            k = keys[r]
            if k < 0:
                continue
            s = _hash_slot(k, mask)
            while table[s] != -1:
                if table[s] == k:
                    hit[c] = True
                    break
                s = (s + 1) & mask
            if hit[c]:
                break
    return hit.any()


@njit(cache=True, nogil=True)
def _bounds(idx):  # pragma: no cover - jitted
    """Per column the least and the greatest of an (n, 3) int64 array (n >= 1)."""
    lo = idx[0].copy()
    hi = idx[0].copy()
    for r in range(1, idx.shape[0]):
        for a in range(3):
            x = idx[r, a]
            if x < lo[a]:
                lo[a] = x
            elif x > hi[a]:
                hi[a] = x
    return lo, hi


def _box_keys(idx: np.ndarray, extra: int, sel: np.ndarray) -> np.ndarray | None:
    """:func:`_keys` of ``idx`` in its bounding box, or None when they would overflow."""
    lo, hi = _bounds(idx)
    dims = hi - lo + 1
    if float(np.prod(dims.astype(np.float64))) * extra >= 2.0**62:
        return None
    return _keys(idx, lo, dims, extra, sel)


def lattice_intersecting_pairs(
    V: np.ndarray, F: np.ndarray, voxel: float
) -> tuple[np.ndarray, int] | None:
    """:func:`~bonescaffold.mesh.intersection.intersecting_pairs` of a welded mesh with no
    zero-area face, found from its lattice cells; None if it is not a lattice mesh.

    Parameters
    ----------
    V : (k, 3) float64
        Welded vertices, mm (in the safe range of the exact predicates).
    F : (m, 3) int64
        Faces on ``V``, none of zero area.
    voxel : float
        The lattice spacing ``h`` (mm) the mesh was contoured on.

    Returns
    -------
    (pairs, exact) as :func:`~bonescaffold.mesh.intersection.intersecting_pairs`, or None when
    the structure (module docstring) does not hold: a vertex on one or three lattice planes,
    two vertices on one lattice edge, a face in no single cell or in a cell face, or crossing
    edges in a cell face.
    """
    h = float(voxel)
    if not (np.isfinite(h) and h > 0) or len(F) < 2:
        return None
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    f32 = bool(np.array_equal(V.astype(np.float32).astype(np.float64), V))
    base, on, kind = _classify(V, h, f32)
    if not np.all((kind == 0) | (kind == 2)):
        return None
    edge = np.flatnonzero(kind == 2)
    if len(edge):
        free = np.argmin(on[edge], axis=1).astype(np.int64)
        keys = _box_keys(base[edge], 3, free)
        if keys is None or _table(keys)[1]:
            return None  # two vertices on one lattice edge
    cell, ok = _cells(F, base, on)
    if not ok.all():
        return None
    # a face's key is the cell's above it: the cells' box grown by one
    lo, hi = _bounds(cell)
    dims = hi - lo + 2
    if float(np.prod(dims.astype(np.float64))) * 3 >= 2.0**62:
        return None
    cell_keys = _keys(cell, lo, dims, 1, np.zeros(len(F), dtype=np.int64))
    k02, k13 = _opposite_segments(F, base, on, cell, lo, dims)
    n02, n13 = int(np.count_nonzero(k02 >= 0)), int(np.count_nonzero(k13 >= 0))
    small, large = (k02, k13) if n02 <= n13 else (k13, k02)  # a set of the fewer, probed
    if _any_member(_table(small)[0], large):
        return None  # two edges in one cell face cross (the general test counts the pairs)
    order = np.argsort(cell_keys, kind="stable").astype(np.int64)
    sk = cell_keys[order]
    starts = np.flatnonzero(np.concatenate([[True], sk[1:] != sk[:-1], [True]])).astype(np.int64)
    flagged = np.zeros(len(F), dtype=np.bool_)
    none = np.empty((0, 3), dtype=np.int64)
    zero = np.zeros(len(starts), dtype=np.int64)
    found = _scan_cells(V, F, flagged, order, starts, False, none, zero)
    offs = np.concatenate([[0], np.cumsum(found)]).astype(np.int64)
    out = np.empty((int(offs[-1]), 3), dtype=np.int64)
    if len(out):
        _scan_cells(V, F, flagged, order, starts, True, out, offs)
    return resolve_pairs(V, F, out)
