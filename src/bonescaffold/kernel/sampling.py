"""Point sampling of level-set grids inside Numba kernels (trilinear, world coordinates).

:meth:`LevelSet.sample` does the same from Python for arrays of points; kernels that sample
one point at a time (marching, projecting, guarding a collapse) call :func:`trilinear`.
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always")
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
