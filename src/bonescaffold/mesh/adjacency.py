"""Vertex adjacency of a triangle mesh: faces at each vertex (CSR) and one-rings.

Conventions: vertices and faces are int64 ids. A CSR list is a pointer array ``ptr`` of
``n_vertices + 1`` offsets and an item array, vertex ``v``'s items being
``items[ptr[v]:ptr[v + 1]]`` in ascending order. Everything here is Numba, callable from
Python and from other kernels.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["bucket_by_vertex", "vertex_faces", "vertex_ring"]


@njit(cache=True, nogil=True, parallel=True)
def bucket_by_vertex(keyvert, n_vertices, nchunk=1):
    """Stable counting sort of items by a vertex id (-1 = skip): (start (n+1,), order).

    Parameters
    ----------
    keyvert : (h,) int64
        The vertex of each item, or -1 for an item to leave out.
    n_vertices : int
        Number of vertices.
    nchunk : int
        Ranges of the items counted and placed in parallel (e.g. the number of threads);
        the result is the same for any number.

    Returns
    -------
    start : (n_vertices + 1,) int64
        Vertex ``v``'s items are ``order[start[v]:start[v + 1]]``.
    order : (start[-1],) int64
        Item indices, ascending within each vertex.
    """
    nh = keyvert.shape[0]
    nchunk = max(1, min(nchunk, nh))
    counts = np.zeros((nchunk, n_vertices), dtype=np.int64)
    for c in prange(nchunk):
        for h in range(c * nh // nchunk, (c + 1) * nh // nchunk):
            if keyvert[h] >= 0:
                counts[c, keyvert[h]] += 1
    start = np.empty(n_vertices + 1, dtype=np.int64)
    run = 0
    for v in range(n_vertices):  # counts become each range's first slot for the vertex
        start[v] = run
        for c in range(nchunk):
            k = counts[c, v]
            counts[c, v] = run
            run += k
    start[n_vertices] = run
    order = np.empty(run, dtype=np.int64)
    for c in prange(nchunk):
        for h in range(c * nh // nchunk, (c + 1) * nh // nchunk):
            v = keyvert[h]
            if v >= 0:
                order[counts[c, v]] = h
                counts[c, v] += 1
    return start, order


@njit(cache=True, nogil=True)
def vertex_faces(F, nv):  # pragma: no cover - jitted
    """CSR (ptr, faces) of the faces at every vertex, each list in increasing face order.

    Parameters
    ----------
    F : (m, 3) int64
        Faces.
    nv : int
        Number of vertices.

    Returns
    -------
    ptr : (nv + 1,) int64
        Vertex ``v``'s faces are ``faces[ptr[v]:ptr[v + 1]]``.
    faces : (3m,) int64
        Face ids (a face that repeats ``v`` is listed once per repetition).
    """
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


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def vertex_ring(x, faces, nfaces, F, out):
    """Distinct vertices other than x of the given faces, in first-seen order (at most as
    many as ``out`` holds).

    Parameters
    ----------
    x : int
        The centre vertex.
    faces : (>= nfaces,) int64
        Face ids; the first ``nfaces`` are used (typically the faces at ``x``).
    nfaces : int
    F : (m, 3) int64
        Faces of the mesh.
    out : (c,) int64
        Receives the ring's vertex ids.

    Returns
    -------
    int
        Number of vertices written to ``out`` (at most ``c``).
    """
    n = 0
    for t in range(nfaces):
        f = faces[t]
        for c in range(3):
            w = F[f, c]
            if w == x:
                continue
            seen = False
            for s in range(n):
                if out[s] == w:
                    seen = True
                    break
            if not seen and n < out.shape[0]:
                out[n] = w
                n += 1
    return n
