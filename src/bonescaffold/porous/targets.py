"""Porous design by the surgeon's numbers: a mean pore diameter (and a porosity) as targets,
and Voronoi seed counts given as a density or a spacing.

Conventions: millimetres, level sets negative inside. The pore diameter is the mean over the
pores of the evaluation's pore decomposition (:mod:`bonescaffold.evaluate.pores`: per unit cell
for lattices, per unit cell and labyrinth side for TPMS, per seed's cell for Voronoi), either
the equal-volume sphere's diameter ("effective", the paper's) or the largest inscribed
sphere's ("inscribed"), taken over the cells wholly inside the body: the pores the design
makes. The pores the body's surface cuts are whatever the cut leaves; on a block a few cells
across they are half of all pores, and their mean jumps by tens of percent where a cell size
change lets a new layer of thin cut cells in, so the mean over all of them (reported too) is
no target one can meet.

Method
------
Every architecture has a length ``L`` (the cell size; for Voronoi the mean spacing of the
random seeds, ``s = ρ^(-1/3)``) and a size ``t`` (wall thickness / strut diameter). Porosity
depends (almost) only on the ratio ``r = t / L``, and at a fixed ratio the pores scale with
``L``. The solver uses the two-constant model

    porosity      p(r)    = 1 − C · r^e          (e = 1 for sheets, 2 for struts)
    pore diameter D(r, L) = β · p(r)^(1/3) · L   (a pore holds a share p of its cell)

calibrated first on a cheap stand-in (lattices and TPMS: a periodic block of 2 × 2 × 2 cells
at the body's voxel, the ratio bisected to the porosity target there; Voronoi: the
Poisson–Voronoi edge length per volume, 5.83 ρ^(2/3)), solves it for (r, L), builds the body,
measures porosity and pore diameter with the evaluation's own functions, recalibrates C and β
from that measurement and solves again: each step is a secant step of the model through the
measured point, and one or two of them meet the targets on the body (partial pores at its
boundary, its rim and closure struts are what the stand-in does not see).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError
from ..evaluate import pores as pm
from ..kernel import fields
from ..kernel.levelset import LevelSet
from .cells import PoreCells
from .common import LatticeFrame, porosity
from .tpms import TPMS_KINDS

#: Poisson–Voronoi edge length per volume, in units of ρ^(2/3) (Meijering)
VORONOI_EDGE_DENSITY = 5.832
#: cell size of the periodic calibration block, in voxels (2 × 2 × 2 cells of it)
BLOCK_CELL_VOXELS = 24
#: stop once porosity is within this (fraction) and pore diameter within this share
POROSITY_TOL = 0.004
DIAMETER_TOL = 0.03
#: body builds from the model (the first from the stand-in's calibration, then secant steps)
MODEL_STEPS = 3
#: further body builds bisecting the length between trials that bracket the pore diameter
BRACKET_STEPS = 4
#: pore pieces smaller than this many samples are slivers (the evaluation's default)
MIN_PORE_VOXELS = 8
MM3_PER_CM3 = 1000.0
#: the nozzle's thinnest strut/wall (mm) a pore-diameter target holds to unless told
DEFAULT_MIN_FEATURE_MM = 0.4


# seeds as a density ---------------------------------------------------------------------------
def seed_box_volume_mm3(solid: LevelSet) -> float:
    """Volume (mm³) of the box the random Voronoi seeds are drawn in: the bounding box of the
    solid's inside samples grown by one voxel (as :mod:`bonescaffold.porous.voronoi` does)."""
    b = solid.inside_bounds()
    if b is None:
        raise ParameterError("the solid scaffold is empty: nothing to make porous")
    return float(np.prod(b[1] - b[0] + solid.voxel))


def n_random_for_density(solid: LevelSet, seeds_per_mm3: float, *, key: str) -> int:
    """Random seed count giving ``seeds_per_mm3`` in the seed box of ``solid``.

    The random seeds are uniform in the solid's bounding box, so the density is counted there:
    the same density gives the same seed spacing, hence the same pore size, in any body."""
    n = int(round(seeds_per_mm3 * seed_box_volume_mm3(solid)))
    if n > 100_000:
        raise ParameterError(
            f"{key} gives {n:,} random seeds in this body (at most 100,000): use a lower "
            "density / larger spacing",
            key=key,
        )
    return n


def seeds_per_mm3(seeds_per_cm3: float | None, seed_spacing_mm: float | None) -> float | None:
    """The random seed density (per mm³) from either way of giving it, or None."""
    if seeds_per_cm3 is not None:
        return seeds_per_cm3 / MM3_PER_CM3
    if seed_spacing_mm is not None:
        return 1.0 / seed_spacing_mm**3
    return None


