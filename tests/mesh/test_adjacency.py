"""Vertex adjacency (bonescaffold.mesh.adjacency): the CSR of faces at each vertex and rings."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from bonescaffold.mesh.adjacency import bucket_by_vertex, vertex_faces, vertex_ring


@njit
def _old_vertex_faces(F, nv):
    """The closest-point transform's own CSR builder, before it used this module's."""
    ptr = np.zeros(nv + 1, np.int64)
    for f in range(F.shape[0]):
        for c in range(3):
            ptr[F[f, c] + 1] += 1
    for v in range(nv):
        ptr[v + 1] += ptr[v]
    pos = ptr[:-1].copy()
    out = np.empty(ptr[nv], np.int64)
    for f in range(F.shape[0]):
        for c in range(3):
            v = F[f, c]
            out[pos[v]] = f
            pos[v] += 1
    return ptr, out


@njit
def _ring_of(v, start, items, F, cap):
    out = np.empty(cap, dtype=np.int64)
    n = vertex_ring(v, items[start[v] : start[v + 1]], start[v + 1] - start[v], F, out)
    return out[:n]


@pytest.mark.parametrize("seed", range(4))
def test_vertex_faces_is_the_closest_point_csr(seed):
    rng = np.random.default_rng(seed)
    nv = 200
    F = rng.integers(0, nv - 10, size=(700, 3))  # unreferenced vertices at the end
    F[:20, 1] = F[:20, 0]  # faces repeating a vertex
    for new, old in zip(vertex_faces(F, nv), _old_vertex_faces(F, nv), strict=True):
        assert new.dtype == old.dtype and new.shape == old.shape
        np.testing.assert_array_equal(new, old)


def test_bucket_by_vertex_skips_negative_keys_and_is_stable():
    start, order = bucket_by_vertex(np.array([2, -1, 0, 2, 0, -1, 1]), 4)
    np.testing.assert_array_equal(start, [0, 2, 3, 5, 5])
    np.testing.assert_array_equal(order, [2, 4, 6, 0, 3])


def test_vertex_ring_in_first_seen_order():
    F = np.array([[0, 1, 2], [0, 2, 3], [3, 4, 0], [5, 6, 7]])
    start, items = vertex_faces(F, 8)
    np.testing.assert_array_equal(_ring_of(0, start, items, F, 8), [1, 2, 3, 4])
    np.testing.assert_array_equal(_ring_of(0, start, items, F, 2), [1, 2])  # at most cap
    np.testing.assert_array_equal(_ring_of(6, start, items, F, 8), [5, 7])


def test_bucket_by_vertex_in_several_ranges_is_the_stable_sort():
    rng = np.random.default_rng(5)
    keys = rng.integers(-1, 5000, size=400_000)
    start, order = bucket_by_vertex(keys, 5000, 2)
    keep = np.flatnonzero(keys >= 0)
    ref = keep[np.argsort(keys[keep], kind="stable")]
    assert np.array_equal(order, ref)
    assert np.array_equal(
        start, np.concatenate([[0], np.cumsum(np.bincount(keys[keep], minlength=5000))])
    )
    # the same whatever the number of ranges (and threads)
    for nchunk in (1, 3, 7):
        s1, o1 = bucket_by_vertex(keys, 5000, nchunk)
        assert np.array_equal(s1, start) and np.array_equal(o1, order)
