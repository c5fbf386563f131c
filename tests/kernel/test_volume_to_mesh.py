"""Level set -> mesh: closed, oriented, 2-manifold, no degenerate / duplicate / intersecting faces,
minimum edge length, accuracy, adaptivity, determinism, errors."""

from __future__ import annotations

import numpy as np
import pytest

from bonescaffold.errors import ParameterError
from bonescaffold.kernel import decimate as dec
from bonescaffold.kernel import volume_to_mesh as v2m
from bonescaffold.kernel.levelset import LevelSet
from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
from bonescaffold.mesh.check import brute_force_pairs, check_mesh, weld_vertices
from bonescaffold.mesh.core import Mesh

MIN_EDGE = 1e-3
RNG = np.random.default_rng(20240611)


# ---------------------------------------------------------------------------------------------
# analytic level sets
# ---------------------------------------------------------------------------------------------


def _grid(lo_mm, hi_mm, voxel, band):
    lo = np.floor((np.asarray(lo_mm, float) - band) / voxel).astype(np.int64) - 2
    hi = np.ceil((np.asarray(hi_mm, float) + band) / voxel).astype(np.int64) + 2
    axes = [(lo[a] + np.arange(hi[a] - lo[a] + 1)) * voxel for a in range(3)]
    return lo, np.meshgrid(*axes, indexing="ij")


def _levelset(dist, lo, voxel, band) -> LevelSet:
    return LevelSet(np.clip(dist, -band, band).astype(np.float32), lo, voxel, band)


def sphere(radius, voxel, centre=(0.0, 0.0, 0.0), band_vox=3.0) -> LevelSet:
    band = band_vox * voxel
    c = np.asarray(centre, float)
    lo, (x, y, z) = _grid(c - radius, c + radius, voxel, band)
    d = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - radius
    return _levelset(d, lo, voxel, band)


def box(half, voxel, centre=(0.0, 0.0, 0.0)) -> LevelSet:
    band = 3 * voxel
    c, half = np.asarray(centre, float), np.asarray(half, float)
    lo, (x, y, z) = _grid(c - half, c + half, voxel, band)
    q = np.stack(
        [np.abs(x - c[0]) - half[0], np.abs(y - c[1]) - half[1], np.abs(z - c[2]) - half[2]]
    )
    d = np.linalg.norm(np.maximum(q, 0), axis=0) + np.minimum(q.max(axis=0), 0)
    return _levelset(d, lo, voxel, band)


def torus(major, minor, voxel, centre=(0.0, 0.0, 0.0)) -> LevelSet:
    band = 3 * voxel
    c = np.asarray(centre, float)
    ext = np.array([major + minor, major + minor, minor])
    lo, (x, y, z) = _grid(c - ext, c + ext, voxel, band)
    d = np.hypot(np.hypot(x - c[0], y - c[1]) - major, z - c[2]) - minor
    return _levelset(d, lo, voxel, band)


def two_spheres(radius, gap_centres, voxel, shift=(0.0, 0.0, 0.0)) -> LevelSet:
    band = 3 * voxel
    s = np.asarray(shift, float)
    a, b = s - [gap_centres / 2, 0, 0], s + [gap_centres / 2, 0, 0]
    lo, (x, y, z) = _grid(a - radius, b + radius, voxel, band)
    da = np.sqrt((x - a[0]) ** 2 + (y - a[1]) ** 2 + (z - a[2]) ** 2) - radius
    db = np.sqrt((x - b[0]) ** 2 + (y - b[1]) ** 2 + (z - b[2]) ** 2) - radius
    return _levelset(np.minimum(da, db), lo, voxel, band)


def two_spheres_volume(radius, d):
    """Union of two balls of one radius with centres d apart."""
    lens = np.pi * (4 * radius + d) * (2 * radius - d) ** 2 / 12 if d < 2 * radius else 0.0
    return 2 * 4 / 3 * np.pi * radius**3 - lens


