"""Exact self-intersection test of a triangle mesh: which pairs of faces meet.

Conventions
-----------
* Coordinates are mm (float64); meshes are welded exactly first (:mod:`.weld`).
* Faces are closed point sets (boundary included). Two faces intersect when they share a point,
  except that faces sharing welded vertices may touch in exactly the shared vertex or edge.
  Two faces with the same three vertices are duplicates, not intersecting.
* Broad phase: a multi-level uniform grid of face bounding boxes hashed into buckets, scanned
  in parallel; each candidate pair is tested once, in the cell holding the low corner of the
  boxes' overlap.
* Narrow phase: exact orientation predicates (:mod:`.predicates`). Pairs of two zero-area
  faces, and meshes whose coordinates could under/overflow the float filter, are decided by a
  general test in rational arithmetic (``fractions.Fraction``), which also serves as the
  tests' reference.
* Results are deterministic and independent of the number of threads.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from numba import njit, prange

from .predicates import (
    AMBIG,
    WS_SIZE,
    ZERO,
    Point,
    coords_safe,
    cross,
    dot,
    fr,
    o2d,
    o3d,
    sub,
    zero_area_faces,
)
from .weld import weld_vertices

__all__ = [
    "brute_force_pairs",
    "exact_faces_intersect",
    "intersecting_pairs",
    "self_intersecting_pairs",
]

#: at most this many grid cells per axis, so that cell keys fit in int64
_MAX_CELLS_PER_AXIS = 1 << 20
#: grid cell size over the mean face bounding-box size (tuned in benchmarks/bench_check.py)
_CELL_FACTOR = 2.0


# --------------------------------------------------------------------------------------------
# Narrow phase: exact triangle-triangle tests (Numba). Points are vertex indices into V (k, 3);
# each test returns 1, 0 or AMBIG (undecided: the rational test decides).
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _plane_axis(V, p, q, r, ws):
    """A projection axis in which triangle pqr keeps a certified nonzero orientation.

    Returns (axis, orientation sign), or (-1, 0) when none can be certified.
    """
    ux = V[q, 0] - V[p, 0]
    uy = V[q, 1] - V[p, 1]
    uz = V[q, 2] - V[p, 2]
    wx = V[r, 0] - V[p, 0]
    wy = V[r, 1] - V[p, 1]
    wz = V[r, 2] - V[p, 2]
    nx = abs(uy * wz - uz * wy)
    ny = abs(uz * wx - ux * wz)
    nz = abs(ux * wy - uy * wx)
    best = 0 if (nx >= ny and nx >= nz) else (1 if ny >= nz else 2)
    for t in range(3):
        k = (best + t) % 3
        o = o2d(V, p, q, r, k, ws)
        if o == 1 or o == -1:
            return k, o
    return -1, 0


@njit(cache=True, nogil=True)
def _on_segment2(V, a, b, x, k):
    """x (known collinear with a, b in projection k) lies within the segment's bounding box."""
    for ax in ((k + 1) % 3, (k + 2) % 3):
        lo = min(V[a, ax], V[b, ax])
        hi = max(V[a, ax], V[b, ax])
        if V[x, ax] < lo or V[x, ax] > hi:
            return False
    return True


@njit(cache=True, nogil=True)
def _seg_seg2(V, a, b, c, d, k, ws):
    """Closed segments ab and cd intersect in projection k: 1, 0 or AMBIG."""
    o1 = o2d(V, a, b, c, k, ws)
    o2 = o2d(V, a, b, d, k, ws)
    if o1 != AMBIG and o2 != AMBIG and o1 * o2 > 0:
        return 0
    o3 = o2d(V, c, d, a, k, ws)
    o4 = o2d(V, c, d, b, k, ws)
    if o3 != AMBIG and o4 != AMBIG and o3 * o4 > 0:
        return 0
    if o1 == AMBIG or o2 == AMBIG or o3 == AMBIG or o4 == AMBIG:
        return AMBIG
    if o1 * o2 < 0 and o3 * o4 < 0:
        return 1
    if o1 == 0 and _on_segment2(V, a, b, c, k):
        return 1
    if o2 == 0 and _on_segment2(V, a, b, d, k):
        return 1
    if o3 == 0 and _on_segment2(V, c, d, a, k):
        return 1
    if o4 == 0 and _on_segment2(V, c, d, b, k):
        return 1
    return 0


