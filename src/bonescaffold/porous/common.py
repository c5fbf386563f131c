"""What every porous architecture shares (paper A.3): confinement, connectivity, flanges,
porosity (Eq. A3) and the solve for a target porosity.

Conventions: level sets in mm, negative inside. ``solid`` is the solid scaffold of one body
(after clearance); the flange region is kept solid and excluded from the porosity.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import ndimage

from ..errors import ParameterError
from ..kernel import composite
from ..kernel.components import face_neighbour
from ..kernel.levelset import LevelSet, resize


@dataclass
class LatticeFrame:
    """Origin (mm) and orientation (rows: unit x', y', z' in world) of a periodic pattern."""

    origin: np.ndarray
    rotation: np.ndarray

    def to_local(self, x, y, z):
        """Broadcast world coordinates → pattern coordinates (mm)."""
        dx, dy, dz = x - self.origin[0], y - self.origin[1], z - self.origin[2]
        r = self.rotation
        return (
            r[0, 0] * dx + r[0, 1] * dy + r[0, 2] * dz,
            r[1, 0] * dx + r[1, 1] * dy + r[1, 2] * dz,
            r[2, 0] * dx + r[2, 1] * dy + r[2, 2] * dz,
        )


def frame_arrays(frame: LatticeFrame | None) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), rotation (3, 3)) of a pattern frame, validated; world axes for None."""
    if frame is None:
        return np.zeros(3), np.eye(3)
    o = np.asarray(frame.origin, dtype=np.float64).reshape(3)
    r = np.asarray(frame.rotation, dtype=np.float64).reshape(3, 3)
    if not (np.all(np.isfinite(o)) and np.allclose(r @ r.T, np.eye(3), atol=1e-6)):
        raise ParameterError("the lattice frame needs a finite origin and an orthonormal rotation")
    return o, r


def confine(pattern: LevelSet, solid: LevelSet) -> LevelSet:
    """pattern ∩ solid on the solid's box."""
    return composite.intersection(resize(pattern, solid.offset, solid.shape), solid)


def keep_largest_component(ls: LevelSet) -> tuple[LevelSet, int]:
    """Keep the largest 6-connected inside component (one shell); returns (result, n dropped).

    Connectivity of the samples is what the mesher will see: two inside samples that share a
    face are joined by the contour, diagonal neighbours may not be, so 6-connectivity is the
    conservative choice.
    """
    inside = ls.values < 0
    labels, n = ndimage.label(inside)
    if n <= 1:
        return ls, 0
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    keep = int(np.argmax(sizes))
    out = ls.copy()
    drop = inside & (labels != keep)
    out.values[drop] = np.float32(ls.band)
    # samples next to a dropped piece may still be tiny positives: lift them clear of zero
    near = ndimage.binary_dilation(drop) & ~inside
    out.values[near] = np.maximum(out.values[near], np.float32(0.5 * ls.voxel))
    return out, n - 1


def check_cell_size(cell_size: float, voxel: float) -> float:
    """The cell size (mm) of a periodic pattern, refused unless a positive number of at least
    4 voxels (fewer cannot resolve a strut or a wall and the pore between)."""
    a = float(cell_size)
    if not np.isfinite(a) or a <= 0:
        raise ParameterError(f"cell_size must be a positive number of mm, got {cell_size!r}")
    if a < 4 * voxel:
        raise ParameterError(
            f"cell_size {a:g} mm is below 4 voxels ({4.0 * voxel:g} mm at voxel {voxel:g} mm); "
            f"use a voxel of at most {a / 4:.3g} mm",
            key="cell_size",
        )
    return a


def fill_closed_pores(values: np.ndarray, solid: LevelSet, floor: float) -> None:
    """Make solid, in place, every pore of a pattern that does not open to the outside.

    A pore sample is one outside the pattern (``values >= 0``) and inside the solid; a pore is
    open when a 6-connected path of pore samples joins it to a sample outside the solid or on
    the box border. Closed ones would print as inner shells (trapped powder or resin, and no
    bone can grow there), so each of their samples becomes ``-max(value, floor)``. Tracing the
    pores 6-connected is the conservative choice: a pocket joined to the outside only through
    an edge or a corner is filled too.

    Parameters
    ----------
    values : the pattern's samples (float32, mm, negative inside) on the solid's box.
    solid : the solid the pattern is confined to.
    floor : mm, the least depth a filled sample gets.
    """
    if values.shape != solid.shape:
        raise ValueError("the pattern must be on the solid's box")
    _fill_enclosed(values, solid.values, np.float32(floor))


