"""Closest-point transform: the exact distance to a triangle mesh in a narrow band, by
scan-converting the Voronoi regions of the mesh's faces, edges and vertices (Mauch's CSC
algorithm, "A fast algorithm for computing the closest point and distance transform", 2000).

Every sample within the band of a mesh has a closest point, and that point lies in the
interior of a face, in the interior of an edge or at a vertex. Each feature's candidates are
the samples where it *can* be the closest point, a convex polyhedron cut out by half-spaces
that the closest point's optimality implies:

- **face** (the plane distance): the prism over the face, ``|n·(p − a)| <= band`` and the
  sample projecting inside all three edges;
- **edge** ``v–w`` (the distance to the segment): the slab between the planes through ``v``
  and ``w`` normal to the edge, and the sample projecting *outside* the edge in every face
  that shares it — a wedge on the convex side of the edge, empty on its concave side;
- **vertex** ``v`` (the distance to the point): ``(p − v)·(w − v) <= 0`` for every
  neighbour ``w`` — the polar cone of the edges at ``v``, empty at a saddle.

A sample takes the least value over the features whose region holds it. The regions are
necessary conditions, so the true closest feature is always among them. Every region is
widened by a slack of 1e-7 voxel on each half-space, against rounding: edges and vertices only
gain candidates whose distance is exact, and a face's plane distance at a sample that close to
its prism is within ~1e-7 voxel of the distance to the face.

The work is the band's volume times how much the regions overlap, instead of the band's
volume times the ~80 triangles within a band of every sample that plain rasterisation tests
(:mod:`bonescaffold.kernel.mesh_to_volume`). On marching-cubes meshes the values are the
rasteriser's bit for bit, at 1.5x its speed at 0.2 mm (``benchmarks/bench_closest_point.py``):
what is left is the set-up of ~3 regions per triangle, not the samples.

Conventions: the arithmetic is in the world lattice's index units (vertices as ``x / voxel``,
samples at their integer lattice indices), so a sample's value depends only on the sample and
the features near it, never on the box it is computed in: a sub-box gets the values the whole
box has there (the finishing step patches regions this way). Distances are
squared voxels until :func:`band_distance` turns them into mm. Threads own disjoint slabs of
axis 0 (each face is binned into every slab its features reach and clipped to it), and the
minimum does not depend on the order of the features, so neither does the result.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numba
import numpy as np
from numba import njit, prange

from ..mesh.adjacency import vertex_faces, vertex_ring

#: voxels: every half-space of a region is moved out by this much (regions may only grow)
_SLACK = 1e-7
#: a triangle is "flat" (no face region, no say in its edges' wedges) below this sin² of its
#: corner angle, as in mesh_to_volume
_DEGENERATE_SIN2 = 1e-20
#: a cut whose column coefficient is below this is treated as not depending on the column
_TINY = 1e-12
#: Fourier–Motzkin row bounds use only cuts with 1 / |column coefficient| below this, and
#: treat a row cut's w coefficient below _FM_TINY as zero
_FM_MAX_INV = 20.0
_FM_TINY = 1e-9
#: regions whose index box has at most this many columns skip the Fourier–Motzkin bounds
_FM_MIN_COLUMNS = 24
#: lattice indices are below this in magnitude (a 10 m box at 1 µm)
_MAX_INDEX = 1e7
#: at most this many half-spaces per region; a region cut by fewer is only larger
_MAX_CUTS = 24
#: slabs per thread along axis 0 (one: a face near a slab's end is set up in both slabs, and
#: the face counts balance the slabs well enough)
_SLABS_PER_THREAD = 1


#: the mesh in index units: vertices, faces, unit normals, outward in-plane edge normals, flat
#: flags, and the faces at every vertex (CSR)
_Mesh = namedtuple("_Mesh", "V F N M flat vptr vfaces")
#: where a slab writes: squared distances (flat), strides, lattice index of the first sample,
#: the slab's first and last lattice index
_Out = namedtuple("_Out", "d2 strides box_lo slab_lo slab_hi")
#: one thread's scratch: a region's cuts G·(p − P) <= lim, its value's parameters q, float and
#: index boxes, the scan's sorted cuts and row cuts, small vectors
_Scratch = namedtuple("_Scratch", "G P lim q flo fhi ilo ihi up dn fl sc cut2")


# ---------------------------------------------------------------------------------------------
# mesh set-up: per-face frames, vertex → faces
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _unit(x0, x1, x2):  # pragma: no cover - jitted
    nn = x0 * x0 + x1 * x1 + x2 * x2
    inv = 1.0 / math.sqrt(nn) if nn > 0.0 else 0.0
    return x0 * inv, x1 * inv, x2 * inv


@njit(cache=True, nogil=True, inline="always")
def _cross(x0, x1, x2, y0, y1, y2):  # pragma: no cover - jitted
    return x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0


@njit(cache=True, nogil=True, parallel=True)
def _face_frames(V, F):  # pragma: no cover - jitted
    """Unit normal (nf, 3), outward in-plane edge normals (nf, 3, 3: edge 0 = a→b, 1 = b→c,
    2 = c→a) and the flat flag of every face."""
    nf = F.shape[0]
    N = np.zeros((nf, 3))
    M = np.zeros((nf, 3, 3))
    flat = np.zeros(nf, np.bool_)
    for f in prange(nf):
        a, b, c = F[f, 0], F[f, 1], F[f, 2]
        e = np.empty((3, 3))
        for d in range(3):
            e[0, d] = V[b, d] - V[a, d]
            e[1, d] = V[c, d] - V[b, d]
            e[2, d] = V[a, d] - V[c, d]
        c0, c1, c2 = _cross(e[0, 0], e[0, 1], e[0, 2], -e[2, 0], -e[2, 1], -e[2, 2])
        l0 = e[0, 0] ** 2 + e[0, 1] ** 2 + e[0, 2] ** 2
        l2 = e[2, 0] ** 2 + e[2, 1] ** 2 + e[2, 2] ** 2
        if c0 * c0 + c1 * c1 + c2 * c2 <= _DEGENERATE_SIN2 * l0 * l2:
            flat[f] = True
            continue
        n0, n1, n2 = _unit(c0, c1, c2)
        N[f, 0], N[f, 1], N[f, 2] = n0, n1, n2
        for k in range(3):
            m0, m1, m2 = _cross(e[k, 0], e[k, 1], e[k, 2], n0, n1, n2)
            M[f, k, 0], M[f, k, 1], M[f, k, 2] = _unit(m0, m1, m2)
    return N, M, flat


@njit(cache=True, nogil=True)
def _face_slabs(V, F, box_lo, shape, reach, n_slabs):  # pragma: no cover - jitted
    """Cut box axis 0 into ``n_slabs`` slabs of about equal face counts and bin every face
    into the slabs its features can write to (its x range grown by ``reach``; faces whose
    box grown by ``reach`` misses the box are left out): (slab bounds, CSR ptr, faces)."""
    nf = F.shape[0]
    n0 = shape[0]
    first = np.empty(nf, np.int64)
    last = np.empty(nf, np.int64)
    hist = np.zeros(n0 + 1, np.int64)
    for f in range(nf):
        miss = False
        for d in range(1, 3):
            c_lo = min(V[F[f, 0], d], V[F[f, 1], d], V[F[f, 2], d]) - reach - 1.0
            c_hi = max(V[F[f, 0], d], V[F[f, 1], d], V[F[f, 2], d]) + reach + 1.0
            miss = miss or c_hi < box_lo[d] or c_lo > box_lo[d] + shape[d] - 1
        x_lo = min(V[F[f, 0], 0], V[F[f, 1], 0], V[F[f, 2], 0])
        x_hi = max(V[F[f, 0], 0], V[F[f, 1], 0], V[F[f, 2], 0])
        a = max(math.floor(x_lo - reach) - 1 - box_lo[0], 0)
        b = min(math.ceil(x_hi + reach) + 1 - box_lo[0], n0 - 1)
        if miss:
            a, b = 1, 0
        first[f], last[f] = a, b
        if a <= b:
            hist[(a + b) // 2 + 1] += 1
    for i in range(n0):
        hist[i + 1] += hist[i]
    total = hist[n0]
    bounds = np.empty(n_slabs + 1, np.int64)
    bounds[0] = 0
    s = 1
    for i in range(1, n0):
        if s < n_slabs and hist[i] * n_slabs >= s * total:
            bounds[s] = i
            s += 1
    bounds[s] = n0
    bounds = bounds[: s + 1]
    ns = s
    count = np.zeros(ns + 1, np.int64)
    # slab of every x index
    slab_of = np.empty(n0, np.int64)
    for q in range(ns):
        for i in range(bounds[q], bounds[q + 1]):
            slab_of[i] = q
    for f in range(nf):
        if first[f] <= last[f]:
            for q in range(slab_of[first[f]], slab_of[last[f]] + 1):
                count[q + 1] += 1
    for q in range(ns):
        count[q + 1] += count[q]
    pos = count[:-1].copy()
    faces = np.empty(count[ns], np.int64)
    for f in range(nf):
        if first[f] <= last[f]:
            for q in range(slab_of[first[f]], slab_of[last[f]] + 1):
                faces[pos[q]] = f
                pos[q] += 1
    return bounds, count, faces


# ---------------------------------------------------------------------------------------------
# scan conversion of one region
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _other_axes(col):  # pragma: no cover - jitted
    if col == 0:
        return 1, 2
    if col == 1:
        return 0, 2
    return 0, 1


@njit(cache=True, nogil=True, inline="always")
def _scan(out, lo, hi, col, nc, kind, buf):  # pragma: no cover - jitted
    """Lower ``d2`` (flat, squared voxels) at the samples of the lattice-index box [lo, hi]
    (inclusive) that satisfy the ``nc`` cuts ``G[r]·(p − P[r]) <= lim[r]`` of ``buf``, column
    by column along axis ``col``. ``out`` = (d2, its strides, the lattice index of its first
    sample, the slab's first and last index).

    The value is, by ``kind``: 0 the squared plane distance (q = n, a); 1 the squared
    distance to the segment (q = v, w − v, 1 / |w − v|²); 2 the squared distance to the point
    (q = v).

    Each cut is ``G·p <= R`` with ``R = lim + G·P``, a fixed function of the feature, so
    whether a sample is visited depends on the sample and the feature only, never on the
    box. Cuts are split by the sign of their column coefficient once, then each column costs
    a multiply-add per cut.
    """
    d2, strides, box_lo = out.d2, out.strides, out.box_lo
    G, P, lim, q = buf.G, buf.P, buf.lim, buf.q
    up, dn, fl, cut2 = buf.up, buf.dn, buf.fl, buf.cut2
    a0, a1 = _other_axes(col)
    # up/dn: (G[a0], G[a1], R, 1 / G[col]) of the cuts bounding k from above/below; fl: the
    # cuts that do not depend on k (scratch arrays of _MAX_CUTS rows)
    n_up = n_dn = n_fl = 0
    for r in range(nc):
        R = lim[r] + (G[r, 0] * P[r, 0] + G[r, 1] * P[r, 1] + G[r, 2] * P[r, 2])
        m = G[r, col]
        if m > _TINY:
            up[n_up, 0], up[n_up, 1], up[n_up, 2], up[n_up, 3] = G[r, a0], G[r, a1], R, 1.0 / m
            n_up += 1
        elif m < -_TINY:
            dn[n_dn, 0], dn[n_dn, 1], dn[n_dn, 2], dn[n_dn, 3] = G[r, a0], G[r, a1], R, 1.0 / m
            n_dn += 1
        else:  # k-free: m k is below |m| |k| <= _TINY * _MAX_INDEX, within the slack
            fl[n_fl, 0], fl[n_fl, 1], fl[n_fl, 2] = G[r, a0], G[r, a1], R + _TINY * _MAX_INDEX
            n_fl += 1
    # the columns where the k-interval is not empty, by Fourier–Motzkin elimination of k:
    # every pair of an upper and a lower bound (the box's ends included) is a cut on (u, w),
    # A u + B w <= C. Only well-conditioned cuts take part: leaving cuts out only widens the
    # rows, and which samples are visited is still decided per column by every cut.
    kc0, kc1 = float(lo[col]), float(hi[col])
    nw0 = nw1 = nw2 = 0  # counts of w-upper, w-lower and w-free cuts in cut2[0], [1], [2]
    # a region of few columns is cheaper to scan column by column than to bound first
    few = (hi[a0] - lo[a0] + 1) * (hi[a1] - lo[a1] + 1) <= _FM_MIN_COLUMNS
    for i in range(0 if few else n_up + 1):
        if i < n_up and up[i, 3] > _FM_MAX_INV:
            continue
        for j in range(n_dn + 1):
            if j < n_dn and dn[j, 3] < -_FM_MAX_INV:
                continue
            if i < n_up:
                ai, bi, ci = up[i, 0] * up[i, 3], up[i, 1] * up[i, 3], up[i, 2] * up[i, 3]
            else:  # the box's upper end: k <= kc1
                ai, bi, ci = 0.0, 0.0, kc1
            if j < n_dn:
                aj, bj, cj = dn[j, 0] * dn[j, 3], dn[j, 1] * dn[j, 3], dn[j, 2] * dn[j, 3]
            else:
                aj, bj, cj = 0.0, 0.0, kc0
            nw0, nw1, nw2 = _add_cut2(cut2, nw0, nw1, nw2, ai - aj, bi - bj, ci - cj + 1e-6)
    for r in range(n_fl):
        nw0, nw1, nw2 = _add_cut2(cut2, nw0, nw1, nw2, fl[r, 0], fl[r, 1], fl[r, 2] + 1e-6)
    sc = strides[col]
    for u in range(lo[a0], hi[a0] + 1):
        w0, w1 = float(lo[a1]), float(hi[a1])
        for r in range(nw0):
            w1 = min(w1, (cut2[0, r, 1] - cut2[0, r, 0] * u) * cut2[0, r, 2])
        for r in range(nw1):
            w0 = max(w0, (cut2[1, r, 1] - cut2[1, r, 0] * u) * cut2[1, r, 2])
        for r in range(nw2):
            if cut2[2, r, 0] * u > cut2[2, r, 1]:
                w1 = w0 - 1.0
        if not w0 <= w1:  # (before converting: an empty range may hold values past int64)
            continue
        for w in range(math.ceil(w0), math.floor(w1) + 1):
            t0, t1 = kc0, kc1
            for r in range(n_up):
                t1 = min(t1, (up[r, 2] - up[r, 0] * u - up[r, 1] * w) * up[r, 3])
            for r in range(n_dn):
                t0 = max(t0, (dn[r, 2] - dn[r, 0] * u - dn[r, 1] * w) * dn[r, 3])
            for r in range(n_fl):
                if fl[r, 0] * u + fl[r, 1] * w > fl[r, 2]:
                    t1 = t0 - 1.0
            if not t0 <= t1:
                continue
            k0 = math.ceil(t0)
            k1 = math.floor(t1)
            base = (u - box_lo[a0]) * strides[a0] + (w - box_lo[a1]) * strides[a1]
            base -= box_lo[col] * sc
            for k in range(k0, k1 + 1):
                if col == 0:
                    x, y, z = float(k), float(u), float(w)
                elif col == 1:
                    x, y, z = float(u), float(k), float(w)
                else:
                    x, y, z = float(u), float(w), float(k)
                if kind == 0:
                    h = q[0] * (x - q[3]) + q[1] * (y - q[4]) + q[2] * (z - q[5])
                    val = h * h
                elif kind == 1:
                    x0, x1, x2 = x - q[0], y - q[1], z - q[2]
                    t = min(max((x0 * q[3] + x1 * q[4] + x2 * q[5]) * q[6], 0.0), 1.0)
                    y0, y1, y2 = x0 - t * q[3], x1 - t * q[4], x2 - t * q[5]
                    val = y0 * y0 + y1 * y1 + y2 * y2
                else:
                    x0, x1, x2 = x - q[0], y - q[1], z - q[2]
                    val = x0 * x0 + x1 * x1 + x2 * x2
                idx = base + k * sc
                v32 = np.float32(val)
                if v32 < d2[idx]:
                    d2[idx] = v32


@njit(cache=True, nogil=True, inline="always")
def _add_cut2(cut2, n0, n1, n2, a, b, c):  # pragma: no cover - jitted
    """File the cut a u + b w <= c by the sign of b: (a, c, 1 / b) into cut2[0] (an upper
    bound of w) or cut2[1] (a lower one), (a, c + slack) into cut2[2] when b is ~0; returns
    the new counts."""
    if b > _FM_TINY:
        cut2[0, n0, 0], cut2[0, n0, 1], cut2[0, n0, 2] = a, c, 1.0 / b
        return n0 + 1, n1, n2
    if b < -_FM_TINY:
        cut2[1, n1, 0], cut2[1, n1, 1], cut2[1, n1, 2] = a, c, 1.0 / b
        return n0, n1 + 1, n2
    cut2[2, n2, 0], cut2[2, n2, 1] = a, c + _FM_TINY * _MAX_INDEX
    return n0, n1, n2 + 1


@njit(cache=True, nogil=True, inline="always")
def _bbox_add(lo, hi, x0, x1, x2):  # pragma: no cover - jitted
    lo[0], hi[0] = min(lo[0], x0), max(hi[0], x0)
    lo[1], hi[1] = min(lo[1], x1), max(hi[1], x1)
    lo[2], hi[2] = min(lo[2], x2), max(hi[2], x2)


@njit(cache=True, nogil=True, inline="always")
def _argmax_abs(x0, x1, x2):  # pragma: no cover - jitted
    a0, a1, a2 = abs(x0), abs(x1), abs(x2)
    if a0 >= a1 and a0 >= a2:
        return 0
    return 1 if a1 >= a2 else 2


@njit(cache=True, nogil=True, inline="always")
def _index_box(flo, fhi, grow, out, ilo, ihi):  # pragma: no cover - jitted
    """Integer box [ilo, ihi] of the float box [flo − grow, fhi + grow] within the slab box;
    False when empty."""
    for d in range(3):
        ilo[d] = max(math.ceil(flo[d] - grow - 1e-6), out.slab_lo[d])
        ihi[d] = min(math.floor(fhi[d] + grow + 1e-6), out.slab_hi[d])
        if ihi[d] < ilo[d]:
            return False
    return True


# ---------------------------------------------------------------------------------------------
# the three kinds of region
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _face_region(f, mesh, B, L, out, buf):  # pragma: no cover - jitted
    """The prism over face ``f``: plane distance."""
    V, F, N, M, flat = mesh.V, mesh.F, mesh.N, mesh.M, mesh.flat
    G, P, lim, q = buf.G, buf.P, buf.lim, buf.q
    flo, fhi, ilo, ihi = buf.flo, buf.fhi, buf.ilo, buf.ihi
    if flat[f]:
        return
    n0, n1, n2 = N[f, 0], N[f, 1], N[f, 2]
    flo[:] = np.inf
    fhi[:] = -np.inf
    for c in range(3):
        x = F[f, c]
        for s in (-B, B):
            _bbox_add(flo, fhi, V[x, 0] + s * n0, V[x, 1] + s * n1, V[x, 2] + s * n2)
    if not _index_box(flo, fhi, 0.0, out, ilo, ihi):
        return
    a = F[f, 0]
    for d in range(3):
        G[0, d], P[0, d] = N[f, d], V[a, d]
        G[1, d], P[1, d] = -N[f, d], V[a, d]
        for k in range(3):
            G[2 + k, d], P[2 + k, d] = M[f, k, d], V[F[f, k], d]
        q[d], q[3 + d] = N[f, d], V[a, d]
    lim[0] = lim[1] = L
    lim[2] = lim[3] = lim[4] = _SLACK
    _scan(out, ilo, ihi, _argmax_abs(n0, n1, n2), 5, 0, buf)


@njit(cache=True, nogil=True, inline="always")
def _edge_region(f, k, mesh, B, out, buf):  # pragma: no cover - jitted
    """The wedge of edge ``k`` of face ``f`` (if ``f`` is the first face holding it):
    distance to the segment."""
    V, F, M, flat, vptr, vfaces = mesh.V, mesh.F, mesh.M, mesh.flat, mesh.vptr, mesh.vfaces
    G, P, lim, q = buf.G, buf.P, buf.lim, buf.q
    flo, fhi, ilo, ihi = buf.flo, buf.fhi, buf.ilo, buf.ihi
    v, w = F[f, k], F[f, (k + 1) % 3]
    if v == w:
        return
    # the first face holding the edge handles it (v's faces are sorted: stop at f)
    first = vptr[v]
    while first < vptr[v + 1] and vfaces[first] < f:
        g = vfaces[first]
        if F[g, 0] == w or F[g, 1] == w or F[g, 2] == w:
            return
        first += 1
    d0, d1, d2_ = V[w, 0] - V[v, 0], V[w, 1] - V[v, 1], V[w, 2] - V[v, 2]
    ll = d0 * d0 + d1 * d1 + d2_ * d2_
    if ll == 0.0:
        return
    e0, e1, e2 = _unit(d0, d1, d2_)
    for d in range(3):
        P[0, d], P[1, d] = V[v, d], V[w, d]
    G[0, 0], G[0, 1], G[0, 2] = -e0, -e1, -e2
    G[1, 0], G[1, 1], G[1, 2] = e0, e1, e2
    nc = 2
    nt = 0
    t = buf.sc[:2]
    # every non-flat face holding the edge cuts
    for i in range(first, vptr[v + 1]):
        g = vfaces[i]
        kk = -1
        if F[g, 0] == w:
            kk = 0
        elif F[g, 1] == w:
            kk = 1
        elif F[g, 2] == w:
            kk = 2
        if kk < 0 or flat[g]:
            continue
        # the edge of g from v to w or back: it starts at w (kk) or ends there (kk - 1)
        ke = kk if F[g, (kk + 1) % 3] == v else (kk + 2) % 3
        if nc < _MAX_CUTS:
            for d in range(3):
                G[nc, d], P[nc, d] = -M[g, ke, d], V[v, d]
            nc += 1
        if nt < 2:
            for d in range(3):
                t[nt, d] = M[g, ke, d]
        nt += 1
    for r in range(nc):
        lim[r] = _SLACK
    flo[:] = np.inf
    fhi[:] = -np.inf
    grow = B
    col = _argmax_abs(e0, e1, e2)
    if nt == 2:
        b0, b1, b2 = _cross(e0, e1, e2, t[0, 0], t[0, 1], t[0, 2])
        b0, b1, b2 = _unit(b0, b1, b2)
        s = b0 * t[1, 0] + b1 * t[1, 1] + b2 * t[1, 2]
        opposite = t[0, 0] * t[1, 0] + t[0, 1] * t[1, 1] + t[0, 2] * t[1, 2] < 0.0
        if abs(s) < 0.05 and opposite:  # nearly flat: a thin sheet along ±b (side not robust)
            for x in (v, w):
                for sg in (-B, B):
                    _bbox_add(flo, fhi, V[x, 0] + sg * b0, V[x, 1] + sg * b1, V[x, 2] + sg * b2)
            grow = B * 1.1 * abs(s)
            col = _argmax_abs(t[0, 0], t[0, 1], t[0, 2])
        elif abs(s) >= 0.05:  # (else a knife edge, the faces folded onto each other: the
            # wedge is nearly a half-cylinder, and the whole cylinder bounds it)
            sg = 1.0 if s > 0 else -1.0
            u0, u1, u2 = sg * b0, sg * b1, sg * b2
            c0, c1, c2 = _cross(e0, e1, e2, t[1, 0], t[1, 1], t[1, 2])
            c0, c1, c2 = _unit(c0, c1, c2)
            if c0 * t[0, 0] + c1 * t[0, 1] + c2 * t[0, 2] < 0.0:
                c0, c1, c2 = -c0, -c1, -c2
            cc = u0 * c0 + u1 * c1 + u2 * c2
            if cc >= -0.5:  # sector below 120°: inside the triangle (0, u, tip, c)
                k_ = 1.0 / (1.0 + cc)
                for x in (v, w):
                    x0, x1, x2 = V[x, 0], V[x, 1], V[x, 2]
                    _bbox_add(flo, fhi, x0, x1, x2)
                    _bbox_add(flo, fhi, x0 + B * u0, x1 + B * u1, x2 + B * u2)
                    _bbox_add(flo, fhi, x0 + B * c0, x1 + B * c1, x2 + B * c2)
                    _bbox_add(
                        flo, fhi,
                        x0 + B * k_ * (u0 + c0), x1 + B * k_ * (u1 + c1), x2 + B * k_ * (u2 + c2),
                    )  # fmt: skip
                grow = 0.0
                s0, s1, s2 = _cross(e0, e1, e2, u0 + c0, u1 + c1, u2 + c2)
                col = _argmax_abs(s0, s1, s2)
    if grow == B:  # the whole cylinder
        for x in (v, w):
            _bbox_add(flo, fhi, V[x, 0], V[x, 1], V[x, 2])
    if not _index_box(flo, fhi, grow, out, ilo, ihi):
        return
    for d in range(3):
        q[d] = V[v, d]
    q[3], q[4], q[5], q[6] = d0, d1, d2_, 1.0 / ll
    _scan(out, ilo, ihi, col, nc, 1, buf)


@njit(cache=True, nogil=True, inline="always")
def _vertex_region(f, c, mesh, B, out, buf):  # pragma: no cover - jitted
    """The polar cone of vertex ``c`` of face ``f`` (if ``f`` is its first face): distance
    to the point."""
    V, F, N, flat, vptr, vfaces = mesh.V, mesh.F, mesh.N, mesh.flat, mesh.vptr, mesh.vfaces
    G, P, lim, q = buf.G, buf.P, buf.lim, buf.q
    flo, fhi, ilo, ihi = buf.flo, buf.fhi, buf.ilo, buf.ihi
    v = F[f, c]
    if vfaces[vptr[v]] != f:
        return
    for cc in range(c):
        if F[f, cc] == v:
            return
    nbar = buf.sc[2]
    nbar[:] = 0.0
    for i in range(vptr[v], vptr[v + 1]):
        if not flat[vfaces[i]]:
            for d in range(3):
                nbar[d] += N[vfaces[i], d]
    # (ilo as scratch for the neighbours' ids: it is set only after the cone's box)
    n_ids = vertex_ring(v, vfaces[vptr[v] : vptr[v + 1]], vptr[v + 1] - vptr[v], F, ilo)
    nn = 0
    for r in range(n_ids):
        w = ilo[r]
        x0, x1, x2 = V[w, 0] - V[v, 0], V[w, 1] - V[v, 1], V[w, 2] - V[v, 2]
        if x0 == 0.0 and x1 == 0.0 and x2 == 0.0:
            continue
        G[nn, 0], G[nn, 1], G[nn, 2] = _unit(x0, x1, x2)
        for d in range(3):
            P[nn, d] = V[v, d]
        lim[nn] = _SLACK
        nn += 1
    # the ball of the band around v bounds the cone; the rows and columns the cone's own
    # cuts leave are found by the scan, and a cap g·(p − v) <= B (any unit g) keeps the
    # cone out of the ball's box corners
    g0, g1, g2 = _unit(nbar[0], nbar[1], nbar[2])
    if nn < _MAX_CUTS and (g0 != 0.0 or g1 != 0.0 or g2 != 0.0):
        G[nn, 0], G[nn, 1], G[nn, 2] = g0, g1, g2
        for d in range(3):
            P[nn, d] = V[v, d]
        lim[nn] = B
        nn += 1
    for d in range(3):
        q[d] = flo[d] = fhi[d] = V[v, d]
    col = _argmax_abs(g0, g1, g2)
    if not _index_box(flo, fhi, B, out, ilo, ihi):
        return
    _scan(out, ilo, ihi, col, nn, 2, buf)


@njit(cache=True, nogil=True, _nrt=False)
def _slab(s, mesh, bounds, sptr, sfaces, box_lo, shape, B, d2, buf):  # pragma: no cover - jitted
    """Every region of every face binned into slab ``s``, clipped to it. (Compiled without
    reference counting: it allocates nothing, and the count updates of its many array
    arguments would cost more than the scan of a small region.)"""
    strides = (shape[1] * shape[2], shape[2], 1)
    slab_lo = (box_lo[0] + bounds[s], box_lo[1], box_lo[2])
    slab_hi = (box_lo[0] + bounds[s + 1] - 1, box_lo[1] + shape[1] - 1, box_lo[2] + shape[2] - 1)
    out = _Out(d2, strides, box_lo, slab_lo, slab_hi)
    L = B * (1.0 + 1e-9) + 1e-9
    for i in range(sptr[s], sptr[s + 1]):
        f = sfaces[i]
        _face_region(f, mesh, B, L, out, buf)
        for k in range(3):
            _edge_region(f, k, mesh, B, out, buf)
            _vertex_region(f, k, mesh, B, out, buf)


@njit(cache=True, nogil=True, parallel=True)
def _transform(mesh, bounds, sptr, sfaces, box_lo, shape, B, d2):  # pragma: no cover - jitted
    """All slabs in parallel, each with its own scratch arrays; each first sets its part of
    ``d2`` (uninitialised) to the band² (the slabs are contiguous runs of ``d2``)."""
    for s in prange(len(bounds) - 1):
        d2[bounds[s] * shape[1] * shape[2] : bounds[s + 1] * shape[1] * shape[2]] = np.float32(
            B * B
        )
        n = _MAX_CUTS
        buf = _Scratch(
            np.empty((n, 3)), np.empty((n, 3)), np.empty(n), np.empty(7),
            np.empty(3), np.empty(3), np.empty(n, np.int64), np.empty(3, np.int64),
            np.empty((n, 4)), np.empty((n, 4)), np.empty((n, 3)), np.empty((3, 3)),
            np.empty((3, (n + 1) ** 2 + n, 3)),
        )  # fmt: skip
        # one signature: the parallel and the serial lowering of the loop index differ
        _slab(np.int64(s), mesh, bounds, sptr, sfaces, box_lo, shape, B, d2, buf)


@njit(cache=True, nogil=True, parallel=True)
def _to_mm(d2, bb, h, band):  # pragma: no cover - jitted
    """Squared voxels → mm clamped to the band, in place; samples no region lowered below
    ``bb`` (the band², as initialised) are the band exactly."""
    for i in prange(d2.shape[0]):
        d2[i] = band if d2[i] >= bb else min(np.float32(math.sqrt(d2[i]) * h), band)


def band_distance(
    vertices: np.ndarray,
    faces: np.ndarray,
    offset: np.ndarray,
    shape: tuple[int, int, int],
    voxel: float,
    band: float,
    *,
    squared: bool = False,
) -> np.ndarray:
    """Exact distance (mm) from every sample of the box (offset, shape) to the nearest
    triangle, as float32 (nx, ny, nz); ``band`` (mm) where it is ``band`` or more.

    ``squared``: return the squared distance in voxels² instead (flat, C order; ``(band /
    voxel)²`` where it is at least that), for a caller that converts it in its own pass.

    ``vertices`` in mm (world frame), ``faces`` (m, 3) indices; any mesh (holes, duplicate
    vertices or faces, several components). Sample ``[i, j, k]`` sits at ``(offset + (i, j,
    k)) * voxel`` mm. Inputs are assumed valid (see
    :func:`bonescaffold.kernel.mesh_to_volume.unsigned_distance`).
    """
    shape = tuple(int(s) for s in shape)
    V = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64) / float(voxel))
    F = np.ascontiguousarray(faces, dtype=np.int64)
    B = float(band) / float(voxel)
    if not len(F):
        d2 = np.full(int(np.prod(shape)), B * B, dtype=np.float32)
    else:
        d2 = np.empty(int(np.prod(shape)), dtype=np.float32)  # set by the slabs
        box_lo = np.asarray(offset, dtype=np.int64).reshape(3)
        N, M, flat = _face_frames(V, F)
        vptr, vfaces = vertex_faces(F, len(V))
        n_slabs = max(1, min(shape[0], _SLABS_PER_THREAD * numba.get_num_threads()))
        shp = np.asarray(shape, np.int64)
        bounds, sptr, sfaces = _face_slabs(V, F, box_lo, shp, B, n_slabs)
        mesh = _Mesh(V, F, N, M, flat, vptr, vfaces)
        _transform(mesh, bounds, sptr, sfaces, box_lo, shp, B, d2)
    if squared:
        return d2
    _to_mm(d2, np.float32(B * B), float(voxel), np.float32(band))
    return d2.reshape(shape)
