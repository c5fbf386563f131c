"""Periodic strut lattices confined to a solid scaffold, with the boundary closed (paper A.3.2).

Conventions: millimetres; level sets negative inside; lattice ("unit-cell") coordinates are the
frame's local coordinates divided by the cell size, so cell ``(i, j, k)`` is the cube
``[i, i+1] x [j, j+1] x [k, k+1]``. A :class:`~bonescaffold.porous.common.LatticeFrame` maps
world points to local ones (``u = R (x - origin)``, rows of ``R`` are the local axes in world).

Method
------
1. **Cells.** Only the cells that contain an inside sample of the solid are tiled (paper: "the
   cells which intersect the geometry are filtered"); the test uses the sign of the solid's
   samples only, never the clamped distance values.
2. **Tile.** Each cell gets :func:`unit_cell_segments`; struts shared by neighbouring cells (on
   a common face or edge) are kept once, by exact integer end points (all unit-cell nodes lie
   on the 1/4 grid).
3. **Trim.** Every strut is sampled at half-voxel steps on the solid's field and split at the
   surface into inside pieces and outside pieces (crossings by linear interpolation).
4. **Close the boundary** (paper: "the lines which are exterior to the solid ... are projected
   onto its surface mesh to complete the lattice pattern"). Outside struts that end at an
   outside node no other strut uses are pruned (they would only be spurs on the surface).
   Every outside piece is resampled and each point moved to its closest point on the solid's
   surface: points beyond the band first jump to the nearest inside sample of a coarse
   distance transform of the solid's inside mask and bisect back to the surface along that
   line; then Newton steps ``p <- p - f grad f / |grad f|^2`` and a few backtracking
   tangential steps converge to the closest point. The projected points are moved inwards
   along the normal by the strut radius (by half the local thickness where the solid is
   thinner than a strut), so the surface struts are full round struts just under the surface,
   tangent to it, instead of half-struts cut by it. They join the cut ends of the struts
   (whose crossing points project onto themselves) and the projections of the outside nodes
   that several struts share, so the pattern is complete and connected along the boundary.
   Where the chord between two consecutive surface points leaves the solid (around a concave
   fold) the link is refined along the surface; where the closest point jumps (across the
   medial axis of the outside) it is kept only if the refined path stays inside.
5. **Struts.** Capsules (cylinders with spherical joints; :func:`bonescaffold.kernel.fields.
   capsules`, exact distance, a radius per segment) around the inside pieces and the surface
   chains, intersected with the solid: the result never leaves the solid. Pores that the
   struts enclose completely (a few voxels where struts meet the surface struts, or whole
   pores when the struts close a cell's windows) are filled: each would be a shell of its
   own, a void that cannot be cleaned out of a print.

The strut diameter may be a callable ``d(x, y, z) -> mm`` (grading, e.g. by the distance to the
host bone): it is evaluated at each lattice strut's midpoint, and the pieces and surface chains
made from that strut inherit it.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
from numba import njit, prange
from scipy import ndimage

from ..errors import ParameterError
from ..kernel import composite
from ..kernel.fields import capsules
from ..kernel.levelset import LevelSet, check_grid_memory
from ..kernel.sampling import trilinear, trilinear_points
from .common import LatticeFrame, check_cell_size, fill_closed_pores, frame_arrays
from .names import UNIT_CELLS  # the unit cells of :func:`strut_lattice`

#: unit-cell node coordinates are multiples of 1/_QUANT (exact dedupe by integer keys)
_QUANT = 4
#: coarse far-field grid: spacing target as a fraction of the cell, cap on its sample count
_COARSE_CELL_FRACTION = 1.0 / 8.0
_COARSE_MAX_SAMPLES = 8_000_000
#: a surface chain is broken where the closest point jumps by more than this many steps
_JUMP_FACTOR = 3.0
#: times a surface link whose chord leaves the solid is refined along the surface
_ROUTE_DEPTH = 4

Diameter = float | Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


# ---------------------------------------------------------------------------------------------
# unit cells
# ---------------------------------------------------------------------------------------------
_CORNERS = np.array(list(itertools.product((0, 1), repeat=3)), dtype=np.float64)
_FACE_CENTRES = np.array(
    [[0.5, 0.5, 0.5] + 0.5 * s * np.eye(3)[a] for a in range(3) for s in (-1, 1)],
    dtype=np.float64,
)


def _pairs_at(points: np.ndarray, others: np.ndarray, dist: float) -> list:
    """Segments between points of two sets that are ``dist`` apart (unit-cell units)."""
    out = []
    for p in points:
        for q in others:
            if abs(np.linalg.norm(p - q) - dist) < 1e-9:
                out.append((tuple(p), tuple(q)))
    return out


def _simple_cubic() -> list:
    return [
        (tuple(p), tuple(q))
        for p, q in itertools.combinations(_CORNERS, 2)
        if np.count_nonzero(p != q) == 1
    ]


def _bcc() -> list:
    return [(tuple(p), (0.5, 0.5, 0.5)) for p in _CORNERS]


def _fcc() -> list:
    # each face diagonal split at the face centre where the two diagonals cross
    return _pairs_at(_FACE_CENTRES, _CORNERS, np.sqrt(0.5))


def _octet() -> list:
    octahedron = [
        (tuple(p), tuple(q))
        for p, q in itertools.combinations(_FACE_CENTRES, 2)
        if abs(np.linalg.norm(p - q) - np.sqrt(0.5)) < 1e-9
    ]
    return _fcc() + octahedron


def _diamond() -> list:
    fcc_sites = np.vstack([_CORNERS, _FACE_CENTRES])
    tet_sites = np.array([[1, 1, 1], [3, 3, 1], [3, 1, 3], [1, 3, 3]], dtype=np.float64) / 4
    return _pairs_at(tet_sites, fcc_sites, np.sqrt(3.0) / 4)


def _tetrahedral() -> list:
    # Freudenthal/Kuhn triangulation: corners u < v joined when v - u is a 0/1 vector
    return [
        (tuple(p), tuple(q))
        for p, q in itertools.permutations(_CORNERS, 2)
        if np.all(q >= p) and np.any(q > p)
    ]


def _kelvin() -> list:
    base = [
        np.array(v, dtype=np.float64)
        for perm in itertools.permutations((0.0, 0.25, 0.5))
        for v in itertools.product(*[(c,) if c == 0 else (c, -c) for c in perm])
    ]
    verts = np.unique(np.round(np.array(base) * _QUANT), axis=0) / _QUANT + 0.5
    return [
        (tuple(p), tuple(q))
        for p, q in itertools.combinations(verts, 2)
        if abs(np.linalg.norm(p - q) - np.sqrt(2.0) / 4) < 1e-9
    ]


_BUILDERS = {
    "simple-cubic": _simple_cubic,
    "bcc": _bcc,
    "fcc": _fcc,
    "octet": _octet,
    "diamond": _diamond,
    "tetrahedral": _tetrahedral,
    "kelvin": _kelvin,
}


def _check_cell(cell: str) -> str:
    if cell not in _BUILDERS:
        raise ParameterError(f"unknown unit cell {cell!r}; valid cells: {', '.join(UNIT_CELLS)}")
    return cell


def unit_cell_segments(cell: str) -> np.ndarray:
    """The struts of one unit cell, ``(n, 2, 3)`` in unit-cell coordinates ``[0, 1]^3``.

    Struts on a face or an edge of the cube belong to every cell that shares it; the tiler
    (:func:`strut_lattice`) keeps them once. Crossing struts are split at their crossing so
    that every junction is a node. The cells:

    * ``simple-cubic``: the cube's 12 edges (6 struts at every node).
    * ``bcc``: the 4 body diagonals through the centre, as 8 half-diagonals corner -> centre;
      no cube edges (8 struts at every node).
    * ``fcc``: both diagonals of each of the 6 faces, split at the face centres: 24 segments
      (12 at a corner, 4 at a face centre when tiled).
    * ``octet``: the fcc segments plus the 12 edges of the octahedron between the face centres:
      36 segments, 12 equal struts at every node (Deshpande, Fleck & Ashby, J. Mech. Phys.
      Solids 49 (2001) 1747, the octet truss).
    * ``diamond``: the diamond-cubic bonds, from each of the 4 tetrahedral sites (1/4, 1/4, 1/4),
      (3/4, 3/4, 1/4), (3/4, 1/4, 3/4), (1/4, 3/4, 3/4) to its 4 corner / face-centre atoms:
      16 segments, 4 at every node.
    * ``tetrahedral``: the edges of Freudenthal's triangulation of the cube into 6 congruent
      tetrahedra about the body diagonal (H. Freudenthal, Ann. Math. 43 (1942) 580; H. W.
      Kuhn, IBM J. Res. Dev. 4 (1960) 518): corners ``u``, ``v`` joined when ``v - u`` is a 0/1
      vector, i.e. the 12 cube edges, one diagonal on every face and the (1, 1, 1) body
      diagonal: 19 segments, 14 at every node, every pore a tetrahedron. The paper lists
      "prime cubic" and "tetrahedral" cells without defining them; we take the tetrahedral
      lattice to be this one because it is the standard triangulation of the cubic grid that
      repeats with the cell (the tetrahedral-mesh lattices of conformal lattice tools, on a
      regular grid), stretch-dominated and fully triangulated, and distinct from the other
      six cells here (we read "prime cubic" as primitive cubic, which is ``simple-cubic``).
    * ``kelvin``: the 36 edges of the truncated octahedron (tetrakaidecahedron) centred in the
      cell, vertices at the permutations of ``(0, ±1/4, ±1/2)`` about the centre; its square
      faces lie on the cube's faces, so tiled it is Kelvin's foam on the BCC arrangement
      (W. Thomson, Phil. Mag. 24 (1887) 503; the corner cells are formed by the neighbours),
      4 struts at every node.
    """
    segs = _BUILDERS[_check_cell(cell)]()
    return np.asarray(segs, dtype=np.float64).reshape(-1, 2, 3)


def _tile(cell: str, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tile ``cells`` (m, 3) int: unique nodes (n, 3) in unit-cell units and struts (k, 2)."""
    unit = np.rint(unit_cell_segments(cell) * _QUANT).astype(np.int64)  # (s, 2, 3)
    ends = cells[:, None, None, :] * _QUANT + unit[None]  # (m, s, 2, 3)
    ends = ends.reshape(-1, 3)
    nodes, inverse = np.unique(ends, axis=0, return_inverse=True)
    pairs = np.sort(inverse.reshape(-1, 2), axis=1)
    pairs = np.unique(pairs, axis=0)
    return nodes.astype(np.float64) / _QUANT, pairs


