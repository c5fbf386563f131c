"""Sheet TPMS (triply periodic minimal surface) scaffolds confined to a solid scaffold, with a
solid rim where the sheet is cut by the boundary (paper A.3.3).

Conventions
-----------
Millimetres; level sets negative inside. Pattern coordinates are the frame's local coordinates
``u = R (x - origin)`` (rows of ``R`` are the local axes in world, see
:class:`~bonescaffold.porous.common.LatticeFrame`); the surfaces are written in the phase
``X = 2 pi u_x / L`` (same for Y, Z), so every surface repeats with period ``L = cell_size``
along each local axis.

Surfaces (standard nodal approximations; the level ``c`` is the one whose two sides fill the
cell 50/50, so the two channel systems of the sheet are balanced):

==================  ===========================================================  ========
kind                f(X, Y, Z)                                                   c
==================  ===========================================================  ========
gyroid              sinX cosY + sinY cosZ + sinZ cosX                            0
schwarz-p           cosX + cosY + cosZ                                           0
schwarz-d           sinX sinY sinZ + sinX cosY cosZ + cosX sinY cosZ             0
                    + cosX cosY sinZ
neovius             3 (cosX + cosY + cosZ) + 4 cosX cosY cosZ                    0
iwp                 2 (cosX cosY + cosY cosZ + cosZ cosX) - (cos2X + cos2Y       0.2315
                    + cos2Z)
fischer-koch-s      cos2X sinY cosZ + cosX cos2Y sinZ + sinX cosY cos2Z          0
lidinoid            0.5 (sin2X cosY sinZ + sin2Y cosZ sinX + sin2Z cosX sinY)    0 (*)
                    - 0.5 (cos2X cos2Y + cos2Y cos2Z + cos2Z cos2X) + 0.15
==================  ===========================================================  ========

Gyroid, Schwarz P/D, Neovius and Fischer-Koch S are balanced at 0 by symmetry (a point
reflection or a half-cell translation maps f to -f). The I-WP nodal surface is balanced at
c = 0.2315 (0 would split the cell 46.9/53.1). (*) The Lidinoid nodal surface is kept at the
literature's level (the ``+ 0.15`` above), whose sides fill 38.4/61.6 % of the cell: its 50 %
level (0.1443) lies 0.006 from a critical value (0.15), where the gradient on the surface falls
to 3 % of its mean (a near-pinch that would give the sheet needle-thin necks).

Method
------
1. **True wall thickness.** The signed distance ``D`` (mm) to the surface ``f = c`` is computed
   once per call on a periodic table of one cell (``n^3`` samples, ``n = L / voxel`` clipped to
   [48, 160]): table samples next to the surface get their exact closest point by the
   closest-point iteration ``y <- p - (f(y) + grad f(y).(p - y)) grad f(y) / |grad f(y)|^2``
   (its fixed points are the surface points whose normal passes through p); every other
   sample takes the closest point of its nearest such seed (a Euclidean distance transform
   with indices on the table padded periodically) and refines it with the same iteration.
   The world lattice reads ``D`` by periodic trilinear interpolation in local coordinates, and
   the sheet is ``|D| - t/2``: a wall of thickness ``t`` mm measured along the surface normal,
   not an iso-value band of ``f`` (whose width in mm varies as ``1/|grad f|``: by a factor of
   1.2 along the gyroid, 1.7 the Schwarz P, 4.9 the Neovius, 5.2 the Lidinoid). ``t`` may be
   a callable of world points (graded walls).
2. **Confine.** ``max(sheet, solid)``: the pattern never leaves the solid.
3. **Rim** (``rim=True``; paper: "a seam or an edge is created near sharp regions ... by
   Boolean subtracting a smoothed out solid from the pre-smoothed geometry"). All of it is
   part of the porous pattern and counts as material in the porosity.

   * *Edge seam.* The solid's sharp convex edges are creases of its distance field: inside
     samples within ``d = clip(t/2, 1.5 voxel, band - voxel)`` of the surface where, along
     one of nine lattice directions (axes and face diagonals), the second difference over the
     step exceeds 0.6 voxel (a gradient jump of 0.6: dihedral angles up to about 135 deg;
     also the mid-plane of any part thinner than about ``2 d``). A concave edge kinks the
     outside distance the other way and is not picked. Each crease sample goes onto the edge
     by a Newton step along its gradient (``x - f grad f / |grad f|^2``; it stays put where
     the gradient vanishes, in a thin part) and the seam is the solid within ``t`` (the local
     wall thickness) of those points: a rounded bar of radius ``t`` along every sharp edge (a
     quarter cylinder, about ``pi t^2 / 4`` mm^3 per mm, at a right-angled edge), and thin
     parts made solid. It holds the sheet's cut ends and, unlike the difference with a
     smoothed solid, never tapers to a sliver.
   * *Bridges.* Every piece of the pattern still not connected to the largest one
     (6-connected samples, the test of
     :func:`~bonescaffold.porous.common.keep_largest_component`) gets a strut of diameter
     ``t`` from its sample closest to the largest piece to that piece's nearest sample (k-d
     tree), inside the solid; bridged pieces join, and this repeats a few rounds. Pieces more
     than a cell away, in another component of the solid, or touching only diagonally
     across the boundary are left to ``keep_largest_component``.
   * *Closed pores.* A pore that no longer reaches the outside of the solid through
     face-adjacent samples (closed off by the seam or a bridge) would be a separate inner
     shell of the mesh and trap powder or resin: it is filled.

   On the phantom's solid scaffold (gyroid, 8 mm cells, 1 mm walls) the rim is 3.4 % of the
   solid's volume at voxel 0.2 mm (5 % at 0.5 mm, where more thin parts are filled), almost
   all of it seam; bridges add 0.1 %.

Accuracy (tests/porous/test_tpms.py): measured along the normal of the analytic surface, the
walls are within 1 % of ``t`` (median; 5th-95th percentile within 1 %) at ``t = 5`` voxels
for all seven surfaces, and within 3 % at 2 voxels; the sheet's volume in a block of whole cells
is that of parallel surfaces, ``A t + t^3/12 int K``, within 1.1 %.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import ParameterError
from ..kernel.fields import capsules
from ..kernel.levelset import DTYPE, LevelSet, overlap_slices
from .common import LatticeFrame, check_cell_size, fill_closed_pores, frame_arrays
from .names import TPMS_KINDS  # the surfaces of :func:`tpms_sheet`

#: level c of each surface (see the module docstring)
_LEVELS = (0.0, 0.0, 0.0, 0.0, 0.2315, 0.0, 0.0)
#: largest channel radius, in cells, of each side (-, +) of the surface: a wall thicker than
#: twice the larger one closes every channel
CHANNEL_RADIUS = {
    "gyroid": (0.2297, 0.2297),
    "schwarz-p": (0.4330, 0.4330),
    "schwarz-d": (0.2165, 0.2165),
    "neovius": (0.4139, 0.4139),
    "iwp": (0.2218, 0.2782),
    "fischer-koch-s": (0.1522, 0.1522),
    "lidinoid": (0.1221, 0.1380),
}

_TWO_PI = 2.0 * np.pi
#: table samples per cell: at least this many, and at least one per world voxel
_TABLE_MIN, _TABLE_MAX = 48, 160
#: edge seam: a crease is a second difference above this many voxels per step
_EDGE_KINK = 0.6
#: bridges: rounds, and the longest bridge in cells
_BRIDGE_ROUNDS = 4
_BRIDGE_MAX_CELLS = 1.0


# ------------------------------------------------------------------------------------------
# The surfaces
# ------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, inline="always")
def _tpms(kind, x, y, z):  # pragma: no cover - jitted
    """f and its gradient at the phase point (x, y, z) (radians)."""
    sx, cx = np.sin(x), np.cos(x)
    sy, cy = np.sin(y), np.cos(y)
    sz, cz = np.sin(z), np.cos(z)
    if kind == 0:  # gyroid
        f = sx * cy + sy * cz + sz * cx
        return f, cx * cy - sz * sx, cy * cz - sx * sy, cz * cx - sy * sz
    if kind == 1:  # Schwarz P
        return cx + cy + cz, -sx, -sy, -sz
    if kind == 2:  # Schwarz D
        f = sx * sy * sz + sx * cy * cz + cx * sy * cz + cx * cy * sz
        gx = cx * sy * sz + cx * cy * cz - sx * sy * cz - sx * cy * sz
        gy = sx * cy * sz - sx * sy * cz + cx * cy * cz - cx * sy * sz
        gz = sx * sy * cz - sx * cy * sz - cx * sy * sz + cx * cy * cz
        return f, gx, gy, gz
    if kind == 3:  # Neovius
        f = 3.0 * (cx + cy + cz) + 4.0 * cx * cy * cz
        gx = -sx * (3.0 + 4.0 * cy * cz)
        gy = -sy * (3.0 + 4.0 * cx * cz)
        gz = -sz * (3.0 + 4.0 * cx * cy)
        return f, gx, gy, gz
    c2x, c2y, c2z = 2.0 * cx * cx - 1.0, 2.0 * cy * cy - 1.0, 2.0 * cz * cz - 1.0
    s2x, s2y, s2z = 2.0 * sx * cx, 2.0 * sy * cy, 2.0 * sz * cz
    if kind == 4:  # I-WP
        f = 2.0 * (cx * cy + cy * cz + cz * cx) - (c2x + c2y + c2z)
        gx = -2.0 * sx * (cy + cz) + 2.0 * s2x
        gy = -2.0 * sy * (cx + cz) + 2.0 * s2y
        gz = -2.0 * sz * (cx + cy) + 2.0 * s2z
        return f, gx, gy, gz
    if kind == 5:  # Fischer-Koch S
        f = c2x * sy * cz + cx * c2y * sz + sx * cy * c2z
        gx = -2.0 * s2x * sy * cz - sx * c2y * sz + cx * cy * c2z
        gy = c2x * cy * cz - 2.0 * cx * s2y * sz - sx * sy * c2z
        gz = -c2x * sy * sz + cx * c2y * cz - 2.0 * sx * cy * s2z
        return f, gx, gy, gz
    # Lidinoid
    f = (
        0.5 * (s2x * cy * sz + s2y * cz * sx + s2z * cx * sy)
        - 0.5 * (c2x * c2y + c2y * c2z + c2z * c2x)
        + 0.15
    )
    gx = 0.5 * (2.0 * c2x * cy * sz + s2y * cz * cx - s2z * sx * sy) + s2x * (c2y + c2z)
    gy = 0.5 * (-s2x * sy * sz + 2.0 * c2y * cz * sx + s2z * cx * cy) + s2y * (c2x + c2z)
    gz = 0.5 * (s2x * cy * cz - s2y * sz * sx + 2.0 * c2z * cx * sy) + s2z * (c2x + c2y)
    return f, gx, gy, gz


def tpms_value(kind: str, x, y, z) -> np.ndarray:
    """The nodal function ``f - c`` of ``kind`` at phase points (radians, broadcast arrays)."""
    k = _kind_id(kind)
    pts = np.stack(np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (x, y, z))), -1)
    return _values(k, _LEVELS[k], pts.reshape(-1, 3)).reshape(pts.shape[:-1])


@njit(cache=True, nogil=True, parallel=True)
def _values(kind, level, pts):  # pragma: no cover - jitted
    out = np.empty(pts.shape[0])
    for q in prange(pts.shape[0]):
        out[q] = _tpms(kind, pts[q, 0], pts[q, 1], pts[q, 2])[0] - level
    return out


@njit(cache=True, nogil=True)
def _closest_on_surface(kind, level, px, py, pz, cx, cy, cz, n_iter):  # pragma: no cover
    """Closest point of {f = level} to p, iterated from the surface point c (phase units).

    Each step goes to the foot of p on the tangent plane of the level through the current
    point; two Newton projections put the result back on the surface. Returns the point and
    its distance to p (inf if the gradient vanished).
    """
    for it in range(n_iter + 2):
        f, ax, ay, az = _tpms(kind, cx, cy, cz)
        f -= level
        gg = ax * ax + ay * ay + az * az
        if not gg > 1e-24:
            return cx, cy, cz, np.inf
        if it < n_iter:
            lam = (f + ax * (px - cx) + ay * (py - cy) + az * (pz - cz)) / gg
            cx, cy, cz = px - lam * ax, py - lam * ay, pz - lam * az
        else:
            lam = f / gg
            cx, cy, cz = cx - lam * ax, cy - lam * ay, cz - lam * az
    d = np.sqrt((px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2)
    return cx, cy, cz, d


# ------------------------------------------------------------------------------------------
# The periodic distance table
# ------------------------------------------------------------------------------------------

_NB6 = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])


@njit(cache=True, nogil=True, parallel=True)
def _table_seeds(kind, level, n, nb, fv, cp):  # pragma: no cover - jitted
    """fv = f - c on the table; cp = closest point of each sample next to the surface (NaN
    elsewhere), phase units."""
    hp = 2.0 * np.pi / n
    for i in prange(n):
        for j in range(n):
            for k in range(n):
                fv[i, j, k] = _tpms(kind, i * hp, j * hp, k * hp)[0] - level
    for i in prange(n):
        for j in range(n):
            for k in range(n):
                side = fv[i, j, k] >= 0.0
                seed = False
                for q in range(6):
                    ii = (i + nb[q, 0]) % n
                    jj = (j + nb[q, 1]) % n
                    kk = (k + nb[q, 2]) % n
                    if (fv[ii, jj, kk] >= 0.0) != side:
                        seed = True
                cp[i, j, k, 0] = np.nan
                if seed:
                    px, py, pz = i * hp, j * hp, k * hp
                    cx, cy, cz, d = _closest_on_surface(kind, level, px, py, pz, px, py, pz, 6)
                    if d < 2.0 * hp:
                        cp[i, j, k, 0], cp[i, j, k, 1], cp[i, j, k, 2] = cx, cy, cz


@njit(cache=True, nogil=True, parallel=True)
def _table_finish(kind, level, n, cp, ind, fv, reach, out):  # pragma: no cover - jitted
    """Signed distance (cells) of every table sample from its nearest seed's closest point,
    refined by the closest-point iteration where it is below ``reach`` (phase units)."""
    hp = 2.0 * np.pi / n
    for i in prange(n):
        for j in range(n):
            for k in range(n):
                px, py, pz = i * hp, j * hp, k * hp
                a, b, c = ind[0, i, j, k], ind[1, i, j, k], ind[2, i, j, k]
                qa, qb, qc = ((a % n) + n) % n, ((b % n) + n) % n, ((c % n) + n) % n
                # the seed's closest point, moved to the periodic image next to p
                cx = cp[qa, qb, qc, 0] + (a - qa) * hp
                cy = cp[qa, qb, qc, 1] + (b - qb) * hp
                cz = cp[qa, qb, qc, 2] + (c - qc) * hp
                d = np.sqrt((px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2)
                if d <= reach:
                    d2 = _closest_on_surface(kind, level, px, py, pz, cx, cy, cz, 4)[3]
                    if d2 < d:
                        d = d2
                d /= 2.0 * np.pi
                out[i, j, k] = d if fv[i, j, k] >= 0.0 else -d


def distance_table(kind: str, n: int, reach_cells: float) -> np.ndarray:
    """Signed distance (in cells, i.e. mm / cell_size) to the surface of ``kind`` on an
    ``n^3`` periodic table of one cell (sample ``[i, j, k]`` at local ``(i, j, k) / n``).

    Exact (to the closest-point iteration's convergence) wherever ``|D| <= reach_cells``; an
    upper bound of the distance beyond (values there are only ever clamped).
    """
    k = _kind_id(kind)
    level = _LEVELS[k]
    fv = np.empty((n, n, n))
    cp = np.empty((n, n, n, 3))
    _table_seeds(k, level, n, _NB6, fv, cp)
    seed = ~np.isnan(cp[..., 0])
    pad = min(n, int(np.ceil(reach_cells * n)) + 2)
    _, ind = ndimage.distance_transform_edt(~np.pad(seed, pad, mode="wrap"), return_indices=True)
    core = slice(pad, pad + n)
    ind = np.ascontiguousarray(ind[:, core, core, core], dtype=np.int64) - pad
    out = np.empty((n, n, n))
    _table_finish(k, level, n, cp, ind, fv, reach_cells * _TWO_PI, out)
    return out


# ------------------------------------------------------------------------------------------
# The sheet on the world lattice
# ------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, inline="always")
def _lookup(table, n, gx, gy, gz):  # pragma: no cover - jitted
    """Periodic trilinear lookup of the table at cell coordinates (gx, gy, gz) × n."""
    fx, fy, fz = np.floor(gx), np.floor(gy), np.floor(gz)
    tx, ty, tz = gx - fx, gy - fy, gz - fz
    i0 = int(fx) % n
    j0 = int(fy) % n
    k0 = int(fz) % n
    i1, j1, k1 = (i0 + 1) % n, (j0 + 1) % n, (k0 + 1) % n
    c00 = table[i0, j0, k0] * (1 - tz) + table[i0, j0, k1] * tz
    c01 = table[i0, j1, k0] * (1 - tz) + table[i0, j1, k1] * tz
    c10 = table[i1, j0, k0] * (1 - tz) + table[i1, j0, k1] * tz
    c11 = table[i1, j1, k0] * (1 - tz) + table[i1, j1, k1] * tz
    c0 = c00 * (1 - ty) + c01 * ty
    c1 = c10 * (1 - ty) + c11 * ty
    return c0 * (1 - tx) + c1 * tx


@njit(cache=True, nogil=True, parallel=True)
def _sheet(
    solid, offset, h, band, table, cell, rot, origin, half_t, graded, out
):  # pragma: no cover
    """out = max(|D| - t/2, solid), clamped to the band; D by periodic trilinear lookup."""
    nx, ny, nz = solid.shape
    n = table.shape[0]
    inv = n / cell
    for i in prange(nx):
        x = (offset[0] + i) * h - origin[0]
        for j in range(ny):
            y = (offset[1] + j) * h - origin[1]
            for k in range(nz):
                s = solid[i, j, k]
                if s >= band:
                    out[i, j, k] = band
                    continue
                z = (offset[2] + k) * h - origin[2]
                gx = (rot[0, 0] * x + rot[0, 1] * y + rot[0, 2] * z) * inv
                gy = (rot[1, 0] * x + rot[1, 1] * y + rot[1, 2] * z) * inv
                gz = (rot[2, 0] * x + rot[2, 1] * y + rot[2, 2] * z) * inv
                d = abs(_lookup(table, n, gx, gy, gz)) * cell
                v = d - (half_t[i, j, k] if graded else half_t[0, 0, 0])
                if s > v:
                    v = s
                out[i, j, k] = min(band, max(-band, v))


@njit(cache=True, nogil=True, parallel=True)
def _sheet_blend(
    solid, offset, h, band, table, levels, zlo, zw, rot, origin, half_t, graded, out
):  # pragma: no cover - jitted
    """As :func:`_sheet` with the cell size of zone ``zlo`` blended (weight ``zw``) into the
    next zone's: D = (1 - w) D(L_k) + w D(L_k+1), each D in mm."""
    nx, ny, nz = solid.shape
    n = table.shape[0]
    for i in prange(nx):
        x = (offset[0] + i) * h - origin[0]
        for j in range(ny):
            y = (offset[1] + j) * h - origin[1]
            for k in range(nz):
                s = solid[i, j, k]
                if s >= band:
                    out[i, j, k] = band
                    continue
                z = (offset[2] + k) * h - origin[2]
                ux = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2] * z
                uy = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2] * z
                uz = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2] * z
                q = zlo[i, j, k]
                w = zw[i, j, k]
                cell = levels[q]
                inv = n / cell
                d = _lookup(table, n, ux * inv, uy * inv, uz * inv) * cell
                if w > 0:
                    cell2 = levels[q + 1]
                    inv2 = n / cell2
                    d2 = _lookup(table, n, ux * inv2, uy * inv2, uz * inv2) * cell2
                    d = (1 - w) * d + w * d2
                v = abs(d) - (half_t[i, j, k] if graded else half_t[0, 0, 0])
                if s > v:
                    v = s
                out[i, j, k] = min(band, max(-band, v))


