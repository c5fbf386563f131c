"""The architectures as registered builders: name → the pattern of a size, and its pore cells.

A builder turns one body's parameters (:class:`~bonescaffold.porous.api.PorousParams`) into a
:class:`Built`: ``pattern(size)``, the architecture's pattern confined to the solid for a strut
diameter / wall thickness ``size`` (mm, or a callable ``size(x, y, z)`` for graded walls), and
``cells()``, the pore cells of that pattern as the evaluation counts them
(:class:`~bonescaffold.porous.cells.PoreCells`). What every architecture shares — one shell,
the flanges fused back, closed voids filled, porosity and size solves, targets — is
:func:`~bonescaffold.porous.api.make_porous`'s; a builder only knows its own pattern.

``register(*names)`` adds a builder under its architecture names, as fogleman/sdf registers
its operations; :func:`builder_for` looks one up.

Conventions: millimetres, level sets negative inside; ``solid`` is one body's solid scaffold.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any, Protocol

import numpy as np

from ..errors import ParameterError
from ..kernel.levelset import LevelSet
from . import cell_grading as cg
from .cells import PoreCells
from .common import LatticeFrame, bone_distance
from .lattice import UNIT_CELLS, strut_lattice
from .tpms import TPMS_KINDS, tpms_sheet
from .voronoi import seed_solid, voronoi_struts

#: a strut diameter / wall thickness: mm, or a callable of world coordinates (mm → mm)
Size = float | Callable[..., Any]


@dataclass(frozen=True)
class Built:
    """One body's pattern for the parameters it was built with.

    pattern : size → the pattern confined to the solid, on the solid's box (mm, negative
        inside).
    cells : () → the pore cells of that pattern (world points (n, 3) mm → cell id).
    """

    pattern: Callable[[Size], LevelSet]
    cells: Callable[[], PoreCells]


class Builder(Protocol):
    def __call__(
        self, params: Any, solid: LevelSet, frame: LatticeFrame | None, bone: LevelSet | None
    ) -> Built: ...


_REGISTRY: dict[str, Builder] = {}


def register(*names: str) -> Callable[[Builder], Builder]:
    """Register a builder under one or more architecture names."""

    def add(fn: Builder) -> Builder:
        for name in names:
            if name in _REGISTRY:
                raise ValueError(f"architecture {name!r} is registered twice")
            _REGISTRY[name] = fn
        return fn

    return add


def builder_for(architecture: str) -> Builder:
    """The builder registered for ``architecture``."""
    try:
        return _REGISTRY[architecture]
    except KeyError:
        raise ParameterError(
            f"unknown architecture {architecture!r}; one of {', '.join(_REGISTRY)}",
            key="architecture",
        ) from None


def registered() -> tuple[str, ...]:
    """The registered architecture names, in registration order."""
    return tuple(_REGISTRY)


def _graded_distance(params, solid: LevelSet, bone: LevelSet | None) -> LevelSet:
    """The distance to the bone on the solid's box, which a graded cell needs."""
    if bone is None:
        raise ParameterError(
            "cell_grading by distance to the bone needs the bone level set", key="cell_grading"
        )
    return bone_distance(bone, solid)


@register("voronoi")
def voronoi(params, solid: LevelSet, frame: LatticeFrame | None, bone: LevelSet | None) -> Built:
    """Voronoi struts of ``n_random`` + ``n_surface`` seeds (the random ones graded in
    density with ``cell_grading``); the cells are the seeds' Voronoi cells."""
    closed, g = params.closed, params.cell_grading
    if g is None:
        # the seeds and the geometry they come from, once for every diameter and the cells
        seeded = cache(lambda: seed_solid(solid, params.n_random, params.n_surface, params.seed))

        def pattern(size: Size) -> LevelSet:
            return voronoi_struts(solid, params.n_random, params.n_surface, params.seed, size,
                                  close_boundary=closed, seeded=seeded())  # fmt: skip

        def cells() -> PoreCells:
            return PoreCells("voronoi", seeds=np.array(seeded().seeds))

        return Built(pattern, cells)
    dist = _graded_distance(params, solid, bone)
    pts = cg.graded_random_points(solid, g.at_bone, g.far, g.distance, dist, params.seed)
    seeded_graded = cache(lambda: seed_solid(solid, len(pts), params.n_surface, params.seed, pts))

    def graded(size: Size) -> LevelSet:
        d = size if callable(size) else cg.scaled_diameter(size, g.at_bone, g.far,
                                                            g.distance, dist)  # fmt: skip
        return voronoi_struts(solid, 0, params.n_surface, params.seed, d,
                              close_boundary=closed, random_points=pts,
                              seeded=seeded_graded())  # fmt: skip

    def graded_cells() -> PoreCells:
        return PoreCells("voronoi", seeds=np.array(seeded_graded().seeds))

    return Built(graded, graded_cells)


def _zoned_cells(params, frame: LatticeFrame | None, zones: cg.Zones, dist: LevelSet):
    def cells() -> PoreCells:
        return PoreCells(params.architecture, frame=frame, levels=zones.levels,
                         edges=zones.edges, distance=dist)  # fmt: skip

    return cells


def _uniform_cells(params, frame: LatticeFrame | None):
    def cells() -> PoreCells:
        return PoreCells(params.architecture, cell_size=params.cell_size, frame=frame)

    return cells


@register(*UNIT_CELLS)
def lattice(params, solid: LevelSet, frame: LatticeFrame | None, bone: LevelSet | None) -> Built:
    """A strut lattice of cubic cells of ``cell_size`` (or zones of graded cells); the cells
    are its unit cells."""
    a, closed, g = params.architecture, params.closed, params.cell_grading
    if g is None:

        def pattern(size: Size) -> LevelSet:
            return strut_lattice(solid, a, params.cell_size, size, frame, close_boundary=closed)

        return Built(pattern, _uniform_cells(params, frame))
    dist = _graded_distance(params, solid, bone)
    zones = cg.zones_for(g.at_bone, g.far, g.distance)

    def graded(size: Size) -> LevelSet:
        return cg.graded_lattice(solid, a, zones, bone, size, frame, closed=closed)

    return Built(graded, _zoned_cells(params, frame, zones, dist))


@register(*TPMS_KINDS)
def tpms(params, solid: LevelSet, frame: LatticeFrame | None, bone: LevelSet | None) -> Built:
    """A sheet TPMS of period ``cell_size`` (or blended zones of graded cells); the cells are
    its unit cells split by the labyrinth side."""
    a, closed, g = params.architecture, params.closed, params.cell_grading
    if g is None:

        def pattern(size: Size) -> LevelSet:
            return tpms_sheet(solid, a, params.cell_size, size, frame, rim=closed)

        return Built(pattern, _uniform_cells(params, frame))
    dist = _graded_distance(params, solid, bone)
    zones = cg.zones_for(g.at_bone, g.far, g.distance)
    blend = cg.cell_blend(zones, dist, solid)

    def graded(size: Size) -> LevelSet:
        t = size if callable(size) else cg.scaled_size(size, zones, dist)
        return tpms_sheet(solid, a, blend, t, frame, rim=closed)

    return Built(graded, _zoned_cells(params, frame, zones, dist))


__all__ = ["Built", "Builder", "builder_for", "register", "registered"]