# ---------------------------------------------------------------------------------------------
# topology checks (independent of bonescaffold.mesh.check)
# ---------------------------------------------------------------------------------------------


def assert_closed_oriented(faces: np.ndarray) -> None:
    """Every undirected edge has exactly two faces, which traverse it in opposite directions."""
    he = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = int(faces.max()) + 1
    key = he[:, 0] * n + he[:, 1]
    assert len(np.unique(key)) == len(key), "a directed edge is used twice (misoriented)"
    rev = he[:, 1] * n + he[:, 0]
    assert np.isin(rev, key).all(), "an edge has a single face (hole) or wrong orientation"


def assert_vertex_manifold(faces: np.ndarray, n_vertices: int) -> None:
    """The faces around every vertex form one closed fan."""
    corner = faces.ravel()
    nxt = np.roll(faces, -1, axis=1).ravel()
    prv = np.roll(faces, 1, axis=1).ravel()
    # per vertex, map "next" -> "prev" of each incident face; follow it once around
    order = np.argsort(corner, kind="stable")
    start = np.searchsorted(corner[order], np.arange(n_vertices + 1))
    assert (np.diff(start) >= 3).all(), "a vertex with fewer than three faces"
    for v in range(n_vertices):
        rows = order[start[v] : start[v + 1]]
        step = dict(zip(nxt[rows].tolist(), prv[rows].tolist(), strict=True))
        assert len(step) == len(rows), f"vertex {v}: a neighbour twice"
        x0 = next(iter(step))
        x, k = step[x0], 1
        while x != x0:
            x, k = step[x], k + 1
            assert k <= len(rows)
        assert k == len(rows), f"vertex {v}: faces form {len(rows)} corners but one fan of {k}"


def assert_valid(m: Mesh, min_edge: float = MIN_EDGE, check_intersections: bool = True) -> None:
    f = m.faces
    assert m.n_faces > 0 and f.min() >= 0 and f.max() < m.n_vertices
    assert np.isfinite(m.vertices).all()
    assert len(np.unique(f)) == m.n_vertices, "unreferenced vertices"
    assert (f[:, 0] != f[:, 1]).all() and (f[:, 1] != f[:, 2]).all() and (f[:, 0] != f[:, 2]).all()
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f), "duplicate faces"
    assert_closed_oriented(f)
    assert_vertex_manifold(f, m.n_vertices)
    assert m.edge_lengths.min() >= min_edge, m.edge_lengths.min()
    assert m.face_areas.min() > 0.0
    assert m.volume > 0.0, "inside out"
    if check_intersections:
        assert dec.self_intersections(m.vertices, m.faces)[0] == 0
        report = check_mesh(m, min_edge_tol=min_edge)
        assert report.printable, report.to_dict()


def euler(m: Mesh) -> int:
    return m.n_vertices - len(m.edges) // 2 + m.n_faces


# ---------------------------------------------------------------------------------------------
# marching cubes, adaptivity 0
# ---------------------------------------------------------------------------------------------


