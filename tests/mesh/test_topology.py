"""Fans around vertices: the parallel walk of a closed 2-manifold against the union-find."""

import numpy as np
import trimesh

from bonescaffold.mesh.topology import _fan_roots, _one_fan_each, edge_topology, vertex_fans
from bonescaffold.mesh.weld import weld_vertices


def _union_find_fans(faces, topo, n):
    roots = _fan_roots(faces, topo.edge_count, topo.edge_he)
    return np.bincount(faces.ravel()[roots], minlength=n)


def _tables(v, f):
    wv, wf = weld_vertices(np.asarray(v, float), np.asarray(f, np.int64))
    topo = edge_topology(wf, wv)
    corners = np.bincount(wf.ravel(), minlength=len(wv))
    return wv, wf, topo, corners


def test_a_closed_surface_has_one_fan_a_vertex_by_the_walk():
    m = trimesh.creation.icosphere(subdivisions=3)
    v, f, topo, corners = _tables(m.vertices, m.faces)
    assert _one_fan_each(f, topo.he_edge, topo.edge_count, topo.edge_he, corners)
    fans = vertex_fans(f, topo, len(v))
    assert np.array_equal(fans, _union_find_fans(f, topo, len(v)))
    assert np.all(fans == 1)


def test_two_solids_touching_at_a_vertex_fall_back_and_count_two_fans():
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = a.copy()
    b.apply_translation((1.0, 1.0, 1.0))  # corner (0.5, 0.5, 0.5) shared
    v = np.concatenate([a.vertices, b.vertices])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    v, f, topo, corners = _tables(v, f)
    assert not _one_fan_each(f, topo.he_edge, topo.edge_count, topo.edge_he, corners)
    fans = vertex_fans(f, topo, len(v))
    assert np.array_equal(fans, _union_find_fans(f, topo, len(v)))
    assert sorted(np.unique(fans).tolist()) == [1, 2] and np.count_nonzero(fans == 2) == 1


def test_an_open_surface_falls_back():
    m = trimesh.creation.icosphere(subdivisions=2)
    v, f, topo, corners = _tables(m.vertices, m.faces[1:])  # one hole
    assert not _one_fan_each(f, topo.he_edge, topo.edge_count, topo.edge_he, corners)
    assert np.array_equal(vertex_fans(f, topo, len(v)), _union_find_fans(f, topo, len(v)))


def test_misoriented_faces_and_unused_vertices_walk_too():
    m = trimesh.creation.icosphere(subdivisions=2)
    f = np.asarray(m.faces).copy()
    f[::7] = f[::7, ::-1]  # fans do not depend on orientation
    v = np.concatenate([m.vertices, [[9.0, 9.0, 9.0]]])  # an unused vertex: no fan
    v, f, topo, corners = _tables(v, f)
    assert _one_fan_each(f, topo.he_edge, topo.edge_count, topo.edge_he, corners)
    fans = vertex_fans(f, topo, len(v))
    assert np.array_equal(fans, _union_find_fans(f, topo, len(v)))
    assert fans[-1] == 0


def test_kernel_meshes_agree_with_the_union_find():
    from bonescaffold.kernel import fields
    from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
    from bonescaffold.porous.tpms import tpms_sheet

    block = fields.box([0.0] * 3, [12.0] * 3, 0.4)
    for ls in (block, tpms_sheet(block, "gyroid", 4.0, 0.8)):
        mesh = levelset_to_mesh(ls)
        v, f, topo, corners = _tables(mesh.vertices, mesh.faces)
        assert np.array_equal(vertex_fans(f, topo, len(v)), _union_find_fans(f, topo, len(v)))


def test_duplicate_faces_count_every_repeat_of_a_vertex_set():
    """Every face whose vertex multiset occurred before counts once, whatever its order or
    orientation; the count is a brute-force one's."""
    from bonescaffold.mesh.topology import duplicate_faces

    rng = np.random.default_rng(5)
    f = rng.integers(0, 60, size=(30_000, 3))  # many repeats among 60 vertices
    f[:100] = f[100:200][:, [2, 0, 1]]  # rotated copies
    f[200:250] = f[300:350][:, ::-1]  # reversed copies
    f[400:420, 1] = f[400:420, 0]  # repeated corners
    seen, brute = set(), 0
    for row in f:
        key = tuple(sorted(row.tolist()))
        brute += key in seen
        seen.add(key)
    assert duplicate_faces(f, 60) == brute > 1000
    assert duplicate_faces(f[:0], 60) == 0
