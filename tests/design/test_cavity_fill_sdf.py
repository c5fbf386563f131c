"""The cavity fill's 2-D distances (exact within R, one pixel beyond) and the guide-plane split."""

from dataclasses import replace

import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from bonescaffold.design import cavity_fill as cf
from bonescaffold.design.frame import Cylinder
from bonescaffold.kernel import contour2d
from bonescaffold.kernel.levelset import resize

H = 0.25  # mm: the 2-D grid spacing of these tests
GRID = np.arange(-60, 61) * H  # ±15 mm


def _brute_distance(gu, gv, curves):
    """Distance to every segment of every closed curve, by the plain formula (no pruning)."""
    uu, vv = np.meshgrid(gu, gv, indexing="ij")
    best = np.full(uu.shape, np.inf)
    for c in curves:
        for (ax, ay), (bx, by) in zip(c, np.roll(c, -1, axis=0), strict=True):
            dx, dy = bx - ax, by - ay
            dd = dx * dx + dy * dy
            t = np.clip(((uu - ax) * dx + (vv - ay) * dy) / dd, 0.0, 1.0) if dd > 0 else 0.0
            ex, ey = uu - ax - t * dx, vv - ay - t * dy
            np.minimum(best, ex * ex + ey * ey, out=best)
    return np.sqrt(best)


def _even_odd(gu, gv, poly):
    """Inside by ray casting along +u (the other axis than the implementation's rows)."""
    uu, vv = np.meshgrid(gu, gv, indexing="ij")
    inside = np.zeros(uu.shape, dtype=bool)
    for (ax, ay), (bx, by) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        if ay == by:
            continue
        crosses = (ay > vv) != (by > vv)
        x = ax + (vv - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (uu < x)
    return inside


def _star(rng, n, convex):
    ang = np.sort(rng.uniform(0.0, 2.0 * np.pi, n))
    rad = np.full(n, 10.0) if convex else rng.uniform(3.0, 13.0, n)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)


def _polygons():
    rng = np.random.default_rng(7)
    out = {f"convex{i}": _star(rng, int(rng.integers(3, 120)), True) for i in range(3)}
    out |= {f"star{i}": _star(rng, int(rng.integers(5, 150)), False) for i in range(3)}
    # on the grid: vertices on pixels, edges along grid lines and diagonals; collinear runs
    # (midpoints on the edges), a repeated vertex and a reflex corner
    out["grid"] = np.array(
        [[-10, -10], [-5, -10], [0, -10], [10, -10], [10, 0], [10, 10], [0, 10], [0, 10],
         [0, 0], [-10, 10]], dtype=float) * 4 * H  # fmt: skip
    out["thin"] = np.array([[-12.0, 0.0], [12.0, 0.0], [12.0, 0.1], [-12.0, 0.1]])
    out["triangle"] = np.array([[0.0, 0.0], [H, 0.0], [0.0, 12.5 * H]])
    return out


POLYS = _polygons()


@pytest.mark.parametrize("name", sorted(POLYS))
@pytest.mark.parametrize("radius", [0.0, 1.3, 4.0])
def test_polygon_sdf_exact_within_radius_and_within_a_pixel_beyond(name, radius):
    poly = POLYS[name]
    f = contour2d.polygon_sdf(GRID, GRID, poly, radius)
    ref = _brute_distance(GRID, GRID, [poly])
    near = ref < radius
    # exact (the same formula, the same minimum) within the radius
    np.testing.assert_array_equal(np.abs(f)[near], ref[near])
    # beyond: at least the radius, within one pixel of the exact distance
    assert np.all(np.abs(f)[~near] >= radius)
    assert np.max(np.abs(np.abs(f) - ref)) <= H
    # sign: even-odd, wherever the pixel is not on the boundary
    off = ref > 1e-9
    inside = _even_odd(GRID, GRID, poly)
    assert np.array_equal((f < 0)[off], inside[off])
    uu, vv = np.meshgrid(GRID, GRID, indexing="ij")
    mpl = MplPath(poly).contains_points(np.stack([uu.ravel(), vv.ravel()], 1)).reshape(uu.shape)
    assert np.array_equal((f < 0)[ref > H], mpl[ref > H])  # the old implementation's rule


