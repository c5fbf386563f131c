"""Guarded quadric-error edge collapse and an exact self-intersection finder.

The decimator turns the dense marching-cubes mesh of a level set into a mesh with far fewer
faces on flat regions *without* giving up any guarantee of its input (closed, oriented,
2-manifold, same genus, no degenerate or duplicate faces, every edge >= ``min_edge``, no
self-intersection). Units are mm; the tolerance is ``TOL_VOXELS * adaptivity**2 * voxel``.

Method (Garland & Heckbert 1997 quadrics, Lindstrom & Turk 1998 volume preservation, guards):

* Area-weighted plane quadrics per vertex. Vertices are swept in index order (the marching
  cubes order, slab by slab: cache friendly); a vertex tries its edges cheapest first (quadric
  error per unit area at the free optimum, ties: shortest edge, then lower index), collapsing
  its partner into itself at the quadric optimum *on the plane that keeps the enclosed volume*
  (or, failing that, the point of the edge on that plane). Sweeps repeat while they collapse;
  vertices whose neighbourhood did not change since they failed are skipped.
* A collapse ``(u, v) -> p`` is accepted only if

  - the link condition holds (the rings of ``u`` and ``v`` share exactly the two opposite
    vertices), both opposite vertices keep degree >= 3 and the new degree is in
    ``[3, MAX_DEGREE]``: the surface stays a closed 2-manifold of the same genus;
  - no surviving face of the star turns by more than ``MAX_TURN_DEG`` (no fold);
  - every new face has quality ``4 sqrt(3) area / sum(l**2)`` at least ``min(Q_MIN, worst
    quality of the star before)``: no face gets degenerate and the worst face of the mesh
    never gets worse than ``min(Q_MIN, worst input face)``;
  - every new edge is at least ``min_edge`` long (``min_edge + rounding`` when the caller
    asks for a margin against rounding the coordinates for storage, e.g. to float32);
  - the level set, sampled trilinearly at ``p``, at the new edge mid-points and at the
    centroids and edge mid-points of the new faces, is within ``max(tol, distance of the
    faces replaced)`` of ``iso`` (marching cubes itself cuts sharp edges by ~0.3 voxel, more
    than a small tol; that much is kept, never more);
  - the normals of the new faces and of the new vertex agree (within ``MAX_FACING_DEG``) with
    the level-set gradient there and that gradient does not vanish: a face reaching across a
    thin wall or gap to the opposite sheet sees the other sheet's gradient or the medial
    surface between the two.

* Edge flips between sweeps (only for faces of quality < ``FLIP_BELOW``) make the worse face
  of a pair better by ``FLIP_MIN_GAIN`` at least, keep the link (new edge must be new, degrees
  >= 3), the normals within ``MAX_FLIP_TURN_DEG``, the distance guard and ``min_edge``.
* Parallelism: the vertices are cut into slabs of equal count along the longest extent; slabs
  run on a pool of threads (the Numba kernel releases the GIL) with the vertices next to
  another slab held still (no face, list or position is then touched by two threads), then
  again with the cuts moved by half a slab, then the rest sequentially. Each slab is
  deterministic, so the result does not depend on the number of threads.
* Local rules cannot exclude self-intersections: the result is checked exactly (by
  :func:`self_intersections`, the printability checker's test). If faces intersect, decimation is
  redone from the input with input vertices around the offending faces locked (first only
  those that became the offending faces' vertices and their neighbours; after
  ``LIGHT_ROUNDS`` every input vertex merged into them, plus its input one-ring). Locked
  vertices never move and an all-locked face is an input face, so each round locks at least
  one new vertex and the loop ends, at worst, with the (intersection-free) input around the
  conflicts.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numba as nb
import numpy as np

from ..mesh.adjacency import vertex_faces, vertex_ring
from ..mesh.core import column_bounds
from ..mesh.intersection import self_intersecting_pairs
from .levelset import LevelSet
from .sampling import trilinear

#: a collapse may not turn a surviving face's normal by more than this (degrees)
MAX_TURN_DEG = 60.0
#: a new face's normal may differ from the level-set gradient at its centroid by at most this
#: (degrees): keeps faces from reaching across to a nearby, opposite sheet
MAX_FACING_DEG = 75.0
#: quality floor for new faces (1 = equilateral); about a 6 degree smallest angle
Q_MIN = 0.2
#: largest vertex degree a collapse may create (bounds fans and local work)
MAX_DEGREE = 24
#: tolerance (mm) = TOL_VOXELS * adaptivity**2 * voxel
TOL_VOXELS = 1.0
#: quadric-cost thresholds (fractions of the tolerance, squared) of successive sweeps. One level
#: is as good as several here (the distance guards bound the error; each vertex tries its
#: cheapest edges first) and twice as fast.
LEVELS = (1.0,)
#: at most this many sweeps per level
MAX_SWEEPS = 6
#: weight of the squared edge length (mm²) added to the cost when ordering a vertex's edges
LENGTH_WEIGHT = 1e-4
#: faces below this quality get their edges tried for a flip
FLIP_BELOW = 0.5
#: an edge flip must raise the worse quality of its two faces by at least this
FLIP_MIN_GAIN = 0.02
#: an edge flip may not turn a face normal by more than this (degrees)
MAX_FLIP_TURN_DEG = 20.0
#: blocks decimated in parallel before the seams are finished
N_BLOCKS = 8
#: at most this many decimate / check / lock rounds (two or three are typical for thin walls)
MAX_ROUNDS = 30
#: rounds that lock only the offending faces' vertices (and decimated one-ring) before
#: restoring the input mesh around the conflicts
LIGHT_ROUNDS = 3


def self_intersections(vertices: np.ndarray, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """(number of intersecting face pairs, (n_faces,) mask of the faces involved), exactly:
    the printability checker's test
    (:func:`bonescaffold.mesh.intersection.self_intersecting_pairs`), so that what the
    decimator lets through is what the checker accepts."""
    bad = np.zeros(len(faces), dtype=np.bool_)
    if len(faces) < 2:
        return 0, bad
    pairs, _ = self_intersecting_pairs(vertices, faces, welded=True)
    bad[pairs.reshape(-1)] = True
    return len(pairs), bad


# ---------------------------------------------------------------------------------------------
# Edge collapse
# ---------------------------------------------------------------------------------------------


@nb.njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def _face_quadrics(pos, faces, ptr, vf):  # pragma: no cover - jitted
    """Area-weighted plane quadric per vertex: (a2, ab, ac, ad, b2, bc, bd, c2, cd, d2).

    Each face's plane (unit normal, offset, half its cross product's length as the weight;
    none for a zero cross product) once, in parallel; then each vertex sums the terms of its
    faces in increasing face order (``ptr``, ``vf``: :func:`vertex_faces`), the order of a
    serial pass over the faces, so the sums are bit for bit the same."""
    m = faces.shape[0]
    plane = np.empty((m, 5))
    has = np.empty(m, np.bool_)
    for f in nb.prange(m):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        nx, ny, nz = _tri_cross(
            pos[a, 0], pos[a, 1], pos[a, 2],
            pos[b, 0], pos[b, 1], pos[b, 2],
            pos[c, 0], pos[c, 1], pos[c, 2],
        )  # fmt: skip
        ln = math.sqrt(nx * nx + ny * ny + nz * nz)
        has[f] = ln != 0.0
        if has[f]:
            nx, ny, nz = nx / ln, ny / ln, nz / ln
            plane[f, 0] = 0.5 * ln
            plane[f, 1], plane[f, 2], plane[f, 3] = nx, ny, nz
            plane[f, 4] = -(nx * pos[a, 0] + ny * pos[a, 1] + nz * pos[a, 2])
    Q = np.zeros((pos.shape[0], 10))
    for v in nb.prange(pos.shape[0]):
        for x in range(ptr[v], ptr[v + 1]):
            f = vf[x]
            if not has[f]:
                continue
            w, nx, ny, nz, d = plane[f, 0], plane[f, 1], plane[f, 2], plane[f, 3], plane[f, 4]
            Q[v, 0] += w * nx * nx
            Q[v, 1] += w * nx * ny
            Q[v, 2] += w * nx * nz
            Q[v, 3] += w * nx * d
            Q[v, 4] += w * ny * ny
            Q[v, 5] += w * ny * nz
            Q[v, 6] += w * ny * d
            Q[v, 7] += w * nz * nz
            Q[v, 8] += w * nz * d
            Q[v, 9] += w * d * d
    return Q


@nb.njit(cache=True, error_model="numpy", inline="always")
def _tri_cross(ax, ay, az, bx, by, bz, cx, cy, cz):
    """(b - a) x (c - a): twice the area times the unit normal."""
    ux, uy, uz = bx - ax, by - ay, bz - az
    wx, wy, wz = cx - ax, cy - ay, cz - az
    return uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx


@nb.njit(cache=True, error_model="numpy", inline="always")
def _quality(ax, ay, az, bx, by, bz, cx, cy, cz):
    """4 sqrt(3) area / sum of squared edge lengths: 1 equilateral, 0 degenerate."""
    nx, ny, nz = _tri_cross(ax, ay, az, bx, by, bz, cx, cy, cz)
    s = (bx - ax) ** 2 + (by - ay) ** 2 + (bz - az) ** 2
    s += (cx - ax) ** 2 + (cy - ay) ** 2 + (cz - az) ** 2
    s += (cx - bx) ** 2 + (cy - by) ** 2 + (cz - bz) ** 2
    return 2.0 * math.sqrt(3.0) * math.sqrt(nx * nx + ny * ny + nz * nz) / s if s > 0 else 0.0


@nb.njit(cache=True, error_model="numpy", inline="always")
def _qcost(q, x, y, z):
    return (
        q[0] * x * x
        + 2 * q[1] * x * y
        + 2 * q[2] * x * z
        + 2 * q[3] * x
        + q[4] * y * y
        + 2 * q[5] * y * z
        + 2 * q[6] * y
        + q[7] * z * z
        + 2 * q[8] * z
        + q[9]
    )


@nb.njit(cache=True, error_model="numpy", inline="always")
def _facing(values, off, h, band, px, py, pz, nx, ny, nz):
    """Does the face normal n agree with the level-set gradient at p (within MAX_FACING_DEG)?

    A face spanning from one sheet to a nearby, opposite one sees the gradient of the other
    sheet, which points the other way, or, half-way, a vanishing gradient (the medial surface
    of a thin wall or gap): both fail. Outside the box passes (the distance guard decides)."""
    sx, sy, sz = values.shape
    x = px / h - off[0]
    y = py / h - off[1]
    z = pz / h - off[2]
    i = int(math.floor(x))
    j = int(math.floor(y))
    k = int(math.floor(z))
    if i < 0 or j < 0 or k < 0 or i + 1 >= sx or j + 1 >= sy or k + 1 >= sz:
        return True
    fx, fy, fz = x - i, y - j, z - k
    v000, v100 = values[i, j, k], values[i + 1, j, k]
    v010, v110 = values[i, j + 1, k], values[i + 1, j + 1, k]
    v001, v101 = values[i, j, k + 1], values[i + 1, j, k + 1]
    v011, v111 = values[i, j + 1, k + 1], values[i + 1, j + 1, k + 1]
    gx = ((v100 - v000) * (1 - fy) + (v110 - v010) * fy) * (1 - fz)
    gx += ((v101 - v001) * (1 - fy) + (v111 - v011) * fy) * fz
    gy = ((v010 - v000) * (1 - fx) + (v110 - v100) * fx) * (1 - fz)
    gy += ((v011 - v001) * (1 - fx) + (v111 - v101) * fx) * fz
    gz = ((v001 - v000) * (1 - fx) + (v101 - v100) * fx) * (1 - fy)
    gz += ((v011 - v010) * (1 - fx) + (v111 - v110) * fx) * fy
    lg = math.sqrt(gx * gx + gy * gy + gz * gz)
    ln = math.sqrt(nx * nx + ny * ny + nz * nz)
    if lg < 0.5 * h:
        return False  # (gradient per index step: ~h for a distance) near a medial surface
    return gx * nx + gy * ny + gz * nz >= math.cos(math.radians(MAX_FACING_DEG)) * lg * ln


@nb.njit(cache=True, error_model="numpy", inline="always")
def _has(F, f, x):
    return F[f, 0] == x or F[f, 1] == x or F[f, 2] == x


@nb.njit(cache=True, error_model="numpy", inline="always")
def _alive_faces(x, pool, vstart, vcount, falive, F, out):
    """Alive faces of vertex x into out; returns their number (or -1 if out is too small).

    Lists may hold stale entries (dead faces, faces an edge flip took away from x): skipped."""
    n = 0
    for t in range(vstart[x], vstart[x] + vcount[x]):
        f = pool[t]
        if falive[f] and (F[f, 0] == x or F[f, 1] == x or F[f, 2] == x):
            if n == out.shape[0]:
                return -1
            out[n] = f
            n += 1
    return n


@nb.njit(cache=True, error_model="numpy", inline="always")
def _solve_sym3(a00, a01, a02, a11, a12, a22, r0, r1, r2):
    """Solve the symmetric positive definite 3x3 system A x = r (Cramer)."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    if not abs(det) > 0.0:
        return 0.0, 0.0, 0.0
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    return (
        (c00 * r0 + c01 * r1 + c02 * r2) / det,
        (c01 * r0 + c11 * r1 + c12 * r2) / det,
        (c02 * r0 + c12 * r1 + c22 * r2) / det,
    )


