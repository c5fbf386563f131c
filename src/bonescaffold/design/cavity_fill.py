"""Defect cavity fill and guided fill (paper A.2.1): sections → hulls → pull → loft.

For each of ``n_layers`` planes normal to the ROI axis between the cylinder's caps:

1. the bone's cross-section (a 2-D signed distance, several closed curves allowed);
2. its 2-D convex hull (of every curve in the plane together);
3. the hull pulled toward the bone: ``E = (1 − c)·H + c·B`` with ``c = convexity`` — a morph of
   signed distances, so 0 is the convex hull and 1 the bone section itself; in between, the
   deep part of each concavity stays filled and its shallow rim is released;
4. guided fill: where a guide curve crosses the plane, the plane's curve is pulled out to the
   crossing, the nearest contour vertex exactly and ``n_affected`` vertices either side with a
   cosine fall-off (contours resampled to ``n_points`` vertices so the count means the same at
   every voxel size);
5. an F-rep loft: the 3-D envelope interpolates the 2-D fields linearly between planes (robust
   where a mesh loft is not), closed by the caps and cut by the cylinder.

Planes are also placed at every guide-curve vertex, so the envelope passes through each one.
The ``n_layers`` base planes (:func:`compute_sections`) do not depend on the guide curves; the
planes at guide vertices are added by :func:`add_guide_planes`, so a guide edit recomputes only
those few planes, the fill and the loft.

2-D distances (:func:`~..kernel.contour2d.polygon_sdf`) are exact within a radius ``R`` of the
curve and within one pixel beyond it; :func:`_exact_radius` chooses ``R`` so that the loft reads
exact values wherever its result is not clamped (see there).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit, prange
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.spatial import ConvexHull, QhullError

from ..errors import ParameterError
from ..kernel.contour2d import polygon_sdf, polyline_distance, trace_contours
from ..kernel.levelset import DTYPE, LevelSet, check_grid_memory, index_box
from .frame import Cylinder, Frame, check_coords

#: 2-D distance (mm) a layer's fields hold where its plane has no bone section (nothing to
#: fill there); the loft clamps every ``fill`` field to it
FAR_MM = 1e6
#: pixels of margin added to the exact radius of the 2-D fields (bilinear reads + rounding)
_MARGIN_PX = 3.0
#: the exact radius never exceeds this many pixels beyond the band (cost grows as R²); past it
#: the fields are still within one pixel of exact
_MAX_RADIUS_PX = 40.0
#: directions at which the support functions of two hulls are compared (their Hausdorff distance)
_N_SUPPORT = 512


class CavityFillParams(BaseModel):
    """Parameters of the defect cavity fill."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    n_layers: int = Field(24, ge=2, le=2000, description="planes between the caps")
    convexity: float = Field(0.0, ge=0.0, le=1.0, description="0 convex hull … 1 tight")


class GuidedFillParams(BaseModel):
    """Guide curves (world mm polylines) the envelope must reach, and how far the pull spreads."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    curves: tuple[tuple[tuple[float, float, float], ...], ...] = ()
    n_affected: int = Field(8, ge=0, le=1000, description="contour vertices moved either side")
    n_points: int = Field(180, ge=16, le=10000, description="contour vertices per curve")

    @field_validator("curves")
    @classmethod
    def _curves(cls, v):
        for i, c in enumerate(v):
            if len(c) < 2:
                raise ValueError(
                    f"guide curve {i} needs at least 2 points, got {len(c)}: give it as a "
                    "list of [x, y, z] points (mm) along the wanted outline"
                )
            check_coords(c, f"guide curve {i}")
        return v


@dataclass
class Layer:
    """One cutting plane: its axial position and its 2-D fields on the plane's grid (mm)."""

    w: float
    bone: np.ndarray  # the bone ∩ disk section as sampled: exact within ``bone_exact_mm``
    hull: np.ndarray  # 2-D signed distance of the convex hull (or FAR_MM when empty)
    hull_polygon: np.ndarray  # (k, 2) convex hull vertices (u, v), CCW, or (0, 2)
    fill: np.ndarray = field(default=None)  # after convexity and guides
    exact_mm: float = 0.0  # ``hull`` is exact within this distance of the hull (mm)
    guide: bool = False  # a plane placed at a guide-curve vertex (not a base plane)
    bone_curves: list = field(default_factory=list)  # closed zero-level curves of ``bone``
    bone_exact_mm: float = np.inf  # beyond it ``bone`` is clamped; see :func:`bone_field`
    support: np.ndarray | None = None  # the hull's support function (:func:`support_function`)
    bone_far: np.ndarray | None = None  # :func:`bone_field`, made with a base plane's section


@dataclass
class Envelope:
    """The closed cavity-fill envelope and the per-plane data it was lofted from."""

    levelset: LevelSet
    layers: list[Layer]
    frame: Frame
    grid_u: np.ndarray
    grid_v: np.ndarray


