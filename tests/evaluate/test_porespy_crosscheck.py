"""Porosity and mean pore diameter cross-checked against PoreSpy (an independent library, the
version pinned in requirements-dev.txt).

What is compared with what
--------------------------
* **Porosity.** Ours: :func:`bonescaffold.porous.common.porosity` (Eq. A3, the flange region
  left out). PoreSpy: ``porespy.metrics.porosity`` of an image built here from the two level
  sets' samples by index arithmetic: 1 pore space (inside the solid, outside the porous
  pattern), 0 material, 2 outside the solid or in the flange region (values other than 0
  and 1 are outside PoreSpy's domain; its ``mask`` argument is not used, as in PoreSpy 3.0.4
  it counts the masked-out voxels as material). Both count samples, so they agree to the
  sample unless the bookkeeping (boxes of different level sets, the flange region) is wrong.
* **Pores.** PoreSpy segments the pore space by the SNOW watershed
  (``porespy.filters.snow_partitioning``, its default ``r_max=4``, ``sigma=0.4`` in every
  case: nothing is tuned per case) on the image padded by one outside voxel, so that the
  distance transform sees the solid's outside as a wall, as ours does. Per region:

  - effective diameter: ``equivalent_diameter_area`` of ``porespy.metrics.regionprops_3D``,
    the equal-volume sphere's (6 V / pi)^(1/3), times the voxel;
  - inscribed diameter: twice the largest value of SNOW's own distance transform of the pore
    space in the region, times the voxel. That is our definition (the largest sphere in the
    pore space centred in the pore); PoreSpy's network ``pore.inscribed_diameter`` is the
    sphere inside the region cut out on its own, a smaller thing wherever the sphere crosses
    an open window into the next pore (a simple-cubic cell: radius L/sqrt(2) - d/2 > L/2).

  Our mean (:func:`bonescaffold.porous.targets.mean_pore_diameter`, ``interior=True``) is
  over the pores of the cells wholly inside the solid, the pores the design makes; the ones
  the body's surface cuts are whatever the cut leaves. PoreSpy's regions know no cells, so
  its counterpart is the regions the body's surface does not cut: no voxel of the region is
  face-adjacent to a voxel outside the solid or in the flange region. The same sliver
  threshold as ours (8 voxels) applies to both.

  Our whole-cell inscribed mean measures the sphere in the pore space of the whole cells
  alone, which stops a sphere at the face a whole cell shares with a cut one. On the blocks
  that is the outer layer of whole cells (simple-cubic: 56 of the 64 at 7.9-8.0 mm instead
  of 9.05 mm, the mean 10.6 % low, within the tolerance); on the thin body it is every whole
  cell, and that check is an expected failure until the measure takes the whole pore space.

Where the two pore definitions are the same object
--------------------------------------------------
A SNOW region is the basin of one peak of the pore space's distance transform: a chamber.
Our pore is a cell (unit cell, unit cell x labyrinth side, Voronoi seed cell). The
equal-volume diameters compare where a cell holds one chamber:

* simple-cubic (the chamber at the cell centre, saddles at the face centres), Schwarz P (one
  chamber per cell and labyrinth: one at the cell centre, one at the corners, each cell's
  corner eighths joined along its edges) and Voronoi (about one chamber per seed cell; SNOW
  now and then joins a small cell to a neighbour, its mean 5 % larger on the block): both
  means are compared;
* gyroid: each labyrinth is a network of channels joined at the nodes of an srs net (the
  gyroid's labyrinth graph: 8 nodes per labyrinth in a cubic cell, all alike by symmetry), and
  those junctions are SNOW's chambers: a whole cell side holds 8 equal SNOW regions, so our
  effective diameter is compared with 8^(1/3) = 2 times PoreSpy's (measured on this block:
  2.00 times, and the count of regions does not change with ``r_max`` 4, 6 or 8 voxels; with
  7 mm cells, junctions 6 voxels apart, ``r_max`` 6 and 8 merge them, the default does not).
  The inscribed diameter (the channel's width) is the same object in both;
* (bcc, not tested: six chambers per unit cell, at the face centres and edge midpoints, so
  unlike the gyroid's, the two kinds are of different volumes.)

On a real body: the phantom's solid scaffold (thin: half of it lies within 1.4 mm of its
surface) with a Schwarz P pattern of 5 mm cells, about 12 voxels per cell. At 4 mm cells (10
voxels) a labyrinth side of a cell breaks into pieces of the sample lattice and our mean
drops by 17 %. The demo's Voronoi (random and surface seeds) on this body is not compared:
there SNOW's region around a whole cell reaches into its neighbours (its median volume is
2.4 times the cell's pore at voxel 0.4, 1.4 times at 0.3; 4 of the 9 uncut regions at 0.4
span two cells), so PoreSpy's mean is 10-20 % larger by segmentation, not by measurement.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from bonescaffold.kernel import fields
from bonescaffold.kernel.levelset import LevelSet
from bonescaffold.porous.api import PorousParams, make_porous
from bonescaffold.porous.common import porosity
from bonescaffold.porous.targets import mean_pore_diameter, pore_cells

# CI sets this so that a missing cross-check library fails the run instead of skipping quietly
REQUIRED = os.environ.get("BONESCAFFOLD_REQUIRE_CROSSCHECKS") == "1"
try:
    import porespy as ps
except ImportError:  # pragma: no cover - depends on the environment
    ps = None

pytestmark = pytest.mark.skipif(
    ps is None and not REQUIRED,
    reason="PoreSpy is not installed: pip install -r requirements-dev.txt",
)

H = 0.4  # mm, every case
POROSITY_TOL = 0.01  # absolute (1 point)
DIAMETER_TOL = 0.15  # relative to PoreSpy's
SNOW = {"r_max": 4, "sigma": 0.4}  # PoreSpy's defaults
MIN_PORE_VOXELS = 8  # slivers left out, as the evaluation does
#: SNOW chambers (equal ones) in one of our pores where that is not one (module docstring)
CHAMBERS_PER_PORE = {"gyroid": 8}
REQUIREMENTS_DEV = Path(__file__).resolve().parents[2] / "requirements-dev.txt"


def _porespy():
    if ps is None:
        pytest.fail(
            "PoreSpy is not installed (BONESCAFFOLD_REQUIRE_CROSSCHECKS=1): "
            "pip install -r requirements-dev.txt"
        )
    ps.settings.tqdm["disable"] = True
    return ps


def _inside_on(ls: LevelSet, offset: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Inside samples of ``ls`` on the index box (offset, shape); outside beyond its box."""
    out = np.zeros(shape, dtype=bool)
    lo = np.maximum(offset, ls.offset)
    hi = np.minimum(offset + np.asarray(shape), ls.offset + np.asarray(ls.shape))
    if np.all(hi > lo):
        dst = tuple(slice(a - o, b - o) for a, b, o in zip(lo, hi, offset, strict=True))
        src = tuple(slice(a - o, b - o) for a, b, o in zip(lo, hi, ls.offset, strict=True))
        out[dst] = ls.values[src] < 0
    return out