def _half_thickness(
    thickness: float | Callable, solid: LevelSet, cell: float
) -> tuple[np.ndarray, bool]:
    """Half the wall thickness (mm) as a (1, 1, 1) array, or per sample where the solid is
    within its band for a callable; validated against the voxel and the cell."""
    h = solid.voxel
    if not callable(thickness):
        try:
            t = float(thickness)
        except (TypeError, ValueError):
            raise ParameterError(
                f"sheet thickness must be a number of mm or a function, got {thickness!r}"
            ) from None
        _check_thickness(t, t, h, cell)
        return np.full((1, 1, 1), 0.5 * t, DTYPE), False
    active = np.nonzero(solid.values < solid.band)
    half = np.full(solid.shape, np.float32(0.5 * h), DTYPE)
    step = 1 << 20
    for q in range(0, len(active[0]), step):
        idx = tuple(a[q : q + step] for a in active)
        x, y, z = ((solid.offset[a] + idx[a]) * h for a in range(3))
        try:
            t = np.broadcast_to(np.asarray(thickness(x, y, z), dtype=np.float64), x.shape)
        except ValueError:
            raise ParameterError("the thickness function must return one value per point") from None
        if not np.all(np.isfinite(t)):
            raise ParameterError("the thickness function returned non-finite values")
        half[idx] = 0.5 * t
    inside = solid.values < 0
    vals = 2.0 * half[inside] if inside.any() else np.array([2.0 * h])
    _check_thickness(float(vals.min()), float(vals.max()), h, cell)
    return half, True


