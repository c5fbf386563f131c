"""Closest-point transform (band_distance): exact against brute force on closed, open, concave,
degenerate and random meshes; independent of the box and of the thread count; the same values
as the rasteriser it replaces."""

import numba
import numpy as np
import pytest
import trimesh

from bonescaffold.kernel import fields
from bonescaffold.kernel import mesh_to_volume as MV
from bonescaffold.kernel.closest_point import band_distance
from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh

ATOL = 1e-5  # mm


# ---------------------------------------------------------------------------------------------
# brute force: Ericson's closest point on a triangle, vectorised over the samples
# ---------------------------------------------------------------------------------------------
def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y) if y.ndim == 2 else x @ y


def _segment_d2(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    dd = float(d @ d)
    t = np.clip((p - a) @ d / dd, 0.0, 1.0) if dd > 0 else np.zeros(len(p))
    r = p - a - t[:, None] * d
    return _dot(r, r)


def _triangle_d2(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Squared distance from the points p (n, 3) to the closed triangle abc (Ericson, Real-Time
    Collision Detection 5.1.5); a degenerate triangle is the union of its three sides."""
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    if n @ n <= 1e-20 * (ab @ ab) * (ac @ ac):
        return np.minimum(
            np.minimum(_segment_d2(p, a, b), _segment_d2(p, b, c)), _segment_d2(p, c, a)
        )
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = ap @ ab, ap @ ac
    d3, d4 = bp @ ab, bp @ ac
    d5, d6 = cp @ ab, cp @ ac
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
    q = a + v[:, None] * ab + w[:, None] * ac  # the face interior, the last case
    cases = [  # in reverse order of Ericson's tests: the first true test wins
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + t_bc[:, None] * (c - b)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + t_ac[:, None] * ac),
        ((d6 >= 0) & (d5 <= d6), np.broadcast_to(c, p.shape)),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + t_ab[:, None] * ab),
        ((d3 >= 0) & (d4 <= d3), np.broadcast_to(b, p.shape)),
        ((d1 <= 0) & (d2 <= 0), np.broadcast_to(a, p.shape)),
    ]
    for cond, x in cases:
        q = np.where(cond[:, None], x, q)
    r = p - q
    return _dot(r, r)


def _samples(offset, shape, voxel: float) -> np.ndarray:
    """World coordinates (mm) of the box's samples, (n, 3) in C order."""
    ax = [(offset[a] + np.arange(shape[a], dtype=np.float64)) * voxel for a in range(3)]
    return np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)


def _brute(vertices, faces, offset, shape, voxel: float, band: float) -> np.ndarray:
    """Exact distance (float64 mm) of every sample to the nearest triangle; each triangle is
    evaluated on the samples of its bounding box grown by band + 0.01 mm (inf where none is)."""
    offset = np.asarray(offset, dtype=np.int64)
    p = _samples(offset, shape, voxel).reshape(*shape, 3)
    v = np.asarray(vertices, dtype=np.float64)
    best = np.full(shape, np.inf)
    reach = band + 0.01
    for a, b, c in np.asarray(faces, dtype=np.int64):
        tri = v[[a, b, c]]
        lo = np.maximum(np.ceil((tri.min(axis=0) - reach) / voxel).astype(np.int64) - offset, 0)
        hi = np.minimum(
            np.floor((tri.max(axis=0) + reach) / voxel).astype(np.int64) - offset,
            np.asarray(shape) - 1,
        )
        if np.any(hi < lo):
            continue
        box = tuple(slice(int(x), int(y) + 1) for x, y in zip(lo, hi, strict=True))
        sub = best[box]
        if sub.size:
            d2 = _triangle_d2(p[box].reshape(-1, 3), *tri).reshape(sub.shape)
            best[box] = np.minimum(sub, d2)
    return np.sqrt(best)


def _winding(vertices, faces, points: np.ndarray) -> np.ndarray:
    """Generalised winding number of a closed oriented mesh at the points (solid angles)."""
    v = np.asarray(vertices, dtype=np.float64)
    total = np.zeros(len(points))
    for f in np.asarray(faces):
        a, b, c = v[f[0]] - points, v[f[1]] - points, v[f[2]] - points
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = _dot(a, np.cross(b, c))
        den = la * lb * lc + _dot(a, b) * lc + _dot(a, c) * lb + _dot(b, c) * la
        total += 2.0 * np.arctan2(num, den)
    return total / (4.0 * np.pi)


def _box_around(vertices, voxel: float, band: float, pad: int = 2):
    """(offset, shape) of the lattice box covering the vertices plus the band and ``pad``
    samples: samples far from the mesh are in it too."""
    v = np.asarray(vertices, dtype=np.float64)
    lo = np.floor((v.min(axis=0) - band) / voxel).astype(np.int64) - pad
    hi = np.ceil((v.max(axis=0) + band) / voxel).astype(np.int64) + pad
    return lo, tuple(int(s) for s in hi - lo + 1)


def _check_exact(vertices, faces, offset, shape, voxel, band, closed: bool = False):
    """band_distance on the box equals the brute force within ATOL below the band, is exactly
    ``band`` beyond it; with ``closed``, samples inside and outside are both in the band."""
    shape = tuple(shape)
    got = band_distance(vertices, faces, np.asarray(offset), shape, voxel, band)
    assert got.dtype == np.float32 and got.shape == shape
    ref = _brute(vertices, faces, offset, shape, voxel, band)
    near, far = ref < band, ref >= band + ATOL
    assert near.any() and far.any()  # the box holds both kinds
    err = np.abs(got.astype(np.float64) - np.minimum(ref, band))
    worst = np.unravel_index(np.argmax(err), shape)
    assert err[worst] <= ATOL, (
        f"sample {worst} (lattice {np.asarray(offset) + worst}): expected "
        f"{min(ref[worst], band)!r}, got {got[worst]!r}; {(err > ATOL).sum()} samples off"
    )
    bad = far & (got != np.float32(band))
    assert not bad.any(), f"{bad.sum()} samples beyond the band are not band, e.g. {got[bad][:3]}"
    assert np.all(got <= np.float32(band)) and np.all(got >= 0)
    if closed:
        # winding numbers of a sample of the band's points: some inside, some outside
        pts = _samples(offset, shape, voxel)[(near & (ref > 1e-3)).ravel()]
        pts = pts[np.random.default_rng(0).permutation(len(pts))[:2000]]
        inside = np.abs(_winding(vertices, faces, pts)) > 0.5
        assert inside.any() and not inside.all()
    return got, ref


# ---------------------------------------------------------------------------------------------
# meshes
# ---------------------------------------------------------------------------------------------
def _rotation(angle: float, axis) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


def _icosphere(centre=(0.13, -0.07, 0.05), radius: float = 2.3, subdivisions: int = 2):
    tm = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(tm.vertices) + np.asarray(centre), np.asarray(tm.faces)


def _cube(extents=(2.1, 3.0, 2.5), rotation=None, shift=(0.11, -0.23, 0.07)):
    tm = trimesh.creation.box(extents=extents)
    v = np.asarray(tm.vertices, dtype=np.float64)
    if rotation is not None:
        v = v @ rotation.T
    return v + np.asarray(shift), np.asarray(tm.faces)


def _octahedron(r: float = 2.0):
    """Vertices on lattice points (voxel 0.25 or 0.5): samples exactly at vertices and on edges."""
    v = np.array([[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]], float)
    f = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
    return v, np.array(f)


def _cells(occupied: np.ndarray, scale, rotation=None, shift=(0.0, 0.0, 0.0)):
    """Outward-oriented boundary of a union of unit cells (two triangles per exposed cell
    face, vertices welded on the integer corners), scaled per axis, rotated and shifted."""
    occ = np.pad(np.asarray(occupied, dtype=bool), 1)
    ids: dict[tuple[int, int, int], int] = {}
    faces = []

    def vid(corner) -> int:
        return ids.setdefault(tuple(int(x) for x in corner), len(ids))

    for cell in np.argwhere(occ):
        for a in range(3):
            b, c = (a + 1) % 3, (a + 2) % 3
            for s in (1, -1):
                nb = cell.copy()
                nb[a] += s
                if occ[tuple(nb)]:
                    continue
                base = cell.copy()
                base[a] += s > 0
                eb, ec = np.eye(3, dtype=int)[b], np.eye(3, dtype=int)[c]
                quad = [vid(base), vid(base + eb), vid(base + eb + ec), vid(base + ec)]
                if s < 0:
                    quad = quad[::-1]
                faces += [[quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]]
    v = (np.array(list(ids), dtype=np.float64) - 1.0) * np.asarray(scale)
    v -= v.mean(axis=0)
    if rotation is not None:
        v = v @ rotation.T
    return v + np.asarray(shift), np.array(faces)


def _l_prism():
    occ = np.ones((2, 2, 1), bool)
    occ[1, 1, 0] = False
    return _cells(occ, (1.3, 1.1, 2.0), _rotation(0.4, (1, 1, 0)), (0.05, 0.1, -0.2))


def _corner_notch():
    occ = np.ones((2, 2, 2), bool)
    occ[1, 1, 1] = False  # a concave trihedral corner, saddles at the notch's other corners
    return _cells(occ, (1.2, 1.0, 1.1), _rotation(-0.9, (1, -2, 3)), (-0.1, 0.2, 0.03))


def _groove():
    occ = np.ones((3, 1, 2), bool)
    occ[1, 0, 1] = False  # a U-shaped groove: two concave edges along y
    return _cells(occ, (0.9, 2.2, 0.8), _rotation(0.3, (0, 1, 1)), (0.2, -0.1, 0.1))


def _torus():
    tm = trimesh.creation.torus(2.0, 0.8, major_sections=20, minor_sections=10)
    v = np.asarray(tm.vertices) @ _rotation(0.5, (1, 0, 1)).T
    return v + np.array([-0.05, 0.12, 0.08]), np.asarray(tm.faces)


def _mc_sphere(voxel: float = 0.5):
    ls = fields.sphere((0.1, -0.2, 0.15), 2.2, voxel=voxel, band=3 * voxel)
    m = levelset_to_mesh(ls)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _mc_torus(voxel: float = 0.4):
    ls = fields.torus((0.1, -0.2, 0.15), (0.2, 0.3, 1.0), 2.0, 0.7, voxel=voxel, band=3 * voxel)
    m = levelset_to_mesh(ls)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _cylinder(sections: int = 200):
    """Fine facets: dihedral angles of 1.8 degrees between neighbouring side faces."""
    tm = trimesh.creation.cylinder(radius=2.0, height=1.5, sections=sections)
    return np.asarray(tm.vertices) @ _rotation(0.3, (1, 2, 3)).T + 0.05, np.asarray(tm.faces)


def _cone(sections: int = 40):
    """An apex and a base centre with 40 neighbours each (more than the 24 cuts a region
    keeps)."""
    tm = trimesh.creation.cone(radius=1.5, height=2.0, sections=sections)
    return np.asarray(tm.vertices) @ _rotation(-0.6, (2, 1, 0)).T - 0.07, np.asarray(tm.faces)


CLOSED = {
    "icosphere": _icosphere,
    "cube": _cube,
    "rotated_cube": lambda: _cube(rotation=_rotation(0.7, (1, 2, 3))),
    "octahedron_on_lattice_points": _octahedron,
    "l_prism": _l_prism,
    "corner_notch": _corner_notch,
    "groove": _groove,
    "torus": _torus,
    "fine_cylinder": _cylinder,
    "cone": _cone,
    "mc_sphere": _mc_sphere,
    "mc_torus": _mc_torus,
}


# ---------------------------------------------------------------------------------------------
# exact against brute force
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("voxel,band", [(0.25, 0.75), (0.5, 1.5), (0.2, 0.9)])
@pytest.mark.parametrize("name", sorted(CLOSED))
def test_closed_meshes_exact_inside_outside_and_clamped(name, voxel, band):
    """Closed meshes (convex with sharp edges and corners, concave edges and saddle vertices,
    marching cubes; boxes straddling the origin): exact inside and out, band beyond."""
    v, f = CLOSED[name]()
    offset, shape = _box_around(v, voxel, band)
    assert np.all(offset < 0) and np.all(offset + shape > 0)
    _check_exact(v, f, offset, shape, voxel, band, closed=True)


def test_marching_cubes_mesh_with_vertices_on_lattice_lines():
    """A marching-cubes mesh of the very lattice it is measured on (every vertex on a lattice
    line, edges in lattice planes): exact."""
    v, f = _mc_sphere(0.5)
    on_lines = np.sum(v / 0.5 == np.round(v / 0.5), axis=1)
    assert np.all(on_lines >= 2)
    offset, shape = _box_around(v, 0.5, 1.5)
    _check_exact(v, f, offset, shape, 0.5, 1.5, closed=True)


def test_box_away_from_the_origin_with_large_indices():
    """A mesh far from the origin (lattice indices in the thousands): still exact."""
    v, f = _corner_notch()
    v = v + np.array([812.3, -455.6, 1203.9])
    offset, shape = _box_around(v, 0.25, 0.75)
    _check_exact(v, f, offset, shape, 0.25, 0.75)


def test_box_cutting_through_the_mesh():
    """A box holding only part of the mesh (faces, edges and vertices outside it reach in)."""
    v, f = _torus()
    offset, shape = np.array([-6, -13, -4]), (9, 27, 8)
    _check_exact(v, f, offset, shape, 0.2, 0.9)


# ---------------------------------------------------------------------------------------------
# soups, degenerate faces, open and non-manifold meshes
# ---------------------------------------------------------------------------------------------
def _soup_cube(duplicates: bool):
    """The rotated cube as a soup (no shared vertices), with degenerate faces sticking out of
    it: a repeated index, collinear vertices, a zero-length 'triangle' (three copies of one
    point) and a zero-area one with distinct indices; with ``duplicates``, five faces are
    repeated (one of them reversed)."""
    v, f = _cube(rotation=_rotation(0.7, (1, 2, 3)))
    sv = v[f].reshape(-1, 3)
    sf = np.arange(len(sv)).reshape(-1, 3)
    if duplicates:
        sf = np.vstack([sf, sf[:4], sf[5:6, ::-1]])
    corner, centre = sv[0], v.mean(axis=0)
    out = (corner - centre) / np.linalg.norm(corner - centre)
    extra = np.array(
        [
            corner + 0.6 * out,  # n: segment corner → n by a repeated index
            corner + 0.4 * out,  # n + 1: collinear with corner and n
            centre + np.array([0.0, 0.0, 2.4]),  # n + 2: an isolated point
            sv[7] + np.array([0.5, -0.3, 0.2]),  # n + 3
            sv[7].copy(),  # n + 4: a copy of vertex 7
        ]
    )
    n = len(sv)
    degenerate = [[0, n, n], [0, n + 1, n], [n + 2, n + 2, n + 2], [7, n + 3, n + 4]]
    return np.vstack([sv, extra]), np.vstack([sf, degenerate])


def test_triangle_soup_with_degenerate_faces():
    """A cube as a triangle soup with degenerate faces: exact, the degenerate faces counting
    as their segments and points."""
    v, f = _soup_cube(duplicates=False)
    offset, shape = _box_around(v, 0.2, 0.8)
    got, ref = _check_exact(v, f, offset, shape, 0.2, 0.8)
    # the isolated point and the segments are closest for some samples (they matter)
    without = _brute(v, f[:-4], offset, shape, 0.2, 0.8)
    assert np.sum(np.minimum(without, 0.8) > np.minimum(ref, 0.8) + 0.05) > 20


def test_triangle_soup_with_duplicate_and_degenerate_faces():
    """The same soup with some faces repeated (same indices, one reversed): still exact."""
    v, f = _soup_cube(duplicates=True)
    offset, shape = _box_around(v, 0.2, 0.8)
    _check_exact(v, f, offset, shape, 0.2, 0.8)


@pytest.mark.parametrize(
    "faces", [[[0, 1, 2], [0, 1, 2]], [[0, 1, 2], [2, 1, 0]], [[0, 1, 2], [3, 4, 5]]]
)
def test_duplicated_triangle(faces):
    """One triangle given twice (the same indices, reversed, or on copied vertices): its
    distance."""
    v, _ = _single_triangle()
    v = np.vstack([v, v])
    offset, shape = _box_around(v, 0.2, 0.8)
    _check_exact(v, np.array(faces), offset, shape, 0.2, 0.8)


@pytest.mark.parametrize("degrees", [1.0, 2.0, 5.0, 30.0])
def test_knife_edge(degrees):
    """Two triangles folded onto each other about a shared edge (a dihedral opening of a few
    degrees, a very sharp convex edge): exact around the edge."""
    t = np.radians(degrees)
    v = np.array(
        [
            [0.03, -0.02, -1.1],
            [0.01, 0.05, 1.2],
            [1.5, 0.02, 0.1],
            [1.5 * np.cos(t), 1.5 * np.sin(t) + 0.02, -0.05],
        ]
    )
    offset, shape = _box_around(v, 0.2, 0.8)
    _check_exact(v, np.array([[0, 1, 2], [1, 0, 3]]), offset, shape, 0.2, 0.8)


def _single_triangle():
    return np.array([[0.13, -0.4, 0.21], [1.7, 0.35, -0.3], [-0.2, 1.25, 0.9]]), np.array(
        [[0, 1, 2]]
    )


def _square():
    v = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    v = v @ _rotation(0.35, (1, 0.5, 0)).T + np.array([0.07, -0.03, 0.11])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def _holed_sphere():
    v, f = _icosphere(subdivisions=2)
    keep = np.ones(len(f), bool)
    keep[np.random.default_rng(3).choice(len(f), 15, replace=False)] = False
    return v, f[keep]


def _fin():
    """Three triangles sharing the edge (0, 1): a non-manifold edge."""
    e0, e1 = np.array([0.0, 0.0, -1.1]), np.array([0.05, 0.02, 1.3])
    tips = [1.4 * np.array([np.cos(t), np.sin(t), 0.1 * t]) for t in (0.3, 2.1, 4.0)]
    return np.array([e0, e1, *tips]), np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])


