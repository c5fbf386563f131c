"""2-D contour tools: marching-squares curves, polygon signed distances, polyline distances."""

import numpy as np
import pytest

from bonescaffold.kernel.contour2d import polygon_sdf, polyline_distance, trace_contours

H = 0.25  # mm: grid spacing
GU = np.arange(-60, 61) * H  # ±15 mm
GV = np.arange(-40, 41) * H  # ±10 mm: a non-square grid catches a swapped [i, j]


def _mesh(gu=GU, gv=GV):
    return np.meshgrid(gu, gv, indexing="ij")


def _index(axis, x):
    i = int(np.flatnonzero(np.isclose(axis, x))[0])
    assert axis[i] == x
    return i


def _signed_area(c):
    x, y = c[:, 0], c[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _length(c):
    return float(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).sum())


def _is_closed_chain(c, h):
    """Every segment, the closing one included, joins two points of neighbouring cells."""
    steps = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    return len(c) >= 3 and np.all(steps > 0.0) and np.all(steps <= np.sqrt(2.0) * h + 1e-12)


def _brute_distance(gu, gv, curves):
    uu, vv = _mesh(gu, gv)
    best = np.full(uu.shape, np.inf)
    for c in curves:
        for (ax, ay), (bx, by) in zip(c, np.roll(c, -1, axis=0), strict=True):
            dx, dy = bx - ax, by - ay
            dd = dx * dx + dy * dy
            t = np.clip(((uu - ax) * dx + (vv - ay) * dy) / dd, 0.0, 1.0) if dd > 0 else 0.0
            np.minimum(best, (uu - ax - t * dx) ** 2 + (vv - ay - t * dy) ** 2, out=best)
    return np.sqrt(best)


def _box_sdf(u, v, half):
    qx, qy = np.abs(u) - half, np.abs(v) - half
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    return outside + np.minimum(np.maximum(qx, qy), 0.0)


SQUARE = np.array([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])


# trace_contours --------------------------------------------------------------------------------
@pytest.mark.parametrize("r", [2.0, 5.3, 9.6])
def test_circle_contour_length_and_area(r):
    """A disc's curve: one closed chain on the circle, length 2πr and area πr² up to the chords'
    deficit, which is O((h/r)²) relative."""
    uu, vv = _mesh()
    c0 = np.array([0.1, -0.07])
    curves = trace_contours(np.hypot(uu - c0[0], vv - c0[1]) - r, GU, GV)
    assert len(curves) == 1
    c = curves[0]
    assert c.shape[1] == 2 and c.dtype == np.float64
    assert _is_closed_chain(c, H)
    rel = 0.5 * (H / r) ** 2
    assert abs(_length(c) - 2.0 * np.pi * r) <= rel * 2.0 * np.pi * r
    assert abs(abs(_signed_area(c)) - np.pi * r * r) <= rel * np.pi * r * r
    # every vertex is an interpolated crossing, on the circle to within the linear
    # interpolation error of the distance along a grid edge
    assert np.max(np.abs(np.hypot(*(c - c0).T) - r)) <= H * H / (4.0 * r)


def test_negative_regions_run_clockwise_and_holes_counter_clockwise():
    """The positive side is on each segment's left: a disc (negative) is traced clockwise, the
    hole of an annulus counter-clockwise; the signed areas add up to the annulus'."""
    uu, vv = _mesh()
    rho = np.hypot(uu, vv)
    curves = trace_contours(np.maximum(rho - 9.0, 4.0 - rho), GU, GV)
    assert len(curves) == 2
    areas = sorted(_signed_area(c) for c in curves)
    assert areas[0] < 0.0 < areas[1]
    np.testing.assert_allclose(areas, [-np.pi * 81.0, np.pi * 16.0], rtol=2e-3)
    np.testing.assert_allclose(sum(areas), -np.pi * (81.0 - 16.0), rtol=2e-3)
    assert all(_is_closed_chain(c, H) for c in curves)


def test_contour_in_the_border_cells_is_closed():
    """A curve passing through the outermost cells (between the last two sample rows) is still
    closed: the border samples are positive, so every cell it crosses is inside the grid."""
    gu = gv = GU  # ±15 mm
    uu, vv = _mesh(gu, gv)
    curves = trace_contours(np.hypot(uu, vv) - 14.9, gu, gv)
    assert len(curves) == 1
    c = curves[0]
    assert _is_closed_chain(c, H)
    assert np.max(np.abs(c)) > gu[-2]  # it reaches into the border cells
    assert np.all(np.abs(c) <= gu[-1])