def _check_thickness(t_min: float, t_max: float, voxel: float, cell: float) -> None:
    if not (np.isfinite(t_min) and t_min > 0):
        raise ParameterError(f"sheet thickness must be a positive number of mm, got {t_min!r}")
    if not t_max < 0.5 * cell:
        raise ParameterError(
            f"sheet thickness {t_max:g} mm must be below half the cell size ({0.5 * cell:g} mm)",
            key="thickness",
        )
    if t_min < 2.0 * voxel:
        raise ParameterError(
            f"sheet thickness {t_min:g} mm is below 2 voxels at voxel {voxel:g} mm: it cannot be "
            f"resolved; use a thickness of at least {2.0 * voxel:g} mm or a voxel of at most "
            f"{0.5 * t_min:g} mm",
            key="thickness",
        )


def _kind_id(kind: str) -> int:
    if kind not in TPMS_KINDS:
        raise ParameterError(f"unknown TPMS kind {kind!r}; valid kinds: {', '.join(TPMS_KINDS)}")
    return TPMS_KINDS.index(kind)


# ------------------------------------------------------------------------------------------
# Rim: edge seam and bridges
# ------------------------------------------------------------------------------------------


#: directions of the second differences that find creases: the axes and the face diagonals
_CREASE_DIRS = np.array(
    [
        [1, 0, 0],
        [0, 1, 0],
        [0, 0, 1],
        [1, 1, 0],
        [1, -1, 0],
        [1, 0, 1],
        [1, 0, -1],
        [0, 1, 1],
        [0, 1, -1],
    ]
)


