"""2-D contour tools on a uniform grid: distances to closed polylines and marching squares.

A 2-D grid is given by two 1-D uniform axes ``gu`` and ``gv`` (mm) of the same spacing ``h``;
sample ``[i, j]`` lies at ``(gu[i], gv[j])``. Curves are closed polylines, each a (k, 2) array
of (u, v) vertices in mm, the last vertex joined back to the first (not repeated).

* :func:`polyline_distance`: the unsigned distance to a set of closed polylines;
* :func:`polygon_sdf`: the signed distance to a closed polygon, negative inside (even-odd);
* :func:`trace_contours`: the closed zero-level curves of a 2-D field (marching squares).

The distances are exact (to rounding, the same point–segment formula as a brute-force loop)
within a given radius of the curve; beyond it they are found by propagation from neighbouring
pixels, at least that radius and within one pixel of the exact value.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


# distance to closed polylines ----------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _seg_d2(x, y, ax, ay, bx, by):  # pragma: no cover - jitted
    """Squared distance from (x, y) to the segment a–b."""
    dx, dy = bx - ax, by - ay
    px, py = x - ax, y - ay
    dd = dx * dx + dy * dy
    t = 0.0
    if dd > 0.0:
        t = min(max((px * dx + py * dy) / dd, 0.0), 1.0)
    ex, ey = px - t * dx, py - t * dy
    return ex * ex + ey * ey


@njit(cache=True, nogil=True, inline="always")
def _feature_range(f, x, ax, ay, dx, dy, ln, rdx, rdy, prev, re, eps):  # pragma: no cover
    """v-interval where the row u = x meets the nearest-point region of feature ``f``: for
    f < ns the slab of segment f (foot of the perpendicular on it, within ``re``), else the
    wedge of vertex f − ns (beyond the end of the previous segment and before the start of the
    next, within ``re``). Padded by ``eps`` (mm). ``rdx``/``rdy`` are 1/dx, 1/dy (0 for 0)."""
    ns = ax.size
    lo, hi = -np.inf, np.inf
    if f < ns:
        if ln[f] == 0.0:
            return 1.0, 0.0
        y0, px = ay[f], x - ax[f]
        e1 = eps * ln[f]
        along_lo, along_hi = -e1 - px * dx[f], ln[f] * ln[f] + e1 - px * dx[f]  # (v − y0)·dy
        if dy[f] > 0.0:
            lo, hi = y0 + along_lo * rdy[f], y0 + along_hi * rdy[f]
        elif dy[f] < 0.0:
            lo, hi = y0 + along_hi * rdy[f], y0 + along_lo * rdy[f]
        elif along_lo > 0.0 or along_hi < 0.0:
            return 1.0, 0.0
        reln = re * ln[f]  # |(p − a) × d| ≤ re·|d|: (v − y0)·dx within px·dy ± re·|d|
        c = px * dy[f]
        if dx[f] > 0.0:
            lo, hi = max(lo, y0 + (c - reln) * rdx[f]), min(hi, y0 + (c + reln) * rdx[f])
        elif dx[f] < 0.0:
            lo, hi = max(lo, y0 + (c + reln) * rdx[f]), min(hi, y0 + (c - reln) * rdx[f])
        elif abs(c) > reln:
            return 1.0, 0.0
        return lo, hi
    k = f - ns  # vertex k = start of segment k = end of segment prev[k]
    q = prev[k]
    vx, vy = ax[k], ay[k]
    px = x - vx
    r2 = re * re - px * px
    if r2 < 0.0:
        return 1.0, 0.0
    r = np.sqrt(r2)
    lo, hi = vy - r, vy + r
    c = -eps * ln[q] - px * dx[q]  # (p − v)·d_prev ≥ 0: (v − vy)·dy_prev ≥ c
    if dy[q] > 0.0:
        lo = max(lo, vy + c * rdy[q])
    elif dy[q] < 0.0:
        hi = min(hi, vy + c * rdy[q])
    elif c > 0.0:
        return 1.0, 0.0
    c = eps * ln[k] - px * dx[k]  # (p − v)·d_next ≤ 0: (v − vy)·dy_next ≤ c
    if dy[k] > 0.0:
        hi = min(hi, vy + c * rdy[k])
    elif dy[k] < 0.0:
        lo = max(lo, vy + c * rdy[k])
    elif c < 0.0:
        return 1.0, 0.0
    return lo, hi


@njit(cache=True, nogil=True, parallel=True)
def _band_pass(gu, gv, ax, ay, bx, by, prev, radius, d2, seg):  # pragma: no cover - jitted
    """Exact squared distance and nearest segment for every pixel within ``radius`` of a segment.

    The nearest point of the polyline to a pixel is either the foot of its perpendicular on a
    segment (the pixel lies in that segment's slab) or a vertex (the pixel lies in the vertex's
    wedge between the normals of its two segments), so evaluating each segment on its slab and
    the two segments of each vertex on its wedge, all cut at ``radius``, finds the exact minimum
    for every pixel within ``radius``: work ∝ the band's area, not segments × area. Rows are
    split in chunks over the threads; features are visited in a fixed order (deterministic)."""
    nu, nv = d2.shape
    ns = ax.size
    r2 = radius * radius
    v0 = gv[0]
    h = gv[1] - gv[0]
    re = radius + 0.5 * h  # ranges are padded; the test d² < r² decides
    eps = 1e-3 * h
    dx = bx - ax
    dy = by - ay
    ln = np.sqrt(dx * dx + dy * dy)
    rdx = np.zeros(ns)
    rdy = np.zeros(ns)
    for s in range(ns):
        if dx[s] != 0.0:
            rdx[s] = 1.0 / dx[s]
        if dy[s] != 0.0:
            rdy[s] = 1.0 / dy[s]
    nchunk = min(nu, 64)
    for c in prange(nchunk):
        i0 = c * nu // nchunk
        i1 = (c + 1) * nu // nchunk
        for f in range(2 * ns):
            if f < ns:
                umin = min(ax[f], bx[f]) - re
                umax = max(ax[f], bx[f]) + re
            else:
                umin = ax[f - ns] - re
                umax = ax[f - ns] + re
            ilo = max(i0, int(np.ceil((umin - gu[0]) / h)))
            ihi = min(i1 - 1, int(np.floor((umax - gu[0]) / h)))
            for i in range(ilo, ihi + 1):
                x = gu[i]
                lo, hi = _feature_range(f, x, ax, ay, dx, dy, ln, rdx, rdy, prev, re, eps)
                lo = (lo - v0) / h
                hi = (hi - v0) / h
                if not (hi >= lo) or hi < 0.0 or lo > nv - 1:
                    continue
                jlo = max(int(np.ceil(max(lo, 0.0))), 0)
                jhi = min(int(np.floor(min(hi, nv - 1.0))), nv - 1)
                s0 = f if f < ns else prev[f - ns]
                s1 = f if f < ns else f - ns
                for j in range(jlo, jhi + 1):
                    e = _seg_d2(x, gv[j], ax[s0], ay[s0], bx[s0], by[s0])
                    s = s0
                    if s1 != s0:
                        e1 = _seg_d2(x, gv[j], ax[s1], ay[s1], bx[s1], by[s1])
                        if e1 < e:
                            e, s = e1, s1
                    if e < r2 and e < d2[i, j]:
                        d2[i, j] = e
                        seg[i, j] = s


@njit(cache=True, nogil=True, inline="always")
def _candidate(x, y, s, bs, best, ax, ay, dx, dy, idd):  # pragma: no cover - jitted
    """The better of (best, bs) and segment ``s`` (−1: none) for the point (x, y)."""
    if s < 0 or s == bs:
        return best, bs
    px, py = x - ax[s], y - ay[s]
    t = min(max((px * dx[s] + py * dy[s]) * idd[s], 0.0), 1.0)
    ex, ey = px - t * dx[s], py - t * dy[s]
    e = ex * ex + ey * ey
    if e < best:
        return e, s
    return best, bs


@njit(cache=True, nogil=True)
def _propagate(gu, gv, ax, ay, bx, by, radius, d2, seg):  # pragma: no cover - jitted
    """Far field: each pixel beyond ``radius`` takes the nearest of its neighbours' segments
    (two raster passes of the 8-neighbourhood, exact point–segment distances), so it holds the
    distance to a real segment of the curve: never below the exact distance, and within a small
    fraction of a pixel of it. Pixels the passes cannot reach (no segment near the grid) are
    done by brute force."""
    nu, nv = d2.shape
    r2 = radius * radius
    ns = ax.size
    dx = bx - ax
    dy = by - ay
    idd = np.zeros(ns)
    for s in range(ns):
        dd = dx[s] * dx[s] + dy[s] * dy[s]
        idd[s] = 1.0 / dd if dd > 0.0 else 0.0
    fixed = d2 < r2
    for i in range(nu):  # top → bottom: from the row above and the left, then from the right
        x = gu[i]
        for j in range(nv):
            if fixed[i, j]:
                continue
            y = gv[j]
            best, bs = d2[i, j], seg[i, j]
            if i > 0:
                best, bs = _candidate(x, y, seg[i - 1, j], bs, best, ax, ay, dx, dy, idd)
                if j > 0:
                    best, bs = _candidate(x, y, seg[i - 1, j - 1], bs, best, ax, ay, dx, dy, idd)
                if j < nv - 1:
                    best, bs = _candidate(x, y, seg[i - 1, j + 1], bs, best, ax, ay, dx, dy, idd)
            if j > 0:
                best, bs = _candidate(x, y, seg[i, j - 1], bs, best, ax, ay, dx, dy, idd)
            d2[i, j] = best
            seg[i, j] = bs
        for j in range(nv - 2, -1, -1):
            if not fixed[i, j]:
                d2[i, j], seg[i, j] = _candidate(
                    x, gv[j], seg[i, j + 1], seg[i, j], d2[i, j], ax, ay, dx, dy, idd
                )
    for i in range(nu - 1, -1, -1):  # bottom → top: from the row below and the right, then left
        x = gu[i]
        for j in range(nv - 1, -1, -1):
            if fixed[i, j]:
                continue
            y = gv[j]
            best, bs = d2[i, j], seg[i, j]
            if i < nu - 1:
                best, bs = _candidate(x, y, seg[i + 1, j], bs, best, ax, ay, dx, dy, idd)
                if j > 0:
                    best, bs = _candidate(x, y, seg[i + 1, j - 1], bs, best, ax, ay, dx, dy, idd)
                if j < nv - 1:
                    best, bs = _candidate(x, y, seg[i + 1, j + 1], bs, best, ax, ay, dx, dy, idd)
            if j < nv - 1:
                best, bs = _candidate(x, y, seg[i, j + 1], bs, best, ax, ay, dx, dy, idd)
            d2[i, j] = best
            seg[i, j] = bs
        for j in range(1, nv):
            if not fixed[i, j]:
                d2[i, j], seg[i, j] = _candidate(
                    x, gv[j], seg[i, j - 1], seg[i, j], d2[i, j], ax, ay, dx, dy, idd
                )
    for i in range(nu):
        for j in range(nv):
            if seg[i, j] < 0:
                for s in range(ns):
                    e = _seg_d2(gu[i], gv[j], ax[s], ay[s], bx[s], by[s])
                    if e < d2[i, j]:
                        d2[i, j] = e
                        seg[i, j] = s


@njit(cache=True, nogil=True, parallel=True)
def _signed_sqrt(gu, gv, ax, ay, bx, by, d2):  # pragma: no cover - jitted
    """d2 → ±√d2 in place, negative inside by the crossing-number (even-odd) rule: per row
    u = gu[i] the crossings of the segments, sorted; a pixel is inside when an odd number of
    them lie below it in v (half-open rule at vertices)."""
    nu, nv = d2.shape
    ns = ax.size
    for i in prange(nu):
        x = gu[i]
        buf = np.empty(ns)
        m = 0
        for s in range(ns):
            if (ax[s] > x) != (bx[s] > x):
                buf[m] = ay[s] + (x - ax[s]) * (by[s] - ay[s]) / (bx[s] - ax[s])
                m += 1
        c = np.sort(buf[:m])
        k = 0
        for j in range(nv):
            y = gv[j]
            while k < m and c[k] < y:
                k += 1
            r = np.sqrt(d2[i, j])
            d2[i, j] = -r if (k & 1) == 1 else r


@njit(cache=True, nogil=True)
def _simplify(ax, ay, prev, tol):  # pragma: no cover - jitted
    """Greedy simplification of closed rings (segment k runs from vertex k to the vertex that
    segment k + 1 starts at; ``prev`` gives the ring structure): each kept chord has every
    skipped vertex within ``tol`` of it, so the simplified curve is within ``tol`` (Hausdorff,
    both ways) of the original. Returns the kept chords (ax, ay, bx, by) and, per original
    segment, the chord that covers it."""
    ns = ax.size
    keep_a = np.empty(ns, dtype=np.int64)
    keep_b = np.empty(ns, dtype=np.int64)
    cover = np.empty(ns, dtype=np.int64)
    m = 0
    start = 0
    while start < ns:
        end = start  # the ring is start .. end (prev[start] == end)
        while end + 1 < ns and prev[end + 1] == end:
            end += 1
        n = end - start + 1
        i = 0
        while i < n:
            e = i + 1  # chord from vertex i to vertex e (mod n), as long as it stays within tol
            while e < n and e - i < 64:
                c = e + 1
                cx, cy = ax[start + (c % n)], ay[start + (c % n)]
                x0, y0 = ax[start + i], ay[start + i]
                ok = True
                for q in range(i + 1, c):
                    d = _seg_d2(ax[start + q], ay[start + q], x0, y0, cx, cy)
                    if d > tol * tol:
                        ok = False
                        break
                if not ok:
                    break
                e = c
            keep_a[m] = start + i
            keep_b[m] = start + (e % n)
            for q in range(i, e):
                cover[start + q] = m
            m += 1
            i = e
        start = end + 1
    sax = np.empty(m)
    say = np.empty(m)
    sbx = np.empty(m)
    sby = np.empty(m)
    for k in range(m):
        sax[k], say[k] = ax[keep_a[k]], ay[keep_a[k]]
        sbx[k], sby[k] = ax[keep_b[k]], ay[keep_b[k]]
    return sax, say, sbx, sby, cover


@njit(cache=True, nogil=True)
def _far_field(gu, gv, ax, ay, prev, radius, d2, seg):  # pragma: no cover - jitted
    """Fill the pixels beyond ``radius`` by propagation (:func:`_propagate`) over the curve
    simplified to within 0.05 pixel (the far field needs no more, and short segments make the
    propagation slow); at least ``radius``."""
    h = gv[1] - gv[0]
    sax, say, sbx, sby, cover = _simplify(ax, ay, prev, 0.05 * h)
    r2 = radius * radius
    nu, nv = d2.shape
    far = np.zeros(d2.shape, dtype=np.bool_)
    for i in range(nu):
        for j in range(nv):
            if seg[i, j] >= 0:
                seg[i, j] = cover[seg[i, j]]
            else:
                far[i, j] = True
    _propagate(gu, gv, sax, say, sbx, sby, radius, d2, seg)
    for i in range(nu):
        for j in range(nv):
            if far[i, j]:
                d2[i, j] = max(d2[i, j], r2)


def _segments(curves) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Start and end coordinates (ax, ay, bx, by) of the segments of closed polylines."""
    if not curves:
        z = np.zeros(0)
        return z, z, z, z
    a = np.concatenate([np.asarray(c, dtype=np.float64) for c in curves])
    b = np.concatenate([np.roll(np.asarray(c, dtype=np.float64), -1, axis=0) for c in curves])
    return (
        np.ascontiguousarray(a[:, 0]),
        np.ascontiguousarray(a[:, 1]),
        np.ascontiguousarray(b[:, 0]),
        np.ascontiguousarray(b[:, 1]),
    )