@nb.njit(cache=True, error_model="numpy", inline="always")
def _free_position(q, mx, my, mz):
    """Minimiser of the quadric q + lam |x - m|^2 (small lam: defined even for flat stars)."""
    lam = 1e-4 * (q[0] + q[4] + q[7]) + 1e-300
    # in y = x - m: (A + lam) y = -(A m + b)
    b0 = q[0] * mx + q[1] * my + q[2] * mz + q[3]
    b1 = q[1] * mx + q[4] * my + q[5] * mz + q[6]
    b2 = q[2] * mx + q[5] * my + q[7] * mz + q[8]
    y0, y1, y2 = _solve_sym3(q[0] + lam, q[1], q[2], q[4] + lam, q[5], q[7] + lam, -b0, -b1, -b2)
    return mx + y0, my + y1, mz + y2


@nb.njit(cache=True, error_model="numpy", inline="always")
def _edge_cost(Q, pos, u, v, q):
    for t in range(10):
        q[t] = Q[u, t] + Q[v, t]
    x, y, z = _free_position(
        q,
        0.5 * (pos[u, 0] + pos[v, 0]),
        0.5 * (pos[u, 1] + pos[v, 1]),
        0.5 * (pos[u, 2] + pos[v, 2]),
    )
    return max(_qcost(q, x, y, z), 0.0)