def test_local_tilings_are_consistent():
    """Every cube configuration (random magnitudes, exact ties): the cell's triangles have the
    crossing segments its faces decide as boundary, pair every other edge with opposite
    orientation, form one fan per vertex and never lie in a cube face."""
    L = v2m._luts()
    corners, ecorn = v2m._CORNERS, v2m._EDGE_CORNERS
    faces_of_edge = [
        {(ax, corners[a][ax]) for ax in range(3) if corners[a][ax] == corners[b][ax]}
        for a, b in ecorn
    ]
    # cube faces as corner cycles, in Lewiner numbering (x = array axis 2, ...)
    cube_faces = [
        (0, 4, 5, 1),
        (1, 5, 6, 2),
        (2, 6, 7, 3),
        (3, 7, 4, 0),
        (0, 3, 2, 1),
        (4, 7, 6, 5),
    ]
    edge_id = {frozenset(map(int, e)): n for n, e in enumerate(ecorn)}
    for index in range(1, 255):
        signs = np.array([(index >> c) & 1 for c in range(8)]) * 2 - 1  # +1 outside
        for trial in range(40):
            mag = RNG.uniform(0.1, 1.0, 8) if trial else np.ones(8)  # trial 0: all ties
            v = (signs * mag).astype(np.float32)
            tid, config, sub = v2m._tiling(v, index, L.cases, L.tests, L.sub13)
            assert tid >= 0
            start, nt = v2m._tiling_start(tid, config, sub, L.tiling)
            tris = L.tri[start : start + 3 * nt].reshape(-1, 3).astype(int)
            # expected boundary: on each face, segments cutting off corners
            expect = set()
            for fc in cube_faces:
                s = [signs[c] for c in fc]
                cross = [
                    edge_id[frozenset((fc[k], fc[(k + 1) % 4]))]
                    for k in range(4)
                    if s[k] != s[(k + 1) % 4]
                ]
                if len(cross) == 2:
                    expect.add(frozenset(cross))
                elif len(cross) == 4:
                    a, b, c, d = (float(v[x]) for x in fc)
                    saddle_pos = (a * c - b * d) * a > 0 or a * c - b * d == 0
                    # the positive corners are joined iff the saddle is positive: cut the others
                    cut_sign = -1 if saddle_pos else 1
                    for k in range(4):
                        if s[k] == cut_sign:
                            e1 = edge_id[frozenset((fc[k - 1], fc[k]))]
                            e2 = edge_id[frozenset((fc[k], fc[(k + 1) % 4]))]
                            expect.add(frozenset((e1, e2)))
            directed = {}
            for t in tris:
                if 12 not in t:
                    assert not (faces_of_edge[t[0]] & faces_of_edge[t[1]] & faces_of_edge[t[2]])
                for k in range(3):
                    e = (t[k], t[(k + 1) % 3])
                    assert e not in directed, (index, v, tris)
                    directed[e] = True
            boundary = {frozenset(e) for e in directed if (e[1], e[0]) not in directed}
            assert boundary == expect, (index, v.tolist(), tris.tolist())
            for x in set(tris.ravel()) - {12}:
                succ = {t[(k + 1) % 3]: t[(k + 2) % 3] for t in tris for k in range(3) if t[k] == x}
                y, n = next(iter(set(succ) - set(succ.values()))), 1
                while y in succ:
                    y, n = succ[y], n + 1
                assert n == len(succ) + 1, f"vertex on edge {x}: more than one fan"


def _random_field(n, kind):
    v = RNG.standard_normal((n, n, n))
    if kind == "round":
        v = np.round(v)  # exact zeros and exact ties everywhere
    elif kind == "tiny":
        v = np.round(v * 2) * 1e-6  # +-tiny and 0 at lattice points
    elif kind == "smooth":
        from scipy.ndimage import gaussian_filter

        v = gaussian_filter(v, 1.5) * 4
    return v.astype(np.float32)


@pytest.mark.parametrize("kind", ["noise", "round", "tiny", "smooth"])
def test_random_fields_are_valid(kind):
    worst = np.inf
    for _ in range(25):
        n = int(RNG.integers(5, 13))
        voxel = float(RNG.uniform(0.01, 0.5))
        ls = LevelSet(_random_field(n, kind), RNG.integers(-20, 20, 3), voxel, 100.0)
        try:
            m = levelset_to_mesh(ls)
        except ParameterError:
            assert ls.is_empty
            continue
        assert_valid(m, check_intersections=n <= 8)
        worst = min(worst, m.edge_lengths.min())
    assert worst >= MIN_EDGE