def _book():
    """Five pages on one spine (two of them nearly coplanar): a non-manifold edge of five."""
    spine = [np.array([-0.02, 0.0, -1.2]), np.array([0.03, 0.01, 1.1])]
    tips = [1.2 * np.array([np.cos(t), np.sin(t), 0.05]) for t in (0.0, 0.9, 2.5, 2.52, 4.4)]
    return np.array([*spine, *tips]), np.array([[0, 1, 2 + i] for i in range(5)])


def _many_pages():
    """Thirty pages on one spine, and a wavy fan of forty triangles about one vertex."""
    n = 30
    spine = [np.array([0.0, 0.0, -1.0]), np.array([0.02, 0.01, 1.0])]
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    tips = 1.2 * np.c_[np.cos(ang), np.sin(ang), np.full(n, 0.05)]
    book = np.array([[0, 1, 2 + i] for i in range(n)])
    m = 40
    ang = np.linspace(0.0, 2 * np.pi, m, endpoint=False)
    rim = np.c_[np.cos(ang), np.sin(ang), 0.3 * np.sin(3 * ang)] + [0.1, 0.2, 2.3]
    hub = len(spine) + n
    fan = np.array([[hub, hub + 1 + i, hub + 1 + (i + 1) % m] for i in range(m)])
    v = np.vstack([*spine, tips, [[0.1, 0.2, 2.35]], rim])
    return v, np.vstack([book, fan])


