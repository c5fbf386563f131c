"""Volume and surface area integrated straight from the field.

Both use a smoothed Heaviside / delta of half-width ``eps`` (default 1.5 voxels), which is
second-order accurate for a signed distance field; cross-check against the mesh volume.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .levelset import LevelSet


@njit(cache=True, nogil=True, parallel=True)
def _heaviside_sum(values, eps):  # pragma: no cover - jitted
    nx = values.shape[0]
    partial = np.zeros(nx)
    inv = 1.0 / eps
    for i in prange(nx):
        s = 0.0
        for j in range(values.shape[1]):
            for k in range(values.shape[2]):
                f = values[i, j, k]
                if f <= -eps:
                    s += 1.0
                elif f < eps:
                    t = -f * inv
                    s += 0.5 * (1.0 + t + np.sin(np.pi * t) / np.pi)
        partial[i] = s
    return partial.sum()


def volume(ls: LevelSet, eps_voxels: float = 1.5) -> float:
    """Enclosed volume in mm³ (inside = negative values)."""
    eps = eps_voxels * ls.voxel
    return float(_heaviside_sum(ls.values, eps)) * ls.voxel**3


def area(ls: LevelSet, eps_voxels: float = 1.5) -> float:
    """Surface area in mm² = ∫ δ_eps(f) |∇f| dV."""
    eps = eps_voxels * ls.voxel
    f = ls.values.astype(np.float64)
    near = np.abs(f) < eps
    if not near.any():
        return 0.0
    g = np.gradient(f, ls.voxel)
    grad = np.sqrt(g[0][near] ** 2 + g[1][near] ** 2 + g[2][near] ** 2)
    delta = (1.0 + np.cos(np.pi * f[near] / eps)) / (2.0 * eps)
    return float((delta * grad).sum()) * ls.voxel**3


def voxel_volume(ls: LevelSet) -> float:
    """Volume (mm³) of the samples strictly inside: the measure of sample-exact Booleans
    (two level sets sharing a face have no common inside sample)."""
    return float(np.count_nonzero(ls.values < 0)) * ls.voxel**3
