"""Pore sizes, interconnectivity and porosity on cases with known answers."""

import numpy as np
import pytest

from bonescaffold.evaluate import pores
from bonescaffold.kernel import composite, fields
from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
from bonescaffold.porous.common import porosity
from bonescaffold.porous.tpms import CHANNEL_RADIUS, tpms_sheet, tpms_value


def _sc_segments(a: float, n: int) -> np.ndarray:
    segs = []
    for i in range(n + 1):
        for j in range(n + 1):
            for k in range(n):
                segs += [
                    [[i * a, j * a, k * a], [i * a, j * a, (k + 1) * a]],
                    [[i * a, k * a, j * a], [i * a, (k + 1) * a, j * a]],
                    [[k * a, i * a, j * a], [(k + 1) * a, i * a, j * a]],
                ]
    return np.asarray(segs, dtype=float)


@pytest.fixture(scope="module")
def sc_box():
    """Simple cubic lattice, cell a = 4 mm, strut d = 1 mm, filling a 3x3x3-cell box."""
    a, d, h, n = 4.0, 1.0, 0.1, 3
    # box faces half a voxel off the lattice, so no sample sits exactly on them
    box = fields.box([0.05 - 0.1, 0.05 - 0.1, 0.05 - 0.1], [n * a - 0.05 + 0.1] * 3, h)
    lattice = composite.intersection(fields.capsules(_sc_segments(a, n), d / 2, like=box), box)
    return box, lattice, a, d


def test_simple_cubic_equal_volume_diameter(sc_box):
    box, lattice, a, d = sc_box
    st = pores.pore_sizes(box, lattice, pores.cells_lattice(a))
    cells = st.effective_diameter_mm > 3.0  # the 27 cells; the rest are slivers past the box faces
    assert cells.sum() == 27
    fields_ = (st.effective_diameter_mm, st.inscribed_diameter_mm, st.volume_mm3)
    st = pores.PoreStats(*(v[cells] for v in fields_))
    r = d / 2
    # per cell: the cube minus 12 quarter-struts, overlaps at the 8 corners (Steinmetz solids)
    pore = a**3 - (3 * np.pi * r * r * a - 8 * np.sqrt(2) * r**3)
    expected = (6 * pore / np.pi) ** (1 / 3)
    centre = np.argmax(st.inscribed_diameter_mm)  # the central cell is bounded by struts only
    assert st.effective_diameter_mm[centre] == pytest.approx(expected, rel=0.01)
    assert np.median(st.effective_diameter_mm) == pytest.approx(expected, rel=0.02)
    # largest inscribed sphere of the central cell: centre to strut axis a/√2, minus r
    assert st.inscribed_diameter_mm[centre] == pytest.approx(2 * (a / np.sqrt(2) - r), abs=0.2)


def test_lattice_is_fully_interconnected(sc_box):
    box, lattice, _, _ = sc_box
    share, closed_volume, closed = pores.interconnectivity(box, lattice)
    assert share == 1.0 and closed == 0 and closed_volume == 0.0


def test_sealed_void_is_a_closed_pore():
    h = 0.2
    outer = fields.box([-6, -6, -6], [6, 6, 6], h)
    porous = composite.difference(
        composite.difference(outer, fields.sphere([0, 0, 0], 2.0, like=outer)),  # sealed
        fields.cylinder([3.5, 3.5, -7], [3.5, 3.5, 7], 1.0, like=outer),  # open channel
    )
    share, closed_volume, closed = pores.interconnectivity(outer, porous)
    assert closed == 1
    assert closed_volume == pytest.approx(4 / 3 * np.pi * 8, rel=0.05)
    assert share == pytest.approx(1 - closed_volume / (closed_volume + np.pi * 12), rel=0.05)


@pytest.fixture(scope="module")
def gyroid_box():
    h, cell, t = 0.2, 8.0, 1.0
    solid = fields.box([-8.1, -8.1, -8.1], [8.1, 8.1, 8.1], h)
    return solid, tpms_sheet(solid, "gyroid", cell, t, rim=False), cell, t