def _previous(curves) -> np.ndarray:
    """Index of the segment ending where each segment starts (closed polylines)."""
    out, start = [], 0
    for c in curves:
        n = len(c)
        out.append(start + (np.arange(n) - 1) % n)
        start += n
    return np.concatenate(out).astype(np.int64)


def _distance2(gu, gv, curves, radius: float, far: bool):
    """Squared distances (see :func:`polyline_distance`) and the segments as (ax, ay, bx, by)."""
    ax, ay, bx, by = _segments(curves)
    d2 = np.full((gu.size, gv.size), np.inf)
    if ax.size == 0:
        return d2, (ax, ay, bx, by)
    seg = np.full(d2.shape, -1, dtype=np.int64)
    radius = float(max(radius, 0.0))
    prev = _previous(curves)
    _band_pass(gu, gv, ax, ay, bx, by, prev, radius, d2, seg)
    if far:
        _far_field(gu, gv, ax, ay, prev, radius, d2, seg)
    return d2, (ax, ay, bx, by)


def polyline_distance(gu: np.ndarray, gv: np.ndarray, curves, radius: float) -> np.ndarray:
    """Unsigned distance (mm) from every grid sample to a set of closed polylines.

    Parameters
    ----------
    gu, gv : (nu,) and (nv,) float arrays
        Uniform grid axes (mm) of the same spacing; sample ``[i, j]`` is ``(gu[i], gv[j])``.
    curves : sequence of (k, 2) arrays
        Closed polylines, (u, v) vertices in mm, each joined back to its first vertex.
    radius : float
        Radius (mm) of exact evaluation.

    Returns
    -------
    (nu, nv) float64 array
        The distance (mm, never negative). Exact (to rounding, the same point–segment formula
        as a brute-force loop) at every sample within ``radius`` of a curve; beyond, the
        distance to a segment of the curve simplified to within 0.05 pixel, found by
        propagation from the neighbours: at least ``radius`` and within one pixel of the exact
        value (a few hundredths of a pixel in practice). +inf everywhere when ``curves`` holds
        no vertex.
    """
    gu = np.ascontiguousarray(gu, dtype=np.float64)
    gv = np.ascontiguousarray(gv, dtype=np.float64)
    d2, _ = _distance2(gu, gv, curves, radius, True)
    return np.sqrt(d2)


