"""Small connected components of a level set's inside, found locally.

A component (6-connected inside samples) is *small* when it has fewer than ``n_min`` samples.
Whether a sample belongs to a small component only depends on the samples within ``n_min``
steps of it, so the test can be run on any region of a grid with the same answer as on the
whole grid: the workflow uses that to patch an edited scaffold without relabelling all of it.
The search is a breadth-first walk that stops as soon as it has seen ``n_min`` samples or
reached a sample already known to be in a large component.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .levelset import LevelSet

_UNSEEN, _LARGE, _SMALL = 0, 1, 2


@njit(cache=True, inline="always")
def face_neighbour(i, j, k, d):  # pragma: no cover - jitted
    """The ``d``-th (0..5: −x, +x, −y, +y, −z, +z) face neighbour of sample (i, j, k)."""
    if d == 0:
        return i - 1, j, k
    if d == 1:
        return i + 1, j, k
    if d == 2:
        return i, j - 1, k
    if d == 3:
        return i, j + 1, k
    if d == 4:
        return i, j, k - 1
    return i, j, k + 1


@njit(cache=True)
def _small_components(inside, n_min, lo, hi, state):  # pragma: no cover - jitted
    nx, ny, nz = inside.shape
    cap = max(n_min, 1)
    queue = np.empty((cap, 3), dtype=np.int64)
    n_small = 0
    for i in range(lo[0], hi[0]):
        for j in range(lo[1], hi[1]):
            for k in range(lo[2], hi[2]):
                if not inside[i, j, k] or state[i, j, k] != _UNSEEN:
                    continue
                # walk the component from (i, j, k) until it proves large or is exhausted
                queue[0, 0], queue[0, 1], queue[0, 2] = i, j, k
                state[i, j, k] = 3  # on the queue (provisional)
                head, tail, large = 0, 1, False
                while head < tail and not large:
                    a, b, c = queue[head, 0], queue[head, 1], queue[head, 2]
                    head += 1
                    for d in range(6):
                        x, y, z = face_neighbour(a, b, c, d)
                        if x < 0 or y < 0 or z < 0 or x >= nx or y >= ny or z >= nz:
                            continue
                        if not inside[x, y, z]:
                            continue
                        s = state[x, y, z]
                        if s == _LARGE:
                            large = True
                            break
                        if s != _UNSEEN:
                            continue
                        if tail >= cap:
                            large = True
                            break
                        state[x, y, z] = 3
                        queue[tail, 0], queue[tail, 1], queue[tail, 2] = x, y, z
                        tail += 1
                if not large and tail >= n_min:
                    large = True
                mark = _LARGE if large else _SMALL
                for q in range(tail):
                    state[queue[q, 0], queue[q, 1], queue[q, 2]] = mark
                if not large:
                    n_small += 1
    return n_small


def small_component_mask(
    inside: np.ndarray,
    n_min: int,
    region: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, int]:
    """(mask of samples in components of fewer than ``n_min`` samples, number of them).

    Only components with a sample in ``region`` = (lo, hi) index bounds (default: the whole
    grid) are examined; the mask is exact for every sample in the region.
    """
    inside = np.ascontiguousarray(inside, dtype=np.bool_)
    shape = np.asarray(inside.shape, dtype=np.int64)
    if region is None:
        lo, hi = np.zeros(3, dtype=np.int64), shape
    else:
        lo = np.clip(np.asarray(region[0], dtype=np.int64), 0, shape)
        hi = np.clip(np.asarray(region[1], dtype=np.int64), 0, shape)
    state = np.zeros(inside.shape, dtype=np.uint8)
    n = _small_components(inside, int(n_min), lo, hi, state)
    return state == _SMALL, int(n)


def min_samples(min_volume_mm3: float, voxel: float) -> int:
    """The smallest sample count whose volume (count · h³) is not below ``min_volume_mm3``."""
    return int(np.ceil(min_volume_mm3 / voxel**3 - 1e-9))


def drop_small_components(
    ls: LevelSet,
    min_volume_mm3: float,
    region: tuple[np.ndarray, np.ndarray] | None = None,
    *,
    inplace: bool = False,
) -> tuple[LevelSet, int]:
    """``ls`` with the inside components smaller than ``min_volume_mm3`` set to background
    (in ``ls`` itself with ``inplace``, for a grid the caller just made)."""
    small, n = small_component_mask(ls.values < 0, min_samples(min_volume_mm3, ls.voxel), region)
    if n == 0:
        return ls, 0
    out = ls if inplace else ls.copy()
    out.values[small] = np.float32(ls.band)
    return out, n