def test_random_fields_intersection_free_brute_force():
    """Marching cubes output on noise, checked pair by pair (no broad phase)."""
    for _ in range(6):
        ls = LevelSet(_random_field(6, "round"), (0, 0, 0), 0.3, 100.0)
        m = levelset_to_mesh(ls)
        assert len(brute_force_pairs(m.vertices, m.faces)) == 0
        assert dec.self_intersections(m.vertices, m.faces)[0] == 0


@pytest.mark.parametrize("min_edge", [1e-3, 0.02])
def test_min_edge_with_exact_zeros_on_the_lattice(min_edge):
    voxel = 0.1
    cases = [
        sphere(10 * voxel, voxel),  # radius k*h centred on a lattice point: zeros at 6 poles
        sphere(7 * voxel, voxel, centre=(0.3, 0.0, 0.0)),
        box((1.0, 0.6, 0.8), voxel),  # faces exactly on lattice planes
        box((0.5 + 1e-7, 0.5, 0.5 - 1e-7), voxel),  # faces a hair off lattice planes
    ]
    for ls in cases:
        assert (ls.values == 0).any() or (np.abs(ls.values) < 1e-6).any()
        for adaptivity in (0.0, 0.7):
            m = levelset_to_mesh(ls, min_edge=min_edge, adaptivity=adaptivity)
            assert_valid(m, min_edge=min_edge)


def test_min_edge_too_large_for_voxel():
    with pytest.raises(ParameterError):
        levelset_to_mesh(sphere(1.0, 0.1), min_edge=0.08)
    with pytest.raises(ParameterError):
        levelset_to_mesh(sphere(1.0, 0.1), min_edge=0.0)


@pytest.mark.parametrize(
    "make, chi",
    [
        (lambda h, c: sphere(2.0, h, centre=c), 2),
        (lambda h, c: box((1.5, 1.0, 2.0), h, centre=c), 2),
        (lambda h, c: torus(2.0, 0.7, h, centre=c), 0),
        (lambda h, c: two_spheres(1.2, 1.8, h, shift=c), 2),
        (lambda h, c: two_spheres(1.0, 2.6, h, shift=c), 4),
    ],
)
def test_analytic_shapes_all_adaptivities(make, chi):
    for voxel in (0.1, 0.17):
        ls = make(voxel, RNG.uniform(-0.5, 0.5, 3))
        for adaptivity in (0.0, 0.3, 0.7, 1.0):
            m = levelset_to_mesh(ls, adaptivity=adaptivity)
            assert_valid(m)
            assert euler(m) == chi, (adaptivity, euler(m))


@pytest.mark.parametrize("voxel", [2.0 / 25, 2.0 / 40])
def test_sphere_accuracy(voxel):
    radius = 2.0
    centre = RNG.uniform(-1, 1, 3) * voxel
    ls = sphere(radius, voxel, centre=centre)
    exact = 4 / 3 * np.pi * radius**3
    m = levelset_to_mesh(ls)
    assert abs(m.volume / exact - 1) < 0.005
    dist = np.abs(np.linalg.norm(m.vertices - centre, axis=1) - radius)
    assert dist.max() < 0.1 * voxel
    m5 = levelset_to_mesh(ls, adaptivity=0.5)
    assert abs(m5.volume / exact - 1) < 0.01
    assert m5.n_faces < m.n_faces / 5
    dist5 = np.abs(np.linalg.norm(m5.vertices - centre, axis=1) - radius)
    # the guard bounds the trilinear level set, which is within ~h^2/(8R) of the distance
    assert dist5.max() <= dec.tolerance(0.5, voxel, ls.band, 0.0) + 0.02 * voxel


def test_torus_and_union_volumes():
    voxel = 0.06
    m = levelset_to_mesh(torus(2.0, 0.7, voxel))
    assert abs(m.volume / (2 * np.pi**2 * 2.0 * 0.7**2) - 1) < 0.005
    m = levelset_to_mesh(two_spheres(1.2, 1.8, voxel))
    assert abs(m.volume / two_spheres_volume(1.2, 1.8) - 1) < 0.01  # sharp crease: MC cuts it


