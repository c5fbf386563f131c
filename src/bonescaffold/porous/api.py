"""One entry point for every architecture: solid scaffold → porous scaffold (paper A.3).

``make_porous`` builds the confined pattern of the chosen architecture, keeps one shell,
fuses the flange regions back solid, and — when a porosity is asked for instead of a
thickness — solves for the thickness that meets it. With a ``pore_diameter`` target it solves
the cell size (lattices, TPMS) or the random seeds' density (Voronoi) too, jointly with the
thickness when a porosity is also given (see :mod:`bonescaffold.porous.targets`).

Voronoi seed counts: ``n_random`` (600 by default), or ``seeds_per_cm3`` / ``seed_spacing_mm``
(spacing s ↔ density 1/s³ per mm³) counted in the box the random seeds are drawn in (the
body's bounding box), so a density transfers between bodies of any size. ``n_surface`` keeps
its meaning (a count of seeds on the surface) in every case.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..errors import ParameterError
from ..kernel.levelset import LevelSet, resize
from .builders import builder_for, registered
from .cells import PoreCells
from .common import (
    LatticeFrame,
    bone_distance,
    fill_enclosed_voids,
    fuse_flanges,
    keep_largest_component,
    porosity,
    solve_for_porosity,
)
from .lattice import UNIT_CELLS
from .names import ARCHITECTURES
from .slivers import remove_slivers
from .targets import (
    DEFAULT_MIN_FEATURE_MM,
    MM3_PER_CM3,
    Targets,
    Trial,
    block_model,
    mean_pore_diameter,
    n_random_for_density,
    seed_box_volume_mm3,
    seeds_per_mm3,
    solve,
    thinnest_feature_mm,
    voronoi_model,
)
from .tpms import TPMS_KINDS

TPMS = TPMS_KINDS
LATTICES = UNIT_CELLS
assert set(registered()) == set(ARCHITECTURES), "every architecture has its builder"
Architecture = Literal[
    "voronoi", "simple-cubic", "bcc", "fcc", "octet", "diamond", "tetrahedral", "kelvin",
    "gyroid", "schwarz-p", "schwarz-d", "neovius", "iwp", "fischer-koch-s", "lidinoid",
]  # fmt: skip


class Grading(BaseModel):
    """A size varying linearly with the distance to the host bone surface: the thickness /
    strut diameter (``grading``) or the cell size / Voronoi seed spacing (``cell_grading``)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    at_bone: float = Field(gt=0, le=100, description="the size at the bone surface, mm")
    far: float = Field(gt=0, le=100, description="the size at `distance` and beyond, mm")
    distance: float = Field(10.0, gt=0, le=1000, description="mm from the bone over which it ramps")


