"""Surgical approach (paper A.2.2, Eq. A2): solid scaffold = envelope − shadow of the bone.

The paper's "projected ROI mesh" (first hits of rays cast along the approach, a fabric draped
over the bone) bounds the bone swept along the insertion direction d: the shadow
``S = {b + t·d : b in bone, t >= 0}``. Every point of ``envelope − S`` can travel back along −d
without meeting bone, so the scaffold slides in unobstructed; undercuts and the islands they
would cut off disappear by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..errors import ParameterError
from ..kernel import composite
from ..kernel.components import drop_small_components, min_samples, small_component_mask
from ..kernel.levelset import LevelSet, resize
from ..kernel.sweep import sweep
from .frame import Frame, approach_direction


class ApproachParams(BaseModel):
    """One surgical approach: angle about the ROI axis and elevation out of that plane (deg)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    angle_deg: float = Field(0.0, description="0..360 about the axis from the reference e1")
    elevation_deg: float = Field(0.0, ge=-89.0, le=89.0)

    @field_validator("angle_deg", "elevation_deg")
    @classmethod
    def _finite(cls, v):
        if not np.isfinite(v):
            raise ValueError(f"approach angles must be finite degrees, got {v}")
        return float(v)

    @field_validator("angle_deg")
    @classmethod
    def _range(cls, v):
        if not 0.0 <= v <= 360.0:
            raise ValueError(f"approach angle must be within 0..360 degrees, got {v}")
        return v

    def direction(self, frame: Frame) -> np.ndarray:
        return approach_direction(frame, self.angle_deg, self.elevation_deg)


def shadow(bone: LevelSet, direction: np.ndarray, box) -> LevelSet:
    """The bone swept along the insertion ``direction``, on ``box`` (a level set's index box
    or (offset, shape)), mm, negative inside.

    The sweep reads the bone grid in place and marches only the lines that reach ``box``.
    On smooth bone it is within a few hundredths of a voxel of the exact shadow, and within a
    quarter voxel along swept sharp edges (:mod:`~..kernel.sweep`). No margin is added here:
    the clearance step sets the scaffold back from every surface.
    """
    return sweep(bone, direction, box=box)


@njit(cache=True, nogil=True, parallel=True)
def _reach_rows(env, sa, sb, mask, rows):  # pragma: no cover - jitted
    """Per i: inside counts of env − sa and env − sb, and the j, k bounds of their union, in
    ``rows[i] = (count_a, count_b, j_lo, j_hi, k_lo, k_hi)`` (j_hi = -1 where empty); the
    union's inside samples in ``mask``."""
    nx, ny, nz = env.shape
    for i in prange(nx):
        na = 0
        nb = 0
        jl, jh, kl, kh = ny, -1, nz, -1
        for j in range(ny):
            for k in range(nz):
                a = False
                b = False
                if env[i, j, k] < 0.0:
                    a = sa[i, j, k] > 0.0
                    b = sb[i, j, k] > 0.0
                    na += a
                    nb += b
                    if a or b:
                        jl = min(jl, j)
                        jh = max(jh, j)
                        kl = min(kl, k)
                        kh = max(kh, k)
                mask[i, j, k] = a or b
        rows[i, 0] = na
        rows[i, 1] = nb
        rows[i, 2] = jl
        rows[i, 3] = jh
        rows[i, 4] = kl
        rows[i, 5] = kh


@njit(cache=True, nogil=True, parallel=True)
def _kept_rows(mask, small, rows):  # pragma: no cover - jitted
    """rows[i, 2:6] = the j, k bounds of ``mask & ~small`` (j_hi = -1 where empty)."""
    nx, ny, nz = mask.shape
    for i in prange(nx):
        jl, jh, kl, kh = ny, -1, nz, -1
        for j in range(ny):
            for k in range(nz):
                if mask[i, j, k] and not small[i, j, k]:
                    jl = min(jl, j)
                    jh = max(jh, j)
                    kl = min(kl, k)
                    kh = max(kh, k)
        rows[i, 2] = jl
        rows[i, 3] = jh
        rows[i, 4] = kl
        rows[i, 5] = kh


