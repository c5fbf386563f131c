"""Fixation flanges (paper A.2.3): plates on the bone and scaffold surface, fused, kept solid.

Per flange the user places a line segment loosely near the surface. The module

1. projects it onto the support surface (bone ∪ solid scaffold) along the surface normal
   (closest-point projection onto the zero crossings of the lattice edges, coarse to fine);
2. builds a plate of ``thickness`` lying on that surface (``0 ≤ f_support ≤ thickness``) within
   ``width(s)/2`` of the projected line, ``width(s) = width · B(s)`` from a cubic Bézier profile;
3. drills ``screw_holes`` holes of ``screw_diameter`` along the local surface normal;
4. trims the plate by the scaffold's shadow, so the flange can travel in with its body;
5. exports the solid region (plate + a ``root`` into the scaffold, bounded by an oriented box
   — the paper's flange split plane with its travel, rotations and scale) that the porous step
   keeps solid.

Everything is computed in the flange's own box (its footprint plus the thickness and band),
so a flange costs the same on a femur as on a finger bone and an edit does not touch the rest
of the scaffold. The support only needs the right sign: the height above it is measured as the
distance to its nearest surface point, exactly where the plate needs it.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.spatial import cKDTree

from ..errors import ParameterError
from ..kernel import composite, fields
from ..kernel.levelset import LevelSet, index_box, resize
from ..kernel.volume_to_mesh import surface_points
from .approach import Shadow, covers_box
from .frame import check_coords, rotate

#: how far (mm) a loosely placed line may lie from the surface
MAX_PLACEMENT_DISTANCE = 25.0
#: spacing (mm) of the coarse search grid when projecting a line
COARSE_MM = 1.0
#: length (mm) of the capsules that make up a plate's footprint
TUBE_STEP_MM = 1.0
#: the plate's heights are bounded from exact ones on every COARSE_STEP-th sample
COARSE_STEP = 4


class FlangeParams(BaseModel):
    """One fixation flange."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    line: tuple[tuple[float, float, float], tuple[float, float, float]]
    width: float = Field(8.0, gt=0, le=100, description="mm")
    thickness: float = Field(1.5, gt=0, le=20, description="mm")
    profile: tuple[float, float, float, float] = Field(
        (1.0, 1.0, 1.0, 1.0), description="Bézier control values of width along the line"
    )
    screw_holes: int = Field(0, ge=0, le=20)
    screw_diameter: float = Field(2.5, gt=0, le=20, description="mm")
    root: float = Field(2.0, ge=0, le=30, description="solid depth into the scaffold, mm")
    split_travel: float = Field(
        0.0, ge=-500, le=500, description="shift of the solid region along the line, mm"
    )
    split_rot_x: float = Field(0.0, ge=-90, le=90, description="deg about the line")
    split_rot_y: float = Field(0.0, ge=-90, le=90, description="deg about the across axis")
    split_scale: float = Field(1.0, gt=0, le=5)
    body: str = Field("a", pattern="^[ab]$")

    @field_validator("line")
    @classmethod
    def _line(cls, v):
        check_coords(v, "flange line end points")
        a, b = np.asarray(v[0], float), np.asarray(v[1], float)
        if np.linalg.norm(b - a) < 1e-6:
            raise ValueError(
                f"flange line end points must differ (both are {list(v[0])}): give the two "
                "ends of the line the flange lies along (mm)"
            )
        return v

    @field_validator("profile")
    @classmethod
    def _profile(cls, v):
        if not all(np.isfinite(x) and 0 < x <= 3 for x in v):
            raise ValueError("flange profile values must be in (0, 3]")
        return v

    def width_at(self, s: np.ndarray) -> np.ndarray:
        """Width (mm) at line parameters ``s`` in [0, 1] (cubic Bernstein polynomial)."""
        c = self.profile
        s = np.asarray(s, dtype=np.float64)
        b = (
            c[0] * (1 - s) ** 3
            + 3 * c[1] * s * (1 - s) ** 2
            + 3 * c[2] * s**2 * (1 - s)
            + c[3] * s**3
        )
        return self.width * b