@njit(cache=True, nogil=True)
def _point_in_tri2(V, x, p, q, r, k, o, ws):
    """x lies in closed triangle pqr (orientation ``o`` != 0 in projection k): 1, 0, AMBIG."""
    amb = False
    for s in (o2d(V, p, q, x, k, ws), o2d(V, q, r, x, k, ws), o2d(V, r, p, x, k, ws)):
        if s == AMBIG:
            amb = True
        elif s == -o:
            return 0
    return AMBIG if amb else 1


@njit(cache=True, nogil=True)
def _seg_tri2(V, a, b, p, q, r, k, o, ws):
    """Coplanar closed segment ab meets closed triangle pqr (projection k, orientation o)."""
    amb = False
    for res in (
        _point_in_tri2(V, a, p, q, r, k, o, ws),
        _point_in_tri2(V, b, p, q, r, k, o, ws),
        _seg_seg2(V, a, b, p, q, k, ws),
        _seg_seg2(V, a, b, q, r, k, ws),
        _seg_seg2(V, a, b, r, p, k, ws),
    ):
        if res == 1:
            return 1
        if res == AMBIG:
            amb = True
    return AMBIG if amb else 0


@njit(cache=True, nogil=True)
def _seg_tri3(V, a, b, p, q, r, sa, sb, ws):
    """Closed segment ab meets closed non-degenerate triangle pqr: 1, 0 or AMBIG.

    ``sa``, ``sb`` are the orientations of a and b against the plane of pqr.
    """
    if sa == AMBIG or sb == AMBIG:
        return AMBIG
    if sa * sb > 0:
        return 0
    if sa == 0 and sb == 0:  # the segment lies in the triangle's plane
        k, o = _plane_axis(V, p, q, r, ws)
        if k < 0:
            return AMBIG
        return _seg_tri2(V, a, b, p, q, r, k, o, ws)
    # The line crosses the plane once, inside the segment: Pluecker side tests against the edges.
    s1 = o3d(V, a, b, p, q, ws)
    s2 = o3d(V, a, b, q, r, ws)
    s3 = o3d(V, a, b, r, p, ws)
    pos = s1 == 1 or s2 == 1 or s3 == 1
    neg = s1 == -1 or s2 == -1 or s3 == -1
    if pos and neg:
        return 0
    if s1 == AMBIG or s2 == AMBIG or s3 == AMBIG:
        return AMBIG
    return 1


@njit(cache=True, nogil=True)
def _tri_tri_disjoint_vertices(V, p1, q1, r1, p2, q2, r2, ws):
    """Closed non-degenerate triangles with no common vertex intersect: 1, 0 or AMBIG."""
    a1 = o3d(V, p2, q2, r2, p1, ws)
    b1 = o3d(V, p2, q2, r2, q1, ws)
    c1 = o3d(V, p2, q2, r2, r1, ws)
    if a1 != AMBIG and b1 != AMBIG and c1 != AMBIG and a1 == b1 and b1 == c1 and a1 != 0:
        return 0  # T1 strictly on one side of T2's plane
    a2 = o3d(V, p1, q1, r1, p2, ws)
    b2 = o3d(V, p1, q1, r1, q2, ws)
    c2 = o3d(V, p1, q1, r1, r2, ws)
    if a2 != AMBIG and b2 != AMBIG and c2 != AMBIG and a2 == b2 and b2 == c2 and a2 != 0:
        return 0
    if a1 == AMBIG or b1 == AMBIG or c1 == AMBIG:
        return AMBIG
    if a2 == AMBIG or b2 == AMBIG or c2 == AMBIG:
        return AMBIG
    amb = False
    if a1 == 0 and b1 == 0 and c1 == 0:  # coplanar: edge crossings or containment
        k, o2 = _plane_axis(V, p2, q2, r2, ws)
        if k < 0:
            return AMBIG
        o1 = o2d(V, p1, q1, r1, k, ws)
        if o1 == AMBIG or o1 == 0:
            return AMBIG
        t1 = (p1, q1, r1)
        t2 = (p2, q2, r2)
        for i in range(3):
            res = _point_in_tri2(V, t1[i], p2, q2, r2, k, o2, ws)
            if res == 1:
                return 1
            amb |= res == AMBIG
            res = _point_in_tri2(V, t2[i], p1, q1, r1, k, o1, ws)
            if res == 1:
                return 1
            amb |= res == AMBIG
            for j in range(3):
                res = _seg_seg2(V, t1[i], t1[(i + 1) % 3], t2[j], t2[(j + 1) % 3], k, ws)
                if res == 1:
                    return 1
                amb |= res == AMBIG
        return AMBIG if amb else 0
    # Non-coplanar: they meet iff an edge of one meets the other triangle.
    for res in (
        _seg_tri3(V, p1, q1, p2, q2, r2, a1, b1, ws),
        _seg_tri3(V, q1, r1, p2, q2, r2, b1, c1, ws),
        _seg_tri3(V, r1, p1, p2, q2, r2, c1, a1, ws),
        _seg_tri3(V, p2, q2, p1, q1, r1, a2, b2, ws),
        _seg_tri3(V, q2, r2, p1, q1, r1, b2, c2, ws),
        _seg_tri3(V, r2, p2, p1, q1, r1, c2, a2, ws),
    ):
        if res == 1:
            return 1
        amb |= res == AMBIG
    return AMBIG if amb else 0