def test_pixels_on_vertices_and_edges_are_zero():
    poly = POLYS["grid"]
    f = contour2d.polygon_sdf(GRID, GRID, poly, 2.0)
    ref = _brute_distance(GRID, GRID, [poly])
    on = ref == 0.0
    assert on.sum() > 100  # many pixels lie exactly on the edges
    assert np.all(f[on] == 0.0)


def test_far_false_leaves_the_far_field_out():
    poly = POLYS["star0"]
    full = contour2d.polygon_sdf(GRID, GRID, poly, 2.0)
    band = contour2d.polygon_sdf(GRID, GRID, poly, 2.0, far=False)
    near = np.abs(full) < 2.0
    np.testing.assert_array_equal(band[near], full[near])
    assert np.all(band[~near] == np.inf)


def test_polyline_distance_several_rings():
    rings = [POLYS["convex0"] * 0.4 + 5.0, POLYS["star1"] * 0.3 - 6.0]
    d = contour2d.polyline_distance(GRID, GRID, rings, 1.5)
    ref = _brute_distance(GRID, GRID, rings)
    near = ref < 1.5
    np.testing.assert_array_equal(d[near], ref[near])
    assert np.max(np.abs(d - ref)) <= H and np.all(d[~near] >= 1.5)


def test_hull_motion_bounds_the_field_difference():
    rng = np.random.default_rng(3)
    a = cf.convex_hull_2d(_star(rng, 80, False))
    b = cf.convex_hull_2d(_star(rng, 80, False) * 0.9 + 0.7)
    m = cf.hull_motion(cf.support_function(a), cf.support_function(b))
    fa = _brute_distance(GRID, GRID, [a]) * np.where(_even_odd(GRID, GRID, a), -1, 1)
    fb = _brute_distance(GRID, GRID, [b]) * np.where(_even_odd(GRID, GRID, b), -1, 1)
    diff = np.max(np.abs(fa - fb))
    assert diff <= m + 0.02 and m <= diff + 0.5  # a bound, and not a loose one


# the cavity fill on the phantom --------------------------------------------------------------
VOXEL = 0.5


@pytest.fixture(scope="module")
def bone(case):
    return case.levelset(VOXEL)


@pytest.fixture(scope="module")
def guides(case):
    return cf.GuidedFillParams(curves=(tuple(map(tuple, case.guide_curve)),))


def test_loft_reads_only_exact_values(bone, cyl, monkeypatch):
    """The envelope from the fast fields equals the one from brute-force exact fields: the exact
    radius covers everything the loft reads unclamped."""
    fast = cf.cavity_fill(bone, cyl, cf.CavityFillParams(n_layers=24))

    def brute_sdf(gu, gv, poly, radius, far=True):
        d = _brute_distance(gu, gv, [poly])
        uu, vv = np.meshgrid(gu, gv, indexing="ij")
        inside = MplPath(poly).contains_points(np.stack([uu.ravel(), vv.ravel()], 1))
        return np.where(inside.reshape(uu.shape), -d, d)

    monkeypatch.setattr(cf, "polygon_sdf", brute_sdf)
    slow = cf.cavity_fill(bone, cyl, cf.CavityFillParams(n_layers=24))
    assert fast.levelset.offset.tolist() == slow.levelset.offset.tolist()
    assert np.array_equal(fast.levelset.values, slow.levelset.values)
    assert all(la.exact_mm > bone.band for la in fast.layers)


def test_sections_do_not_depend_on_guides(bone, cyl, guides):
    """Base planes are guide-free; the envelope from cached sections equals a fresh one."""
    base, frame, gu, gv = cf.compute_sections(bone, cyl, 24)
    assert len(base) == 24 and not any(la.guide for la in base)
    moved = cf.GuidedFillParams(curves=(tuple((x + 0.7, y, z) for x, y, z in guides.curves[0]),))

    def envelope(g):
        layers = cf.add_guide_planes(base, bone, cyl, frame, gu, gv, g)
        layers = [replace(la, fill=None) for la in layers]
        cf.apply_fill(layers, gu, gv, frame, 0.0, g)
        return cf.loft(layers, frame, gu, gv, cyl, bone.voxel, bone.band)

    for g in (guides, moved, guides):
        one = cf.cavity_fill(bone, cyl, cf.CavityFillParams(n_layers=24), g)
        split = envelope(g)
        assert one.levelset.values.tobytes() == split.values.tobytes()
    assert all(la.fill is None for la in base)  # the shared base layers were not touched