@nb.njit(cache=True, error_model="numpy", inline="always")
def _volume_constraint(u, v, star, nstar, F, pos, mx, my, mz):
    """(g, c) such that the collapse to x keeps the enclosed volume iff g . (x - m) == c."""
    gx = gy = gz = 0.0
    c = 0.0
    for t in range(nstar):
        f = star[t]
        p0, p1, p2 = F[f, 0], F[f, 1], F[f, 2]
        ax, ay, az = pos[p0, 0] - mx, pos[p0, 1] - my, pos[p0, 2] - mz
        bx, by, bz = pos[p1, 0] - mx, pos[p1, 1] - my, pos[p1, 2] - mz
        cx, cy, cz = pos[p2, 0] - mx, pos[p2, 1] - my, pos[p2, 2] - mz
        c += ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        on_u = p0 == u or p1 == u or p2 == u
        on_v = p0 == v or p1 == v or p2 == v
        if on_u and on_v:
            continue  # vanishes
        # rotate so the moving corner comes first: its new volume term is (x - m) . (w1 x w2)
        if p1 == u or p1 == v:
            ax, ay, az, bx, by, bz, cx, cy, cz = bx, by, bz, cx, cy, cz, ax, ay, az
        elif p2 == u or p2 == v:
            ax, ay, az, bx, by, bz, cx, cy, cz = cx, cy, cz, ax, ay, az, bx, by, bz
        gx += by * cz - bz * cy
        gy += bz * cx - bx * cz
        gz += bx * cy - by * cx
    return gx, gy, gz, c


@nb.njit(cache=True, error_model="numpy")
def _candidates(u, v, q, star, nstar, F, pos, out):
    """Volume-preserving collapse positions, best first: QEM optimum on the volume plane, then
    the point of segment uv on it. Returns how many were written to out (rows)."""
    mx = 0.5 * (pos[u, 0] + pos[v, 0])
    my = 0.5 * (pos[u, 1] + pos[v, 1])
    mz = 0.5 * (pos[u, 2] + pos[v, 2])
    fx, fy, fz = _free_position(q, mx, my, mz)
    gx, gy, gz, c = _volume_constraint(u, v, star, nstar, F, pos, mx, my, mz)
    lam = 1e-4 * (q[0] + q[4] + q[7]) + 1e-300
    zx, zy, zz = _solve_sym3(q[0] + lam, q[1], q[2], q[4] + lam, q[5], q[7] + lam, gx, gy, gz)
    gz_ = gx * zx + gy * zy + gz * zz
    if not gz_ > 0.0:
        out[0, 0], out[0, 1], out[0, 2] = fx, fy, fz
        return 1
    yx, yy, yz = fx - mx, fy - my, fz - mz
    t = (gx * yx + gy * yy + gz * yz - c) / gz_
    out[0, 0], out[0, 1], out[0, 2] = mx + yx - t * zx, my + yy - t * zy, mz + yz - t * zz
    dx, dy, dz = pos[v, 0] - pos[u, 0], pos[v, 1] - pos[u, 1], pos[v, 2] - pos[u, 2]
    gd = gx * dx + gy * dy + gz * dz
    if gd == 0.0:
        return 1
    s = 0.5 + c / gd  # x = m + (s - 1/2) d
    if not 0.0 <= s <= 1.0:
        return 1
    out[1, 0], out[1, 1], out[1, 2] = pos[u, 0] + s * dx, pos[u, 1] + s * dy, pos[u, 2] + s * dz
    return 2


@nb.njit(cache=True, error_model="numpy")
def _topology_ok(
    u, v, fu, nfu, ru, nru, rv, nrv, F, pool, vstart, vcount, falive, max_deg, scratch
):
    """Link condition, two faces on the edge, degrees (keeps a closed 2-manifold, same genus)."""
    n_on = 0
    a = -1
    b = -1
    for t in range(nfu):
        f = fu[t]
        if _has(F, f, v):
            n_on += 1
            for c in range(3):
                w = F[f, c]
                if w != u and w != v:
                    if a < 0:
                        a = w
                    else:
                        b = w
    if n_on != 2 or a < 0 or b < 0 or a == b:
        return False
    common = 0
    for s in range(nru):
        w = ru[s]
        if w == v:
            continue
        for r in range(nrv):
            if rv[r] == w:
                if w != a and w != b:
                    return False
                common += 1
    if common != 2:
        return False
    new_deg = nru + nrv - 4
    if new_deg < 3 or new_deg > max_deg:
        return False
    return (
        _alive_faces(a, pool, vstart, vcount, falive, F, scratch) >= 4
        and _alive_faces(b, pool, vstart, vcount, falive, F, scratch) >= 4
    )


