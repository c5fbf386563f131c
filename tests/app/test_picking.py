"""Ray picking against the full-resolution mesh, and the decimated mesh the browser draws."""

import numpy as np
import pytest
import trimesh

from bonescaffold.app.picking import Hit, RayPicker
from bonescaffold.errors import ParameterError
from bonescaffold.mesh.core import Mesh

#: the box [0, 2] x [0, 3] x [0, 4] mm
LO = np.array([0.0, 0.0, 0.0])
HI = np.array([2.0, 3.0, 4.0])


def box(lo=LO, hi=HI) -> Mesh:
    """A closed axis-aligned box (12 triangles, outward normals)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    tm = trimesh.creation.box(extents=hi - lo)
    tm.apply_translation(0.5 * (lo + hi))
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))


def two_boxes() -> Mesh:
    """Two disjoint boxes along x: [0, 2] and [5, 7] (same y, z extent)."""
    a = box()
    b = box(LO + [5.0, 0.0, 0.0], HI + [5.0, 0.0, 0.0])
    return Mesh(np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + a.n_vertices]))


@pytest.fixture(scope="module")
def picker() -> RayPicker:
    return RayPicker(box())


def on_face(mesh: Mesh, hit: Hit, tol: float = 1e-9) -> bool:
    """True when the hit point lies in the triangle of its face (plane and barycentrics)."""
    a, b, c = mesh.vertices[mesh.faces[hit.face]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    if abs(float(np.dot(hit.point - a, n))) > tol:
        return False
    # barycentric coordinates of the point in the triangle
    m = np.column_stack([b - a, c - a])
    uv, *_ = np.linalg.lstsq(m, hit.point - a, rcond=None)
    u, v = uv
    return u >= -tol and v >= -tol and u + v <= 1.0 + tol


def test_axis_ray_hits_the_exact_point_and_its_face(picker):
    hit = picker.pick([-5.0, 1.1, 1.7], [1.0, 0.0, 0.0])
    assert hit is not None
    np.testing.assert_allclose(hit.point, [0.0, 1.1, 1.7], rtol=0, atol=1e-9)
    assert hit.distance == pytest.approx(5.0, abs=1e-9)
    assert on_face(picker.mesh, hit)
    # the entry face is the box's x = 0 side, facing the ray
    np.testing.assert_allclose(hit.normal, [-1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(hit.normal, picker.mesh.face_normals[hit.face])


def test_oblique_ray_hits_the_analytic_point(picker):
    origin = np.array([-4.0, 0.5, 0.5])
    d = np.array([1.0, 0.3, 0.2])
    hit = picker.pick(origin, d)
    assert hit is not None
    # x = 0 is reached after 4 units of d
    expected = origin + 4.0 * d
    np.testing.assert_allclose(hit.point, expected, rtol=0, atol=1e-9)
    assert hit.distance == pytest.approx(4.0 * np.linalg.norm(d), abs=1e-9)
    assert on_face(picker.mesh, hit)
    # the direction need not be a unit vector: a scaled one gives the same hit
    again = picker.pick(origin, 7.5 * d)
    np.testing.assert_allclose(again.point, hit.point, rtol=0, atol=1e-12)
    assert again.face == hit.face


def test_both_crossings_are_found_with_their_faces(picker):
    origin = np.array([-4.0, 0.5, 0.5])
    d = np.array([1.0, 0.3, 0.2])
    found = picker.hits(origin, d)
    assert len(found) == 2
    np.testing.assert_allclose(found[0].point, origin + 4.0 * d, rtol=0, atol=1e-9)
    np.testing.assert_allclose(found[1].point, origin + 6.0 * d, rtol=0, atol=1e-9)
    for h in found:
        assert on_face(picker.mesh, h)
    assert np.dot(found[0].normal, d) < 0  # entering
    assert np.dot(found[1].normal, d) > 0  # leaving
    np.testing.assert_allclose(found[1].normal, [1.0, 0.0, 0.0], atol=1e-12)


def test_a_ray_that_misses_gives_none(picker):
    assert picker.pick([-5.0, 10.0, 1.0], [1.0, 0.0, 0.0]) is None
    assert picker.hits([-5.0, 10.0, 1.0], [1.0, 0.0, 0.0]) == []
    assert picker.pick_center([-5.0, 10.0, 1.0], [1.0, 0.0, 0.0]) is None
    # the box is behind the ray
    assert picker.pick([-5.0, 1.0, 1.0], [-1.0, 0.0, 0.0]) is None


def test_hits_are_sorted_nearest_first():
    mesh = two_boxes()
    p = RayPicker(mesh)
    found = p.hits([-3.0, 1.5, 2.5], [1.0, 0.0, 0.0])
    xs = [h.point[0] for h in found]
    np.testing.assert_allclose(xs, [0.0, 2.0, 5.0, 7.0], rtol=0, atol=1e-9)
    dist = [h.distance for h in found]
    np.testing.assert_allclose(dist, [3.0, 5.0, 8.0, 10.0], rtol=0, atol=1e-9)
    assert all(on_face(mesh, h) for h in found)
    # from the other side the order is reversed
    back = p.hits([10.0, 1.5, 2.5], [-1.0, 0.0, 0.0])
    np.testing.assert_allclose([h.point[0] for h in back], [7.0, 5.0, 2.0, 0.0], atol=1e-9)


def test_pick_center_is_the_midpoint_of_the_first_chord():
    p = RayPicker(two_boxes())
    origin = np.array([-3.0, 1.5, 2.5])
    c = p.pick_center(origin, [1.0, 0.0, 0.0])
    entry = p.pick(origin, [1.0, 0.0, 0.0])
    assert c is not None
    # the middle of the first box's chord, not of the two boxes
    np.testing.assert_allclose(c.point, [1.0, 1.5, 2.5], rtol=0, atol=1e-9)
    assert c.distance == pytest.approx(4.0, abs=1e-9)
    assert c.face == entry.face
    np.testing.assert_allclose(c.normal, entry.normal)


def test_a_ray_from_inside_hits_only_forward(picker):
    found = picker.hits([1.0, 1.0, 1.0], [1.0, 0.0, 0.0])
    assert len(found) == 1
    np.testing.assert_allclose(found[0].point, [2.0, 1.0, 1.0], rtol=0, atol=1e-9)
    assert found[0].distance == pytest.approx(1.0, abs=1e-9)
    assert picker.pick([1.0, 1.0, 1.0], [0.0, 0.0, -1.0]).point == pytest.approx([1.0, 1.0, 0.0])
    # no exit after the first hit: the centre is the hit itself
    c = picker.pick_center([1.0, 1.0, 1.0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(c.point, [2.0, 1.0, 1.0], atol=1e-9)


@pytest.mark.parametrize(
    ("origin", "direction"),
    [
        ([np.nan, 0.0, 0.0], [1.0, 0.0, 0.0]),
        ([0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]),
        ([0.0, 0.0, 0.0], [np.inf, 0.0, 0.0]),
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([0.0, 0.0], [1.0, 0.0, 0.0]),
        ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
    ],
)
def test_bad_rays_are_refused(picker, origin, direction):
    for call in (picker.hits, picker.pick, picker.pick_center):
        with pytest.raises(ParameterError) as exc:
            call(origin, direction)
        assert "\n" not in str(exc.value)


def test_a_mesh_without_faces_is_refused():
    with pytest.raises(ParameterError):
        RayPicker(Mesh(np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64)))


def _lattice_sphere() -> Mesh:
    """A marching-cubes sphere (radius 10 mm, voxel 1 mm): many edges in lattice planes."""
    from skimage.measure import marching_cubes

    g = np.arange(-13.0, 14.0)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    v, f, _, _ = marching_cubes(np.sqrt(x * x + y * y + z * z) - 10.0, 0.0)
    mesh = Mesh(v - 13.0, f.astype(np.int64))
    return mesh if mesh.volume > 0 else Mesh(mesh.vertices, mesh.faces[:, ::-1])  # outwards


def _facing_aims(mesh: Mesh, origin: np.ndarray, rng) -> np.ndarray:
    """Points on edges (at exact fractions) and vertices whose every triangle faces
    ``origin`` clearly: a ray from there to one of them crosses the surface, it does not
    graze a silhouette."""
    v, f = mesh.vertices, mesh.faces
    n = mesh.face_normals
    to = v[f].mean(axis=1) - origin
    front = np.einsum("ij,ij->i", n, to) < -0.3 * np.linalg.norm(to, axis=1)
    fan_front = np.ones(len(v), bool)
    np.logical_and.at(fan_front, f.ravel(), np.repeat(front, 3))
    both = fan_front[f[:, 0]] & fan_front[f[:, 1]]  # the edge's two triangles face the origin
    pick = rng.choice(np.flatnonzero(both), 200, replace=False)
    lam = rng.choice([0.25, 0.5, 0.75], size=len(pick))[:, None]
    on_edges = v[f[pick, 0]] + lam * (v[f[pick, 1]] - v[f[pick, 0]])
    vertices = v[rng.choice(np.flatnonzero(fan_front), 200, replace=False)]
    return np.concatenate([on_edges, vertices])


def test_rays_through_edges_and_vertices_never_slip_between_triangles():
    mesh = _lattice_sphere()
    picker = RayPicker(mesh)
    rng = np.random.default_rng(3)
    # cameras on the lattice's axes and planes, as a default view puts them
    for origin in ([40.0, 0.0, 0.0], [0.0, -40.0, 0.0], [30.0, 0.0, 30.0], [25.0, 25.0, 25.0]):
        o = np.asarray(origin)
        aims = _facing_aims(mesh, o, rng)
        missed = [a for a in aims if picker.pick(o, a - o) is None]
        assert missed == [], f"{len(missed)} of {len(aims)} rays from {origin} missed"
        # the hit is the first crossing: the aimed point itself, on the near side
        for a in aims[:50]:
            hit = picker.pick(o, a - o)
            assert abs(hit.distance - np.linalg.norm(a - o)) < 1e-9