def test_guided_fill_reaches_every_guide_vertex_within_a_voxel(case, bone, cyl, guides):
    env = cf.cavity_fill(bone, cyl, cf.CavityFillParams(n_layers=24), guides)
    planes = [la for la in env.layers if la.guide]
    assert planes, "planes are added at the guide vertices"
    assert np.all(env.levelset.sample(case.guide_curve) <= VOXEL)
    frame = cyl.frame()
    q = frame.to_local(case.guide_curve)
    ws = np.array([la.w for la in env.layers])
    assert all(np.min(np.abs(ws - w)) < 1e-9 for w in q[:, 2])  # a plane at every vertex


def test_convexity_uses_the_extended_bone_field(bone, cyl):
    base, frame, gu, gv = cf.compute_sections(bone, cyl, 12)
    layer = next(la for la in base if len(la.hull_polygon) >= 3)
    b = cf.bone_field(layer, gu, gv)
    keep = np.abs(layer.bone) < layer.bone_exact_mm
    np.testing.assert_array_equal(b[keep], layer.bone[keep])
    far = ~keep & (np.abs(layer.bone) < 1e5)
    assert np.all(np.sign(b[far]) == np.sign(layer.bone[far]))
    ref = _brute_distance(gu, gv, layer.bone_curves)
    assert np.max(np.abs(np.abs(b[far]) - ref[far])) <= gu[1] - gu[0]


@pytest.mark.parametrize("kind", ["smooth", "noise", "plateaus"])
def test_contours_are_skimages_closed_curves(kind):
    """The marching-squares tracer finds the closed curves ``find_contours`` finds, with the
    same points (up to where each starts and its direction), saddles included; the curves
    that run off the grid are left out."""
    from skimage import measure

    rng = np.random.default_rng(3)
    uu, vv = np.meshgrid(GRID, GRID, indexing="ij")
    f = {
        "smooth": np.sin(0.6 * uu) * np.cos(0.4 * vv) + 0.1,
        "noise": rng.normal(size=(40, 50)),
        "plateaus": np.round(4 * np.sin(0.6 * uu) * np.cos(0.4 * vv)) / 4,  # exact zeros
    }[kind]

    def key(curves):
        return sorted(tuple(sorted(map(tuple, np.round(c, 9)))) for c in curves)

    ref = [
        c[:-1] for c in measure.find_contours(f, 0.0) if len(c) >= 4 and np.allclose(c[0], c[-1])
    ]
    got = [
        (c - [GRID[0], GRID[0]]) / H
        for c in contour2d.trace_contours(f, GRID[: f.shape[0]], GRID[: f.shape[1]])
    ]
    assert len(ref) > (50 if kind == "noise" else 0)
    if kind == "plateaus":  # find_contours joins curves where they share a point: same points
        assert sorted(set(p for c in key(got) for p in c)) == sorted(
            set(p for c in key(ref) for p in c)
        )
        assert all(len(np.unique(c, axis=0)) == len(c) for c in got)  # no repeated point
    else:
        assert key(got) == key(ref)
    open_curves = [c for c in measure.find_contours(f, 0.0) if not np.allclose(c[0], c[-1])]
    assert open_curves  # curves off the grid exist (and are dropped: compared above)