@nb.njit(cache=True, error_model="numpy")
def _geometry_ok(u, v, x, y, z, star, nstar, ru, nru, rv, nrv, pos, F, guard, q_thr, tol, errs, gw):
    """Edge length, normal turn, quality and distance guards for the collapse to (x, y, z).

    ``tol`` is the distance allowed here. The distance of a face is the largest of the distances
    at its centroid and its edge mid-points; each new face's is written to ``errs`` (by star
    position). ``gw`` holds scratch arrays."""
    values, off, h, band, iso, _, min_edge2, _, cos_max, _ = guard
    ring, corner, pts, nrm, val = gw
    # the new ring: the rings of u and v without u, v (their two common vertices once)
    nn = 0
    for s in range(nru + nrv):
        w = ru[s] if s < nru else rv[s - nru]
        if w == u or w == v:
            continue
        seen = False
        for k in range(nn):
            seen = seen or ring[k] == w
        if not seen:
            ring[nn] = w
            nn += 1
    # cheap guards first: new edge lengths, normal turn, quality
    for s in range(nn):
        w = ring[s]
        dx, dy, dz = pos[w, 0] - x, pos[w, 1] - y, pos[w, 2] - z
        if dx * dx + dy * dy + dz * dz < min_edge2:
            return False
    # sample points: 0 the vertex, 1..nn the new edge mid-points, then per new face its
    # centroid and the mid-point of its edge opposite the vertex
    npts = 1 + nn
    sx = sy = sz = 0.0  # area-weighted normal of the new vertex
    for t in range(nstar):
        f = star[t]
        p0, p1, p2 = F[f, 0], F[f, 1], F[f, 2]
        if (p0 == u or p1 == u or p2 == u) and (p0 == v or p1 == v or p2 == v):
            corner[t, 0] = -1  # removed by the collapse
            continue
        n0x, n0y, n0z = _tri_cross(
            pos[p0, 0], pos[p0, 1], pos[p0, 2], pos[p1, 0], pos[p1, 1], pos[p1, 2],
            pos[p2, 0], pos[p2, 1], pos[p2, 2],
        )  # fmt: skip
        # rotate so the moving corner comes first: (moving, w1, w2)
        if p1 == u or p1 == v:
            p0, p1, p2 = p1, p2, p0
        elif p2 == u or p2 == v:
            p0, p1, p2 = p2, p0, p1
        bx, by, bz = pos[p1, 0], pos[p1, 1], pos[p1, 2]
        cx, cy, cz = pos[p2, 0], pos[p2, 1], pos[p2, 2]
        n1x, n1y, n1z = _tri_cross(x, y, z, bx, by, bz, cx, cy, cz)
        l0 = math.sqrt(n0x * n0x + n0y * n0y + n0z * n0z)
        l1 = math.sqrt(n1x * n1x + n1y * n1y + n1z * n1z)
        if not l1 > 0.0 or n0x * n1x + n0y * n1y + n0z * n1z < cos_max * l0 * l1:
            return False
        if _quality(x, y, z, bx, by, bz, cx, cy, cz) < q_thr:
            return False
        sx, sy, sz = sx + n1x, sy + n1y, sz + n1z
        corner[t, 0], corner[t, 1], corner[t, 2] = npts, p1, p2
        pts[npts, 0], pts[npts, 1], pts[npts, 2] = (
            (x + bx + cx) / 3,
            (y + by + cy) / 3,
            (z + bz + cz) / 3,
        )
        nrm[npts, 0], nrm[npts, 1], nrm[npts, 2] = n1x, n1y, n1z
        pts[npts + 1, 0], pts[npts + 1, 1], pts[npts + 1, 2] = _mid(pos, p1, p2)
        npts += 2
    pts[0, 0], pts[0, 1], pts[0, 2] = x, y, z
    nrm[0, 0], nrm[0, 1], nrm[0, 2] = sx, sy, sz
    for s in range(nn):
        w = ring[s]
        pts[1 + s, 0] = 0.5 * (pos[w, 0] + x)
        pts[1 + s, 1] = 0.5 * (pos[w, 1] + y)
        pts[1 + s, 2] = 0.5 * (pos[w, 2] + z)
    # distances (the level set is the expensive part: cache misses)
    for k in range(npts):
        val[k] = abs(trilinear(values, off, h, band, pts[k, 0], pts[k, 1], pts[k, 2]) - iso)
        if val[k] > tol:
            return False
    # normals against the level-set gradient: the vertex and every new face centroid
    for k in range(npts):
        if (k == 0 or (k > nn and (k - nn) % 2 == 1)) and not _facing(
            values, off, h, band, pts[k, 0], pts[k, 1], pts[k, 2], nrm[k, 0], nrm[k, 1], nrm[k, 2]
        ):
            return False  # reaches next to an opposite sheet (or a medial surface)
    for t in range(nstar):
        c = corner[t, 0]
        if c < 0:
            continue
        e = max(val[c], val[c + 1])
        for s in range(nn):
            if ring[s] == corner[t, 1] or ring[s] == corner[t, 2]:
                e = max(e, val[1 + s])
        errs[t] = e
    return True


@nb.njit(cache=True, error_model="numpy", inline="always")
def _mid(pos, a, b):
    return (
        0.5 * (pos[a, 0] + pos[b, 0]),
        0.5 * (pos[a, 1] + pos[b, 1]),
        0.5 * (pos[a, 2] + pos[b, 2]),
    )


@nb.njit(cache=True, error_model="numpy", inline="always")
def _norm_cost(Q, pos, u, v, q):
    """Quadric error of edge (u, v) at its free optimum per unit area: a mean squared distance."""
    c = _edge_cost(Q, pos, u, v, q)
    return c / (q[0] + q[4] + q[7] + 1e-300)


@nb.njit(cache=True, error_model="numpy")
def _work_arrays():
    return (
        np.empty(64, dtype=np.int64),  # faces of u
        np.empty(64, dtype=np.int64),  # faces of v
        np.empty(128, dtype=np.int64),  # star
        np.empty(192, dtype=np.int64),  # ring of u
        np.empty(192, dtype=np.int64),  # ring of v
        np.empty(64, dtype=np.int64),  # scratch
        np.empty(192, dtype=np.int64),  # candidate partners
        np.empty(192),  # their costs
        np.empty((2, 3)),  # candidate positions
        np.empty(10),  # summed quadric
        np.empty(128),  # distances of the new star faces
        (
            np.empty(384, dtype=np.int64),  # new ring
            np.empty((128, 3), dtype=np.int64),  # per star face: first sample point, w1, w2
            np.empty((640, 3)),  # sample points
            np.empty((640, 3)),  # normals at them
            np.empty(640),  # distances at them
        ),
    )