def test_curves_that_run_off_the_grid_are_left_out():
    """Only closed curves come back: a disc cut by the grid's edge gives none, and next to a
    whole disc only the whole one is kept."""
    uu, vv = _mesh()
    cut = np.hypot(uu - 14.0, vv) - 3.0  # reaches past u = 15
    assert trace_contours(cut, GU, GV) == []
    whole = np.hypot(uu + 6.0, vv) - 3.0
    curves = trace_contours(np.minimum(cut, whole), GU, GV)
    assert len(curves) == 1
    np.testing.assert_allclose(curves[0].mean(axis=0), [-6.0, 0.0], atol=1e-3)
    half_plane = uu - 1.3  # negative over the left part, which reaches three edges
    assert trace_contours(half_plane, GU, GV) == []


def test_contours_are_in_grid_coordinates():
    """The curves are in mm on the given axes: shifting the axes shifts the curve."""
    uu, vv = _mesh()
    f = np.hypot(uu - 1.0, vv - 2.0) - 4.0
    a = trace_contours(f, GU, GV)
    b = trace_contours(f, GU + 3.0, GV - 7.0)
    assert len(a) == len(b) == 1
    np.testing.assert_allclose(b[0], a[0] + [3.0, -7.0], atol=1e-12)
    np.testing.assert_allclose(a[0].mean(axis=0), [1.0, 2.0], atol=1e-3)


@pytest.mark.parametrize("value", [1.0, -1.0, 0.0])
def test_a_field_without_sign_change_has_no_contour(value):
    assert trace_contours(np.full((7, 9), value), GU[:7], GV[:9]) == []


# polygon_sdf -----------------------------------------------------------------------------------
def test_square_sdf_at_known_points():
    f = polygon_sdf(GU, GV, SQUARE, 30.0)
    assert f.shape == (GU.size, GV.size)

    def at(u, v):
        return f[_index(GU, u), _index(GV, v)]

    assert at(0.0, 0.0) == pytest.approx(-5.0, abs=1e-12)  # centre: negative inside
    assert at(-4.0, 1.0) == pytest.approx(-1.0, abs=1e-12)
    assert at(7.5, 0.0) == pytest.approx(2.5, abs=1e-12)  # beside an edge
    assert at(7.5, 7.5) == pytest.approx(2.5 * np.sqrt(2.0), abs=1e-12)  # beyond a corner
    assert at(5.0, 0.0) == 0.0  # on an edge
    assert at(5.0, 5.0) == 0.0  # on a vertex
    uu, vv = _mesh()
    np.testing.assert_allclose(f, _box_sdf(uu, vv, 5.0), rtol=0.0, atol=1e-12)


def test_sdf_does_not_depend_on_orientation_or_start_vertex():
    ref = polygon_sdf(GU, GV, SQUARE, 2.0)
    assert np.array_equal(polygon_sdf(GU, GV, SQUARE[::-1], 2.0), ref)
    assert np.array_equal(polygon_sdf(GU, GV, np.roll(SQUARE, 1, axis=0), 2.0), ref)


@pytest.mark.parametrize("radius", [0.0, 1.0, 3.0])
def test_sdf_is_exact_within_radius_and_within_a_pixel_beyond(radius):
    ang = np.linspace(0.0, 2.0 * np.pi, 37, endpoint=False)
    rad = 6.0 + 2.0 * np.cos(5.0 * ang)  # a star: reflex and convex corners
    poly = np.stack([rad * np.cos(ang) + 0.3, rad * np.sin(ang) - 0.2], axis=1)
    f = polygon_sdf(GU, GV, poly, radius)
    ref = _brute_distance(GU, GV, [poly])
    near = ref < radius
    np.testing.assert_array_equal(np.abs(f)[near], ref[near])
    assert np.all(np.abs(f)[~near] >= radius)
    assert np.max(np.abs(np.abs(f) - ref)) <= H
    band = polygon_sdf(GU, GV, poly, radius, far=False)
    np.testing.assert_array_equal(band[near], f[near])
    assert np.all(band[~near] == np.inf)