def test_adaptivity_reduces_flat_shapes_strongly():
    ls = box((3.0, 4.0, 5.0), 0.2, centre=(0.013, -0.021, 0.007))
    m0 = levelset_to_mesh(ls)
    m5 = levelset_to_mesh(ls, adaptivity=0.5)
    assert m5.n_faces * 5 <= m0.n_faces, (m0.n_faces, m5.n_faces)
    assert abs(m5.volume / m0.volume - 1) < 0.01
    assert_valid(m5)
    assert levelset_to_mesh(ls, adaptivity=1.0).n_faces <= m5.n_faces


def test_faces_are_outward():
    m = levelset_to_mesh(sphere(1.0, 0.1, centre=(5.0, -3.0, 2.0)))
    centroids = m.triangles.mean(axis=1) - [5.0, -3.0, 2.0]
    assert (np.einsum("ij,ij->i", m.face_normals, centroids) > 0).all()


def test_iso_value_offsets_the_surface():
    voxel = 0.08
    ls = sphere(2.0, voxel)
    m = levelset_to_mesh(ls, iso=0.1)
    r = np.linalg.norm(m.vertices, axis=1)
    assert abs(r.mean() - 2.1) < 0.02 * voxel + 1e-3
    with pytest.raises(ParameterError):
        levelset_to_mesh(ls, iso=ls.band)


def test_surface_touching_the_box_border():
    """Inside samples on the array border: the box is padded with +band, the mesh is closed."""
    ls = sphere(1.0, 0.1)
    cut = LevelSet(ls.values[8:, :, :-9], ls.offset + [8, 0, 0], ls.voxel, ls.band)
    assert (cut.values[0] < 0).any()
    m = levelset_to_mesh(cut)
    assert_valid(m)
    assert m.bounds[0][0] >= (cut.offset[0] - 1) * cut.voxel


def test_errors():
    ls = sphere(1.0, 0.1)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ParameterError):
            levelset_to_mesh(ls, adaptivity=bad)
    empty = LevelSet.empty((0, 0, 0), (6, 6, 6), 0.1, 0.3)
    with pytest.raises(ParameterError, match="empty"):
        levelset_to_mesh(empty)
    zero = LevelSet(np.zeros((5, 5, 5), np.float32), (0, 0, 0), 0.1, 0.3)  # 0 is outside
    with pytest.raises(ParameterError, match="empty"):
        levelset_to_mesh(zero)


def test_deterministic():
    ls = torus(2.0, 0.6, 0.09, centre=(0.01, 0.02, 0.03))
    for adaptivity in (0.0, 0.6):
        a = levelset_to_mesh(ls, adaptivity=adaptivity)
        b = levelset_to_mesh(ls, adaptivity=adaptivity)
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_independent_of_thread_count():
    import numba

    ls = torus(2.0, 0.6, 0.07, centre=(0.03, 0.01, -0.02))
    n = numba.get_num_threads()
    try:
        out = []
        for threads in (1, n):
            numba.set_num_threads(threads)
            out.append([levelset_to_mesh(ls, adaptivity=a) for a in (0.0, 0.6)])
    finally:
        numba.set_num_threads(n)
    for a, b in zip(*out, strict=True):
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_single_sample_inside():
    v = np.full((5, 5, 5), 0.5, np.float32)
    v[2, 2, 2] = -0.01  # a speck: the clamp still gives edges >= min_edge
    m = levelset_to_mesh(LevelSet(v, (0, 0, 0), 0.1, 0.5))
    assert_valid(m)
    assert m.n_faces == 8


# ---------------------------------------------------------------------------------------------
# decimation guards
# ---------------------------------------------------------------------------------------------