def _two_cubes():
    """Two components half a millimetre apart."""
    va, fa = _cube(extents=(1.0, 1.2, 0.9), shift=(-0.76, 0.0, 0.03))
    vb, fb = _cube(extents=(1.0, 1.0, 1.0), rotation=_rotation(0.2, (0, 0, 1)), shift=(0.8, 0.1, 0))
    return np.vstack([va, vb]), np.vstack([fa, fb + len(va)])


OPEN = {
    "single_triangle": _single_triangle,
    "square": _square,
    "holed_sphere": _holed_sphere,
    "non_manifold_fin": _fin,
    "non_manifold_book": _book,
    "many_pages_and_a_fan": _many_pages,
    "two_components": _two_cubes,
}


@pytest.mark.parametrize("name", sorted(OPEN))
def test_open_and_non_manifold_meshes(name):
    """Open meshes (a triangle, a square, a sphere with holes), non-manifold edges and two
    nearby components: exact on both sides."""
    v, f = OPEN[name]()
    offset, shape = _box_around(v, 0.2, 0.8)
    _check_exact(v, f, offset, shape, 0.2, 0.8)


def _random_soup(seed: int, n: int = 50):
    """n random triangles of sizes 0.02–2 mm: generic ones, slivers (a vertex 1e-4 of the size
    from the opposite side) and needles (two vertices 1e-5 of the size apart)."""
    rng = np.random.default_rng(seed)
    tris = []
    for _ in range(n):
        centre = rng.uniform(-2.0, 2.0, 3)
        size = float(np.exp(rng.uniform(np.log(0.02), np.log(2.0))))
        a, b, c = centre + size * rng.normal(size=(3, 3)) / np.sqrt(3)
        kind = rng.uniform()
        if kind < 0.15:
            c = 0.5 * (a + b) + 1e-4 * size * rng.normal(size=3)
        elif kind < 0.3:
            b = a + 1e-5 * size * rng.normal(size=3)
        tris.append([a, b, c])
    v = np.asarray(tris).reshape(-1, 3)
    return v, np.arange(len(v)).reshape(-1, 3)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_triangle_soups(seed):
    """Random triangle soups with slivers and needles, overlapping and intersecting: exact."""
    v, f = _random_soup(seed)
    offset, shape = _box_around(v, 0.25, 0.75)
    _check_exact(v, f, offset, shape, 0.25, 0.75)


