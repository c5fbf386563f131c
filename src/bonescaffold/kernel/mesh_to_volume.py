"""Triangle mesh → narrow-band signed distance field on the world lattice.

Both steps run in one multithreaded pass over the triangles (the unsigned distance alone,
:func:`unsigned_distance`, is the closest-point transform of :mod:`.closest_point` instead:
the same values, each band sample visited ~2 times rather than ~80):

1. **Exact unsigned distance in the band.** Each triangle is rasterised into the lattice samples
   of its bounding box grown by the band, z-column by z-column. Per column, the range of
   samples that can lie within the band is found analytically: the intersection of the plane
   slab ``|n·(p - a)| <= band`` (samples farther from the plane are never visited), the three
   edge half-spaces moved out by the band, and the bounding sphere grown by the band. On that
   range the exact point–triangle distance is evaluated in float64 — the plane distance where
   the sample projects inside the triangle, else the distance to the nearest edge (the same
   Voronoi-region result as Ericson's closest point on a triangle, written without branches
   so that each column is one contiguous SIMD loop) — and the minimum over all triangles kept.
2. **Sign by ray winding numbers, voted over the three axes.** For every axis, each triangle
   adds ±1 (by the orientation of its normal) to the first sample beyond the point where it
   crosses each lattice ray parallel to that axis; a cumulative sum along the axis gives every
   sample's winding number with respect to that ray. See :func:`mesh_to_levelset` for the
   mesh repair that makes this robust and for the vote.

Threads own disjoint slabs of the first lattice axis (each triangle is binned into every slab
its grown box touches and clipped to it), so there are no write races, and as the minimum and
the crossing counts do not depend on the order of the triangles, neither does the result
depend on the number of threads. Units are mm; negative inside.

**Sub-boxes.** The same pass can fill any sub-box of the mesh's box (``mesh_to_levelset(...,
box=...)``) with the very values it would have there: the arithmetic stays in the mesh box's
index frame, a ray's crossings before the box are counted on the box's first sample and those
beyond it per ray into its total (the winding numbers and abstentions of whole rays), and the
far-region step, which needs regions the box would cut, falls back to the whole box when the
box holds a sample it could change (meshes with holes only). The thread owning the box's last
x-slab is the only one writing the x overflow; the y and z overflows are per x index.
"""

from __future__ import annotations

import math
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

from ..errors import InputError, ParameterError, ResourceError
from ..mesh.core import Mesh, column_bounds
from ..mesh.weld import unique_rows, weld_vertices
from .closest_point import band_distance
from .levelset import DEFAULT_BAND_VOXELS, LevelSet, check_grid_memory, index_box
from .levelset import validate_voxel as _validate_voxel

#: slabs per thread: more slabs balance the load better, fewer duplicate more triangle set-ups
_SLABS_PER_THREAD = 4
#: a triangle is "flat" (treated as its three edges) when sin² of its corner angle is below this
_DEGENERATE_SIN2 = 1e-20
#: weak votes in a far region follow this share of its strong votes (see _settle_far_regions)
_FAR_DOMINANCE = 0.9
#: the distance loop runs in whole SIMD vectors of this many float64 (AVX-512: 8)
_LANES = 8
#: fused multiply-add only (more accurate, not less): no reassociation, NaN or sign shortcuts
_CONTRACT = {"contract"}

__all__ = ["mesh_to_levelset", "unsigned_distance"]


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------
def _validate(mesh: Mesh, voxel: float, band: float | None, path) -> tuple[float, float]:
    try:
        voxel = _validate_voxel(voxel)
    except ParameterError as err:
        raise ParameterError(str(err), path) from None
    band = DEFAULT_BAND_VOXELS * voxel if band is None else float(band)
    if not (math.isfinite(band) and band > 0.0):
        raise ParameterError(f"band must be a positive number of mm, got {band!r}", path)
    if mesh.n_faces == 0 or mesh.n_vertices == 0:
        raise InputError("the mesh has no triangles", path)
    f = mesh.faces
    if f.min() < 0 or f.max() >= mesh.n_vertices:
        raise InputError(
            f"face vertex indices must lie in [0, {mesh.n_vertices - 1}], "
            f"found {int(f.min())}..{int(f.max())}",
            path,
        )
    if not np.isfinite(mesh.vertices).all():
        n_bad = int((~np.isfinite(mesh.vertices).all(axis=1)).sum())
        raise InputError(f"{n_bad} mesh vertices have NaN or infinite coordinates", path)
    return voxel, band


def _check_memory(shape: tuple[int, int, int], path) -> None:
    try:
        check_grid_memory(shape)
    except ResourceError as err:
        raise ResourceError(str(err), path) from None


