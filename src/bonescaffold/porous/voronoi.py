"""Voronoi tessellation scaffold (paper A.3.1): struts along the Voronoi edges of random and
surface seeds, closed at the boundary by struts along the traces of the cell walls.

Conventions
-----------
Millimetres; level sets negative inside; ``solid`` is the solid scaffold of one body. The
result is the confined porous pattern on the solid's box (struts ∩ solid), not yet reduced to
its largest component nor fused with the flanges (see :mod:`bonescaffold.porous.api`).

Method
------
1. **Geometry of the solid.** Surface points are the samples within one voxel of the zero
   level projected onto it along the gradient. Closest-point propagation from them gives the
   depth (distance to the surface) and the nearest surface point, hence its outward normal,
   of every sample inside or within the band, far beyond the solid's narrow band too.
2. **Seeds.** ``n_random`` uniform points in the solid's bounding box (``default_rng(seed)``)
   plus ``n_surface`` surface points drawn without replacement with probability ∝ 1 / local
   thickness, so thin regions get small cells (the paper's "density-based" mesh vertices).
   Local thickness = twice the largest depth met marching inward along the normal.
3. **Network.** :class:`scipy.spatial.Voronoi` of the seeds and their mirror images across the
   faces of the bounding box grown by a margin (every real cell bounded). Edges that cannot
   reach the solid shrunk by half a strut are dropped from the depth at their ends (1-Lipschitz
   bound), the rest are clipped to the shrunk solid; vertices within half a voxel are merged
   (edges shorter than that collapse), duplicates and loops removed, and interior vertices
   the merge left with two struts collapsed, so every interior vertex keeps >= 3 struts.
4. **Struts.** Exact capsules of radius ``d / 2`` along the clipped edges.
5. **Boundary closure.** The cut ends of the struts lie on the shrunk surface *and* on three
   cell walls, i.e. on the curves where the shrunk surface meets the walls. Those curves are
   struts too: with ``u`` = signed distance to the shrunk surface (normal ``n``) and ``w`` =
   distance to a wall of the sample's cell (normal ``m``, exact from the bisector plane of
   the nearest seed and a Voronoi neighbour), the distance to the curve to first order is
   ``sqrt((u² − 2cuw + w²) / (1 − c²))`` with ``c = n·m`` (distance to the line where the two
   tangent planes meet); the tube is where it is below ``d / 2``. Where the solid is thinner
   than a strut the same field leaves ribs along the walls across the whole thickness.
6. **Confine.** ``min(struts, tubes)`` ∩ solid; pores closed off by struts that almost touch
   (sub-voxel pockets the mesher would turn into inner shells) are filled.

The strut diameter may be a function of position (grading): radii are taken per edge at its
midpoint for the struts and per sample for the clipping depth and the tubes.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from dataclasses import dataclass, replace

import numba
import numpy as np
from numba import njit, prange
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import Voronoi, cKDTree

from ..errors import ParameterError
from ..kernel import fields
from ..kernel.levelset import DTYPE, LevelSet
from ..kernel.sampling import trilinear, trilinear_points
from .common import fill_closed_pores

Diameter = float | Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

#: strut diameter must span at least this many voxels
MIN_DIAMETER_VOXELS = 2.0
#: walls within acos(_C_MAX) of tangent to the surface are treated as that angle (keeps the
#: tube distance bounded: it is then at least sqrt(1 / (1 + _C_MAX)) = 0.745 x the distance
#: to the nearer of the two planes)
_C_MAX = 0.8
_TUBE_LOWER = 0.745
#: edge sampling step for clipping, in voxels
_STEP_VOXELS = 0.5
#: network vertices closer than this (voxels) are merged: below what the grid can show
_MERGE_VOXELS = 0.5


# -------------------------------------------------------------------------------------------
# validation
# -------------------------------------------------------------------------------------------
def _validate_counts(n_random: int, n_surface: int, seed: int) -> tuple[int, int, int]:
    for name, v in (("n_random", n_random), ("n_surface", n_surface), ("seed", seed)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise ParameterError(f"{name} must be an integer, got {v!r}")
    if n_random < 0 or n_surface < 0:
        raise ParameterError(
            f"seed counts must be >= 0, got n_random={n_random}, n_surface={n_surface}"
        )
    if n_random + n_surface == 0:
        raise ParameterError("a Voronoi scaffold needs seeds: n_random and n_surface are both 0")
    if seed < 0:
        raise ParameterError(f"seed must be >= 0, got {seed}")
    return int(n_random), int(n_surface), int(seed)


def _check_diameter_values(d: np.ndarray, voxel: float) -> None:
    """Raise for non-finite, non-positive or under-resolved diameters (mm)."""
    if d.size == 0:
        return
    if not np.all(np.isfinite(d)):
        raise ParameterError("strut diameter must be finite everywhere in the solid")
    dmin = float(d.min())
    if dmin <= 0:
        raise ParameterError(f"strut diameter must be positive, got {dmin:.4g} mm")
    if dmin < MIN_DIAMETER_VOXELS * voxel * (1 - 1e-9):
        raise ParameterError(
            f"strut diameter {dmin:.4g} mm is below {MIN_DIAMETER_VOXELS:g} voxels at voxel "
            f"{voxel:g} mm; use a voxel of at most {dmin / MIN_DIAMETER_VOXELS:.4g} mm"
        )


def _diameter_at(strut_diameter: Diameter, points: np.ndarray) -> np.ndarray:
    """Strut diameter (mm) at world points (n, 3)."""
    n = len(points)
    if callable(strut_diameter):
        p = np.asarray(points, dtype=np.float64)
        d = np.asarray(strut_diameter(p[:, 0], p[:, 1], p[:, 2]), dtype=np.float64)
        try:
            return np.broadcast_to(d, (n,)).copy()
        except ValueError:
            raise ParameterError(
                f"the strut diameter function must return one value per point, got shape "
                f"{d.shape} for {n} points"
            ) from None
    return np.full(n, float(strut_diameter))


def _validate_scalar_diameter(strut_diameter: Diameter, voxel: float) -> None:
    if callable(strut_diameter):
        return
    try:
        d = float(strut_diameter)
    except (TypeError, ValueError):
        raise ParameterError(
            f"strut diameter must be a number of mm or a function of (x, y, z), "
            f"got {strut_diameter!r}"
        ) from None
    _check_diameter_values(np.array([d]), voxel)


# -------------------------------------------------------------------------------------------
# geometry of the solid: surface points, depth, normals
# -------------------------------------------------------------------------------------------
@dataclass
class _Geometry:
    """What every step needs to know about the solid (all in mm, world frame)."""

    solid: LevelSet
    surface: np.ndarray  # (s, 3) points on the zero level
    normals: np.ndarray  # (s, 3) outward unit normals there
    cap: float  # depth known up to here; deeper samples are given ``cap``
    foot_grid: np.ndarray  # flat int32: nearest surface point of each sample, -1 unknown
    dist2_grid: np.ndarray  # flat float32: squared distance to it
    active: np.ndarray = None  # flat indices of the samples inside or within the band
    depth: np.ndarray = None  # (a,) distance to the surface at ``active``, positive inside
    foot: np.ndarray = None  # (a,) index of the nearest surface point, -1 beyond ``cap``
    depth_grid: np.ndarray = None  # depth on the whole box, -band beyond the outer band
    lo: np.ndarray = None  # bounding box of the inside samples
    hi: np.ndarray = None

    def points(self, flat: np.ndarray) -> np.ndarray:
        """World coordinates (n, 3) of samples given by flat index."""
        ijk = np.stack(np.unravel_index(flat, self.solid.shape), axis=1)
        return (ijk + self.solid.offset).astype(np.float64) * self.solid.voxel

    def distance_bound(self, pts: np.ndarray) -> np.ndarray:
        """Signed distance (negative inside) at world points where it is below the band, a
        lower bound of it elsewhere (the band, or the distance to the bounding box)."""
        s = self.solid
        sd = -trilinear_points(self.depth_grid, s.offset, s.voxel, -s.band, pts)
        to_box = np.linalg.norm(np.maximum(np.maximum(self.lo - pts, pts - self.hi), 0.0), axis=1)
        return np.where(to_box > 0, np.maximum(sd, to_box), sd)


def _surface_points(solid: LevelSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on the zero level, outward normals and the flat index of the sample each was
    projected from (the samples within one voxel of the surface)."""
    v, h = solid.values, solid.voxel
    thr = min(h, 0.5 * solid.band)
    core = v[1:-1, 1:-1, 1:-1]
    i, j, k = np.nonzero(np.abs(core) < thr)
    i, j, k = i + 1, j + 1, k + 1
    g = np.stack(
        [
            v[i + 1, j, k] - v[i - 1, j, k],
            v[i, j + 1, k] - v[i, j - 1, k],
            v[i, j, k + 1] - v[i, j, k - 1],
        ],
        axis=1,
    ).astype(np.float64)
    gn = np.linalg.norm(g, axis=1)
    ok = gn > 1e-6
    n = g[ok] / gn[ok, None]
    x = (np.stack([i[ok], j[ok], k[ok]], axis=1) + solid.offset).astype(np.float64) * h
    y = x - v[i[ok], j[ok], k[ok]].astype(np.float64)[:, None] * n
    flat = np.ravel_multi_index((i[ok], j[ok], k[ok]), v.shape).astype(np.int64)
    return y, n, flat


