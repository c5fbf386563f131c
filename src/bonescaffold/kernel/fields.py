"""Analytic signed distance fields sampled onto the world lattice.

Every function returns a :class:`LevelSet` (mm, negative inside, clamped to ±band). By default
the grid box is the primitive's own bounding box plus the band; pass ``like=`` to sample onto the
box of an existing level set instead (needed for unbounded primitives such as half-spaces).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numba import njit, prange

from ..errors import ParameterError
from .levelset import DEFAULT_BAND_VOXELS, DTYPE, LevelSet, index_box, validate_voxel

#: samples evaluated per chunk when sampling a Python function (keeps temporaries small)
_CHUNK = 1 << 22


def _vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ParameterError(f"{name} must be three finite numbers (mm), got {v!r}")
    return a


def _positive(x: float, name: str) -> float:
    x = float(x)
    if not np.isfinite(x) or x <= 0:
        raise ParameterError(f"{name} must be a positive number of mm, got {x!r}")
    return x


def _band(voxel: float, band: float | None) -> float:
    return DEFAULT_BAND_VOXELS * voxel if band is None else _positive(band, "band")


def _target(
    lo: np.ndarray, hi: np.ndarray, voxel: float, band: float | None, like: LevelSet | None
) -> tuple[np.ndarray, tuple[int, int, int], float, float]:
    """(offset, shape, voxel, band) of the grid to sample onto."""
    if like is not None:
        return like.offset, like.shape, like.voxel, like.band if band is None else float(band)
    voxel = validate_voxel(voxel)
    b = _band(voxel, band)
    offset, shape = index_box(lo, hi, voxel, pad_mm=b + voxel)
    return offset, shape, voxel, b


def sample_function(
    fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
    offset: np.ndarray,
    shape: tuple[int, int, int],
    voxel: float,
    band: float,
) -> LevelSet:
    """Sample ``fn(x, y, z)`` (broadcast arrays in mm → signed distance in mm) onto a box.

    Evaluated in x-slabs so that temporaries stay small on clinical grids.
    """
    out = LevelSet.empty(offset, shape, voxel, band)
    ax = [(offset[a] + np.arange(shape[a], dtype=np.float64)) * voxel for a in range(3)]
    step = max(1, _CHUNK // max(1, shape[1] * shape[2]))
    y = ax[1][None, :, None]
    z = ax[2][None, None, :]
    for i0 in range(0, shape[0], step):
        x = ax[0][i0 : i0 + step, None, None]
        out.values[i0 : i0 + step] = np.clip(fn(x, y, z), -band, band)
    return out


def sphere(
    center,
    radius: float,
    voxel: float = 0.2,
    band: float | None = None,
    like: LevelSet | None = None,
) -> LevelSet:
    """Solid ball of ``radius`` mm about ``center`` (mm)."""
    c = _vec3(center, "center")
    r = _positive(radius, "radius")
    off, shp, h, b = _target(c - r, c + r, voxel, band, like)
    return sample_function(
        lambda x, y, z: np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - r,
        off,
        shp,
        h,
        b,
    )


def box(
    lo, hi, voxel: float = 0.2, band: float | None = None, like: LevelSet | None = None
) -> LevelSet:
    """Axis-aligned solid box [lo, hi] (mm), exact Euclidean distance (corners included)."""
    lo, hi = _vec3(lo, "lo"), _vec3(hi, "hi")
    if np.any(hi <= lo):
        raise ParameterError(f"box needs lo < hi on every axis, got lo={lo} hi={hi}")
    c, e = 0.5 * (lo + hi), 0.5 * (hi - lo)
    off, shp, h, b = _target(lo, hi, voxel, band, like)

    def f(x, y, z):
        q = [np.abs(x - c[0]) - e[0], np.abs(y - c[1]) - e[1], np.abs(z - c[2]) - e[2]]
        outside = np.sqrt(sum(np.maximum(qi, 0.0) ** 2 for qi in q))
        inside = np.minimum(np.maximum(np.maximum(q[0], q[1]), q[2]), 0.0)
        return outside + inside

    return sample_function(f, off, shp, h, b)


def _segment_frame(p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, float]:
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    if length <= 0:
        raise ParameterError("the two end points must differ")
    return axis / length, length


def cylinder(
    p0,
    p1,
    radius: float,
    voxel: float = 0.2,
    band: float | None = None,
    like: LevelSet | None = None,
) -> LevelSet:
    """Solid capped cylinder from ``p0`` to ``p1`` (mm) of ``radius`` mm; exact distance."""
    p0, p1 = _vec3(p0, "p0"), _vec3(p1, "p1")
    r = _positive(radius, "radius")
    u, length = _segment_frame(p0, p1)
    lo = np.minimum(p0, p1) - r
    hi = np.maximum(p0, p1) + r
    off, shp, h, b = _target(lo, hi, voxel, band, like)
    half, mid = 0.5 * length, 0.5 * (p0 + p1)

    def f(x, y, z):
        dx, dy, dz = x - mid[0], y - mid[1], z - mid[2]
        t = dx * u[0] + dy * u[1] + dz * u[2]
        radial = np.sqrt(np.maximum(dx * dx + dy * dy + dz * dz - t * t, 0.0))
        qa, qr = np.abs(t) - half, radial - r
        return np.minimum(np.maximum(qa, qr), 0.0) + np.sqrt(
            np.maximum(qa, 0.0) ** 2 + np.maximum(qr, 0.0) ** 2
        )

    return sample_function(f, off, shp, h, b)


def halfspace(point, normal, like: LevelSet, band: float | None = None) -> LevelSet:
    """Half-space {x : (x - point)·n <= 0} (n points outside), sampled on ``like``'s box."""
    p = _vec3(point, "point")
    n = _vec3(normal, "normal")
    ln = np.linalg.norm(n)
    if ln == 0:
        raise ParameterError("normal must not be zero")
    n = n / ln
    off, shp, h, b = _target(p, p, like.voxel, band, like)
    return sample_function(
        lambda x, y, z: (x - p[0]) * n[0] + (y - p[1]) * n[1] + (z - p[2]) * n[2], off, shp, h, b
    )