# ---------------------------------------------------------------------------------------------
# mesh clean-up for the sign (numpy; vectorised)
# ---------------------------------------------------------------------------------------------
def _weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with bit-identical coordinates (-0.0 == 0.0); drop collapsed faces.

    The welded vertices are sorted by (x, y, z), so that the repairs for the sign do not depend
    on the order of the input's vertices.
    """
    v, f = weld_vertices(vertices, faces, sort=True)
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    return np.ascontiguousarray(v), np.ascontiguousarray(f[keep])


def _merge_duplicate_faces(faces: np.ndarray) -> np.ndarray:
    """Faces with the same vertex set are merged by their net orientation.

    Each face counts +1 or -1 by whether it is an even or odd permutation of its sorted vertex
    triple. A triple whose counts sum to zero (a face and its reverse: the wall between two
    shells that touch, or a zero-thickness fin) is dropped: its two sides cancel, as in a
    winding number. Any other triple is kept once, oriented by the sign of the sum, so an
    accidental copy of a face does not count twice. Faces keep their input order.
    """
    s = np.sort(faces, axis=1)
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    even = ((a < b) & (b < c)) | ((b < c) & (c < a)) | ((c < a) & (a < b))
    orient = np.where(even, 1, -1)
    # labels in first-occurrence order (an exact hash of the triples), so the kept faces come
    # in input order: usually coherent in space
    inverse, first = unique_rows(s.view(np.uint64))
    net = np.bincount(inverse, weights=orient, minlength=len(first))
    keep = np.flatnonzero(net != 0)
    out = s[first[keep]]
    flip = net[keep] < 0
    out[flip] = out[flip][:, [0, 2, 1]]
    return out


@njit(cache=True, nogil=True)
def _orient_components(m, adj_ptr, adj_face, adj_flip, areas):  # pragma: no cover - jitted
    """Breadth-first flips making each edge-connected patch consistently oriented.

    The patch keeps the orientation of the larger share (by area) of its input faces. Edges
    that conflict (a Möbius-like loop) are left as they are.
    """
    flip = np.zeros(m, dtype=np.bool_)
    seen = np.zeros(m, dtype=np.bool_)
    queue = np.empty(m, dtype=np.int64)
    for seed in range(m):
        if seen[seed]:
            continue
        head = 0
        tail = 0
        queue[tail] = seed
        tail += 1
        seen[seed] = True
        while head < tail:
            f = queue[head]
            head += 1
            for e in range(adj_ptr[f], adj_ptr[f + 1]):
                g = adj_face[e]
                if not seen[g]:
                    seen[g] = True
                    flip[g] = flip[f] ^ adj_flip[e]
                    queue[tail] = g
                    tail += 1
        flipped_area = 0.0
        total = 0.0
        for q in range(tail):
            total += areas[queue[q]]
            if flip[queue[q]]:
                flipped_area += areas[queue[q]]
        if flipped_area > 0.5 * total:
            for q in range(tail):
                flip[queue[q]] = not flip[queue[q]]
    return flip


def _orient_consistently(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, bool]:
    """Flip faces so that every manifold edge is traversed once in each direction.

    Also returns whether the result is closed: every edge manifold and traversed once in each
    direction. Then the winding number is defined everywhere and the count along any one axis
    is exact, so the three axes cannot disagree (off the surface)."""
    m = len(faces)
    nxt = np.roll(faces, -1, axis=1)
    frm, to = faces.reshape(-1), nxt.reshape(-1)
    n = np.int64(len(vertices))
    key = np.minimum(frm, to) * n + np.maximum(frm, to)
    order = np.argsort(key)  # the order within a pair does not matter
    ks = key[order]
    same = ks[1:] == ks[:-1]
    # pairs (p, p+1) forming a run of exactly two half-edges: a manifold edge
    pair = same.copy()
    pair[1:] &= ~same[:-1]
    pair[:-1] &= ~same[1:]
    p = np.flatnonzero(pair)
    h1, h2 = order[p], order[p + 1]
    rel = frm[h1] == frm[h2]  # same direction: one of the two faces must flip
    all_paired = 2 * len(p) == len(key)
    if not rel.any():
        return faces, all_paired
    f1, f2 = h1 // 3, h2 // 3
    src = np.concatenate([f1, f2])
    dst = np.concatenate([f2, f1])
    rr = np.concatenate([rel, rel])
    o = np.argsort(src, kind="stable")
    adj_ptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(np.bincount(src, minlength=m), out=adj_ptr[1:])
    t = vertices[faces]
    areas = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    flip = _orient_components(m, adj_ptr, dst[o], rr[o], areas)
    out = faces.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    consistent = not np.any(rel ^ flip[f1] ^ flip[f2])  # no Möbius-like conflict left
    return out, bool(all_paired and consistent)


def _clean_for_sign(mesh: Mesh) -> tuple[np.ndarray, np.ndarray, bool]:
    """Welded, merged and oriented triangles for the sign, and whether they are closed (see
    :func:`_orient_consistently`)."""
    v, f = _weld(mesh.vertices, mesh.faces)
    closed = False
    if len(f):
        f = _merge_duplicate_faces(f)
    if len(f):
        f, closed = _orient_consistently(v, f)
    return v, np.ascontiguousarray(f, dtype=np.int64), closed


# ---------------------------------------------------------------------------------------------
# slabs: which triangles each thread works on
# ---------------------------------------------------------------------------------------------
def _slabs(
    tri_lo: np.ndarray, tri_hi: np.ndarray, tri_lo_i: np.ndarray, tri_hi_i: np.ndarray, nx: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split axis 0 into slabs of about equal work; CSR lists of the triangles touching each.

    ``tri_lo_i``/``tri_hi_i`` are the first/last axis-0 index a triangle may write to; the work
    estimate is the volume of its grown box.
    """
    n_slabs = max(1, min(nx, _SLABS_PER_THREAD * numba.get_num_threads()))
    span = (tri_hi_i - tri_lo_i + 1).astype(np.float64)
    ext = np.maximum(tri_hi - tri_lo + 1, 1.0)
    work = ext[:, 0] * ext[:, 1] * ext[:, 2]
    dens = work / span
    per_i = np.cumsum(
        np.bincount(tri_lo_i, weights=dens, minlength=nx + 1)
        - np.bincount(tri_hi_i + 1, weights=dens, minlength=nx + 1)
    )[:nx]
    cum = np.concatenate([[0.0], np.cumsum(per_i)])
    targets = np.linspace(0.0, cum[-1], n_slabs + 1)[1:-1]
    cuts = np.searchsorted(cum, targets, side="left")
    bounds = np.unique(np.concatenate([[0], np.clip(cuts, 1, nx - 1), [nx]])).astype(np.int64)
    first = np.searchsorted(bounds, tri_lo_i, side="right") - 1
    last = np.searchsorted(bounds, tri_hi_i, side="right") - 1
    count = last - first + 1
    tri = np.repeat(np.arange(len(tri_lo_i), dtype=np.int64), count)
    starts = np.repeat(np.cumsum(count) - count, count)
    slab = np.repeat(first, count) + (np.arange(len(tri)) - starts)
    order = np.argsort(slab, kind="stable")
    ptr = np.zeros(len(bounds), dtype=np.int64)
    np.cumsum(np.bincount(slab, minlength=len(bounds) - 1), out=ptr[1:])
    return bounds, ptr, tri[order]