def test_gyroid_channel_inscribed_sphere(gyroid_box):
    solid, sheet, cell, t = gyroid_box
    k = 2 * np.pi / cell

    def side(q):
        return tpms_value("gyroid", k * q[:, 0], k * q[:, 1], k * q[:, 2])

    st = pores.pore_sizes(solid, sheet, pores.cells_tpms(cell, side))
    # direct: the largest ball in the channel space, from a distance transform of the pores
    from scipy import ndimage

    space = pores.pore_space(solid, sheet)
    direct = 2 * ndimage.distance_transform_edt(space).max() * solid.voxel
    assert st.inscribed_diameter_mm.max() == pytest.approx(direct, abs=1e-9)
    # and the channel's own geometry: the gyroid's channel radius minus half a wall
    expected = 2 * (CHANNEL_RADIUS["gyroid"][0] * cell - t / 2)
    assert direct == pytest.approx(expected, abs=2 * solid.voxel)


def test_tpms_is_fully_interconnected(gyroid_box):
    solid, sheet, _, _ = gyroid_box
    share, _, closed = pores.interconnectivity(solid, sheet)
    assert share > 0.999 and closed == 0


def test_porosity_fields_and_meshes_agree(gyroid_box):
    solid, sheet, _, _ = gyroid_box
    from_fields = porosity(solid, sheet)
    vs, vp = levelset_to_mesh(solid).volume, levelset_to_mesh(sheet).volume
    assert abs(from_fields - (vs - vp) / vs) < 0.005


# the direct implementations the Numba kernels replace, kept as references ------------------------
def _masks_reference(solid, porous, flange_region=None):
    from bonescaffold.kernel.levelset import resize

    s = solid.values < 0
    p = resize(porous, solid.offset, solid.shape).values < 0
    if flange_region is not None:
        s = s & ~(resize(flange_region, solid.offset, solid.shape).values < 0)
    return s, p


def _pore_sizes_reference(solid, porous, cell_of, flange_region=None, min_volume_voxels=8):
    """Each cell's pore samples labelled on their own with scipy, one cell after another."""
    from scipy import ndimage

    s, p = _masks_reference(solid, porous, flange_region)
    space = s & ~p
    ijk = np.argwhere(space)
    cells = np.asarray(cell_of((ijk + solid.offset) * solid.voxel), dtype=np.int64)
    _, cid = np.unique(cells, return_inverse=True)
    labels = np.zeros(space.shape, dtype=np.int64)
    next_label = 0
    order = np.argsort(cid, kind="stable")
    for group in np.split(order, np.flatnonzero(np.diff(cid[order])) + 1):
        pts = ijk[group]
        lo = pts.min(axis=0)
        sub = np.zeros(tuple(pts.max(axis=0) - lo + 1), dtype=bool)
        sub[tuple((pts - lo).T)] = True
        lab, n = ndimage.label(sub)
        vals = lab[tuple((pts - lo).T)]
        labels[tuple(pts.T)] = np.where(vals > 0, vals + next_label, 0)
        next_label += n
    counts = np.bincount(labels[space], minlength=next_label + 1)
    h = solid.voxel
    edt = ndimage.distance_transform_edt(space) * h
    radius = ndimage.maximum(edt, labels, index=np.arange(1, next_label + 1))
    keep = counts[1:] >= min_volume_voxels
    vol = counts[1:][keep] * h**3
    return (6.0 * vol / np.pi) ** (1.0 / 3.0), 2.0 * np.asarray(radius)[keep], vol


def _interconnectivity_reference(solid, porous, flange_region=None):
    from scipy import ndimage

    s, p = _masks_reference(solid, porous, flange_region)
    space = s & ~p
    total = int(space.sum())
    labels, _ = ndimage.label(~p)
    outside = labels[~(solid.values < 0) & ~p]
    outside_ids = np.unique(outside[outside > 0])
    connected = int((np.isin(labels, outside_ids) & space).sum())
    closed = np.setdiff1d(np.unique(labels[space]), outside_ids)
    return connected / total, (total - connected) * solid.voxel**3, int((closed > 0).sum())


