"""Finishing one scaffold body: fuse its flanges, apply the clearance, make it one shell.

    solid = single_shell( clearance( crop( body ∪ plates ) ) )

The clearance can cut thin necks and leave pieces, a plate can miss its body: the last step
keeps the largest inside component and fills closed voids (:mod:`..kernel.single_shell`), so
the body meshes into exactly one shell and no loose sliver reaches the printer.

The first two steps are local: a sample of the cleared field depends only on the inputs within
a fixed radius (the rebuild's band plus a cell). So when only the flanges change,
:func:`finish_body` recomputes the cleared field in the box around the plates that changed
(old and new), keeps the previous one everywhere else (the samples the last step changed put
back), and runs the last step, which is one pass over the grid, on the whole; the result is
byte-identical to finishing from scratch (the workflow tests compare both). That is what makes
a flange edit cost a flange, not a scaffold. The same holds when the body itself changes in
one place (a guide curve moved): the box of the samples that differ is patched, unless it is
most of the body (an approach or convexity edit), where starting over is cheaper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from ..kernel import composite
from ..kernel.levelset import LevelSet, resize
from ..kernel.single_shell import ShellFix, single_shell
from .clearance import apply_clearance
from .flanges import Flange

Box = tuple[np.ndarray, np.ndarray]  # lattice index bounds [lo, hi)


@dataclass
class FinishedBody:
    """A finished body and what an edit of its flanges needs to patch it."""

    solid: LevelSet  # final solid scaffold (flanges fused, clearance, one shell)
    region: LevelSet | None  # the flanges' solid regions ∩ the solid (kept solid when porous)
    fixed: np.ndarray  # (k, 3) lattice indices of the samples changed to make one shell
    fixed_values: np.ndarray  # (k,) their values before (the cleared field)
    body: LevelSet  # the input body
    body_box: Box | None  # index bounds of the body's inside samples
    crop: Box  # the box body ∪ plates was cropped to before the clearance
    flanges: tuple[Flange, ...]
    clearance_mm: float
    islands: int = 0  # inside components dropped by the last step
    island_samples: int = 0
    voids: int = 0  # closed voids filled
    void_samples: int = 0
    patched: Box | None = None  # the box recomputed by the last incremental update

    @property
    def islands_mm3(self) -> float:
        """Volume of the dropped islands (samples · h³)."""
        return self.island_samples * float(self.solid.voxel) ** 3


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
    region = composite.union_all([f.solid_region for f in flanges]) if flanges else None
    same_rules = prev is not None and prev.clearance_mm == clearance_mm
    same_base = same_rules and prev.body is body
    body_box = prev.body_box if same_base else _inside_box(body)
    crop = _crop_box(body, body_box, plates)
    changed = None  # the box of the body's samples that differ from the previous body's
    if same_rules and not same_base and body_box is not None and prev.body_box is not None:
        changed = _changed_box(prev.body, body)
        dirty = _join([_plate_box(f) for f in _moved(prev.flanges, flanges)] + [changed])
        if dirty is None:
            same_base = True
        else:  # the box the patch would recompute
            r = _reach(prev)
            window = (np.maximum(dirty[0] - r, crop[0]), np.minimum(dirty[1] + r, crop[1]))
            same_base = _volume(window) <= PATCH_SHARE * _volume(crop)

    def done(solid: LevelSet, fix: ShellFix, patched: Box | None = None) -> FinishedBody:
        # the part kept solid is the finished body's: the clearance applies to it too
        kept = None if region is None else composite.intersection(region, solid)
        return FinishedBody(
            solid, kept, fix.index + solid.offset, fix.former, body, body_box, crop,
            tuple(flanges), clearance_mm, fix.islands, fix.island_samples, fix.voids,
            fix.void_samples, patched,
        )  # fmt: skip

    if not same_base:
        cleared = apply_clearance(_fused_on(body, plates, crop, crop), clearance_mm)
        return done(cleared, single_shell(cleared))
    assert prev is not None
    return _patch(prev, body, flanges, plates, crop, changed, done)


#: a changed body is patched when the box it recomputes (its changed samples' and moved
#: plates' box grown by the reach) is at most this share of the crop box; beyond, starting
#: over is as fast (measured: 0.4 of the box patched in 0.85 of the time, 0.67 in the same)
PATCH_SHARE = 0.5


def _moved(old_flanges, new_flanges) -> list[Flange]:
    """The flanges in one list and not the other (by identity: an unchanged flange stage
    hands back the same object)."""
    old = {id(f): f for f in old_flanges}
    new = {id(f): f for f in new_flanges}
    return [f for k, f in old.items() if k not in new] + [f for k, f in new.items() if k not in old]


def _plate_box(f: Flange) -> Box | None:
    """Where a plate differs from the background: its values below the band."""
    return _inside_box(f.plate, f.plate.band)


def _reach(prev: FinishedBody) -> int:
    """Samples (a margin over the rebuild's band and the clearance) within which a change of
    the fused field can change the cleared one."""
    return int(np.ceil((prev.solid.band + abs(prev.clearance_mm)) / prev.solid.voxel)) + 3


def _volume(box: Box) -> float:
    return float(np.prod(np.maximum(box[1] - box[0], 0)))


def _changed_box(a: LevelSet, b: LevelSet) -> Box | None:
    """Index bounds [lo, hi) of the samples where ``a`` and ``b`` differ (background +band
    outside each grid), or None."""
    lo = np.minimum(a.offset, b.offset)
    hi = np.maximum(a.offset + np.asarray(a.shape), b.offset + np.asarray(b.shape))
    rows = _diff_rows(
        a.values, a.offset - lo, b.values, b.offset - lo, hi - lo,
        np.float32(a.band), np.float32(b.band),
    )  # fmt: skip
    hit = np.flatnonzero(rows[:, 1] >= 0)
    if len(hit) == 0:
        return None
    r = rows[hit]
    return (
        lo + np.array([hit[0], r[:, 0].min(), r[:, 2].min()]),
        lo + np.array([hit[-1], r[:, 1].max(), r[:, 3].max()]) + 1,
    )


@njit(cache=True, nogil=True, parallel=True)
def _diff_rows(av, ao, bv, bo, shape, aband, bband):  # pragma: no cover - jitted
    """Per x index of the union box: (j_lo, j_hi, k_lo, k_hi) of the samples where the two
    grids differ (j_hi = -1 where none)."""
    rows = np.empty((shape[0], 4), dtype=np.int64)
    for i in prange(shape[0]):
        jl, jh, kl, kh = shape[1], -1, shape[2], -1
        ia, ib = i - ao[0], i - bo[0]
        for j in range(shape[1]):
            ja, jb = j - ao[1], j - bo[1]
            for k in range(shape[2]):
                ka, kb = k - ao[2], k - bo[2]
                x = aband
                if 0 <= ia < av.shape[0] and 0 <= ja < av.shape[1] and 0 <= ka < av.shape[2]:
                    x = av[ia, ja, ka]
                y = bband
                if 0 <= ib < bv.shape[0] and 0 <= jb < bv.shape[1] and 0 <= kb < bv.shape[2]:
                    y = bv[ib, jb, kb]
                if x != y:
                    jl, jh = min(jl, j), max(jh, j)
                    kl, kh = min(kl, k), max(kh, k)
        rows[i, 0], rows[i, 1], rows[i, 2], rows[i, 3] = jl, jh, kl, kh
    return rows


def _patch(prev: FinishedBody, body, flanges, plates, crop, changed: Box | None, done):
    """``done(solid, fix, patched box)`` for new flanges on the body of ``prev``, or on a body
    that differs from it only in the box ``changed``."""
    moved = _moved(prev.flanges, flanges)
    # the cleared grid's box: the crop box grown as the clearance's rebuild grows it
    grow = prev.solid.offset - prev.crop[0]
    out_box = (crop[0] + grow, crop[1] - grow)
    out_shape = tuple(int(x) for x in out_box[1] - out_box[0])
    # the previous cleared field on the new box: its solid with the fixed samples put back.
    # The samples entering or leaving the box where it moved are far field (the crop keeps
    # the band + 2 samples around the inside), so they hold the background either way.
    work = resize(prev.solid, out_box[0], out_shape)
    local = prev.fixed - out_box[0]
    held = np.all((local >= 0) & (local < np.asarray(out_shape)), axis=1)
    local, held_values = local[held], prev.fixed_values[held]
    # a plate differs from the background only where its value is below the band
    dirty = _join([_plate_box(f) for f in moved] + [changed])
    # samples whose cleared value can change: within the rebuild's reach of a changed plate
    reach = _reach(prev)
    if dirty is not None:
        r_lo = np.maximum(dirty[0] - reach, out_box[0])
        r_hi = np.minimum(dirty[1] + reach, out_box[1])
    if dirty is None or np.any(r_hi <= r_lo):  # nothing changed that the body sees
        fix = ShellFix(local, held_values, prev.islands, prev.island_samples, prev.voids,
                       prev.void_samples)  # fmt: skip
        return done(work, fix)
    work.values[tuple(local.T)] = held_values
    src = (r_lo - reach, r_hi + reach)
    r_shape = tuple(int(x) for x in r_hi - r_lo)
    win = apply_clearance(_fused_on(body, plates, crop, src), prev.clearance_mm, (r_lo, r_shape))
    sl = tuple(
        slice(int(a - o), int(b - o)) for a, b, o in zip(r_lo, r_hi, out_box[0], strict=True)
    )
    work.values[sl] = win.values
    return done(work, single_shell(work), (r_lo, r_hi))