def test_guide_planes_keep_their_bone_field(bone, cyl, guides, monkeypatch):
    """A convexity edit makes the guide planes' bone fields once, on the cached sections; the
    next one only blends, and both give the envelope of fresh sections."""
    base, frame, gu, gv = cf.compute_sections(bone, cyl, 12)
    layers = cf.add_guide_planes(base, bone, cyl, frame, gu, gv, guides)
    assert any(la.guide and la.bone_far is None for la in layers)  # a guide edit does not pay

    def envelope(convexity):
        cf.keep_bone_far(layers, gu, gv)
        work = [replace(la, fill=None) for la in layers]
        cf.apply_fill(work, gu, gv, frame, convexity, guides)
        return cf.loft(work, frame, gu, gv, cyl, bone.voxel, bone.band).values

    first = envelope(0.3)
    assert all(la.bone_far is not None for la in layers)
    fresh = cf.cavity_fill(bone, cyl, cf.CavityFillParams(n_layers=12, convexity=0.3), guides)
    assert fresh.levelset.values.tobytes() == first.tobytes()
    made = []
    monkeypatch.setattr(cf, "bone_field", lambda *a: made.append(1))
    again = envelope(0.3)
    assert not made and again.tobytes() == first.tobytes()


def _loft_reference(layers, frame, gu, gv, cyl, voxel, band):
    """The loft as a plain per-voxel formula (NumPy, no block skipping, no row caching)."""
    lo_mm, hi_mm = cyl.bounds()
    offset, shape = cf.index_box(lo_mm, hi_mm, voxel, pad_mm=band + voxel)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    p = (offset + ijk.reshape(-1, 3)) * voxel - frame.origin
    rot = frame.matrix
    u = rot[0, 0] * p[:, 0] + rot[0, 1] * p[:, 1] + rot[0, 2] * p[:, 2]
    v = rot[1, 0] * p[:, 0] + rot[1, 1] * p[:, 1] + rot[1, 2] * p[:, 2]
    w = rot[2, 0] * p[:, 0] + rot[2, 1] * p[:, 1] + rot[2, 2] * p[:, 2]
    bound = np.maximum(np.maximum(-w, w - cyl.length), np.sqrt(u * u + v * v) - cyl.radius)
    ws = np.array([la.w for la in layers])
    fills = np.stack([np.minimum(la.fill, cf.FAR_MM) for la in layers])
    wc = np.clip(w, ws[0], ws[-1])
    lo = np.clip(np.searchsorted(ws, wc, side="right") - 1, 0, len(ws) - 2)
    t = (wc - ws[lo]) / (ws[lo + 1] - ws[lo])
    gh = gu[1] - gu[0]
    fu, fv = (u - gu[0]) / gh, (v - gv[0]) / gh
    iu = np.clip(np.floor(fu).astype(int), 0, gu.size - 2)
    iv = np.clip(np.floor(fv).astype(int), 0, gv.size - 2)
    au, av = np.clip(fu - iu, 0.0, 1.0), np.clip(fv - iv, 0.0, 1.0)

    def bil(m):
        f00, f10 = fills[m, iu, iv], fills[m, iu + 1, iv]
        f01, f11 = fills[m, iu, iv + 1], fills[m, iu + 1, iv + 1]
        return (1 - au) * ((1 - av) * f00 + av * f01) + au * ((1 - av) * f10 + av * f11)

    e = np.where(t != 1.0, (1.0 - t) * bil(lo), 0.0)
    e = e + np.where(t != 0.0, t * bil(lo + 1), 0.0)
    out = np.where(bound >= band, band, np.clip(np.maximum(e, bound), -band, band))
    return out.reshape(shape).astype(np.float32), offset


@pytest.mark.parametrize("tilt", [0.0, 0.35])
def test_loft_blocks_match_the_plain_formula(case, bone, tilt):
    """Block skipping, the grid cut to the blocks that are not +band throughout, and the row
    cache when the axis is the lattice's z change nothing."""
    p0 = np.asarray(case.roi_p0, dtype=float)
    p1 = np.asarray(case.roi_p1, dtype=float) + [tilt * 20.0, -tilt * 8.0, 0.0]
    c = Cylinder(p0=tuple(p0), p1=tuple(p1), radius=case.roi_radius - 2.0)
    env = cf.cavity_fill(bone, c, cf.CavityFillParams(n_layers=16, convexity=0.3))
    ref, offset = _loft_reference(
        env.layers, env.frame, env.grid_u, env.grid_v, c, VOXEL, bone.band
    )
    got = resize(env.levelset, offset, ref.shape).values
    assert np.array_equal(got, ref)
    assert env.levelset.values.size < 0.8 * ref.size  # the cut grid
    assert (np.abs(ref) < bone.band).sum() > 1000