@pytest.fixture(scope="module")
def random_foam():
    """A box with 70 random bubbles carved out of it: pores of many shapes, clusters and
    sealed ones, cut by the box faces, with a flange region over one corner."""
    h = 0.2
    solid = fields.box([-3.05, -2.45, -2.05], [3.05, 2.45, 2.05], h)
    rng = np.random.default_rng(1)
    centres = rng.uniform([-3.3, -2.7, -2.3], [3.3, 2.7, 2.3], size=(70, 3))
    radii = rng.uniform(0.3, 0.8, 70)

    def material(x, y, z):
        d = np.full(np.broadcast(x, y, z).shape, np.inf)
        for c, r in zip(centres, radii, strict=True):
            d = np.minimum(d, np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - r)
        return -d

    carved = fields.sample_function(material, solid.offset, solid.shape, h, solid.band)
    porous = composite.intersection(solid, carved)
    flange = fields.sphere([3.0, 2.4, 2.0], 1.5, like=solid)
    seeds = rng.uniform(-3, 3, size=(40, 3))
    return solid, porous, flange, pores.cells_voronoi(seeds)


@pytest.mark.parametrize("with_flange", [False, True])
def test_pore_labelling_equals_the_per_cell_reference(random_foam, with_flange):
    solid, porous, flange, cell_of = random_foam
    region = flange if with_flange else None
    st = pores.pore_sizes(solid, porous, cell_of, region, min_volume_voxels=3)
    eff, ins, vol = _pore_sizes_reference(solid, porous, cell_of, region, 3)
    assert len(vol) > 60  # a real test: many pores, cut into many pieces
    np.testing.assert_array_equal(st.volume_mm3, vol)
    np.testing.assert_array_equal(st.effective_diameter_mm, eff)
    np.testing.assert_array_equal(st.inscribed_diameter_mm, ins)
    # and on the lattice cells
    st = pores.pore_sizes(solid, porous, pores.cells_lattice(1.3), region)
    eff, ins, vol = _pore_sizes_reference(solid, porous, pores.cells_lattice(1.3), region)
    np.testing.assert_array_equal(st.volume_mm3, vol)
    np.testing.assert_array_equal(st.inscribed_diameter_mm, ins)


@pytest.mark.parametrize("with_flange", [False, True])
def test_interconnectivity_equals_the_reference(random_foam, with_flange):
    solid, porous, flange, _ = random_foam
    region = flange if with_flange else None
    got = pores.interconnectivity(solid, porous, region)
    want = _interconnectivity_reference(solid, porous, region)
    assert want[2] > 3 and 0.5 < want[0] < 1.0  # some pores open, several sealed
    assert got == want


def test_pore_space_on_the_solid_box(random_foam):
    solid, porous, flange, _ = random_foam
    s, p = _masks_reference(solid, porous, flange)
    np.testing.assert_array_equal(pores.pore_space(solid, porous, flange), s & ~p)


def test_squared_edt_is_exact():
    from scipy import ndimage

    rng = np.random.default_rng(2)
    for shape in [(9, 14, 11), (30, 7, 25), (3, 3, 3)]:
        mask = ndimage.binary_opening(rng.random(shape) < 0.7) if min(shape) > 3 else None
        if mask is None:
            mask = np.zeros(shape, dtype=bool)
            mask[1, 1, 1] = True
        mask[[0, -1]] = mask[:, [0, -1]] = mask[:, :, [0, -1]] = False
        ref = ndimage.distance_transform_edt(mask) ** 2
        np.testing.assert_allclose(pores.squared_edt(mask), ref, rtol=0, atol=1e-6)


def test_sealed_voids_and_an_open_one_next_to_a_flange():
    h = 0.2
    outer = fields.box([-6, -6, -6], [6, 6, 6], h)
    voids = [fields.sphere(c, 1.2, like=outer) for c in ([-3, -3, -3], [3, -3, 0], [0, 3, 3])]
    porous = outer
    for v in voids:
        porous = composite.difference(porous, v)
    channel = fields.cylinder([0, 3, 3], [0, 3, 7], 0.6, like=outer)  # opens the third void
    porous = composite.difference(porous, channel)
    share, closed_volume, closed = pores.interconnectivity(outer, porous)
    assert closed == 2
    assert closed_volume == pytest.approx(2 * 4 / 3 * np.pi * 1.2**3, rel=0.05)
    # a flange region over one sealed void: its samples are no pores any more
    flange = fields.sphere([-3, -3, -3], 2.0, like=outer)
    assert pores.interconnectivity(outer, porous, flange)[2] == 1