# sections ------------------------------------------------------------------------------------
def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Convex hull of 2-D points.

    Parameters
    ----------
    points : (n, 2) array
        Points (mm) in a plane's (u, v) coordinates.

    Returns
    -------
    (k, 2) array
        The hull's vertices, a subset of ``points``, counter-clockwise; (0, 2) when there are
        fewer than three points or they span no area (all on one line).
    """
    if len(points) < 3:
        return np.zeros((0, 2))
    try:
        hull = ConvexHull(points)
    except QhullError:
        return np.zeros((0, 2))
    return points[hull.vertices]  # scipy returns 2-D hulls counter-clockwise


def _resample_closed(curve: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along a closed polyline."""
    closed = np.vstack([curve, curve[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])], axis=1)


def pull_curve(curve: np.ndarray, target: np.ndarray, n_affected: int) -> np.ndarray:
    """Move the vertex nearest ``target`` onto it and ``n_affected`` neighbours each side
    part of the way (cosine fall-off), as the paper's guided fill does."""
    i = int(np.argmin(np.linalg.norm(curve - target, axis=1)))
    delta = target - curve[i]
    out = curve.copy()
    n = len(curve)
    for j in range(-n_affected, n_affected + 1):
        w = 0.5 * (1.0 + np.cos(np.pi * j / (n_affected + 1)))
        out[(i + j) % n] += w * delta
    return out


def _local_guides(cyl: Cylinder, frame: Frame, guides: GuidedFillParams, voxel: float):
    """The guide curves in the local frame, padded (:func:`_padded`); an error if a point lies
    outside the ROI cylinder."""
    length = cyl.length
    out = []
    for ci, curve in enumerate(guides.curves):
        q = frame.to_local(np.asarray(curve, dtype=np.float64))
        radial = np.hypot(q[:, 0], q[:, 1])
        bad = (q[:, 2] < -voxel) | (q[:, 2] > length + voxel) | (radial > cyl.radius + voxel)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            out_mm = max(-q[k, 2], q[k, 2] - length, radial[k] - cyl.radius)
            raise ParameterError(
                f"guide curve {ci} point {k} lies {out_mm:.1f} mm outside the ROI cylinder"
            )
        out.append(_padded(q, voxel))
    return out


def _padded(q: np.ndarray, voxel: float) -> np.ndarray:
    """The local polyline held straight along the axis for 2 voxels past each end, so that the
    lattice samples around an end point see it too (an end is otherwise a one-plane spike)."""
    pad = 2.0 * float(voxel) * np.sign(q[-1, 2] - q[0, 2] or 1.0)
    first, last = q[0].copy(), q[-1].copy()
    first[2] -= pad
    last[2] += pad
    return np.vstack([first, q, last])


def _section_grid(cyl: Cylinder, voxel: float, band: float) -> tuple[np.ndarray, np.ndarray]:
    r = cyl.radius + band + 2 * voxel
    n = int(np.ceil(r / voxel))
    g = np.arange(-n, n + 1, dtype=np.float64) * voxel
    return g, g.copy()


@njit(cache=True, nogil=True, parallel=True)
def _sample_plane(values, offset, voxel, cval, origin, rot, w, gu, gv, radius, out):
    """``out[i, j]`` = max(trilinear bone value at local (gu[i], gv[j], w), disk distance);
    ``cval`` outside the bone's box. Values are rounded to float32 like the bone's samples."""
    nx, ny, nz = values.shape
    for i in prange(gu.size):
        u = gu[i]
        for j in range(gv.size):
            v = gv[j]
            disk = np.sqrt(u * u + v * v) - radius
            if disk >= cval:  # the bone's value is ≤ cval: the disk decides
                out[i, j] = disk
                continue
            f = cval
            x = (u * rot[0, 0] + v * rot[1, 0] + w * rot[2, 0] + origin[0]) / voxel - offset[0]
            y = (u * rot[0, 1] + v * rot[1, 1] + w * rot[2, 1] + origin[1]) / voxel - offset[1]
            z = (u * rot[0, 2] + v * rot[1, 2] + w * rot[2, 2] + origin[2]) / voxel - offset[2]
            if 0.0 <= x <= nx - 1 and 0.0 <= y <= ny - 1 and 0.0 <= z <= nz - 1:
                i0 = min(int(x), nx - 2)
                j0 = min(int(y), ny - 2)
                k0 = min(int(z), nz - 2)
                fx, fy, fz = x - i0, y - j0, z - k0
                c00 = values[i0, j0, k0] * (1 - fz) + values[i0, j0, k0 + 1] * fz
                c01 = values[i0, j0 + 1, k0] * (1 - fz) + values[i0, j0 + 1, k0 + 1] * fz
                c10 = values[i0 + 1, j0, k0] * (1 - fz) + values[i0 + 1, j0, k0 + 1] * fz
                c11 = values[i0 + 1, j0 + 1, k0] * (1 - fz) + values[i0 + 1, j0 + 1, k0 + 1] * fz
                c0 = c00 * (1 - fy) + c01 * fy
                c1 = c10 * (1 - fy) + c11 * fy
                f = np.float64(np.float32(c0 * (1 - fx) + c1 * fx))
            out[i, j] = max(f, disk)


def _bone_section(bone: LevelSet, frame: Frame, w: float, gu, gv, cyl_radius: float):
    """The bone ∩ disk section at axial ``w`` as sampled (2-D, mm) and its closed contours."""
    b = np.empty((gu.size, gv.size))
    _sample_plane(
        bone.values,
        bone.offset.astype(np.float64),
        bone.voxel,
        bone.band,
        frame.origin,
        frame.matrix,
        float(w),
        gu,
        gv,
        float(cyl_radius),
        b,
    )
    return b, trace_contours(b, gu, gv)


