"""The triangle mesh object: vertices in mm, faces oriented counter-clockwise seen from outside."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numba import njit, prange


@dataclass(frozen=True, eq=False)
class Mesh:
    """An indexed triangle mesh.

    Parameters
    ----------
    vertices : (n, 3) float64, mm.
    faces : (m, 3) int64 vertex indices; outward normals by the right-hand rule.

    Derived arrays are cached properties (the mesh is immutable by convention).
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str = field(default="", compare=False)
    #: the voxel (mm) of the lattice a marching-cubes mesh was contoured on, or None: a claim
    #: the checker verifies before it uses it (:mod:`bonescaffold.mesh.lattice_intersection`)
    lattice_voxel: float | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "vertices", np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        )
        object.__setattr__(
            self, "faces", np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        )

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @cached_property
    def triangles(self) -> np.ndarray:
        """(m, 3, 3) corner coordinates per face, mm."""
        return self.vertices[self.faces]

    @cached_property
    def face_cross(self) -> np.ndarray:
        """(m, 3) un-normalised face normals (|cross| = 2 * area)."""
        t = self.triangles
        return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])

    @cached_property
    def face_areas(self) -> np.ndarray:
        return 0.5 * np.linalg.norm(self.face_cross, axis=1)

    @cached_property
    def face_normals(self) -> np.ndarray:
        n = self.face_cross
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)

    @cached_property
    def area(self) -> float:
        return float(self.face_areas.sum())

    @cached_property
    def volume(self) -> float:
        """Signed enclosed volume (mm³), divergence theorem; positive when outward-oriented."""
        if self.n_faces == 0:
            return 0.0
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        # Centre on the bounding box to keep the sum well conditioned far from the origin.
        lo, hi = self.bounds
        c = 0.5 * (lo + hi)
        f = np.ascontiguousarray(self.faces, dtype=np.int64)
        return float(_signed_volume6(v, f, c)) / 6.0

    @cached_property
    def edges(self) -> np.ndarray:
        """(3m, 2) directed half-edges (v0→v1, v1→v2, v2→v0) in face order."""
        f = self.faces
        return np.stack([f, np.roll(f, -1, axis=1)], axis=2).reshape(-1, 2)

    @cached_property
    def edge_lengths(self) -> np.ndarray:
        """(3m,) lengths of the half-edges, mm (each interior edge appears twice)."""
        e = self.edges
        return np.linalg.norm(self.vertices[e[:, 0]] - self.vertices[e[:, 1]], axis=1)

    @cached_property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return column_bounds(self.vertices)

    @property
    def extent(self) -> np.ndarray:
        lo, hi = self.bounds
        return hi - lo

    def transformed(self, matrix: np.ndarray) -> Mesh:
        """Apply a 4x4 affine (mm); faces are flipped if the transform mirrors."""
        m = np.asarray(matrix, dtype=np.float64)
        v = self.vertices @ m[:3, :3].T + m[:3, 3]
        f = self.faces[:, ::-1] if np.linalg.det(m[:3, :3]) < 0 else self.faces
        return Mesh(v, f, self.name)

    def __repr__(self) -> str:
        return f"Mesh(vertices={self.n_vertices}, faces={self.n_faces}, name={self.name!r})"


def column_bounds(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The least and the greatest value of each column of an (n, 3) array (n >= 1): what
    ``v.min(axis=0), v.max(axis=0)`` give, NaN included, as float64 (mm for vertices), in one
    parallel pass (NumPy's reduction across the rows of a 3-column array is strided)."""
    a = np.ascontiguousarray(v, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        return a.min(axis=0), a.max(axis=0)  # NumPy's own errors and shapes
    n_chunks = max(1, min(64, len(a) // 16384))
    lo, hi = _column_bounds(a, n_chunks)
    return lo, hi


@njit(cache=True, nogil=True, parallel=True)
def _column_bounds(a, n_chunks):  # pragma: no cover - jitted
    n = a.shape[0]
    step = (n + n_chunks - 1) // n_chunks
    los = np.empty((n_chunks, 3))
    his = np.empty((n_chunks, 3))
    nans = np.zeros((n_chunks, 3), np.bool_)
    for c in prange(n_chunks):
        r0 = c * step
        for k in range(3):
            lo = hi = a[min(r0, n - 1), k]
            bad = False
            for r in range(r0, min(n, r0 + step)):
                x = a[r, k]
                if x < lo:
                    lo = x
                elif x > hi:
                    hi = x
                elif x != x:
                    bad = True
            los[c, k], his[c, k], nans[c, k] = lo, hi, bad or lo != lo
    lo = los[0].copy()
    hi = his[0].copy()
    for c in range(1, n_chunks):
        for k in range(3):
            lo[k] = min(lo[k], los[c, k])
            hi[k] = max(hi[k], his[c, k])
    for k in range(3):
        for c in range(n_chunks):
            if nans[c, k]:
                lo[k] = hi[k] = np.nan
    return lo, hi


@njit(cache=True, nogil=True, parallel=True)
def _signed_volume6(V, F, c):  # pragma: no cover - jitted
    """Six times the signed volume: sum over faces of det(a - c, b - c, c' - c), without
    materialising the (m, 3, 3) corners. Fixed ranges summed in order: the same bits on any
    number of threads."""
    m = F.shape[0]
    nchunk = min(m, 256)
    part = np.zeros(nchunk)
    for k in prange(nchunk):
        s = 0.0
        for f in range(k * m // nchunk, (k + 1) * m // nchunk):
            a0 = V[F[f, 0], 0] - c[0]
            a1 = V[F[f, 0], 1] - c[1]
            a2 = V[F[f, 0], 2] - c[2]
            b0 = V[F[f, 1], 0] - c[0]
            b1 = V[F[f, 1], 1] - c[1]
            b2 = V[F[f, 1], 2] - c[2]
            d0 = V[F[f, 2], 0] - c[0]
            d1 = V[F[f, 2], 1] - c[1]
            d2 = V[F[f, 2], 2] - c[2]
            s += a0 * (b1 * d2 - b2 * d1) + a1 * (b2 * d0 - b0 * d2) + a2 * (b0 * d1 - b1 * d0)
        part[k] = s
    total = 0.0
    for k in range(nchunk):
        total += part[k]
    return total