def torus(
    center,
    axis,
    major: float,
    minor: float,
    voxel: float = 0.2,
    band: float | None = None,
    like: LevelSet | None = None,
) -> LevelSet:
    """Solid torus about ``axis`` through ``center``: tube radius ``minor``, ring ``major``."""
    c = _vec3(center, "center")
    a = _vec3(axis, "axis")
    if np.linalg.norm(a) == 0:
        raise ParameterError("torus axis must not be zero")
    a = a / np.linalg.norm(a)
    big, small = _positive(major, "major"), _positive(minor, "minor")
    if small >= big:
        raise ParameterError("minor radius must be below the major radius")
    ext = big + small
    off, shp, h, b = _target(c - ext, c + ext, voxel, band, like)

    def f(x, y, z):
        dx, dy, dz = x - c[0], y - c[1], z - c[2]
        t = dx * a[0] + dy * a[1] + dz * a[2]
        radial = np.sqrt(np.maximum(dx * dx + dy * dy + dz * dz - t * t, 0.0))
        return np.sqrt((radial - big) ** 2 + t * t) - small

    return sample_function(f, off, shp, h, b)


def capsule(
    p0, p1, radius: float, voxel: float = 0.2, band: float | None = None, like=None
) -> LevelSet:
    """Solid capsule (segment ``p0``–``p1`` swept by a ball of ``radius``), exact distance."""
    return capsules(np.array([[_vec3(p0, "p0"), _vec3(p1, "p1")]]), radius, voxel, band, like)


def capsules(
    segments: np.ndarray,
    radii: float | np.ndarray,
    voxel: float = 0.2,
    band: float | None = None,
    like: LevelSet | None = None,
) -> LevelSet:
    """Union of many capsules: the distance to a strut network minus the strut radius.

    Parameters
    ----------
    segments : (n, 2, 3) end points in mm.
    radii : scalar or (n,) strut radii in mm (a radius per segment allows graded lattices).
    like : sample onto this level set's box (struts outside it are clipped away).

    Each segment is rasterised into the samples of its own box grown by radius + band, so the
    cost is proportional to the struts' volume, not to the grid.
    """
    seg = np.ascontiguousarray(segments, dtype=np.float64).reshape(-1, 2, 3)
    if len(seg) == 0:
        raise ParameterError("a capsule network needs at least one segment")
    if not np.all(np.isfinite(seg)):
        raise ParameterError("segment end points must be finite")
    r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (len(seg),)).copy()
    if not np.all(r > 0):
        raise ParameterError("strut radii must be positive")
    lo = (seg.min(axis=1) - r[:, None]).min(axis=0)
    hi = (seg.max(axis=1) + r[:, None]).max(axis=0)
    off, shp, h, b = _target(lo, hi, voxel, band, like)
    out = LevelSet.empty(off, shp, h, b)
    _rasterise_capsules(out.values, off.astype(np.int64), h, b, seg, r)
    return out


@njit(cache=True, nogil=True, parallel=True)
def _rasterise_capsules(values, offset, h, band, seg, radii):  # pragma: no cover - jitted
    nx, ny, nz = values.shape
    n = seg.shape[0]
    # Threads own x-slabs (no write races); each thread visits every segment touching its slab.
    n_slabs = 8
    slab = (nx + n_slabs - 1) // n_slabs
    for s in prange(n_slabs):
        xs0 = s * slab
        xs1 = min(nx, xs0 + slab)
        for q in range(n):
            ax, ay, az = seg[q, 0, 0], seg[q, 0, 1], seg[q, 0, 2]
            bx, by, bz = seg[q, 1, 0], seg[q, 1, 1], seg[q, 1, 2]
            r = radii[q]
            reach = r + band
            i0 = max(xs0, int(np.floor((min(ax, bx) - reach) / h)) - offset[0])
            i1 = min(xs1 - 1, int(np.ceil((max(ax, bx) + reach) / h)) - offset[0])
            if i0 > i1:
                continue
            j0 = max(0, int(np.floor((min(ay, by) - reach) / h)) - offset[1])
            j1 = min(ny - 1, int(np.ceil((max(ay, by) + reach) / h)) - offset[1])
            k0 = max(0, int(np.floor((min(az, bz) - reach) / h)) - offset[2])
            k1 = min(nz - 1, int(np.ceil((max(az, bz) + reach) / h)) - offset[2])
            dx, dy, dz = bx - ax, by - ay, bz - az
            dd = dx * dx + dy * dy + dz * dz
            inv = 1.0 / dd if dd > 0 else 0.0
            for i in range(i0, i1 + 1):
                px = (offset[0] + i) * h - ax
                for j in range(j0, j1 + 1):
                    py = (offset[1] + j) * h - ay
                    for k in range(k0, k1 + 1):
                        pz = (offset[2] + k) * h - az
                        t = (px * dx + py * dy + pz * dz) * inv
                        t = min(1.0, max(0.0, t))
                        ex, ey, ez = px - t * dx, py - t * dy, pz - t * dz
                        d = np.sqrt(ex * ex + ey * ey + ez * ez) - r
                        if d < values[i, j, k]:
                            values[i, j, k] = max(d, -band)


__all__ = [
    "DTYPE",
    "box",
    "capsule",
    "capsules",
    "cylinder",
    "halfspace",
    "sample_function",
    "sphere",
    "torus",
]
