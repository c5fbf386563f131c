"""The pore cells of a built pattern: which cell of the design each point of the pore space
belongs to, the decomposition the evaluation isolates pores with (paper A.4).

Per unit cell for lattices, per unit cell and labyrinth side for TPMS, per seed's cell for
Voronoi; with a graded cell size, per zone and that zone's cell. A :class:`PoreCells` is
plain data (it is kept with the porous result and cached), called on world points (n, 3) mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..evaluate import pores as pm
from ..kernel.levelset import LevelSet
from .common import LatticeFrame
from .lattice import UNIT_CELLS


@dataclass(frozen=True, eq=False)
class PoreCells:
    """Cell ids of world points for one built pattern.

    Parameters
    ----------
    architecture : the pattern's architecture.
    cell_size : mm, lattices and TPMS with one cell size.
    frame : the pattern's frame (lattices, TPMS).
    seeds : (n, 3) mm, Voronoi: every seed, random and surface.
    levels, edges : graded cell size: the cell (mm) of each zone, and the distances to the bone
        (mm) where one zone ends and the next starts.
    distance : graded cell size: the distance to the bone (mm) on a box holding the body.
    """

    architecture: str
    cell_size: float | None = None
    frame: LatticeFrame | None = None
    seeds: np.ndarray | None = None
    levels: tuple[float, ...] | None = None
    edges: tuple[float, ...] | None = None
    distance: LevelSet | None = None

    def __call__(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        if self.architecture == "voronoi":
            return pm.cells_voronoi(self.seeds)(p)
        if self.levels is None:
            return self._uniform(self.cell_size)(p)
        zone = np.searchsorted(np.asarray(self.edges), self.distance.sample(p), side="right")
        out = np.empty(len(p), dtype=np.int64)
        k = len(self.levels)
        for z in np.unique(zone):
            sel = zone == z
            out[sel] = self._uniform(self.levels[z])(p[sel]) * k + z
        return out

    def _uniform(self, cell: float):
        if self.architecture in UNIT_CELLS:
            return pm.cells_lattice(cell, self.frame)
        from .tpms import tpms_value

        k = 2.0 * np.pi / cell  # phase (radians) per mm in the pattern frame
        frame, kind = self.frame, self.architecture

        def side(q: np.ndarray) -> np.ndarray:
            if frame is None:
                lx, ly, lz = q[:, 0], q[:, 1], q[:, 2]
            else:
                lx, ly, lz = frame.to_local(q[:, 0], q[:, 1], q[:, 2])
            return tpms_value(kind, k * lx, k * ly, k * lz)

        return pm.cells_tpms(cell, side, frame)


__all__ = ["PoreCells"]
