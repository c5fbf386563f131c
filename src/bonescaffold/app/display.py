"""The meshes the browser draws: each mesh reduced to a triangle budget, for the eye only.

A browser without a GPU (software WebGL) draws in time proportional to the triangles in the
scene, and a surface measured in voxels of 0.2 mm has far more triangles than a screen has
pixels to show them. Every drawn mesh above the budget is therefore reduced by quadric edge
collapse (``fast_simplification``, Garland–Heckbert error quadrics), which keeps the shape
to within a small fraction of a voxel where the surface is smooth. Picking, the engine and
every written file use the full-resolution meshes; nothing drawn is ever measured.
"""

from __future__ import annotations

import threading

import numpy as np

from ..errors import ParameterError
from ..mesh.core import Mesh

#: the default budget, triangles per drawn mesh (0: every mesh drawn as it is)
DISPLAY_TRIANGLES = 25_000

#: the budgets offered in the View tab (0: full detail)
DISPLAY_CHOICES = (0, 400_000, 200_000, 100_000, 50_000, 25_000)

#: fast_simplification keeps its working mesh in C++ globals: two reductions at once (the
#: studio's engine thread and a page event) would corrupt each other's results
_SIMPLIFY_LOCK = threading.Lock()


def display_mesh(mesh: Mesh, max_triangles: int = DISPLAY_TRIANGLES) -> Mesh:
    """``mesh`` itself when it has at most ``max_triangles`` triangles (or the budget is 0),
    else a quadric-decimated copy with at most that many (vertices in mm, as ``mesh``).

    Triangles that the reduction leaves with a repeated vertex are dropped, so the result is
    always a valid triangle list; it is meant for drawing, not for printing.
    """
    if max_triangles < 0:
        raise ParameterError(
            f"max_triangles must be 0 (full detail) or positive, not {max_triangles}"
        )
    if max_triangles == 0 or mesh.n_faces <= max_triangles:
        return mesh
    import fast_simplification

    v = np.ascontiguousarray(mesh.vertices, dtype=np.float32)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int32)
    reduction = 1.0 - max_triangles / mesh.n_faces
    with _SIMPLIFY_LOCK:
        v_out, f_out = fast_simplification.simplify(v, f, target_reduction=reduction)
    f_out = np.asarray(f_out, dtype=np.int64)
    ok = (f_out[:, 0] != f_out[:, 1]) & (f_out[:, 1] != f_out[:, 2]) & (f_out[:, 0] != f_out[:, 2])
    return Mesh(np.asarray(v_out, dtype=np.float64), f_out[ok], name=mesh.name)
