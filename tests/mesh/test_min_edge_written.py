"""The 0.001 mm minimum edge holds in the files as written: after the float32 rounding of binary
STL (and of single-precision 3MF readers) and in the 3MF text, up to +-1000 mm from the origin."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from bonescaffold.errors import BonescaffoldError
from bonescaffold.kernel import decimate as dec
from bonescaffold.kernel import volume_to_mesh as v2m
from bonescaffold.kernel.levelset import LevelSet
from bonescaffold.kernel.volume_to_mesh import float32_rounding, levelset_to_mesh
from bonescaffold.mesh import io as mio
from bonescaffold.mesh.core import Mesh
from bonescaffold.mesh.io import read_mesh, write_mesh

MIN_EDGE = 1e-3
# box corners (mm) near +-1000 mm (float32 spacing 6.1e-5 mm) and +-500 mm (3.1e-5 mm)
FAR = [(998.0, -999.5, 998.5), (-999.0, 998.0, -999.5), (498.0, -499.0, 498.5)]


# ---------------------------------------------------------------------------------------------
# level sets far from the origin
# ---------------------------------------------------------------------------------------------


def sphere_at(centre, radius: float = 1.5, voxel: float = 0.1) -> LevelSet:
    """A sphere's signed distance (mm) on the lattice around ``centre``."""
    band = 3 * voxel
    c = np.asarray(centre, dtype=np.float64)
    lo = np.floor((c - radius - band) / voxel).astype(np.int64) - 1
    n = int(np.ceil(2 * (radius + band) / voxel)) + 3
    ax = [(lo[a] + np.arange(n)) * voxel for a in range(3)]
    x, y, z = np.meshgrid(*ax, indexing="ij")
    d = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - radius
    return LevelSet(np.clip(d, -band, band).astype(np.float32), lo, voxel, band)


def noise_at(corner, n: int = 16, voxel: float = 0.2, seed: int = 0) -> LevelSet:
    """Smooth random blobs (mm) in an n**3 box whose first sample is near ``corner``."""
    rng = np.random.default_rng(seed)
    g = gaussian_filter(rng.normal(size=(n, n, n)), 1.5) * 4 * voxel
    g[[0, -1]], g[:, [0, -1]], g[:, :, [0, -1]] = voxel, voxel, voxel  # closed inside the box
    off = np.floor(np.asarray(corner) / voxel).astype(np.int64)
    return LevelSet(g.astype(np.float32), off, voxel, 100.0)


def adversarial_at(corner, n: int = 20, seed: int = 0, voxel: float = 0.1) -> LevelSet:
    """Many samples within delta of zero (some exactly 0) next to samples near +-voxel: the
    crossings sit on lattice points, the vertices are clamped to delta, and the edges between
    two clamped vertices are exactly ``sqrt(2) * delta``, the floor with nothing to spare."""
    rng = np.random.default_rng(seed)
    g = rng.choice([-1.0, 1.0], (n, n, n)) * rng.uniform(0.6 * voxel, 1.5 * voxel, (n, n, n))
    tiny = rng.random((n, n, n)) < 0.4
    g[tiny] = rng.choice([-1.0, 1.0], tiny.sum()) * rng.uniform(0.0, 5e-4, tiny.sum())
    g[rng.random((n, n, n)) < 0.05] = 0.0
    off = np.floor(np.asarray(corner) / voxel).astype(np.int64)
    return LevelSet(g.astype(np.float32), off, voxel, 100.0)


def float32_shortest(m: Mesh) -> float:
    """Shortest edge after float32 rounding, computed independently of bonescaffold.mesh.io."""
    v = m.vertices.astype(np.float32).astype(np.float64)
    e = m.edges
    return float(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1).min())


def assert_closed_oriented(m: Mesh) -> None:
    """Every directed edge once, and its reverse too."""
    he = m.edges
    n = m.n_vertices
    key = he[:, 0] * n + he[:, 1]
    assert len(np.unique(key)) == len(key)
    assert np.isin(he[:, 1] * n + he[:, 0], key).all()