@njit(cache=True, nogil=True, parallel=True)
def _triangle_boxes(V, F, lo, shp, b, with_sign):  # pragma: no cover - jitted
    """Per triangle the box indices its band covers (float, clipped to the box), the first and
    last axis-0 index it may write to (one wider: a crossing along x may land one sample past
    it) and whether it matters to the box: its band meets the box or, ``with_sign``, its
    projection along some axis meets the box's footprint across the other two (it crosses
    rays of the box). ``V`` in the frame's index units, ``lo`` the box's first frame index."""
    m = F.shape[0]
    tri_lo = np.empty((m, 3))
    tri_hi = np.empty((m, 3))
    lo_i = np.empty(m, np.int64)
    hi_i = np.empty(m, np.int64)
    hit = np.empty(m, np.bool_)
    for t in prange(m):
        inside = True
        meets = 0
        for a in range(3):
            x0, x1, x2 = V[F[t, 0], a], V[F[t, 1], a], V[F[t, 2], a]
            mn = min(min(x0, x1), x2)
            mx = max(max(x0, x1), x2)
            la = np.float64(lo[a])
            tl = max(math.ceil(mn - b) - la, 0.0)
            th = min(math.floor(mx + b) - la, shp[a] - 1.0)
            tri_lo[t, a] = tl
            tri_hi[t, a] = th
            inside &= th >= tl
            meets += (math.floor(mx) - la >= 0) & (math.ceil(mn) - la <= shp[a] - 1)
        lo_i[t] = np.int64(min(max(tri_lo[t, 0] - 1.0, 0.0), shp[0] - 1.0))
        hi_i[t] = np.int64(min(max(tri_hi[t, 0] + 1.0, 0.0), shp[0] - 1.0))
        hit[t] = inside or (with_sign and meets >= 2)
    return tri_lo, tri_hi, lo_i, hi_i, hit


# ---------------------------------------------------------------------------------------------
# jitted kernels
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always", fastmath=_CONTRACT)
def _seg2(wx, wy, wz, dx, dy, dz, inv_dd):  # pragma: no cover - jitted
    """Squared distance from w (relative to the segment start) to the segment [0, d]."""
    t = min(max((wx * dx + wy * dy + wz * dz) * inv_dd, 0.0), 1.0)
    ex, ey, ez = wx - t * dx, wy - t * dy, wz - t * dz
    return ex * ex + ey * ey + ez * ez


@njit(cache=True, nogil=True, inline="always")
def _unit_cross(x0, x1, x2, y0, y1, y2):  # pragma: no cover - jitted
    """Unit vector x × y (zero if they are parallel)."""
    c0, c1, c2 = x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0
    nn = c0 * c0 + c1 * c1 + c2 * c2
    inv = 1.0 / math.sqrt(nn) if nn > 0.0 else 0.0
    return c0 * inv, c1 * inv, c2 * inv


@njit(cache=True, nogil=True, inline="always")
def _clip(t0, t1, f, m, inv_m, lim):  # pragma: no cover - jitted
    """Intersect [t0, t1] with {t : f + m t <= lim} (``inv_m = 1 / m``, any value if m = 0)."""
    if m > 0.0:
        t1 = min(t1, (lim - f) * inv_m)
    elif m < 0.0:
        t0 = max(t0, (lim - f) * inv_m)
    elif f > lim:
        t1 = t0 - 1.0
    return t0, t1


@njit(cache=True, nogil=True, inline="always")
def _inv_or_zero(x):  # pragma: no cover - jitted
    return 1.0 / x if x > 0.0 else 0.0


@njit(cache=True, nogil=True, fastmath=_CONTRACT)
def _distance_triangle(
    d2, ax, ay, az, bx, by, bz, cx, cy, cz, lo0, hi0, lo1, hi1, lo2, hi2, s0, s1, n2, b,
    o0, o1, klo, khi,
):  # fmt: skip  # pragma: no cover - jitted
    """Lower ``d2`` (flat, squared distance in voxels) with one triangle, for the samples of
    the box [lo0, hi0] x [lo1, hi1] x [lo2, hi2] that can lie within ``b`` of it.

    Indices are those of the frame the vertices are given in (columns of ``n2`` samples along
    axis 2); ``d2`` holds the sub-box whose first sample is frame index (o0, o1, klo) and
    whose columns span [klo, khi] (strides ``s0``, ``s1``, 1). The range visited in a column,
    including its padding to whole vectors, is worked out on the frame's column and only then
    cut to [klo, khi], so a sample sees exactly the triangles it sees when the sub-box is the
    whole frame.

    The exact squared distance is the squared distance to the plane when the sample projects
    inside the triangle (all three in-plane edge functions <= 0), else the least squared
    distance to its three edges. Each z-column visits only its samples inside the convex hull
    of: the plane slab ``|n·(p - a)| <= b``, the three edge half-spaces moved out by ``b``, and
    the bounding sphere grown by ``b`` (bounds computed per column); the loop over those is
    branch-free and contiguous, so it vectorises.
    """
    abx, aby, abz = bx - ax, by - ay, bz - az
    bcx, bcy, bcz = cx - bx, cy - by, cz - bz
    cax, cay, caz = ax - cx, ay - cy, az - cz
    inv0 = _inv_or_zero(abx * abx + aby * aby + abz * abz)
    inv1 = _inv_or_zero(bcx * bcx + bcy * bcy + bcz * bcz)
    inv2 = _inv_or_zero(cax * cax + cay * cay + caz * caz)
    nx, ny, nz = _unit_cross(abx, aby, abz, -cax, -cay, -caz)
    flat = (abx * cay - aby * cax) ** 2 + (aby * caz - abz * cay) ** 2 + (
        abz * cax - abx * caz
    ) ** 2 <= _DEGENERATE_SIN2 * (abx * abx + aby * aby + abz * abz) * (cax**2 + cay**2 + caz**2)
    if flat:  # no face region, no plane: the three edges only
        nx = ny = nz = 0.0
    # outward in-plane edge normals: e_k = m_k·(p - start_k) > 0 outside edge k
    m0x, m0y, m0z = _unit_cross(abx, aby, abz, nx, ny, nz)
    m1x, m1y, m1z = _unit_cross(bcx, bcy, bcz, nx, ny, nz)
    m2x, m2y, m2z = _unit_cross(cax, cay, caz, nx, ny, nz)
    inside_bias = 1.0 if flat else 0.0  # a flat triangle has no inside
    gx, gy, gz = (ax + bx + cx) / 3.0, (ay + by + cy) / 3.0, (az + bz + cz) / 3.0
    r2 = max(
        (ax - gx) ** 2 + (ay - gy) ** 2 + (az - gz) ** 2,
        (bx - gx) ** 2 + (by - gy) ** 2 + (bz - gz) ** 2,
        (cx - gx) ** 2 + (cy - gy) ** 2 + (cz - gz) ** 2,
    )
    reach2 = (b + math.sqrt(r2) * (1.0 + 1e-9) + 1e-9) ** 2
    lim = b * (1.0 + 1e-9) + 1e-9  # half-space slack: never cut a sample at distance b
    inz = 1.0 / nz if nz != 0.0 else 0.0
    im0 = 1.0 / m0z if m0z != 0.0 else 0.0
    im1 = 1.0 / m1z if m1z != 0.0 else 0.0
    im2 = 1.0 / m2z if m2z != 0.0 else 0.0
    for i in range(lo0, hi0 + 1):
        px = i - ax
        qx = i - bx
        rx = i - cx
        dgx2 = (i - gx) ** 2
        for j in range(lo1, hi1 + 1):
            dg2 = dgx2 + (j - gy) ** 2
            if dg2 >= reach2:
                continue
            half = math.sqrt(reach2 - dg2)
            py = j - ay
            qy = j - by
            ry = j - cy
            # every bound is linear in k: value at k = 0 plus slope * k
            fpd = nx * px + ny * py - nz * az
            f0 = m0x * px + m0y * py - m0z * az + inside_bias
            f1 = m1x * qx + m1y * qy - m1z * bz
            f2 = m2x * rx + m2y * ry - m2z * cz
            t0, t1 = max(float(lo2), gz - half), min(float(hi2), gz + half)
            t0, t1 = _clip(t0, t1, fpd, nz, inz, lim)
            t0, t1 = _clip(t0, t1, -fpd, -nz, -inz, lim)
            if not flat:
                t0, t1 = _clip(t0, t1, f0, m0z, im0, lim)
                t0, t1 = _clip(t0, t1, f1, m1z, im1, lim)
                t0, t1 = _clip(t0, t1, f2, m2z, im2, lim)
            k0 = math.ceil(t0)
            k1 = math.floor(t1)
            if k1 < k0:
                continue
            # pad to whole vectors (extra samples only get an exact, harmless min)
            n = (k1 - k0 + _LANES) // _LANES * _LANES
            if n <= n2:
                k0 = min(k0, n2 - n)
                k1 = k0 + n - 1
            k0 = max(k0, klo)
            k1 = min(k1, khi)
            if k1 < k0:
                continue
            # a slice indexed from 0 lets the compiler drop negative-index checks (and vectorise)
            base = (i - o0) * s0 + (j - o1) * s1 - klo
            col = d2[base + k0 : base + k1 + 1]
            for kk in range(k1 - k0 + 1):
                k = np.float64(k0 + kk)
                pd = fpd + nz * k
                e = max(f0 + m0z * k, f1 + m1z * k, f2 + m2z * k)
                q = min(
                    _seg2(px, py, k - az, abx, aby, abz, inv0),
                    _seg2(qx, qy, k - bz, bcx, bcy, bcz, inv1),
                    _seg2(rx, ry, k - cz, cax, cay, caz, inv2),
                )
                q = pd * pd if e <= 0.0 else q
                col[kk] = min(col[kk], q)