def polygon_sdf(
    gu: np.ndarray, gv: np.ndarray, poly: np.ndarray, radius: float, far: bool = True
) -> np.ndarray:
    """Signed distance (mm, negative inside) from every grid sample to a closed polygon.

    Parameters
    ----------
    gu, gv : (nu,) and (nv,) float arrays
        Uniform grid axes (mm) of the same spacing; sample ``[i, j]`` is ``(gu[i], gv[j])``.
    poly : (k, 2) array
        The polygon's (u, v) vertices in mm, the last joined back to the first; either
        orientation. Degenerate (repeated) vertices and collinear runs are allowed.
    radius : float
        Radius (mm) of exact evaluation.
    far : bool
        Whether to compute the samples farther than ``radius`` from the polygon.

    Returns
    -------
    (nu, nv) float64 array
        The signed distance (mm), negative inside. Exact (to rounding, the same point–segment
        formula as a brute-force loop) at every sample within ``radius`` of the polygon; beyond
        it at least ``radius`` in magnitude and within one pixel of the exact distance (see
        :func:`polyline_distance`), or +inf with ``far=False`` (not computed). +inf everywhere
        when ``poly`` has no vertex.

    Notes
    -----
    Inside is the even-odd rule (crossing numbers along each grid row), so several-loop or
    self-touching polygons are handled like ``matplotlib.path``; a sample lying exactly on an
    edge may get either sign of its zero.
    """
    gu = np.ascontiguousarray(gu, dtype=np.float64)
    gv = np.ascontiguousarray(gv, dtype=np.float64)
    d2, (ax, ay, bx, by) = _distance2(gu, gv, [np.asarray(poly, dtype=np.float64)], radius, far)
    if ax.size:
        _signed_sqrt(gu, gv, ax, ay, bx, by, d2)  # +inf stays +inf outside, −inf inside
    if not far:
        d2[np.isinf(d2)] = np.inf
    return d2