@njit(cache=True, nogil=True)
def _tri_tri_shared_vertex(V, p, a, b, c, d, ws):
    """Triangles pab and pcd (non-degenerate) meet somewhere other than p.

    True iff edge ab meets pcd or edge cd meets pab (p is on neither opposite edge).
    """
    sa = o3d(V, p, c, d, a, ws)
    sb = o3d(V, p, c, d, b, ws)
    if sa != AMBIG and sb != AMBIG and sa * sb > 0:
        return 0  # pab touches the plane of pcd only at p
    sc = o3d(V, p, a, b, c, ws)
    sd = o3d(V, p, a, b, d, ws)
    if sc != AMBIG and sd != AMBIG and sc * sd > 0:
        return 0
    r1 = _seg_tri3(V, a, b, p, c, d, sa, sb, ws)
    if r1 == 1:
        return 1
    r2 = _seg_tri3(V, c, d, p, a, b, sc, sd, ws)
    if r2 == 1:
        return 1
    return AMBIG if (r1 == AMBIG or r2 == AMBIG) else 0


@njit(cache=True, nogil=True)
def _tri_tri_shared_edge(V, p, q, a, b, ws):
    """Triangles pqa and pqb (non-degenerate) overlap beyond edge pq: only a coplanar fold."""
    s = o3d(V, p, q, a, b, ws)
    if s != 0:
        return AMBIG if s == AMBIG else 0
    k, _ = _plane_axis(V, p, q, a, ws)
    if k < 0:
        return AMBIG
    sa = o2d(V, p, q, a, k, ws)
    sb = o2d(V, p, q, b, k, ws)
    if sa == AMBIG or sb == AMBIG:
        return AMBIG
    return 1 if sa * sb > 0 else 0


@njit(cache=True, nogil=True)
def _enters(V, s, w, c, d, ws):
    """Segment s->w (w != s) enters non-degenerate triangle (s, c, d) beyond its vertex s.

    True iff w - s lies in the closed cone spanned by c - s and d - s.
    """
    o = o3d(V, s, c, d, w, ws)
    if o != 0:
        return AMBIG if o == AMBIG else 0
    k, ot = _plane_axis(V, s, c, d, ws)
    if k < 0:
        return AMBIG
    s1 = o2d(V, s, c, w, k, ws)
    s2 = o2d(V, s, w, d, k, ws)
    if s1 == AMBIG or s2 == AMBIG:
        return AMBIG
    return 1 if (s1 == ot or s1 == 0) and (s2 == ot or s2 == 0) else 0


@njit(cache=True, nogil=True)
def _segment_vs_face(V, x, y, z, p, q, r, ws):
    """Zero-area face xyz (a segment or a point) meets non-degenerate pqr beyond shared vertices.

    The segment's end points are its two extreme vertices along the axis where they differ
    most (exact comparisons: collinear points are ordered alike along any non-constant axis).
    """
    e0, e1, mid = x, y, z
    if x == y or y == z or x == z:
        e0, e1, mid = x, (z if x == y else y), -1
    else:
        ax = 0
        best = -1.0
        for k in range(3):
            ext = max(V[x, k], V[y, k], V[z, k]) - min(V[x, k], V[y, k], V[z, k])
            if ext > best:
                best, ax = ext, k
        for _ in range(2):  # rotate until mid lies between e0 and e1 along ax
            lo_, hi_ = min(V[e0, ax], V[e1, ax]), max(V[e0, ax], V[e1, ax])
            if lo_ <= V[mid, ax] <= hi_:
                break
            e0, e1, mid = e1, mid, e0
    shared = -1
    n_shared = 0
    for v in (e0, e1, mid):
        if v >= 0 and (v == p or v == q or v == r):
            shared = v
            n_shared += 1
    if n_shared >= 2:
        return 0  # two shared vertices span an edge of pqr containing the whole segment
    if n_shared == 0:
        return _seg_tri3(V, e0, e1, p, q, r, o3d(V, p, q, r, e0, ws), o3d(V, p, q, r, e1, ws), ws)
    # One shared vertex s: the segment leaves s toward its other end(s); convexity makes the
    # local cone test exact.
    c, d = (q, r) if shared == p else ((r, p) if shared == q else (p, q))
    amb = False
    for w in (e0, e1):
        if w == shared or (w == e0 and e0 == e1):
            continue
        res = _enters(V, shared, w, c, d, ws)
        if res == 1:
            return 1
        amb |= res == AMBIG
    return AMBIG if amb else 0