@njit(cache=True, nogil=True, inline="always")
def _edge(id0, u0, v0, id1, u1, v1, s):  # pragma: no cover - jitted
    """Edge-function set-up of the directed edge 0 -> 1 of a triangle of orientation ``s``.

    The function is always evaluated from the endpoint with the lower vertex id, so the two
    triangles sharing the edge compute bit-identical values (of opposite sign). ``own``: the
    top-left rule deciding which of the two counts a ray exactly on the edge.
    """
    if id0 < id1:
        pu, pv, eu, ev, sg = u0, v0, u1 - u0, v1 - v0, s
    else:
        pu, pv, eu, ev, sg = u1, v1, u0 - u1, v0 - v1, -s
    dx = s * (u1 - u0)
    dy = s * (v1 - v0)
    own = dy > 0.0 or (dy == 0.0 and dx < 0.0)
    return pu, pv, eu, ev, sg, own


@njit(cache=True, nogil=True)
def _crossings_triangle(
    wind, over, u0, v0, a0, u1, v1, a1, u2, v2, a2, id0, id1, id2,
    ulo, uhi, vlo, vhi, klo, khi, uo, vo, ao, an, su, sv, sa, ou, ov,
):  # fmt: skip  # pragma: no cover - jitted
    """Add the triangle's ±1 to ``wind`` (flat int8) at the first sample beyond its crossing
    with every lattice ray along axis ``a``, in a cyclic frame (u, v, a); rays with u in
    [ulo, uhi] and v in [vlo, vhi], writes with a-index in [klo, khi].

    Indices are frame indices; ``wind`` holds the box whose first sample is (uo, vo, ao) and
    which has ``an`` samples along a (strides su, sv, sa). A crossing before the box lands on
    its first sample ``ao``, so the cumulative sum along a starts from the winding number of
    the ray before the box. One beyond the box's last sample ``ao + an - 1`` is added to
    ``over`` (flat int8 per ray, strides ou, ov) by the caller whose range ends there
    (``khi == ao + an - 1``) and by no other, so the total over the whole ray is the last
    cumulative sum plus ``over``.

    A ray through an edge or a vertex is counted by exactly one of the triangles around it:
    the tie rule is that of moving every ray by one fixed infinitesimal offset.
    """
    area = (u1 - u0) * (v2 - v0) - (v1 - v0) * (u2 - u0)
    if area == 0.0:
        return  # edge-on: its neighbours count the crossing
    s = 1.0 if area > 0.0 else -1.0
    # leaving through a face whose normal points along +a: one shell fewer beyond
    delta = -1 if area > 0.0 else 1
    iu0 = max(math.ceil(min(u0, u1, u2)), ulo)
    iu1 = min(math.floor(max(u0, u1, u2)), uhi)
    iv0 = max(math.ceil(min(v0, v1, v2)), vlo)
    iv1 = min(math.floor(max(v0, v1, v2)), vhi)
    if iu0 > iu1 or iv0 > iv1:
        return
    pu0, pv0, eu0, ev0, sg0, own0 = _edge(id0, u0, v0, id1, u1, v1, s)
    pu1, pv1, eu1, ev1, sg1, own1 = _edge(id1, u1, v1, id2, u2, v2, s)
    pu2, pv2, eu2, ev2, sg2, own2 = _edge(id2, u2, v2, id0, u0, v0, s)
    for iu in range(iu0, iu1 + 1):
        for iv in range(iv0, iv1 + 1):
            e0 = sg0 * (eu0 * (iv - pv0) - ev0 * (iu - pu0))
            if e0 < 0.0 or (e0 == 0.0 and not own0):
                continue
            e1 = sg1 * (eu1 * (iv - pv1) - ev1 * (iu - pu1))
            if e1 < 0.0 or (e1 == 0.0 and not own1):
                continue
            e2 = sg2 * (eu2 * (iv - pv2) - ev2 * (iu - pu2))
            if e2 < 0.0 or (e2 == 0.0 and not own2):
                continue
            # barycentric weights: e0 (edge 0-1) belongs to vertex 2, e1 to 0, e2 to 1
            t = (e1 * a0 + e2 * a1 + e0 * a2) / (e0 + e1 + e2)
            k = max(math.floor(t) + 1, ao)
            if k >= ao + an:
                if khi == ao + an - 1:
                    over[(iu - uo) * ou + (iv - vo) * ov] += delta
                continue
            if k < klo or k > khi:
                continue
            idx = (iu - uo) * su + (iv - vo) * sv + (k - ao) * sa
            wind[idx] += delta


