"""Cell-size grading: the pattern's cell (lattices, TPMS) or the Voronoi seed spacing growing
linearly with the distance to the host bone, from ``at_bone`` to ``far`` over ``distance`` mm.

Small pores next to the host bone, where bone grows in, and large ones farther out, where
vessels have to reach (or the reverse): the surgeon's trade-off, set by three numbers.

Method
------
A periodic pattern cannot change its period continuously in every direction at once (the
phase ``u(x)`` would need a gradient ``I / L(x)``, which is not a gradient field unless ``L``
is constant), so the two periodic families are graded by **zones**, and Voronoi, which has
no period, continuously:

* **Zones.** ``K = 1 + max(1, round(distance / mean cell))`` cell sizes evenly spaced from
  ``at_bone`` to ``far`` at the distances ``d_k = k distance / (K - 1)``; zone ``k`` holds the
  points whose distance to the bone is nearest ``d_k`` (so a zone is about one cell deep, the
  least depth in which its cell shows, and the first and last zones are exactly ``at_bone``
  and ``far``).
* **TPMS: blended sheets.** In each zone the sheet's signed distance ``D`` is that of its
  own cell size; across a zone boundary it is blended over a quarter of the smaller cell on
  each side, ``D = (1 - w) D_k + w D_k+1`` (``w`` a smoothstep in the distance to the bone;
  the hybrid-TPMS blend of the literature), and the sheet is ``|D| - t / 2`` as everywhere.
* **Lattices: zones joined by their boundary nets.** Each zone's lattice is built in its own
  part of the solid (the solid ∩ the zone's slab of distances, grown by a strut radius) with
  its boundary closed (surface struts projected onto the zone's surface,
  :mod:`bonescaffold.porous.lattice`); on a zone boundary the two zones' nets lie on the same
  surface and cross each other, so the zones are joined strut to strut. With an open outer
  boundary each zone is built in the solid grown by one cell and the result cut at the
  solid's surface, so only the zone boundaries carry nets.
* **Voronoi: graded seed density.** The random seeds are drawn with density
  ``1 / s(d)^3`` (``s`` the local spacing) by thinning a uniform draw at the densest spacing
  (deterministic in the seed).

The strut diameter / wall thickness given (or solved for a porosity) is the one at the bone
and grows with the cell (with the zone's cell for lattices, with the blended cell for TPMS,
with the local spacing for Voronoi), so the porosity stays about the same while the pores
grow; a thickness grading given as well sets the thickness instead.

Conventions: millimetres, level sets negative inside, distances to the bone >= 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from ..kernel import composite
from ..kernel.filter import offset as grow
from ..kernel.levelset import DTYPE, LevelSet, resize
from .common import LatticeFrame, bone_distance
from .tpms import CellBlend

#: half-width of a TPMS zone blend, as a share of the smaller cell
BLEND_HALF_WIDTH = 0.25
#: random seeds a graded Voronoi may draw before thinning (the ungraded limit)
MAX_CANDIDATES = 2_000_000


def length_at(at_bone: float, far: float, distance: float, d) -> np.ndarray:
    """The graded length (cell or seed spacing, mm) at distances ``d`` (mm) to the bone."""
    t = np.clip(np.asarray(d, dtype=np.float64) / distance, 0.0, 1.0)
    return at_bone + (far - at_bone) * t


@dataclass(frozen=True)
class Zones:
    """Cell size per zone and the distances to the bone (mm) between zones."""

    levels: tuple[float, ...]
    edges: tuple[float, ...]

    def index(self, d) -> np.ndarray:
        """Zone of each distance to the bone (mm)."""
        return np.searchsorted(np.asarray(self.edges), np.asarray(d), side="right")

    def blend(self, d) -> tuple[np.ndarray, np.ndarray]:
        """(zone, weight of the next zone's cell) at distances ``d`` (see module docstring)."""
        d = np.asarray(d, dtype=np.float64)
        zone = self.index(d).astype(np.int32)
        weight = np.zeros(d.shape, dtype=np.float32)
        for j, e in enumerate(self.edges):
            b = BLEND_HALF_WIDTH * min(self.levels[j], self.levels[j + 1])
            near = np.abs(d - e) < b
            s = (d[near] - (e - b)) / (2.0 * b)
            zone[near] = j
            weight[near] = s * s * (3.0 - 2.0 * s)
        return zone, weight

    def cell_at(self, d) -> np.ndarray:
        """The blended cell size (mm) at distances ``d``."""
        zone, w = self.blend(d)
        lv = np.asarray(self.levels + (self.levels[-1],))
        return (1.0 - w) * lv[zone] + w * lv[zone + 1]


def zones_for(at_bone: float, far: float, distance: float) -> Zones:
    """The zones of a linear cell-size grading (see module docstring)."""
    if at_bone == far:
        return Zones((float(at_bone),), ())
    steps = max(1, int(round(distance / (0.5 * (at_bone + far)))))
    dk = np.linspace(0.0, distance, steps + 1)
    levels = tuple(float(v) for v in length_at(at_bone, far, distance, dk))
    edges = tuple(float(v) for v in 0.5 * (dk[1:] + dk[:-1]))
    return Zones(levels, edges)


# TPMS -------------------------------------------------------------------------------------------
def cell_blend(zones: Zones, dist: LevelSet, solid: LevelSet) -> CellBlend:
    """The per-sample zone and weight on the solid's box (``dist``: distance to the bone)."""
    d = resize(dist, solid.offset, solid.shape).values
    zone, weight = zones.blend(d)
    return CellBlend(np.asarray(zones.levels), zone, weight)


def scaled_size(size: float, zones: Zones, dist: LevelSet) -> Callable:
    """``size(x, y, z)``: the size at the bone grown with the blended cell (TPMS walls)."""
    base = zones.levels[0]

    def at(x, y, z):
        pts = np.stack(np.broadcast_arrays(x, y, z), axis=-1)
        d = dist.sample(pts.reshape(-1, 3)).reshape(pts.shape[:-1])
        return size * zones.cell_at(d) / base

    return at


# lattices ---------------------------------------------------------------------------------------
def zone_solid(solid: LevelSet, dist: LevelSet, zones: Zones, k: int, widen: float) -> LevelSet:
    """``solid`` ∩ the slab of distances of zone ``k`` grown by ``widen`` mm on each side."""
    d = resize(dist, solid.offset, solid.shape).values.astype(np.float64)
    lo = zones.edges[k - 1] - widen if k > 0 else -np.inf
    hi = zones.edges[k] + widen if k < len(zones.edges) else np.inf
    slab = np.maximum(lo - d, d - hi)
    vals = np.clip(np.maximum(solid.values, slab), -solid.band, solid.band).astype(DTYPE)
    return LevelSet(vals, solid.offset.copy(), solid.voxel, solid.band)


def graded_lattice(
    solid: LevelSet,
    cell: str,
    zones: Zones,
    bone: LevelSet,
    diameter,
    frame: LatticeFrame | None,
    *,
    closed: bool,
) -> LevelSet:
    """A strut lattice whose cell follows ``zones`` (see module docstring), on the solid's box.

    ``bone``: the host bone's level set; ``diameter``: the strut at the bone (mm, grown with
    the zone's cell) or a callable ``d(x, y, z)`` used as given.
    """
    from .lattice import strut_lattice

    base = zones.levels[0]
    host = solid if closed else grow(solid, zones.levels[-1])
    dist = bone_distance(bone, host)
    parts = []
    for k, a in enumerate(zones.levels):
        d_k = diameter if callable(diameter) else float(diameter) * a / base
        # widened by the strut radius, each zone's net lies on the zone boundary itself, so
        # the two nets there cross
        widen = 0.5 * float(d_k) if not callable(d_k) else host.voxel
        part = zone_solid(host, dist, zones, k, widen)
        if not (part.values < 0).any():
            continue
        parts.append(strut_lattice(part, cell, a, d_k, frame, close_boundary=True))
    if not parts:
        raise ParameterError("no zone of the graded lattice reaches into the solid scaffold")
    net = composite.union_all(parts) if len(parts) > 1 else parts[0]
    return resize(composite.intersection(resize(net, solid.offset, solid.shape), solid),
                  solid.offset, solid.shape)  # fmt: skip


# Voronoi ----------------------------------------------------------------------------------------
def graded_random_points(
    solid: LevelSet, at_bone: float, far: float, distance: float, dist: LevelSet, seed: int
) -> np.ndarray:
    """Random seeds (n, 3) mm with density ``1 / s(d)^3`` in the body's bounding box (grown by
    a voxel, the box the uniform seeds are drawn in), by thinning a uniform draw."""
    b = solid.inside_bounds()
    if b is None:
        raise ParameterError("the solid scaffold is empty: nothing to make porous")
    lo, hi = b[0] - 0.5 * solid.voxel, b[1] + 0.5 * solid.voxel
    s_min = min(at_bone, far)
    n = int(round(float(np.prod(hi - lo)) / s_min**3))
    if n > MAX_CANDIDATES:
        raise ParameterError(
            f"a seed spacing of {s_min:g} mm needs {n:,} candidate seeds in this body (at most "
            f"{MAX_CANDIDATES:,}): use a larger cell_grading spacing",
            key="cell_grading",
        )
    rng = np.random.default_rng([seed, 1])
    pts = rng.uniform(lo, hi, size=(n, 3))
    s = length_at(at_bone, far, distance, dist.sample(pts))
    keep = rng.uniform(size=n) < (s_min / s) ** 3
    out = pts[keep]
    if len(out) > 100_000:
        raise ParameterError(
            f"the cell grading gives {len(out):,} random seeds in this body (at most 100,000): "
            "use larger spacings",
            key="cell_grading",
        )
    return out


def scaled_diameter(size: float, at_bone: float, far: float, distance: float, dist: LevelSet):
    """``d(x, y, z)``: the Voronoi strut at the bone grown with the local seed spacing."""

    def at(x, y, z):
        pts = np.stack(np.broadcast_arrays(x, y, z), axis=-1)
        d = dist.sample(pts.reshape(-1, 3)).reshape(pts.shape[:-1])
        return size * length_at(at_bone, far, distance, d) / at_bone

    return at


__all__ = [
    "Zones",
    "cell_blend",
    "graded_lattice",
    "graded_random_points",
    "length_at",
    "scaled_diameter",
    "scaled_size",
    "zone_solid",
    "zones_for",
]
