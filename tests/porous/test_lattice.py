"""Periodic strut lattices (porous/lattice.py): unit cells, tiling, confinement, one shell,
strut diameter, grading, porosity, boundary closure."""

import itertools

import numpy as np
import pytest
from conftest import blob_solid, flange_region
from scipy import ndimage
from skimage.morphology import skeletonize

from bonescaffold.design.frame import Frame
from bonescaffold.errors import ParameterError
from bonescaffold.kernel.levelset import LevelSet, resize
from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
from bonescaffold.mesh.check import check_mesh
from bonescaffold.porous.common import (
    LatticeFrame,
    keep_largest_component,
    porosity,
    solve_for_porosity,
)
from bonescaffold.porous.lattice import UNIT_CELLS, strut_lattice, unit_cell_segments

SEGMENTS = {
    "simple-cubic": 12,
    "bcc": 8,
    "fcc": 24,
    "octet": 36,
    "diamond": 16,
    "tetrahedral": 19,
    "kelvin": 36,
}
#: struts at every node of the infinite lattice
COORDINATION = {
    "simple-cubic": {6},
    "bcc": {8},
    "fcc": {4, 12},
    "octet": {12},
    "diamond": {4},
    "tetrahedral": {14},
    "kelvin": {4},
}
#: struts of a 3x3x3 block, shared ones counted once (e.g. simple cubic: 3 x 4 x 4 per axis)
TILED_3X3X3 = {
    "simple-cubic": 144,
    "bcc": 216,
    "fcc": 432,
    "octet": 756,
    "diamond": 432,
    "tetrahedral": 279,
    "kelvin": 756,
}
#: the paper's periodic scaffolds (Table 2): cell, cell size (mm), strut (mm), porosity
TABLE2 = {"SC": ("simple-cubic", 6.0, 1.2, 0.8462), "BCC": ("bcc", 8.0, 1.2, 0.833)}


# ------------------------------------------------------------------------------ helpers
@pytest.fixture(scope="module")
def blob_05():
    return blob_solid(0.5)


@pytest.fixture(scope="module")
def deep_02(blob_02):
    """Samples of the 0.2 mm blob at least 2.5 mm inside (away from the boundary closure)."""
    return deep_inside(blob_02, 2.5)


def _fib_directions(n: int) -> np.ndarray:
    """n roughly even unit directions on the upper hemisphere (a chord needs one per line)."""
    i = np.arange(n) + 0.5
    z = i / n
    phi = np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def local_thickness(
    ls: LevelSet, where: np.ndarray, n_points: int = 400, n_dirs: int = 80, reach: float = 4.0
) -> tuple[np.ndarray, np.ndarray]:
    """Strut diameter (mm) at medial-axis samples: the shortest chord through the point.

    Skeleton samples of the inside mask (restricted to ``where``) are the medial axis; through a
    point on a strut's axis the shortest chord is the diameter (perpendicular to the axis),
    found over ``n_dirs`` directions with sub-voxel zero crossings of the field (trilinear).
    Returns (diameters, world points).
    """
    h = ls.voxel
    pts = np.argwhere(skeletonize(ls.values < 0) & where).astype(np.float64)
    if len(pts) > n_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), n_points, replace=False)]
    steps = np.arange(0.0, reach / h, 0.25)
    rows = np.arange(len(pts))
    best = np.full(len(pts), np.inf)
    for d in _fib_directions(n_dirs):
        chord = np.zeros(len(pts))
        for sign in (1.0, -1.0):
            q = pts[:, None, :] + sign * steps[None, :, None] * d
            f = ndimage.map_coordinates(ls.values, q.reshape(-1, 3).T, order=1, mode="nearest")
            f = f.reshape(len(pts), len(steps))
            out = f >= 0
            i1 = np.maximum(np.argmax(out, axis=1), 1)
            f0, f1 = f[rows, i1 - 1], f[rows, i1]
            with np.errstate(divide="ignore", invalid="ignore"):
                run = (i1 - 1) + np.where(f0 < f1, f0 / (f0 - f1), 0.0)
            chord += np.where(out.any(axis=1), run * 0.25 * h, np.inf)
        best = np.minimum(best, chord)
    return best, (pts + ls.offset) * h


def deep_inside(solid: LevelSet, depth: float) -> np.ndarray:
    """Samples at least ``depth`` mm inside the solid (distance transform of the mask)."""
    return ndimage.distance_transform_edt(solid.values < 0) * solid.voxel >= depth