@njit(cache=True, nogil=True)
def pair_test(V, F, flagged, i, j, ws):
    """Faces i and j intersect (beyond what they share): 1, 0 or AMBIG (decide exactly).

    ``V`` welded vertices (mm), ``F`` faces, ``flagged`` the zero-area faces (decided by the
    general test), ``ws`` a workspace of :data:`~bonescaffold.mesh.predicates.WS_SIZE` floats
    (or none: then undecided predicates give AMBIG)."""
    ns = 0
    s0i = s0j = s1i = s1j = 0  # positions of the first two shared vertices in faces i, j
    oi = 0  # position in face i of a vertex that j does not have
    for x in range(3):
        found = -1
        for y in range(3):
            if F[i, x] == F[j, y]:
                found = y
        if found < 0:
            oi = x
        elif ns == 0:
            s0i, s0j = x, found
        else:
            s1i, s1j = x, found
        ns += found >= 0
    if ns == 3:
        return 0  # face i is the hull of shared vertices (a duplicate): not an intersection
    if flagged[i] and flagged[j]:
        return AMBIG  # two zero-area faces: the general rational test decides
    if flagged[i]:
        return _segment_vs_face(V, F[i, 0], F[i, 1], F[i, 2], F[j, 0], F[j, 1], F[j, 2], ws)
    if flagged[j]:
        return _segment_vs_face(V, F[j, 0], F[j, 1], F[j, 2], F[i, 0], F[i, 1], F[i, 2], ws)
    if ns == 0:
        return _tri_tri_disjoint_vertices(
            V, F[i, 0], F[i, 1], F[i, 2], F[j, 0], F[j, 1], F[j, 2], ws
        )
    if ns == 2:
        oj = 3 - s0j - s1j
        return _tri_tri_shared_edge(V, F[i, s0i], F[i, s1i], F[i, oi], F[j, oj], ws)
    p = F[i, s0i]
    a = F[i, (s0i + 1) % 3]
    b = F[i, (s0i + 2) % 3]
    c = F[j, (s0j + 1) % 3]
    d = F[j, (s0j + 2) % 3]
    return _tri_tri_shared_vertex(V, p, a, b, c, d, ws)


# --------------------------------------------------------------------------------------------
# Broad phase: a multi-level uniform grid hashed into buckets (Numba)
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _face_boxes(V, F):
    """Per face: bounding box corners lo, hi (m, 3) and largest extent (m,), mm."""
    m = F.shape[0]
    lo = np.empty((m, 3))
    hi = np.empty((m, 3))
    ext = np.empty(m)
    for f in range(m):
        e = 0.0
        for ax in range(3):
            a = V[F[f, 0], ax]
            b = V[F[f, 1], ax]
            c = V[F[f, 2], ax]
            lo[f, ax] = min(a, b, c)
            hi[f, ax] = max(a, b, c)
            e = max(e, hi[f, ax] - lo[f, ax])
        ext[f] = e
    return lo, hi, ext


@njit(cache=True, nogil=True)
def _cell(x, origin, inv_cell):
    # Monotone in x, so the cell of any point of a box lies within the box's cell range.
    return np.int64(math.floor((x - origin) * inv_cell))