# ---------------------------------------------------------------------------------------------
# empty and far meshes, the clamp
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n_vertices", [0, 5])
def test_no_faces_is_all_band(n_vertices):
    """No faces (with or without vertices): every sample is band."""
    v = np.random.default_rng(0).uniform(-1, 1, (n_vertices, 3))
    got = band_distance(
        v, np.zeros((0, 3), np.int64), np.array([-3, -2, -4]), (6, 5, 7), 0.25, 0.75
    )
    assert got.shape == (6, 5, 7) and got.dtype == np.float32
    assert np.all(got == np.float32(0.75))


def test_mesh_far_from_the_box_is_all_band():
    """A mesh 100 mm away, and a triangle just beyond the band above the box: all band."""
    v, f = _icosphere(centre=(100.0, -3.0, 2.0))
    offset, shape = np.array([-8, -8, -8]), (16, 16, 16)
    got = band_distance(v, f, offset, shape, 0.25, 0.75)
    assert np.all(got == np.float32(0.75))
    top = (offset[2] + shape[2] - 1) * 0.25
    tri = np.array([[-20.0, -20.0, 0.0], [20.0, -20.0, 0.0], [0.0, 20.0, 0.0]]) + [
        0,
        0,
        top + 0.7501,
    ]
    got = band_distance(tri, np.array([[0, 1, 2]]), offset, shape, 0.25, 0.75)
    assert np.all(got == np.float32(0.75))
    # and just within the band the top layer sees it, at the exact plane distance
    got = band_distance(tri - [0, 0, 0.0002], np.array([[0, 1, 2]]), offset, shape, 0.25, 0.75)
    assert np.all(got[:, :, :-1] == np.float32(0.75))
    np.testing.assert_allclose(got[:, :, -1], 0.7499, rtol=0, atol=ATOL)