# measuring ------------------------------------------------------------------------------------
def pore_cells(
    architecture: str,
    solid: LevelSet,
    *,
    cell_size: float | None = None,
    frame: LatticeFrame | None = None,
    seeds: np.ndarray | None = None,
) -> PoreCells:
    """The evaluation's pore cells of an architecture (world points (n, 3) mm → cell id)."""
    if architecture == "voronoi":
        return PoreCells(architecture, seeds=np.asarray(seeds, dtype=np.float64))
    return PoreCells(architecture, cell_size=float(cell_size), frame=frame)


def interior_cells(
    solid: LevelSet,
    cell_of: Callable[[np.ndarray], np.ndarray],
    flange_region: LevelSet | None = None,
) -> LevelSet:
    """The solid restricted to the cells wholly inside it (no sample of the cell outside the
    solid or in the flange region), same lattice and box; values ∓ half a voxel (only the sign
    is meant). Empty when no cell is whole."""
    h = solid.voxel
    inside = solid.values < 0
    if flange_region is not None:
        from ..kernel.levelset import resize

        inside &= ~(resize(flange_region, solid.offset, solid.shape).values < 0)
    ijk = np.indices(solid.shape, dtype=np.int64).reshape(3, -1).T
    cid = np.asarray(cell_of((ijk + solid.offset) * h), dtype=np.int64)
    flat = inside.ravel().copy()
    border = np.zeros(solid.shape, dtype=bool)  # a cell reaching the box's border is cut
    border[[0, -1]] = border[:, [0, -1]] = border[:, :, [0, -1]] = True
    cut = np.unique(cid[~flat | border.ravel()])
    flat &= ~np.isin(cid, cut)
    vals = np.where(flat, -0.5 * h, 0.5 * h).astype(np.float32).reshape(solid.shape)
    return LevelSet(vals, solid.offset.copy(), h, solid.band)


def mean_pore_diameter(
    solid: LevelSet,
    porous: LevelSet,
    cell_of: Callable[[np.ndarray], np.ndarray],
    flange_region: LevelSet | None = None,
    definition: str = "effective",
    *,
    interior: bool = True,
) -> float:
    """Mean pore diameter (mm) by the evaluation's :func:`~bonescaffold.evaluate.pores.pore_sizes`
    (``definition``: "effective" equal-volume sphere or "inscribed" sphere); 0 with no pore.

    ``interior``: over the pores of the cells wholly inside the solid (the design's pore size;
    every pore is a whole cell's). Otherwise over all pores, the ones the solid's surface cuts
    too, as the evaluation's summary does: that mean jumps where the cell size lets a new
    layer of cut cells in (at body extent / integer), so it is a poor target. Falls back to all
    pores when no cell is whole."""
    st = None
    if interior:
        st = pm.pore_sizes(solid, porous, cell_of, flange_region,
                           min_volume_voxels=MIN_PORE_VOXELS, whole_cells=True)  # fmt: skip
    if st is None or not len(st.effective_diameter_mm):
        st = pm.pore_sizes(solid, porous, cell_of, flange_region,
                           min_volume_voxels=MIN_PORE_VOXELS)  # fmt: skip
    d = st.effective_diameter_mm if definition == "effective" else st.inscribed_diameter_mm
    return float(d.mean()) if len(d) else 0.0


def thinnest_feature_mm(porous: LevelSet, solid: LevelSet) -> float:
    """Thinnest strut/wall (mm) of the interior, as the evaluation reports it: the 1st
    percentile of the local thickness one median thickness inside the solid."""
    _, median = pm.local_thickness_mm(porous)
    low, _ = pm.local_thickness_mm(porous, within=solid, depth_mm=median)
    return low