def _row_bounds(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    hit = np.flatnonzero(rows[:, 3] >= 0)
    if len(hit) == 0:
        return None
    r = rows[hit]
    lo = np.array([hit[0], r[:, 2].min(), r[:, 4].min()])
    hi = np.array([hit[-1], r[:, 3].max(), r[:, 5].max()])
    return lo, hi


def covers_box(ls: LevelSet, offset: np.ndarray, shape: tuple[int, int, int]) -> bool:
    """Whether the grid of ``ls`` holds every sample of the index box (offset, shape).

    Parameters
    ----------
    ls : LevelSet
        The level set whose grid is tested.
    offset : (3,) int array
        The box's first sample, in lattice indices (as ``ls.offset``).
    shape : tuple of 3 int
        The box's sample counts.

    Returns
    -------
    bool
        True when the box lies within ``ls``'s index box (a view of ``ls.values`` can hold it).
    """
    lo = np.asarray(offset) - ls.offset
    return bool(np.all(lo >= 0) and np.all(lo + np.asarray(shape) <= np.asarray(ls.shape)))


def on_box(ls: LevelSet, offset: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """``ls``'s values on the index box (offset, shape): a view when ``ls`` covers it, else a
    resampled copy (background outside ``ls``)."""
    if covers_box(ls, offset, shape):
        lo = np.asarray(offset) - ls.offset
        hi = lo + np.asarray(shape)
        return ls.values[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    return resize(ls, offset, shape).values


def reach_box(
    envelope: LevelSet, shadows: list[LevelSet], min_fragment_mm3: float = 0.0
) -> tuple[tuple[np.ndarray, tuple[int, int, int]] | None, list[int]]:
    """The index box (offset, shape) holding every approach's reach, envelope − shadow, with
    its band; and each reach's inside sample count. ``None`` when no approach reaches any.

    Everything a scaffold body can be lies in that box, usually a fraction of the cylinder's.
    Pieces of the reaches' union below ``min_fragment_mm3`` are left out of the box: every
    body piece inside one is smaller still, and is dropped as a speck.
    """
    if not 1 <= len(shadows) <= 2:
        raise ParameterError(f"one or two shadows, got {len(shadows)}")
    views = [on_box(s, envelope.offset, envelope.shape) for s in shadows]
    rows = np.empty((envelope.shape[0], 6), dtype=np.int64)
    mask = np.empty(envelope.shape, dtype=np.bool_)
    _reach_rows(envelope.values, views[0], views[-1], mask, rows)
    counts = [int(rows[:, 0].sum()), int(rows[:, 1].sum())][: len(shadows)]
    bounds = _row_bounds(rows)
    if bounds is not None and min_fragment_mm3 > 0:
        n_min = min_samples(min_fragment_mm3, envelope.voxel)
        small, n = small_component_mask(mask, n_min, (bounds[0], bounds[1] + 1))
        if n:
            _kept_rows(mask, small, rows)
            bounds = _row_bounds(rows)
    if bounds is None:
        return None, counts
    pad = int(np.ceil(envelope.band / envelope.voxel)) + 2
    lo = np.maximum(bounds[0] - pad, 0)
    hi = np.minimum(bounds[1] + pad + 1, np.asarray(envelope.shape))
    return (envelope.offset + lo, tuple(int(x) for x in hi - lo)), counts


def reach(envelope: LevelSet, sh: LevelSet, min_fragment_mm3: float = 0.0) -> LevelSet:
    """envelope − shadow on the reach's own box (see :func:`reach_box`): a fresh grid."""
    box, _ = reach_box(envelope, [sh], min_fragment_mm3)
    if box is None:
        return LevelSet.empty(envelope.offset, (2, 2, 2), envelope.voxel, envelope.band)
    return composite.difference(resize(envelope, *box), sh)


@dataclass(frozen=True)
class Shadow:
    """A body's bone shadow: the grid computed for the ROI box, and the sweep itself for any
    box that grid does not cover (a flange plate reaching past the cylinder)."""

    grid: LevelSet
    bone: LevelSet
    direction: np.ndarray

    def on(self, offset: np.ndarray, shape: tuple[int, int, int]) -> LevelSet:
        """The shadow covering the index box (offset, shape)."""
        if covers_box(self.grid, offset, shape):
            return self.grid
        return sweep(self.bone, self.direction, box=(np.asarray(offset), tuple(shape)))


def solid_scaffold(
    envelope: LevelSet,
    bone: LevelSet,
    direction: np.ndarray,
    *,
    min_fragment_mm3: float | None = None,
) -> tuple[LevelSet, LevelSet]:
    """(solid scaffold, shadow) for one insertion direction (Eq. A2).

    ``min_fragment_mm3`` drops pieces of the solid too small to print or place (default: a
    ball of 1 mm diameter); each remaining piece is still insertable along ``direction``.
    """
    d = np.asarray(direction, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
        raise ParameterError(f"insertion direction must be a non-zero 3-vector, got {direction}")
    sh = shadow(bone, d, envelope)
    if min_fragment_mm3 is None:
        min_fragment_mm3 = np.pi / 6.0
    solid, _ = drop_small_components(
        reach(envelope, sh, min_fragment_mm3), min_fragment_mm3, inplace=True
    )
    return solid, sh


def naive_scaffold(envelope: LevelSet, bone: LevelSet) -> LevelSet:
    """Envelope − bone: the paper's Eq. 1 scaffold, which ignores how it gets in."""
    return composite.difference(envelope, bone)