@njit(cache=True, nogil=True)
def _grid_entries(lo, hi, lev, level, origin, inv_cell, dims):
    """Entries (cell key, face) for every face of level <= ``level``, in face order."""
    m = lo.shape[0]
    counts = np.zeros(m, dtype=np.int64)
    for f in range(m):
        if lev[f] <= level:
            c = 1
            for ax in range(3):
                c *= (
                    _cell(hi[f, ax], origin[ax], inv_cell)
                    - _cell(lo[f, ax], origin[ax], inv_cell)
                    + 1
                )
            counts[f] = c
    offs = np.empty(m + 1, dtype=np.int64)
    offs[0] = 0
    for f in range(m):
        offs[f + 1] = offs[f] + counts[f]
    keys = np.empty(offs[m], dtype=np.int64)
    tris = np.empty(offs[m], dtype=np.int64)
    for f in range(m):
        if counts[f] == 0:
            continue
        x0 = _cell(lo[f, 0], origin[0], inv_cell)
        x1 = _cell(hi[f, 0], origin[0], inv_cell)
        y0 = _cell(lo[f, 1], origin[1], inv_cell)
        y1 = _cell(hi[f, 1], origin[1], inv_cell)
        z0 = _cell(lo[f, 2], origin[2], inv_cell)
        z1 = _cell(hi[f, 2], origin[2], inv_cell)
        w = offs[f]
        for z in range(z0, z1 + 1):
            for y in range(y0, y1 + 1):
                for x in range(x0, x1 + 1):
                    keys[w] = x + dims[0] * (y + dims[1] * z)
                    tris[w] = f
                    w += 1
    return keys, tris


@njit(cache=True, nogil=True)
def _bucket_sort(keys, tris, bits):
    """Stable counting sort of entries into 2**bits hash buckets (Fibonacci hashing)."""
    nb = 1 << bits
    shift = np.uint64(64 - bits)
    c = np.uint64(0x9E3779B97F4A7C15)
    n = keys.shape[0]
    bucket = np.empty(n, dtype=np.int64)
    start = np.zeros(nb + 1, dtype=np.int64)
    for e in range(n):
        b = np.int64((np.uint64(keys[e]) * c) >> shift)
        bucket[e] = b
        start[b + 1] += 1
    for b in range(nb):
        start[b + 1] += start[b]
    fill = start[:-1].copy()
    skeys = np.empty(n, dtype=np.int64)
    stris = np.empty(n, dtype=np.int64)
    for e in range(n):
        b = bucket[e]
        skeys[fill[b]] = keys[e]
        stris[fill[b]] = tris[e]
        fill[b] += 1
    return start, skeys, stris


@njit(cache=True, nogil=True)
def _scan_bucket(b, geo, cells, grid, ws, out, w):
    """Test every candidate pair of bucket ``b`` that belongs to it, once.

    ``geo`` = (V, F, flagged, lo, hi, lev); ``cells`` = (level, origin, inv_cell, dims);
    ``grid`` = (start, keys, faces) from :func:`_bucket_sort`. Returns (found, tested): pairs
    that intersect or need the exact test, and pairs tested. When ``out`` has rows, the found
    pairs are written from row ``w`` as (i, j, code).
    """
    V, F, flagged, lo, hi, lev = geo
    level, origin, inv_cell, dims = cells
    start, skeys, stris = grid
    write = out.shape[0] > 0
    found = 0
    tested = 0
    for x in range(start[b], start[b + 1]):
        i0 = stris[x]
        if lev[i0] != level:
            continue  # each pair is met from a face of this level (the coarser one)
        kx = skeys[x]
        # At level 0 every face is of the level: pairs x < y. At coarser levels the bucket also
        # holds the finer faces, which are only ever paired with a face of this level.
        for y in range(x + 1 if level == 0 else start[b], start[b + 1]):
            if y == x or skeys[y] != kx:
                continue  # (another cell hashed into the same bucket)
            j0 = stris[y]
            if y < x and lev[j0] == level:
                continue  # met from y already
            i, j = (i0, j0) if i0 < j0 else (j0, i0)
            if (
                lo[i, 0] > hi[j, 0]
                or lo[j, 0] > hi[i, 0]
                or lo[i, 1] > hi[j, 1]
                or lo[j, 1] > hi[i, 1]
                or lo[i, 2] > hi[j, 2]
                or lo[j, 2] > hi[i, 2]
            ):
                continue
            # Test the pair only in the cell holding the low corner of the boxes' overlap.
            cx = _cell(max(lo[i, 0], lo[j, 0]), origin[0], inv_cell)
            cy = _cell(max(lo[i, 1], lo[j, 1]), origin[1], inv_cell)
            cz = _cell(max(lo[i, 2], lo[j, 2]), origin[2], inv_cell)
            if cx + dims[0] * (cy + dims[1] * cz) != kx:
                continue
            tested += 1
            r = pair_test(V, F, flagged, i, j, ws)
            if r == 0:
                continue
            if write:
                out[w, 0] = i
                out[w, 1] = j
                out[w, 2] = r
                w += 1
            found += 1
    return found, tested