@njit(cache=True, nogil=True, parallel=True)
def _rasterise(
    V, F, bounds, ptr, tris, frame, lo, shape, b, dist, wind, over_x, over_y, over_z,
    with_distance, with_sign, all_axes,
):  # fmt: skip  # pragma: no cover - jitted
    """All triangles of every slab: (with_distance) the squared distance, and (with_sign) the
    crossings along z, and along x and y too if ``all_axes`` (``wind`` has a row per axis
    counted, z last).

    ``V`` is in the index units of the frame (``frame`` samples per axis, the box the
    distance loop pads its columns in); the arrays hold the box of ``shape`` samples starting
    at frame index ``lo``, and the slab ``bounds`` are box indices along axis 0.
    """
    n0, n1, n2 = shape[0], shape[1], shape[2]
    l0, l1, l2 = lo[0], lo[1], lo[2]
    h1, h2 = l1 + n1 - 1, l2 + n2 - 1
    s0, s1, s2 = n1 * n2, n2, 1
    for s in prange(len(bounds) - 1):
        # this thread owns axis-0 frame indices i0..i1
        i0, i1 = l0 + bounds[s], l0 + bounds[s + 1] - 1
        for q in range(ptr[s], ptr[s + 1]):
            t = tris[q]
            ia, ib, ic = F[t, 0], F[t, 1], F[t, 2]
            ax, ay, az = V[ia, 0], V[ia, 1], V[ia, 2]
            bx, by, bz = V[ib, 0], V[ib, 1], V[ib, 2]
            cx, cy, cz = V[ic, 0], V[ic, 1], V[ic, 2]
            lo0 = max(math.ceil(min(ax, bx, cx) - b), i0)
            hi0 = min(math.floor(max(ax, bx, cx) + b), i1)
            lo1 = max(math.ceil(min(ay, by, cy) - b), l1)
            hi1 = min(math.floor(max(ay, by, cy) + b), h1)
            # the column range on the frame: the padding of the distance loop depends on it
            lo2 = max(math.ceil(min(az, bz, cz) - b), 0)
            hi2 = min(math.floor(max(az, bz, cz) + b), frame[2] - 1)
            if with_distance and lo0 <= hi0 and lo1 <= hi1 and max(lo2, l2) <= min(hi2, h2):
                _distance_triangle(dist, ax, ay, az, bx, by, bz, cx, cy, cz,
                                   lo0, hi0, lo1, hi1, lo2, hi2, s0, s1, frame[2], b,
                                   l0, l1, l2, h2)  # fmt: skip
            if with_sign and all_axes:
                _crossings_triangle(wind[0], over_x, ay, az, ax, by, bz, bx, cy, cz, cx,
                                    ia, ib, ic, l1, h1, l2, h2, i0, i1,
                                    l1, l2, l0, n0, s1, s2, s0, n2, 1)  # fmt: skip
                _crossings_triangle(wind[1], over_y, az, ax, ay, bz, bx, by, cz, cx, cy,
                                    ia, ib, ic, l2, h2, i0, i1, l1, h1,
                                    l2, l0, l1, n1, s2, s0, s1, 1, n2)  # fmt: skip
            if with_sign:
                _crossings_triangle(wind[wind.shape[0] - 1], over_z,
                                    ax, ay, az, bx, by, bz, cx, cy, cz,
                                    ia, ib, ic, i0, i1, l1, h1, l2, h2,
                                    l0, l1, l2, n2, s0, s1, s2, n1, 1)  # fmt: skip


@njit(cache=True, nogil=True, parallel=True)
def _sum_along_x(wx):  # pragma: no cover - jitted
    """Cumulative sum along axis 0, in place (int8 wraps: only "zero or not" is used)."""
    nx, ny, nz = wx.shape
    for j in prange(ny):
        acc = np.zeros(nz, np.int8)
        for i in range(nx):
            for k in range(nz):
                acc[k] += wx[i, j, k]
                wx[i, j, k] = acc[k]


@njit(cache=True, nogil=True, parallel=True)
def _count_weak_far(weak, values, band):  # pragma: no cover - jitted
    """Number of samples with a weak vote (``weak`` != 0) and |value| >= band."""
    nx, ny, nz = values.shape
    count = np.zeros(nx, np.int64)
    for i in prange(nx):
        n = 0
        for j in range(ny):
            for k in range(nz):
                n += (weak[i, j, k] != 0) & (abs(values[i, j, k]) >= band)
        count[i] = n
    return count.sum()