def bone_field(layer: Layer, gu: np.ndarray, gv: np.ndarray) -> np.ndarray:
    """The layer's full 2-D signed distance to the bone section: the sampled values within
    ``bone_exact_mm`` of the surface, the 2-D distance to the section's contours beyond (where
    the sampled field is clamped). Only the convexity morph reads it. The base planes make it
    with their section (``Layer.bone_far``, cheap beside the section itself), so a convexity edit
    only blends there; a guide edit, which re-makes the guide planes, does not pay for it
    (:func:`keep_bone_far` makes theirs once, on the first convexity that asks)."""
    b = layer.bone
    if layer.bone_curves:
        far = polyline_distance(gu, gv, layer.bone_curves, layer.bone_exact_mm + gu[1] - gu[0])
        np.negative(far, out=far, where=b < 0)
    else:
        far = np.full(b.shape, FAR_MM)  # no section in this plane
    return np.where(np.abs(b) < layer.bone_exact_mm, b, far)


def keep_bone_far(layers: list[Layer], gu: np.ndarray, gv: np.ndarray) -> None:
    """Give every layer its :func:`bone_field` where it has none yet (the guide planes).

    A memo on the layers themselves: ``bone_far`` is a function of the layer's own section,
    so a cached list of sections filled in by one convexity edit serves the next one as if
    it had been made with them."""
    for la in layers:
        if la.bone_far is None:
            la.bone_far = bone_field(la, gu, gv)


@njit(cache=True, nogil=True)
def _support_jit(px, py, n):  # pragma: no cover - jitted
    out = np.empty(n)
    for m in range(n):
        t = 2.0 * np.pi * m / n
        c, s = np.cos(t), np.sin(t)
        best = -np.inf
        for k in range(px.size):
            best = max(best, px[k] * c + py[k] * s)
        out[m] = best
    return out


def support_function(poly: np.ndarray) -> np.ndarray | None:
    """Support function of a polygon, sampled at evenly spaced directions.

    Parameters
    ----------
    poly : (k, 2) array
        Polygon vertices (mm) in a plane's (u, v) coordinates, e.g. :func:`convex_hull_2d`'s.

    Returns
    -------
    (_N_SUPPORT,) float64 array or None
        ``h[m] = max_k (poly[k] · n_m)`` (mm) for the unit directions
        ``n_m = (cos θ_m, sin θ_m)``, ``θ_m = 2π m / _N_SUPPORT`` (counter-clockwise from +u);
        None when ``poly`` has fewer than three vertices (an empty hull).
    """
    if len(poly) < 3:
        return None
    p = np.asarray(poly, dtype=np.float64)
    return _support_jit(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]), _N_SUPPORT)


def hull_motion(sa: np.ndarray | None, sb: np.ndarray | None) -> float:
    """How far a convex hull moves from one plane to the next: the Hausdorff distance between
    two filled convex polygons, from their support functions.

    Parameters
    ----------
    sa, sb : (_N_SUPPORT,) arrays or None
        :func:`support_function` of the two polygons (None: an empty hull).

    Returns
    -------
    float
        ``max |sa − sb|`` (mm) over the sampled directions; 0 when either hull is empty. It
        bounds ``|H_a − H_b|`` everywhere, for the signed distances H of the two hulls, since
        the signed distance of a convex set is ``sd(p) = max over unit n of (p·n −
        support(n))``.
    """
    if sa is None or sb is None:
        return 0.0
    return float(np.abs(sa - sb).max())


def _layer_support(layer: Layer) -> np.ndarray | None:
    return layer.support if layer.support is not None else support_function(layer.hull_polygon)


def _exact_radius(band: float, motion: float, h: float) -> float:
    """Radius (mm) within which the 2-D fields are computed exactly.

    The loft's value at a voxel between planes lo and hi is e = (1 − t)·f_lo + t·f_hi, clamped to
    ±band; where |e| < band, |f_lo| < band + t·|f_lo − f_hi| ≤ band + motion, and the same for
    f_hi, where ``motion`` bounds how far the contour moves between the planes. Bilinear reads
    reach √2 pixels further; ``_MARGIN_PX`` pixels cover that and the sampling of the support
    functions. Capped at ``_MAX_RADIUS_PX`` pixels past the band (beyond: within a pixel)."""
    return band + min(motion + _MARGIN_PX * h, _MAX_RADIUS_PX * h)


def _section(bone: LevelSet, frame: Frame, w: float, gu, gv, cyl_radius: float):
    b, curves = _bone_section(bone, frame, w, gu, gv, cyl_radius)
    poly = convex_hull_2d(np.vstack(curves)) if curves else np.zeros((0, 2))
    return b, curves, poly


def _hull_field(gu, gv, poly, radius):
    if len(poly) < 3:
        return np.full((gu.size, gv.size), FAR_MM)
    return polygon_sdf(gu, gv, poly, radius)