class PorousParams(BaseModel):
    """The architecture of one body and its parameters (mm)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    architecture: Architecture
    # Upper bounds: a cell or wall beyond them is no longer a porous scaffold, and seed counts
    # beyond them would build Voronoi diagrams of millions of cells.
    cell_size: float | None = Field(None, gt=0, le=100, description="lattices and TPMS, mm")
    strut_diameter: float | None = Field(None, gt=0, le=50, description="voronoi and lattices, mm")
    thickness: float | None = Field(None, gt=0, le=50, description="TPMS sheet wall, mm")
    porosity: float | None = Field(None, gt=0, lt=1, description="target instead of a size")
    # None only when the count is given another way (seeds_per_cm3, seed_spacing_mm) or
    # solved (pore_diameter); otherwise 600, filled in by ``_default_count``
    n_random: int | None = Field(None, ge=0, le=100_000)
    n_surface: int = Field(600, ge=0, le=100_000)
    seed: int = Field(0, ge=0, description="of the Voronoi seeds' random generator")
    grading: Grading | None = None
    cell_grading: Grading | None = Field(
        None,
        description="cell size (lattices, TPMS) or seed spacing (voronoi) graded with the "
        "distance to the bone; the strut/wall given or solved is the one at the bone and grows "
        "with the cell",
    )
    pore_diameter: float | None = Field(
        None,
        gt=0,
        le=100,
        description="target mean pore diameter of the whole cells, mm (solves cell / seeds)",
    )
    # None means "effective": left unset, the parameters' dump (recipe, report) stays as it was
    pore_diameter_definition: Literal["effective", "inscribed"] | None = Field(
        None, description="equal-volume sphere (effective, the default) or largest inscribed"
    )
    seeds_per_cm3: float | None = Field(
        None, gt=0, le=1e5, description="voronoi random seeds per cm³ of the body's box"
    )
    seed_spacing_mm: float | None = Field(
        None, gt=0, le=100, description="voronoi mean random seed spacing s (1/s³ per mm³)"
    )
    min_feature_mm: float | None = Field(
        None,
        ge=0,
        le=50,
        description="thinnest printable strut/wall (nozzle), mm; pore_diameter targets hold "
        "to 0.4 when not given, porosity-only solves only when it is given",
    )
    # None means "closed": left unset, the parameters' dump (recipe, report) stays as it was
    boundary: Literal["closed", "open"] | None = Field(
        None,
        description="closed: the pattern's cut ends joined along the surface (rim, surface "
        "struts); open: cut at the surface as in the paper, slivers thinner than "
        "min_feature_mm (0.4 when not given) removed",
    )

    @model_validator(mode="before")
    @classmethod
    def _default_count(cls, data):
        """n_random is 600 unless the count is given another way or solved."""
        if isinstance(data, dict) and data.get("n_random") is None:
            other = ("seeds_per_cm3", "seed_spacing_mm", "pore_diameter", "cell_grading")
            if all(data.get(k) is None for k in other):
                data = {**data, "n_random": 600}
        return data

    @model_validator(mode="after")
    def _sizes(self):
        self._seed_count()
        if self.pore_diameter is not None:
            return self._pore_target()
        self._cell_grading()
        a = self.architecture
        size = "thickness" if a in TPMS else "strut_diameter"
        given = getattr(self, size)
        if self.grading is not None:
            if given is not None or self.porosity is not None:
                raise ValueError(f"grading sets the {size}: give neither {size} nor porosity")
        elif (given is None) == (self.porosity is None):
            raise ValueError(f"{a} needs exactly one of {size} or porosity")
        if a != "voronoi" and self.cell_size is None and self.cell_grading is None:
            raise ValueError(f"{a} needs cell_size (or cell_grading)")
        wrong = "strut_diameter" if a in TPMS else "thickness"
        if getattr(self, wrong) is not None:
            raise ValueError(f"{a} takes {size}, not {wrong}")
        return self

    def _seed_count(self) -> None:
        """At most one way of giving the Voronoi random seed count, and only for voronoi."""
        ways = [k for k in ("seeds_per_cm3", "seed_spacing_mm") if getattr(self, k) is not None]
        if ways and self.architecture != "voronoi":
            raise ValueError(f"{ways[0]} is for voronoi only, not {self.architecture}")
        if self.n_random is not None and ways:
            ways.insert(0, "n_random")
        if len(ways) > 1:
            raise ValueError(f"give the seed count one way only, not {' and '.join(ways)}")

    def _cell_grading(self) -> None:
        """cell_grading sets the cell size / the seed spacing: given no other way."""
        if self.cell_grading is None:
            return
        if self.architecture == "voronoi":
            given = [k for k in ("n_random", "seeds_per_cm3", "seed_spacing_mm")
                     if getattr(self, k) is not None]  # fmt: skip
            if given:
                raise ValueError(f"cell_grading sets the seed spacing: give no {given[0]}")
        elif self.cell_size is not None:
            raise ValueError("cell_grading sets the cell size: give no cell_size")

    def _pore_target(self):
        """pore_diameter: alone (the size given and kept) or with porosity (size solved)."""
        a, size = self.architecture, self.size_name
        if self.grading is not None:
            raise ValueError("grading sets the sizes: give no pore_diameter with it")
        if self.cell_grading is not None:
            raise ValueError("pore_diameter sets the cell size: give no cell_grading with it")
        if (getattr(self, size) is None) == (self.porosity is None):
            raise ValueError(f"pore_diameter needs exactly one of {size} (kept) or porosity")
        wrong = "strut_diameter" if a in TPMS else "thickness"
        if getattr(self, wrong) is not None:
            raise ValueError(f"{a} takes {size}, not {wrong}")
        if a == "voronoi":
            given = [k for k in ("n_random", "seeds_per_cm3", "seed_spacing_mm")
                     if getattr(self, k) is not None]  # fmt: skip
            if given:
                raise ValueError(f"pore_diameter sets the seed density: give no {given[0]}")
        elif self.cell_size is not None:
            raise ValueError("pore_diameter sets the cell size: give no cell_size")
        return self

    @property
    def size_name(self) -> str:
        return "thickness" if self.architecture in TPMS else "strut_diameter"

    @property
    def closed(self) -> bool:
        """Whether the pattern's boundary is closed (the default)."""
        return self.boundary != "open"

    @property
    def min_feature(self) -> float:
        """The thinnest printable strut/wall, mm (the nozzle's 0.4 when not given)."""
        return DEFAULT_MIN_FEATURE_MM if self.min_feature_mm is None else self.min_feature_mm


