"""Level set → closed, oriented, 2-manifold triangle mesh with a guaranteed minimum edge length.

Conventions
-----------
* Units are millimetres; sample ``values[i, j, k]`` sits at ``(offset + (i, j, k)) * voxel``.
* Inside is ``f < iso``; a sample with ``f == iso`` counts as outside (as in
  :attr:`LevelSet.is_empty`, which is ``values < 0`` at ``iso = 0``).
* Faces are counter-clockwise seen from outside (outward normals by the right-hand rule).

Method
------
1. **Nudge.** Every sample is replaced by ``g = f - iso`` (rounded to float32) moved at least
   ``delta`` away from zero *without changing its side*: ``0 <= g < delta -> delta`` and
   ``-delta < g < 0 -> -delta``. If a border sample is inside, the box is padded with +band so
   the surface never reaches the array border.
2. **Contour.** Marching cubes with the Lewiner et al. (MC33) look-up tables shipped with
   scikit-image, reimplemented in Numba. Ambiguous faces are decided by the sign of the bilinear
   saddle ``A*C - B*D`` (asymptotic decider), computed exactly (float32 samples, float64
   products) from the four face samples alone, so the two cubes sharing a face decide alike; an
   exact tie counts as a positive saddle, the limit of scaling every positive sample by
   ``1 + eps``, so the decisions stay those of a real field. Interior ambiguities are always
   resolved *without* a tunnel (subcases 4.1, 6.1.1, 7.4.1, 10.1.1, 12.1.1, 13.5.1): Lewiner's
   tunnel tilings (7.4.2, 10.1.2, 12.1.2, 13.5.2) flatten the tunnel onto the ambiguous cube
   faces, and two adjacent tunnels would then share facets. The test suite checks every cube
   configuration: the cell's triangles have exactly the crossing segments its faces decide as
   boundary, pair every other edge with opposite orientation, form one fan per vertex and never
   lie in a cube face. Every vertex is keyed by its global lattice edge (or, for the centre
   vertex some subcases need, by its cell), so neighbouring cubes share vertices exactly: the
   mesh is closed, oriented and 2-manifold by construction.
3. **Clamp.** Each vertex parameter along its lattice edge is clamped to
   ``[delta / h, 1 - delta / h]``; each centre vertex (the mean of its fan) to
   ``[delta, h - delta]`` in each local coordinate of its cell, and moved towards the cell
   centre if a fan triangle would be nearly flat.
4. **Speed.** A first pass records, for blocks of ``_K_BLOCK`` samples along the fastest axis,
   whether they hold inside and outside samples (monotone in f: min and max decide); only
   blocks whose four neighbouring rows change sign are visited afterwards. Three passes, each
   parallel over slabs ``i``: cube indices and counts, then per active cell its edge vertices
   and tiling, then the triangles, with slab offsets from prefix sums, so the output does not
   depend on the number of threads.

Minimum edge length
-------------------
Every mesh edge joins two vertices of one cell. With ``h`` the voxel size and
``delta = min_edge / sqrt(2) * (1 + 1e-6)`` (the factor absorbs float64 rounding of the
coordinates), the two vertices lie

* on two lattice edges sharing a corner (perpendicular): at distances ``s, t >= delta`` from it,
  so ``|pq| = sqrt(s**2 + t**2) >= delta * sqrt(2) >= min_edge``;
* on two parallel or two skew edges of the cell: ``|pq| >= h``;
* one on an edge, one the centre vertex, which is at least ``delta`` from every face plane of the
  cell, hence at least ``delta * sqrt(2)`` from every cell edge.

Two vertices never share a lattice edge (one vertex per edge). So every edge is at least
``min(h, delta * sqrt(2)) >= min_edge`` long provided ``h > 2 * delta`` (checked). Three points
on three distinct edges of a cube, none at a corner, are never collinear unless they lie in one
cube face, which no tiling used here does; a centre vertex is placed (first of six candidate
positions that qualifies) so that its fan triangles have an area of at least
``_MIN_FAN_AREA * h**2``: no face is degenerate. Decimation (``adaptivity > 0``, see
:mod:`bonescaffold.kernel.decimate`) checks every new edge against ``min_edge``.

The floor must hold in the file as written too, where binary STL (and single-precision 3MF
readers) round every coordinate to float32: by at most ``ulp(M) / 2`` with ``M`` the largest
|coordinate| of the box (``ulp(x) = 2**(floor(log2 |x|) - 23)``, 6.1e-5 mm at 1000 mm), which
changes an edge by at most ``r = sqrt(3) * ulp(M)`` (:func:`float32_rounding`). At
``min_edge = 0.001`` the 1e-6 margin above covers that only within ~0.008 mm of the origin,
yet most meshes clear the floor after rounding anyway, and widening ``delta`` for all of them
would move a few vertices of nearly every mesh. So the mesh is first built as above and
measured after float32 rounding (:func:`bonescaffold.mesh.stored.shortest_edge`, which the
writers use): if it clears ``min_edge``
it is returned as is; if not, it is contoured again with
``delta = (min_edge + r) / sqrt(2) * (1 + 1e-6)``, whose edges are at least ``min_edge + r``
long in float64 by the argument above, hence at least ``min_edge`` after rounding. Likewise
the decimated mesh is measured and, if rounding took an edge below ``min_edge``, decimation is
redone with new edges held to ``min_edge + r`` (the edges it keeps were measured already).
Every mesh returned has every edge at least ``min_edge`` long both in float64 and after
float32 rounding.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numba as nb
import numpy as np

from ..errors import BonescaffoldError, ParameterError
from ..mesh.core import Mesh
from ..mesh.stored import shortest_edge
from .levelset import LevelSet

#: relative margin on delta covering float64 rounding of vertex coordinates (~1e-16 relative)
_DELTA_MARGIN = 1.0 + 1e-6
#: cells per block along the fastest axis; blocks without a sign change are skipped
_K_BLOCK = 16
#: a centre vertex is placed so that its fan triangles have at least this area (in h**2)
_MIN_FAN_AREA = 1e-6

# Cell corners in Lewiner's numbering as (di, dj, dk) offsets in *array* axes. Lewiner's x is
# the fastest array axis (k), y is j and z is i.
# fmt: off
_CORNERS = np.array(
    [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0], [1, 0, 0], [1, 0, 1], [1, 1, 1], [1, 1, 0]],
    dtype=np.int64,
)
# Cell edges as (corner a, corner b) in Lewiner's numbering.
_EDGE_CORNERS = np.array(
    [[0, 1], [1, 2], [3, 2], [0, 3], [4, 5], [5, 6], [7, 6], [4, 7], [0, 4], [1, 5], [2, 6],
     [3, 7]],
    dtype=np.int64,
)
# fmt: on


def _edge_table() -> np.ndarray:
    """(12, 4): origin offset (di, dj, dk) of each cell edge and the array axis it runs along."""
    out = np.zeros((12, 4), dtype=np.int64)
    for e, (a, b) in enumerate(_EDGE_CORNERS):
        pa, pb = _CORNERS[a], _CORNERS[b]
        out[e, :3] = np.minimum(pa, pb)
        out[e, 3] = int(np.nonzero(pa != pb)[0][0])
    return out


class _Luts(NamedTuple):
    """Lewiner's tables, flattened for Numba (see :func:`_luts`)."""

    cases: np.ndarray  # (256, 2) int8: case, config
    tri: np.ndarray  # flat int8 edge numbers of all tilings used
    tiling: np.ndarray  # (n_tilings, 3) int64: base offset, n subconfigs, n triangles
    tests: np.ndarray  # (6, 48, 7) int8: TEST3, TEST6, TEST7, TEST10, TEST12, TEST13
    sub13: np.ndarray  # (64,) int8
    edges: np.ndarray  # (12, 4) int64 see _edge_table


