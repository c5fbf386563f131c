"""Cell-size grading: the cell / seed spacing grows with the distance to the bone, monotone;
one printable shell; targets and validation."""

import numpy as np
import pytest
from conftest import blob_solid
from pydantic import ValidationError
from scipy import ndimage

from bonescaffold.errors import ParameterError
from bonescaffold.evaluate import pores as pm
from bonescaffold.kernel import fields
from bonescaffold.kernel.levelset import resize
from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
from bonescaffold.mesh.check import check_mesh
from bonescaffold.porous.api import PorousParams, make_porous
from bonescaffold.porous.cell_grading import graded_random_points, length_at, zones_for
from bonescaffold.porous.common import bone_distance

H = 0.3
#: the host bone: a slab against the blob's -x face; distances run along +x over ~33 mm
GRADE = {"at_bone": 3.0, "far": 7.0, "distance": 24.0}
BANDS = [(0.0, 6.0), (6.0, 12.0), (12.0, 18.0), (18.0, 30.0)]


@pytest.fixture(scope="module")
def solid():
    return blob_solid(H)


@pytest.fixture(scope="module")
def bone():
    return fields.box([-40, -30, -30], [-15, 30, 30], H, band=3 * H)


def _pore_size_by_band(solid, porous, bone) -> list[float]:
    """90th percentile of the pores' distance transform (mm: the radius of the largest balls
    that fit) in bands of distance to the bone, 2 mm or more inside the body."""
    pore = (solid.values < 0) & (resize(porous, solid.offset, solid.shape).values >= 0)
    r = ndimage.distance_transform_edt(pore) * H
    depth = ndimage.distance_transform_edt(solid.values < 0) * H
    d = bone_distance(bone, solid).values
    out = []
    for lo, hi in BANDS:
        sel = pore & (d >= lo) & (d < hi) & (depth > 2.0)
        assert sel.sum() > 200, (lo, hi)
        out.append(float(np.percentile(r[sel], 90)))
    return out


def test_zones_span_the_grading():
    z = zones_for(3.0, 7.0, 24.0)
    assert z.levels[0] == 3.0 and z.levels[-1] == 7.0
    assert np.all(np.diff(z.levels) > 0) and len(z.edges) == len(z.levels) - 1
    assert np.all(np.diff(z.edges) > 0) and 0 < z.edges[0] and z.edges[-1] < 24.0
    d = np.linspace(-1.0, 40.0, 2000)
    cell = z.cell_at(d)
    assert np.all(np.diff(cell) >= -1e-12)  # the blend never goes back
    assert cell[0] == 3.0 and cell[-1] == 7.0
    assert zones_for(4.0, 4.0, 10.0).levels == (4.0,)
    down = zones_for(7.0, 3.0, 24.0)
    assert np.all(np.diff(down.levels) < 0)


@pytest.mark.parametrize(
    "params",
    [
        {"architecture": "gyroid", "thickness": 0.6},
        {"architecture": "bcc", "strut_diameter": 0.7},
    ],
    ids=["gyroid", "bcc"],
)
def test_periodic_cells_grow_with_distance(solid, bone, params):
    res = make_porous(solid, PorousParams(**params, cell_grading=GRADE), bone=bone)
    rep = check_mesh(levelset_to_mesh(res.levelset))
    assert rep.printable and rep.shells == 1, rep.to_dict()
    sizes = _pore_size_by_band(solid, res.levelset, bone)
    assert np.all(np.diff(sizes) > 0), sizes
    assert sizes[-1] > 1.3 * sizes[0], sizes
    # the zone boundaries are no walls: inside the body, away from its surface, the pore space
    # is one connected system (a sheet's two labyrinths: two) reaching from the nearest zone
    # to the farthest
    systems = 2 if params["architecture"] == "gyroid" else 1
    pore = (solid.values < 0) & (resize(res.levelset, solid.offset, solid.shape).values >= 0)
    deep = pore & (ndimage.distance_transform_edt(solid.values < 0) * H > 1.5)
    lab, _ = ndimage.label(deep)
    count = np.bincount(lab.ravel())
    count[0] = 0
    big = np.argsort(count)[::-1][:systems]
    assert count[big].sum() > 0.98 * deep.sum()
    d = bone_distance(bone, solid).values
    for b in big:
        assert (lab == b)[d < 6.0].any() and (lab == b)[d > 18.0].any()


