"""Combinatorial structure of a welded triangle mesh: edges, fans, shells, duplicate faces.

Conventions
-----------
* Input is a welded mesh (:mod:`.weld`): equal vertex ids mean equal points.
* Half-edge ``3f + i`` runs from ``F[f, i]`` to ``F[f, (i + 1) % 3]``; an edge with one face is
  a boundary edge, with more than two a non-manifold edge; a half-edge from a vertex to itself
  is a loop and belongs to no edge.
* Shells are components of faces joined across edges with exactly two faces (so two solids
  touching along an edge or at a vertex are two shells); vertex components join faces through
  shared vertices instead.
* Every result is deterministic (ids follow vertex and face order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

from ..union_find import find, union
from .adjacency import bucket_by_vertex

__all__ = [
    "Topology",
    "duplicate_faces",
    "edge_topology",
    "shell_count",
    "short_edge_faces",
    "vertex_component_count",
    "vertex_fans",
]


# --------------------------------------------------------------------------------------------
# Edges
# --------------------------------------------------------------------------------------------


@dataclass
class Topology:
    """Undirected edges of a welded mesh (see :func:`edge_topology`); lengths in mm."""

    he_edge: np.ndarray  # (3m,) edge id of half-edge 3f+i (F[f,i] -> F[f,i+1]); -1 for a loop
    edge_ends: np.ndarray  # (e, 2) vertex ids, lower first
    edge_count: np.ndarray  # (e,) incident half-edges
    edge_forward: np.ndarray  # (e,) half-edges running lower -> higher vertex id
    edge_he: np.ndarray  # (e, 2) first two half-edges of each edge
    edge_length: np.ndarray  # (e,) mm
    self_loops: int


@njit(cache=True, nogil=True, parallel=True)
def _half_edges(faces):  # pragma: no cover - jitted
    """Per half-edge its lower vertex (-1 for a loop) and its upper one; the number of loops."""
    m = faces.shape[0]
    lower = np.empty(3 * m, dtype=np.int64)
    upper = np.empty(3 * m, dtype=np.int64)
    loops = 0
    for f in prange(m):
        for i in range(3):
            u = faces[f, i]
            v = faces[f, (i + 1) % 3]
            lower[3 * f + i] = min(u, v) if u != v else -1
            upper[3 * f + i] = max(u, v)
            loops += u == v
    return lower, upper, loops


@njit(cache=True, nogil=True, parallel=True)
def _edges_per_vertex(start, order, upper):  # pragma: no cover - jitted
    """Distinct upper vertices among each vertex's half-edges: its number of edges."""
    n = start.shape[0] - 1
    out = np.zeros(n, dtype=np.int64)
    for v in prange(n):
        for x in range(start[v], start[v + 1]):
            w = upper[order[x]]
            new = True
            for y in range(start[v], x):
                if upper[order[y]] == w:
                    new = False
                    break
            out[v] += new
    return out