# marching squares ----------------------------------------------------------------------------
def trace_contours(field2d: np.ndarray, gu: np.ndarray, gv: np.ndarray) -> list[np.ndarray]:
    """Closed zero-level curves of a 2-D field (marching squares).

    Parameters
    ----------
    field2d : (nu, nv) float array
        Samples of the field (mm, negative inside) at ``[i, j] = (gu[i], gv[j])``.
    gu, gv : (nu,) and (nv,) float arrays
        Uniform grid axes (mm) of the same spacing.

    Returns
    -------
    list of (k, 2) float64 arrays
        The closed curves as (u, v) vertices in mm, each joined back to its first vertex (not
        repeated), with ``field2d > 0`` on the left of every segment; in the order their first
        crossing is met scanning the grid's edges. Empty when the field does not change sign.

    Notes
    -----
    Each vertex lies on a grid edge, linearly interpolated (the points of
    ``skimage.measure.find_contours``); a saddle cell joins its non-positive corners, so a
    region ``field2d <= 0`` is 8-connected (see :func:`_trace_loops`). A curve that ends on the
    grid's border (a sign change between two outermost samples) is open and is left out, as is
    a closed one of fewer than three vertices.
    """
    h = gu[1] - gu[0]
    pts, starts = _trace_loops(np.ascontiguousarray(field2d, dtype=np.float64))
    out = []
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        if b - a >= 3:
            c = pts[a:b]
            out.append(np.stack([gu[0] + c[:, 0] * h, gv[0] + c[:, 1] * h], axis=1))
    return out