def compute_sections(
    bone: LevelSet, cyl: Cylinder, n_layers: int
) -> tuple[list[Layer], Frame, np.ndarray, np.ndarray]:
    """Bone sections and convex hulls on the ``n_layers`` base planes (independent of the
    convexity and of the guide curves). Each hull field is exact within ``layer.exact_mm``:
    the band plus the largest hull motion between adjacent planes (:func:`_exact_radius`)."""
    frame = cyl.frame()
    gu, gv = _section_grid(cyl, bone.voxel, bone.band)
    ws = np.linspace(0.0, cyl.length, n_layers)
    secs = [_section(bone, frame, w, gu, gv, cyl.radius) for w in ws]
    sup = [support_function(p) for _, _, p in secs]
    motion = max((hull_motion(a, b) for a, b in zip(sup[:-1], sup[1:], strict=True)), default=0.0)
    radius = _exact_radius(bone.band, motion, bone.voxel)
    keep = bone.band - bone.voxel
    layers = [
        Layer(
            float(w),
            b,
            _hull_field(gu, gv, p, radius),
            p,
            exact_mm=radius,
            bone_curves=c,
            bone_exact_mm=keep,
            support=sp,
        )
        for w, (b, c, p), sp in zip(ws, secs, sup, strict=True)
    ]
    for la in layers:
        la.bone_far = bone_field(la, gu, gv)
    return layers, frame, gu, gv


def _guide_positions(layers: list[Layer], curves, length: float, voxel: float) -> np.ndarray:
    """Axial positions of the planes at guide vertices that no base plane already holds."""
    if not curves:
        return np.zeros(0)
    ws = np.unique(np.concatenate([np.clip(q[:, 2], 0.0, length) for q in curves]))
    ws = ws[np.concatenate([[True], np.diff(ws) > 1e-3 * voxel])]  # drop near-duplicates
    base = np.array([la.w for la in layers])
    near = np.abs(ws[:, None] - base[None, :]).min(axis=1) <= 1e-3 * voxel
    return ws[~near]


def _first(item):
    return item[0]


def add_guide_planes(
    layers: list[Layer],
    bone: LevelSet,
    cyl: Cylinder,
    frame: Frame,
    gu: np.ndarray,
    gv: np.ndarray,
    guides: GuidedFillParams | None = None,
) -> list[Layer]:
    """The base layers plus a section at every guide-curve vertex (and the padded ends), sorted
    by ``w``. The base layers are shared, not copied. Raises :class:`ParameterError` for a
    guide point outside the ROI cylinder."""
    guides = guides or GuidedFillParams()
    curves = _local_guides(cyl, frame, guides, bone.voxel)
    extra = _guide_positions(layers, curves, cyl.length, bone.voxel)
    if extra.size == 0:
        return list(layers)
    base_r = max((la.exact_mm for la in layers), default=0.0)
    secs = {float(w): _section(bone, frame, w, gu, gv, cyl.radius) for w in extra}
    sup = {w: support_function(poly) for w, (_, _, poly) in secs.items()}
    # the neighbours of each new plane in the merged order (base or new planes)
    order = sorted([(la.w, _layer_support(la)) for la in layers] + list(sup.items()), key=_first)
    new = []
    for w, (b, c, poly) in secs.items():
        k = next(m for m, (wm, _) in enumerate(order) if wm == w)
        nbrs = [order[m][1] for m in (k - 1, k + 1) if 0 <= m < len(order)]
        motion = max((hull_motion(sup[w], q) for q in nbrs), default=0.0)
        radius = max(base_r, _exact_radius(bone.band, motion, bone.voxel))
        new.append(
            Layer(
                w,
                b,
                _hull_field(gu, gv, poly, radius),
                poly,
                exact_mm=radius,
                guide=True,
                bone_curves=c,
                bone_exact_mm=bone.band - bone.voxel,
                support=sup[w],
            )
        )
    return sorted([*layers, *new], key=lambda la: la.w)


def apply_fill(
    layers: list[Layer],
    gu: np.ndarray,
    gv: np.ndarray,
    frame: Frame,
    convexity: float,
    guides: GuidedFillParams | None = None,
) -> None:
    """Set each layer's ``fill`` field from its hull, its bone section and the guide curves."""
    guides = guides or GuidedFillParams()
    h = gu[1] - gu[0]
    curves = [_padded(frame.to_local(np.asarray(c, dtype=np.float64)), h) for c in guides.curves]
    for layer in layers:
        if len(layer.hull_polygon) < 3:
            layer.fill = np.full(layer.hull.shape, FAR_MM)
            continue
        if convexity == 0.0:
            fill = layer.hull
        else:
            far = layer.bone_far if layer.bone_far is not None else bone_field(layer, gu, gv)
            fill = (1.0 - convexity) * layer.hull + convexity * far
        targets: list[np.ndarray] = []
        for q in curves:
            for t in _plane_crossings(q, layer.w):
                # a plane at a vertex meets both segments there: pull once (to rounding)
                if not any(np.max(np.abs(t - o)) <= 1e-9 for o in targets):
                    targets.append(t)
        for target in targets:
            fill = _guide_layer(fill, gu, gv, target, guides, layer.exact_mm)
        layer.fill = fill