@dataclass
class Flange:
    plate: LevelSet  # the flange plate (holes drilled), mm, negative inside
    solid_region: LevelSet  # plate ∪ root: kept solid by the porous step
    projected: np.ndarray  # (n, 3) the projected line on the surface, world mm
    normals: np.ndarray  # (n, 3) outward surface normals along it
    holes: np.ndarray  # (k, 2, 3) screw-hole axes (from below the surface to above the plate)
    reads: _Reads | None = None  # what it was built from, to tell when a rebuild would repeat it
    #: the flange before it was cut clear of another body's path (what the next edit's
    #: rebuild compares with), or None when it was not cut
    uncut: Flange | None = None

    def __getstate__(self):
        # (the reads hold weak references; a flange loaded from disk is simply rebuilt)
        return {**self.__dict__, "reads": None}


@dataclass
class _Reads:
    """Everything :func:`build_flange` read past the projected line: equal reads give an equal
    flange (the same arithmetic on the same numbers)."""

    params: FlangeParams
    support: LevelSet  # the support on the plate's box + pad (the plate layer's input)
    solid_plate: np.ndarray  # the body on the plate's box (the touch test)
    solid_region: np.ndarray  # the body on the solid region's box
    shadow: tuple  # (weak references to the shadow grid and the bone, direction) or None
    swept: LevelSet | None = None  # the shadow swept around the plate (past the ROI's grid)

    def same_shadow(self, shadow) -> bool:
        now = _shadow_id(shadow)
        if self.shadow is None or now is None:
            return self.shadow is None and now is None
        (g0, b0, d0), (g1, b1, d1) = self.shadow, now
        return g0() is g1() and b0() is b1() and np.array_equal(d0, d1)


def _shadow_id(shadow) -> tuple | None:
    if shadow is None:
        return None
    if isinstance(shadow, Shadow):
        return weakref.ref(shadow.grid), weakref.ref(shadow.bone), np.asarray(shadow.direction)
    return weakref.ref(shadow), weakref.ref(shadow), np.zeros(3)


@dataclass(frozen=True)
class Support:
    """The surface flanges lie on: bone ∪ scaffold bodies, evaluated lazily where asked.

    Only its sign and zero level are used (the plate's height above it is measured exactly
    where needed, :func:`plate_layer`), so the union is never formed on the whole bone box:
    a flange reads the small boxes it works in.
    """

    parts: tuple[LevelSet, ...]

    @property
    def voxel(self) -> float:
        return self.parts[0].voxel

    @property
    def band(self) -> float:
        return min(p.band for p in self.parts)

    def sample(self, points: np.ndarray) -> np.ndarray:
        """min over the parts of their trilinear samples at world points (n, 3), mm."""
        out = self.parts[0].sample(points)
        for p in self.parts[1:]:
            np.minimum(out, p.sample(points), out=out)
        return np.minimum(out, self.band)

    def box(self, offset: np.ndarray, shape: tuple[int, int, int]) -> LevelSet:
        """The union on one index box (background +band where no part reaches)."""
        return composite.union_all(list(self.parts), box=(offset, shape))


def support_surface(bone: LevelSet, *solids: LevelSet) -> Support:
    """bone ∪ solids: the support of the flanges (see :class:`Support`)."""
    return Support((bone, *solids))


def _normals(ls: LevelSet | Support, pts: np.ndarray) -> np.ndarray:
    h = ls.voxel
    g = np.stack(
        [(ls.sample(pts + h * e) - ls.sample(pts - h * e)) / (2 * h) for e in np.eye(3)], axis=1
    )
    n = np.linalg.norm(g, axis=1, keepdims=True)
    return g / np.maximum(n, 1e-12)