def assert_one_printable_shell(ls: LevelSet, region: LevelSet | None, check_si: bool = True):
    """keep_largest_component drops < 0.5 % of the volume outside the flange region, and the
    mesh of the rest is printable with exactly one shell."""
    kept, _ = keep_largest_component(ls)
    before, after = ls.values < 0, kept.values < 0
    if region is not None:
        free = ~(resize(region, ls.offset, ls.shape).values < 0)
        before, after = before & free, after & free
    dropped = 1.0 - np.count_nonzero(after) / np.count_nonzero(before)
    assert dropped < 0.005, f"keep_largest_component dropped {100 * dropped:.2f} %"
    report = check_mesh(levelset_to_mesh(kept), self_intersections=check_si)
    assert report.closed and report.printable, report.to_dict()
    assert report.shells == 1, report.shells
    return kept


def assert_confined(ls: LevelSet, solid: LevelSet):
    """Every inside sample of the pattern is inside the solid grown by one voxel."""
    pts = (np.argwhere(ls.values < 0) + ls.offset) * ls.voxel
    assert len(pts) > 0
    assert solid.sample(pts).max() <= solid.voxel


# ------------------------------------------------------------------------------ unit cells
@pytest.mark.parametrize("cell", UNIT_CELLS)
def test_unit_cell_segments(cell):
    seg = unit_cell_segments(cell)
    assert seg.shape == (SEGMENTS[cell], 2, 3)
    assert seg.min() >= 0.0 and seg.max() <= 1.0
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    assert length.min() > 0.3
    keys = {tuple(sorted(map(tuple, np.round(s, 6)))) for s in seg}
    assert len(keys) == len(seg), "duplicate struts in the unit cell"


@pytest.mark.parametrize("cell", UNIT_CELLS)
def test_tiled_cells_connect_without_dangling_ends(cell):
    """Tiled 3x3x3 (shared struts once, by rounded end points): one connected network, and
    every node inside the block has the lattice's full coordination (>= 2: no loose end)."""
    unit = unit_cell_segments(cell)
    segs = set()
    for c in itertools.product(range(3), repeat=3):
        for s in unit + np.asarray(c, dtype=float):
            segs.add(tuple(sorted(map(tuple, np.round(s, 6)))))
    segs = np.array(sorted(segs))
    nodes, inv = np.unique(segs.reshape(-1, 3), axis=0, return_inverse=True)
    pairs = inv.reshape(-1, 2)
    assert len(pairs) == TILED_3X3X3[cell]  # struts on shared faces and edges kept once
    interior = np.all((nodes > 0) & (nodes < 3), axis=1)
    degree = np.bincount(pairs.ravel(), minlength=len(nodes))
    assert set(degree[interior].tolist()) == COORDINATION[cell]
    # connectivity (union-find on the node graph)
    parent = np.arange(len(nodes))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in pairs:
        parent[find(a)] = find(b)
    assert len({find(x) for x in pairs.ravel()}) == 1


# ------------------------------------------------------------------------------ validation
def test_parameters_are_validated(blob_04):
    with pytest.raises(ParameterError, match="valid cells: simple-cubic, bcc"):
        strut_lattice(blob_04, "cubic", 6.0, 1.2)
    with pytest.raises(ParameterError, match="cell_size"):
        strut_lattice(blob_04, "bcc", 0.0, 1.2)
    with pytest.raises(ParameterError, match="below 4 voxels.*at most 0.3 mm"):
        strut_lattice(blob_04, "bcc", 1.2, 0.5)
    with pytest.raises(ParameterError, match="positive"):
        strut_lattice(blob_04, "bcc", 6.0, -1.0)
    with pytest.raises(ParameterError, match="below half the cell size"):
        strut_lattice(blob_04, "bcc", 6.0, 3.0)
    with pytest.raises(ParameterError, match="fewer than 2 voxels.*at most 0.3 mm"):
        strut_lattice(blob_04, "bcc", 6.0, 0.6)
    with pytest.raises(ParameterError, match="below half the cell size"):
        strut_lattice(blob_04, "bcc", 6.0, lambda x, y, z: 1.0 + 0.2 * (x + 15))
    with pytest.raises(ParameterError, match="fewer than 2 voxels"):
        strut_lattice(blob_04, "bcc", 6.0, lambda x, y, z: np.full_like(x, 0.5))
    with pytest.raises(ParameterError, match="number of mm or a function"):
        strut_lattice(blob_04, "bcc", 6.0, "thick")
    with pytest.raises(ParameterError, match="orthonormal"):
        strut_lattice(blob_04, "bcc", 6.0, 1.2, LatticeFrame(np.zeros(3), 2 * np.eye(3)))


# ------------------------------------------------------------------------------ on the blob
@pytest.mark.parametrize("cell", UNIT_CELLS)
def test_every_cell_fills_the_blob_as_one_printable_shell(blob_05, cell):
    solid = blob_05
    region = flange_region(solid)
    ls = strut_lattice(solid, cell, 8.0, 1.2)
    assert_confined(ls, solid)
    assert_one_printable_shell(ls, region)
    p = porosity(solid, ls, region)
    assert 0.4 < p < 0.92, p