def _plane_crossings(q: np.ndarray, w: float) -> list[np.ndarray]:
    """(u, v) points where the local polyline ``q`` crosses the plane at axial ``w``."""
    out = []
    eps = 1e-7  # mm: a plane placed at a vertex must see it despite rounding
    for a, b in zip(q[:-1], q[1:], strict=True):
        da, db = a[2] - w, b[2] - w
        if abs(da) <= eps and abs(db) <= eps:
            out.extend([a[:2], b[:2]])
        elif min(da, db) <= eps and max(da, db) >= -eps:
            t = min(max(da / (da - db), 0.0), 1.0)
            out.append(a[:2] + t * (b[:2] - a[:2]))
    return out


def _guide_layer(fill, gu, gv, target, guides: GuidedFillParams, radius: float) -> np.ndarray:
    curves = trace_contours(fill, gu, gv)
    if not curves:
        return fill
    h = gu[1] - gu[0]
    i, j = np.round((target - [gu[0], gv[0]]) / h).astype(int)
    if 0 <= i < fill.shape[0] and 0 <= j < fill.shape[1] and fill[i, j] < -h:
        return fill  # already well inside
    near = min(curves, key=lambda c: float(np.min(np.linalg.norm(c - target, axis=1))))
    curve = _resample_closed(near, guides.n_points)
    pull = float(np.min(np.linalg.norm(curve - target, axis=1)))
    curve = pull_curve(curve, target, guides.n_affected)
    # The pulled contour moves up to ``pull`` further than the hull does between planes, so the
    # pull is exact within radius + pull of it. Beyond, both fields are beyond the exact radius
    # with the same sign (the contour moved at most ``pull``): there the fill is kept as it is.
    return np.minimum(fill, polygon_sdf(gu, gv, curve, radius + pull, far=False))


# loft ------------------------------------------------------------------------------------------
#: the loft works in blocks of this many voxels a side, and bounds the layer fields per tile of
#: this many pixels a side, to skip the blocks that are wholly ±band (most of the box)
_BLOCK = 8
_TILE = 4


@njit(cache=True, nogil=True, parallel=True)
def _tile_bounds(fills, tile):  # pragma: no cover - jitted
    """Per layer and tile of ``tile``² bilinear cells: min and max of the pixels they read."""
    nl, nu, nv = fills.shape
    ntu = (nu - 2) // tile + 1
    ntv = (nv - 2) // tile + 1
    tmin = np.empty((nl, ntu, ntv))
    tmax = np.empty((nl, ntu, ntv))
    for layer in prange(nl):
        for tu in range(ntu):
            for tv in range(ntv):
                lo, hi = np.inf, -np.inf
                for iu in range(tu * tile, min((tu + 1) * tile, nu - 1) + 1):
                    for iv in range(tv * tile, min((tv + 1) * tile, nv - 1) + 1):
                        f = fills[layer, iu, iv]
                        lo = min(lo, f)
                        hi = max(hi, f)
                tmin[layer, tu, tv] = lo
                tmax[layer, tu, tv] = hi
    return tmin, tmax


@njit(cache=True, nogil=True, inline="always")
def _layer_below(ws, wc, lo):  # pragma: no cover - jitted
    """The last layer index ≤ wc, at most len(ws) − 2, searched from ``lo``."""
    nl = ws.size
    while lo < nl - 2 and ws[lo + 1] <= wc:
        lo += 1
    while lo > 0 and ws[lo] > wc:
        lo -= 1
    return lo


@njit(cache=True, nogil=True, inline="always")
def _loft_voxel(px, py, pz, rot, ws, fills, u0, v0, gh, length, radius, band, lo, full):
    """The envelope at one voxel (world − origin = px, py, pz) and the layer index it used;
    ``full`` False: the caller knows the layer fields are ≤ −band here (only the bound matters)."""
    nl, nu, nv = fills.shape
    u = rot[0, 0] * px + rot[0, 1] * py + rot[0, 2] * pz
    v = rot[1, 0] * px + rot[1, 1] * py + rot[1, 2] * pz
    w = rot[2, 0] * px + rot[2, 1] * py + rot[2, 2] * pz
    cap = max(-w, w - length)
    cyl = np.sqrt(u * u + v * v) - radius
    bound = max(cap, cyl)
    if bound >= band:
        return band, lo
    if not full:
        return min(max(bound, -band), band), lo
    wc = min(max(w, ws[0]), ws[nl - 1])
    lo = _layer_below(ws, wc, lo)
    hi = lo + 1
    t = (wc - ws[lo]) / (ws[hi] - ws[lo]) if ws[hi] > ws[lo] else 0.0
    fu = (u - u0) / gh
    fv = (v - v0) / gh
    iu = min(max(int(np.floor(fu)), 0), nu - 2)
    iv = min(max(int(np.floor(fv)), 0), nv - 2)
    au = min(max(fu - iu, 0.0), 1.0)
    av = min(max(fv - iv, 0.0), 1.0)
    e = 0.0
    if t != 1.0:
        e += (1.0 - t) * _bilinear(fills, lo, iu, iv, au, av)
    if t != 0.0:
        e += t * _bilinear(fills, hi, iu, iv, au, av)
    e = max(e, bound)
    return min(max(e, -band), band), lo