# the model --------------------------------------------------------------------------------------
@dataclass
class Model:
    """p(r) = 1 − C r^e, D = β p^(1/3) L (see module docstring)."""

    exponent: float
    c: float
    beta: float

    def porosity(self, r: float) -> float:
        return 1.0 - self.c * r**self.exponent

    def ratio(self, p: float) -> float:
        return ((1.0 - p) / self.c) ** (1.0 / self.exponent)

    def diameter(self, r: float, length: float) -> float:
        return self.beta * max(self.porosity(r), 1e-9) ** (1.0 / 3.0) * length

    def calibrate(self, r: float, length: float, p: float, d: float) -> Model:
        """The model through a measured (ratio, length) → (porosity, diameter)."""
        c = (1.0 - p) / r**self.exponent if p < 1.0 else self.c
        beta = d / (max(p, 1e-9) ** (1.0 / 3.0) * length) if d > 0 else self.beta
        return Model(self.exponent, c, beta)

    def length_for(self, size: float, target_d: float) -> float:
        """L whose pores are ``target_d`` with the size (thickness) fixed: D(size / L, L) rises
        with L, so bisection."""
        lo, hi = size * 1.01 * self.c ** (1.0 / self.exponent), 1e4 * target_d
        lo = max(lo, 1e-6)
        for _ in range(100):
            m = np.sqrt(lo * hi)
            if self.diameter(size / m, m) < target_d:
                lo = m
            else:
                hi = m
        return float(np.sqrt(lo * hi))

    def ratio_for_min_size(self, min_size: float, target_d: float) -> float:
        """Ratio with size ``min_size`` whose pores are ``target_d``."""
        return min_size / self.length_for(min_size, target_d)


# stand-ins -------------------------------------------------------------------------------------
def _block_measure(architecture: str, r: float, voxel: float, definition: str):
    """(porosity, mean pore diameter, cell size) of the periodic 2 × 2 × 2-cell block at ratio
    ``r``, cell ``BLOCK_CELL_VOXELS`` voxels, pattern frame at the world origin."""
    c = BLOCK_CELL_VOXELS * voxel
    # samples 0 .. 2N-1 inside: exactly two cells of N samples along every axis
    block = fields.box([-0.5 * voxel] * 3, [2 * c - 0.5 * voxel] * 3, voxel, band=3 * voxel)
    if architecture in TPMS_KINDS:
        from .tpms import tpms_sheet

        pattern = tpms_sheet(block, architecture, c, r * c, None, rim=False)
    else:
        from .lattice import strut_lattice

        pattern = strut_lattice(block, architecture, c, r * c, None, close_boundary=False)
    cells = pore_cells(architecture, block, cell_size=c)
    return porosity(block, pattern), mean_pore_diameter(block, pattern, cells, None, definition), c


def block_model(architecture: str, voxel: float, target_p: float | None, definition: str) -> Model:
    """The model calibrated on the periodic block: at the ratio meeting ``target_p`` there
    (bisection: porosity falls as the ratio grows), or at a middling ratio without one."""
    e = 1.0 if architecture in TPMS_KINDS else 2.0
    # the thinnest wall two voxels, a hair above so that r * c rounds to no less
    lo, hi = 2.0 * (1.0 + 1e-9) / BLOCK_CELL_VOXELS, 0.45
    if target_p is None:
        r = 0.15 if architecture in TPMS_KINDS else 0.25
        p, d, c = _block_measure(architecture, r, voxel, definition)
    else:
        p_lo = _block_measure(architecture, lo, voxel, definition)
        p_hi = _block_measure(architecture, hi, voxel, definition)
        if target_p > p_lo[0]:
            # thinner than the block resolves: extrapolate from its thinnest (the body's larger
            # cells may resolve it; the body steps correct the model, the size check refuses)
            return Model(e, 1.0, 1.0).calibrate(lo, p_lo[2], p_lo[0], p_lo[1])
        if target_p < p_hi[0]:
            raise ParameterError(
                f"porosity {target_p:.3f} is out of reach for {architecture}: at least "
                f"{p_hi[0]:.2f} with walls/struts of 0.45 cells; use a higher porosity",
                key="porosity",
            )
        r, (p, d, c) = lo, p_lo
        for _ in range(12):
            r = 0.5 * (lo + hi)
            p, d, c = _block_measure(architecture, r, voxel, definition)
            if abs(p - target_p) <= 0.5 * POROSITY_TOL:
                break
            lo, hi = (r, hi) if p > target_p else (lo, r)
    return Model(e, 1.0, 1.0).calibrate(r, c, p, d)


def voronoi_model(n_surface_share: float) -> Model:
    """The model from Poisson–Voronoi geometry: strut volume ≈ edge length × π d² / 4 with
    5.83 ρ^(2/3) of edge per volume (L = ρ^(-1/3)); a pore fills its cell (β = (6/π)^(1/3)),
    the surface seeds making the cells smaller by their share of all seeds."""
    beta = (6.0 / np.pi) ** (1.0 / 3.0) * (1.0 - n_surface_share) ** (1.0 / 3.0)
    return Model(2.0, VORONOI_EDGE_DENSITY * np.pi / 4.0, beta)


# the solve -------------------------------------------------------------------------------------
@dataclass
class Targets:
    """What the designer asked for (mm, fractions)."""

    pore_diameter: float
    porosity: float | None  # None: the size is given and kept
    size: float | None  # the given thickness / strut diameter when porosity is None
    min_feature: float
    definition: str
    size_name: str  # "thickness" or "strut_diameter"
    length_name: str  # "cell_size" or "seed_spacing_mm"
    voxel: float  # mm; a wall or strut needs two of them to be resolved


