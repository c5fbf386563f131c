"""Exact vertex weld: vertices with exactly equal coordinates become one vertex.

Conventions
-----------
* Coordinates are mm; welded vertices are float64.
* Two vertices are equal when their coordinates are equal bit for bit once ``-0.0`` has been
  turned into ``+0.0`` (so ``-0.0 == 0.0``; welded vertices hold no ``-0.0``). No tolerance:
  merging by tolerance would move geometry and hide the defects the checker exists to find.
* Rows are labelled by hashing their bits (open addressing): O(n) and deterministic.
  Welded vertices come in the order of their first occurrence, or sorted by (x, y, z).
* NaN: :func:`weld_vertices` compares bits, so rows whose NaNs have the same bits weld;
  :func:`weld_corners` never welds a corner with a NaN coordinate (a NaN equals nothing), so
  that a reader can report every broken corner.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

__all__ = ["unique_rows", "weld_corners", "weld_vertices"]

#: the bits of a quiet NaN: no NaN-free row starts with them (keys of NaN rows in weld_corners)
_NAN_KEY = np.uint64(0x7FF8000000000000)


@njit(cache=True, nogil=True, inline="always")
def _row_hash(bits, i):  # pragma: no cover - jitted
    c1 = np.uint64(0x9E3779B97F4A7C15)
    c2 = np.uint64(0xC2B2AE3D27D4EB4F)
    c3 = np.uint64(0x165667B19E3779F9)
    h = bits[i, 0] * c1 ^ bits[i, 1] * c2 ^ bits[i, 2] * c3
    return h ^ (h >> np.uint64(31))


@njit(cache=True, nogil=True, parallel=True)
def _unique_rows_parallel(bits, n_parts):  # pragma: no cover - jitted
    """Exact unique rows of an (n, 3) uint64 array by open addressing, in parallel.

    The rows are split into ``n_parts`` parts by their hash's top bits (equal rows share a
    part); each part is scanned in row order into its own table, so every row finds the
    first occurrence of its value. Returns ``inverse`` (n,) labels in first-occurrence order
    and ``first`` (k,) the row of each label's first occurrence: deterministic and O(n),
    the same for any ``n_parts``.
    """
    n = bits.shape[0]
    hashes = np.empty(n, dtype=np.uint64)
    for i in prange(n):
        hashes[i] = _row_hash(bits, i)
    top = np.uint64(58)  # parts from the top 6 bits, slots from the low ones
    counts = np.zeros(n_parts, dtype=np.int64)
    for p in prange(n_parts):
        c = 0
        for i in range(n):
            c += np.int64(hashes[i] >> top) % n_parts == p
        counts[p] = c
    rep = np.empty(n, dtype=np.int64)  # the first row with the same value
    for p in prange(n_parts):
        size = 1
        while size < 2 * counts[p] + 2:
            size *= 2
        mask = np.uint64(size - 1)
        table = np.full(size, -1, dtype=np.int64)
        for i in range(n):
            h = hashes[i]
            if np.int64(h >> top) % n_parts != p:
                continue
            slot = h & mask
            while True:
                r = table[slot]
                if r < 0:
                    table[slot] = i
                    rep[i] = i
                    break
                if (
                    bits[r, 0] == bits[i, 0]
                    and bits[r, 1] == bits[i, 1]
                    and bits[r, 2] == bits[i, 2]
                ):
                    rep[i] = r
                    break
                slot = (slot + np.uint64(1)) & mask
    label = np.empty(n, dtype=np.int64)
    k = 0
    for i in range(n):  # first occurrences in row order
        if rep[i] == i:
            label[i] = k
            k += 1
    first = np.empty(k, dtype=np.int64)
    inverse = np.empty(n, dtype=np.int64)
    for i in prange(n):
        inverse[i] = label[rep[i]]
        if rep[i] == i:
            first[label[i]] = i
    return inverse, first


def unique_rows(bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact unique rows of an (n, 3) uint64 array: ``inverse`` (n,) labels in first-occurrence
    order and ``first`` (k,) the row index of each label's first occurrence (see
    :func:`_unique_rows_parallel`). Deterministic and O(n)."""
    n_parts = max(1, min(numba.get_num_threads(), len(bits) // 65536))
    return _unique_rows_parallel(np.ascontiguousarray(bits), n_parts)


def weld_vertices(
    vertices: np.ndarray, faces: np.ndarray, *, sort: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with exactly equal coordinates.

    Parameters
    ----------
    vertices : (n, 3) float array
        Coordinates, mm.
    faces : (m, 3) int array
        Indices into ``vertices``.
    sort : bool
        False: welded vertices in the order of their first occurrence. True: sorted
        lexicographically by (x, y, z), whatever the input's vertex order (NaN-free input).

    Returns
    -------
    vertices : (k, 3) float64
        The welded vertices, mm.
    faces : (m, 3) int64
        The faces on the welded vertices (collapsed faces are kept).
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64) + 0.0  # -0.0 -> +0.0
    inverse, first = unique_rows(v.view(np.uint64).reshape(-1, 3))
    if not sort:
        return v[first], inverse[np.asarray(faces, dtype=np.int64)]
    w = v[first]
    order = np.lexsort((w[:, 2], w[:, 1], w[:, 0]))  # no ties: the rows are distinct
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return w[order], rank[inverse[np.asarray(faces, dtype=np.int64)]]


def weld_corners(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index a triangle soup: corners with exactly equal coordinates share one vertex.

    Parameters
    ----------
    corners : (3m, 3) float array
        Corner coordinates, mm; corners ``3f``, ``3f + 1``, ``3f + 2`` are face ``f``'s.

    Returns
    -------
    vertices : (n, 3) float64
        In the order of first appearance, mm. A corner with a NaN coordinate is a vertex of its
        own (signalling NaNs become quiet, without a warning).
    faces : (m, 3) int64
    """
    with np.errstate(invalid="ignore"):  # signalling NaNs in a broken file; reported later
        v = np.ascontiguousarray(corners, dtype=np.float64) + 0.0  # -0.0 -> +0.0
    keys = v.view(np.uint64).reshape(-1, 3)
    isnan = np.isnan(v)
    nan = np.flatnonzero(isnan.any(axis=1)) if isnan.any() else np.zeros(0, np.int64)
    if nan.size:  # a NaN equals nothing: give each such corner a key of its own
        keys = keys.copy()
        keys[nan, 0] = _NAN_KEY
        keys[nan, 1] = nan.astype(np.uint64)
        keys[nan, 2] = 0
    inverse, first = unique_rows(keys)
    return v[first], inverse.reshape(-1, 3)