@njit(cache=True, nogil=True)
def _trace_loops(f):  # pragma: no cover - jitted
    """Marching squares at level 0: the closed curves as (points in index coordinates,
    CSR starts), in the order their first crossing is met scanning the edges.

    "Above" is ``f > 0``. A crossing lies on a lattice edge, linearly interpolated (the same
    points as ``skimage.measure.find_contours``). Walking a cell's boundary counter-clockwise
    (i right, j up), each segment runs from a crossing where the walk leaves the above set to
    the next one where it enters it (above on the segment's left), so every crossing has one
    segment out and, in the neighbouring cell, one in. A saddle cell joins its below corners
    (the inside of a fill or a section is 8-connected, as ``find_contours``'s default has
    it). Curves that reach the grid's edge stay open and are dropped. A sample exactly on
    the level is one point of its curve, however many of its edges cross there.
    """
    n0, n1 = f.shape
    above = np.empty((n0, n1), np.bool_)
    n = 0  # crossings: edges whose ends differ
    for i in range(n0):
        for j in range(n1):
            above[i, j] = f[i, j] > 0.0
            if j > 0 and above[i, j] != above[i, j - 1]:
                n += 1
            if i > 0 and above[i, j] != above[i - 1, j]:
                n += 1
    # crossing ids, given as the cells are met, of the edges along i (at (i, j): f[i, j]–
    # f[i + 1, j]) and along j
    ei = np.full((n0, n1), -1, np.int32)
    ej = np.full((n0, n1), -1, np.int32)
    pts = np.empty((n, 2))
    nxt = np.full(n, -1, np.int64)
    e = np.empty(4, np.int64)
    leave = np.empty(4, np.bool_)
    m_pts = 0
    for i in range(n0 - 1):
        for j in range(n1 - 1):
            # corners counter-clockwise: (i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)
            c0, c1 = above[i, j], above[i + 1, j]
            c2, c3 = above[i + 1, j + 1], above[i, j + 1]
            if c0 == c1 and c1 == c2 and c2 == c3:
                continue
            leave[0], leave[1], leave[2], leave[3] = c0, c1, c2, c3  # from an above corner
            m = 0
            for k in range(4):
                e[k] = -1
                if leave[k] == leave[(k + 1) % 4]:
                    continue
                m += 1
                # the edge's lattice origin and axis
                if k == 0:
                    a0, b0, along_i = i, j, True
                elif k == 1:
                    a0, b0, along_i = i + 1, j, False
                elif k == 2:
                    a0, b0, along_i = i, j + 1, True
                else:
                    a0, b0, along_i = i, j, False
                ids = ei if along_i else ej
                if ids[a0, b0] < 0:
                    ids[a0, b0] = m_pts
                    v = f[a0, b0]
                    if along_i:
                        pts[m_pts, 0] = a0 + (0.0 - v) / (f[a0 + 1, b0] - v)
                        pts[m_pts, 1] = b0
                    else:
                        pts[m_pts, 0] = a0
                        pts[m_pts, 1] = b0 + (0.0 - v) / (f[a0, b0 + 1] - v)
                    m_pts += 1
                e[k] = ids[a0, b0]
            if m == 2:
                a = b = -1
                for k in range(4):
                    if e[k] >= 0:
                        if leave[k]:
                            a = e[k]
                        else:
                            b = e[k]
                nxt[a] = b
            else:  # a saddle: the below corners are joined, each above corner cut off
                s = 0 if c0 else 1  # the walk leaves the above set on edges s and s + 2
                nxt[e[s]] = e[(s + 3) % 4]
                nxt[e[s + 2]] = e[s + 1]
    n = m_pts
    out = np.empty((n, 2))
    starts = np.zeros(n + 1, np.int64)
    seen = np.zeros(n, np.bool_)
    m = 0
    q = 0
    for p0 in range(n):
        if seen[p0]:
            continue
        # walk forward; keep the loop only if it closes
        p = p0
        k = q
        closed = False
        while p >= 0 and not seen[p]:
            seen[p] = True
            # (a corner exactly on the level is the crossing of all its edges: once is enough)
            if k == q or out[k - 1, 0] != pts[p, 0] or out[k - 1, 1] != pts[p, 1]:
                out[k, 0], out[k, 1] = pts[p, 0], pts[p, 1]
                k += 1
            p = nxt[p]
            if p == p0:
                closed = True
                break
        if closed:
            if k - q > 1 and out[k - 1, 0] == out[q, 0] and out[k - 1, 1] == out[q, 1]:
                k -= 1
            q = k
            m += 1
            starts[m] = q
    return out[:q], starts[: m + 1]


__all__ = ["polygon_sdf", "polyline_distance", "trace_contours"]