@nb.njit(cache=True, error_model="numpy")
def _partners(u, ru, nru, thr, pos, Q, locked, cw, cc, q):
    """Unlocked neighbours w of u with edge cost <= thr, cheapest first (ties: lower index).

    Returns (count, cheapest cost over all unlocked neighbours)."""
    nc = 0
    best = np.inf
    for s in range(nru):
        w = ru[s]
        if locked[w]:
            continue
        c = _norm_cost(Q, pos, u, w, q)
        best = min(best, c)
        if c <= thr:
            # among (near-)equal costs the shortest edge first: keeps flat regions well shaped
            dx, dy, dz = pos[w, 0] - pos[u, 0], pos[w, 1] - pos[u, 1], pos[w, 2] - pos[u, 2]
            c += LENGTH_WEIGHT * (dx * dx + dy * dy + dz * dz)
            k = nc
            while k > 0 and (cc[k - 1] > c or (cc[k - 1] == c and cw[k - 1] > w)):
                cc[k] = cc[k - 1]
                cw[k] = cw[k - 1]
                k -= 1
            cc[k] = c
            cw[k] = w
            nc += 1
    return nc, best


@nb.njit(cache=True, error_model="numpy")
def _apply(
    u, v, x, y, z, fu, nfu, fv, nfv, pos, F, falive, valive, Q, parent, pool, vstart, vcount,
    pool_end, dirty, fdirty,
):  # fmt: skip
    """Collapse v into u at (x, y, z); returns the new pool end."""
    start = pool_end
    for k in range(nfu):
        f = fu[k]
        if _has(F, f, v):
            falive[f] = False  # the two faces on the edge die
        else:
            pool[pool_end] = f
            pool_end += 1
    for k in range(nfv):
        f = fv[k]
        if not falive[f]:
            continue
        for c in range(3):
            if F[f, c] == v:
                F[f, c] = u
        pool[pool_end] = f
        pool_end += 1
    vstart[u] = start
    vcount[u] = pool_end - start
    pos[u, 0], pos[u, 1], pos[u, 2] = x, y, z
    for k in range(10):
        Q[u, k] += Q[v, k]
    valive[v] = False
    parent[v] = u
    # every edge whose star changed has an end in the new star of u (each edge is tried from
    # both of its ends)
    for k in range(start, pool_end):
        f = pool[k]
        for c in range(3):
            dirty[F[f, c]] = True
            fdirty[F[f, c]] = True
    return pool_end


@nb.njit(cache=True, error_model="numpy")
def _add_star(fl, nfl, skip, F, pos, star, nstar, q_star):
    """Append the faces fl[:nfl] not containing ``skip`` to the star; track the worst quality."""
    for k in range(nfl):
        f = fl[k]
        if skip >= 0 and _has(F, f, skip):
            continue
        star[nstar] = f
        nstar += 1
        p0, p1, p2 = F[f, 0], F[f, 1], F[f, 2]
        qf = _quality(
            pos[p0, 0], pos[p0, 1], pos[p0, 2], pos[p1, 0], pos[p1, 1], pos[p1, 2],
            pos[p2, 0], pos[p2, 1], pos[p2, 2],
        )  # fmt: skip
        q_star = min(q_star, qf)
    return nstar, q_star


@nb.njit(cache=True, error_model="numpy")
def _face_err(values, off, h, band, iso, pos, a, b, c):
    """Distance of face (a, b, c): largest |f - iso| at its centroid and edge mid-points."""
    gx = (pos[a, 0] + pos[b, 0] + pos[c, 0]) / 3.0
    gy = (pos[a, 1] + pos[b, 1] + pos[c, 1]) / 3.0
    gz = (pos[a, 2] + pos[b, 2] + pos[c, 2]) / 3.0
    e = abs(trilinear(values, off, h, band, gx, gy, gz) - iso)
    for x0, x1 in ((a, b), (b, c), (c, a)):
        mx, my, mz = _mid(pos, x0, x1)
        e = max(e, abs(trilinear(values, off, h, band, mx, my, mz) - iso))
    return e


@nb.njit(cache=True, error_model="numpy")
def _alive_faces_fn(x, pool, vstart, vcount, falive, F, out):
    """:func:`_alive_faces` as a call (the edge-flip path: less hot, keeps compiling short)."""
    return _alive_faces(x, pool, vstart, vcount, falive, F, out)


@nb.njit(cache=True, error_model="numpy")
def _facing_fn(values, off, h, band, px, py, pz, nx, ny, nz):
    """:func:`_facing` as a call (see :func:`_alive_faces_fn`)."""
    return _facing(values, off, h, band, px, py, pz, nx, ny, nz)


@nb.njit(cache=True, error_model="numpy")
def _append_face(x, f, adj, falive, F, pool_end, scratch):
    """Rewrite the face list of x, plus face f, at the pool end; returns the new end."""
    pool, vstart, vcount = adj
    n = _alive_faces_fn(x, pool, vstart, vcount, falive, F, scratch)
    for t in range(n):
        pool[pool_end + t] = scratch[t]
    pool[pool_end + n] = f
    vstart[x] = pool_end
    vcount[x] = n + 1
    return pool_end + n + 1