def _coarse_grid(support: Support, lo_mm: np.ndarray, hi_mm: np.ndarray) -> LevelSet:
    """``support`` on a lattice of about COARSE_MM over [lo, hi]: every k-th lattice sample of
    its parts (the coarse lattice is a sub-lattice, so no interpolation is needed)."""
    k = max(1, int(round(COARSE_MM / support.voxel)))
    hc = k * support.voxel
    lo = np.floor(lo_mm / hc).astype(np.int64)
    hi = np.ceil(hi_mm / hc).astype(np.int64)
    shape = tuple(int(x) for x in hi - lo + 1)
    band = np.float32(support.band)
    vals = np.full(shape, band, dtype=np.float32)
    for part in support.parts:
        # coarse indices c with fine index k·c inside the part's grid
        c0 = np.maximum(lo, -(-part.offset // k))
        c1 = np.minimum(hi + 1, (part.offset + np.asarray(part.shape) - 1) // k + 1)
        if np.any(c1 <= c0):
            continue
        src = tuple(
            slice(int(k * a - o), int(k * (b - 1) - o) + 1, k)
            for a, b, o in zip(c0, c1, part.offset, strict=True)
        )
        dst = tuple(slice(int(a - l), int(b - l)) for a, b, l in zip(c0, c1, lo, strict=True))
        np.minimum(vals[dst], part.values[src], out=vals[dst])
    np.minimum(vals, band, out=vals)
    return LevelSet(vals, lo, hc, support.band)


def _nearest_surface_points(ls: LevelSet, pts: np.ndarray, what: str) -> tuple:
    sites = surface_points(ls)
    if len(sites) == 0:
        raise ParameterError(
            f"{what} misses the bone: no bone or scaffold within {MAX_PLACEMENT_DISTANCE:.0f} mm"
        )
    dist, idx = cKDTree(sites).query(pts)
    return sites[idx], dist


def project_line(support: Support, line, n_samples: int | None = None) -> np.ndarray:
    """Project a line segment onto the zero level of ``support`` (closest points, mm).

    Closest points are found coarse to fine: the nearest zero crossing of a ~1 mm resampling
    of the search box (the line ± MAX_PLACEMENT_DISTANCE), then the nearest zero crossing of
    the full-resolution field in a box around those (within about half a voxel of the exact
    foot point, and on the surface).
    """
    a, b = (np.asarray(p, dtype=np.float64) for p in line)
    h = support.voxel
    n = n_samples or max(8, int(np.ceil(np.linalg.norm(b - a) / h)) + 1)
    pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    what = f"flange line {a.round(2).tolist()}–{b.round(2).tolist()}"
    lo, hi = np.minimum(a, b) - MAX_PLACEMENT_DISTANCE, np.maximum(a, b) + MAX_PLACEMENT_DISTANCE
    coarse = _coarse_grid(support, lo, hi)
    feet, far = _nearest_surface_points(coarse, pts, what)
    if np.any(far > MAX_PLACEMENT_DISTANCE):
        k = int(np.argmax(far))
        raise ParameterError(
            f"flange line point {pts[k].round(2).tolist()} is {far[k]:.1f} mm from the surface; "
            f"place it within {MAX_PLACEMENT_DISTANCE:.0f} mm",
            key="line",
        )
    pad = 2.0 * coarse.voxel + 1.0
    off, shape = index_box(feet.min(axis=0), feet.max(axis=0), h, pad_mm=pad)
    fine, _ = _nearest_surface_points(support.box(off, shape), pts, what)
    return fine


def plate_layer(sup: LevelSet, sites: np.ndarray, tube: LevelSet, t: float) -> np.ndarray:
    """Field of the layer ``0 ≤ d ≤ t`` above the support (d: distance to its surface, mm).

    Parameters
    ----------
    sup : LevelSet
        The support (bone ∪ bodies, negative inside, mm) on the footprint's box: the same
        offset, shape and voxel as ``tube``.
    sites : (n, 3) array
        World points (mm) on the support's surface that ``d`` is measured to: its zero
        crossings of the lattice edges (:func:`~..kernel.volume_to_mesh.surface_points`) on
        a box reaching at least ``t`` + band beyond ``sup``'s.
    tube : LevelSet
        The plate's footprint (negative inside, mm) on the lattice of ``sup``.
    t : float
        The plate's thickness (mm).

    Returns
    -------
    float32 array of ``sup.shape``
        ``max(−f, d − t)`` (mm; f: ``sup``'s values), at most ``sup.band``, negative inside
        the layer: the lower face is the support's own zero level, the upper face uses the
        distance to the nearest of ``sites`` (which lie within about a voxel of each other,
        so at height t the error is below h²/(2t)). Only samples inside the footprint
        ``tube`` (+ band) are measured; elsewhere outside the support the layer is +band.
        Within a voxel of the upper face the values are exact; farther from it (outside the
        support) only their sign is (see Notes).

    Notes
    -----
    Only the samples within a voxel of the upper face place that face (the zero crossings of
    their lattice edges); they get the exact height. The others only need its sign, from
    bounds on d got from exact heights on a coarse lattice (every COARSE_STEP-th sample):
    with the corners ``c_i`` of a sample's coarse cube, their nearest sites ``s_i`` and the
    sample's trilinear weights ``λ_i``,

        d ≤ min_i |p − s_i|              (d is a distance to the nearest site)
        d² ≥ Σ λ_i d(c_i)² − Σ λ_i |p − c_i|²

    (``d² − |x|²`` is a minimum of affine functions of x, hence concave). Both are within a
    few hundredths of a voxel of d on a smooth surface, so hardly more samples are measured
    exactly than those that need it.
    """
    band = np.float32(sup.band)
    h = float(sup.voxel)
    S = COARSE_STEP
    layer = np.empty(sup.shape, dtype=np.float32)
    corners = np.zeros(tuple((n - 1) // S + 2 for n in sup.shape), dtype=np.bool_)
    n_cand = _layer_start(sup.values, tube.values, band, S, layer, corners)
    if n_cand == 0 or len(sites) == 0:
        return layer
    reach = t + float(band)
    # an unbalanced tree with large leaves answers these queries ~3x faster
    tree = cKDTree(sites, leafsize=32, balanced_tree=False, compact_nodes=False)
    ck = np.argwhere(corners)
    bound = reach + S * h * np.sqrt(3.0)  # corners of every sample that can be below reach
    dc, ic = tree.query((S * ck + sup.offset) * h, distance_upper_bound=bound, workers=-1)
    d2c = np.full(corners.shape, bound * bound)
    foot = np.full(corners.shape, -1, dtype=np.int64)
    hit = ic < len(sites)
    d2c[tuple(ck[hit].T)] = dc[hit] ** 2
    foot[tuple(ck[hit].T)] = ic[hit]
    need = _layer_bounds(
        sup.values, tube.values, band, S, d2c, foot, sites, sup.offset.astype(np.float64), h,
        float(t), layer,
    )  # fmt: skip
    if len(need):
        # exact heights; beyond a voxel above the face only the sign matters (band)
        d = tree.query((need + sup.offset) * h, distance_upper_bound=t + h, workers=-1)[0]
        _layer_exact(sup.values, need, d, float(t), band, layer)
    return layer


@njit(cache=True, nogil=True, parallel=True)
def _layer_start(u, tube, band, S, layer, corners):  # pragma: no cover - jitted
    """layer = min(−u, band) inside the support, band elsewhere; marks the coarse corners of
    every candidate (outside the support, inside the footprint + band); returns their count."""
    nx, ny, nz = u.shape
    counts = np.zeros(nx, dtype=np.int64)
    for i in prange(nx):
        c = 0
        for j in range(ny):
            for k in range(nz):
                v = u[i, j, k]
                if v <= 0:
                    layer[i, j, k] = min(-v, band)
                    continue
                layer[i, j, k] = band
                if tube[i, j, k] < band:
                    c += 1
                    ci, cj, ck = i // S, j // S, k // S
                    # (several threads may set the same corner: they all write True)
                    for a in range(2):
                        for b in range(2):
                            for e in range(2):
                                corners[ci + a, cj + b, ck + e] = True
        counts[i] = c
    return counts.sum()


@njit(cache=True, nogil=True, parallel=True)
def _layer_bounds(u, tube, band, S, d2c, foot, sites, off, h, t, layer):  # pragma: no cover
    """Settle every candidate whose bounds on d (see :func:`plate_layer`) decide it: below
    the face by more than a voxel (value ``max(−u, upper − t)``) or above it by more (band,
    as set). Returns the others' indices (C order), which need the exact height."""
    nx, ny, nz = u.shape
    lo, hi = t - h, t + h
    flags = np.zeros((nx, ny, nz), dtype=np.bool_)
    counts = np.zeros(nx, dtype=np.int64)
    for i in prange(nx):
        c = 0
        fi = (i % S) / S
        for j in range(ny):
            fj = (j % S) / S
            for k in range(nz):
                if u[i, j, k] <= 0 or tube[i, j, k] >= band:
                    continue
                fk = (k % S) / S
                ci, cj, ck = i // S, j // S, k // S
                x, y, z = (off[0] + i) * h, (off[1] + j) * h, (off[2] + k) * h
                upper2 = np.inf
                lower2 = -((S * h) ** 2) * (fi * (1 - fi) + fj * (1 - fj) + fk * (1 - fk))
                for a in range(2):
                    wa = fi if a else 1.0 - fi
                    for b in range(2):
                        wb = fj if b else 1.0 - fj
                        for e in range(2):
                            w = wa * wb * (fk if e else 1.0 - fk)
                            lower2 += w * d2c[ci + a, cj + b, ck + e]
                            s = foot[ci + a, cj + b, ck + e]
                            if s >= 0:
                                dx, dy, dz = x - sites[s, 0], y - sites[s, 1], z - sites[s, 2]
                                upper2 = min(upper2, dx * dx + dy * dy + dz * dz)
                if upper2 <= lo * lo:
                    layer[i, j, k] = max(-u[i, j, k], min(np.float32(math.sqrt(upper2) - t), band))
                elif lower2 < hi * hi:
                    flags[i, j, k] = True
                    c += 1
        counts[i] = c
    starts = np.zeros(nx + 1, dtype=np.int64)
    for i in range(nx):
        starts[i + 1] = starts[i] + counts[i]
    need = np.empty((starts[nx], 3), dtype=np.int64)
    for i in prange(nx):
        q = starts[i]
        for j in range(ny):
            for k in range(nz):
                if flags[i, j, k]:
                    need[q, 0], need[q, 1], need[q, 2] = i, j, k
                    q += 1
    return need


@njit(cache=True, nogil=True, parallel=True)
def _layer_exact(u, need, d, t, band, layer):  # pragma: no cover - jitted
    for q in prange(need.shape[0]):
        i, j, k = need[q, 0], need[q, 1], need[q, 2]
        layer[i, j, k] = max(-u[i, j, k], min(np.float32(d[q] - t), band))


@njit(cache=True, nogil=True, parallel=True)
def _in_oriented_box(values, off, h, centre, axes, half, band):  # pragma: no cover - jitted
    """max(values, box) clamped, with ``box`` the exact SDF of the box with orthonormal
    ``axes`` (rows) and ``half``-extents about ``centre``; samples at ``(off + ijk)·h``."""
    nx, ny, nz = values.shape
    out = np.empty((nx, ny, nz), dtype=np.float32)
    for i in prange(nx):
        x = (off[0] + i) * h - centre[0]
        for j in range(ny):
            y = (off[1] + j) * h - centre[1]
            for k in range(nz):
                z = (off[2] + k) * h - centre[2]
                outside = 0.0
                inner = -np.inf
                for a in range(3):
                    q = abs(axes[a, 0] * x + axes[a, 1] * y + axes[a, 2] * z) - half[a]
                    if q > 0.0:
                        outside += q * q
                    inner = max(inner, q)
                f = np.sqrt(outside) + min(inner, 0.0)
                v = max(values[i, j, k], f)
                out[i, j, k] = min(max(v, -band), band)
    return out


def build_flange(
    params: FlangeParams,
    support: Support,
    solid: LevelSet,
    shadow: LevelSet | Shadow | None = None,
    *,
    prev: Flange | None = None,
) -> Flange:
    """One flange on ``support`` (bone ∪ scaffold bodies, :func:`support_surface`).

    ``shadow`` is the body's bone shadow (its approach); the plate is trimmed by it so that
    the flange does not stop its body from sliding in. A :class:`~.approach.Shadow` covers
    the whole plate even where it reaches past the grid computed for the ROI; a bare level
    set trims only where it has samples.

    ``prev``: a flange built before (on other bodies, say after a guide curve moved). When
    its line projects to the same points and everything it read around its plate is the
    same, it is returned as it is: an edit elsewhere on the scaffold costs this flange its
    projection and a comparison.
    """
    t = params.thickness
    proj = project_line(support, params.line)
    pad = int(np.ceil((t + support.band) / support.voxel)) + 1
    if prev is not None and _repeats(prev, params, proj, support, solid, shadow, pad):
        return prev
    # the footprint: capsules along the projected line, ~TUBE_STEP_MM long (a capsule per
    # voxel would rasterise the same samples a dozen times over)
    k = max(1, int(round(TUBE_STEP_MM / support.voxel)))
    idx = np.unique(np.r_[np.arange(0, len(proj), k), len(proj) - 1])
    s = np.linspace(0.0, 1.0, len(proj))[idx]
    widths = params.width_at(0.5 * (s[:-1] + s[1:]))
    segs = np.stack([proj[idx][:-1], proj[idx][1:]], axis=1)
    tube = fields.capsules(segs, 0.5 * widths, support.voxel, band=support.band)
    # the plate lies inside the tube; the surface it measures its height to may lie beyond
    sites = support.box(tube.offset - pad, tuple(int(x + 2 * pad) for x in tube.shape))
    sl = tuple(slice(pad, pad + n) for n in tube.shape)
    sup = LevelSet(sites.values[sl], tube.offset, tube.voxel, sites.band)
    layer = plate_layer(sup, surface_points(sites), tube, t)
    plate = LevelSet(np.maximum(layer, tube.values), tube.offset, tube.voxel, support.band)
    normals = _normals(support, proj)
    holes = _screw_holes(params, proj, normals)
    for p0, p1 in holes:
        hole = fields.cylinder(p0, p1, 0.5 * params.screw_diameter, plate.voxel, band=plate.band)
        plate = composite.difference(plate, hole)
    shadow_in, swept = shadow, None
    if isinstance(shadow, Shadow):
        shadow, swept = _shadow_on_plate(shadow, plate, prev)
    if shadow is not None:
        plate = composite.difference(plate, shadow)
    if plate.is_empty:
        raise ParameterError(
            f"flange at {np.round(params.line, 1).tolist()} is empty after trimming: the surface "
            "there faces away from the approach; move the line to where the surface faces it",
            key="line",
        )
    solid_plate = resize(solid, plate.offset, plate.shape).values  # the body on the plate's box
    if not _meets(plate.values, solid_plate):
        raise ParameterError(
            f"flange at {np.round(params.line, 1).tolist()} does not touch scaffold body "
            f"{params.body!r}: start its line over the scaffold so the plate is fused to it",
            key="line",
        )
    region, solid_region = _solid_region(params, proj, normals, plate, solid)
    reads = _Reads(params, sites, solid_plate, solid_region, _shadow_id(shadow_in), swept)
    return Flange(plate, region, proj, normals, holes, reads)


#: voxels added on every side of a plate's box when its shadow has to be swept (the ROI's
#: grid does not cover it), so that the next build of this flange after a small edit (its
#: width, its line nudged, the body under it) cuts its shadow from that sweep
SWEEP_MARGIN = 12


def _shadow_on_plate(shadow: Shadow, plate: LevelSet, prev: Flange | None):
    """(the shadow on a box covering the plate's, the sweep made for it or reused, or None).

    A sweep's samples do not depend on the box it is computed on (the lines sit on the
    lattice), so a sweep around the previous plate serves any plate inside it."""
    off, shape = plate.offset, plate.shape
    if covers_box(shadow.grid, off, shape):
        return shadow.grid, None
    r = prev.reads if prev is not None else None
    if r is not None and r.swept is not None and r.same_shadow(shadow):
        if covers_box(r.swept, off, shape):
            return r.swept, r.swept
    swept = shadow.on(off - SWEEP_MARGIN, tuple(int(n) + 2 * SWEEP_MARGIN for n in shape))
    return swept, swept


def _repeats(prev: Flange, params, proj, support: Support, solid, shadow, pad: int) -> bool:
    """Would building ``params`` again give ``prev``? (Same line feet, same reads.)"""
    r = prev.reads
    if r is None or r.params != params or not np.array_equal(proj, prev.projected):
        return False
    if not r.same_shadow(shadow):
        return False
    # the plate's box follows from the feet and the parameters: it is prev's
    box = prev.plate.offset - pad, tuple(int(x + 2 * pad) for x in prev.plate.shape)
    if not np.array_equal(support.box(*box).values, r.support.values):
        return False
    if not np.array_equal(_normals(support, proj), prev.normals):
        return False
    if not np.array_equal(resize(solid, prev.plate.offset, prev.plate.shape).values, r.solid_plate):
        return False
    frame = _region_frame(params, proj, prev.normals)
    now = None if frame is None else resize(solid, *_region_box(frame, solid)).values
    return _same_optional(now, r.solid_region)


def _same_optional(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


@njit(cache=True, nogil=True)
def _meets(a, b):  # pragma: no cover - jitted
    """Some sample inside ``a`` is inside ``b`` or face-adjacent to a sample inside ``b``."""
    nx, ny, nz = a.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if a[i, j, k] >= 0:
                    continue
                if b[i, j, k] < 0:
                    return True
                if (
                    (i > 0 and b[i - 1, j, k] < 0)
                    or (i + 1 < nx and b[i + 1, j, k] < 0)
                    or (j > 0 and b[i, j - 1, k] < 0)
                    or (j + 1 < ny and b[i, j + 1, k] < 0)
                    or (k > 0 and b[i, j, k - 1] < 0)
                    or (k + 1 < nz and b[i, j, k + 1] < 0)
                ):
                    return True
    return False


def _screw_holes(params: FlangeParams, proj, normals) -> np.ndarray:
    k = params.screw_holes
    if k == 0:
        return np.zeros((0, 2, 3))
    s = np.linspace(0.0, 1.0, len(proj))
    out = []
    for i in range(k):
        si = (i + 0.5) / k
        p = np.array([np.interp(si, s, proj[:, a]) for a in range(3)])
        n = np.array([np.interp(si, s, normals[:, a]) for a in range(3)])
        n /= np.linalg.norm(n)
        out.append([p - n * (params.root + 1.0), p + n * (params.thickness + 1.0)])
    return np.asarray(out)


def _solid_region(params: FlangeParams, proj, normals, plate: LevelSet, solid: LevelSet):
    """(plate ∪ (solid ∩ oriented box under the plate), the body's values it read): the part
    kept solid."""
    frame = _region_frame(params, proj, normals)
    if frame is None:
        return plate, None
    centre, axes, half = frame
    local = resize(solid, *_region_box(frame, solid))
    root = _in_oriented_box(
        local.values, local.offset, local.voxel, centre, axes, half, np.float32(local.band)
    )
    region = composite.union(plate, LevelSet(root, local.offset, local.voxel, local.band))
    return region, local.values


def _region_box(frame, solid: LevelSet):
    """The index box (offset, shape) of the body the solid region reads."""
    centre, axes, half = frame
    reach = np.abs(axes).T @ half  # half-extents of the oriented box's axis-aligned bounds
    return index_box(centre - reach, centre + reach, solid.voxel, pad_mm=solid.band)


def _region_frame(params: FlangeParams, proj, normals):
    """(centre, axes, half-extents) of the oriented box under the plate, or None (no root)."""
    if params.root <= 0:
        return None
    along = proj[-1] - proj[0]
    length = float(np.linalg.norm(along))
    tdir = along / length
    n = normals.mean(axis=0)
    n -= (n @ tdir) * tdir
    n /= np.linalg.norm(n)
    n = rotate(n, tdir, params.split_rot_x)  # about the line
    across = np.cross(n, tdir)
    tdir = rotate(tdir, across, params.split_rot_y)  # about the across axis
    n = rotate(n, across, params.split_rot_y)
    centre = proj.mean(axis=0) + params.split_travel * tdir - 0.5 * params.root * n
    half = np.array(
        [
            0.5 * (length + params.width) * params.split_scale,
            0.5 * params.width_at(np.linspace(0, 1, 9)).max() * params.split_scale,
            0.5 * params.root + params.thickness,
        ]
    )
    return centre, np.stack([tdir, across, n]), half


def add_flanges(solid: LevelSet, flanges: list[Flange]) -> tuple[LevelSet, LevelSet | None]:
    """(solid ∪ plates, union of the solid regions or None)."""
    if not flanges:
        return solid, None
    out = composite.union_all([solid] + [f.plate for f in flanges])
    region = composite.union_all([f.solid_region for f in flanges])
    return out, region