# Tiling ids, in the order of _TILINGS.
# fmt: off
(T1, T2, T3_1, T3_2, T4_1, T5, T6_1_1, T6_2, T7_1, T7_2, T7_3, T7_4_1, T8, T9, T10_1_1,
 T10_1_1_, T10_2, T10_2_, T11, T12_1_1, T12_1_1_, T12_2, T12_2_, T13_1, T13_1_, T13_2, T13_2_,
 T13_3, T13_3_, T13_4, T13_5_1, T14) = range(32)
# fmt: on
_TILINGS = (
    "TILING1 TILING2 TILING3_1 TILING3_2 TILING4_1 TILING5 TILING6_1_1 TILING6_2 TILING7_1 "
    "TILING7_2 TILING7_3 TILING7_4_1 TILING8 TILING9 TILING10_1_1 TILING10_1_1_ TILING10_2 "
    "TILING10_2_ TILING11 TILING12_1_1 TILING12_1_1_ TILING12_2 TILING12_2_ TILING13_1 "
    "TILING13_1_ TILING13_2 TILING13_2_ TILING13_3 TILING13_3_ TILING13_4 TILING13_5_1 TILING14"
).split()
_TESTS = ("TEST3", "TEST6", "TEST7", "TEST10", "TEST12", "TEST13")