@njit(cache=True, nogil=True, parallel=True)
def _crease_mask(v, band, depth, kink, dirs, out):  # pragma: no cover - jitted
    """Inside samples shallower than ``depth`` where the field has a V-shaped kink: along some
    direction the second difference, over the step, exceeds ``kink`` (mm). A convex edge of
    the solid is a ridge of its depth (positive second difference); a concave edge is a kink
    of the outside distance (negative), so it is not picked."""
    nx, ny, nz = v.shape
    lim = band * (1.0 - 1e-6)
    steps = np.sqrt((dirs * dirs).sum(axis=1).astype(np.float64))
    for i in prange(1, nx - 1):
        for j in range(1, ny - 1):
            for k in range(1, nz - 1):
                s = v[i, j, k]
                if not (-depth <= s < 0.0):
                    continue
                for q in range(dirs.shape[0]):
                    di, dj, dk = dirs[q, 0], dirs[q, 1], dirs[q, 2]
                    a = v[i + di, j + dj, k + dk]
                    b = v[i - di, j - dj, k - dk]
                    if abs(a) >= lim or abs(b) >= lim:
                        continue  # clamped: not a distance there
                    if (a + b - 2.0 * s) > kink * steps[q]:
                        out[i, j, k] = True
                        break


def _edge_points(solid: LevelSet, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """World points (n, 3) on the solid's sharp convex edges and on its parts thinner than
    about twice ``depth`` (mm), and the flat index of the crease sample each comes from."""
    h = solid.voxel
    depth = min(max(depth, 1.5 * h), solid.band - 1.01 * h)
    mask = np.zeros(solid.shape, dtype=np.bool_)
    if depth > 0:
        kink = np.float32(_EDGE_KINK * h)
        _crease_mask(
            solid.values, np.float32(solid.band), np.float32(depth), kink, _CREASE_DIRS, mask
        )
    flat = np.flatnonzero(mask)
    if len(flat) == 0:
        return np.zeros((0, 3)), flat
    v = solid.values.ravel()
    strides = np.array([solid.shape[1] * solid.shape[2], solid.shape[2], 1])
    g = np.stack([v[flat + st].astype(np.float64) - v[flat - st] for st in strides], axis=1)
    g /= 2.0 * h
    gg = np.einsum("ij,ij->i", g, g)
    x = (solid.offset + np.column_stack(np.unravel_index(flat, solid.shape))) * h
    # a Newton step along the gradient lands on the edge; where the gradient vanishes (the
    # mid-plane of a thin part) the sample itself is kept
    step = np.where(gg > 0.1, v[flat] / np.maximum(gg, 0.1), 0.0)
    return x - step[:, None] * g, flat


def _add_struts(values: np.ndarray, segments: np.ndarray, radii: np.ndarray, solid: LevelSet):
    """values = min(values, max(capsules, solid)) in place, on the capsules' own box."""
    caps = capsules(segments, radii, voxel=solid.voxel, band=solid.band)
    sl = overlap_slices(solid, caps)
    if sl is None:
        return
    c = np.maximum(caps.values[sl[1]], solid.values[sl[0]])
    np.minimum(values[sl[0]], c, out=values[sl[0]])


def _local_thickness(half_t: np.ndarray, graded: bool, flat: np.ndarray) -> np.ndarray:
    """Wall thickness (mm) at the samples of flat index ``flat``."""
    if graded:
        return 2.0 * half_t.ravel()[flat].astype(np.float64)
    return np.full(len(flat), 2.0 * float(half_t.flat[0]))


def _edge_seam(
    values: np.ndarray, solid: LevelSet, half_t: np.ndarray, graded: bool, t_min: float
) -> None:
    """values = min(values, seam) in place (see the module docstring)."""
    pts, flat = _edge_points(solid, 0.5 * t_min)
    if len(pts) > 0:
        seg = np.repeat(pts[:, None, :], 2, axis=1)
        _add_struts(values, seg, _local_thickness(half_t, graded, flat), solid)


def _pieces(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Flat indices of the inside samples, their 6-connected piece label (0 = the largest
    piece), and the number of pieces."""
    lab, n = ndimage.label(values < 0)
    flat = np.flatnonzero(lab)
    fl = lab.ravel()[flat]
    if n == 0:
        return flat, fl, 0
    sizes = np.bincount(fl, minlength=n + 1)
    sizes[0] = -1
    main = int(np.argmax(sizes))
    # relabel: the largest piece becomes 0, the others keep distinct positive labels
    fl = np.where(fl == main, 0, fl)
    return flat, fl, n


def _bridge(
    values: np.ndarray, solid: LevelSet, half_t: np.ndarray, graded: bool, cell: float
) -> int:
    """Join the pieces not connected to the largest one by struts (in place); returns the
    number of pieces left unconnected."""
    h, shape = solid.voxel, solid.shape
    body, _ = ndimage.label(solid.values < 0)
    body = body.ravel()
    reach = _BRIDGE_MAX_CELLS * cell / h
    flat, fl, n = _pieces(values)
    for _ in range(_BRIDGE_ROUNDS):
        if n <= 1:
            return 0
        is_main = fl == 0
        main_flat, frag_flat, frag_lab = flat[is_main], flat[~is_main], fl[~is_main]
        main_ijk = np.column_stack(np.unravel_index(main_flat, shape))
        frag_ijk = np.column_stack(np.unravel_index(frag_flat, shape))
        d, near = cKDTree(main_ijk).query(frag_ijk, distance_upper_bound=reach)
        # per piece, its sample closest to the largest piece (ties: lowest index)
        order = np.lexsort((d, frag_lab))
        first = np.ones(len(order), dtype=bool)
        first[1:] = frag_lab[order][1:] != frag_lab[order][:-1]
        best = order[first]
        main_body = np.bincount(body[main_flat]).argmax()
        best = best[np.isfinite(d[best]) & (body[frag_flat[best]] == main_body)]
        if len(best) == 0:
            break
        a = (solid.offset + frag_ijk[best]) * h
        b = (solid.offset + main_ijk[near[best]]) * h
        r = np.maximum(0.5 * _local_thickness(half_t, graded, frag_flat[best]), 1.01 * h)
        _add_struts(values, np.stack([a, b], axis=1), r, solid)
        flat, fl, n_new = _pieces(values)
        if n_new >= n:
            break  # what is left cannot be bridged inside the solid (diagonal contacts)
        n = n_new
    return max(n - 1, 0)


# ------------------------------------------------------------------------------------------
# Entry point
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CellBlend:
    """Cell sizes per zone and, per sample of the solid's box, the zone and the weight of the
    next zone's cell (see :mod:`bonescaffold.porous.cell_grading`)."""

    levels: np.ndarray  # (K,) cell size of each zone, mm, increasing from the bone out
    zone: np.ndarray  # int32 on the solid's box: the zone (its cell is blended into zone + 1)
    weight: np.ndarray  # float32 on the solid's box, 0..1: the share of zone + 1's cell


def tpms_sheet(
    solid: LevelSet,
    kind: str,
    cell_size: float | CellBlend,
    thickness: float | Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
    frame: LatticeFrame | None = None,
    *,
    rim: bool = True,
) -> LevelSet:
    """A sheet TPMS of wall ``thickness`` confined to ``solid``, with a solid rim at its cuts.

    Parameters
    ----------
    solid : the solid scaffold (mm, negative inside); the result is on its box and band.
    kind : one of :data:`TPMS_KINDS`.
    cell_size : period L of the surface along each local axis, mm (at least 4 voxels), or a
        :class:`CellBlend` of several (graded cell size).
    thickness : wall thickness t, mm, measured along the surface normal (a true distance):
        a number, or a callable ``t(x, y, z)`` of world coordinates (1-D arrays, mm) for
        graded walls. Must stay in ``[2 voxels, L/2)``; walls thicker than twice the larger
        :data:`CHANNEL_RADIUS` (times L) close every channel.
    frame : origin and orientation of the pattern (default: world axes through the origin).
    rim : add the edge seam, the bridges and fill the closed pores (module docstring); all of
        it is part of the pattern and counts as material in the porosity.

    Returns
    -------
    LevelSet
        The confined pattern on the solid's box and band (no inside sample outside the solid),
        bit-identical for identical inputs.

    Raises
    ------
    ParameterError
        Unknown kind, cell below 4 voxels, thickness outside ``[2 voxels, L/2)`` (the message
        names a voxel that resolves it), a non-orthonormal frame, or an empty solid.
    """
    k = _kind_id(kind)
    h = solid.voxel
    blend = cell_size if isinstance(cell_size, CellBlend) else None
    if blend is not None:
        levels = np.array([check_cell_size(c, h) for c in blend.levels], dtype=np.float64)
        if blend.zone.shape != solid.shape or blend.weight.shape != solid.shape:
            raise ParameterError("the cell blend must be on the solid's box")
        cell, big = float(levels.min()), float(levels.max())
    else:
        cell = big = check_cell_size(cell_size, h)
    origin, rot = frame_arrays(frame)
    if solid.is_empty:
        raise ParameterError("the solid scaffold is empty: nothing to make porous")
    # graded cells: each wall is checked against the largest cell (a thickness grows with it)
    half_t, graded = _half_thickness(thickness, solid, big)
    n = int(np.clip(np.ceil(big / h), _TABLE_MIN, _TABLE_MAX))
    reach = (float(half_t.max()) + solid.band + 2.0 * h) / cell
    table = distance_table(TPMS_KINDS[k], n, reach)
    values = np.empty(solid.shape, dtype=DTYPE)
    band = np.float32(solid.band)
    if blend is None:
        _sheet(solid.values, solid.offset, h, band, table, cell, rot, origin, half_t, graded,
               values)  # fmt: skip
    else:
        zone = np.ascontiguousarray(blend.zone, dtype=np.int32)
        weight = np.ascontiguousarray(blend.weight, dtype=np.float32)
        _sheet_blend(solid.values, solid.offset, h, band, table, levels, zone, weight, rot,
                     origin, half_t, graded, values)  # fmt: skip
    if rim:
        t_min = 2.0 * float(half_t[solid.values < 0].min() if graded else half_t.flat[0])
        _edge_seam(values, solid, half_t, graded, t_min)
        _bridge(values, solid, half_t, graded, big)
        fill_closed_pores(values, solid, 1e-3 * h)
    return LevelSet(values, solid.offset, h, solid.band)


__all__ = [
    "CHANNEL_RADIUS",
    "CellBlend",
    "TPMS_KINDS",
    "distance_table",
    "tpms_sheet",
    "tpms_value",
]