def _wavy_plate(thickness, voxel=0.2):
    band = 3 * voxel
    lo, (x, y, z) = _grid((-4, -4, -1.5), (4, 4, 1.5), voxel, band)
    d = np.abs(z - 0.6 * np.sin(1.3 * x) * np.cos(1.3 * y)) - thickness / 2
    return _levelset(d, lo, voxel, band)


@pytest.mark.parametrize("thickness", [0.25, 0.3])
def test_thin_wall_stays_intersection_free(thickness):
    """Two sheets ~1.5 voxels apart: the lock-and-redo loop must remove every intersection."""
    ls = _wavy_plate(thickness)
    m0 = levelset_to_mesh(ls)
    m = levelset_to_mesh(ls, adaptivity=1.0)
    assert_valid(m)
    assert m.n_faces * 10 < m0.n_faces


def test_locking_everything_keeps_the_input():
    ls = sphere(1.0, 0.1)
    m = levelset_to_mesh(ls)
    locked = np.ones(m.n_vertices, dtype=bool)
    v, f, root = dec._decimate_once(m.vertices, m.faces, locked, ls, 0.0, 0.05, MIN_EDGE)
    assert np.array_equal(v, m.vertices) and np.array_equal(f, m.faces)
    assert np.array_equal(root, np.arange(m.n_vertices))


def _tri_soup(n, rng):
    """n random triangles in a unit box, a few of them coplanar / sharing vertices."""
    v = rng.random((3 * n, 3)).round(2)  # coarse coordinates: many exact degeneracies
    f = np.arange(3 * n).reshape(n, 3)
    f[1::4, 0] = f[0::4, 0][: len(f[1::4])]  # shared vertices
    v[6:9, 2] = v[3:6, 2] = 0.5  # two coplanar triangles
    return v, f


def test_exact_checker_matches_reference():
    rng = np.random.default_rng(7)
    for _ in range(30):
        v, f = _tri_soup(12, rng)
        v, f = weld_vertices(v, f)  # the reference welds equal points first
        n, bad = dec.self_intersections(v, f)
        ref = brute_force_pairs(v, f)
        want = np.zeros(len(f), bool)
        want[np.unique(ref)] = True
        assert np.array_equal(bad, want) and n == len(ref)


def test_exact_checker_cases():
    tri = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    cases = {
        "apart": (np.array([[0.0, 0, 1], [1, 0, 1], [0, 1, 1]]), False),
        "coplanar overlap": (tri + [0.2, 0.2, 0], True),
        "coplanar touching at a point": (
            np.array([[1.0, 0, 0], [2, 0, 0], [1, 1, 0]]) + [1e-300, 0, 0],
            True,
        ),
        "piercing": (np.array([[0.2, 0.2, -1], [0.2, 0.2, 1], [3, 3, 0]]), True),
        "touching edge to face": (np.array([[0.2, 0.2, 0], [0.3, 0.2, 0], [0.2, 0.2, 1]]), True),
    }
    for name, (other, expect) in cases.items():
        v = np.concatenate([tri, other])
        n, _ = dec.self_intersections(v, np.array([[0, 1, 2], [3, 4, 5]]))
        assert (n > 0) == expect, name
    # shared edge, folded back onto the first face / opening normally
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, 0.2, 0], [0.5, -1, 0]])
    assert dec.self_intersections(v, np.array([[0, 1, 2], [1, 0, 3]]))[0] == 1
    assert dec.self_intersections(v, np.array([[0, 1, 2], [1, 0, 4]]))[0] == 0
    # shared vertex: coplanar wedge inside the other face / outside it
    v = np.array(
        [[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.1, 0], [0.1, 0.3, 0], [-1, 0, 0], [0, -1, 0]]
    )
    assert dec.self_intersections(v, np.array([[0, 1, 2], [0, 3, 4]]))[0] == 1
    assert dec.self_intersections(v, np.array([[0, 1, 2], [0, 5, 6]]))[0] == 0