@dataclass
class PorousResult:
    levelset: LevelSet  # porous scaffold with the flanges fused back, mm, negative inside
    porosity: float  # Eq. A3, flanges excluded, 0..1
    size_mm: float | None  # the thickness / strut diameter used (solved, if a target was given)
    dropped_fragments: int  # pieces removed to keep one shell
    params: PorousParams  # as built: solved cell size / seed count / size filled in
    # what a target solved, e.g. {"cell_size": mm, "thickness": mm} or
    # {"seeds_per_cm3": .., "seed_spacing_mm": mm, "n_random": .., "strut_diameter": mm}
    solved: dict = field(default_factory=dict)
    # measured on the output: {"porosity": 0..1} and, with a pore target, "pore_diameter_mm"
    # (mean, the chosen definition) and "thinnest_feature_mm" (interior, as the evaluation)
    achieved: dict = field(default_factory=dict)
    # the pore cells of the pattern as built (the evaluation isolates pores with them)
    cells: PoreCells | None = None


def _graded(g: Grading, dist: LevelSet):
    """Callable (x, y, z) → local thickness, linear in the distance to the bone."""

    def size(x, y, z):
        pts = np.stack(np.broadcast_arrays(x, y, z), axis=-1)
        shape = pts.shape[:-1]
        d = dist.sample(pts.reshape(-1, 3)).reshape(shape)
        t = np.clip(d / g.distance, 0.0, 1.0)
        return g.at_bone + (g.far - g.at_bone) * t

    return size


def _builder(
    params: PorousParams,
    solid: LevelSet,
    frame: LatticeFrame | None,
    bone: LevelSet | None = None,
):
    """(size → confined pattern, the pore cells) of the registered builder of the architecture
    (:mod:`.builders`); an open boundary is the pattern cut at the surface, its unprintable
    slivers removed."""
    built = builder_for(params.architecture)(params, solid, frame, bone)
    if params.closed:
        return built.pattern, built.cells
    return (
        lambda size: remove_slivers(
            resize(built.pattern(size), solid.offset, solid.shape), solid, params.min_feature
        ),
        built.cells,
    )


#: a target counts as met within these (the porosity in points, the pore diameter relative)
MET_POROSITY, MET_DIAMETER = 0.01, 0.10


