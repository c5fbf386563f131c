"""Finishing one scaffold body: fuse its flanges, apply the clearance, drop specks.

    solid = drop_small( clearance( crop( body ∪ plates ) ) )

Every step is local: a sample of the result depends only on the inputs within a fixed radius
(the rebuild's band plus a cell for the clearance, the speck size for the speck test). So when
only the flanges change, :func:`finish_body` recomputes the box around the plates that changed
(old and new) and keeps the previous result everywhere else, and the result is byte-identical
to finishing from scratch (the workflow tests compare both). That is what makes a flange edit
cost a flange, not a scaffold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from ..kernel import composite
from ..kernel.components import min_samples, small_component_mask
from ..kernel.levelset import LevelSet, resize
from .clearance import apply_clearance
from .flanges import Flange

Box = tuple[np.ndarray, np.ndarray]  # lattice index bounds [lo, hi)


@dataclass
class FinishedBody:
    """A finished body and what an edit of its flanges needs to patch it."""

    solid: LevelSet  # final solid scaffold (flanges fused, clearance, specks dropped)
    region: LevelSet | None  # union of the flanges' solid regions (kept solid when porous)
    cleared: LevelSet  # the solid before specks were dropped
    body: LevelSet  # the input body
    body_box: Box | None  # index bounds of the body's inside samples
    crop: Box  # the box body ∪ plates was cropped to before the clearance
    flanges: tuple[Flange, ...]
    clearance_mm: float
    min_fragment_mm3: float
    patched: Box | None = None  # the box recomputed by the last incremental update


def min_fragment(voxel: float) -> float:
    """Specks below this volume (mm³) are dropped: a 1 mm ball, or 8 samples."""
    return max(np.pi / 6.0, 8 * voxel**3)


def _inside_box(ls: LevelSet, below: float = 0.0) -> Box | None:
    """Index bounds of the samples with value < ``below`` (default: the inside), or None."""
    return ls.index_bounds(below)


def _join(boxes: list[Box | None]) -> Box | None:
    boxes = [b for b in boxes if b is not None]
    if not boxes:
        return None
    return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)


def _grid_box(ls: LevelSet) -> Box:
    return ls.offset.copy(), ls.offset + np.asarray(ls.shape)


def _crop_box(body: LevelSet, body_box: Box | None, plates: list[LevelSet]) -> Box:
    """What ``crop_to_inside(body ∪ plates)`` keeps, from the inside boxes alone."""
    inside = _join([body_box, *(_inside_box(p) for p in plates)])
    grids = _join([_grid_box(body), *(_grid_box(p) for p in plates)])
    assert inside is not None and grids is not None
    pad = int(np.ceil(body.band / body.voxel)) + 2
    lo = np.maximum(inside[0] - pad, grids[0])
    hi = np.minimum(inside[1] - 1 + pad + 1, grids[1])
    return lo, hi


def _fused_on(body: LevelSet, plates: list[LevelSet], crop: Box, box: Box) -> LevelSet:
    """(body ∪ plates) cropped to ``crop``, on index box ``box`` (background outside crop)."""
    lo, hi = np.maximum(box[0], crop[0]), np.minimum(box[1], crop[1])
    shape = tuple(int(x) for x in np.maximum(hi - lo, 1))
    fused = composite.union_all([body, *plates], box=(lo, shape))
    full = tuple(int(x) for x in box[1] - box[0])
    if shape == full and np.array_equal(lo, box[0]):
        return fused
    return resize(fused, box[0], full)


def finish_body(
    body: LevelSet,
    flanges: list[Flange],
    clearance_mm: float,
    *,
    prev: FinishedBody | None = None,
) -> FinishedBody:
    """Fuse ``flanges`` into ``body``, apply ``clearance_mm`` and drop specks (see module doc).

    ``prev``: the same body finished with other flanges; only the boxes of the flanges that
    differ are recomputed. Anything else that differs (the body, the clearance) starts over.
    """
    plates = [f.plate for f in flanges]
    frag = min_fragment(body.voxel)
    region = composite.union_all([f.solid_region for f in flanges]) if flanges else None
    same_base = (
        prev is not None
        and prev.body is body
        and prev.clearance_mm == clearance_mm
        and prev.min_fragment_mm3 == frag
    )
    body_box = prev.body_box if same_base else _inside_box(body)
    crop = _crop_box(body, body_box, plates)

    def done(solid: LevelSet, cleared: LevelSet, patched: Box | None = None) -> FinishedBody:
        return FinishedBody(
            solid, region, cleared, body, body_box, crop, tuple(flanges), clearance_mm, frag,
            patched,
        )  # fmt: skip

    if not same_base:
        cleared = apply_clearance(_fused_on(body, plates, crop, crop), clearance_mm)
        small, n = small_component_mask(cleared.values < 0, min_samples(frag, body.voxel))
        solid = cleared  # shared when there is no speck (neither is ever changed in place)
        if n:
            solid = cleared.copy()
            solid.values[small] = np.float32(solid.band)
        return done(solid, cleared)
    assert prev is not None
    return done(*_patch(prev, body, flanges, plates, crop))


def _patch(prev: FinishedBody, body, flanges, plates, crop) -> tuple:
    """(solid, cleared, patched box) for new flanges on the body of ``prev``."""
    old = {id(f): f for f in prev.flanges}
    new = {id(f): f for f in flanges}
    changed = [f for k, f in old.items() if k not in new] + [
        f for k, f in new.items() if k not in old
    ]
    h = body.voxel
    # the cleared grid's box: the crop box grown as the clearance's rebuild grows it
    grow = prev.cleared.offset - prev.crop[0]
    out_box = (crop[0] + grow, crop[1] - grow)
    out_shape = tuple(int(x) for x in out_box[1] - out_box[0])
    cleared = resize(prev.cleared, out_box[0], out_shape)
    shared = prev.solid is prev.cleared  # no speck was dropped: one grid for both
    solid = cleared if shared else resize(prev.solid, out_box[0], out_shape)
    # a plate differs from the background only where its value is below the band
    dirty = _join([_inside_box(f.plate, f.plate.band) for f in changed])
    if dirty is None:  # no flange changed, or only plates that are background everywhere
        return solid, cleared, None
    # samples whose cleared value can change: within the rebuild's reach of a changed plate.
    # Where the crop box moved, the samples entering or leaving it are far-field (the crop
    # keeps the band + 2 samples around the inside), so they hold the background either way.
    reach = int(np.ceil((prev.cleared.band + abs(prev.clearance_mm)) / h)) + 3
    r_lo = np.maximum(dirty[0] - reach, out_box[0])
    r_hi = np.minimum(dirty[1] + reach, out_box[1])
    if np.any(r_hi <= r_lo):
        return solid, cleared, None
    src = (r_lo - reach, r_hi + reach)
    r_shape = tuple(int(x) for x in r_hi - r_lo)
    win = apply_clearance(_fused_on(body, plates, crop, src), prev.clearance_mm, (r_lo, r_shape))
    sl = tuple(
        slice(int(a - o), int(b - o)) for a, b, o in zip(r_lo, r_hi, out_box[0], strict=True)
    )
    cleared.values[sl] = win.values
    # specks: exact for every sample within the speck size of the recomputed box
    n_min = min_samples(prev.min_fragment_mm3, h)
    s_lo = np.maximum(r_lo - n_min, out_box[0]) - out_box[0]
    s_hi = np.minimum(r_hi + n_min, out_box[1]) - out_box[0]
    small, n = small_component_mask(cleared.values < 0, n_min, (s_lo, s_hi))
    ssl = tuple(slice(int(a), int(b)) for a, b in zip(s_lo, s_hi, strict=True))
    if shared and n:
        solid = cleared.copy()
    if not shared or n:
        _specks_dropped(solid.values[ssl], cleared.values[ssl], small[ssl], np.float32(solid.band))
    return solid, cleared, (r_lo, r_hi)


@njit(cache=True, parallel=True)
def _specks_dropped(solid, cleared, small, band):  # pragma: no cover - jitted
    """solid = band where ``small`` else cleared, on (views of) one region."""
    nx, ny, nz = solid.shape
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                solid[i, j, k] = band if small[i, j, k] else cleared[i, j, k]
