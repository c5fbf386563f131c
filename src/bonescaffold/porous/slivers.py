"""Remove the unprintable slivers a pattern leaves where the solid's surface cuts it.

With an open boundary (the pattern simply cut at the solid's surface, as in the paper) a
strut or a sheet that grazes the surface leaves a lens-shaped piece far thinner than any
nozzle can lay down, and a strut cut near its end leaves a thin tail. This module removes
exactly those: every part of the pattern near the solid's surface that no ball of diameter
``min_feature_mm`` fits in (a morphological opening, restricted to the boundary zone so the
designed interior is never touched).

Method
------
With ``r = min_feature / 2``, the *centres* are the samples whose pattern value is at most
``-(r - h/2)`` (a ball of radius ``r`` fits there up to half a voxel of sampling); the pattern
is a true distance inside (a union of capsules or a sheet ``|D| - t/2``, intersected with
the solid: inside an intersection the depth is the smaller of the two depths), so the
value is the depth. A pattern sample near the surface is kept where a centre lies within
``R = r + 3h/2`` (the reach of a ball's centre plus the sampling slack, so a part thicker than
the minimum is left exactly as it was), and everywhere in the zone the field becomes
``max(value, distance to the nearest centre - R)``: continuous, so the cut of a sliver's tail
is a rounded end, not a staircase.

Conventions: millimetres, level sets negative inside.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import ParameterError
from ..kernel.levelset import DTYPE, LevelSet


@njit(cache=True, nogil=True, parallel=True)
def _open_near_surface(values, solid, depth_c, reach, zone, h, band, out):  # pragma: no cover
    """out = max(values, dist(centre) - reach) where values < 0 and solid > -zone (mm)."""
    nx, ny, nz = values.shape
    m = int(np.ceil(reach / h))
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                v = values[i, j, k]
                out[i, j, k] = v
                if v >= 0 or solid[i, j, k] <= -zone:
                    continue
                best = reach * reach * 4.0 + 1.0
                for di in range(-m, m + 1):
                    a = i + di
                    if a < 0 or a >= nx:
                        continue
                    for dj in range(-m, m + 1):
                        b = j + dj
                        if b < 0 or b >= ny:
                            continue
                        for dk in range(-m, m + 1):
                            c = k + dk
                            if c < 0 or c >= nz:
                                continue
                            if values[a, b, c] <= -depth_c:
                                d2 = (di * di + dj * dj + dk * dk) * h * h
                                if d2 < best:
                                    best = d2
                w = np.sqrt(best) - reach
                if w > v:
                    out[i, j, k] = min(w, band)


def remove_slivers(pattern: LevelSet, solid: LevelSet, min_feature_mm: float) -> LevelSet:
    """The pattern without the parts near the solid's surface thinner than ``min_feature_mm``.

    Parameters
    ----------
    pattern : the confined pattern (mm, negative inside) on the solid's lattice and box.
    solid : the solid it is confined to (same lattice and box).
    min_feature_mm : the thinnest printable strut or wall, mm (the nozzle); 0 keeps all.

    Returns
    -------
    LevelSet
        A new level set on the same box; samples deeper than two reaches inside the solid
        keep their values exactly.
    """
    if pattern.shape != solid.shape or not np.array_equal(pattern.offset, solid.offset):
        raise ParameterError("remove_slivers needs the pattern on the solid's box")
    if not (np.isfinite(min_feature_mm) and min_feature_mm >= 0):
        raise ParameterError(
            f"min_feature_mm must be a number of mm >= 0, got {min_feature_mm!r}",
            key="min_feature_mm",
        )
    if min_feature_mm == 0:
        return pattern.copy()
    h = pattern.voxel
    r = 0.5 * float(min_feature_mm)
    depth_c = max(r - 0.5 * h, 0.25 * h)
    reach = depth_c + 2.0 * h
    # a sliver touches the surface and is thinner than 2r: all of it within 2r of the surface;
    # what decides it lies within one more reach
    zone = 2.0 * r + reach + h
    out = np.empty_like(pattern.values)
    _open_near_surface(
        pattern.values, solid.values, DTYPE(depth_c), DTYPE(reach), DTYPE(zone), DTYPE(h),
        DTYPE(pattern.band), out,
    )  # fmt: skip
    return LevelSet(out, pattern.offset.copy(), h, pattern.band)


__all__ = ["remove_slivers"]