def _refuse_unmet(t: Targets, best: Trial, size_name: str) -> None:
    """Refuse targets the body cannot take (a body a few cells thick has few whole pores, and
    the boundary's cut ones pull the mean), saying what the best trial reached."""
    off_d = abs(best.diameter / t.pore_diameter - 1.0)
    off_p = 0.0 if t.porosity is None else abs(best.porosity - t.porosity)
    if off_d <= MET_DIAMETER and off_p <= MET_POROSITY:
        return
    asked = f"pore_diameter {t.pore_diameter:g} mm" + (
        f" at porosity {t.porosity:g}" if t.porosity is not None else ""
    )
    raise ParameterError(
        f"{asked} is out of reach on this body: the nearest trial has porosity "
        f"{best.porosity:.3f} and mean pore diameter {best.diameter:.2f} mm (cell or seed "
        f"spacing {best.length:.2f} mm, {size_name.replace('_', ' ')} {best.size:.2f} mm); "
        "a body only a few cells thick has few whole pores, and the cut ones pull the mean: "
        "try targets nearer that trial, or a thicker body",
        key="pore_diameter",
    )


def make_porous(
    solid: LevelSet,
    params: PorousParams,
    flange_region: LevelSet | None = None,
    *,
    frame: LatticeFrame | None = None,
    bone: LevelSet | None = None,
) -> PorousResult:
    """The porous scaffold of one body (see module docstring).

    Parameters
    ----------
    solid : the solid scaffold (after clearance), mm, negative inside.
    flange_region : the part kept solid (flange plates and roots), fused back after.
    frame : the periodic pattern's frame (default: world axes at the origin).
    bone : the host bone, needed for grading.
    """
    if solid.is_empty:
        raise ParameterError(
            "the solid scaffold is empty: nothing to make porous (its approach or clearance "
            "left nothing of the fill)"
        )
    seeds = seeds_per_mm3(params.seeds_per_cm3, params.seed_spacing_mm)
    if seeds is not None:
        key = "seeds_per_cm3" if params.seeds_per_cm3 is not None else "seed_spacing_mm"
        n = n_random_for_density(solid, seeds, key=key)
        params = params.model_copy(update={"n_random": n})

    def finished(p: PorousParams, size, build=None) -> tuple[LevelSet, int]:
        build = build or _builder(p, solid, frame, bone)[0]
        # fuse first: a piece of the pattern may hang on the flange region only
        fused = fuse_flanges(build(size), flange_region)
        kept, dropped = keep_largest_component(fused)
        filled, _ = fill_enclosed_voids(kept)  # pores the flange seals off
        return filled, dropped

    if params.pore_diameter is not None:
        return _pore_target(solid, params, flange_region, frame, finished, bone)
    build, cells = _builder(params, solid, frame, bone)
    size_mm: float | None
    if params.grading is not None:
        if bone is None:
            raise ParameterError("grading by distance to the bone needs the bone level set")
        ls, dropped = finished(params, _graded(params.grading, bone_distance(bone, solid)), build)
        size_mm = None
    elif params.porosity is not None:
        cg = params.cell_grading
        hi = 0.45 * (params.cell_size or (cg.at_bone if cg is not None else 6.0))
        lo = 2.0 * solid.voxel
        built: dict[float, tuple[LevelSet, int]] = {}  # each trial once, the chosen one kept

        def trial(s: float) -> LevelSet:
            built[s] = finished(params, s, build)
            return built[s][0]

        size_mm, _, _ = solve_for_porosity(
            trial, solid, params.porosity, lo, hi,
            flange_region=flange_region, size_name=params.size_name,
        )  # fmt: skip
        _check_min_feature(params, size_mm)
        ls, dropped = built[size_mm]
    else:
        size_mm = float(getattr(params, params.size_name))
        ls, dropped = finished(params, size_mm, build)
    p = porosity(solid, ls, flange_region)
    solved = {} if params.porosity is None else {params.size_name: size_mm}
    if seeds is not None:
        solved["n_random"] = params.n_random
    return PorousResult(ls, p, size_mm, dropped, params, solved, {"porosity": p}, cells())