@njit(cache=True, nogil=True, inline="always")
def _bilinear(fills, layer, iu, iv, au, av):  # pragma: no cover - jitted
    f00 = fills[layer, iu, iv]
    f10 = fills[layer, iu + 1, iv]
    f01 = fills[layer, iu, iv + 1]
    f11 = fills[layer, iu + 1, iv + 1]
    return (1 - au) * ((1 - av) * f00 + av * f01) + au * ((1 - av) * f10 + av * f11)


@njit(cache=True, nogil=True, inline="always")
def _classify(
    i0,
    i1,
    j0,
    j1,
    k0,
    k1,
    offset,
    h,
    origin,
    rot,
    ws,
    tmin,
    tmax,
    u0,
    v0,
    gh,
    length,
    radius,
    band,
    lo,
):  # pragma: no cover - jitted
    """What the loft is on the voxel box [i0, i1) × [j0, j1) × [k0, k1): (value, full, lo) with
    value the constant it is when it is one (else NaN), full False when only the cylinder and
    caps matter there (every field value it can read is ≤ −band), lo a layer index near it.

    The box's voxel centres map to a local box (centre ± extent); over it the caps and the
    cylinder are bounded analytically and, between each pair of planes, e is linear in t and a
    convex combination of the field values of the tiles the bilinear reads can touch."""
    nl = ws.size
    _, ntu, ntv = tmin.shape
    pad = 1e-9 + 1e-9 * (abs(length) + radius)  # rounding of the local box
    ca = (offset[0] + 0.5 * (i0 + i1 - 1)) * h - origin[0]
    cb = (offset[1] + 0.5 * (j0 + j1 - 1)) * h - origin[1]
    cc = (offset[2] + 0.5 * (k0 + k1 - 1)) * h - origin[2]
    ea, eb, ec = 0.5 * h * (i1 - 1 - i0), 0.5 * h * (j1 - 1 - j0), 0.5 * h * (k1 - 1 - k0)
    c0 = rot[0, 0] * ca + rot[0, 1] * cb + rot[0, 2] * cc
    c1 = rot[1, 0] * ca + rot[1, 1] * cb + rot[1, 2] * cc
    c2 = rot[2, 0] * ca + rot[2, 1] * cb + rot[2, 2] * cc
    h0 = pad + abs(rot[0, 0]) * ea + abs(rot[0, 1]) * eb + abs(rot[0, 2]) * ec
    h1 = pad + abs(rot[1, 0]) * ea + abs(rot[1, 1]) * eb + abs(rot[1, 2]) * ec
    h2 = pad + abs(rot[2, 0]) * ea + abs(rot[2, 1]) * eb + abs(rot[2, 2]) * ec
    umin, umax = c0 - h0, c0 + h0
    vmin, vmax = c1 - h1, c1 + h1
    wmin, wmax = c2 - h2, c2 + h2
    cap_lo = max(-wmax, wmin - length)
    cap_hi = max(max(-wmin, wmin - length), max(-wmax, wmax - length))
    du = max(0.0, max(umin, -umax))
    dv = max(0.0, max(vmin, -vmax))
    cyl_lo = np.sqrt(du * du + dv * dv) - radius
    cyl_hi = np.sqrt(max(umin * umin, umax * umax) + max(vmin * vmin, vmax * vmax)) - radius
    if max(cap_lo, cyl_lo) >= band:
        return band, True, lo
    bound_hi = max(cap_hi, cyl_hi)
    wa = min(max(wmin, ws[0]), ws[nl - 1])
    wb = min(max(wmax, ws[0]), ws[nl - 1])
    la = _layer_below(ws, wa, lo)
    lb = _layer_below(ws, wb, la)
    ia = min(max(int(np.floor((umin - u0) / gh)), 0), ntu * _TILE) // _TILE
    ib = min(max(int(np.floor((umax - u0) / gh)), 0), ntu * _TILE) // _TILE
    ja = min(max(int(np.floor((vmin - v0) / gh)), 0), ntv * _TILE) // _TILE
    jb = min(max(int(np.floor((vmax - v0) / gh)), 0), ntv * _TILE) // _TILE
    ia, ib = min(ia, ntu - 1), min(ib, ntu - 1)
    ja, jb = min(ja, ntv - 1), min(jb, ntv - 1)
    emin, emax = np.inf, -np.inf
    for m in range(la, lb + 1):  # e is linear in t between planes m and m + 1
        amin, amax, bmin, bmax = np.inf, -np.inf, np.inf, -np.inf
        for tu in range(ia, ib + 1):
            for tv in range(ja, jb + 1):
                amin = min(amin, tmin[m, tu, tv])
                amax = max(amax, tmax[m, tu, tv])
                bmin = min(bmin, tmin[m + 1, tu, tv])
                bmax = max(bmax, tmax[m + 1, tu, tv])
        span = ws[m + 1] - ws[m]
        ta = min(max((max(wa, ws[m]) - ws[m]) / span, 0.0), 1.0)
        tb = min(max((min(wb, ws[m + 1]) - ws[m]) / span, 0.0), 1.0)
        for tt in (ta, tb):
            emin = min(emin, (1.0 - tt) * amin + tt * bmin)
            emax = max(emax, (1.0 - tt) * amax + tt * bmax)
    if emin >= band:
        return band, True, la
    if emax <= -band:
        if bound_hi <= -band:
            return -band, True, la
        return np.nan, False, la
    return np.nan, True, la