@nb.njit(cache=True, error_model="numpy")
def _try_flip(f1, e, mesh, adj, pool_end, pool_cap, flags, guard, work):
    """Flip edge e of face f1 if that makes the pair of faces strictly better shaped.

    Faces (a, b, c) and (b, a, d) become (a, d, c) and (d, b, c). Allowed only if no vertex is
    locked, edge cd is new, a and b keep degree >= 3, the four normals agree within
    MAX_FLIP_TURN_DEG, cd is at least min_edge long and the new faces stay within tol of the
    surface. Returns the new pool end, -1 (no flip) or -2 (pool full).
    """
    pos, F, falive, _, _, _, ferr = mesh
    pool, vstart, vcount = adj
    locked, dirty, _, _, fdirty = flags
    values, off, h, band, iso, tol, min_edge2, _, _, _ = guard
    fu, fv, _, _, _, scratch, _, _, _, _, _, _ = work
    a, b, c = F[f1, e], F[f1, (e + 1) % 3], F[f1, (e + 2) % 3]
    if locked[a] or locked[b] or locked[c]:
        return -1
    na = _alive_faces_fn(a, pool, vstart, vcount, falive, F, fu)
    if na < 4:
        return -1
    f2 = -1
    for t in range(na):
        g = fu[t]
        if g != f1 and _has(F, g, b):
            f2 = g
    if f2 < 0:
        return -1
    d = F[f2, 0] + F[f2, 1] + F[f2, 2] - a - b
    if d == c or locked[d]:
        return -1
    if _alive_faces_fn(b, pool, vstart, vcount, falive, F, fv) < 4:
        return -1
    nc = _alive_faces_fn(c, pool, vstart, vcount, falive, F, scratch)
    for t in range(nc):
        if _has(F, scratch[t], d):
            return -1  # edge cd exists already
    p = pos
    qa = _quality(p[a, 0], p[a, 1], p[a, 2], p[b, 0], p[b, 1], p[b, 2], p[c, 0], p[c, 1], p[c, 2])
    qb = _quality(p[b, 0], p[b, 1], p[b, 2], p[a, 0], p[a, 1], p[a, 2], p[d, 0], p[d, 1], p[d, 2])
    qc = _quality(p[a, 0], p[a, 1], p[a, 2], p[d, 0], p[d, 1], p[d, 2], p[c, 0], p[c, 1], p[c, 2])
    qd = _quality(p[d, 0], p[d, 1], p[d, 2], p[b, 0], p[b, 1], p[b, 2], p[c, 0], p[c, 1], p[c, 2])
    if min(qc, qd) < min(qa, qb) + FLIP_MIN_GAIN:
        return -1
    dx, dy, dz = p[d, 0] - p[c, 0], p[d, 1] - p[c, 1], p[d, 2] - p[c, 2]
    if dx * dx + dy * dy + dz * dz < min_edge2:
        return -1
    n1 = _tri_cross(p[a, 0], p[a, 1], p[a, 2], p[b, 0], p[b, 1], p[b, 2], p[c, 0], p[c, 1], p[c, 2])
    n2 = _tri_cross(p[b, 0], p[b, 1], p[b, 2], p[a, 0], p[a, 1], p[a, 2], p[d, 0], p[d, 1], p[d, 2])
    m1 = _tri_cross(p[a, 0], p[a, 1], p[a, 2], p[d, 0], p[d, 1], p[d, 2], p[c, 0], p[c, 1], p[c, 2])
    m2 = _tri_cross(p[d, 0], p[d, 1], p[d, 2], p[b, 0], p[b, 1], p[b, 2], p[c, 0], p[c, 1], p[c, 2])
    cos_flip = math.cos(math.radians(MAX_FLIP_TURN_DEG))
    for n in (n1, n2):
        ln = math.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
        for m in (m1, m2):
            lm = math.sqrt(m[0] ** 2 + m[1] ** 2 + m[2] ** 2)
            if not lm > 0.0 or n[0] * m[0] + n[1] * m[1] + n[2] * m[2] < cos_flip * ln * lm:
                return -1
    tol = max(tol, ferr[f1], ferr[f2])
    e1 = _face_err(values, off, h, band, iso, p, a, d, c)
    if e1 > tol:
        return -1
    e2 = _face_err(values, off, h, band, iso, p, d, b, c)
    if e2 > tol:
        return -1
    for x0, x1, x2, m in ((a, d, c, m1), (d, b, c, m2)):
        gx = (p[x0, 0] + p[x1, 0] + p[x2, 0]) / 3.0
        gy = (p[x0, 1] + p[x1, 1] + p[x2, 1]) / 3.0
        gz = (p[x0, 2] + p[x1, 2] + p[x2, 2]) / 3.0
        if not _facing_fn(values, off, h, band, gx, gy, gz, m[0], m[1], m[2]):
            return -1
    if pool_end + nc + 1 + 64 > pool_cap:
        return -2
    F[f1, 0], F[f1, 1], F[f1, 2] = a, d, c
    F[f2, 0], F[f2, 1], F[f2, 2] = d, b, c
    ferr[f1], ferr[f2] = e1, e2
    # a and b keep stale entries (skipped); c gains f2, d gains f1
    pool_end = _append_face(c, f2, adj, falive, F, pool_end, scratch)
    if pool_end + 65 > pool_cap:
        return -2
    pool_end = _append_face(d, f1, adj, falive, F, pool_end, scratch)
    for x in (a, b, c, d):
        fdirty[x] = True
        for t in range(vstart[x], vstart[x] + vcount[x]):
            g = pool[t]
            if falive[g]:
                dirty[F[g, 0]] = True
                dirty[F[g, 1]] = True
                dirty[F[g, 2]] = True
    return pool_end


@nb.njit(cache=True, error_model="numpy")
def _flip_pass(order, mesh, adj, pool_end, pool_cap, flags, guard, work):
    """Try to flip the edges of the poorly shaped faces around the vertices ``order`` whose
    neighbourhood changed.

    Returns (flips, pool end, full)."""
    pos, F, falive, valive = mesh[0], mesh[1], mesh[2], mesh[3]
    pool, vstart, vcount = adj
    fu = work[0]
    n = 0
    lst = np.empty(64, dtype=np.int64)
    fdirty = flags[4]
    for t in range(order.shape[0]):
        u = order[t]
        if not (valive[u] and fdirty[u]):
            continue
        fdirty[u] = False
        nf = _alive_faces(u, pool, vstart, vcount, falive, F, fu)
        for k in range(max(nf, 0)):
            lst[k] = fu[k]
        for k in range(max(nf, 0)):
            f = lst[k]
            if not (falive[f] and _has(F, f, u)):
                continue  # an earlier flip took it away
            a, b, c = F[f, 0], F[f, 1], F[f, 2]
            qf = _quality(
                pos[a, 0], pos[a, 1], pos[a, 2], pos[b, 0], pos[b, 1], pos[b, 2],
                pos[c, 0], pos[c, 1], pos[c, 2],
            )  # fmt: skip
            if qf >= FLIP_BELOW:
                continue  # only poorly shaped faces are worth a flip
            for e in range(3):
                r = _try_flip(f, e, mesh, adj, pool_end, pool_cap, flags, guard, work)
                if r == -2:
                    return n, pool_end, True
                if r >= 0:
                    pool_end = r
                    n += 1
                    break
    return n, pool_end, False