def assert_written_floor(m: Mesh, tmp_path, stem: str) -> None:
    """Written as STL and 3MF and read back, every edge is at least MIN_EDGE long."""
    stl, tmf = tmp_path / f"{stem}.stl", tmp_path / f"{stem}.3mf"
    write_mesh(m, stl)
    write_mesh(m, tmf)
    back = read_mesh(stl)
    assert back.n_faces == m.n_faces
    assert back.edge_lengths.min() >= MIN_EDGE, back.edge_lengths.min()
    back3 = read_mesh(tmf)
    np.testing.assert_array_equal(back3.vertices, m.vertices)  # the 3MF text is exact
    assert back3.edge_lengths.min() >= MIN_EDGE
    assert float32_shortest(back3) >= MIN_EDGE  # and so is a single-precision reader's view


# ---------------------------------------------------------------------------------------------
# mesher and decimator
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("corner", FAR + [(-499.5, 498.0, -499.0)])
@pytest.mark.parametrize("adaptivity", [0.0, 0.5])
def test_far_shapes_keep_the_floor_in_the_files(tmp_path, corner, adaptivity):
    for k, ls in enumerate((sphere_at(np.asarray(corner) + 2.0), noise_at(corner, seed=1))):
        m = levelset_to_mesh(ls, adaptivity=adaptivity)
        assert_closed_oriented(m)
        assert m.edge_lengths.min() >= MIN_EDGE
        assert float32_shortest(m) >= MIN_EDGE
        assert np.abs(m.vertices).max() > 490.0  # really far from the origin
        assert_written_floor(m, tmp_path, f"shape{k}")


@pytest.mark.parametrize("corner", FAR + [(-499.5, 498.0, -499.0)])
def test_adversarial_crossings_on_lattice_points(tmp_path, corner):
    ls = adversarial_at(corner, n=14)
    # the float64 margin alone is not enough here: this is the case that bites
    v, f = v2m.contour(ls.values, ls.offset, ls.voxel, ls.band, 0.0, v2m.delta_for(MIN_EDGE))
    assert mio.shortest_edge(v, f) >= MIN_EDGE
    assert mio.shortest_edge(v, f, float32=True) < MIN_EDGE
    m = levelset_to_mesh(ls)
    assert_closed_oriented(m)
    assert dec.self_intersections(m.vertices, m.faces)[0] == 0
    assert m.edge_lengths.min() >= MIN_EDGE
    assert float32_shortest(m) >= MIN_EDGE
    assert_written_floor(m, tmp_path, "adversarial")


def test_adversarial_decimation_is_redone_with_the_margin(tmp_path, monkeypatch):
    """Decimation can create edges between min_edge and min_edge + rounding; when float32
    rounding takes one of them below the floor, levelset_to_mesh decimates again with the
    margin. Every result keeps the floor; the redo path must really have been taken."""
    from bonescaffold.kernel import decimate as dec

    roundings: list[float] = []
    real = dec.decimate

    def spy(*args, rounding=0.0, **kw):
        roundings.append(rounding)
        return real(*args, rounding=rounding, **kw)

    monkeypatch.setattr(dec, "decimate", spy)  # levelset_to_mesh imports it when decimating
    redone = 0
    for corner in FAR:
        for seed in range(3):
            ls = adversarial_at(corner, seed=seed)
            roundings.clear()
            m = levelset_to_mesh(ls, adaptivity=0.5)
            assert roundings[0] == 0.0  # first the plain decimation ...
            if len(roundings) > 1:  # ... then, if needed, with the margin for this box
                assert roundings[1:] == [float32_rounding(ls)]
                redone += 1
            assert_closed_oriented(m)
            assert m.edge_lengths.min() >= MIN_EDGE
            assert float32_shortest(m) >= MIN_EDGE
            assert_written_floor(m, tmp_path, f"dec{seed}")
    assert redone, "no decimation needed the margin: the test lost its adversarial case"