@pytest.mark.parametrize(
    "voxel,band",
    [(0.25, 0.75), (0.12, 3 * 0.12), (0.45, 3 * 0.45), (0.3, 2.0 / 3.0), (0.743, 0.961)],
)
def test_clamped_samples_are_exactly_band_for_any_voxel_and_band(voxel, band):
    """Samples with no triangle within the band are exactly float32(band), for any voxel and
    band (including 3-voxel bands whose band / voxel is not exact in floating point)."""
    b32 = np.float32(band)
    offset, shape = np.array([-4, -4, -4]), (8, 8, 8)
    empty = band_distance(np.zeros((0, 3)), np.zeros((0, 3), np.int64), offset, shape, voxel, band)
    assert np.all(empty == b32), f"empty mesh gives {empty.flat[0]!r}, band is {b32!r}"
    v, f = _single_triangle()
    got = band_distance(v * voxel, f, offset, shape, voxel, band)
    ref = _brute(v * voxel, f, offset, shape, voxel, band)
    far = ref >= band + ATOL
    assert far.any() and (ref < band).any()
    assert np.all(got[far] == b32), f"far samples give {np.unique(got[far])!r}, band is {b32!r}"


# ---------------------------------------------------------------------------------------------
# box and thread independence, the old rasteriser
# ---------------------------------------------------------------------------------------------
def _assert_same_on_overlap(a, a_off, b, b_off) -> int:
    """a and b (boxes at a_off, b_off) are bit-identical on their overlap; its sample count."""
    a_off, b_off = np.asarray(a_off), np.asarray(b_off)
    lo = np.maximum(a_off, b_off)
    hi = np.minimum(a_off + a.shape, b_off + b.shape)
    assert np.all(hi > lo)
    sa = tuple(slice(l - o, h - o) for l, h, o in zip(lo, hi, a_off, strict=True))
    sb = tuple(slice(l - o, h - o) for l, h, o in zip(lo, hi, b_off, strict=True))
    x, y = a[sa], b[sb]
    diff = x.view(np.uint32) != y.view(np.uint32)
    assert not diff.any(), (
        f"{diff.sum()} samples differ, first at {np.argwhere(diff)[0] + lo}: "
        f"{x[diff][0]!r} vs {y[diff][0]!r}"
    )
    return x.size