def test_reverse_grading_shrinks_the_cells(solid, bone):
    g = {"at_bone": 7.0, "far": 3.0, "distance": 24.0}
    res = make_porous(
        solid, PorousParams(architecture="gyroid", thickness=1.4, cell_grading=g), bone=bone
    )
    sizes = _pore_size_by_band(solid, res.levelset, bone)
    assert np.all(np.diff(sizes) < 0), sizes


def test_voronoi_seed_density_follows_the_spacing(solid, bone):
    """Seeds per band of distance to the bone match the density 1/s(d)^3 integrated over the
    band (the box's share of it by Monte Carlo), and thin out away from the bone."""
    dist = bone_distance(bone, solid)
    g = (1.5, 3.5, 24.0)
    pts = graded_random_points(solid, *g, dist, seed=4)
    assert np.array_equal(pts, graded_random_points(solid, *g, dist, seed=4))
    assert not np.array_equal(pts, graded_random_points(solid, *g, dist, seed=5))
    b = solid.inside_bounds()
    lo, hi = b[0] - 0.5 * H, b[1] + 0.5 * H
    assert np.all(pts >= lo) and np.all(pts <= hi)
    q = np.random.default_rng(0).uniform(lo, hi, size=(400_000, 3))
    dq, dp = dist.sample(q), dist.sample(pts)
    rho = 1.0 / length_at(*g, dq) ** 3
    vol = np.prod(hi - lo)
    density = []
    for a, c in BANDS:
        in_q, n = (dq >= a) & (dq < c), np.count_nonzero((dp >= a) & (dp < c))
        expect = vol * np.mean(rho * in_q)
        assert abs(n / expect - 1.0) < 0.15, (a, c, n, expect)
        density.append(n / (vol * in_q.mean()))
    assert np.all(np.diff(density) < 0), density


def test_voronoi_graded_one_shell_pores_grow(solid, bone):
    p = PorousParams(architecture="voronoi", n_surface=0, strut_diameter=0.7, cell_grading=GRADE)
    res = make_porous(solid, p, bone=bone)
    rep = check_mesh(levelset_to_mesh(res.levelset))
    assert rep.printable and rep.shells == 1, rep.to_dict()
    sizes = _pore_size_by_band(solid, res.levelset, bone)
    assert sizes[-1] > 1.3 * sizes[0], sizes
    assert res.cells is not None and res.cells.seeds is not None


def test_open_boundary_with_graded_cells(solid, bone):
    p = PorousParams(architecture="bcc", strut_diameter=0.7, cell_grading=GRADE, boundary="open")
    res = make_porous(solid, p, bone=bone)
    rep = check_mesh(levelset_to_mesh(res.levelset))
    assert rep.printable and rep.shells == 1, rep.to_dict()


def test_porosity_target_with_graded_cells(solid, bone):
    p = PorousParams(architecture="gyroid", porosity=0.3, cell_grading=GRADE)
    res = make_porous(solid, p, bone=bone)
    assert abs(res.porosity - 0.3) <= 0.01
    assert res.solved["thickness"] == res.size_mm


def test_graded_pore_cells_per_zone(solid, bone):
    res = make_porous(
        solid, PorousParams(architecture="bcc", strut_diameter=0.7, cell_grading=GRADE), bone=bone
    )
    cells = res.cells
    assert cells.levels == zones_for(3.0, 7.0, 24.0).levels
    stats = pm.pore_sizes(solid, res.levelset, cells)
    assert len(stats.effective_diameter_mm) > 20
    # the pickled result (the stage cache) keeps its cells
    import pickle

    back = pickle.loads(pickle.dumps(res.cells))
    q = np.array([[-14.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    assert np.array_equal(back(q), cells(q))


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ({"architecture": "bcc", "strut_diameter": 1.0, "cell_size": 4.0}, "give no cell_size"),
        ({"architecture": "voronoi", "strut_diameter": 1.0, "n_random": 300}, "give no n_random"),
        (
            {"architecture": "gyroid", "thickness": 1.0, "pore_diameter": 3.0},
            "give no cell_grading",
        ),
    ],
)
def test_cell_grading_conflicts_refused(extra, match):
    with pytest.raises(ValidationError, match=match):
        PorousParams(**extra, cell_grading=GRADE)


def test_cell_grading_needs_the_bone(solid):
    with pytest.raises(ParameterError, match="needs the bone") as exc:
        make_porous(solid, PorousParams(architecture="bcc", strut_diameter=1.0, cell_grading=GRADE))
    assert exc.value.key == "cell_grading"