@nb.njit(cache=True, error_model="numpy", nogil=True)
def _run_levels(order, levels, mesh, adj, pool_end, pool_cap, flags, guard, max_sweeps):
    """Sweep the vertices ``order`` once per threshold level (repeating while that helps).

    At each vertex u: collapse the cheapest allowed edge (u, v) with cost <= thr into u, or
    mark u clean (with its cheapest edge cost) when none is allowed. The loop body calls only
    leaf functions, with plain arrays: no reference counting in the hot path.

    Returns (collapses, pool end, full): full means the pool segment ran out.
    """
    pos, F, falive, valive, Q, parent, ferr = mesh
    pool, vstart, vcount = adj
    locked, dirty, mincost, cleanthr, fdirty = flags
    q_min, max_deg, tol0 = guard[7], guard[9], guard[5]
    work = _work_arrays()
    fu, fv, star, ru, rv, scratch, cw, cc, cand, q, errs, gw = work
    n_coll = 0
    for thr in levels:
        for _ in range(max_sweeps):
            n = 0
            for t in range(order.shape[0]):
                u = order[t]
                if not valive[u] or locked[u]:
                    continue
                if not dirty[u] and (mincost[u] > thr or cleanthr[u] >= thr):
                    continue  # nothing changed around u since it failed at this level
                nfu = _alive_faces(u, pool, vstart, vcount, falive, F, fu)
                best = np.inf
                done = False
                if nfu >= 0:
                    nru = vertex_ring(u, fu, nfu, F, ru)
                    nc, best = _partners(u, ru, nru, thr, pos, Q, locked, cw, cc, q)
                    for k in range(nc):
                        v = cw[k]
                        nfv = _alive_faces(v, pool, vstart, vcount, falive, F, fv)
                        if nfv < 0:
                            continue
                        nrv = vertex_ring(v, fv, nfv, F, rv)
                        if not _topology_ok(
                            u, v, fu, nfu, ru, nru, rv, nrv, F, pool, vstart, vcount, falive,
                            max_deg, scratch,
                        ):  # fmt: skip
                            continue
                        # star = faces of u, then faces of v without u
                        nstar, q_star = _add_star(fu, nfu, -1, F, pos, star, 0, 1.0)
                        nstar, q_star = _add_star(fv, nfv, u, F, pos, star, nstar, q_star)
                        for c in range(10):
                            q[c] = Q[u, c] + Q[v, c]
                        n_cand = _candidates(u, v, q, star, nstar, F, pos, cand)
                        # the input may already be off by more than tol (marching cubes cuts
                        # sharp edges): that much is allowed, never more
                        tol = tol0
                        for c in range(nstar):
                            tol = max(tol, ferr[star[c]])
                        q_thr = min(q_min, q_star)
                        for c in range(n_cand):
                            x, y, z = cand[c, 0], cand[c, 1], cand[c, 2]
                            if not _geometry_ok(
                                u, v, x, y, z, star, nstar, ru, nru, rv, nrv, pos, F, guard,
                                q_thr, tol, errs, gw,
                            ):  # fmt: skip
                                continue
                            if pool_end + nfu + nfv > pool_cap:
                                return n_coll + n, pool_end, True
                            for c2 in range(nstar):
                                ferr[star[c2]] = errs[c2]  # (the two removed faces: irrelevant)
                            pool_end = _apply(
                                u, v, x, y, z, fu, nfu, fv, nfv, pos, F, falive, valive, Q,
                                parent, pool, vstart, vcount, pool_end, dirty, fdirty,
                            )  # fmt: skip
                            n += 1
                            done = True
                            break
                        if done:
                            break
                if not done:
                    dirty[u] = False
                    mincost[u] = best
                    cleanthr[u] = thr if nfu >= 0 else np.inf
            n_coll += n
            if 50 * n > order.shape[0]:
                continue  # still collapsing well: flips can wait
            nf, pool_end, full = _flip_pass(
                order, mesh, adj, pool_end, pool_cap, flags, guard, work
            )
            if full:
                return n_coll, pool_end, True
            if n == 0 and nf == 0:
                break
    return n_coll, pool_end, False


@nb.njit(cache=True, error_model="numpy")
def _seam_vertices(F, falive, block, locked):
    """Vertices with a neighbour in another block (kept still while blocks run in parallel)."""
    seam = locked.copy()
    for f in range(F.shape[0]):
        a, b, c = F[f, 0], F[f, 1], F[f, 2]
        if falive[f] and (block[a] != block[b] or block[b] != block[c]):
            seam[a] = True
            seam[b] = True
            seam[c] = True
    return seam


@nb.njit(cache=True, error_model="numpy")
def _compact_pool(pool, vstart, vcount, valive, falive, F, need):
    """Rewrite every alive vertex's alive faces into a fresh pool with room to spare."""
    total = 0
    for x in range(vstart.shape[0]):
        if valive[x]:
            total += vcount[x]
    new = np.empty(2 * (total + need) + 16, dtype=np.int64)
    end = 0
    for x in range(vstart.shape[0]):
        if not valive[x]:
            vcount[x] = 0
            vstart[x] = 0
            continue
        s = end
        for t in range(vstart[x], vstart[x] + vcount[x]):
            f = pool[t]
            if falive[f] and (F[f, 0] == x or F[f, 1] == x or F[f, 2] == x):
                new[end] = f
                end += 1
        vstart[x] = s
        vcount[x] = end - s
    return new, end


@nb.njit(cache=True, error_model="numpy")
def _roots(parent):
    """Final vertex of every input vertex (follow the collapse chain, with path compression)."""
    root = parent.copy()
    for x in range(root.shape[0]):
        r = x
        while root[r] != r:
            r = root[r]
        y = x
        while root[y] != r:
            nxt = root[y]
            root[y] = r
            y = nxt
    return root


def _face_errors(verts: np.ndarray, faces: np.ndarray, ls: LevelSet, iso: float) -> np.ndarray:
    """Distance (mm) of every face as the guards measure it (see :func:`_face_err`)."""
    off = ls.offset.astype(np.float64)
    return _face_errors_nb(ls.values, off, ls.voxel, ls.band, iso, verts, faces)


@nb.njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def _face_errors_nb(values, off, h, band, iso, pos, F):  # pragma: no cover - jitted
    out = np.empty(F.shape[0])
    for f in nb.prange(F.shape[0]):
        out[f] = _face_err(values, off, h, band, iso, pos, F[f, 0], F[f, 1], F[f, 2])
    return out


def _vertex_ranks(verts: np.ndarray) -> np.ndarray:
    """Rank of every vertex along the longest extent (ties in index order)."""
    lo, hi = column_bounds(verts)
    axis = int(np.argmax(hi - lo))
    rank = np.empty(len(verts), dtype=np.int64)
    rank[np.argsort(verts[:, axis], kind="stable")] = np.arange(len(verts))
    return rank


def _blocks(rank: np.ndarray, n_blocks: int, shift: float) -> np.ndarray:
    """Block id of every vertex, given its :func:`_vertex_ranks`: slabs of equal vertex count
    along the longest extent, the boundaries moved by ``shift`` of a slab."""
    return np.floor(rank * (n_blocks / max(len(rank), 1)) + shift).astype(np.int64)


def _run_blocks(bstart, border, seg_lo, seg_hi, levels, mesh, adj, flags, guard) -> None:
    """Decimate the blocks on a pool of threads (the kernel releases the GIL); block b writes
    its vertex lists to ``pool[seg_lo[b]:seg_hi[b]]`` and touches nothing outside itself."""

    def one(b: int) -> None:
        order = border[bstart[b] : bstart[b + 1]]
        _run_levels(order, levels, mesh, adj, seg_lo[b], seg_hi[b], flags, guard, MAX_SWEEPS)

    n = len(bstart) - 1
    with ThreadPoolExecutor(max_workers=max(1, min(nb.get_num_threads(), n))) as pool:
        list(pool.map(one, range(n)))