@pytest.mark.parametrize("name", ["mc_torus", "corner_notch", "icosphere"])
def test_sub_boxes_are_bit_identical_to_the_whole_box(name):
    """Sub-boxes (shifted, smaller, 1-sample slabs along each axis, a single sample, boxes
    reaching out of the whole one) give the whole box's values bit for bit."""
    voxel, band = 0.2, 0.8
    v, f = CLOSED[name]()
    off, shape = _box_around(v, voxel, band)
    whole = band_distance(v, f, off, shape, voxel, band)
    s = np.asarray(shape)
    mid = off + s // 2
    boxes = [
        (off + [3, 5, 2], s - [7, 9, 4]),
        (mid - [4, 3, 6], [9, 7, 11]),
        (off + [0, s[1] // 2, 0], [s[0], 1, s[2]]),
        (off + [s[0] // 3, 0, 0], [1, s[1], s[2]]),
        (off + [0, 0, s[2] // 2 + 1], [s[0], s[1], 1]),
        (mid + [1, -2, 3], [1, 1, 1]),
        (mid - [1, 0, 2], [1, 17, 1]),
        (off - [5, 2, 7], s // 2 + [5, 2, 7]),  # reaches out of the whole box
        (off + s // 2, s),
    ]
    covered = 0
    for b_off, b_shape in boxes:
        b_shape = tuple(int(x) for x in b_shape)
        part = band_distance(v, f, np.asarray(b_off), b_shape, voxel, band)
        assert part.shape == b_shape
        covered += _assert_same_on_overlap(whole, off, part, b_off)
    assert covered > 0 and (whole < band).sum() > 100


def test_result_does_not_depend_on_the_number_of_threads():
    """One thread and the default thread count give bit-identical values."""
    v, f = _mc_torus(0.4)
    off, shape = _box_around(v, 0.15, 0.6)
    default = band_distance(v, f, off, shape, 0.15, 0.6)
    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        single = band_distance(v, f, off, shape, 0.15, 0.6)
    finally:
        numba.set_num_threads(n)
    assert numba.get_num_threads() == n
    assert (default < 0.6).sum() > 1000
    assert np.array_equal(default.view(np.uint32), single.view(np.uint32))


@pytest.mark.parametrize(
    "mesh,voxel,band",
    [("mc_torus", 0.4, 1.2), ("mc_torus", 0.27, 0.81), ("mc_sphere", 0.5, 1.5)],
)
def test_agrees_with_the_old_rasteriser(mesh, voxel, band):
    """The previous rasteriser gives the same values (within 1e-6 mm) on marching-cubes
    meshes, on their own lattice and on another one."""
    v, f = CLOSED[mesh]()
    off, shape = _box_around(v, voxel, band)
    new = band_distance(v, f, off, shape, voxel, band)
    old = MV._distance_and_sign(v, f, off, shape, voxel, band, False, "raster")
    assert old.shape == new.shape and (new < band).sum() > 100
    assert np.abs(new.astype(np.float64) - old).max() <= 1e-6


def test_squared_output_is_flat_squared_voxels():
    """``squared=True``: the flat squared distance in voxels², (band / voxel)² beyond the band."""
    voxel, band = 0.25, 0.75
    v, f = _corner_notch()
    off, shape = _box_around(v, voxel, band)
    d2 = band_distance(v, f, off, shape, voxel, band, squared=True)
    assert d2.shape == (int(np.prod(shape)),) and d2.dtype == np.float32
    ref = _brute(v, f, off, shape, voxel, band).ravel()
    near, far = ref < band, ref >= band + ATOL
    assert near.any() and far.any()
    assert np.all(d2[far] == np.float32((band / voxel) ** 2))
    np.testing.assert_allclose(np.sqrt(d2[near].astype(np.float64)) * voxel, ref[near], atol=ATOL)