# ---------------------------------------------------------------------------------------------
# sampling the solid (Numba)
# ---------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _grad(values, off, h, band, x, y, z):  # pragma: no cover - jitted
    e = 0.5 * h
    f = values
    gx = (trilinear(f, off, h, band, x + e, y, z) - trilinear(f, off, h, band, x - e, y, z)) / h
    gy = (trilinear(f, off, h, band, x, y + e, z) - trilinear(f, off, h, band, x, y - e, z)) / h
    gz = (trilinear(f, off, h, band, x, y, z + e) - trilinear(f, off, h, band, x, y, z - e)) / h
    return gx, gy, gz


@njit(cache=True, nogil=True)
def _mark_cells(values, off, h, origin, rot, inv_a, cmin, marks):  # pragma: no cover - jitted
    """marks[c - cmin] = True for every cell c holding an inside sample."""
    nx, ny, nz = values.shape
    for i in range(nx):
        x = (off[0] + i) * h - origin[0]
        for j in range(ny):
            y = (off[1] + j) * h - origin[1]
            for k in range(nz):
                if values[i, j, k] < 0:
                    z = (off[2] + k) * h - origin[2]
                    u = (rot[0, 0] * x + rot[0, 1] * y + rot[0, 2] * z) * inv_a
                    v = (rot[1, 0] * x + rot[1, 1] * y + rot[1, 2] * z) * inv_a
                    w = (rot[2, 0] * x + rot[2, 1] * y + rot[2, 2] * z) * inv_a
                    marks[
                        int(np.floor(u)) - cmin[0],
                        int(np.floor(v)) - cmin[1],
                        int(np.floor(w)) - cmin[2],
                    ] = True