@njit(cache=True, nogil=True)
def _fill_enclosed(values, solid, floor):  # pragma: no cover - jitted
    """Flood the pore samples from those on the box border or next to the solid's outside;
    make inside (-max(value, floor)) every pore sample the flood does not reach."""
    nx, ny, nz = values.shape
    n_pore = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if values[i, j, k] >= 0 and solid[i, j, k] < 0:
                    n_pore += 1
    reached = np.zeros(values.shape, dtype=np.bool_)
    stack = np.empty(n_pore, dtype=np.int64)
    top = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if not (values[i, j, k] >= 0 and solid[i, j, k] < 0):
                    continue
                seed = i == 0 or j == 0 or k == 0 or i == nx - 1 or j == ny - 1 or k == nz - 1
                if not seed:
                    seed = (
                        solid[i - 1, j, k] >= 0
                        or solid[i + 1, j, k] >= 0
                        or solid[i, j - 1, k] >= 0
                        or solid[i, j + 1, k] >= 0
                        or solid[i, j, k - 1] >= 0
                        or solid[i, j, k + 1] >= 0
                    )
                if seed:
                    reached[i, j, k] = True
                    stack[top] = (i * ny + j) * nz + k
                    top += 1
    while top > 0:
        top -= 1
        q = stack[top]
        k = q % nz
        j = (q // nz) % ny
        i = q // (ny * nz)
        for d in range(6):
            a, b, c = face_neighbour(i, j, k, d)
            if 0 <= a < nx and 0 <= b < ny and 0 <= c < nz and not reached[a, b, c]:
                if values[a, b, c] >= 0 and solid[a, b, c] < 0:
                    reached[a, b, c] = True
                    stack[top] = (a * ny + b) * nz + c
                    top += 1
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                v = values[i, j, k]
                if v >= 0 and solid[i, j, k] < 0 and not reached[i, j, k]:
                    values[i, j, k] = -max(v, floor)


def fill_enclosed_voids(ls: LevelSet) -> tuple[LevelSet, int]:
    """Fill outside regions that do not reach the box border (sealed pores would print as
    inner shells: trapped powder or resin, and no bone can grow there); returns (result, n)."""
    outside = ls.values >= 0
    labels, n = ndimage.label(outside)
    if n <= 1:
        return ls, 0
    border = np.unique(
        np.concatenate(
            [labels[0].ravel(), labels[-1].ravel(), labels[:, 0].ravel(), labels[:, -1].ravel(),
             labels[:, :, 0].ravel(), labels[:, :, -1].ravel()]
        )
    )  # fmt: skip
    voids = outside & ~np.isin(labels, border)
    if not voids.any():
        return ls, 0
    out = ls.copy()
    out.values[voids] = np.float32(-0.5 * ls.voxel)
    return out, n - len(border[border > 0])


def bone_distance(bone: LevelSet, like: LevelSet) -> LevelSet:
    """Unclamped distance (mm) to the bone on ``like``'s box, by a distance transform of the
    bone's inside samples (accurate to about a voxel, enough for grading)."""
    inside = resize(bone, like.offset, like.shape).values < 0
    far = float(np.linalg.norm(like.shape)) * like.voxel
    if not inside.any():
        return LevelSet(np.full(like.shape, far, np.float32), like.offset, like.voxel, far)
    d = ndimage.distance_transform_edt(~inside).astype(np.float32) * np.float32(like.voxel)
    return LevelSet(d, like.offset, like.voxel, far)


def fuse_flanges(porous: LevelSet, flange_region: LevelSet | None) -> LevelSet:
    """Union the solid flange region back (paper: flanges stay solid)."""
    return porous if flange_region is None else composite.union(porous, flange_region)


def porosity(solid: LevelSet, porous: LevelSet, flange_region: LevelSet | None = None) -> float:
    """Eq. A3, (V_solid − V_porous) / V_solid, flanges excluded, from the samples (0..1)."""
    s = solid.values < 0
    p = resize(porous, solid.offset, solid.shape).values < 0
    if flange_region is not None:
        f = resize(flange_region, solid.offset, solid.shape).values < 0
        s, p = s & ~f, p & ~f
    vs = int(np.count_nonzero(s))
    if vs == 0:
        if flange_region is not None and (solid.values < 0).any():
            raise ParameterError(
                "the flanges' solid part (plates and roots) fills the whole body: nothing is "
                "left to make porous; make the flanges' root smaller (flange.N.root) or the body "
                "larger"
            )
        raise ParameterError("the solid scaffold is empty: nothing to make porous")
    return (vs - int(np.count_nonzero(p & s))) / vs


def solve_for_porosity(
    build: Callable[[float], LevelSet],
    solid: LevelSet,
    target: float,
    lo: float,
    hi: float,
    *,
    flange_region: LevelSet | None = None,
    tol: float = 0.002,
    max_iter: int = 24,
    size_name: str = "thickness",
) -> tuple[float, LevelSet, float]:
    """Find the thickness/diameter in [lo, hi] whose porosity is ``target`` (0..1).

    Porosity falls as the walls/struts thicken, smoothly (linearly for sheets, quadratically
    for struts), so the root is bracketed from the start and found by the Illinois variant of
    regula falsi: each step interpolates between the bracket's ends, and an end kept twice in
    a row has its residual halved, so the bracket shrinks from both sides. It needs a few
    builds of the pattern where bisection needs eight or more. Returns (parameter, porous
    level set, achieved porosity). A target out of reach is refused (key ``porosity``) with
    the reachable range and what would widen it.
    """
    if not 0.0 < target < 1.0:
        raise ParameterError(f"porosity must be between 0 and 1, got {target}")
    results: dict[float, tuple[LevelSet, float]] = {}

    def eval_at(x: float) -> float:
        ls = build(x)
        results[x] = (ls, porosity(solid, ls, flange_region))
        return results[x][1]

    p_lo, p_hi = eval_at(lo), eval_at(hi)
    if not p_hi <= target <= p_lo:
        raise ParameterError(_out_of_reach(solid, target, p_lo, p_hi, lo, hi, size_name),
                             key="porosity")  # fmt: skip
    a, fa = lo, p_lo - target  # fa >= 0: too porous at the thin end
    b, fb = hi, p_hi - target  # fb <= 0
    kept = 0  # +1: the thin end moved last, -1: the thick end
    for _ in range(max_iter):
        best = min(results, key=lambda x: abs(results[x][1] - target))
        # (a bracket narrower than a hundredth of a voxel straddles a step of the sample
        # count: an aligned pattern's porosity moves in steps, no size between does better)
        if abs(results[best][1] - target) <= tol or b - a <= 0.01 * solid.voxel:
            break
        m = b - fb * (b - a) / (fb - fa) if fa != fb else 0.5 * (a + b)
        if not a < m < b:
            m = 0.5 * (a + b)
        fm = eval_at(m) - target
        if fm > 0:
            a, fa = m, fm
            if kept == 1:
                fb *= 0.5
            kept = 1
        else:
            b, fb = m, fm
            if kept == -1:
                fa *= 0.5
            kept = -1
    best = min(results, key=lambda x: abs(results[x][1] - target))
    return best, results[best][0], results[best][1]


def inscribed_diameter_mm(solid: LevelSet) -> float:
    """Diameter (mm) of the largest ball inside ``solid`` (a distance transform of its inside
    samples: the field itself is clamped to the band)."""
    inside = solid.values < 0
    if not inside.any():
        return 0.0
    return 2.0 * float(ndimage.distance_transform_edt(inside).max()) * solid.voxel


def _out_of_reach(solid, target, p_lo, p_hi, lo, hi, size_name: str) -> str:
    """Why a porosity target cannot be met, and what to change."""
    size = size_name.replace("_", " ")
    thick = inscribed_diameter_mm(solid)
    if p_lo - p_hi < 1e-3:  # the pattern does not respond to its size: no open pore
        return (
            f"porosity {target:.3f} is out of reach: the porosity stays at {p_lo:.3f} for every "
            f"{size} from {lo:.3g} to {hi:.3g} mm, so the pattern leaves no pore open in this "
            f"body ({thick:.2g} mm thick at most, its skin seals them); use a cell_size of at "
            f"most {max(thick / 2.0, 4.0 * solid.voxel):.2g} mm (or, for voronoi, more seeds)"
        )
    if target > p_lo:
        return (
            f"porosity {target:.3f} is out of reach: at most {p_lo:.3f} with the thinnest "
            f"{size} this voxel resolves ({lo:.3g} mm) in this body ({thick:.2g} mm thick at "
            f"most); use a larger cell_size, a smaller voxel, or a porosity of at most {p_lo:.2f}"
        )
    return (
        f"porosity {target:.3f} is out of reach: at least {p_hi:.3f} with the thickest {size} "
        f"({hi:.3g} mm); use a smaller cell_size or a porosity of at least {p_hi:.2f}"
    )