@njit(cache=True, nogil=True, parallel=True)
def _propagate_feet(
    phi, band, offset, h, surface, foot, dist2, front, cap, n_chunks_max
):  # pragma: no cover - jitted
    """Closest-point propagation, in place: from the samples in ``front`` outwards, every
    sample inside or within the band takes the closest of its 26 neighbours' feet (surface
    point indices) if that is closer than its own and than ``cap``. Updates are computed
    from the previous front's state and applied afterwards, so the result does not depend
    on the thread schedule.

    Each step gathers the front's neighbours in parallel chunks. Two threads may both take
    a neighbour the other is marking, so a candidate can appear twice: it then gets the same
    update twice (it is computed from the previous state), and the next front holds it twice
    (its neighbours are marked by the first copy). The set of candidates and every update,
    hence the result, are those of a serial gather. ``n_chunks_max``: chunks per step."""
    nx, ny, nz = phi.shape
    n = nx * ny * nz
    cap2 = cap * cap
    flat_phi = phi.ravel()
    mark = np.zeros(n, dtype=np.uint8)
    while front.shape[0] > 0:
        nf = front.shape[0]
        n_chunks = max(1, min(n_chunks_max, nf // 256))
        step = (nf + n_chunks - 1) // n_chunks
        gathered = np.empty(26 * nf, dtype=np.int64)
        counts = np.zeros(n_chunks, dtype=np.int64)
        for b in prange(n_chunks):
            base = 26 * b * step
            nc = 0
            for q in range(b * step, min(nf, (b + 1) * step)):
                c = front[q]
                i, rem = c // (ny * nz), c % (ny * nz)
                j, k = rem // nz, rem % nz
                for di in range(-1, 2):
                    ii = i + di
                    if ii < 0 or ii >= nx:
                        continue
                    for dj in range(-1, 2):
                        jj = j + dj
                        if jj < 0 or jj >= ny:
                            continue
                        for dk in range(-1, 2):
                            kk = k + dk
                            if kk < 0 or kk >= nz:
                                continue
                            m = (ii * ny + jj) * nz + kk
                            if mark[m] == 0 and flat_phi[m] < band:
                                mark[m] = 1
                                gathered[base + nc] = m
                                nc += 1
            counts[b] = nc
        starts = np.zeros(n_chunks + 1, dtype=np.int64)
        for b in range(n_chunks):
            starts[b + 1] = starts[b] + counts[b]
        nc = starts[n_chunks]
        cand = np.empty(nc, dtype=np.int64)
        for b in prange(n_chunks):
            base = 26 * b * step
            for q in range(counts[b]):
                cand[starts[b] + q] = gathered[base + q]
        new_foot = np.full(nc, -1, dtype=np.int32)
        new_d2 = np.empty(nc, dtype=np.float32)
        for q in prange(nc):
            c = cand[q]
            i, rem = c // (ny * nz), c % (ny * nz)
            j, k = rem // nz, rem % nz
            x0, x1, x2 = (offset[0] + i) * h, (offset[1] + j) * h, (offset[2] + k) * h
            best, bf = np.float64(dist2[c]), -1
            for di in range(-1, 2):
                ii = i + di
                if ii < 0 or ii >= nx:
                    continue
                for dj in range(-1, 2):
                    jj = j + dj
                    if jj < 0 or jj >= ny:
                        continue
                    for dk in range(-1, 2):
                        kk = k + dk
                        if kk < 0 or kk >= nz:
                            continue
                        f = foot[(ii * ny + jj) * nz + kk]
                        if f < 0:
                            continue
                        e0, e1, e2 = x0 - surface[f, 0], x1 - surface[f, 1], x2 - surface[f, 2]
                        dd = e0 * e0 + e1 * e1 + e2 * e2
                        if dd <= cap2 and (dd < best or (dd == best and bf >= 0 and f < bf)):
                            best, bf = dd, f
            new_foot[q] = bf
            new_d2[q] = best
        changed = np.zeros(nc, dtype=np.bool_)
        for q in prange(nc):
            c = cand[q]
            mark[c] = 0
            changed[q] = new_foot[q] >= 0 and new_foot[q] != foot[c]
        for q in prange(nc):  # copies of a candidate write the same values
            if changed[q]:
                foot[cand[q]] = new_foot[q]
                dist2[cand[q]] = new_d2[q]
        front = cand[changed]


def _cell_size(lo: np.ndarray, hi: np.ndarray, voxel: float, n_seeds: int) -> float:
    """Mean Voronoi cell size (mm) of ``n_seeds`` uniform in the bounding box [lo, hi]."""
    return float(np.prod(hi - lo + voxel) / max(n_seeds, 1)) ** (1.0 / 3.0)


def _geometry(solid: LevelSet, cap: float | Callable[[np.ndarray, np.ndarray], float]) -> _Geometry:
    """Surface points, and depth and feet of the samples up to ``cap`` mm deep (a number or
    a function of the solid's bounding box)."""
    bounds = solid.inside_bounds()
    if bounds is None:
        raise ParameterError("the solid scaffold is empty: nothing to make porous")
    if callable(cap):
        cap = cap(*bounds)
    surface, normals, seed_flat = _surface_points(solid)
    if len(surface) == 0:
        raise ParameterError("the solid scaffold has no resolved surface at this voxel size")
    n = solid.values.size
    foot = np.full(n, -1, dtype=np.int32)
    dist2 = np.full(n, np.inf, dtype=np.float32)
    foot[seed_flat] = np.arange(len(seed_flat), dtype=np.int32)
    x = (np.stack(np.unravel_index(seed_flat, solid.shape), axis=1) + solid.offset) * solid.voxel
    dist2[seed_flat] = ((x - surface) ** 2).sum(axis=1)
    geo = _Geometry(solid, surface, normals, float(cap), foot, dist2, lo=bounds[0], hi=bounds[1])
    _propagate(geo, seed_flat)
    return geo


def _propagate(geo: _Geometry, front: np.ndarray) -> None:
    s = geo.solid
    _propagate_feet(
        s.values,
        DTYPE(s.band),
        s.offset.astype(np.float64),
        s.voxel,
        geo.surface,
        geo.foot_grid,
        geo.dist2_grid,
        np.ascontiguousarray(front, dtype=np.int64),
        geo.cap,
        8 * numba.get_num_threads(),
    )
    v = s.values.ravel()
    active = np.flatnonzero(v < s.band)
    phi = v[active]
    foot = geo.foot_grid[active].astype(np.int64)
    dist = np.sqrt(geo.dist2_grid[active])
    dist[foot < 0] = geo.cap
    depth = np.where(phi < 0, dist, -dist)
    exact = np.abs(phi) < s.band - 1e-6 * s.voxel
    depth[exact] = -phi[exact]  # the band is exact: use it
    grid = np.full(v.size, -s.band, dtype=DTYPE)
    grid[active] = depth
    geo.active, geo.depth, geo.foot = active, depth, foot
    geo.depth_grid = grid.reshape(s.shape)


def _deepen(geo: _Geometry, cap: float) -> None:
    """Continue the propagation to ``cap`` mm (no-op if it is not deeper), in place."""
    if cap <= geo.cap:
        return
    limit = (geo.cap - 2.0 * geo.solid.voxel) ** 2
    front = np.flatnonzero((geo.foot_grid >= 0) & (geo.dist2_grid >= limit))
    geo.cap = float(cap)
    _propagate(geo, front)


@njit(cache=True, nogil=True, parallel=True)
def _march_thickness(grid, off, h, pts, normals, max_len, max_depth):  # pragma: no cover
    """Twice the largest depth met walking inward from each surface point along -normal
    (stops past the medial axis, out of the solid, or at ``max_depth``)."""
    n = pts.shape[0]
    out = np.empty(n)
    step = 0.5 * h
    n_steps = int(max_len / step) + 1
    for q in prange(n):
        best = 0.0
        for s in range(1, n_steps + 1):
            t = s * step
            d = trilinear(
                grid,
                off,
                h,
                -1.0,
                pts[q, 0] - t * normals[q, 0],
                pts[q, 1] - t * normals[q, 1],
                pts[q, 2] - t * normals[q, 2],
            )
            if d > best:
                best = d
                if best >= max_depth:
                    break
            elif d < best - h or d < 0.0:
                break  # past the medial axis or out of the solid
        out[q] = 2.0 * best
    return out


def _local_thickness(geo: _Geometry) -> np.ndarray:
    """Local thickness (mm) at the surface points, up to twice the depth ``geo`` knows."""
    s = geo.solid
    return _march_thickness(
        geo.depth_grid,
        s.offset.astype(np.float64),
        s.voxel,
        geo.surface,
        geo.normals,
        float(np.linalg.norm(geo.hi - geo.lo)),
        geo.cap - 2.0 * s.voxel,
    )


def local_thickness(solid: LevelSet) -> tuple[np.ndarray, np.ndarray]:
    """Surface points (s, 3) of the solid and their local thickness (s,), mm: the diameter
    of the largest inscribed ball met walking inward along the normal (what weights the
    surface seeds)."""
    geo = _geometry(solid, np.inf)
    return geo.surface, _local_thickness(geo)


# -------------------------------------------------------------------------------------------
# seeds
# -------------------------------------------------------------------------------------------
def _seed_geometry(solid: LevelSet, n_random: int, n_surface: int) -> _Geometry:
    """The geometry the seeds are drawn from: depth known to one mean cell size, so that
    local thickness is resolved up to two cells (thicker counts as thick)."""
    h, n = solid.voxel, n_random + n_surface
    return _geometry(solid, lambda lo, hi: _cell_size(lo, hi, h, n) + 2.0 * h)


def _seeds(
    geo: _Geometry, n_random: int, n_surface: int, seed: int, random_points=None
) -> np.ndarray:
    """Seeds from the geometry of :func:`_seed_geometry` (see :func:`voronoi_seeds`)."""
    rng = np.random.default_rng(seed)
    if random_points is None:
        random_pts = rng.uniform(geo.lo, geo.hi, size=(n_random, 3))
    else:
        random_pts = random_points
    if n_surface == 0:
        return random_pts
    pts, tau = geo.surface, _local_thickness(geo)
    if n_surface > len(pts):
        raise ParameterError(
            f"n_surface={n_surface} exceeds the {len(pts)} surface points resolved at voxel "
            f"{geo.solid.voxel:g} mm"
        )
    thick = 2.0 * _cell_size(geo.lo, geo.hi, geo.solid.voxel, n_random + n_surface)
    weight = 1.0 / np.clip(tau, 2.0 * geo.solid.voxel, thick)
    # Efraimidis–Spirakis: the n smallest Exp(1)/w are a weighted draw without replacement
    key = rng.exponential(size=len(pts)) / weight
    pick = np.sort(np.argpartition(key, n_surface - 1)[:n_surface])
    return np.concatenate([random_pts, pts[pick]])


def _random_points(points) -> np.ndarray | None:
    """Given random seeds, validated: (n, 3) finite mm, or None."""
    if points is None:
        return None
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise ParameterError("random_points must be an (n, 3) array of finite mm coordinates")
    return pts


@dataclass(frozen=True)
class SeededSolid:
    """The seeds of a Voronoi scaffold and the geometry of the solid they were drawn from
    (depth to one mean cell size), made once by :func:`seed_solid` for every strut diameter:
    a porosity or pore-size solve builds the struts several times, and the pore cells need
    the seeds too. The geometry is never changed; :func:`voronoi_struts` deepens a copy."""

    solid: LevelSet
    geometry: _Geometry
    seeds: np.ndarray  # (n_random + n_surface, 3) mm, random points first


def seed_solid(
    solid: LevelSet, n_random: int, n_surface: int, seed: int, random_points=None
) -> SeededSolid:
    """The seeds of :func:`voronoi_seeds` with the geometry they were drawn from."""
    pts = _random_points(random_points)
    if pts is not None:
        n_random = len(pts)
    n_random, n_surface, seed = _validate_counts(n_random, n_surface, seed)
    geo = _seed_geometry(solid, n_random, n_surface)
    seeds = _seeds(geo, n_random, n_surface, seed, pts)
    seeds.flags.writeable = False
    return SeededSolid(solid, geo, seeds)


def voronoi_seeds(
    solid: LevelSet, n_random: int, n_surface: int, seed: int, random_points=None
) -> np.ndarray:
    """Seed points of the Voronoi scaffold (paper A.3.1), deterministic in ``seed``.

    Parameters
    ----------
    solid : the solid scaffold (level set, mm, negative inside).
    n_random : points drawn uniformly in the bounding box of the solid (``default_rng(seed)``).
    n_surface : points on the solid's surface, drawn without replacement with probability
        ∝ 1 / local thickness (clipped to [two voxels, two mean cell sizes]), so thin regions
        get small cells.
    seed : random seed (>= 0).
    random_points : (n, 3) mm, instead of the ``n_random`` uniform points (a graded density,
        :mod:`bonescaffold.porous.cell_grading`); ``n_random`` is then their count.

    Returns
    -------
    (n_random + n_surface, 3) float64 world coordinates in mm, random points first.
    """
    return seed_solid(solid, n_random, n_surface, seed, random_points).seeds.copy()


# -------------------------------------------------------------------------------------------
# the Voronoi network
# -------------------------------------------------------------------------------------------
@dataclass
class VoronoiNetwork:
    """The cleaned strut network inside the solid shrunk by half a strut.

    Attributes
    ----------
    seeds : (n, 3) seed points (mm), without the mirror images.
    vertices : (m, 3) network vertices (mm).
    edges : (e, 2) vertex indices, each edge once, sorted rows.
    on_boundary : (m,) True for vertices where an edge was cut by the shrunk surface.
    radii : (e,) strut radius (mm) of each edge.
    """

    seeds: np.ndarray
    vertices: np.ndarray
    edges: np.ndarray
    on_boundary: np.ndarray
    radii: np.ndarray

    @property
    def segments(self) -> np.ndarray:
        """(e, 2, 3) end points of the struts, mm."""
        return self.vertices[self.edges]

    def degree(self) -> np.ndarray:
        """(m,) number of struts at each vertex."""
        return np.bincount(self.edges.ravel(), minlength=len(self.vertices))

    def dangling(self) -> int:
        """Interior vertices with fewer than three struts (a clean network has none)."""
        deg = self.degree()
        return int(np.count_nonzero((deg > 0) & (deg < 3) & ~self.on_boundary))


def _mirrored(seeds: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Seeds plus their reflections across the six faces of the box [lo, hi] (the seeds
    within three mean cell sizes of the face: the images that shape the cells near it), so
    every cell of a real seed is bounded and those near the box end on its faces."""
    cell = (np.prod(hi - lo) / len(seeds)) ** (1.0 / 3.0)
    out = [seeds]
    for a in range(3):
        for plane in (lo[a], hi[a]):
            m = seeds[np.abs(seeds[:, a] - plane) < 3.0 * cell].copy()
            m[:, a] = 2.0 * plane - m[:, a]
            out.append(m)
    return np.concatenate(out)


def _ridge_edges(vor: Voronoi, n_real: int) -> np.ndarray:
    """Unique finite Voronoi edges (vertex pairs) of the ridges touching a real seed."""
    rp = vor.ridge_points
    keep = np.flatnonzero((rp < n_real).any(axis=1))
    rv = [vor.ridge_vertices[r] for r in keep]
    lens = np.fromiter((len(r) for r in rv), dtype=np.int64, count=len(rv))
    flat = np.fromiter(itertools.chain.from_iterable(rv), dtype=np.int64, count=int(lens.sum()))
    start = np.repeat(np.cumsum(lens) - lens, lens)
    pos = np.arange(len(flat)) - start
    nxt = start + (pos + 1) % np.repeat(lens, lens)
    e = np.stack([flat, flat[nxt]], axis=1)
    e = e[(e >= 0).all(axis=1)]
    e.sort(axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)


def _seed_adjacency(vor: Voronoi, n_all: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR (indptr, indices) of the Voronoi neighbours of every seed."""
    rp = vor.ridge_points
    a = np.concatenate([rp[:, 0], rp[:, 1]])
    b = np.concatenate([rp[:, 1], rp[:, 0]])
    order = np.lexsort((b, a))
    a, b = a[order], b[order]
    indptr = np.zeros(n_all + 1, dtype=np.int64)
    np.cumsum(np.bincount(a, minlength=n_all), out=indptr[1:])
    return indptr, b.astype(np.int64)


def _clip(
    geo: _Geometry, verts: np.ndarray, edges: np.ndarray, diameter: Diameter
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pieces of the edges inside the shrunk solid {depth >= d/2}.

    Returns (points (p, 3), pieces (q, 2) indices into points, is_cut (p,) bool) where the
    first ``len(verts)`` points are the Voronoi vertices themselves.
    """
    h = geo.solid.voxel
    a, b = verts[edges[:, 0]], verts[edges[:, 1]]
    length = np.linalg.norm(b - a, axis=1)
    ns = np.maximum(2, np.ceil(length / (_STEP_VOXELS * h)).astype(np.int64) + 1)
    eid = np.repeat(np.arange(len(edges)), ns)
    first = np.cumsum(ns) - ns
    t = (np.arange(len(eid)) - first[eid]) / (ns[eid] - 1)
    p = a[eid] + t[:, None] * (b - a)[eid]
    g = trilinear_points(geo.depth_grid, geo.solid.offset, h, -geo.solid.band, p)
    g -= 0.5 * _diameter_at(diameter, p)  # g >= 0: inside the shrunk solid
    inside = g >= 0
    is_first = np.zeros(len(eid), dtype=bool)
    is_first[first] = True
    is_last = np.zeros(len(eid), dtype=bool)
    is_last[first + ns - 1] = True
    prev_in = np.concatenate([[False], inside[:-1]]) & ~is_first
    next_in = np.concatenate([inside[1:], [False]]) & ~is_last
    starts = np.flatnonzero(inside & ~prev_in)
    ends = np.flatnonzero(inside & ~next_in)

    def crossing(s: np.ndarray, o: np.ndarray) -> np.ndarray:
        # sample s inside, its neighbour o outside: linear root of g between them
        w = g[s] / (g[s] - g[o])
        return p[s] + w[:, None] * (p[o] - p[s])

    nv = len(verts)
    cut_start = ~is_first[starts]
    cut_end = ~is_last[ends]
    pts_s = crossing(starts[cut_start], starts[cut_start] - 1)
    pts_e = crossing(ends[cut_end], ends[cut_end] + 1)
    i_s = np.where(is_first[starts], edges[eid[starts], 0], -1)
    i_e = np.where(is_last[ends], edges[eid[ends], 1], -1)
    i_s[cut_start] = nv + np.arange(len(pts_s))
    i_e[cut_end] = nv + len(pts_s) + np.arange(len(pts_e))
    points = np.concatenate([verts, pts_s, pts_e])
    is_cut = np.zeros(len(points), dtype=bool)
    is_cut[nv:] = True
    return points, np.stack([i_s, i_e], axis=1), is_cut


def _merge(
    points: np.ndarray, pieces: np.ndarray, is_cut: np.ndarray, tol: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (a cluster with cut points sits at their mean; two
    cut points are never merged with each other directly), collapse the edges that become
    loops, drop duplicates and unused vertices."""
    used = np.unique(pieces)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    pts, cut, e = points[used], is_cut[used], remap[pieces]
    for _ in range(4):
        pairs = cKDTree(pts).query_pairs(tol, output_type="ndarray")
        # two cut points stay apart: merging them would fold the struts to them into one
        pairs = pairs[~(cut[pairs[:, 0]] & cut[pairs[:, 1]])]
        if len(pairs) == 0:
            break
        graph = coo_matrix(
            (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts))
        )
        _, lab = connected_components(graph, directed=False)
        n_lab = lab.max() + 1
        # position: mean of the cut members if any, else of all members
        wgt = np.where(cut, 1.0, 0.0)
        has_cut = np.bincount(lab, weights=wgt, minlength=n_lab) > 0
        wgt = np.where(has_cut[lab], wgt, 1.0)
        den = np.bincount(lab, weights=wgt, minlength=n_lab)
        pts = np.stack(
            [np.bincount(lab, weights=wgt * pts[:, a], minlength=n_lab) / den for a in range(3)],
            axis=1,
        )
        cut = has_cut
        e = lab[e]
    e.sort(axis=1)
    e = np.unique(e[e[:, 0] != e[:, 1]], axis=0)
    e = _dissolve_kinks(pts, e, cut)
    used = np.unique(e)
    remap = np.full(len(pts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return pts[used], remap[e], cut[used]


def _dissolve_kinks(pts: np.ndarray, e: np.ndarray, cut: np.ndarray) -> np.ndarray:
    """Collapse interior vertices left with two struts by the merge (two of their neighbours
    merged) into their nearer neighbour, and drop interior dead ends, until every interior
    vertex has at least three struts. Lowest index first: deterministic."""
    deg = np.bincount(e.ravel(), minlength=len(pts))
    bad = np.flatnonzero((deg > 0) & (deg < 3) & ~cut)
    if len(bad) == 0:
        return e
    both = np.concatenate([e, e[:, ::-1]])
    both = both[np.lexsort((both[:, 1], both[:, 0]))]
    ptr = np.searchsorted(both[:, 0], np.arange(len(pts) + 1))
    nbr: dict[int, set[int]] = {}  # edited adjacency; the others are still as in ``e``

    def adj(v: int) -> set[int]:
        if v not in nbr:
            nbr[v] = set(both[ptr[v] : ptr[v + 1], 1].tolist())
        return nbr[v]

    todo = [int(v) for v in bad]
    heapq.heapify(todo)
    while todo:
        v = heapq.heappop(todo)
        ns = adj(v)
        if not 0 < len(ns) < 3 or cut[v]:
            continue
        ns = sorted(ns)
        for n in ns:
            adj(n).discard(v)
        if len(ns) == 2:  # the shorter strut collapses, the other follows
            d = np.linalg.norm(pts[ns] - pts[v], axis=1)
            keep, other = (ns[0], ns[1]) if d[0] <= d[1] else (ns[1], ns[0])
            adj(keep).add(other)
            adj(other).add(keep)
        nbr[v] = set()
        for n in ns:
            if 0 < len(adj(n)) < 3 and not cut[n]:
                heapq.heappush(todo, n)
    edited = np.zeros(len(pts), dtype=bool)
    edited[list(nbr)] = True
    kept = e[~(edited[e[:, 0]] | edited[e[:, 1]])]
    new = [(a, b) for a, ns in nbr.items() for b in ns if a < b or not edited[b]]
    new = np.array(sorted({(min(a, b), max(a, b)) for a, b in new}), dtype=np.int64)
    return np.unique(np.concatenate([kept, new.reshape(-1, 2)]), axis=0)


def _margin(solid: LevelSet, r_max: float) -> float:
    """Mirror planes this far outside the bounding box: no wall there can make a tube."""
    return 2.0 * r_max + 2.0 * solid.band + solid.voxel


@dataclass
class _Diagram:
    seeds_all: np.ndarray  # real seeds then mirrors
    n_real: int
    indptr: np.ndarray
    indices: np.ndarray
    network: VoronoiNetwork


def _diagram(
    geo: _Geometry, seeds: np.ndarray, diameter: Diameter, d_min: float, d_max: float
) -> _Diagram:
    m = _margin(geo.solid, 0.5 * d_max)
    all_seeds = _mirrored(seeds, geo.lo - m, geo.hi + m)
    vor = Voronoi(all_seeds)
    edges = _ridge_edges(vor, len(seeds))
    verts = vor.vertices
    # early filter (paper: keep the cells meeting the geometry): along an edge of length L the
    # signed distance is at least (sd_a + sd_b - L) / 2 (1-Lipschitz), so with lower bounds at
    # the ends an edge above -d_min / 2 cannot reach the shrunk solid
    used = np.unique(edges)
    sd = np.full(len(verts), np.inf)
    sd[used] = geo.distance_bound(verts[used])
    length = np.linalg.norm(verts[edges[:, 0]] - verts[edges[:, 1]], axis=1)
    bound = 0.5 * (sd[edges[:, 0]] + sd[edges[:, 1]] - length)
    edges = edges[bound < -0.5 * d_min + geo.solid.voxel]
    indptr, indices = _seed_adjacency(vor, len(all_seeds))
    if len(edges):
        points, pieces, is_cut = _clip(geo, verts, edges, diameter)
        vtx, e, cut = _merge(points, pieces, is_cut, _MERGE_VOXELS * geo.solid.voxel)
    else:
        vtx, e, cut = np.zeros((0, 3)), np.zeros((0, 2), dtype=np.int64), np.zeros(0, bool)
    radii = 0.5 * _diameter_at(diameter, 0.5 * (vtx[e[:, 0]] + vtx[e[:, 1]])) if len(e) else []
    net = VoronoiNetwork(seeds, vtx, e, cut, np.asarray(radii, dtype=np.float64))
    return _Diagram(all_seeds, len(seeds), indptr, indices, net)


# -------------------------------------------------------------------------------------------
# boundary closure: tubes along the traces of the cell walls on the shrunk surface
# -------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _nearest_seed(x0, x1, x2, s, seeds, indptr, indices):  # pragma: no cover - jitted
    """Greedy walk on the Delaunay graph from seed ``s``: ends at the nearest seed of x."""
    e0, e1, e2 = x0 - seeds[s, 0], x1 - seeds[s, 1], x2 - seeds[s, 2]
    ds = e0 * e0 + e1 * e1 + e2 * e2
    while True:
        nxt = -1
        for p in range(indptr[s], indptr[s + 1]):
            t = indices[p]
            e0, e1, e2 = x0 - seeds[t, 0], x1 - seeds[t, 1], x2 - seeds[t, 2]
            dt = e0 * e0 + e1 * e1 + e2 * e2
            if dt < ds:
                ds, nxt = dt, t
        if nxt < 0:
            return s
        s = nxt


@njit(cache=True, nogil=True)
def _tube_value(x0, x1, x2, s, u, r, n0, n1, n2, seeds, indptr, indices, c2max, band):
    """First-order distance to the traces of the walls of cell ``s`` on the shrunk surface
    (``u`` = signed distance to it, ``n`` its normal) minus the strut radius ``r``."""
    a0, a1, a2 = x0 - seeds[s, 0], x1 - seeds[s, 1], x2 - seeds[s, 2]
    d1 = a0 * a0 + a1 * a1 + a2 * a2
    best = band
    for p in range(indptr[s], indptr[s + 1]):
        t = indices[p]
        m0, m1, m2 = seeds[s, 0] - seeds[t, 0], seeds[s, 1] - seeds[t, 1], seeds[s, 2] - seeds[t, 2]
        ln = np.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
        b0, b1, b2 = x0 - seeds[t, 0], x1 - seeds[t, 1], x2 - seeds[t, 2]
        w = (b0 * b0 + b1 * b1 + b2 * b2 - d1) / (2.0 * ln)  # distance to the bisector plane
        if w * _TUBE_LOWER > r + band:
            continue  # its tube is farther than the band (tube distance >= 0.745 w)
        c = (n0 * m0 + n1 * m1 + n2 * m2) / ln
        c2 = min(c * c, c2max)
        c = np.sign(c) * np.sqrt(c2)
        dd = (u * u - 2.0 * c * u * w + w * w) / (1.0 - c2)
        f = np.sqrt(max(dd, 0.0)) - r
        if f < best:
            best = f
    return best


@njit(cache=True, nogil=True, parallel=True)
def _trace_tubes(
    flat, shape, offset, h, depth, normal, radius, seeds, indptr, indices, c_max, band
):  # pragma: no cover - jitted
    """Tube values at the samples ``flat`` (sorted flat indices): chunks of consecutive
    samples walk to their nearest seed from the previous sample's (exact, and cheap since
    neighbours share cells)."""
    n = flat.shape[0]
    out = np.empty(n, dtype=np.float32)
    ny, nz = shape[1], shape[2]
    chunk = 2048
    n_chunks = (n + chunk - 1) // chunk
    graded = radius.shape[0] > 1
    for ch in prange(n_chunks):
        s = 0
        for q in range(ch * chunk, min(n, (ch + 1) * chunk)):
            c = flat[q]
            i, rem = c // (ny * nz), c % (ny * nz)
            x0 = (offset[0] + i) * h
            x1 = (offset[1] + rem // nz) * h
            x2 = (offset[2] + rem % nz) * h
            s = _nearest_seed(x0, x1, x2, s, seeds, indptr, indices)
            r = radius[q] if graded else radius[0]
            f = _tube_value(
                x0,
                x1,
                x2,
                s,
                r - depth[q],
                r,
                normal[q, 0],
                normal[q, 1],
                normal[q, 2],
                seeds,
                indptr,
                indices,
                c_max * c_max,
                band,
            )
            out[q] = min(f, band)
    return out


def _tube_reach(solid: LevelSet, d_max: float) -> float:
    """Deepest (mm) a tube's band can go: its centre is d/2 deep and the tube distance is at
    least 0.745 x the depth offset from there."""
    r = 0.5 * d_max
    return r + (r + solid.band) / _TUBE_LOWER


def _tube_field(geo: _Geometry, dia: _Diagram, diameter: Diameter, d_max: float) -> np.ndarray:
    """Tube values (float32) on the active samples near the shrunk surface (+band elsewhere)."""
    s = geo.solid
    sel = np.flatnonzero(geo.depth <= _tube_reach(s, d_max))
    flat = geo.active[sel]
    if callable(diameter):
        radius = 0.5 * _diameter_at(diameter, geo.points(flat))
    else:
        radius = np.array([0.5 * float(diameter)])
    vals = _trace_tubes(
        flat,
        np.array(s.shape, dtype=np.int64),
        s.offset.astype(np.float64),
        s.voxel,
        geo.depth[sel].astype(np.float64),
        geo.normals[geo.foot[sel]],
        radius,
        dia.seeds_all,
        dia.indptr,
        dia.indices,
        _C_MAX,
        float(s.band),
    )
    out = np.full(len(geo.active), s.band, dtype=DTYPE)
    out[sel] = vals
    return out


# -------------------------------------------------------------------------------------------
# public builders
# -------------------------------------------------------------------------------------------
def _prepare(
    solid: LevelSet,
    n_random: int,
    n_surface: int,
    seed: int,
    strut_diameter: Diameter,
    random_points=None,
    seeded: SeededSolid | None = None,
) -> tuple[_Geometry, np.ndarray, float, float]:
    if seeded is None:
        seeded = seed_solid(solid, n_random, n_surface, seed, random_points)
    elif seeded.solid is not solid:
        raise ValueError("seeded was made for another solid")
    _validate_scalar_diameter(strut_diameter, solid.voxel)
    if callable(strut_diameter):
        ijk = np.argwhere(solid.values < 0)
        d = _diameter_at(strut_diameter, (ijk + solid.offset).astype(np.float64) * solid.voxel)
    else:
        d = np.array([float(strut_diameter)])
    _check_diameter_values(d, solid.voxel)
    d_min, d_max = float(d.min()), float(d.max())
    # the propagation continues in place: on a copy of the seeds' geometry, so that every
    # diameter starts from the same state (and gives what a fresh preparation would)
    base = seeded.geometry
    geo = replace(base, foot_grid=base.foot_grid.copy(), dist2_grid=base.dist2_grid.copy())
    _deepen(geo, _tube_reach(solid, d_max) + 2.0 * solid.voxel)
    return geo, np.array(seeded.seeds), d_min, d_max


def voronoi_network(
    solid: LevelSet, n_random: int, n_surface: int, seed: int, strut_diameter: Diameter
) -> VoronoiNetwork:
    """The cleaned Voronoi strut network (see :class:`VoronoiNetwork`), for inspection."""
    geo, seeds, d_min, d_max = _prepare(solid, n_random, n_surface, seed, strut_diameter)
    return _diagram(geo, seeds, strut_diameter, d_min, d_max).network


def voronoi_struts(
    solid: LevelSet,
    n_random: int,
    n_surface: int,
    seed: int,
    strut_diameter: Diameter,
    *,
    close_boundary: bool = True,
    random_points=None,
    seeded: SeededSolid | None = None,
) -> LevelSet:
    """Voronoi tessellation scaffold confined to ``solid`` (paper A.3.1, see module docstring).

    Parameters
    ----------
    solid : the solid scaffold (mm, negative inside).
    n_random, n_surface, seed : seeds, see :func:`voronoi_seeds`.
    strut_diameter : mm, a number or a function ``d(x, y, z)`` of world position (broadcast
        arrays in mm → mm) for graded struts; at least two voxels everywhere in the solid.
    close_boundary : add the struts along the traces of the cell walls on the surface (the
        boundary net the cut struts end on); without it the cut struts end loose.
    random_points : the random seeds themselves instead of ``n_random`` uniform ones (see
        :func:`voronoi_seeds`).
    seeded : :func:`seed_solid` of this solid with these seed arguments, made once for
        several diameters (the seed arguments are then not read again); the result is the
        same as without it.

    Returns
    -------
    LevelSet on the solid's box and band: struts ∩ solid, negative inside. Deterministic.

    Raises
    ------
    ParameterError
        Negative or all-zero seed counts, a non-positive or under-resolved diameter, an
        empty solid, or no strut inside the solid.
    """
    geo, seeds, d_min, d_max = _prepare(
        solid, n_random, n_surface, seed, strut_diameter, random_points, seeded
    )
    dia = _diagram(geo, seeds, strut_diameter, d_min, d_max)
    net = dia.network
    if len(net.edges):
        out = fields.capsules(net.segments, net.radii, like=solid)
    else:
        out = LevelSet.empty(solid.offset, solid.shape, solid.voxel, solid.band)
    if close_boundary:
        flat = out.values.reshape(-1)
        tubes = _tube_field(geo, dia, strut_diameter, d_max)
        flat[geo.active] = np.minimum(flat[geo.active], tubes)
    np.maximum(out.values, solid.values, out=out.values)
    # where struts almost touch they leave sub-voxel pockets the mesher would turn into shells
    fill_closed_pores(out.values, solid, 1e-3 * solid.voxel)
    if out.is_empty:
        raise ParameterError(
            f"no Voronoi strut fits in the solid: {len(seeds)} seeds, strut diameter "
            f"{d_min:.3g} mm; use more seeds or thinner struts"
        )
    return out


__all__ = [
    "SeededSolid",
    "VoronoiNetwork",
    "local_thickness",
    "seed_solid",
    "voronoi_network",
    "voronoi_seeds",
    "voronoi_struts",
]