@njit(cache=True, nogil=True, parallel=True)
def _scan_all(geo, cells, grid, exact):
    """Pass 1: per-bucket numbers of found pairs (no storage); chunks share a workspace."""
    nb = grid[0].shape[0] - 1
    found = np.zeros(nb, dtype=np.int64)
    tested = np.zeros(nb, dtype=np.int64)
    nchunk = min(nb, 1024)
    for c in prange(nchunk):
        ws = np.empty(WS_SIZE if exact else 0)
        none = np.empty((0, 3), dtype=np.int64)
        for b in range(c * nb // nchunk, (c + 1) * nb // nchunk):
            found[b], tested[b] = _scan_bucket(b, geo, cells, grid, ws, none, 0)
    return found, tested


@njit(cache=True, nogil=True)
def _scan_selected(geo, cells, grid, exact, sel, offs):
    """Pass 2 (serial: few buckets): re-scan the buckets with found pairs, writing them."""
    out = np.empty((offs[-1], 3), dtype=np.int64)
    ws = np.empty(WS_SIZE if exact else 0)
    for s in range(sel.shape[0]):
        _scan_bucket(sel[s], geo, cells, grid, ws, out, offs[s])
    return out


@njit(cache=True, nogil=True)
def _all_pairs_codes(V, F, flagged, exact):
    """O(m^2) reference: (p, 3) rows (i, j, code) of every pair testing 1 or AMBIG."""
    m = F.shape[0]
    ws = np.empty(WS_SIZE if exact else 0)
    rows = []
    for i in range(m):
        for j in range(i + 1, m):
            r = pair_test(V, F, flagged, i, j, ws)
            if r != 0:
                rows.append((i, j, r))
    out = np.empty((len(rows), 3), dtype=np.int64)
    for n in range(len(rows)):
        out[n, 0], out[n, 1], out[n, 2] = rows[n]
    return out


def brute_force_pairs(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Intersecting pairs by testing all m(m-1)/2 pairs (no broad phase): a test reference.

    Same rules and result format as :func:`self_intersecting_pairs` (welds first).
    """
    V, F = weld_vertices(vertices, faces)
    zero = zero_area_faces(V, F, coords_safe(V))
    flagged = np.ascontiguousarray(zero if coords_safe(V) else np.ones(len(F)), dtype=np.bool_)
    res = _all_pairs_codes(V, F, flagged, coords_safe(V))
    return resolve_pairs(V, F, res)[0]


@dataclass
class _GridPlan:
    origin: np.ndarray
    base_cell: float
    levels: np.ndarray  # (m,) level of each face: its box spans <= 2 cells of that level per axis
    span: np.ndarray


def _grid_plan(lo: np.ndarray, hi: np.ndarray, ext: np.ndarray) -> _GridPlan:
    """Grid of cells ~2x the mean face box; larger faces go to coarser levels (cell * 2**L).

    A face of level L spans at most two cells of that level per axis, so a few huge faces
    cannot blow up the number of grid entries.
    """
    origin = lo.min(axis=0)
    span = hi.max(axis=0) - origin
    cell = _CELL_FACTOR * float(ext.mean())  # a face covers 1-2 cells per axis
    cell = max(cell, float(span.max()) / (_MAX_CELLS_PER_AXIS - 1), 1e-300)
    if not np.isfinite(cell) or cell <= 1e-300:
        cell = 1.0
    lev = np.zeros(len(ext), dtype=np.int64)
    big = ext > cell
    if big.any():
        lev[big] = np.ceil(np.log2(ext[big] / cell)).astype(np.int64)
        lev[big] += ext[big] > cell * np.exp2(lev[big])  # guard the log's rounding
    return _GridPlan(origin, cell, lev, span)


def _candidate_results(V, F, flagged, lo, hi, ext, exact=True) -> tuple[np.ndarray, int]:
    """All pairs (i < j, code) whose test gave 1 or AMBIG; and the number of pairs tested.

    ``exact`` False disables the Numba exact stage (undecided pairs go to rational arithmetic).
    """
    plan = _grid_plan(lo, hi, ext)
    geo = (V, F, flagged, lo, hi, plan.levels)
    results = []
    n_tested = 0
    for level in np.unique(plan.levels):
        cell = plan.base_cell * 2.0 ** int(level)
        inv = 1.0 / cell
        dims = (np.floor(plan.span * inv).astype(np.int64) + 1).astype(np.int64)
        keys, tris = _grid_entries(lo, hi, plan.levels, int(level), plan.origin, inv, dims)
        bits = max(1, int(np.ceil(np.log2(max(len(keys) // 4, 2)))))
        grid = _bucket_sort(keys, tris, bits)
        del keys, tris
        cells = (int(level), plan.origin, inv, dims)
        found, tested = _scan_all(geo, cells, grid, exact)
        n_tested += int(tested.sum())
        sel = np.flatnonzero(found).astype(np.int64)
        if sel.size:
            offs = np.concatenate([[0], np.cumsum(found[sel])]).astype(np.int64)
            results.append(_scan_selected(geo, cells, grid, exact, sel, offs))
    if not results:
        return np.zeros((0, 3), dtype=np.int64), n_tested
    return np.concatenate(results), n_tested


def self_intersecting_pairs(
    vertices: np.ndarray, faces: np.ndarray, *, welded: bool = False, numba_exact: bool = True
) -> tuple[np.ndarray, int]:
    """Exact list of intersecting face pairs (see the module docstring for the rules).

    Parameters
    ----------
    vertices, faces : the mesh (mm); welded exactly first unless ``welded``.
    numba_exact : bool
        Decide the pairs the float filter cannot in Numba expansion arithmetic (fast). False
        sends them to rational arithmetic instead (slow; used to cross-check the two).

    Returns
    -------
    pairs : (p, 2) int64, i < j, sorted lexicographically.
    exact : number of candidate pairs decided in rational arithmetic.
    """
    if welded:
        V = np.ascontiguousarray(vertices, dtype=np.float64)
        F = np.ascontiguousarray(faces, dtype=np.int64)
    else:
        V, F = weld_vertices(vertices, faces)
    zero = zero_area_faces(V, F, numba_exact and coords_safe(V))
    return intersecting_pairs(V, F, zero, numba_exact)


def intersecting_pairs(
    V: np.ndarray, F: np.ndarray, zero_area: np.ndarray, numba_exact: bool = True
) -> tuple[np.ndarray, int]:
    """:func:`self_intersecting_pairs` of a welded mesh whose zero-area faces are known.

    Parameters
    ----------
    V : (k, 3) float64
        Welded vertices, mm.
    F : (m, 3) int64
        Faces on ``V``.
    zero_area : (m,) bool
        :func:`~bonescaffold.mesh.predicates.zero_area_faces` of the mesh.
    numba_exact : bool
        As in :func:`self_intersecting_pairs`.

    Returns
    -------
    pairs : (p, 2) int64, i < j, sorted lexicographically.
    exact : number of candidate pairs decided in rational arithmetic.
    """
    if len(F) < 2:
        return np.zeros((0, 2), dtype=np.int64), 0
    safe = coords_safe(V)
    # Zero-area faces (and every face, if coordinates are out of the safe range) are decided by
    # the general rational test, which handles degenerate triangles.
    flagged = np.ascontiguousarray(zero_area if safe else np.ones(len(F)), dtype=np.bool_)
    lo, hi, ext = _face_boxes(V, F)
    res, _ = _candidate_results(V, F, flagged, lo, hi, ext, numba_exact and safe)
    return resolve_pairs(V, F, res)


def resolve_pairs(V: np.ndarray, F: np.ndarray, res: np.ndarray) -> tuple[np.ndarray, int]:
    """Decide the undecided rows of ``res`` (i, j, code of :func:`pair_test`) exactly: the
    sorted intersecting pairs, and how many were decided in rational arithmetic."""
    hit = res[res[:, 2] == 1, :2]
    undecided = res[res[:, 2] == AMBIG, :2]
    if len(undecided):
        exact = _exact_pair_results(V, F, undecided)
        hit = np.concatenate([hit, undecided[exact]])
    if len(hit):
        hit = hit[np.lexsort((hit[:, 1], hit[:, 0]))]
    return hit.astype(np.int64).reshape(-1, 2), len(undecided)


# --------------------------------------------------------------------------------------------
# Exact narrow phase in rational arithmetic (fallback, and the reference for tests)
# --------------------------------------------------------------------------------------------


def _lerp(a: Point, b: Point, t) -> Point:
    return (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2]))


def _on_segment(x: Point, a: Point, b: Point) -> bool:
    d = sub(b, a)
    if d == ZERO:
        return x == a
    w = sub(x, a)
    if cross(d, w) != ZERO:
        return False
    t = dot(w, d)
    return 0 <= t <= dot(d, d)


def _in_triangle(x: Point, p: Point, q: Point, r: Point) -> bool:
    """x lies in the closed (possibly degenerate) triangle pqr."""
    n = cross(sub(q, p), sub(r, p))
    if n == ZERO:
        return _on_segment(x, p, q) or _on_segment(x, q, r) or _on_segment(x, r, p)
    if dot(n, sub(x, p)) != 0:
        return False
    return (
        dot(cross(sub(q, p), sub(x, p)), n) >= 0
        and dot(cross(sub(r, q), sub(x, q)), n) >= 0
        and dot(cross(sub(p, r), sub(x, r)), n) >= 0
    )


def _segment_crossing(a: Point, b: Point, c: Point, d: Point) -> Point | None:
    """The single common point of closed segments ab and cd, if they cross at one point."""
    r, u, w = sub(b, a), sub(d, c), sub(c, a)
    n = cross(r, u)
    if n == ZERO or dot(w, n) != 0:
        return None  # parallel (overlaps are found through their endpoints) or skew
    nn = dot(n, n)
    s = dot(cross(w, u), n) / nn
    t = dot(cross(w, r), n) / nn
    if 0 <= s <= 1 and 0 <= t <= 1:
        return _lerp(a, b, s)
    return None


def _plane_crossing(a: Point, b: Point, tri: Sequence[Point]) -> Point | None:
    """Where segment ab crosses the plane of non-degenerate ``tri`` at one point inside it."""
    p, q, r = tri
    n = cross(sub(q, p), sub(r, p))
    da, db = dot(n, sub(a, p)), dot(n, sub(b, p))
    if da == db or (da > 0 and db > 0) or (da < 0 and db < 0):
        return None
    x = _lerp(a, b, da / (da - db))
    return x if _in_triangle(x, p, q, r) else None


def _is_flat(t: Sequence[Point]) -> bool:
    return cross(sub(t[1], t[0]), sub(t[2], t[0])) == ZERO


def _extreme_candidates(P: Sequence[Point], Q: Sequence[Point]) -> Iterator[Point]:
    """Points of P ∩ Q that include every extreme point of it (P, Q closed triangles).

    An extreme point of the intersection of two convex polytopes is a vertex of one inside the
    other, or a transversal crossing of an edge with an edge or with the other's plane.
    """
    for x in P:
        if _in_triangle(x, *Q):
            yield x
    for y in Q:
        if _in_triangle(y, *P):
            yield y
    edges_p = [(P[i], P[(i + 1) % 3]) for i in range(3)]
    edges_q = [(Q[i], Q[(i + 1) % 3]) for i in range(3)]
    for a, b in edges_p:
        for c, d in edges_q:
            x = _segment_crossing(a, b, c, d)
            if x is not None:
                yield x
    for edges, other in ((edges_p, Q), (edges_q, P)):
        if _is_flat(other):
            continue
        for a, b in edges:
            x = _plane_crossing(a, b, other)
            if x is not None:
                yield x


def exact_faces_intersect(
    P: Sequence[Sequence[float]], Q: Sequence[Sequence[float]], shared: Sequence[Sequence[float]]
) -> bool:
    """Exact test: closed triangles P and Q meet outside the hull of their ``shared`` vertices.

    Parameters
    ----------
    P, Q : three points each (mm); any coordinates convertible to ``Fraction`` exactly.
    shared : the positions of the (welded) vertices the faces share, 0 to 3 points.
        With 3 shared vertices the faces are duplicates and this returns False.

    Slow (rational arithmetic) but exact and valid for degenerate triangles.
    """
    P = [tuple(Fraction(c) for c in p) for p in P]
    Q = [tuple(Fraction(c) for c in q) for q in Q]
    S = [tuple(Fraction(c) for c in s) for s in shared]
    if len(S) >= 3:
        return False
    for x in _extreme_candidates(P, Q):
        if not S:
            return True
        if len(S) == 1 and x != S[0]:
            return True
        if len(S) == 2 and not _on_segment(x, S[0], S[1]):
            return True
    return False


def _exact_pair_results(V: np.ndarray, F: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(p,) bool exact decision for each face pair (i, j) of the welded mesh."""
    cache: dict[int, Point] = {}

    def point(v: int) -> Point:
        if v not in cache:
            cache[v] = fr(V[v])
        return cache[v]

    out = np.zeros(len(pairs), dtype=bool)
    for n, (i, j) in enumerate(pairs):
        fi, fj = [int(v) for v in F[i]], [int(v) for v in F[j]]
        shared = sorted(set(fi) & set(fj))
        out[n] = exact_faces_intersect(
            [point(v) for v in fi], [point(v) for v in fj], [point(v) for v in shared]
        )
    return out