@njit(cache=True, nogil=True, parallel=True)
def _loft_codes(
    shape, offset, h, origin, rot, ws, tmin, tmax, u0, v0, gh, length, radius, band
):  # pragma: no cover - jitted
    """Per box of ``_BLOCK // 2`` voxels a side: 0 = +band, 1 = −band, 2 = only the cylinder
    and caps matter, 3 = compute (:func:`_classify` on ``_BLOCK`` boxes, then on the octants
    of the mixed ones)."""
    nx, ny, nz = shape
    B = _BLOCK
    S = B // 2
    nbx, nby, nbz = (nx + B - 1) // B, (ny + B - 1) // B, (nz + B - 1) // B
    codes = np.empty(((nx + S - 1) // S, (ny + S - 1) // S, (nz + S - 1) // S), dtype=np.int8)
    for bij in prange(nbx * nby):
        bi, bj = bij // nby, bij % nby
        i0, i1 = bi * B, min(bi * B + B, nx)
        j0, j1 = bj * B, min(bj * B + B, ny)
        lo = 0
        for bk in range(nbz):
            k0, k1 = bk * B, min(bk * B + B, nz)
            const, full, lo = _classify(
                i0,
                i1,
                j0,
                j1,
                k0,
                k1,
                offset,
                h,
                origin,
                rot,
                ws,
                tmin,
                tmax,
                u0,
                v0,
                gh,
                length,
                radius,
                band,
                lo,
            )
            for si in range(i0, i1, S):
                for sj in range(j0, j1, S):
                    for sk in range(k0, k1, S):
                        c, f = const, full
                        if np.isnan(const) and full:  # mixed: look at the octant itself
                            c, f, _ = _classify(
                                si,
                                min(si + S, i1),
                                sj,
                                min(sj + S, j1),
                                sk,
                                min(sk + S, k1),
                                offset,
                                h,
                                origin,
                                rot,
                                ws,
                                tmin,
                                tmax,
                                u0,
                                v0,
                                gh,
                                length,
                                radius,
                                band,
                                lo,
                            )
                        code = 3 if f else 2
                        if c == band:
                            code = 0
                        elif c == -band:
                            code = 1
                        codes[si // S, sj // S, sk // S] = code
    return codes


@njit(cache=True, nogil=True, inline="always")
def _loft_row(
    values,
    i,
    j,
    k0,
    k1,
    px,
    py,
    offset,
    h,
    origin,
    rot,
    ws,
    fills,
    u0,
    v0,
    gh,
    length,
    radius,
    band,
    lo,
    full,
    cache,
):  # pragma: no cover - jitted
    """:func:`_loft_voxel` on voxels k0 … k1 − 1 of row (i, j) when u and v do not vary along it
    (the same arithmetic: the in-plane terms computed once, each layer's bilinear value at most
    once per row, kept in ``cache`` — ``cache[-1]`` NaN means not started)."""
    nl, nu, nv = fills.shape
    pz = (offset[2] + k0) * h - origin[2]
    u = rot[0, 0] * px + rot[0, 1] * py + rot[0, 2] * pz
    v = rot[1, 0] * px + rot[1, 1] * py + rot[1, 2] * pz
    cyl = np.sqrt(u * u + v * v) - radius
    fu = (u - u0) / gh
    fv = (v - v0) / gh
    iu = min(max(int(np.floor(fu)), 0), nu - 2)
    iv = min(max(int(np.floor(fv)), 0), nv - 2)
    au = min(max(fu - iu, 0.0), 1.0)
    av = min(max(fv - iv, 0.0), 1.0)
    if np.isnan(cache[nl]):
        cache[:] = np.nan
        cache[nl] = 0.0
    for k in range(k0, k1):
        pz = (offset[2] + k) * h - origin[2]
        w = rot[2, 0] * px + rot[2, 1] * py + rot[2, 2] * pz
        cap = max(-w, w - length)
        bound = max(cap, cyl)
        if bound >= band:
            values[i, j, k] = band
            continue
        if not full:
            values[i, j, k] = min(max(bound, -band), band)
            continue
        wc = min(max(w, ws[0]), ws[nl - 1])
        lo = _layer_below(ws, wc, lo)
        hi = lo + 1
        t = (wc - ws[lo]) / (ws[hi] - ws[lo]) if ws[hi] > ws[lo] else 0.0
        e = 0.0
        if t != 1.0:
            if np.isnan(cache[lo]):
                cache[lo] = _bilinear(fills, lo, iu, iv, au, av)
            e += (1.0 - t) * cache[lo]
        if t != 0.0:
            if np.isnan(cache[hi]):
                cache[hi] = _bilinear(fills, hi, iu, iv, au, av)
            e += t * cache[hi]
        e = max(e, bound)
        values[i, j, k] = min(max(e, -band), band)
    return lo


@njit(cache=True, nogil=True, parallel=True)
def _loft(values, offset, h, origin, rot, ws, fills, u0, v0, gh, length, radius, band, codes):
    """3-D envelope: linear interpolation of the layer fields along the axis, capped, ∩ cylinder.

    Per voxel: e = (1 − t)·bilinear(lo) + t·bilinear(hi), then max(e, caps, cylinder), clamped
    to ±band. Boxes that :func:`_classify` proves constant (``codes``, from :func:`_loft_codes`:
    outside the cylinder, or every field value they can read ≥ band, or ≤ −band away from the
    cylinder) are filled without visiting the fields; the rest voxel by voxel, with the same
    arithmetic as a plain per-voxel loop."""
    nx, ny, nz = values.shape
    nl = ws.size
    S = _BLOCK // 2
    # the ROI axis along the lattice's k: u and v are the same along a row (k varies only w)
    aligned = rot[0, 2] == 0.0 and rot[1, 2] == 0.0
    for i in prange(nx):
        px = (offset[0] + i) * h - origin[0]
        cache = np.empty(nl + 1)
        for j in range(ny):
            py = (offset[1] + j) * h - origin[1]
            lv = 0
            cache[nl] = np.nan  # the row's bilinear values per layer are not known yet
            row = codes[i // S, j // S]
            for sk in range(row.size):
                k0, k1 = sk * S, min(sk * S + S, nz)
                code = row[sk]
                if code <= 1:
                    c = band if code == 0 else -band
                    for k in range(k0, k1):
                        values[i, j, k] = c
                    continue
                if aligned:
                    lv = _loft_row(
                        values,
                        i,
                        j,
                        k0,
                        k1,
                        px,
                        py,
                        offset,
                        h,
                        origin,
                        rot,
                        ws,
                        fills,
                        u0,
                        v0,
                        gh,
                        length,
                        radius,
                        band,
                        lv,
                        code == 3,
                        cache,
                    )
                    continue
                for k in range(k0, k1):
                    pz = (offset[2] + k) * h - origin[2]
                    e, lv = _loft_voxel(
                        px, py, pz, rot, ws, fills, u0, v0, gh, length, radius, band, lv, code == 3
                    )
                    values[i, j, k] = e


def loft(layers: list[Layer], frame: Frame, gu, gv, cyl: Cylinder, voxel: float, band: float):
    """The closed 3-D envelope level set lofted through the layers' ``fill`` fields."""
    lo, hi = cyl.bounds()
    offset, shape = index_box(lo, hi, voxel, pad_mm=band + voxel)
    check_grid_memory(shape, "cavity envelope")
    ws = np.array([layer.w for layer in layers])
    fills = np.empty((len(layers), gu.size, gv.size))
    for m, layer in enumerate(layers):
        np.minimum(layer.fill, FAR_MM, out=fills[m])
    args = (frame.origin, frame.matrix, ws)
    planar = (gu[0], gv[0], gu[1] - gu[0], cyl.length, cyl.radius, band)
    tmin, tmax = _tile_bounds(fills, _TILE)
    codes = _loft_codes(shape, offset, voxel, *args, tmin, tmax, *planar)
    # the grid is the blocks that are not +band throughout (the cylinder's box is mostly
    # bone and air): the same values, and every grid after it is smaller
    S = _BLOCK // 2
    used = [np.flatnonzero(codes.any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
    if any(len(u) == 0 for u in used):
        return LevelSet.empty(offset, (2, 2, 2), voxel, band)
    b0 = np.array([u[0] for u in used])
    b1 = np.array([u[-1] + 1 for u in used])
    lo_i = S * b0
    shape = tuple(int(x) for x in np.minimum(S * b1, shape) - lo_i)
    offset = offset + lo_i
    codes = np.ascontiguousarray(codes[b0[0] : b1[0], b0[1] : b1[1], b0[2] : b1[2]])
    values = np.empty(shape, dtype=DTYPE)
    _loft(values, offset, voxel, *args, fills, *planar, codes)
    return LevelSet(values, offset, voxel, band)


def cavity_fill(
    bone: LevelSet,
    cyl: Cylinder,
    params: CavityFillParams | None = None,
    guides: GuidedFillParams | None = None,
) -> Envelope:
    """The cavity-fill envelope of the bone inside the ROI cylinder (mm, negative inside).

    Parameters
    ----------
    bone : the host bone's level set covering at least the cylinder.
    cyl : the ROI cylinder (its axis is the workflow's longitudinal axis).
    params : ``n_layers`` and ``convexity``.
    guides : optional guide curves (guided fill).
    """
    params = params or CavityFillParams()
    frame = cyl.frame()
    _local_guides(cyl, frame, guides or GuidedFillParams(), bone.voxel)  # reject bad guides first
    base, frame, gu, gv = compute_sections(bone, cyl, params.n_layers)
    layers = add_guide_planes(base, bone, cyl, frame, gu, gv, guides)
    if not any(len(layer.hull_polygon) >= 3 for layer in layers):
        raise ParameterError("no cutting plane of the ROI cylinder meets the bone")
    layers = [replace(la) for la in layers]
    apply_fill(layers, gu, gv, frame, params.convexity, guides)
    env = loft(layers, frame, gu, gv, cyl, bone.voxel, bone.band)
    return Envelope(env, layers, frame, gu, gv)
