"""Pointing at the bone: a ray from the browser's camera against the full-resolution mesh.

The browser sends a click as a ray (origin and direction, world mm). The hit is computed
here, in float64 against every triangle of the input mesh with a watertight test (no ray
slips between two triangles), never on the reduced mesh the browser draws: a flange line or
ROI end point lands on the bone the engine sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from ..mesh.core import Mesh


@dataclass(frozen=True)
class Hit:
    """Where a ray meets the bone: the point (mm), the face index, the distance along the
    unit ray (mm) and the face's outward unit normal."""

    point: np.ndarray
    face: int
    distance: float
    normal: np.ndarray


class RayPicker:
    """Ray–mesh intersection against every triangle of one mesh (edges precomputed once).

    Parameters
    ----------
    mesh : the bone, mm; faces counter-clockwise seen from outside.
    """

    def __init__(self, mesh: Mesh) -> None:
        if mesh.n_faces == 0:
            raise ParameterError("the bone mesh has no faces to point at")
        tri = mesh.vertices[mesh.faces].astype(np.float64)
        self.mesh = mesh
        self._corners = [np.ascontiguousarray(tri[:, i]) for i in range(3)]
        # per edge (corner i -> i+1): its direction and moment, the edge's Plücker coordinates
        self._dir = [self._corners[(i + 1) % 3] - self._corners[i] for i in range(3)]
        self._moment = [np.cross(self._corners[i], self._corners[(i + 1) % 3]) for i in range(3)]
        self._normal = np.cross(self._dir[0], self._corners[2] - self._corners[0])

    def hits(self, origin, direction) -> list[Hit]:
        """Every crossing of the ray with the mesh, nearest first (t > 0 only).

        Watertight: a triangle is crossed when the ray passes on the same side of its three
        edges (Plücker side products, zero counting as either side). The product of an edge
        seen from its two triangles is the same number with opposite signs, bit for bit, so a
        ray through a shared edge or vertex crosses at least one of its triangles; a ray never
        slips between neighbours by rounding.
        """
        o, d = _ray(origin, direction)
        m = np.cross(o, d)  # the ray's moment
        s0, s1, s2 = (_side(self._moment[i], self._dir[i], d, m) for i in range(3))
        inside = ((s0 >= 0) & (s1 >= 0) & (s2 >= 0)) | ((s0 <= 0) & (s1 <= 0) & (s2 <= 0))
        dn = self._normal @ d
        idx = np.flatnonzero(inside & (dn != 0.0))  # a ray in a face's plane meets its edges
        t = np.einsum("ij,ij->i", self._corners[0][idx] - o, self._normal[idx]) / dn[idx]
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


def _side(moment: np.ndarray, direction: np.ndarray, d: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Per edge a→b (moment a×b, direction b−a), the side of the ray (direction ``d``, moment
    ``m``) it passes: d·(a×b) + m·(b−a). Elementwise products and sums in a fixed order (no
    BLAS, no fused multiply-add), so that the reversed edge gives exactly the negated value."""
    out = moment[:, 0] * d[0]
    out += moment[:, 1] * d[1]
    out += moment[:, 2] * d[2]
    out += direction[:, 0] * m[0]
    out += direction[:, 1] * m[1]
    out += direction[:, 2] * m[2]
    return out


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
