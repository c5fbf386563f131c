"""Pointing at the bone: a ray from the browser's camera against the full-resolution mesh.

The browser sends a click as a ray (origin and direction, world mm). The hit is computed
here, exactly (Möller–Trumbore in float64 against every triangle of the input mesh), never
on the decimated mesh the browser draws: a flange line or ROI end point lands on the bone
the engine sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from ..mesh.core import Mesh

#: a ray parallel to a triangle's plane within this (relative) is a miss for that triangle
_PARALLEL = 1e-12


@dataclass(frozen=True)
class Hit:
    """Where a ray meets the bone: the point (mm), the face index, the distance along the
    unit ray (mm) and the face's outward unit normal."""

    point: np.ndarray
    face: int
    distance: float
    normal: np.ndarray


class RayPicker:
    """Exact ray–mesh intersection against one mesh (edges precomputed once).

    Parameters
    ----------
    mesh : the bone, mm; faces counter-clockwise seen from outside.
    """

    def __init__(self, mesh: Mesh) -> None:
        if mesh.n_faces == 0:
            raise ParameterError("the bone mesh has no faces to point at")
        tri = mesh.vertices[mesh.faces]
        self.mesh = mesh
        self._a = np.ascontiguousarray(tri[:, 0])
        self._e1 = np.ascontiguousarray(tri[:, 1] - tri[:, 0])
        self._e2 = np.ascontiguousarray(tri[:, 2] - tri[:, 0])

    def hits(self, origin, direction) -> list[Hit]:
        """Every crossing of the ray with the mesh, nearest first (t > 0 only)."""
        o, d = _ray(origin, direction)
        p = np.cross(d, self._e2)
        det = np.einsum("ij,ij->i", self._e1, p)
        scale = np.linalg.norm(self._e1, axis=1) * np.linalg.norm(self._e2, axis=1)
        ok = np.abs(det) > _PARALLEL * np.maximum(scale, 1e-300)
        idx = np.flatnonzero(ok)
        inv = 1.0 / det[idx]
        s = o - self._a[idx]
        u = np.einsum("ij,ij->i", s, p[idx]) * inv
        keep = (u >= 0.0) & (u <= 1.0)
        idx, s, u, inv = idx[keep], s[keep], u[keep], inv[keep]
        q = np.cross(s, self._e1[idx])
        v = (q @ d) * inv
        keep = (v >= 0.0) & (u + v <= 1.0)
        idx, q, inv = idx[keep], q[keep], inv[keep]
        t = np.einsum("ij,ij->i", q, self._e2[idx]) * inv
        front = t > 0.0
        idx, t = idx[front], t[front]
        order = np.lexsort((idx, t))  # ties (a ray through an edge): the lower face first
        normals = self.mesh.face_normals
        return [
            Hit(o + t[k] * d, int(idx[k]), float(t[k]), np.asarray(normals[idx[k]])) for k in order
        ]

    def pick(self, origin, direction) -> Hit | None:
        """The first surface point the ray meets, or None when it misses the bone."""
        found = self.hits(origin, direction)
        return found[0] if found else None

    def pick_center(self, origin, direction) -> Hit | None:
        """The middle of the chord the ray cuts through the bone at its first hit: where an
        axis through the bone under the pointer runs (the ROI's end points). The face is the
        entry face; a ray that enters but never leaves (an open mesh) gives the entry."""
        found = self.hits(origin, direction)
        if not found:
            return None
        entry = found[0]
        exit_ = next((h for h in found[1:] if h.distance > entry.distance), None)
        if exit_ is None:
            return entry
        mid = 0.5 * (entry.point + exit_.point)
        return Hit(mid, entry.face, 0.5 * (entry.distance + exit_.distance), entry.normal)


def _ray(origin, direction) -> tuple[np.ndarray, np.ndarray]:
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    d = np.asarray(direction, dtype=np.float64).reshape(-1)
    if (
        o.shape != (3,)
        or d.shape != (3,)
        or not (np.all(np.isfinite(o)) and np.all(np.isfinite(d)))
    ):
        raise ParameterError(f"a ray needs a finite 3-D origin and direction, got {o}, {d}")
    n = float(np.linalg.norm(d))
    if n == 0.0:
        raise ParameterError("a ray's direction must not be zero")
    return o, d / n


def display_mesh(mesh: Mesh, max_triangles: int = 500_000) -> Mesh:
    """The mesh the browser draws: ``mesh`` itself up to ``max_triangles``, else a vertex-
    clustering reduction (for the eye only: picking and the engine use ``mesh``).

    The cluster size grows until the triangle count fits; clustered vertices are averaged and
    triangles that collapse are dropped.
    """
    if mesh.n_faces <= max_triangles:
        return mesh
    v = mesh.vertices
    lo = v.min(axis=0)
    mean_edge = float(np.mean(np.linalg.norm(v[mesh.faces[:, 1]] - v[mesh.faces[:, 0]], axis=1)))
    cell = mean_edge * np.sqrt(mesh.n_faces / max_triangles)
    while True:
        key = np.floor((v - lo) / cell).astype(np.int64)
        _, cluster, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        cluster = cluster.reshape(-1)
        f = cluster[mesh.faces]
        good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        f = f[good]
        if len(f) <= max_triangles:
            break
        cell *= 1.2
    centers = np.zeros((len(counts), 3))
    np.add.at(centers, cluster, v)
    centers /= counts[:, None]
    return Mesh(centers, f, name=mesh.name)
