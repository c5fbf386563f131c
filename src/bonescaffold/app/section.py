"""The cross-section view: a mesh cut by a plane, for the eye (never written)."""

from __future__ import annotations

import numpy as np

from ..mesh.core import Mesh


def clip_mesh(mesh: Mesh, point, normal) -> Mesh:
    """The triangles of ``mesh`` with a corner on the negative side of the plane through
    ``point`` (mm) with ``normal``: the part in front of a cut, open along the cut (drawn
    double-sided, so the inside of a wall shows)."""
    n = np.asarray(normal, dtype=np.float64)
    side = (mesh.vertices - np.asarray(point, dtype=np.float64)) @ n <= 0.0
    keep = side[mesh.faces].any(axis=1)
    faces = mesh.faces[keep]
    used, inverse = np.unique(faces, return_inverse=True)
    return Mesh(mesh.vertices[used], inverse.reshape(-1, 3), name=mesh.name)