# local thickness --------------------------------------------------------------------------------
def _slab(normal, t: float, h: float):
    """A wall of thickness t through the origin (any orientation), cut to a 7 mm ball."""
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    ball = fields.sphere([0, 0, 0], 3.5, h)

    def f(x, y, z):
        wall = np.abs(n[0] * x + n[1] * y + n[2] * z) - t / 2
        return np.maximum(wall, np.sqrt(x * x + y * y + z * z) - 3.5)

    return fields.sample_function(f, ball.offset, ball.shape, h, ball.band)


@pytest.mark.parametrize("h", [0.2, 0.1])
@pytest.mark.parametrize("t", [0.6, 1.0, 1.5])
def test_local_thickness_of_walls_and_struts(h, t):
    """Tilted walls and struts (capsules) of known thickness at two voxel sizes: the low
    percentile and the median within a quarter voxel (the old skeleton's values were off by up
    to 1.5 voxels, quantised to the lattice)."""
    rng = np.random.default_rng(int(100 * t + 1000 * h))
    for _ in range(2):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        off = rng.uniform(-0.5, 0.5, 3) * h
        strut = fields.capsule(-2.5 * u + off, 2.5 * u + off, t / 2, voxel=h)
        for ls in (_slab(u, t, h), strut):
            low, med = pores.local_thickness_mm(ls)
            assert abs(med - t) < 0.25 * h, (med, t)
            assert abs(low - t) < 0.25 * h, (low, t)


def test_local_thickness_ignores_convex_edges_and_finds_the_thin_part():
    """The medial branches into a box's 90-degree edges measure how close an edge is, not the
    wall: a cube has one thickness, its side; a plate stepped from 0.6 to 1.4 mm has both."""
    for h in (0.2, 0.1):
        cube = fields.box([-1.5, -1.5, -1.5], [1.5, 1.5, 1.5], h)
        assert pores.local_thickness_mm(cube) == pytest.approx((3.0, 3.0), abs=0.25 * h)
        thin = fields.box([-3, -3, -0.3], [0, 3, 0.3], h)
        thick = fields.box([0, -3, -0.7], [3, 3, 0.7], h)
        t = pores.medial_thickness_mm(composite.union(thin, thick))
        assert np.percentile(t, 1) == pytest.approx(0.6, abs=0.25 * h)
        assert np.percentile(t, 99) == pytest.approx(1.4, abs=0.25 * h)
        assert 0.3 < np.mean(t < 1.0) < 0.7


def test_local_thickness_of_a_gyroid_sheet(gyroid_box):
    solid, sheet, _, t = gyroid_box
    low, med = pores.local_thickness_mm(sheet)
    assert med == pytest.approx(t, abs=0.25 * solid.voxel)
    # the box faces cut the sheet at glancing angles into thin wedges: those are the low tail
    assert 0 < low < t


def test_local_thickness_of_nothing():
    empty = fields.box([0, 0, 0], [1, 1, 1], 0.2).with_values(np.full((9, 9, 9), 0.6))
    assert pores.local_thickness_mm(empty) == (0.0, 0.0)
    assert len(pores.pore_sizes(empty, empty, pores.cells_lattice(1.0)).volume_mm3) == 0
    assert pores.interconnectivity(empty, empty) == (1.0, 0.0, 0)


def test_thickness_inside_the_scaffold_leaves_out_the_cut_wedges():
    """A 1 mm wall cut by the scaffold's surface at a glancing angle (10°) has thin wedges at
    the cut; counted only deeper than one thickness inside the scaffold, it measures 1 mm."""
    h = 0.1
    block = fields.box((-12.0, -3.0, -4.0), (6.0, 3.0, 4.0), h)
    wall = fields.box((-14.0, -5.0, -0.5), (8.0, 5.0, 0.5), h, like=block)
    a = np.deg2rad(10.0)
    # the scaffold's surface: the plane z = (x - 4) tan a, crossing the wall around x = 4
    scaffold = composite.intersection(
        block, fields.halfspace((4.0, 0.0, 0.0), (np.tan(a), 0.0, -1.0), like=block)
    )
    cut = composite.intersection(wall, scaffold)
    low_all, med = pores.local_thickness_mm(cut)
    low_in, _ = pores.local_thickness_mm(cut, within=scaffold, depth_mm=med)
    assert abs(med - 1.0) <= 0.5 * h
    assert low_all < 0.8  # the wedges
    assert abs(low_in - 1.0) <= 0.5 * h
