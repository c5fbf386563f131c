"""Level-set filters: rebuild (redistance), offset, smoothing.

``rebuild`` is OpenVDB's ``levelSetRebuild``: contour the zero level and rasterise the exact
distance to those triangles again, keeping the sign of the input. It turns any field whose zero
level is the wanted surface (a min/max of distances, a smoothed field, an interpolated label
mask, a TPMS expression) into a true signed distance within the band, and it widens the band.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange
from scipy import ndimage

from ..errors import ParameterError
from .levelset import DTYPE, LevelSet, check_grid_memory, resize


def _grown_box(ls: LevelSet, grow_mm: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    pad = int(np.ceil(max(grow_mm, 0.0) / ls.voxel))
    return ls.offset - pad, tuple(int(s + 2 * pad) for s in ls.shape)  # type: ignore[return-value]


@njit(cache=True, nogil=True, parallel=True)
def _signed_offset(d2, bb, shape, h, band, src, off, shift, clamp):  # pragma: no cover - jitted
    """In place: squared distances in voxels² (flat, box ``shape``) → mm, clamped to ``band``
    (exactly ``band`` where the value is ``bb``, the band² band_distance leaves where nothing
    is within the band); negated where ``src`` (whose sample [0, 0, 0] is the box's ``off``;
    outside its box: background, outside) is negative; minus ``shift``; clipped to
    ±``clamp``. Float32 arithmetic after the square root."""
    mx, my, mz = shape[0], shape[1], shape[2]
    nx, ny, nz = src.shape
    ox, oy, oz = off[0], off[1], off[2]
    for x in prange(mx):
        i = x - ox
        for y in range(my):
            j = y - oy
            row = (x * my + y) * mz
            inside_row = 0 <= i < nx and 0 <= j < ny
            for z in range(mz):
                q = d2[row + z]
                d = band if q >= bb else min(np.float32(math.sqrt(q) * h), band)
                k = z - oz
                if inside_row and 0 <= k < nz and src[i, j, k] < 0:
                    d = -d
                d = d - shift
                d2[row + z] = min(max(d, -clamp), clamp)


def rebuild(
    ls: LevelSet,
    band: float | None = None,
    box: tuple[np.ndarray, tuple[int, int, int]] | None = None,
    *,
    shift: float = 0.0,
    clamp: float | None = None,
) -> LevelSet:
    """Exact signed distance (mm, negative inside) to the zero level of ``ls`` within ``band``.

    Parameters
    ----------
    ls : any field whose zero level is the surface and whose sign is right.
    band : new half-width in mm (default: keep ``ls.band``). The box grows by the extra band.
    box : (offset, shape) to compute on instead (the whole surface of ``ls`` is still used,
        so the values equal those of the full rebuild there: used to patch a region).
    shift, clamp : mm; return the distance minus ``shift``, clipped to ±``clamp`` (default
        the band), in the same pass: the surface offset by ``-shift`` (the clearance), with
        band ``clamp``.
    """
    from .closest_point import band_distance
    from .volume_to_mesh import levelset_to_mesh

    new_band = ls.band if band is None else float(band)
    if not new_band > 0:
        raise ParameterError(f"band must be positive, got {band}")
    out_band = new_band if clamp is None else float(clamp)
    offset, shape = _grown_box(ls, new_band - ls.band) if box is None else box
    check_grid_memory(shape)
    if ls.is_empty:
        return LevelSet.empty(offset, shape, ls.voxel, out_band)
    mesh = levelset_to_mesh(ls)
    d2 = band_distance(mesh.vertices, mesh.faces, offset, shape, ls.voxel, new_band, squared=True)
    off = np.asarray(ls.offset) - np.asarray(offset)
    b = float(new_band) / float(ls.voxel)
    bb = np.float32(b * b)  # what band_distance leaves where nothing is within the band
    _signed_offset(d2, bb, np.asarray(shape, np.int64), float(ls.voxel), np.float32(new_band),
                   ls.values, off, np.float32(shift), np.float32(out_band))  # fmt: skip
    return LevelSet(d2.reshape(shape), np.asarray(offset).copy(), ls.voxel, out_band)


def redistance(ls: LevelSet) -> LevelSet:
    """Restore |∇f| = 1 within the band (same band, same box)."""
    return rebuild(ls)


def offset(ls: LevelSet, distance: float) -> LevelSet:
    """Grow (``distance`` > 0) or shrink (< 0) the solid by ``distance`` mm.

    Exact: when the band is narrower than ``|distance|`` plus the band wanted afterwards, the
    input is first rebuilt with a band wide enough, so nothing is silently truncated.
    """
    d = float(distance)
    if not np.isfinite(d):
        raise ParameterError(f"offset distance must be finite, got {distance!r}")
    if d == 0:
        return ls.copy()
    need = abs(d) + ls.band
    src = rebuild(ls, band=need) if ls.band < need - 1e-9 else ls
    grown = resize(src, *_grown_box(src, d)) if d > 0 else src
    vals = grown.values - DTYPE(d)
    np.clip(vals, -ls.band, ls.band, out=vals)
    return LevelSet(vals, grown.offset, ls.voxel, ls.band)


def smooth(ls: LevelSet, sigma_mm: float, *, redistance_after: bool = True) -> LevelSet:
    """Gaussian smoothing of the surface with standard deviation ``sigma_mm`` (mm).

    The band must exceed ~2 sigma so that the kernel sees a distance, not the clamp; the input
    is rebuilt wider first if needed. The result is rebuilt to a true distance by default.
    """
    s = float(sigma_mm)
    if not np.isfinite(s) or s < 0:
        raise ParameterError(f"smoothing sigma must be >= 0 mm, got {sigma_mm!r}")
    if s == 0:
        return ls.copy()
    need = 2.5 * s + ls.band
    src = rebuild(ls, band=need) if ls.band < need - 1e-9 else ls
    vals = ndimage.gaussian_filter(src.values, sigma=s / ls.voxel, mode="nearest")
    out = LevelSet(vals, src.offset, ls.voxel, src.band)
    return rebuild(out, band=ls.band) if redistance_after else out