@dataclass
class PoreSpyPores:
    porosity: float
    effective_mm: np.ndarray  # per region the body's surface does not cut
    inscribed_mm: np.ndarray
    n_regions: int  # all SNOW regions


def porespy_pores(solid: LevelSet, porous: LevelSet, flange: LevelSet | None) -> PoreSpyPores:
    """PoreSpy's porosity and pore diameters (module docstring) on the solid's sample box."""
    lib = _porespy()
    offset = solid.offset - 1  # one outside voxel all round
    shape = tuple(int(n) + 2 for n in solid.shape)
    domain = _inside_on(solid, offset, shape)
    if flange is not None:
        domain &= ~_inside_on(flange, offset, shape)
    pore = domain & ~_inside_on(porous, offset, shape)
    image = np.where(domain, pore.astype(np.int8), np.int8(2))
    snow = lib.filters.snow_partitioning(pore, **SNOW)
    regions = snow.regions
    props = lib.metrics.regionprops_3D(regions)
    labels = np.array([p.label for p in props])
    volume = np.array([p.volume for p in props])
    effective = np.array([p.equivalent_diameter_area for p in props]) * solid.voxel
    inscribed = 2.0 * np.asarray(ndimage.maximum(snow.dt, regions, labels)) * solid.voxel
    # face-adjacent to the outside of the domain (the default structure is the 6-neighbourhood)
    rim = ndimage.binary_dilation(~domain) & (regions > 0)
    whole = ~np.isin(labels, np.unique(regions[rim])) & (volume >= MIN_PORE_VOXELS)
    return PoreSpyPores(
        float(lib.metrics.porosity(image)), effective[whole], inscribed[whole], len(labels)
    )


@dataclass
class Case:
    name: str
    ours_porosity: float
    ours_effective: float
    ours_inscribed: float
    theirs: PoreSpyPores
    seconds: float

    def report(self) -> str:
        t = self.theirs
        de = self.ours_effective / t.effective_mm.mean() - 1.0
        di = self.ours_inscribed / t.inscribed_mm.mean() - 1.0
        return (
            f"\n{self.name}: porosity ours {self.ours_porosity:.4f} PoreSpy {t.porosity:.4f}"
            f" | effective ours {self.ours_effective:.3f} PoreSpy {t.effective_mm.mean():.3f}"
            f" mm ({de:+.1%}) | inscribed ours {self.ours_inscribed:.3f} PoreSpy"
            f" {t.inscribed_mm.mean():.3f} mm ({di:+.1%}) | PoreSpy whole regions"
            f" {len(t.effective_mm)} of {t.n_regions} | {self.seconds:.1f} s"
        )