def test_polygon_with_a_hole():
    """A square ring as one polygon (outer square, a zero-width bridge, the inner square): by
    the even-odd rule the ring is inside and the hole outside."""
    poly = np.array(
        [[10, 0], [10, 10], [-10, 10], [-10, -10], [10, -10], [10, 0],
         [4, 0], [4, -4], [-4, -4], [-4, 4], [4, 4], [4, 0]], dtype=float)  # fmt: skip
    gu = gv = GU
    f = polygon_sdf(gu, gv, poly, 30.0)
    uu, vv = _mesh(gu, gv)
    ring = np.maximum(_box_sdf(uu, vv, 10.0), -_box_sdf(uu, vv, 4.0))
    bridge = np.where((uu >= 4) & (uu <= 10), np.abs(vv), np.inf)
    bridge = np.minimum(bridge, np.minimum(np.hypot(uu - 4, vv), np.hypot(uu - 10, vv)))
    away = bridge > np.abs(ring) + 1e-9  # where the bridge is not the nearest feature
    assert away.mean() > 0.8
    np.testing.assert_allclose(f[away], ring[away], rtol=0.0, atol=1e-12)

    def at(u, v):
        return f[_index(gu, u), _index(gv, v)]

    assert at(0.0, 0.0) == pytest.approx(4.0)  # the hole's centre: outside
    assert at(-7.0, 0.0) == pytest.approx(-3.0)  # in the ring
    assert at(4.0, 7.0) == pytest.approx(-3.0)  # in the ring, on a grid row along an edge
    assert at(12.5, 0.0) == pytest.approx(2.5)  # outside the ring
    assert np.all(f[(bridge == 0.0)] == 0.0)  # the bridge is part of the boundary


def test_sdf_of_a_traced_contour_matches_the_field():
    """Round trip: the polygon of a disc's traced curve has the disc's signed distance."""
    uu, vv = _mesh()
    field = np.hypot(uu - 0.4, vv + 0.9) - 6.0
    (curve,) = trace_contours(field, GU, GV)
    f = polygon_sdf(GU, GV, curve, 2.0)
    err = np.abs(f - field)
    assert np.max(err[np.abs(field) < 2.0]) <= 0.01  # exact there: the chords' sagitta
    assert np.max(err) <= H  # the far field: within a pixel
    clear = np.abs(field) > 0.01
    assert np.array_equal((f < 0.0)[clear], (field < 0.0)[clear])


@pytest.mark.parametrize("far", [True, False])
def test_sdf_of_an_empty_polygon_is_outside_everywhere(far):
    f = polygon_sdf(GU, GV, np.zeros((0, 2)), 1.0, far=far)
    assert f.shape == (GU.size, GV.size)
    assert np.all(f == np.inf)


# polyline_distance -----------------------------------------------------------------------------
def test_polyline_distance_to_nested_rings_at_known_points():
    inner = 0.4 * SQUARE  # ±2 mm
    d = polyline_distance(GU, GV, [SQUARE, inner], 30.0)
    assert d.shape == (GU.size, GV.size)
    assert np.all(d >= 0.0)

    def at(u, v):
        return d[_index(GU, u), _index(GV, v)]

    assert at(0.0, 0.0) == pytest.approx(2.0)  # unsigned: the inner ring's centre
    assert at(3.5, 0.0) == pytest.approx(1.5)  # between the rings, halfway
    assert at(3.0, 0.0) == pytest.approx(1.0)
    assert at(7.0, 0.0) == pytest.approx(2.0)  # outside both
    assert at(5.0, 1.0) == 0.0 and at(2.0, 2.0) == 0.0  # on a ring
    uu, vv = _mesh()
    ref = np.minimum(np.abs(_box_sdf(uu, vv, 5.0)), np.abs(_box_sdf(uu, vv, 2.0)))
    np.testing.assert_allclose(d, ref, rtol=0.0, atol=1e-12)


def test_polyline_distance_beyond_radius_is_within_a_pixel():
    rings = [SQUARE + [4.0, 1.0], 0.3 * SQUARE[::-1] - [8.0, 3.0]]
    d = polyline_distance(GU, GV, rings, 1.5)
    ref = _brute_distance(GU, GV, rings)
    near = ref < 1.5
    np.testing.assert_array_equal(d[near], ref[near])
    assert np.all(d[~near] >= 1.5)
    assert np.max(np.abs(d - ref)) <= H


def test_polyline_distance_without_curves_is_infinite():
    d = polyline_distance(GU, GV, [], 1.0)
    assert d.shape == (GU.size, GV.size)
    assert np.all(d == np.inf)