@dataclass
class Trial:
    length: float
    size: float
    porosity: float
    diameter: float
    levelset: LevelSet
    dropped: int
    extra: dict = field(default_factory=dict)

    def error(self, t: Targets) -> float:
        e = abs(self.diameter / t.pore_diameter - 1.0) / DIAMETER_TOL
        if t.porosity is not None:
            e = max(e, abs(self.porosity - t.porosity) / POROSITY_TOL)
        return e


def _too_thin(t: Targets, model: Model, size: float) -> tuple[str, str]:
    """(message, key) refusing a solved size below the nozzle or below two voxels, with the
    nearest reachable targets."""
    word = "walls" if t.size_name == "thickness" else "struts"
    d, m = t.pore_diameter, max(t.min_feature, 2.0 * t.voxel)
    if t.min_feature >= 2.0 * t.voxel:
        limit, key, also = f"min_feature_mm {t.min_feature:g}", "min_feature_mm", ""
    else:
        limit, key = f"2 voxels ({m:.2g} mm at voxel {t.voxel:g})", "pore_diameter"
        also = "; or use a smaller voxel"
    if t.porosity is None:
        return (
            f"{t.size_name} {size:.2g} mm is below {limit}: use a {t.size_name} of at least "
            f"{m:.2g} mm{also}",
            key,
        )
    p = t.porosity
    r_p = model.ratio(p)
    smallest_d = model.diameter(r_p, m / r_p)
    best_p = model.porosity(model.ratio_for_min_size(m, d))
    return (
        f"pore_diameter {d:.3g} mm at porosity {p:.3g} needs {size:.2g} mm {word}, below "
        f"{limit}: at porosity {p:.3g} the smallest pore diameter is {smallest_d:.2g} mm; at "
        f"pore diameter {d:.3g} mm the highest porosity is {best_p:.2f}{also}",
        key,
    )


def solve(
    t: Targets,
    model: Model,
    build: Callable[[float, float], Trial],
) -> Trial:
    """Meet the targets on the body: ``build(length, size)`` makes and measures it.

    Each step solves the model for (length, size), refuses a size below ``min_feature`` (or
    two voxels), builds and measures, and recalibrates the model through the measurement.
    The mean pore diameter of a finite body jumps where a new layer of partial cells appears
    at its boundary (length = body extent / integer), which no smooth model follows; when the
    model steps have not met the targets, the length is bisected between the nearest trials
    whose diameters bracket the target, the ratio held. Returns the best trial (largest of
    the porosity and diameter errors relative to their tolerances)."""
    trials: list[Trial] = []
    for _ in range(MODEL_STEPS):
        if t.porosity is not None:
            r = model.ratio(t.porosity)
            length = t.pore_diameter / model.diameter(r, 1.0)
            size = r * length
        else:
            size = float(t.size)
            length = model.length_for(size, t.pore_diameter)
        floor = max(t.min_feature, 2.0 * t.voxel)
        if size < floor * (1.0 - 1e-6):
            msg, key = _too_thin(t, model, size)
            raise ParameterError(msg, key=key)
        size = max(size, floor)  # within the tolerance below it: at the floor
        trials.append(build(length, size))
        if trials[-1].error(t) <= 1.0:
            return trials[-1]
        last = trials[-1]
        # the trial's own length: a seed count is an integer, so its spacing is rounded
        model = model.calibrate(last.size / last.length, last.length, last.porosity,
                                last.diameter)  # fmt: skip
    best = min(trials, key=lambda x: x.error(t))
    ratio = best.size / best.length
    for _ in range(BRACKET_STEPS):
        below = [x.length for x in trials if x.diameter < t.pore_diameter]
        above = [x.length for x in trials if x.diameter >= t.pore_diameter]
        if not below or not above:
            break
        lo, hi = max(below), min(above)
        if lo >= hi:  # not monotone: bisect the pair nearest to each other
            lo, hi = min(((a, b) for a in below for b in above), key=lambda ab: abs(ab[0] - ab[1]))
        length = float(np.sqrt(lo * hi))
        if abs(hi / lo - 1.0) < 0.01:
            break
        size = ratio * length if t.porosity is not None else float(t.size)
        trials.append(build(length, max(size, max(t.min_feature, 2.0 * t.voxel))))
        best = min(trials, key=lambda x: x.error(t))
        if best.error(t) <= 1.0:
            break
    return best