@lru_cache(maxsize=1)
def _luts() -> _Luts:
    """Lewiner's look-up tables from scikit-image, flattened into a few int8 arrays."""
    from skimage.measure import _marching_cubes_lewiner_luts as raw
    from skimage.measure._marching_cubes_lewiner import _to_array

    chunks, tiling, base = [], [], 0
    for name in _TILINGS:
        a = _to_array(getattr(raw, name))
        a = a.reshape(a.shape[0], 1, a.shape[1]) if a.ndim == 2 else a
        chunks.append(a.ravel())
        tiling.append((base, a.shape[1], a.shape[2] // 3))
        base += a.size
    tests = np.zeros((len(_TESTS), 48, 7), dtype=np.int8)
    for n, name in enumerate(_TESTS):
        a = _to_array(getattr(raw, name))
        a = a.reshape(a.shape[0], -1)
        tests[n, : a.shape[0], : a.shape[1]] = a
    return _Luts(
        cases=np.ascontiguousarray(_to_array(raw.CASES)),
        tri=np.concatenate(chunks).astype(np.int8),
        tiling=np.array(tiling, dtype=np.int64),
        tests=tests,
        sub13=np.ascontiguousarray(_to_array(raw.SUBCONFIG13)),
        edges=_edge_table(),
    )


# ---------------------------------------------------------------------------------------------
# Numba kernels
# ---------------------------------------------------------------------------------------------


@nb.njit(cache=True, error_model="numpy", inline="always")
def _nudged(f: float, iso: float, d32: np.float32) -> np.float32:
    """``f - iso`` as float32, pushed to at least ``d32`` from zero on its own side (0 is +)."""
    g = np.float32(f - iso)
    if g >= 0.0:
        return g if g >= d32 else d32
    return g if g <= -d32 else -d32


@nb.njit(cache=True, error_model="numpy")
def _face_test(v: np.ndarray, face: int) -> bool:
    """Lewiner's face test: True iff sign(face) * sign(saddle) >= 0 (a tie counts as +)."""
    af = abs(face)
    if af == 1:
        a, b, c, d = v[0], v[4], v[5], v[1]
    elif af == 2:
        a, b, c, d = v[1], v[5], v[6], v[2]
    elif af == 3:
        a, b, c, d = v[2], v[6], v[7], v[3]
    elif af == 4:
        a, b, c, d = v[3], v[7], v[4], v[0]
    elif af == 5:
        a, b, c, d = v[0], v[3], v[2], v[1]
    else:
        a, b, c, d = v[4], v[7], v[6], v[5]
    # float32 samples: their products are exact in float64 and so is the sign of the difference
    acbd = np.float64(a) * np.float64(c) - np.float64(b) * np.float64(d)
    if acbd == 0.0:
        return face >= 0
    return (face > 0) == ((a > 0) == (acbd > 0))


@nb.njit(cache=True, error_model="numpy")
def _tiling(v: np.ndarray, index: int, cases, tests, sub13) -> tuple[int, int, int]:
    """(tiling id, config, subconfig) for a cell with corner values ``v`` (Lewiner order)."""
    case = cases[index, 0]
    config = cases[index, 1]
    if case == 1:
        return T1, config, 0
    if case == 2:
        return T2, config, 0
    if case == 3:
        return (T3_2 if _face_test(v, tests[0, config, 0]) else T3_1), config, 0
    if case == 4:
        return T4_1, config, 0
    if case == 5:
        return T5, config, 0
    if case == 6:
        return (T6_2 if _face_test(v, tests[1, config, 0]) else T6_1_1), config, 0
    if case == 7:
        s = 0
        if _face_test(v, tests[2, config, 0]):
            s += 1
        if _face_test(v, tests[2, config, 1]):
            s += 2
        if _face_test(v, tests[2, config, 2]):
            s += 4
        if s == 0:
            return T7_1, config, 0
        if s == 1 or s == 2:
            return T7_2, config, s - 1
        if s == 4:
            return T7_2, config, 2
        if s == 3:
            return T7_3, config, 0
        if s == 5:
            return T7_3, config, 1
        if s == 6:
            return T7_3, config, 2
        return T7_4_1, config, 0
    if case == 8:
        return T8, config, 0
    if case == 9:
        return T9, config, 0
    if case == 10 or case == 12:
        row = 3 if case == 10 else 4
        f0 = _face_test(v, tests[row, config, 0])
        f1 = _face_test(v, tests[row, config, 1])
        if case == 10:
            if f0:
                return (T10_1_1_ if f1 else T10_2), config, 0
            return (T10_2_ if f1 else T10_1_1), config, 0
        if f0:
            return (T12_1_1_ if f1 else T12_2), config, 0
        return (T12_2_ if f1 else T12_1_1), config, 0
    if case == 11:
        return T11, config, 0
    if case == 13:
        s = 0
        for n in range(6):
            if _face_test(v, tests[5, config, n]):
                s += 1 << n
        s = sub13[s]
        if s == 0:
            return T13_1, config, 0
        if s <= 6:
            return T13_2, config, s - 1
        if s <= 18:
            return T13_3, config, s - 7
        if s <= 22:
            return T13_4, config, s - 19
        if s <= 26:
            return T13_5_1, config, s - 23
        if s <= 38:
            return T13_3_, config, s - 27
        if s <= 44:
            return T13_2_, config, s - 39
        if s == 45:
            return T13_1_, config, 0
        return -1, config, 0  # unreachable for a real field (see module docstring)
    return T14, config, 0


@nb.njit(cache=True, error_model="numpy", inline="always")
def _tiling_start(tid: int, config: int, sub: int, tiling) -> tuple[int, int]:
    nsub = tiling[tid, 1]
    nt = tiling[tid, 2]
    return tiling[tid, 0] + (config * nsub + sub) * 3 * nt, nt


@nb.njit(cache=True, error_model="numpy", inline="always")
def _corner_values(g, i, j, k, iso, d32, v):
    v[0] = _nudged(g[i, j, k], iso, d32)
    v[1] = _nudged(g[i, j, k + 1], iso, d32)
    v[2] = _nudged(g[i, j + 1, k + 1], iso, d32)
    v[3] = _nudged(g[i, j + 1, k], iso, d32)
    v[4] = _nudged(g[i + 1, j, k], iso, d32)
    v[5] = _nudged(g[i + 1, j, k + 1], iso, d32)
    v[6] = _nudged(g[i + 1, j + 1, k + 1], iso, d32)
    v[7] = _nudged(g[i + 1, j + 1, k], iso, d32)


@nb.njit(cache=True, error_model="numpy", inline="always")
def _out(x, iso):
    """Is a sample outside? (the sign of its nudged value; ``f == iso`` is outside)"""
    return np.float32(x - iso) >= 0.0


@nb.njit(cache=True, error_model="numpy", parallel=True)
def _block_flags(f, iso, kb):
    """Per sample row (i, j) and block b of ``kb`` cells along k: bit 0 if one of the samples
    ``k in [b*kb, b*kb + kb]`` is inside, bit 1 if one is outside."""
    nx, ny, nz = f.shape
    nkb = (nz - 2) // kb + 1
    out = np.empty((nx, ny, nkb), dtype=np.uint8)
    for i in nb.prange(nx):
        for j in range(ny):
            for b in range(nkb):
                lo = f[i, j, b * kb]
                hi = lo
                for k in range(b * kb + 1, min(b * kb + kb, nz - 1) + 1):
                    x = f[i, j, k]
                    lo = min(lo, x)
                    hi = max(hi, x)
                # "outside" is monotone in f: the extremes decide for the whole block
                out[i, j, b] = (0 if _out(lo, iso) else 1) | (2 if _out(hi, iso) else 0)
    return out


@nb.njit(cache=True, error_model="numpy", inline="always")
def _block_active(flags, i, j, b):
    return (flags[i, j, b] | flags[i, j + 1, b] | flags[i + 1, j, b] | flags[i + 1, j + 1, b]) == 3


@nb.njit(cache=True, error_model="numpy", parallel=True)
def _classify(f, iso, flags, kb, cube, n_active, n_verts):
    """Cube index (bit n set when corner n is outside) of the cells of active blocks (the
    others are never read); per-slab counts of active cells and of their origin-edge vertices."""
    nx, ny, nz = f.shape
    for i in nb.prange(nx - 1):
        na = 0
        nv = 0
        for j in range(ny - 1):
            for b in range(flags.shape[2]):
                if not _block_active(flags, i, j, b):
                    continue
                k0 = b * kb
                # corner bits of the column at k: (i, j) 1, (i, j+1) 8, (i+1, j) 16, (i+1, j+1) 128
                col = (
                    (1 if _out(f[i, j, k0], iso) else 0)
                    | (8 if _out(f[i, j + 1, k0], iso) else 0)
                    | (16 if _out(f[i + 1, j, k0], iso) else 0)
                    | (128 if _out(f[i + 1, j + 1, k0], iso) else 0)
                )
                for k in range(k0, min(k0 + kb, nz - 1)):
                    nxt = (
                        (1 if _out(f[i, j, k + 1], iso) else 0)
                        | (8 if _out(f[i, j + 1, k + 1], iso) else 0)
                        | (16 if _out(f[i + 1, j, k + 1], iso) else 0)
                        | (128 if _out(f[i + 1, j + 1, k + 1], iso) else 0)
                    )
                    # the k+1 column holds corners 1, 2, 5, 6 (bits 2, 4, 32, 64)
                    c = col | ((nxt & 1) << 1) | ((nxt & 8) >> 1) | ((nxt & 16) << 1)
                    c |= (nxt & 128) >> 1
                    col = nxt
                    cube[i, j, k] = c
                    if c != 0 and c != 255:
                        na += 1
                        b0 = c & 1
                        # origin edges 0 (to corner 1), 3 (corner 3), 8 (corner 4)
                        nv += (b0 != ((c >> 1) & 1)) + (b0 != ((c >> 3) & 1))
                        nv += b0 != ((c >> 4) & 1)
        n_active[i] = na
        n_verts[i] = nv


@nb.njit(cache=True, error_model="numpy", inline="always")
def _edge_vertex(f, grid, i, j, k, axis, g0, verts, n):
    """Vertex n on the lattice edge from sample (i, j, k) along ``axis``: clamped interpolation."""
    iso, d32, h, tlo, off = grid
    i1, j1, k1 = i + (axis == 0), j + (axis == 1), k + (axis == 2)
    g1 = _nudged(f[i1, j1, k1], iso, d32)
    t = np.float64(g0) / (np.float64(g0) - np.float64(g1))
    t = min(max(t, tlo), 1.0 - tlo)
    verts[n, 0] = (off[0] + i + (t if axis == 0 else 0.0)) * h
    verts[n, 1] = (off[1] + j + (t if axis == 1 else 0.0)) * h
    verts[n, 2] = (off[2] + k + (t if axis == 2 else 0.0)) * h


@nb.njit(cache=True, error_model="numpy", parallel=True)
def _build(f, grid, flags, kb, cube, act_base, vert_base, luts, act, verts, n_tris, n_centres):
    """Per active cell: its slot in amap, the vertices of its three origin edges, its tiling."""
    cases, tri, tiling, tests, sub13, _ = luts
    amap, act_k, act_tri, act_nt, act_c, evert = act
    iso, d32 = grid[0], grid[1]
    nx, ny, nz = f.shape
    for i in nb.prange(nx - 1):
        v = np.empty(8, dtype=np.float32)
        a = act_base[i]
        nv = vert_base[i]
        ntri = 0
        ncen = 0
        for j in range(ny - 1):
            for b in range(flags.shape[2]):
                if not _block_active(flags, i, j, b):
                    continue
                for k in range(b * kb, min(b * kb + kb, nz - 1)):
                    c = cube[i, j, k]
                    if c == 0 or c == 255:
                        continue
                    amap[i, j, k] = a
                    act_k[a, 0] = j
                    act_k[a, 1] = k
                    _corner_values(f, i, j, k, iso, d32, v)
                    for axis in range(3):
                        other = 4 if axis == 0 else (3 if axis == 1 else 1)
                        if (c & 1) != ((c >> other) & 1):
                            _edge_vertex(f, grid, i, j, k, axis, v[0], verts, nv)
                            evert[a, axis] = nv
                            nv += 1
                        else:
                            evert[a, axis] = -1
                    tid, config, sub = _tiling(v, c, cases, tests, sub13)
                    start, nt = _tiling_start(tid, config, sub, tiling)
                    act_tri[a] = start
                    act_nt[a] = nt
                    has_c = 0
                    for n in range(3 * nt):
                        if tri[start + n] == 12:
                            has_c = 1
                    act_c[a] = has_c
                    ncen += has_c
                    ntri += nt
                    a += 1
        n_tris[i] = ntri
        n_centres[i] = ncen


@nb.njit(cache=True, error_model="numpy", parallel=True)
def _emit(grid, act_base, tri_base, cen_base, n_edge_verts, luts, act, verts, faces):
    """Triangles of every active cell, with the centre vertex where the tiling needs one."""
    _, tri, _, _, _, edges = luts
    amap, act_k, act_tri, act_nt, act_c, evert = act
    h, delta, off = grid[2], grid[3] * grid[2], grid[4]
    for i in nb.prange(act_base.shape[0] - 1):
        ids = np.empty(13, dtype=np.int64)
        used = np.zeros(13, dtype=np.bool_)
        t = tri_base[i]
        cen = n_edge_verts + cen_base[i]
        for a in range(act_base[i], act_base[i + 1]):
            j = act_k[a, 0]
            k = act_k[a, 1]
            start = act_tri[a]
            nt = act_nt[a]
            used[:] = False
            for n in range(3 * nt):
                e = tri[start + n]
                if e < 12 and not used[e]:
                    used[e] = True
                    a2 = amap[i + edges[e, 0], j + edges[e, 1], k + edges[e, 2]]
                    ids[e] = evert[a2, edges[e, 3]]
            if act_c[a]:
                _centre_vertex(i, j, k, h, delta, off, start, nt, tri, ids, verts, cen)
                ids[12] = cen
                cen += 1
            # Lewiner's winding is clockwise seen from outside in array axes: reverse it.
            for n in range(nt):
                faces[t, 0] = ids[tri[start + 3 * n]]
                faces[t, 1] = ids[tri[start + 3 * n + 2]]
                faces[t, 2] = ids[tri[start + 3 * n + 1]]
                t += 1


@nb.njit(cache=True, error_model="numpy")
def _centre_vertex(i, j, k, h, delta, off, start, nt, tri, ids, verts, out):
    """The centre vertex of a cell: the mean of the vertices fanned around it, clamped into the
    cell shrunk by delta, then moved towards the cell centre (and off it) until every fan
    triangle has an area of at least ``_MIN_FAN_AREA * h**2``."""
    p = np.zeros(3)
    m = 0
    for e in range(12):
        if _in_fan(tri, start, nt, e):
            p += verts[ids[e]]
            m += 1
    p /= m
    lo = ((off[0] + i) * h, (off[1] + j) * h, (off[2] + k) * h)
    best = -1.0
    bx = by = bz = 0.0
    for trial in range(6):
        w = 0.25 * trial if trial < 5 else 1.0
        x = (1 - w) * p[0] + w * (lo[0] + 0.5 * h)
        y = (1 - w) * p[1] + w * (lo[1] + 0.5 * h)
        z = (1 - w) * p[2] + w * (lo[2] + 0.5 * h)
        if trial == 5:  # the centre itself can be collinear with two mirrored vertices
            x, y, z = x + 0.1 * h, y + 0.2 * h, z + 0.3 * h
        x = min(max(x, lo[0] + delta), lo[0] + h - delta)
        y = min(max(y, lo[1] + delta), lo[1] + h - delta)
        z = min(max(z, lo[2] + delta), lo[2] + h - delta)
        a = _min_fan_area2(x, y, z, tri, start, nt, ids, verts)
        if a > best:
            best, bx, by, bz = a, x, y, z
        if a >= (_MIN_FAN_AREA * h * h) ** 2:
            break
    verts[out, 0], verts[out, 1], verts[out, 2] = bx, by, bz


@nb.njit(cache=True, error_model="numpy", inline="always")
def _in_fan(tri, start, nt, e):
    for n in range(nt):
        e0, e1, e2 = tri[start + 3 * n], tri[start + 3 * n + 1], tri[start + 3 * n + 2]
        if (e0 == 12 or e1 == 12 or e2 == 12) and (e0 == e or e1 == e or e2 == e):
            return True
    return False


@nb.njit(cache=True, error_model="numpy")
def _min_fan_area2(x, y, z, tri, start, nt, ids, verts):
    """Smallest squared (twice the) area of the fan triangles with the centre at (x, y, z)."""
    amin = np.inf
    for n in range(nt):
        e = (tri[start + 3 * n], tri[start + 3 * n + 1], tri[start + 3 * n + 2])
        if e[0] != 12 and e[1] != 12 and e[2] != 12:
            continue
        r = 0 if e[0] == 12 else (1 if e[1] == 12 else 2)
        a = verts[ids[e[(r + 1) % 3]]]
        b = verts[ids[e[(r + 2) % 3]]]
        ux, uy, uz = a[0] - x, a[1] - y, a[2] - z
        wx, wy, wz = b[0] - x, b[1] - y, b[2] - z
        cx, cy, cz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        amin = min(amin, cx * cx + cy * cy + cz * cz)
    return amin


# ---------------------------------------------------------------------------------------------
# Python drivers
# ---------------------------------------------------------------------------------------------


def _border_inside(values: np.ndarray, iso: float) -> bool:
    """True when a sample on the box border is inside (the surface would touch the border)."""
    sides = (values[0], values[-1], values[:, 0], values[:, -1], values[:, :, 0], values[:, :, -1])
    return any(bool(((s.astype(np.float64) - iso).astype(np.float32) < 0).any()) for s in sides)


def _exclusive_cumsum(counts: np.ndarray) -> np.ndarray:
    out = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=out[1:])
    return out


def contour(
    values: np.ndarray, offset: np.ndarray, voxel: float, band: float, iso: float, delta: float
) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of ``values`` (see module docstring): (vertices mm, faces) or empty arrays.

    Parameters
    ----------
    values : (nx, ny, nz) float32 samples at ``(offset + ijk) * voxel``.
    band : background value (mm) assumed outside the box.
    delta : minimum distance (mm) of every vertex from every lattice point.
    """
    f = np.ascontiguousarray(values, dtype=np.float32)
    off = np.asarray(offset, dtype=np.float64).reshape(3)
    if _border_inside(f, iso) or min(f.shape) < 2:
        f = np.pad(f, 1, constant_values=np.float32(band))
        off = off - 1.0
    L = _luts()
    nx, ny, nz = f.shape
    d32 = np.float32(delta)
    if d32 < delta:  # round up so the nudge never undercuts delta
        d32 = np.nextafter(d32, np.float32(np.inf))
    kb = _K_BLOCK
    flags = _block_flags(f, iso, kb)
    # only the cells of active blocks are written (and read): no need to clear the arrays
    cube = np.empty((nx - 1, ny - 1, nz - 1), dtype=np.uint8)
    n_active = np.empty(nx - 1, dtype=np.int64)
    n_verts = np.empty(nx - 1, dtype=np.int64)
    _classify(f, iso, flags, kb, cube, n_active, n_verts)
    act_base = _exclusive_cumsum(n_active)
    vert_base = _exclusive_cumsum(n_verts)
    na, nve = int(act_base[-1]), int(vert_base[-1])
    if na == 0:
        return np.empty((0, 3)), np.empty((0, 3), dtype=np.int64)
    act = (
        np.empty(cube.shape, dtype=np.int32),  # amap: active index of a cell (active cells only)
        np.empty((na, 2), dtype=np.int32),  # (j, k) of each active cell
        np.empty(na, dtype=np.int32),  # start of its tiling in luts.tri
        np.empty(na, dtype=np.int8),  # its number of triangles
        np.empty(na, dtype=np.uint8),  # does it need a centre vertex
        np.empty((na, 3), dtype=np.int64),  # vertex of its origin edge along each axis, or -1
    )
    n_tris = np.empty(nx - 1, dtype=np.int64)
    n_cen = np.empty(nx - 1, dtype=np.int64)
    # centre vertices are appended after the edge vertices; allocate for the worst case
    verts = np.empty((nve + na, 3), dtype=np.float64)
    h = float(voxel)
    grid = (float(iso), d32, h, delta / h, off)
    _build(f, grid, flags, kb, cube, act_base, vert_base, L, act, verts, n_tris, n_cen)
    tri_base = _exclusive_cumsum(n_tris)
    cen_base = _exclusive_cumsum(n_cen)
    faces = np.empty((int(tri_base[-1]), 3), dtype=np.int64)
    _emit(grid, act_base, tri_base, cen_base, nve, L, act, verts, faces)
    return verts[: nve + int(cen_base[-1])], faces


def delta_for(min_edge: float, rounding: float = 0.0) -> float:
    """Distance (mm) kept between every vertex and every lattice point for ``min_edge``.

    ``rounding`` (mm, see :func:`float32_rounding`) is added to ``min_edge``: the most that
    rounding the coordinates for storage may shorten an edge.
    """
    return (float(min_edge) + float(rounding)) / np.sqrt(2.0) * _DELTA_MARGIN


def float32_rounding(ls: LevelSet) -> float:
    """Most (mm) that rounding vertex coordinates to float32 changes an edge of a mesh of ``ls``.

    Each coordinate moves by at most half the float32 spacing at the largest |coordinate| ``M``
    of the box (padded by the voxel the mesher may add): ``ulp(M) = 2**(floor(log2 M) - 23)``;
    an edge's length then changes by at most ``sqrt(3) * ulp(M)``.
    """
    off = np.asarray(ls.offset, dtype=np.float64)
    shape = np.asarray(ls.values.shape, dtype=np.float64)
    reach = float(np.max(np.maximum(np.abs(off - 1.0), np.abs(off + shape)))) * ls.voxel
    if reach == 0.0:
        return 0.0
    # frexp: reach = m * 2**e with 0.5 <= m < 1, so floor(log2 reach) = e - 1; the relative
    # 1e-9 keeps a coordinate rounded up to the next power of two inside the bound
    _, e = math.frexp(reach * (1.0 + 1e-9))
    return math.sqrt(3.0) * math.ldexp(1.0, e - 24)


def _assert_floor(verts: np.ndarray, faces: np.ndarray, min_edge: float) -> None:
    """The widened margins guarantee the floor after float32 rounding; verify it anyway."""
    short = shortest_edge(verts, faces, float32=True)
    if short < min_edge:  # pragma: no cover - excluded by the argument in the module docstring
        raise BonescaffoldError(
            f"internal error: shortest edge {short:.6g} mm after float32 rounding is below "
            f"min_edge {min_edge} mm"
        )


def levelset_to_mesh(
    ls: LevelSet, *, adaptivity: float = 0.0, min_edge: float = 1e-3, iso: float = 0.0
) -> Mesh:
    """The iso-surface ``f = iso`` of a level set as a closed, oriented 2-manifold mesh.

    Parameters
    ----------
    ls : the level set (negative inside, mm).
    adaptivity : in [0, 1]. 0 keeps every marching-cubes triangle; larger values merge
        triangles on flat regions (volume-preserving quadric-error edge collapse, see
        :mod:`bonescaffold.kernel.decimate`), keeping every guarantee below. The mesh stays
        within ``adaptivity**2 * voxel`` mm of the iso-surface as the level set measures it
        (trilinear samples at vertices, edge mid-points and face centroids), or within what
        marching cubes itself deviates where that is more (sharp edges).
    min_edge : minimum edge length of the result, mm (> 0, below ``voxel / sqrt(2)``), in
        float64 and after rounding the coordinates to float32 (as binary STL stores them).
    iso : iso-value, mm, strictly inside ``(-band, band)``.

    Returns
    -------
    Mesh
        Closed, consistently outward-oriented, edge- and vertex-2-manifold, no degenerate or
        duplicate faces, no self-intersections, every edge at least ``min_edge`` long, also
        after float32 rounding (see the module docstring for the argument).

    Raises
    ------
    ParameterError
        Bad ``adaptivity`` / ``min_edge`` / ``iso``, or a level set with no sample inside.
    """
    adaptivity = float(adaptivity)
    if not 0.0 <= adaptivity <= 1.0:
        raise ParameterError(f"adaptivity must be in [0, 1], got {adaptivity!r}")
    min_edge, iso, h = float(min_edge), float(iso), ls.voxel
    if not min_edge > 0.0:
        raise ParameterError(f"min_edge must be a positive length in mm, got {min_edge!r}")
    delta = delta_for(min_edge)
    if not 2.0 * delta < h:
        raise ParameterError(
            f"min_edge {min_edge} mm is too large for voxel {h} mm: it must be below "
            f"{h / np.sqrt(2.0) / _DELTA_MARGIN:.6g} mm"
        )
    if not abs(iso) < ls.band:
        raise ParameterError(f"iso {iso} mm must lie strictly inside the band (±{ls.band} mm)")
    verts, faces = contour(ls.values, ls.offset, h, ls.band, iso, delta)
    if len(faces) == 0:
        raise ParameterError("the level set is empty: nothing to mesh")
    if shortest_edge(verts, faces, float32=True) < min_edge:
        # float32 rounding (what the STL stores) ate the margin: contour again with delta
        # widened by the most rounding can take off an edge (module docstring)
        rounding = float32_rounding(ls)
        delta = delta_for(min_edge, rounding)
        if not 2.0 * delta < h:
            raise ParameterError(
                f"min_edge {min_edge} mm is too large for voxel {h} mm this far from the origin "
                f"(float32 rounding may take {rounding:.3g} mm off an edge): use a smaller "
                "min_edge or a larger voxel"
            )
        verts, faces = contour(ls.values, ls.offset, h, ls.band, iso, delta)
        _assert_floor(verts, faces, min_edge)
    if adaptivity > 0.0:
        from .decimate import decimate  # its many kernels load only when a mesh is decimated

        kw = {"adaptivity": adaptivity, "min_edge": min_edge, "iso": iso}
        dv, df = decimate(verts, faces, ls, **kw)
        if shortest_edge(dv, df, float32=True) < min_edge:  # the same for the new edges
            dv, df = decimate(verts, faces, ls, rounding=float32_rounding(ls), **kw)
            _assert_floor(dv, df, min_edge)
        return Mesh(dv, df)
    # every triangle in one lattice cell: the checker proves it from the cells (fast)
    return Mesh(verts, faces, lattice_voxel=h)


@nb.njit(cache=True, parallel=True)
def _crossing_counts(f, a):  # pragma: no cover - jitted
    """Per index i along axis 0: the lattice edges along axis ``a`` whose ends differ in sign."""
    nx, ny, nz = f.shape
    di, dj, dk = int(a == 0), int(a == 1), int(a == 2)
    counts = np.zeros(nx, dtype=np.int64)
    for i in nb.prange(nx - di):
        c = 0
        for j in range(ny - dj):
            for k in range(nz - dk):
                if (f[i, j, k] < 0) != (f[i + di, j + dj, k + dk] < 0):
                    c += 1
        counts[i] = c
    return counts


@nb.njit(cache=True, parallel=True)
def _crossing_points(f, a, starts, off, h, out):  # pragma: no cover - jitted
    """The crossings counted by :func:`_crossing_counts`, in C order, into ``out`` (mm)."""
    nx, ny, nz = f.shape
    di, dj, dk = int(a == 0), int(a == 1), int(a == 2)
    for i in nb.prange(nx - di):
        q = starts[i]
        for j in range(ny - dj):
            for k in range(nz - dk):
                v0 = np.float64(f[i, j, k])
                v1 = np.float64(f[i + di, j + dj, k + dk])
                if (v0 < 0) != (v1 < 0):
                    x = np.float64(i + off[0])
                    y = np.float64(j + off[1])
                    z = np.float64(k + off[2])
                    t = v0 / (v0 - v1)
                    if a == 0:
                        x += t
                    elif a == 1:
                        y += t
                    else:
                        z += t
                    out[q, 0] = x * h
                    out[q, 1] = y * h
                    out[q, 2] = z * h
                    q += 1


def surface_points(ls: LevelSet, iso: float = 0.0) -> np.ndarray:
    """Points (m, 3), mm, where the zero level crosses the lattice edges (linear interpolation).

    These are the marching-cubes vertices without the triangles: a dense sampling of the
    surface (no surface point is farther than about one voxel from one), cheap to get from any
    box and a good site set for closest-point queries (cKDTree). Ordered by edge axis, then by
    lattice index (C order).
    """
    f = ls.values if iso == 0.0 else ls.values - np.float32(iso)
    off = np.asarray(ls.offset, dtype=np.int64)
    parts = []
    for a in range(3):
        counts = _crossing_counts(f, a)
        n = int(counts.sum())
        if n == 0:
            continue
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pts = np.empty((n, 3), dtype=np.float64)
        _crossing_points(f, a, starts, off, float(ls.voxel), pts)
        parts.append(pts)
    return np.concatenate(parts) if parts else np.empty((0, 3))