def test_decimator_holds_new_edges_to_min_edge_plus_rounding():
    """Input edges at least 0.011 mm: with rounding 0.01 the decimated mesh keeps that floor,
    without it new edges come closer to min_edge."""
    ls = adversarial_at(FAR[0], n=14, seed=4)
    v, f = v2m.contour(ls.values, ls.offset, ls.voxel, ls.band, 0.0, v2m.delta_for(0.011))
    assert mio.shortest_edge(v, f) >= 0.011
    plain = dec.decimate(v, f, ls, adaptivity=0.5, min_edge=MIN_EDGE)
    assert mio.shortest_edge(*plain) < 0.011
    held = dec.decimate(v, f, ls, adaptivity=0.5, min_edge=MIN_EDGE, rounding=0.01)
    assert len(held[1]) < 0.8 * len(f)  # it still decimates
    assert mio.shortest_edge(*held) >= MIN_EDGE + 0.01


def test_near_the_origin_nothing_changes():
    """Where the mesh clears the floor after rounding already, the result is the plain contour
    (and decimation) with the float64 margin, bit for bit."""
    ls = sphere_at((0.3, -0.2, 0.1), radius=2.0)
    v, f = v2m.contour(ls.values, ls.offset, ls.voxel, ls.band, 0.0, v2m.delta_for(MIN_EDGE))
    m = levelset_to_mesh(ls)
    assert m.vertices.tobytes() == v.tobytes() and m.faces.tobytes() == f.tobytes()
    dv, df = dec.decimate(v, f, ls, adaptivity=0.5, min_edge=MIN_EDGE)
    m = levelset_to_mesh(ls, adaptivity=0.5)
    assert m.vertices.tobytes() == dv.tobytes() and m.faces.tobytes() == df.tobytes()


def test_float32_rounding_bound():
    rng = np.random.default_rng(5)
    cases = [((998.0, 0, 0), 2.0**-14), ((-500.0, 3, 1), 2.0**-15), ((0.5, 0.5, 0.5), 2.0**-23)]
    for corner, ulp in cases:
        off = np.floor(np.asarray(corner) / 0.1).astype(np.int64)
        ls = LevelSet(np.ones((8, 8, 8), np.float32), off, 0.1, 1.0)
        r = float32_rounding(ls)
        assert r == pytest.approx(np.sqrt(3) * ulp, rel=1e-12)
        # points of the (padded) box move by at most ulp / 2 per coordinate
        lo = (ls.offset - 1) * ls.voxel
        p = lo + rng.uniform(0, 9 * ls.voxel, (10000, 3))
        moved = np.abs(p.astype(np.float32).astype(np.float64) - p)
        assert moved.max() <= r / np.sqrt(3) / 2


def _shortest_edge_reference(v: np.ndarray, f: np.ndarray, float32: bool) -> float:
    """The shortest edge by plain NumPy: corners (rounded to float32 if asked) widened to
    float64, differences squared and summed x, y, z."""
    c = (v.astype(np.float32) if float32 else v).astype(np.float64)[f]
    d = c - c[:, [1, 2, 0]]
    sq = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
    return float(np.sqrt(sq.min()))


def test_shortest_edge_is_exact_after_rounding_and_not():
    """The kernel's floor and the writers' floor are one measurement, equal bit for bit to a
    plain NumPy one, on a mesh whose edges sit at the floor, shifted so that float32 rounding
    changes them."""
    ls = adversarial_at(FAR[1], n=12, seed=2)
    v, f = v2m.contour(ls.values, ls.offset, ls.voxel, ls.band, 0.0, v2m.delta_for(MIN_EDGE))
    rng = np.random.default_rng(0)
    rounded_differs = False
    for shift in [0.0, *rng.uniform(-3, 3, (5, 3))]:
        vv = v + shift
        got = {r32: mio.shortest_edge(vv, f, float32=r32) for r32 in (True, False)}
        for r32, short in got.items():
            assert short == _shortest_edge_reference(vv, f, r32)
        rounded_differs |= got[True] != got[False]
    assert rounded_differs  # the rounding does change the shortest edge
    assert mio.shortest_edge(v, f[:0]) == mio.shortest_edge(v, f[:0], float32=True) == np.inf


