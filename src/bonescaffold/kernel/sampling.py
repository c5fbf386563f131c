"""Point sampling of level-set grids (trilinear, world coordinates in mm).

Kernels that sample one point at a time (marching, projecting, guarding a collapse) call
:func:`trilinear`; :func:`trilinear_points` samples an array of points with it in parallel,
for grids that are not level sets (depth maps) or a value of their own beyond the box.
:meth:`LevelSet.sample` samples a level set from Python (+band beyond the box).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, nogil=True, inline="always")
def trilinear(values, off, h, outside, x, y, z):  # pragma: no cover - jitted
    """Trilinear value of ``values`` (samples at ``(off + ijk) * h``) at world (x, y, z), mm;
    ``outside`` beyond the box (points on its last sample planes are inside)."""
    nx, ny, nz = values.shape
    u = x / h - off[0]
    v = y / h - off[1]
    w = z / h - off[2]
    if not (u >= 0.0 and v >= 0.0 and w >= 0.0 and u <= nx - 1 and v <= ny - 1 and w <= nz - 1):
        return outside
    i = min(int(u), nx - 2)
    j = min(int(v), ny - 2)
    k = min(int(w), nz - 2)
    fu, fv, fw = u - i, v - j, w - k
    c00 = values[i, j, k] * (1 - fu) + values[i + 1, j, k] * fu
    c10 = values[i, j + 1, k] * (1 - fu) + values[i + 1, j + 1, k] * fu
    c01 = values[i, j, k + 1] * (1 - fu) + values[i + 1, j, k + 1] * fu
    c11 = values[i, j + 1, k + 1] * (1 - fu) + values[i + 1, j + 1, k + 1] * fu
    c0 = c00 * (1 - fv) + c10 * fv
    c1 = c01 * (1 - fv) + c11 * fv
    return c0 * (1 - fw) + c1 * fw


@njit(cache=True, nogil=True, parallel=True)
def _trilinear_many(values, off, h, outside, pts):  # pragma: no cover - jitted
    out = np.empty(pts.shape[0])
    for q in prange(pts.shape[0]):
        out[q] = trilinear(values, off, h, outside, pts[q, 0], pts[q, 1], pts[q, 2])
    return out


def trilinear_points(
    values: np.ndarray, offset: np.ndarray, voxel: float, outside: float, points: np.ndarray
) -> np.ndarray:
    """Trilinear values (float64) of a grid at world points.

    Parameters
    ----------
    values : (nx, ny, nz) samples at ``(offset + ijk) * voxel``, mm.
    offset : (3,) lattice index of ``values[0, 0, 0]``.
    voxel : sample spacing, mm.
    outside : the value beyond the box.
    points : (n, 3) world points, mm.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    off = np.asarray(offset).astype(np.float64)
    return _trilinear_many(values, off, float(voxel), float(outside), pts)