def test_deterministic_with_a_rotated_frame(blob_04):
    origin = np.array([1.0, 2.0, 3.0])
    frame = LatticeFrame(origin, Frame.from_axis(origin, np.array([0.3, -0.2, 1.0])).matrix)
    a = strut_lattice(blob_04, "kelvin", 7.0, 1.2, frame)
    b = strut_lattice(blob_04, "kelvin", 7.0, 1.2, frame)
    assert np.array_equal(a.values, b.values) and np.array_equal(a.offset, blob_04.offset)
    assert not np.array_equal(a.values, strut_lattice(blob_04, "kelvin", 7.0, 1.2).values)
    assert_confined(a, blob_04)
    assert_one_printable_shell(a, None, check_si=False)


@pytest.mark.parametrize(("cell", "size"), [("simple-cubic", 6.0), ("bcc", 8.0)])
def test_strut_diameter_is_what_was_asked(blob_02, deep_02, cell, size):
    """1.2 mm struts at voxel 0.2 (6 voxels): the measured diameter is within 10 %."""
    ls = strut_lattice(blob_02, cell, size, 1.2)
    d, _ = local_thickness(ls, deep_02)
    assert len(d) >= 400
    assert abs(np.median(d) - 1.2) < 0.12, np.median(d)


def test_graded_diameter_follows_a_linear_gradient(blob_02, deep_02):
    """d(x) = 1 mm at x = -15 to 2 mm at x = +15, evaluated at the strut midpoints."""

    def grade(x, y, z):
        return 1.0 + (np.asarray(x) + 15.0) / 30.0

    ls = strut_lattice(blob_02, "simple-cubic", 6.0, grade)
    d, pts = local_thickness(ls, deep_02, n_points=800)
    ok = np.isfinite(d)
    d, x = d[ok], pts[ok, 0]
    ratio = d / grade(x, 0, 0)
    assert abs(np.median(ratio) - 1.0) < 0.1, np.median(ratio)
    slope = np.polyfit(x, d, 1)[0]
    assert abs(slope - 1 / 30) < 0.2 / 30, slope
    for lo, hi in [(-12, -6), (6, 12)]:
        sel = (x > lo) & (x < hi)
        assert abs(np.median(d[sel]) / grade(0.5 * (lo + hi), 0, 0) - 1) < 0.1


def test_porosity_falls_as_the_struts_thicken(blob_04):
    region = flange_region(blob_04)
    p = [porosity(blob_04, strut_lattice(blob_04, "bcc", 8.0, d), region) for d in (1.0, 1.6, 2.4)]
    assert 0.3 < p[2] < p[1] < p[0] < 0.95, p


def test_solve_for_a_target_porosity(blob_04):
    region = flange_region(blob_04)
    d, ls, p = solve_for_porosity(
        lambda x: strut_lattice(blob_04, "simple-cubic", 6.0, x),
        blob_04,
        0.80,
        0.8,
        2.8,
        flange_region=region,
    )
    assert abs(p - 0.80) <= 0.01 and 0.8 < d < 2.8
    assert abs(porosity(blob_04, ls, region) - p) < 1e-12


def test_boundary_is_closed_along_the_surface(blob_04):
    """Within one strut diameter of the surface the closed lattice is one connected net; the
    merely trimmed lattice falls apart there into the cut strut ends."""
    solid = blob_04
    near = (solid.values < 0) & ~deep_inside(solid, 1.2)

    def pieces(ls):
        labels, n = ndimage.label((ls.values < 0) & near)
        sizes = np.bincount(labels.ravel())[1:]
        return n, sizes.max() / sizes.sum()

    n_closed, share_closed = pieces(strut_lattice(solid, "simple-cubic", 6.0, 1.2))
    n_open, share_open = pieces(
        strut_lattice(solid, "simple-cubic", 6.0, 1.2, close_boundary=False)
    )
    assert share_closed > 0.97 and n_closed <= 5, (n_closed, share_closed)
    assert n_open > 20 and share_open < 0.5, (n_open, share_open)


# ------------------------------------------------------------------------------ the paper's
@pytest.mark.parametrize("name", sorted(TABLE2))
def test_paper_configurations_on_the_phantom(phantom_solid, name):
    """SC 6 mm / BCC 8 mm cells with 1.2 mm struts on the phantom's solid scaffold (0.5 mm).
    The phantom is not the paper's femur, so only a plausible range is asserted; the printed
    line compares with Table 2."""
    solid, region = phantom_solid
    cell, size, strut, paper = TABLE2[name]
    ls = strut_lattice(solid, cell, size, strut)
    assert_confined(ls, solid)
    kept = assert_one_printable_shell(ls, region)
    p = porosity(solid, kept, region)
    print(
        f"\n{name} {size:g} mm cells, {strut} mm struts: porosity {100 * p:.1f} % "
        f"(paper, Table 2: {100 * paper:.1f} %)"
    )
    assert 0.65 < p < 0.92