# ---------------------------------------------------------------------------------------------
# writers
# ---------------------------------------------------------------------------------------------


def tetra_at_1000(edge: float = 0.0010001) -> Mesh:
    """A closed tetrahedron near x = 1000 mm with one edge ``edge`` long in float64. Float32
    steps are 2**-14 mm there: the edge's first end (0.6 steps up) rounds up, its other end
    (16.99 steps up for 0.0010001 mm) rounds up by less, so it keeps 16 steps, 0.000977 mm."""
    x0 = 1000.0 + 0.6 * 2.0**-14
    v = np.array([[x0, 0, 0], [x0 + edge, 0, 0], [x0, 2, 0], [x0, 0, 2]])
    return Mesh(v, [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def test_stored_views_are_what_the_files_hold(tmp_path):
    m = levelset_to_mesh(sphere_at((-997.0, 996.5, 995.0)))
    write_mesh(m, tmp_path / "s.stl")
    write_mesh(m, tmp_path / "s.3mf")
    back = read_mesh(tmp_path / "s.stl")
    stored = mio.stored_vertices(m, "stl")
    np.testing.assert_array_equal(back.triangles, stored[m.faces])
    np.testing.assert_array_equal(
        read_mesh(tmp_path / "s.3mf").vertices, mio.stored_vertices(m, "3mf")
    )
    short, how = mio.min_edge_as_stored(m, "stl")
    assert how == "after float32 rounding"
    assert short == pytest.approx(back.edge_lengths.min(), rel=1e-12)
    assert short == pytest.approx(float32_shortest(m), rel=1e-12)
    short3, _ = mio.min_edge_as_stored(m, "3mf")
    assert short3 == pytest.approx(min(m.edge_lengths.min(), float32_shortest(m)), rel=1e-12)
    with pytest.raises(ValueError, match="unknown"):
        mio.min_edge_as_stored(m, "obj")


@pytest.mark.parametrize("suffix", [".stl", ".3mf"])
def test_writer_refuses_an_edge_that_float32_collapses(tmp_path, suffix):
    m = tetra_at_1000()
    assert m.edge_lengths.min() >= MIN_EDGE  # fine in float64 ...
    assert float32_shortest(m) < MIN_EDGE  # ... not as stored
    out = tmp_path / f"t{suffix}"
    with pytest.raises(BonescaffoldError) as info:
        write_mesh(m, out)
    text = str(info.value)
    assert "\n" not in text and text.startswith(str(out))
    assert "shortest edge 0.000976562 mm after float32 rounding" in text
    assert "below the 0.001 mm floor" in text
    assert list(tmp_path.iterdir()) == []  # nothing written
    out.write_bytes(b"previous")
    writer = mio.write_stl if suffix == ".stl" else mio.write_3mf
    with pytest.raises(BonescaffoldError, match="after float32 rounding"):
        writer(m, out, min_edge=MIN_EDGE)
    assert out.read_bytes() == b"previous"  # an old file is left alone
    assert [p.name for p in tmp_path.iterdir()] == [out.name]
    write_mesh(m, out, min_edge=None)  # the check can be turned off explicitly
    assert read_mesh(out).n_faces == 4
    write_mesh(tetra_at_1000(0.0011), tmp_path / f"ok{suffix}")  # 0.0010986 mm as stored


def test_3mf_refuses_a_short_edge_as_written(tmp_path):
    # float32 rounding lengthens this edge (float32(0.0005) > 0.0005): the text decides
    v = np.array([[0.0, 0, 0], [0.0005, 0, 0], [0.0, 2, 0], [0.0, 0, 2]])
    m = Mesh(v, [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    with pytest.raises(BonescaffoldError, match=r"edge 0\.0005 mm as written is below"):
        write_mesh(m, tmp_path / "t.3mf")
    with pytest.raises(BonescaffoldError, match=r"edge 0\.0005 mm after float32 rounding is"):
        write_mesh(m, tmp_path / "t.stl")
    assert list(tmp_path.iterdir()) == []