@njit(cache=True, nogil=True, parallel=True)
def _finish(
    dist, wx, wy, wz, over_x, over_y, over_z, bb, h, band, with_sign, all_axes
):  # pragma: no cover - jitted
    """Squared distance in voxels → mm, clamped to the band (exactly the band where no
    triangle lowered it below ``bb``, the band² it was initialised to), signed by the vote of
    three axes (``all_axes``) or by the z axis alone (a closed mesh); in place in ``dist``.

    A ray whose total winding is not zero passed through a hole (or an unrepairable edge): it
    abstains. The total is the cumulative sum at the box's far end plus the ray's crossings
    beyond the box (``over_*``, zero when the box is the mesh's). The majority of the remaining
    axes decides; a tie falls back to all three. Returns the number of samples that had at
    least one ray abstain; ``wz`` is overwritten with 1 where the vote was not three valid,
    unanimous axes (a weak vote). With the z axis alone, a z ray that does not close counts its
    samples as abstaining (the caller then votes with all three axes) and ``wz`` is set to 0.
    """
    nx, ny, nz = dist.shape
    abstained = np.zeros(nx, np.int64)
    # validity of the x rays (int8 sums wrap: compared modulo 256 like the cumulative sums)
    valid_x = np.ones((ny, nz), np.bool_)
    if with_sign and all_axes:
        for j in prange(ny):
            for k in range(nz):
                valid_x[j, k] = ((np.int64(wx[nx - 1, j, k]) + over_x[j, k]) & 255) == 0
    for i in prange(nx):
        valid_y = np.ones(nz, np.bool_)
        if with_sign and all_axes:
            for j in range(1, ny):  # cumulative sum along y within this x-plane
                for k in range(nz):
                    wy[i, j, k] += wy[i, j - 1, k]
            for k in range(nz):
                valid_y[k] = ((np.int64(wy[i, ny - 1, k]) + over_y[i, k]) & 255) == 0
        n_abstained = 0
        for j in range(ny):
            inside_z = 0
            total_z = 0
            if with_sign:
                total_z = np.int64(over_z[i, j])
                for k in range(nz):
                    total_z += wz[i, j, k]
            vz = total_z == 0
            if with_sign and not all_axes:
                n_abstained += 0 if vz else nz
                for k in range(nz):
                    q = dist[i, j, k]
                    d = band if q >= bb else min(math.sqrt(q) * h, band)
                    inside_z += wz[i, j, k]
                    dist[i, j, k] = -d if inside_z != 0 else d
                    wz[i, j, k] = 0
                continue
            for k in range(nz):
                q = dist[i, j, k]
                d = band if q >= bb else min(math.sqrt(q) * h, band)
                if with_sign:
                    inside_z += wz[i, j, k]
                    gx, gy, gz = wx[i, j, k] != 0, wy[i, j, k] != 0, inside_z != 0
                    vx, vy = valid_x[j, k], valid_y[k]
                    yes = (vx & gx) + (vy & gy) + (vz & gz)
                    no = (vx & (not gx)) + (vy & (not gy)) + (vz & (not gz))
                    weak = (yes + no < 3) | (yes * no > 0)
                    n_abstained += not (vx & vy & vz)
                    if yes > no or (yes == no and gx + gy + gz >= 2):
                        d = -d
                    wz[i, j, k] = weak  # already summed: reuse
                dist[i, j, k] = d
        abstained[i] = n_abstained
    return abstained.sum()


def _settle_far_regions(values: np.ndarray, weak: np.ndarray, band: float) -> None:
    """Give weak votes in far regions (|value| = band) their region's sign, in place.

    Two 6-neighbours that are both a band away from every triangle cannot have the surface
    between them, so a connected far region has one sign. Where rays through holes left
    samples with a weak vote (an axis abstained or the axes disagreed), they take the sign of
    the region's strong votes if at least ``_FAR_DOMINANCE`` of those agree. Strong votes are
    never changed, so a hole wider than the band, which joins inside and outside into one
    region, cannot spread a wrong sign.
    """
    from scipy import ndimage

    far = np.abs(values) >= np.float32(band)
    labels, n = ndimage.label(far)
    if n == 0:
        return
    strong = far & ~weak
    lab = labels[strong]
    neg = np.bincount(lab, weights=values[strong] < 0, minlength=n + 1)
    tot = np.bincount(lab, minlength=n + 1)
    share = neg / np.maximum(tot, 1)
    sign = np.zeros(n + 1, dtype=np.float32)
    sign[(share >= _FAR_DOMINANCE) & (tot > 0)] = -1.0
    sign[(share <= 1.0 - _FAR_DOMINANCE) & (tot > 0)] = 1.0
    sign[0] = 0.0  # not far
    fix = far & weak
    s = sign[labels[fix]]
    values[fix] = np.where(s != 0, s * np.float32(band), values[fix])


