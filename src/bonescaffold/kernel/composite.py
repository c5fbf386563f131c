"""CSG of level sets on one lattice: union, intersection, difference.

Because every grid lies on the same world lattice, a Boolean is an index-slice min/max on the
overlap of the two boxes and a copy elsewhere: no resampling, no seams. Results are exact
distances where the inputs are, except near the intersection curve of the two surfaces, where
min/max give a bound (|f| too small on one side); :func:`bonescaffold.kernel.filter.rebuild`
restores a true distance where an operation needs one (offsets).
"""

from __future__ import annotations

from functools import reduce

import numpy as np
from numba import njit, prange

from .levelset import LevelSet, overlap_slices, resize

_MIN, _MAX, _MAX_NEG = 0, 1, 2


@njit(cache=True, nogil=True, parallel=True)
def _combine(out, b, op, band):  # pragma: no cover - jitted
    """out = clamp(op(out, b), ±band) in place: op min, max or max(out, −b); one pass."""
    nx, ny, nz = out.shape
    for i in prange(nx):
        for j in range(ny):
            o = out[i, j]
            r = b[i, j]
            for k in range(nz):
                x = o[k]
                y = r[k]
                if op == _MAX_NEG:
                    y = -y
                if op == _MIN:
                    v = x if x < y else y
                else:
                    v = x if x > y else y
                o[k] = min(max(v, -band), band)


def _into(out: LevelSet, b: LevelSet, op: int, band: float) -> None:
    sl = overlap_slices(out, b)
    if sl is not None:
        _combine(out.values[sl[0]], b.values[sl[1]], op, np.float32(band))


def _common_band(a: LevelSet, b: LevelSet) -> float:
    return min(a.band, b.band)


def union(a: LevelSet, b: LevelSet) -> LevelSet:
    """A ∪ B = min(a, b). The result box is the bounding box of both boxes."""
    lo = np.minimum(a.offset, b.offset)
    hi = np.maximum(a.offset + a.shape, b.offset + b.shape)
    band = _common_band(a, b)
    out = resize(a, lo, tuple(int(x) for x in hi - lo))
    _into(out, b, _MIN, band)
    if band < out.band:  # (samples outside b's box still carry a's wider band)
        np.clip(out.values, -band, band, out=out.values)
    out.band = band
    return out


def union_all(
    grids: list[LevelSet], box: tuple[np.ndarray, tuple[int, int, int]] | None = None
) -> LevelSet:
    """Union of several level sets (one allocation for the result box).

    ``box``: (offset, shape) to compute on instead of the grids' bounding box (what falls
    outside it is cut away), e.g. a small window of a few large grids.
    """
    if not grids:
        raise ValueError("union_all needs at least one level set")
    if box is None:
        lo = np.min([g.offset for g in grids], axis=0)
        shape = tuple(int(x) for x in np.max([g.offset + g.shape for g in grids], axis=0) - lo)
    else:
        lo, shape = np.asarray(box[0], dtype=np.int64), tuple(int(x) for x in box[1])
    band = min(g.band for g in grids)
    out = LevelSet.empty(lo, shape, grids[0].voxel, band)
    for g in grids:
        _into(out, g, _MIN, band)
    return out


def intersection(a: LevelSet, b: LevelSet) -> LevelSet:
    """A ∩ B = max(a, b). The result box is the overlap of the boxes (grown by nothing):
    outside either box the field is background (+band), so nothing is lost."""
    band = _common_band(a, b)
    sl = overlap_slices(a, b)
    if sl is None:
        return LevelSet.empty(a.offset, (2, 2, 2), a.voxel, band)
    va, vb = a.values[sl[0]], b.values[sl[1]]
    offset = a.offset + np.array([s.start for s in sl[0]])
    vals = np.maximum(va, vb)
    np.clip(vals, -band, band, out=vals)
    return LevelSet(vals, offset, a.voxel, band)


def difference(a: LevelSet, b: LevelSet) -> LevelSet:
    """A − B = max(a, −b). The result keeps a's box."""
    band = _common_band(a, b)
    out = a.copy()
    _into(out, b, _MAX_NEG, band)
    if band < out.band:
        np.clip(out.values, -band, band, out=out.values)
    out.band = band
    return out


def intersection_all(grids: list[LevelSet]) -> LevelSet:
    return reduce(intersection, grids)


def crop_to_inside(ls: LevelSet, margin_voxels: int = 2) -> LevelSet:
    """Shrink the box to the inside samples plus the band (and ``margin_voxels``)."""
    box = ls.inside_bounds()
    if box is None:
        return LevelSet.empty(ls.offset, (2, 2, 2), ls.voxel, ls.band)
    pad = int(np.ceil(ls.band / ls.voxel)) + margin_voxels
    lo = np.round(box[0] / ls.voxel).astype(np.int64) - pad
    hi = np.round(box[1] / ls.voxel).astype(np.int64) + pad + 1
    lo = np.maximum(lo, ls.offset)
    hi = np.minimum(hi, ls.offset + ls.shape)
    return resize(ls, lo, tuple(int(x) for x in hi - lo))