def measure(name, solid, params, flange=None) -> Case:
    t0 = time.perf_counter()
    res = make_porous(solid, params, flange)
    a = params.architecture
    if a == "voronoi":
        from bonescaffold.porous.voronoi import voronoi_seeds

        seeds = voronoi_seeds(solid, params.n_random, params.n_surface, params.seed)
        cells = pore_cells(a, solid, seeds=seeds)
    else:
        cells = pore_cells(a, solid, cell_size=params.cell_size)
    ls = res.levelset
    case = Case(
        name,
        porosity(solid, ls, flange),
        mean_pore_diameter(solid, ls, cells, flange, "effective"),
        mean_pore_diameter(solid, ls, cells, flange, "inscribed"),
        porespy_pores(solid, ls, flange),
        0.0,
    )
    case.seconds = time.perf_counter() - t0
    print(case.report())
    return case


def _close(ours: float, theirs: np.ndarray) -> bool:
    return len(theirs) > 0 and abs(ours / float(theirs.mean()) - 1.0) <= DIAMETER_TOL


# blocks ---------------------------------------------------------------------------------------
# cubes whose faces are off the cell lattice (the pattern frame is at the world origin), so that
# the cut cells are really cut; a block of 40 mm and 7 mm cells has 4 x 4 x 4 whole cells
BLOCKS = {
    "simple-cubic": (40.0, PorousParams(architecture="simple-cubic", cell_size=7.0,
                                        strut_diameter=1.2)),
    "schwarz-p": (40.0, PorousParams(architecture="schwarz-p", cell_size=7.0, thickness=0.8)),
    # smaller: SNOW's saddle-point trimming is slow on the gyroid's ridges of near-equal depth
    "gyroid": (26.0, PorousParams(architecture="gyroid", cell_size=8.0, thickness=0.8)),
    "voronoi": (40.0, PorousParams(architecture="voronoi", n_random=300, n_surface=600, seed=1,
                                   strut_diameter=1.0)),
}  # fmt: skip


@pytest.mark.parametrize("name", list(BLOCKS))
def test_block(name):
    edge, params = BLOCKS[name]
    _porespy()
    cube = fields.box([0.0, 0.0, 0.0], [edge] * 3, H, band=3 * H)
    case = measure(f"{name} block ({edge:g} mm)", cube, params)
    assert abs(case.ours_porosity - case.theirs.porosity) <= POROSITY_TOL, case.report()
    assert len(case.theirs.effective_mm) >= 20, case.report()
    # equal-volume diameters scale as the cube root of the volume
    chambers = CHAMBERS_PER_PORE.get(name, 1) ** (1.0 / 3.0)
    assert _close(case.ours_effective / chambers, case.theirs.effective_mm), case.report()
    assert _close(case.ours_inscribed, case.theirs.inscribed_mm), case.report()


# a real body --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def body() -> Case:
    """The phantom's single-approach solid scaffold (body 'a', its flange region left solid) at
    voxel 0.4 mm with a Schwarz P pattern of 5 mm cells and 0.8 mm walls."""
    from bonescaffold.workflow.demo import phantom_recipe
    from bonescaffold.workflow.run import Workflow

    _porespy()
    solids = Workflow(phantom_recipe(two_bodies=False, voxel=H, porous=False)).get("solids")
    solid, flange = solids.solids["a"], solids.flange_regions["a"]
    params = PorousParams(architecture="schwarz-p", cell_size=5.0, thickness=0.8)
    return measure("phantom body a, schwarz-p 5 mm", solid, params, flange)


def test_body_porosity(body):
    assert abs(body.ours_porosity - body.theirs.porosity) <= POROSITY_TOL, body.report()


def test_body_effective_diameter(body):
    assert len(body.theirs.effective_mm) >= 3, body.report()
    assert _close(body.ours_effective, body.theirs.effective_mm), body.report()


def test_body_inscribed_diameter(body):
    assert _close(body.ours_inscribed, body.theirs.inscribed_mm), body.report()


def test_porespy_is_the_pinned_version():
    lib = _porespy()
    pins = dict(
        re.findall(r"^([A-Za-z0-9_.-]+)==(\S+)$", REQUIREMENTS_DEV.read_text(), re.MULTILINE)
    )
    assert lib.__version__ == pins["porespy"]