@njit(cache=True, nogil=True)
def _sample_struts(values, off, h, band, p0, p1, start, count, out):  # pragma: no cover
    """out[start[s] + q] = f at the q-th of count[s] evenly spaced points on strut s."""
    for s in range(p0.shape[0]):
        n = count[s]
        for q in range(n):
            t = q / (n - 1)
            x = p0[s, 0] + t * (p1[s, 0] - p0[s, 0])
            y = p0[s, 1] + t * (p1[s, 1] - p0[s, 1])
            z = p0[s, 2] + t * (p1[s, 2] - p0[s, 2])
            out[start[s] + q] = trilinear(values, off, h, band, x, y, z)


@njit(cache=True, nogil=True)
def _newton(values, off, h, band, x, y, z):  # pragma: no cover - jitted
    """Newton steps to the zero level from a point within the band."""
    for _ in range(8):
        f = trilinear(values, off, h, band, x, y, z)
        if abs(f) < 1e-5 * h:
            break
        gx, gy, gz = _grad(values, off, h, band, x, y, z)
        gg = gx * gx + gy * gy + gz * gz
        if gg < 1e-8:
            break
        x -= f * gx / gg
        y -= f * gy / gg
        z -= f * gz / gg
    return x, y, z


@njit(cache=True, nogil=True, parallel=True)
def _project(values, off, h, band, pts, c_origin, hc, nearest, out, normals):  # pragma: no cover
    """Closest points on the zero level (out) and unit outward normals there, per point.

    ``nearest`` (3, cx, cy, cz) holds, for every coarse sample, the coarse index of the nearest
    inside coarse sample (scipy's EDT indices); coarse sample ``c`` sits at ``c_origin + c * hc``.
    """
    cx, cy, cz = nearest.shape[1], nearest.shape[2], nearest.shape[3]
    for n in prange(pts.shape[0]):
        px, py, pz = pts[n, 0], pts[n, 1], pts[n, 2]
        x, y, z = px, py, pz
        f = trilinear(values, off, h, band, x, y, z)
        if f > 0.5 * band:
            # beyond the band: go to the nearest inside coarse sample, bisect back to the surface
            i = min(max(int(np.rint((px - c_origin[0]) / hc)), 0), cx - 1)
            j = min(max(int(np.rint((py - c_origin[1]) / hc)), 0), cy - 1)
            k = min(max(int(np.rint((pz - c_origin[2]) / hc)), 0), cz - 1)
            qx = c_origin[0] + nearest[0, i, j, k] * hc
            qy = c_origin[1] + nearest[1, i, j, k] * hc
            qz = c_origin[2] + nearest[2, i, j, k] * hc
            ax, ay, az = px, py, pz
            for _ in range(24):
                mx, my, mz = 0.5 * (ax + qx), 0.5 * (ay + qy), 0.5 * (az + qz)
                if trilinear(values, off, h, band, mx, my, mz) < 0:
                    qx, qy, qz = mx, my, mz
                else:
                    ax, ay, az = mx, my, mz
            x, y, z = 0.5 * (ax + qx), 0.5 * (ay + qy), 0.5 * (az + qz)
        x, y, z = _newton(values, off, h, band, x, y, z)
        # tangential descent on |p - x| (backtracking keeps it monotone near curved parts)
        d2 = (px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2
        for _ in range(6):
            gx, gy, gz = _grad(values, off, h, band, x, y, z)
            gn = np.sqrt(gx * gx + gy * gy + gz * gz)
            if gn < 1e-4:
                break
            gx, gy, gz = gx / gn, gy / gn, gz / gn
            dx, dy, dz = px - x, py - y, pz - z
            dn = dx * gx + dy * gy + dz * gz
            tx, ty, tz = dx - dn * gx, dy - dn * gy, dz - dn * gz
            if tx * tx + ty * ty + tz * tz < (1e-3 * h) ** 2:
                break
            step = 1.0
            moved = False
            for _ in range(5):
                nx_, ny_, nz_ = _newton(
                    values, off, h, band, x + step * tx, y + step * ty, z + step * tz
                )
                e2 = (px - nx_) ** 2 + (py - ny_) ** 2 + (pz - nz_) ** 2
                on_surface = abs(trilinear(values, off, h, band, nx_, ny_, nz_)) < 0.01 * h
                if e2 < d2 and on_surface:
                    x, y, z, d2 = nx_, ny_, nz_, e2
                    moved = True
                    break
                step *= 0.5
            if not moved:
                break
        gx, gy, gz = _grad(values, off, h, band, x, y, z)
        gn = np.sqrt(gx * gx + gy * gy + gz * gz)
        if gn < 1e-8:
            # flat (clamped) field: fall back on the direction to the point
            gx, gy, gz = px - x, py - y, pz - z
            gn = max(np.sqrt(gx * gx + gy * gy + gz * gz), 1e-12)
        out[n, 0], out[n, 1], out[n, 2] = x, y, z
        normals[n, 0], normals[n, 1], normals[n, 2] = gx / gn, gy / gn, gz / gn


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------
def _check_diameters(d: np.ndarray, a: float, h: float, where: np.ndarray | None) -> None:
    """Every strut diameter (mm) finite, > 0, below a/2 and at least 2 voxels."""

    def at(idx: int) -> str:
        return "" if where is None else f" at ({', '.join(f'{c:.1f}' for c in where[idx])}) mm"

    bad = ~np.isfinite(d) | (d <= 0)
    if bad.any():
        i = int(np.argmax(bad))
        raise ParameterError(f"strut diameter must be a positive number of mm, got {d[i]:g}{at(i)}")
    i = int(np.argmax(d))
    if d[i] >= a / 2:
        raise ParameterError(
            f"strut diameter {d[i]:g} mm{at(i)} must be below half the cell size ({a / 2:g} mm)",
            key="strut_diameter",
        )
    i = int(np.argmin(d))
    if d[i] < 2 * h:
        raise ParameterError(
            f"strut diameter {d[i]:g} mm{at(i)} spans fewer than 2 voxels at voxel {h:g} mm; "
            f"use a voxel of at most {d[i] / 2:.3g} mm",
            key="strut_diameter",
        )


# ---------------------------------------------------------------------------------------------
# steps
# ---------------------------------------------------------------------------------------------
def _touching_cells(solid: LevelSet, origin: np.ndarray, rot: np.ndarray, a: float) -> np.ndarray:
    """(m, 3) int indices of the cells that hold at least one inside sample of the solid."""
    lo, hi = solid.bounds
    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    local = (corners - origin) @ rot.T / a
    cmin = np.floor(local.min(axis=0)).astype(np.int64) - 1
    cmax = np.floor(local.max(axis=0)).astype(np.int64) + 1
    marks = np.zeros(tuple(int(x) for x in cmax - cmin + 1), dtype=np.bool_)
    _mark_cells(solid.values, solid.offset, solid.voxel, origin, rot, 1.0 / a, cmin, marks)
    return np.argwhere(marks).astype(np.int64) + cmin


def _strut_radii(diameter: Diameter, mid: np.ndarray, a: float, h: float) -> np.ndarray:
    """Per-strut radius (mm) from a number or from ``diameter(x, y, z)`` at the midpoints."""
    if len(mid) == 0:
        return np.zeros(0)
    if callable(diameter):
        d = np.asarray(diameter(mid[:, 0], mid[:, 1], mid[:, 2]), dtype=np.float64)
        try:
            d = np.broadcast_to(d, (len(mid),)).copy()
        except ValueError as err:
            raise ParameterError(
                f"the strut-diameter function must return one value per point, got shape {d.shape}"
            ) from err
        _check_diameters(d, a, h, mid)
    else:
        d = np.full(len(mid), float(diameter))
    return 0.5 * d


def _split_struts(
    solid: LevelSet, p0: np.ndarray, p1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pieces of the struts between surface crossings: (strut, t0, t1, inside) arrays."""
    h = solid.voxel
    length = np.linalg.norm(p1 - p0, axis=1)
    count = np.maximum(2, np.ceil(length / (0.5 * h)).astype(np.int64) + 1)
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    f = np.empty(int(count.sum()), dtype=np.float64)
    _sample_struts(solid.values, solid.offset, h, solid.band, p0, p1, start, count, f)
    strut = np.repeat(np.arange(len(p0)), count)
    t = (np.arange(len(f)) - start[strut]) / (count[strut] - 1)
    inside = f < 0
    # crossings between consecutive samples of one strut (linear interpolation of f)
    c = np.nonzero((inside[1:] != inside[:-1]) & (strut[1:] == strut[:-1]))[0]
    w = f[c] / (f[c] - f[c + 1])
    tc = t[c] + w * (t[c + 1] - t[c])
    # break points per strut: 0, crossings, 1; pieces are consecutive break points
    bs = np.concatenate([np.arange(len(p0)), strut[c], np.arange(len(p0))])
    bt = np.concatenate([np.zeros(len(p0)), tc, np.ones(len(p0))])
    order = np.lexsort((bt, bs))
    bs, bt = bs[order], bt[order]
    keep = bs[1:] == bs[:-1]
    ps, t0, t1 = bs[:-1][keep], bt[:-1][keep], bt[1:][keep]
    # inside flag alternates along a strut, starting from its first sample's side
    first = np.concatenate([[0], np.nonzero(bs[1:] != bs[:-1])[0] + 1])
    rank = np.arange(len(bs)) - np.repeat(first, np.diff(np.append(first, len(bs))))
    rank = rank[:-1][keep]
    flag = inside[start[ps]] ^ (rank % 2 == 1)
    return ps, t0, t1, flag


def _prune_outside_dead_ends(
    pairs: np.ndarray, outside_node: np.ndarray, fully_outside: np.ndarray
) -> np.ndarray:
    """Mask of struts kept after iteratively removing fully-outside struts that end at an
    outside node no other strut uses (they would only make spurs on the surface)."""
    keep = np.ones(len(pairs), dtype=bool)
    n = len(outside_node)
    while True:
        deg = np.bincount(pairs[keep].ravel(), minlength=n)
        dead = outside_node & (deg == 1)
        drop = keep & fully_outside & (dead[pairs[:, 0]] | dead[pairs[:, 1]])
        if not drop.any():
            return keep
        keep &= ~drop


def _coarse_far_field(
    solid: LevelSet, lo: np.ndarray, hi: np.ndarray, a: float
) -> tuple[np.ndarray, float, np.ndarray]:
    """Nearest inside coarse sample for every coarse sample of a box covering [lo, hi] (mm).

    The coarse lattice is every ``k``-th sample of the solid's lattice, extended beyond the
    solid's box (outside there), so the inside mask is exact at its samples.
    """
    h = solid.voxel
    k = max(1, int(round(a * _COARSE_CELL_FRACTION / h)))
    while True:
        m_lo = np.maximum(0, np.ceil((solid.offset - np.floor(lo / h)) / k).astype(np.int64) + 1)
        n_in = -(-np.asarray(solid.shape) // k)
        top = solid.offset + (n_in - 1) * k
        m_hi = np.maximum(0, np.ceil((np.ceil(hi / h) - top) / k).astype(np.int64) + 1)
        shape = tuple(int(x) for x in m_lo + n_in + m_hi)
        if np.prod(np.asarray(shape, dtype=np.float64)) <= _COARSE_MAX_SAMPLES:
            break
        k *= 2
    check_grid_memory(shape, what="coarse far-field grid")
    inside = np.zeros(shape, dtype=bool)
    sub = solid.values[::k, ::k, ::k] < 0
    inside[
        m_lo[0] : m_lo[0] + sub.shape[0],
        m_lo[1] : m_lo[1] + sub.shape[1],
        m_lo[2] : m_lo[2] + sub.shape[2],
    ] = sub
    nearest = ndimage.distance_transform_edt(~inside, return_distances=False, return_indices=True)
    c_origin = (solid.offset - m_lo * k).astype(np.float64) * h
    return np.ascontiguousarray(nearest), k * h, c_origin


def _surface_chains(
    solid: LevelSet,
    p0: np.ndarray,
    p1: np.ndarray,
    radius: np.ndarray,
    piece_strut: np.ndarray,
    t0: np.ndarray,
    t1: np.ndarray,
    far: tuple[np.ndarray, float, np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """Segments (n, 2, 3) and radii of the outside pieces projected onto the surface and moved
    inwards by their strut radius."""
    h = solid.voxel
    s = piece_strut
    r = radius[s]
    seg_len = np.linalg.norm(p1[s] - p0[s], axis=1) * (t1 - t0)
    step = np.maximum(h, 0.5 * r)
    m = np.maximum(1, np.ceil(seg_len / step).astype(np.int64))  # intervals per piece
    start = np.concatenate([[0], np.cumsum(m + 1)[:-1]])
    piece = np.repeat(np.arange(len(s)), m + 1)
    q = np.arange(len(piece)) - start[piece]
    tt = t0[piece] + (t1 - t0)[piece] * q / m[piece]
    pts = p0[s][piece] + tt[:, None] * (p1[s] - p0[s])[piece]
    # node end points exactly (shared by several struts: identical projections)
    at1 = tt == 1.0
    pts[at1] = p1[s][piece[at1]]
    at0 = tt == 0.0
    pts[at0] = p0[s][piece[at0]]
    surf, moved = _closest_points(solid, pts, r[piece], far)
    # consecutive points of one piece are linked, except where the closest point jumps
    jump = np.linalg.norm(surf[1:] - surf[:-1], axis=1)
    steady = jump <= _JUMP_FACTOR * np.linalg.norm(pts[1:] - pts[:-1], axis=1) + 2 * h
    moved, piece, link = _route_inside(solid, surf, moved, piece, steady, r, far)
    # merge nearly straight runs into longer segments (fewer, cheaper capsules; same union
    # within a quarter voxel)
    segs = np.empty((int(link.sum()), 2, 3))
    first = np.empty(len(segs), dtype=np.int64)
    max_len = 2.0 * (r[piece] + solid.band)
    n = _simplify_chains(moved, link, 0.25 * h, max_len, segs, first)
    return segs[:n], r[piece[first[:n]]]


def _closest_points(
    solid: LevelSet, pts: np.ndarray, r: np.ndarray, far: tuple[np.ndarray, float, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Closest surface points (n, 3) mm of ``pts`` and the same moved inwards along the normal
    by ``r`` (n,) mm, or to the middle of the solid where it is thinner than ``2 r``."""
    nearest, hc, c_origin = far
    surf = np.empty_like(pts)
    normal = np.empty_like(pts)
    h, band = solid.voxel, solid.band
    _project(solid.values, solid.offset, h, band, pts, c_origin, hc, nearest, surf, normal)
    moved = np.empty_like(pts)
    _inset(solid.values, solid.offset, h, band, surf, normal, r, moved)
    return surf, moved


def _route_inside(solid, surf, moved, piece, steady, r, far):
    """Links (consecutive points of a piece) of a surface chain, refined where their chord
    leaves the solid: the inset closest point of the midpoint of their surface points is
    inserted, up to ``_ROUTE_DEPTH`` times.

    Around a concave fold (a notch seen from outside) the chord between two surface points
    cuts through the outside, and the intersection with the solid would cut the strut; the
    refined path follows the surface around the fold. A steady link is kept however its
    refinement ends; a link broken by a jump of the closest point is kept only when its whole
    refined path lies inside. Returns the points, their pieces and the link flags.
    """
    h = solid.voxel
    parent = np.arange(len(piece) - 1)
    for depth in range(_ROUTE_DEPTH + 1):
        same = piece[1:] == piece[:-1]
        inside = np.zeros(len(same), dtype=bool)
        _chords_inside(solid.values, solid.offset, h, solid.band, moved, same, inside)
        bad = np.nonzero(same & ~inside)[0]
        if len(bad) == 0 or depth == _ROUTE_DEPTH:
            break
        s_new, m_new = _closest_points(solid, 0.5 * (surf[bad] + surf[bad + 1]), r[piece[bad]], far)
        surf = np.insert(surf, bad + 1, s_new, axis=0)
        moved = np.insert(moved, bad + 1, m_new, axis=0)
        piece = np.insert(piece, bad + 1, piece[bad])
        parent = np.insert(parent, bad + 1, parent[bad])
    failed = np.bincount(parent[same & ~inside], minlength=len(steady)) > 0
    return moved, piece, same & (steady | ~failed)[parent]


@njit(cache=True, nogil=True)
def _inset(values, off, h, band, surf, normal, r, out):  # pragma: no cover - jitted
    """out = surf - min(r, t / 2) * normal, t the thickness of the solid along -normal (found
    by marching in half-voxel steps up to 2 r)."""
    for n in range(surf.shape[0]):
        x, y, z = surf[n, 0], surf[n, 1], surf[n, 2]
        gx, gy, gz = normal[n, 0], normal[n, 1], normal[n, 2]
        depth = r[n]
        step = 0.5 * h
        m = int(np.ceil(2.0 * r[n] / step))
        prev = 0.0
        was_inside = False
        for q in range(1, m + 1):
            s = q * step
            f = trilinear(values, off, h, band, x - s * gx, y - s * gy, z - s * gz)
            if f < 0:
                was_inside = True
            elif was_inside:
                # left the solid on the far side: the linear zero crossing gives the thickness
                depth = min(r[n], 0.5 * (s - step * f / (f - prev)))
                break
            prev = f
        out[n, 0] = x - depth * gx
        out[n, 1] = y - depth * gy
        out[n, 2] = z - depth * gz


@njit(cache=True, nogil=True)
def _chords_inside(values, off, h, band, pts, same, out):  # pragma: no cover - jitted
    """out[i] = the chord pts[i] -> pts[i + 1] is inside (f < 0) at half-voxel samples."""
    for i in range(same.shape[0]):
        if not same[i]:
            continue
        dx = pts[i + 1, 0] - pts[i, 0]
        dy = pts[i + 1, 1] - pts[i, 1]
        dz = pts[i + 1, 2] - pts[i, 2]
        n = int(np.ceil(np.sqrt(dx * dx + dy * dy + dz * dz) / (0.5 * h))) + 1
        ok = True
        for q in range(n + 1):
            t = q / n
            x, y, z = pts[i, 0] + t * dx, pts[i, 1] + t * dy, pts[i, 2] + t * dz
            if trilinear(values, off, h, band, x, y, z) >= 0:
                ok = False
                break
        out[i] = ok


@njit(cache=True, nogil=True)
def _simplify_chains(pts, link, tol, max_len, out, first):  # pragma: no cover - jitted
    """Greedy polyline simplification of the linked runs of ``pts``: a segment from point i
    grows while the points it skips stay within ``tol`` of it and it is at most ``max_len[i]``
    long. Writes segments to ``out`` (and their first point to ``first``); returns the count."""
    m = 0
    i = 0
    n = pts.shape[0]
    while i < n - 1:
        if not link[i]:
            i += 1
            continue
        j = i + 1
        while j + 1 < n and link[j]:
            c = j + 1
            dx, dy, dz = pts[c, 0] - pts[i, 0], pts[c, 1] - pts[i, 1], pts[c, 2] - pts[i, 2]
            dd = dx * dx + dy * dy + dz * dz
            if dd > max_len[i] * max_len[i]:
                break
            inv = 1.0 / dd if dd > 0 else 0.0
            straight = True
            for q in range(i + 1, c):
                px, py, pz = pts[q, 0] - pts[i, 0], pts[q, 1] - pts[i, 1], pts[q, 2] - pts[i, 2]
                t = min(1.0, max(0.0, (px * dx + py * dy + pz * dz) * inv))
                ex, ey, ez = px - t * dx, py - t * dy, pz - t * dz
                if ex * ex + ey * ey + ez * ez > tol * tol:
                    straight = False
                    break
            if not straight:
                break
            j = c
        for c in range(3):
            out[m, 0, c] = pts[i, c]
            out[m, 1, c] = pts[j, c]
        first[m] = i
        m += 1
        i = j
    return m


def _subdivide(segs: np.ndarray, radii: np.ndarray, max_len: np.ndarray) -> tuple:
    """Split long segments so that each capsule's box stays small (same union)."""
    length = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
    n = np.maximum(1, np.ceil(length / max_len).astype(np.int64))
    idx = np.repeat(np.arange(len(segs)), n)
    q = np.arange(len(idx)) - np.repeat(np.cumsum(n) - n, n)
    ta = (q / n[idx])[:, None]
    tb = ((q + 1) / n[idx])[:, None]
    d = segs[idx, 1] - segs[idx, 0]
    out = np.stack([segs[idx, 0] + ta * d, segs[idx, 0] + tb * d], axis=1)
    return out, radii[idx]


def strut_lattice(
    solid: LevelSet,
    cell: str,
    cell_size: float,
    strut_diameter: Diameter,
    frame: LatticeFrame | None = None,
    *,
    close_boundary: bool = True,
) -> LevelSet:
    """A periodic strut lattice filling ``solid``, confined to it, its boundary closed.

    Parameters
    ----------
    solid : the solid scaffold (mm, negative inside).
    cell : one of :data:`UNIT_CELLS` (see :func:`unit_cell_segments`).
    cell_size : edge of the cubic unit cell, mm (at least 4 voxels).
    strut_diameter : mm, a number or ``d(x, y, z)`` (world mm arrays -> mm), evaluated at each
        strut's midpoint; every value must be at least 2 voxels and below ``cell_size / 2``.
    frame : origin and orientation of the lattice (default: world axes through the origin).
    close_boundary : project the outside parts of the trimmed struts onto the surface (see the
        module docstring). When False the struts are only trimmed by the solid (cut ends on the
        surface, loose pieces possible at the boundary).

    Returns
    -------
    LevelSet
        The porous pattern on the solid's box (same band), inside the solid everywhere, pores
        enclosed by struts filled; the same inputs give bit-identical values. It is one
        connected piece up to fragments far below 0.5 % of its volume (the API's
        ``keep_largest_component`` removes them).

    Raises
    ------
    ParameterError
        Unknown cell; cell size not positive or under 4 voxels; a strut diameter not positive,
        not below half the cell size or under 2 voxels (the message names the voxel that would
        do); a bad frame; an empty solid.
    """
    h = solid.voxel
    _check_cell(cell)
    a = check_cell_size(cell_size, h)
    if not callable(strut_diameter):
        try:
            d = float(strut_diameter)
        except (TypeError, ValueError) as err:
            raise ParameterError(
                f"strut_diameter must be a number of mm or a function d(x, y, z), got "
                f"{strut_diameter!r}"
            ) from err
        _check_diameters(np.array([d]), a, h, None)
    origin, rot = frame_arrays(frame)
    if solid.is_empty:
        raise ParameterError("the solid scaffold is empty: nothing to fill with a lattice")

    cells = _touching_cells(solid, origin, rot, a)
    nodes_u, pairs = _tile(cell, cells)
    nodes = origin + (nodes_u * a) @ rot
    segs, radii = _network(solid, nodes, pairs, strut_diameter, a, close_boundary)
    if len(segs) == 0:
        raise ParameterError(
            "no strut of the lattice reaches into the solid scaffold: use a smaller cell_size",
            key="cell_size",
        )
    segs, radii = _subdivide(segs, radii, 2.0 * (radii + solid.band))
    net = capsules(segs, radii, like=solid)
    out = composite.intersection(net, solid)
    # where struts meet the surface struts, the samples can enclose pockets of a few voxels
    # (and struts thick enough to close a cell's windows enclose whole pores)
    fill_closed_pores(out.values, solid, 0.25 * h)
    return out


def _network(
    solid: LevelSet,
    nodes: np.ndarray,
    pairs: np.ndarray,
    diameter: Diameter,
    a: float,
    close_boundary: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Segments (n, 2, 3) mm and radii (n,) mm of the struts to rasterise: the inside pieces
    and the surface chains (or, without closure, the whole struts that enter the solid)."""
    h = solid.voxel
    p0, p1 = nodes[pairs[:, 0]], nodes[pairs[:, 1]]
    ps, t0, t1, inside = _split_struts(solid, p0, p1)
    has_inside = np.bincount(ps[inside], minlength=len(pairs)) > 0
    if not close_boundary:
        radius = _strut_radii(diameter, 0.5 * (p0 + p1)[has_inside], a, h)
        return np.stack([p0, p1], axis=1)[has_inside], radius
    f_nodes = trilinear_points(solid.values, solid.offset, h, solid.band, nodes)
    node_out = f_nodes >= 0
    keep = _prune_outside_dead_ends(pairs, node_out, ~has_inside)
    # only the struts in use are graded (and validated)
    radius = np.zeros(len(pairs))
    radius[keep] = _strut_radii(diameter, 0.5 * (p0 + p1)[keep], a, h)
    use = keep[ps]
    ins = use & inside
    d = (p1 - p0)[ps[ins]]
    segs = np.stack([p0[ps[ins]] + t0[ins, None] * d, p0[ps[ins]] + t1[ins, None] * d], axis=1)
    radii = radius[ps[ins]]
    out = use & ~inside
    if not out.any():
        return segs, radii
    lo = np.minimum(p0[ps[out]], p1[ps[out]]).min(axis=0)
    hi = np.maximum(p0[ps[out]], p1[ps[out]]).max(axis=0)
    far = _coarse_far_field(solid, lo, hi, a)
    s_segs, s_radii = _surface_chains(solid, p0, p1, radius, ps[out], t0[out], t1[out], far)
    return np.concatenate([segs, s_segs]), np.concatenate([radii, s_radii])


__all__ = ["UNIT_CELLS", "strut_lattice", "unit_cell_segments"]
