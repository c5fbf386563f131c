"""Small connected components of a level set's inside, found locally.

A component (6-connected inside samples) is *small* when it has fewer than ``n_min`` samples.
Whether a sample belongs to a small component only depends on the samples within ``n_min``
steps of it, so the test can be run on any region of a grid with the same answer as on the
whole grid: the workflow uses that to patch an edited scaffold without relabelling all of it.
The search is a breadth-first walk that stops as soon as it has seen ``n_min`` samples or
reached a sample already known to be in a large component. It runs first within each x-plane,
the planes in parallel: a component that has ``n_min`` samples in one plane is large, which
settles nearly every sample of a scaffold; the few left are walked in 3-D, in order.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .levelset import LevelSet

#: sample states: not seen, in a large / a small component, on a walk's queue, or in a component
#: of its x-plane smaller than n_min (to be walked in 3-D)
_UNSEEN, _LARGE, _SMALL, _QUEUED, _FLAT = 0, 1, 2, 3, 4


@njit(cache=True, nogil=True, inline="always")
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


@njit(cache=True, nogil=True, parallel=True)
def inside_mask(values):  # pragma: no cover - jitted
    """``values < 0`` (a level set's inside), on every thread."""
    out = np.empty(values.shape, dtype=np.bool_)
    for i in prange(values.shape[0]):
        for j in range(values.shape[1]):
            for k in range(values.shape[2]):
                out[i, j, k] = values[i, j, k] < 0
    return out


@njit(cache=True, nogil=True)
def _walk(inside, start, cap, n_min, queue, state, flat, axes):  # pragma: no cover - jitted
    """Breadth-first walk of ``start``'s component over face neighbours ``axes`` (0..5, see
    :func:`face_neighbour`) until it proves large (``cap`` samples seen, or a neighbour known
    large) or is exhausted; marks what it saw large, else ``flat`` (True: 2-D small, left for
    the 3-D walk) or small. Samples marked flat count as unseen. Returns True if small."""
    nx, ny, nz = inside.shape
    queue[0, 0], queue[0, 1], queue[0, 2] = start
    state[start] = _QUEUED
    head, tail, large = 0, 1, False
    while head < tail and not large:
        a, b, c = queue[head, 0], queue[head, 1], queue[head, 2]
        head += 1
        for d in axes:
            x, y, z = face_neighbour(a, b, c, d)
            if x < 0 or y < 0 or z < 0 or x >= nx or y >= ny or z >= nz:
                continue
            if not inside[x, y, z]:
                continue
            s = state[x, y, z]
            if s == _LARGE:
                large = True
                break
            if s != _UNSEEN and s != _FLAT:
                continue
            if tail >= cap:
                large = True
                break
            state[x, y, z] = _QUEUED
            queue[tail, 0], queue[tail, 1], queue[tail, 2] = x, y, z
            tail += 1
    if not large and tail >= n_min:
        large = True
    mark = _LARGE if large else (_FLAT if flat else _SMALL)
    for q in range(tail):
        state[queue[q, 0], queue[q, 1], queue[q, 2]] = mark
    return not large


@njit(cache=True, nogil=True, parallel=True)
def _plane_pass(inside, n_min, lo, hi, state):  # pragma: no cover - jitted
    """The x-planes of the region in parallel: a sample whose component within its own plane
    reaches ``n_min`` samples is in a large 3-D component (large); the others are flat. Each
    walk stays in its plane, so threads never share a sample. Returns the flat samples of
    the region (C order): the only ones the 3-D walk still has to start from."""
    nx, ny, nz = inside.shape
    cap = max(n_min, 1)
    axes = np.array([2, 3, 4, 5])
    counts = np.zeros(nx, dtype=np.int64)
    for i in prange(lo[0], hi[0]):
        queue = np.empty((cap, 3), dtype=np.int64)
        c = 0
        for j in range(lo[1], hi[1]):
            for k in range(lo[2], hi[2]):
                if not inside[i, j, k]:
                    continue
                if state[i, j, k] == _UNSEEN:
                    # next to a large sample of its plane (the usual case): large, no walk
                    if (k > 0 and state[i, j, k - 1] == _LARGE and inside[i, j, k - 1]) or (
                        j > 0 and state[i, j - 1, k] == _LARGE and inside[i, j - 1, k]
                    ):
                        state[i, j, k] = _LARGE
                        continue
                    _walk(inside, (i, j, k), cap, n_min, queue, state, True, axes)
                if state[i, j, k] == _FLAT:
                    c += 1
        counts[i] = c
    starts = np.zeros(nx + 1, dtype=np.int64)
    for i in range(nx):
        starts[i + 1] = starts[i] + counts[i]
    seeds = np.empty((starts[nx], 3), dtype=np.int64)
    for i in prange(lo[0], hi[0]):
        if counts[i] == 0:
            continue
        q = starts[i]
        for j in range(lo[1], hi[1]):
            for k in range(lo[2], hi[2]):
                if inside[i, j, k] and state[i, j, k] == _FLAT:
                    seeds[q, 0], seeds[q, 1], seeds[q, 2] = i, j, k
                    q += 1
    return seeds


@njit(cache=True, nogil=True)
def _small_components(inside, n_min, seeds, state):  # pragma: no cover - jitted
    """The 3-D walk from every seed still flat, in order; returns the small components' count."""
    cap = max(n_min, 1)
    queue = np.empty((cap, 3), dtype=np.int64)
    axes = np.arange(6)
    n_small = 0
    for s in range(seeds.shape[0]):
        i, j, k = seeds[s, 0], seeds[s, 1], seeds[s, 2]
        if state[i, j, k] == _FLAT:
            n_small += _walk(inside, (i, j, k), cap, n_min, queue, state, False, axes)
    return n_small


@njit(cache=True, nogil=True, parallel=True)
def _is_small(state):  # pragma: no cover - jitted
    out = np.empty(state.shape, dtype=np.bool_)
    for i in prange(state.shape[0]):
        for j in range(state.shape[1]):
            for k in range(state.shape[2]):
                out[i, j, k] = state[i, j, k] == _SMALL
    return out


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
    if np.any(hi <= lo):
        return np.zeros(inside.shape, dtype=np.bool_), 0
    seeds = _plane_pass(inside, int(n_min), lo, hi, state)
    n = _small_components(inside, int(n_min), seeds, state)
    return _is_small(state), int(n)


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
    small, n = small_component_mask(
        inside_mask(ls.values), min_samples(min_volume_mm3, ls.voxel), region
    )
    if n == 0:
        return ls, 0
    out = ls if inplace else ls.copy()
    out.values[small] = np.float32(ls.band)
    return out, n