def _check_min_feature(params: PorousParams, size_mm: float) -> None:
    """A porosity-only solve is held to min_feature_mm when that key is given (left out, such
    solves stay as they always were); with a graded cell the thinnest is the smallest cell's."""
    cg = params.cell_grading
    thinnest = size_mm * (min(1.0, cg.far / cg.at_bone) if cg is not None else 1.0)
    if params.min_feature_mm is not None and thinnest < params.min_feature_mm:
        raise ParameterError(
            f"porosity {params.porosity:.3g} needs {thinnest:.2g} mm "
            f"{params.size_name.replace('_', ' ')}s, below min_feature_mm "
            f"{params.min_feature_mm:g}: use a larger cell_size or a lower porosity",
            key="min_feature_mm",
        )


def _pore_target(
    solid, params: PorousParams, flange_region, frame, finished, bone=None
) -> PorousResult:
    """make_porous with a pore_diameter target (see :mod:`bonescaffold.porous.targets`)."""
    a, size_name = params.architecture, params.size_name
    voronoi = a == "voronoi"
    t = Targets(
        pore_diameter=params.pore_diameter,
        porosity=params.porosity,
        size=getattr(params, size_name),
        min_feature=params.min_feature,
        definition=params.pore_diameter_definition or "effective",
        size_name=size_name,
        length_name="seed_spacing_mm" if voronoi else "cell_size",
        voxel=solid.voxel,
    )
    box = seed_box_volume_mm3(solid) if voronoi else 0.0

    def build(length: float, size: float) -> Trial:
        if voronoi:
            n = int(round(box / length**3))
            if not 1 <= n <= 100_000:
                raise ParameterError(
                    f"pore_diameter {t.pore_diameter:g} mm needs {n:,} random seeds in this "
                    "body (1 to 100,000): change the pore_diameter",
                    key="pore_diameter",
                )
            p = params.model_copy(update={"n_random": n})
            length = (box / n) ** (1.0 / 3.0)
        else:
            p = params.model_copy(update={"cell_size": length})
        pattern, cells_of = _builder(p, solid, frame, bone)  # one builder: seeds made once
        ls, dropped = finished(p, size, pattern)
        cells = cells_of()
        poro = porosity(solid, ls, flange_region)
        d = mean_pore_diameter(solid, ls, cells, flange_region, t.definition)
        return Trial(length, size, poro, d, ls, dropped, {"params": p, "cells": cells})

    if voronoi:
        m0 = voronoi_model(0.0)
        r0 = m0.ratio(t.porosity) if t.porosity is not None else t.size / t.pore_diameter
        n0 = box / (t.pore_diameter / m0.diameter(r0, 1.0)) ** 3
        model = voronoi_model(params.n_surface / max(n0 + params.n_surface, 1.0))
    else:
        model = block_model(a, solid.voxel, t.porosity, t.definition)
    best = solve(t, model, build)
    _refuse_unmet(t, best, size_name)
    built: PorousParams = best.extra["params"]
    built = built.model_copy(update={size_name: best.size})
    if voronoi:
        per_mm3 = built.n_random / box
        solved = {"seeds_per_cm3": per_mm3 * MM3_PER_CM3, "seed_spacing_mm": best.length,
                  "n_random": built.n_random, size_name: best.size}  # fmt: skip
    else:
        solved = {"cell_size": best.length, size_name: best.size}
    achieved = {
        "porosity": best.porosity,
        "pore_diameter_mm": best.diameter,
        # over all pores, those the body's surface cuts too (the evaluation summary's mean)
        "pore_diameter_all_mm": mean_pore_diameter(
            solid,
            best.levelset,
            best.extra["cells"],
            flange_region,
            t.definition,
            interior=False,
        ),  # fmt: skip
        "thinnest_feature_mm": thinnest_feature_mm(best.levelset, solid),
    }
    return PorousResult(best.levelset, best.porosity, best.size, best.dropped, built, solved,
                        achieved, best.extra["cells"])  # fmt: skip