# ---------------------------------------------------------------------------------------------
# driver
# ---------------------------------------------------------------------------------------------
def _raster(
    vertices: np.ndarray,
    faces: np.ndarray,
    offset: np.ndarray,
    frame: tuple[int, int, int],
    lo: np.ndarray,
    shape: tuple[int, int, int],
    voxel: float,
    band: float,
    with_sign: bool,
    distance: str = "transform",
    closed: bool = False,
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Distance (mm, clamped to the band), signed by the vote if ``with_sign``, on the sub-box
    of ``shape`` samples starting at index ``lo`` of the frame box (offset, frame).

    ``distance``: "transform", the closest-point transform
    (:func:`bonescaffold.kernel.closest_point.band_distance`, which visits each band sample a
    few times), or "raster", every triangle's band rasterised (each sample visited by the ~80
    triangles within a band of it; the independent reference the tests compare the transform
    with). Both are exact and independent of the sub-box: the transform works in the world
    lattice's index units, the raster in the frame's (vertices as ``x / voxel - offset``, the
    frame fixing the float arithmetic). The crossings are counted in the frame's units.
    Squared distances are kept in float32 (relative error 3e-8 in the distance) and the result
    is written in place of them. Returns the values, the weak-vote mask (see
    :func:`_finish`), the number of samples with an abstaining ray and, on a strict sub-box,
    the number of far samples with a weak vote (0 on the frame itself). No far-region step.

    ``closed``: the triangles are closed and consistently oriented (:func:`_clean_for_sign`),
    so the winding number along z alone is exact and the sign is counted along z only (the
    vote of three axes would agree with it everywhere off the surface). Should a z ray not
    close all the same, the sign is counted again along all three axes.
    """
    if distance not in ("transform", "raster"):
        raise ValueError(f"distance must be 'transform' or 'raster', got {distance!r}")
    rasterised = distance == "raster"
    V = np.ascontiguousarray(vertices / voxel - np.asarray(offset, dtype=np.float64))
    F = np.ascontiguousarray(faces, dtype=np.int64)
    b = band / voxel
    lo = np.asarray(lo, dtype=np.int64).reshape(3)
    shp = np.asarray(shape, dtype=np.int64)
    if rasterised:
        dist = np.full(int(np.prod(shp)), b * b, dtype=np.float32)
    else:  # the band² beyond the band, as the raster initialises it
        box = np.asarray(offset, dtype=np.int64) + lo
        dist = band_distance(vertices, faces, box, tuple(shp), voxel, band, squared=True)
    all_axes = with_sign and not closed
    none = np.zeros((1, 1), dtype=np.int8)
    if with_sign:
        wind = np.zeros((3 if all_axes else 1, dist.size), dtype=np.int8)
        # per ray: the crossings beyond the box's high end (their sum completes the total)
        over = [
            np.zeros((shp[p], shp[q]), dtype=np.int8) if all_axes or p == 0 and q == 1 else none
            for p, q in ((1, 2), (0, 2), (0, 1))
        ]
    else:
        wind = np.zeros((1, 1), dtype=np.int8)
        over = [none] * 3
    frm = np.asarray(frame, dtype=np.int64)
    if rasterised or with_sign:  # the triangles binned into slabs, then rasterised
        tri_lo, tri_hi, lo_i, hi_i, hit = _triangle_boxes(V, F, lo, shp, float(b), with_sign)
        bounds, ptr, tris = _slabs(tri_lo[hit], tri_hi[hit], lo_i[hit], hi_i[hit], int(shp[0]))
        tris = np.flatnonzero(hit)[tris]
        _rasterise(V, F, bounds, ptr, tris, frm, lo, shp, b, dist, wind,
                   *(o.reshape(-1) for o in over), rasterised, with_sign, all_axes)  # fmt: skip
    dist = dist.reshape(shape)
    wx = wy = wz = np.zeros((1, 1, 1), dtype=np.int8)
    if all_axes:
        wx, wy, wz = (w.reshape(shape) for w in wind)
        _sum_along_x(wx)
    elif with_sign:
        wz = wind[0].reshape(shape)
    abstained = _finish(
        dist,
        wx,
        wy,
        wz,
        *over,
        np.float32(b * b),
        float(voxel),
        np.float32(band),
        with_sign,
        all_axes,
    )
    if with_sign and closed and abstained:  # not a closed mesh after all: vote
        del dist, wind, wx, wy, wz
        return _raster(
            vertices, faces, offset, frame, lo, shape, voxel, band, True, distance, False
        )
    weak_far = 0
    if with_sign and (np.any(lo != 0) or np.any(shp != frm)):  # a strict sub-box
        weak_far = _count_weak_far(wz, dist, np.float32(band))
    return dist, wz.view(np.bool_), int(abstained), int(weak_far)


def _distance_and_sign(
    vertices: np.ndarray,
    faces: np.ndarray,
    offset: np.ndarray,
    shape: tuple[int, int, int],
    voxel: float,
    band: float,
    with_sign: bool,
    distance: str = "transform",
    closed: bool = False,
) -> np.ndarray:
    """Distance (mm, clamped to the band) on the box (offset, shape), signed if ``with_sign``,
    with the far-region step when some ray abstained; ``distance`` and ``closed`` as in
    :func:`_raster`."""
    dist, weak, abstained, _ = _raster(
        vertices,
        faces,
        offset,
        shape,
        np.zeros(3, np.int64),
        shape,
        voxel,
        band,
        with_sign,
        distance,
        closed,
    )
    if abstained:  # the mesh has holes: let the far regions outvote streaks of wrong signs
        _settle_far_regions(dist, weak, band)
    return dist


def unsigned_distance(
    mesh: Mesh, offset, shape, voxel: float, band: float, *, path: str | Path | None = None
) -> np.ndarray:
    """Exact distance (mm) from every lattice sample of a box to the nearest triangle.

    Parameters
    ----------
    mesh : the triangles (any orientation, holes and duplicates allowed).
    offset : (3,) int, lattice index of sample ``[0, 0, 0]``; sample ``[i, j, k]`` sits at
        ``(offset + (i, j, k)) * voxel`` mm.
    shape : (nx, ny, nz) samples.
    voxel : lattice spacing, mm (> 0).
    band : mm; distances of ``band`` or more are returned as ``band``.
    path : file name for error messages.

    Returns
    -------
    (nx, ny, nz) float32, mm, >= 0: exact (float64 arithmetic, stored in float32) below
    ``band``, ``band`` elsewhere.
    """
    voxel, band = _validate(mesh, voxel, band, path)
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ParameterError(f"shape must be three positive sizes, got {shape}", path)
    _check_memory(shape, path)
    offset = np.asarray(offset, dtype=np.int64).reshape(3)
    # the closest-point transform visits each band sample ~2 times, where rasterising every
    # triangle's band (``_distance_and_sign(..., with_sign=False)``, the same values) visits
    # it ~80 times
    return band_distance(mesh.vertices, mesh.faces, offset, shape, voxel, band)


def _validate_box(box, path) -> tuple[np.ndarray, tuple[int, int, int]]:
    """``box`` as (offset int64 (3,), shape (3 ints >= 1)) or a ParameterError saying why."""
    try:
        offset, shape = box
        offset = np.asarray(offset)
        shape = np.asarray(shape)
    except (TypeError, ValueError):
        raise ParameterError(
            f"box must be (offset, shape), two triples of lattice indices, got {box!r}", path
        ) from None
    for name, a in (("offset", offset), ("shape", shape)):
        ok = a.shape == (3,) and a.dtype.kind in "iuf"
        if not (ok and np.all(np.isfinite(a)) and np.all(a == np.round(a))):
            raise ParameterError(f"box {name} must be three integers, got {a.tolist()}", path)
    shape_t = tuple(int(s) for s in shape)
    if min(shape_t) < 1:
        raise ParameterError(f"box shape must be three positive sizes, got {shape_t}", path)
    return offset.astype(np.int64), shape_t  # type: ignore[return-value]


def mesh_to_levelset(
    mesh: Mesh,
    voxel: float,
    band: float | None = None,
    *,
    box: tuple | None = None,
    path: str | Path | None = None,
) -> LevelSet:
    """Narrow-band signed distance field (mm, negative inside) of a triangle mesh.

    The box is the bounds of the mesh's (used) vertices grown by ``band`` + 1 voxel, on the
    world lattice ``x = (offset + ijk) * voxel``, or the index box ``box``. Values are the
    exact Euclidean distance to the cleaned triangles (below) within the band, ±band beyond
    it; float32. The distance is the closest-point transform's
    (:func:`bonescaffold.kernel.closest_point.band_distance`).

    The sign is made robust for real segmentation meshes (small holes, duplicate faces,
    several shells, inconsistent orientation) in five steps:

    1. **Clean-up.** Vertices with bit-identical coordinates are welded (so STL soups become
       connected) and faces that collapse are dropped. Faces on the same three vertices are
       merged by net orientation: same-oriented copies (an export glitch) count once — left
       double they would add two crossings and cancel the face in a parity or winding count,
       opening a hole — while a face paired with its reverse (the shared wall of two shells
       that touch, a zero-thickness fin) is dropped entirely, as both sides cancel in a
       winding number; the field is then the union's.
    2. **Orientation repair.** Orientation is propagated breadth-first across every manifold
       edge (exactly two faces), so each edge-connected patch ends up consistent; the patch
       keeps the orientation of the larger area of its input faces.
    3. **Winding numbers along rays.** Along each lattice axis a sample's winding number is the
       signed count of the crossings between the box face and it; a ray through a shared edge
       or vertex is counted exactly once (edge functions evaluated from the lower vertex id
       with a fixed top-left tie rule). Inside along that axis means winding number ≠ 0: the
       union of overlapping shells is inside, a cavity (inner shell facing inward) is
       outside, and a shell that is inside-out as a whole is still a solid.
    4. **Vote.** A ray whose total winding at the far end of the box is not zero passed
       through a hole and abstains; the remaining axes decide by majority, a tie by all three.
       A closed mesh (after step 2 every edge has two faces and is traversed once each way)
       has a winding number everywhere, which the z axis alone counts exactly: its crossings
       are the only ones counted and there is no vote (a z ray that did not close all the
       same would bring the vote back).
    5. **Far regions** (only when some ray abstained). Samples a band away from every
       triangle that are 6-neighbours have no surface between them, so each connected far
       region has one sign: samples with a weak vote (an abstention or a split) take the sign
       of ≥ 90 % of the region's unanimous samples. Unanimous samples are never changed.

    **Sub-box** (``box`` given). Only the box is computed, and every value (the sign
    included) is bit-identical to computing on the mesh's box and cropping (``resize``);
    samples of the box outside the mesh's box are background (+band). Distances are computed
    in the world lattice's index units, the crossings in the mesh box's index frame, so both
    are the same floating-point operations in any box; along each axis, the crossings before
    the box land on its first
    sample and those beyond it are summed per ray into the ray's total, so winding numbers
    and abstentions are those of the whole rays; triangles whose projection misses the box's
    footprint along an axis are skipped for that axis. Step 5 needs the far regions of the
    whole box, which a sub-box cuts: when the box holds a far sample with a weak vote (only
    possible for meshes with holes or unrepairable edges, and only where their rays reach
    the box), the field is computed on the mesh's box and cropped instead — exact, but with
    the cost of the whole mesh. Otherwise step 5 cannot change any sample of the box, so it
    is skipped. The cost is that of the box plus one pass over the triangles.

    Known limits: holes wider than about twice the band can leave wrong signs along the rays
    through them where those rays also decide the vote; where shells overlap, the buried
    parts of their surfaces still count in the distance, so samples next to them are inside
    with |value| < band (the sign is right; union separate level sets for a clean field).
    Winding numbers are counted modulo 256 (int8) along x and y: more than 127 nested layers
    along one ray would be miscounted.

    Parameters
    ----------
    mesh : triangle mesh, mm.
    voxel : lattice spacing h, mm (> 0).
    band : narrow-band half-width, mm (> 0); default 3 voxels.
    box : (offset, shape), a lattice index box (sample ``[i, j, k]`` at
        ``(offset + (i, j, k)) * voxel``) to compute on instead of the mesh's box; it may
        reach beyond the mesh's box (background there) or miss it entirely.
    path : the mesh's file name, used in error messages.

    Returns
    -------
    LevelSet with ``voxel`` and ``band`` as given, on the mesh's box or on ``box``.

    Raises
    ------
    ParameterError : voxel or band not a positive number; box not two integer triples or
        with a size below 1.
    InputError : no triangles, face indices out of range, NaN/infinite coordinates, or every
        face degenerate.
    ResourceError : the grid would not fit in memory (the message gives GiB); with ``box``,
        the box's grid, or the mesh's grid when holes force the exact fallback above.
    """
    voxel, band = _validate(mesh, voxel, band, path)
    if box is not None:
        box_offset, box_shape = _validate_box(box, path)
    v, f, closed = _clean_for_sign(mesh)
    if len(f) == 0:
        raise InputError("every triangle of the mesh is degenerate or cancelled", path)
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    offset, shape = index_box(*column_bounds(v[used]), voxel, pad_mm=band + voxel)
    if box is None:
        _check_memory(shape, path)
        values = _distance_and_sign(v, f, offset, shape, voxel, band, True, closed=closed)
        return LevelSet(values, offset, voxel, band)

    _check_memory(box_shape, path)
    end = offset + np.asarray(shape)
    lo = np.maximum(box_offset, offset)  # the part of the box inside the mesh's box
    hi = np.minimum(box_offset + np.asarray(box_shape), end)
    if np.any(hi <= lo):  # no sample of the box is within the band or inside
        return LevelSet(np.full(box_shape, band, dtype=np.float32), box_offset, voxel, band)
    part = tuple(int(s) for s in hi - lo)
    if np.array_equal(lo, offset) and np.array_equal(hi, end):
        values = _distance_and_sign(v, f, offset, shape, voxel, band, True, closed=closed)
    else:
        values, _, _, weak_far = _raster(
            v, f, offset, shape, lo - offset, part, voxel, band, True, closed=closed
        )
        if weak_far:  # their sign depends on far regions beyond the box: compute them whole
            del values
            try:
                check_grid_memory(shape)
            except ResourceError as err:
                raise ResourceError(
                    "the mesh has holes whose rays reach the box, so its sign needs the "
                    f"whole mesh's grid: {err}",
                    path,
                ) from None
            whole = _distance_and_sign(v, f, offset, shape, voxel, band, True, closed=closed)
            sl = tuple(slice(a, b) for a, b in zip(lo - offset, hi - offset, strict=True))
            values = whole[sl].copy()  # so that the whole grid is freed
            del whole
    if part == box_shape:
        return LevelSet(values, box_offset, voxel, band)
    out = np.full(box_shape, band, dtype=np.float32)
    out[tuple(slice(a, b) for a, b in zip(lo - box_offset, hi - box_offset, strict=True))] = values
    return LevelSet(out, box_offset, voxel, band)