def _decimate_once(
    verts: np.ndarray,
    faces: np.ndarray,
    locked: np.ndarray,
    ls: LevelSet,
    iso: float,
    tol: float,
    min_edge: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decimate once with the given vertices locked: (vertices, faces, root of each input).

    ``min_edge`` here is the floor for new edges, margin included (see :func:`decimate`)."""
    nv = len(verts)
    F = faces.copy()
    ptr, pool0 = vertex_faces(F, nv)
    mesh = (
        verts.copy(),
        F,
        np.ones(len(F), dtype=np.bool_),  # face alive
        np.ones(nv, dtype=np.bool_),  # vertex alive
        _face_quadrics(verts, F, ptr, pool0),
        np.arange(nv, dtype=np.int64),  # collapsed into
        _face_errors(verts, F, ls, iso),  # distance of each face (centroid) to the surface
    )
    vstart, vcount = ptr[:-1].copy(), np.diff(ptr)
    dirty = np.ones(nv, dtype=np.bool_)
    mincost = np.zeros(nv)
    cleanthr = np.zeros(nv)
    fdirty = np.ones(nv, dtype=np.bool_)  # edges around it may have become flippable
    guard = (
        ls.values,
        ls.offset.astype(np.float64),
        float(ls.voxel),
        float(ls.band),
        float(iso),
        float(tol),
        (min_edge * (1.0 + 1e-9)) ** 2,
        Q_MIN,
        float(np.cos(np.radians(MAX_TURN_DEG))),
        MAX_DEGREE,
    )
    levels = np.array([(tol * f) ** 2 for f in LEVELS])
    # 1) blocks in parallel, their seams held still; then again with the slabs shifted by
    # half a slab (the old seams are inside blocks now)
    n_blocks = max(1, min(N_BLOCKS, nv // 2000))
    pool, end = pool0, len(pool0)
    rank = _vertex_ranks(verts) if n_blocks > 1 else None
    for shift in (0.0, 0.5) if n_blocks > 1 else ():
        block = _blocks(rank, n_blocks, shift)
        seam = _seam_vertices(F, mesh[2], block, locked)
        border = np.argsort(block, kind="stable")
        bstart = np.searchsorted(block[border], np.arange(block.max() + 2))
        seg = 32 * np.diff(bstart) + 256  # room for the rewritten vertex lists of each block
        seg_lo = end + np.concatenate([[0], np.cumsum(seg)[:-1]])
        seg_hi = seg_lo + seg
        grown = np.empty(int(seg_hi[-1]), dtype=np.int64)
        grown[:end] = pool[:end]
        adj = (grown, vstart, vcount)
        flags = (seam, dirty, mincost, cleanthr, fdirty)
        _run_blocks(bstart, border, seg_lo, seg_hi, levels, mesh, adj, flags, guard)
        pool, end = _compact_pool(grown, vstart, vcount, mesh[3], mesh[2], F, 0)
    # 2) everything, sequentially: the seams left (and any block that ran out of pool)
    order = np.arange(nv, dtype=np.int64)
    flags = (locked, dirty, mincost, cleanthr, fdirty)
    while True:
        pool, end = _compact_pool(pool, vstart, vcount, mesh[3], mesh[2], F, nv)
        adj = (pool, vstart, vcount)
        _, end, full = _run_levels(
            order, levels, mesh, adj, end, len(pool), flags, guard, MAX_SWEEPS
        )
        if not full:
            break
    valive, falive = mesh[3], mesh[2]
    new_id = np.cumsum(valive) - 1
    return mesh[0][valive], new_id[F[falive]], _roots(mesh[5])


def tolerance(adaptivity: float, voxel: float, band: float, iso: float) -> float:
    """Largest distance (mm) a decimated mesh may stray from the iso-surface."""
    return min(TOL_VOXELS * adaptivity**2 * voxel, 0.5 * (band - abs(iso)))


def decimate(
    verts: np.ndarray,
    faces: np.ndarray,
    ls: LevelSet,
    *,
    adaptivity: float,
    min_edge: float,
    iso: float = 0.0,
    rounding: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a closed manifold marching-cubes mesh of ``ls`` keeping all its guarantees.

    Parameters
    ----------
    verts, faces : the input mesh (mm), closed, oriented, 2-manifold, intersection-free.
    ls : the level set it was extracted from (distance check).
    adaptivity : in [0, 1]; tolerance = ``TOL_VOXELS * adaptivity**2 * voxel`` mm.
    min_edge : no collapse creates an edge shorter than this (mm).
    iso : iso-value of the surface (mm).
    rounding : extra length (mm) every new edge must have: the most that rounding the
        coordinates for storage can shorten an edge (``sqrt(3) * ulp``, see
        :func:`bonescaffold.kernel.volume_to_mesh.float32_rounding`), so that new edges stay
        at least ``min_edge`` long in the file. 0 keeps the float64 floor only.

    Returns
    -------
    (vertices, faces) with the guarantees of the module docstring.
    """
    verts = np.ascontiguousarray(verts, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    tol = tolerance(adaptivity, ls.voxel, ls.band, iso)
    if tol <= 0.0 or len(faces) <= 8:
        return verts, faces
    locked = np.zeros(len(verts), dtype=np.bool_)
    for rnd in range(MAX_ROUNDS):
        v, f, root = _decimate_once(verts, faces, locked, ls, iso, tol, min_edge + rounding)
        n_bad, bad = self_intersections(v, f)
        if n_bad == 0:
            return v, f
        grow = _locks_for(bad, v, f, root, faces, heavy=rnd >= LIGHT_ROUNDS)
        if not (grow & ~locked).any():
            break  # cannot happen: an offending face always has an unlocked vertex
        locked |= grow
    return verts, faces  # unreachable in practice; the input is intersection-free


def _locks_for(
    bad: np.ndarray, v: np.ndarray, f: np.ndarray, root: np.ndarray, faces: np.ndarray, heavy: bool
) -> np.ndarray:
    """Input vertices to lock after a decimation whose faces ``bad`` intersect.

    Light: the vertices of the offending faces and their neighbours in the decimated mesh (they
    are input vertices that survived). Heavy: every input vertex that was merged into those,
    plus its input one-ring, which restores the input mesh around the conflicts.
    """
    alive_ids = np.flatnonzero(np.bincount(root, minlength=len(root)) > 0)  # final -> input id
    near = np.zeros(len(v), dtype=np.bool_)
    near[f[bad].ravel()] = True
    if not heavy:
        near[f[near[f].any(axis=1)].ravel()] = True
        grow = np.zeros(len(root), dtype=np.bool_)
        grow[alive_ids[near]] = True
        return grow
    bad_final = np.zeros(len(root), dtype=np.bool_)
    bad_final[alive_ids[near]] = True
    grow = bad_final[root]
    grow[faces[grow[faces].any(axis=1)].ravel()] = True
    return grow