@njit(cache=True, nogil=True, parallel=True)
def _fill_edges(faces, V, start, order, upper, first, ne):  # pragma: no cover - jitted
    """The edges of each vertex (ids from ``first[v]``, in the order of its half-edges), with
    their incidences and lengths; each vertex writes only its own edges and half-edges."""
    nh = 3 * faces.shape[0]
    # set in parallel, not by np.full: a serial fill of these arrays (and the first touch
    # of their pages) would cost as much as the matching itself
    he_edge = np.empty(nh, dtype=np.int64)
    for h in prange(nh):
        he_edge[h] = -1  # loops keep it
    ends = np.empty((ne, 2), dtype=np.int64)
    count = np.empty(ne, dtype=np.int64)
    forward = np.empty(ne, dtype=np.int64)
    he = np.empty((ne, 2), dtype=np.int64)
    length = np.empty(ne)
    for v in prange(start.shape[0] - 1):
        top = first[v]
        for x in range(start[v], start[v + 1]):
            h = order[x]
            w = upper[h]
            e = -1
            for k in range(first[v], top):
                if ends[k, 1] == w:
                    e = k
                    break
            if e < 0:
                e = top
                top += 1
                ends[e, 0] = v
                ends[e, 1] = w
                count[e] = 0
                forward[e] = 0
                he[e, 0] = -1
                he[e, 1] = -1
                d0 = V[v, 0] - V[w, 0]
                d1 = V[v, 1] - V[w, 1]
                d2 = V[v, 2] - V[w, 2]
                length[e] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            he_edge[h] = e
            if count[e] < 2:
                he[e, count[e]] = h
            count[e] += 1
            if faces[h // 3, h % 3] == v:
                forward[e] += 1
    return he_edge, ends, count, forward, he, length


def _ranges(n_items: int) -> int:
    """Ranges for a parallel counting sort of ``n_items``: one a thread, 64 k items at least."""
    return max(1, min(numba.get_num_threads(), n_items // 65536))


def _edge_table(faces: np.ndarray, V: np.ndarray) -> tuple:
    """Group the 3m half-edges into undirected edges (O(m), parallel over vertices).

    Half-edges are bucketed by their lower vertex, then matched by the other vertex within
    the (small) bucket. Edge ids follow the lower vertex, then the first half-edge of each:
    deterministic, whatever the number of threads.
    """
    lower, upper, loops = _half_edges(faces)
    start, order = bucket_by_vertex(lower, V.shape[0], _ranges(len(lower)))
    per_vertex = _edges_per_vertex(start, order, upper)
    first = np.zeros(len(per_vertex) + 1, dtype=np.int64)
    np.cumsum(per_vertex, out=first[1:])
    tables = _fill_edges(faces, V, start, order, upper, first, int(first[-1]))
    return (*tables, int(loops))


def edge_topology(faces: np.ndarray, vertices: np.ndarray) -> Topology:
    """Undirected edges of the welded mesh with their incidences and lengths (mm).

    Parameters
    ----------
    faces : (m, 3) int64
        Faces of the welded mesh.
    vertices : (k, 3) float64
        Welded vertices, mm.

    Returns
    -------
    Topology
        Edge ids follow the lower vertex id (deterministic).
    """
    he_edge, ends, count, forward, he, length, loops = _edge_table(faces, vertices)
    return Topology(he_edge, ends, count, forward, he, length, int(loops))


# --------------------------------------------------------------------------------------------
# Fans, shells and short edges
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _fan_roots(faces: np.ndarray, edge_count: np.ndarray, edge_he: np.ndarray) -> np.ndarray:
    """Union corners (3f+i) around each vertex across every edge with exactly two faces.

    Returns a bool mask of the corners that are roots: one per fan.
    """
    m = faces.shape[0]
    parent = np.arange(3 * m)
    for e in range(edge_count.shape[0]):
        if edge_count[e] != 2:
            continue  # boundary and non-manifold edges do not connect fans
        h1 = edge_he[e, 0]
        h2 = edge_he[e, 1]
        f1, i1 = h1 // 3, h1 % 3
        f2, i2 = h2 // 3, h2 % 3
        s1, t1 = 3 * f1 + i1, 3 * f1 + (i1 + 1) % 3  # corners at the half-edge's start / end
        s2, t2 = 3 * f2 + i2, 3 * f2 + (i2 + 1) % 3
        if faces[f1, i1] == faces[f2, i2]:
            union(parent, s1, s2)
            union(parent, t1, t2)
        else:
            union(parent, s1, t2)
            union(parent, t1, s2)
    roots = np.zeros(3 * m, dtype=np.bool_)
    for c in range(3 * m):
        roots[c] = find(parent, c) == c
    return roots


def vertex_fans(faces: np.ndarray, topo: Topology, n_vertices: int) -> np.ndarray:
    """Number of face fans around each welded vertex (0 for unreferenced vertices).

    A fan is a set of faces at the vertex joined across edges with exactly two faces; a
    vertex of a 2-manifold has one.

    Parameters
    ----------
    faces : (m, 3) int64
    topo : Topology
        Of ``faces``.
    n_vertices : int

    Returns
    -------
    (n_vertices,) int64
    """
    if len(faces) == 0:
        return np.zeros(n_vertices, dtype=np.int64)
    corners = np.bincount(faces.ravel(), minlength=n_vertices)
    if _one_fan_each(faces, topo.he_edge, topo.edge_count, topo.edge_he, corners):
        return (corners > 0).astype(np.int64)
    roots = _fan_roots(faces, topo.edge_count, topo.edge_he)
    return np.bincount(faces.ravel()[roots], minlength=n_vertices)


@njit(cache=True, nogil=True)
def _first_corners(faces, n_vertices):  # pragma: no cover - jitted
    first = np.full(n_vertices, -1, dtype=np.int64)
    for c in range(3 * faces.shape[0] - 1, -1, -1):
        first[faces[c // 3, c % 3]] = c
    return first


@njit(cache=True, nogil=True, parallel=True)
def _one_fan_each(faces, he_edge, edge_count, edge_he, corners):  # pragma: no cover - jitted
    """Whether every used vertex has exactly one fan, by walking around each vertex (in
    parallel) from one of its corners across its edges; each edge must have two faces and
    the walk must come back having met every corner of the vertex. False as soon as one
    vertex is not such a disk (the union-find of :func:`_fan_roots` then counts the fans)."""
    n = corners.shape[0]
    first = _first_corners(faces, n)
    nchunk = max(1, min(n, 256))
    bad = np.zeros(nchunk, dtype=np.bool_)
    for k in prange(nchunk):
        for v in range(k * n // nchunk, (k + 1) * n // nchunk):
            c0 = first[v]
            if c0 < 0:
                continue
            h = c0  # half-edge 3f+i leaves v (corner 3f+i) in face f
            steps = 1
            ok = True
            while True:
                e = he_edge[h]
                if e < 0 or edge_count[e] != 2:
                    ok = False
                    break
                t = edge_he[e, 0] if edge_he[e, 0] != h else edge_he[e, 1]
                g = t // 3
                j = -1
                for q in range(3):
                    if faces[g, q] == v:
                        if j >= 0:
                            ok = False  # v twice in one face
                        j = q
                if not ok or j < 0:
                    ok = False
                    break
                if 3 * g + j == c0:
                    break
                steps += 1
                if steps > corners[v]:
                    ok = False
                    break
                out_h = 3 * g + j  # g's half-edges at v: leaving it and (j + 2) entering it
                in_h = 3 * g + (j + 2) % 3
                if t == out_h:
                    h = in_h
                elif t == in_h:
                    h = out_h
                else:
                    ok = False
                    break
            if not ok or steps != corners[v]:
                bad[k] = True
                break
    return not bad.any()


@njit(cache=True, nogil=True)
def _vertex_components(faces: np.ndarray, n_vertices: int) -> int:
    parent = np.arange(n_vertices)
    used = np.zeros(n_vertices, dtype=np.bool_)
    for f in range(faces.shape[0]):
        used[faces[f, 0]] = used[faces[f, 1]] = used[faces[f, 2]] = True
        union(parent, faces[f, 0], faces[f, 1])
        union(parent, faces[f, 0], faces[f, 2])
    n = 0
    for v in range(n_vertices):
        if used[v] and find(parent, v) == v:
            n += 1
    return n


@njit(cache=True, nogil=True)
def _edge_components(n_faces: int, edge_count: np.ndarray, edge_he: np.ndarray) -> int:
    parent = np.arange(n_faces)
    for e in range(edge_count.shape[0]):
        if edge_count[e] == 2:
            union(parent, edge_he[e, 0] // 3, edge_he[e, 1] // 3)
    n = 0
    for f in range(n_faces):
        if find(parent, f) == f:
            n += 1
    return n


def shell_count(faces: np.ndarray, topo: Topology) -> int:
    """Connected components of faces linked across edges that have exactly two faces.

    Two solids that touch along a non-manifold edge or at a vertex are two shells.

    Parameters
    ----------
    faces : (m, 3) int64
    topo : Topology
        Of ``faces``.

    Returns
    -------
    int
    """
    return int(_edge_components(len(faces), topo.edge_count, topo.edge_he)) if len(faces) else 0


def vertex_component_count(faces: np.ndarray, n_vertices: int) -> int:
    """Connected components of faces linked by shared (welded) vertices.

    Parameters
    ----------
    faces : (m, 3) int64
    n_vertices : int

    Returns
    -------
    int
    """
    return int(_vertex_components(faces, n_vertices)) if len(faces) else 0


def short_edge_faces(
    faces: np.ndarray, topo: Topology, lengths: np.ndarray, tol: float
) -> np.ndarray:
    """Faces with an edge shorter than ``tol`` mm (a repeated vertex is a 0-length edge).

    Parameters
    ----------
    faces : (m, 3) int64
    topo : Topology
        Of ``faces``.
    lengths : (e,) float64
        Edge lengths, mm (``topo.edge_length``).
    tol : float
        mm.

    Returns
    -------
    (m,) bool
    """
    return _short_faces(topo.he_edge, np.ascontiguousarray(lengths, dtype=np.float64), float(tol))


@njit(cache=True, nogil=True, parallel=True)
def _short_faces(he_edge, lengths, tol):  # pragma: no cover - jitted
    m = he_edge.shape[0] // 3
    out = np.zeros(m, dtype=np.bool_)
    for f in prange(m):
        for i in range(3):
            e = he_edge[3 * f + i]
            if e < 0 or lengths[e] < tol:  # a loop (-1) is a zero-length edge
                out[f] = True
    return out


# --------------------------------------------------------------------------------------------
# Duplicate faces
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _duplicate_count(faces, n_vertices):
    m = faces.shape[0]
    srt = np.empty((m, 3), dtype=np.int64)
    for f in range(m):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        if a > b:
            a, b = b, a
        if b > c:
            b, c = c, b
        if a > b:
            a, b = b, a
        srt[f, 0], srt[f, 1], srt[f, 2] = a, b, c
    start, order = bucket_by_vertex(srt[:, 0].copy(), n_vertices)
    dup = 0
    for v in range(n_vertices):
        for x in range(start[v], start[v + 1]):
            f = order[x]
            for y in range(start[v], x):
                g = order[y]
                if srt[g, 1] == srt[f, 1] and srt[g, 2] == srt[f, 2]:
                    dup += 1  # f repeats an earlier face
                    break
    return dup


def duplicate_faces(faces: np.ndarray, n_vertices: int) -> int:
    """Faces whose vertex triple (as a multiset) already occurred: every face beyond the first.

    Parameters
    ----------
    faces : (m, 3) int64
        Faces of the welded mesh.
    n_vertices : int

    Returns
    -------
    int
    """
    return int(_duplicate_count(faces, n_vertices)) if len(faces) else 0
