"""Tests of the printability checker (bonescaffold.mesh.check).

Counts on the broken trimesh models were cross-checked against trimesh's own properties and
against O(m^2) exact rational-arithmetic tests of every face pair (see the tests below).
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import subprocess
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import trimesh

from bonescaffold.errors import InputError
from bonescaffold.mesh import intersection, predicates
from bonescaffold.mesh.check import (
    PrintabilityReport,
    brute_force_pairs,
    check_mesh,
    exact_faces_intersect,
    self_intersecting_pairs,
    weld_vertices,
)
from bonescaffold.mesh.core import Mesh
from bonescaffold.mesh.predicates import AMBIG, WS_SIZE, o2d, o3d

DATA = Path(__file__).resolve().parents[1] / "data"
CONTRACT_KEYS = {
    "closed",
    "oriented",
    "non_manifold_edges",
    "non_manifold_vertices",
    "degenerate_faces",
    "duplicate_faces",
    "self_intersecting_faces",
    "shells",
    "volume_mm3",
    "triangles",
    "edge_length_mm",
    "printable",
}

# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def load(name: str) -> Mesh:
    """A test file as stored (trimesh without processing: no merging, no repairs)."""
    t = trimesh.load(DATA / name, process=False, force="mesh")
    return Mesh(t.vertices, t.faces, name=name)


CUBE_V = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=float,
)
CUBE_F = np.array(
    [
        [0, 3, 2], [0, 2, 1], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
        [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
    ]
)  # fmt: skip


def cube(offset=(0.0, 0.0, 0.0), size: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    return CUBE_V * size + np.asarray(offset, dtype=float), CUBE_F.copy()


def soup_of(*parts: tuple[np.ndarray, np.ndarray]) -> Mesh:
    """Concatenate meshes as a triangle soup (every face has its own three vertices)."""
    tris = np.concatenate([v[f] for v, f in parts])
    return Mesh(tris.reshape(-1, 3), np.arange(3 * len(tris)).reshape(-1, 3))


def tri_mesh(*tris) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(tris, dtype=float).reshape(-1, 3, 3)
    return t.reshape(-1, 3), np.arange(3 * len(t)).reshape(-1, 3)


def fraction_reference(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Independent O(m^2) reference: every pair with overlapping boxes, in rational arithmetic."""
    V, F = weld_vertices(vertices, faces)
    T = V[F]
    lo, hi = T.min(axis=1), T.max(axis=1)
    out = []
    for i, j in itertools.combinations(range(len(F)), 2):
        if np.any(lo[i] > hi[j]) or np.any(lo[j] > hi[i]):
            continue  # disjoint boxes (exact float comparisons): no common point
        shared = sorted(set(F[i].tolist()) & set(F[j].tolist()))
        if exact_faces_intersect(T[i], T[j], V[shared]):
            out.append((i, j))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def random_soup(seed: int, n: int = 45) -> tuple[np.ndarray, np.ndarray]:
    """Small random triangles, many sharing vertices; some on a coarse grid in one plane so
    that exact coplanarity, collinearity and touching really occur."""
    rng = np.random.default_rng(seed)
    pool = rng.random((25, 3))
    grid = np.stack(np.meshgrid(*[np.arange(5) / 4] * 2, [0.5], indexing="ij"), -1).reshape(-1, 3)
    pool = np.concatenate([pool, grid])
    tris = []
    for _ in range(n):
        kind = rng.random()
        if kind < 0.3:  # grid points in the plane z = 0.5
            idx = rng.choice(np.arange(25, len(pool)), 3, replace=False)
            tris.append(pool[idx])
        elif kind < 0.8:  # shared pool points, sometimes mixed with fresh points
            t = pool[rng.choice(25, 3, replace=False)].copy()
            if rng.random() < 0.3:
                t[rng.integers(3)] = t.mean(axis=0) + rng.normal(0, 0.2, 3)
            tris.append(t)
        else:  # fresh small triangle
            c = rng.random(3)
            tris.append(c + rng.normal(0, 0.15, (3, 3)))
    return tri_mesh(*tris)


# ---------------------------------------------------------------------------------------------
# the broken meshes from trimesh
# ---------------------------------------------------------------------------------------------


def welded_trimesh(mesh: Mesh) -> trimesh.Trimesh:
    V, F = weld_vertices(mesh.vertices, mesh.faces)
    return trimesh.Trimesh(V, F, process=False)


def cross_check_with_trimesh(mesh: Mesh, r: PrintabilityReport) -> None:
    """Counts that trimesh computes independently must agree with ours."""
    tm = welded_trimesh(mesh)
    _, counts = np.unique(tm.edges_sorted, axis=0, return_counts=True)
    assert r.boundary_edges == np.count_nonzero(counts == 1)
    assert r.non_manifold_edges == np.count_nonzero(counts > 2)
    assert r.shells == len(tm.split(only_watertight=False))  # split by 2-face edges
    assert r.zero_area_faces == np.count_nonzero(tm.area_faces == 0)
    assert r.duplicate_faces == len(tm.faces) - len(np.unique(np.sort(tm.faces, 1), axis=0))
    assert r.oriented == tm.is_winding_consistent
    if r.closed:  # an open surface's "volume" depends on the reference point
        assert r.volume_mm3 == pytest.approx(tm.volume, rel=1e-12, abs=1e-12)
    assert r.edge_length_mm["max"] == pytest.approx(tm.edges_unique_length.max())


def test_trimesh_shared_two_cubes_on_one_edge():
    mesh = load("trimesh_shared.STL")
    r = check_mesh(mesh)
    cross_check_with_trimesh(mesh, r)
    assert r.triangles == 24 and r.welded_vertices == 14
    assert r.non_manifold_edges == 1
    assert r.shells == 2  # the non-manifold edge does not join the two cubes...
    assert r.vertex_components == 1  # ...although they share its two vertices
    assert r.non_manifold_vertices == 2  # the ends of that edge: two fans each
    assert r.closed and r.oriented and r.boundary_edges == 0
    assert r.self_intersecting_faces == 0 and r.degenerate_faces == 0
    assert r.volume_mm3 == pytest.approx(2.0)
    assert not r.printable


def test_trimesh_soup_100_triangles():
    mesh = load("trimesh_soup.stl")
    r = check_mesh(mesh)
    cross_check_with_trimesh(mesh, r)
    assert r.triangles == 100 and r.welded_vertices == 300
    assert not r.closed and r.boundary_edges == 300
    assert r.shells == 100
    assert r.non_manifold_edges == 0 and r.non_manifold_vertices == 0
    assert r.self_intersecting_faces == 99 and r.intersecting_pairs == 1248
    assert not r.printable


def test_trimesh_wallhole():
    mesh = load("trimesh_wallhole.obj")
    r = check_mesh(mesh)
    cross_check_with_trimesh(mesh, r)
    assert r.triangles == 66 and r.welded_vertices == 35
    assert r.zero_area_faces == 11 and r.degenerate_faces == 11 and r.short_edge_faces == 0
    assert r.duplicate_faces == 1
    assert r.non_manifold_edges == 1 and r.non_manifold_vertices == 2
    # The "holes" are bridged by zero-area slivers: exact welding leaves no boundary edge.
    assert r.closed and r.boundary_edges == 0
    assert r.shells == 2
    # SOURCES.md says 15; we count closed contacts too (T-junction vertices on edges, point
    # and segment touching): 57 pairs, 42 faces, confirmed by the rational brute force below.
    assert r.self_intersecting_faces == 42 and r.intersecting_pairs == 57
    assert not r.printable


def test_trimesh_not_convex():
    mesh = load("trimesh_not_convex.obj")
    r = check_mesh(mesh)
    cross_check_with_trimesh(mesh, r)
    assert r.triangles == 96 and r.welded_vertices == 44
    assert r.non_manifold_edges == 12 and r.shells == 10 and r.vertex_components == 1
    assert r.non_manifold_vertices == 20
    assert r.closed and r.oriented
    assert r.self_intersecting_faces == 60 and r.intersecting_pairs == 156
    assert not r.printable


@pytest.mark.parametrize("name", ["trimesh_wallhole.obj", "trimesh_shared.STL"])
def test_broken_meshes_match_rational_brute_force(name):
    mesh = load(name)
    pairs, _ = self_intersecting_pairs(mesh.vertices, mesh.faces)
    np.testing.assert_array_equal(pairs, fraction_reference(mesh.vertices, mesh.faces))
    np.testing.assert_array_equal(pairs, brute_force_pairs(mesh.vertices, mesh.faces))


@pytest.mark.parametrize("name", ["trimesh_soup.stl", "trimesh_not_convex.obj"])
def test_broken_meshes_match_brute_force(name):
    mesh = load(name)
    pairs, _ = self_intersecting_pairs(mesh.vertices, mesh.faces)
    np.testing.assert_array_equal(pairs, brute_force_pairs(mesh.vertices, mesh.faces))
    slow, _ = self_intersecting_pairs(mesh.vertices, mesh.faces, numba_exact=False)
    np.testing.assert_array_equal(pairs, slow)


# ---------------------------------------------------------------------------------------------
# clean real bones
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name",
    [
        "femur_shapeworks_m03_L_proximal.ply",
        "tibia_VHF_left_muscle-growth.stl",
        "sacrum_VHM_left_muscle-growth.stl",
    ],
)
def test_clean_bones_are_printable(name):
    mesh = load(name)
    r = check_mesh(mesh)
    assert r.printable, r
    assert r.shells == 1 and r.vertex_components == 1
    assert r.self_intersecting_faces == 0 and r.closed and r.oriented
    assert r.volume_mm3 > 1e5
    assert r.triangles == mesh.n_faces


def test_femur_survives_float32_rounding():
    mesh = load("femur_shapeworks_m03_L_proximal.ply")
    r = check_mesh(Mesh(mesh.vertices.astype(np.float32), mesh.faces))
    assert r.printable and r.welded_vertices == 15002


# ---------------------------------------------------------------------------------------------
# constructed cases
# ---------------------------------------------------------------------------------------------


def test_cube_passes():
    r = check_mesh(Mesh(*cube()))
    assert r.printable and r.shells == 1 and r.triangles == 12
    assert r.volume_mm3 == pytest.approx(1.0)
    assert r.edge_length_mm == pytest.approx({"min": 1.0, "mean": (12 + 6 * 2**0.5) / 18,
                                              "max": 2**0.5})  # fmt: skip


def test_cube_as_soup_is_welded_exactly():
    r = check_mesh(soup_of(cube()))
    assert r.printable and r.welded_vertices == 8


def test_negative_zero_welds_with_zero():
    v, f = cube()
    tris = v[f].copy()
    tris[tris == 0.0] = -0.0
    tris[0] = v[f[0]]  # one face keeps +0.0
    r = check_mesh(Mesh(tris.reshape(-1, 3), np.arange(36).reshape(-1, 3)))
    assert r.printable and r.welded_vertices == 8


def test_no_tolerance_welding():
    v, f = cube()
    tris = v[f].copy()
    tris[0, 0] += 1e-12  # a 1e-12 mm crack must not be welded away
    r = check_mesh(Mesh(tris.reshape(-1, 3), np.arange(36).reshape(-1, 3)))
    assert not r.closed and r.boundary_edges == 4 and not r.printable


def test_flipped_face_is_not_oriented():
    v, f = cube()
    f[5] = f[5, ::-1]
    r = check_mesh(Mesh(v, f))
    assert not r.oriented and r.misoriented_edges == 3
    assert r.closed and r.self_intersecting_faces == 0 and not r.printable


def test_inside_out_cube_is_not_printable():
    v, f = cube()
    r = check_mesh(Mesh(v, f[:, ::-1]))
    assert r.closed and r.oriented and r.volume_mm3 == pytest.approx(-1.0)
    assert not r.printable


def test_removed_face_is_open():
    v, f = cube()
    r = check_mesh(Mesh(v, f[1:]))
    assert not r.closed and r.boundary_edges == 3 and not r.printable
    assert r.non_manifold_edges == 0 and r.non_manifold_vertices == 0


def test_duplicated_face():
    v, f = cube()
    r = check_mesh(Mesh(v, np.vstack([f, f[3:4, [1, 2, 0]]])))
    assert r.duplicate_faces == 1 and not r.printable
    assert r.non_manifold_edges == 3  # its edges now have 3 faces
    assert r.self_intersecting_faces == 0  # a duplicate, not counted twice


def test_zero_area_face():
    v, f = cube()
    v = np.vstack([v, [[0.5, 0.0, 0.0]]])  # midpoint of edge 0-1
    f = np.vstack([f, [[0, 8, 1]]])
    r = check_mesh(Mesh(v, f))
    assert r.zero_area_faces == 1 and r.degenerate_faces == 1 and not r.printable


def test_repeated_vertex_face_is_degenerate():
    v, f = cube()
    r = check_mesh(Mesh(v, np.vstack([f, [[0, 0, 1]]])))
    assert r.zero_area_faces == 1 and r.short_edge_faces == 1 and r.degenerate_faces == 1


def test_zero_area_faces_in_the_intersection_test():
    v, f = cube()
    # A repeated-vertex face lying on cube edge 0-1 only touches its neighbours there.
    r = check_mesh(Mesh(v, np.vstack([f, [[0, 0, 1]]])))
    assert r.self_intersecting_faces == 0
    # A collinear sliver along edge 0-1 through a new midpoint vertex: also only touching.
    v2 = np.vstack([v, [[0.5, 0, 0]]])
    assert check_mesh(Mesh(v2, np.vstack([f, [[0, 8, 1]]]))).self_intersecting_faces == 0
    # A segment-like face piercing the bottom at (0.5, 0.5, 0), on the diagonal 0-2: it meets
    # both bottom triangles; a sliver leaving vertex 0 into the bottom face meets that face.
    v3 = np.vstack([v, [[0.5, 0.5, -0.5], [0.5, 0.5, 0.5], [0.75, 0.25, 0]]])
    pairs, _ = self_intersecting_pairs(v3, np.vstack([f, [[8, 8, 9]]]))
    assert pairs.tolist() == [[0, 12], [1, 12]]
    pairs, _ = self_intersecting_pairs(v3, np.vstack([f, [[0, 10, 10]]]))
    assert pairs.tolist() == [[1, 12]]
    for faces in (np.vstack([f, [[8, 8, 9]]]), np.vstack([f, [[0, 10, 10]]])):
        np.testing.assert_array_equal(
            self_intersecting_pairs(v3, faces)[0], fraction_reference(v3, faces)
        )


def test_short_edge_tolerance():
    v, f = cube()
    v = np.vstack([v, v[6] + [1e-5, 0, 0]])
    f = f.copy()
    f[f == 6] = 8
    mesh = Mesh(v, np.vstack([f, [[6, 8, 5]]]))
    assert check_mesh(mesh).short_edge_faces >= 1
    assert check_mesh(mesh, min_edge_tol=1e-6).short_edge_faces == 0


def test_interpenetrating_cubes():
    r = check_mesh(soup_of(cube(), cube((0.5, 0.5, 0.5))))
    assert r.self_intersecting_faces > 0 and r.shells == 2 and not r.printable
    assert r.closed and r.oriented
    assert r.self_intersecting_faces == 12  # the 6 faces of each cube that bound the overlap


def test_cubes_touching_at_a_vertex():
    r = check_mesh(soup_of(cube(), cube((1.0, 1.0, 1.0))))
    assert r.non_manifold_vertices == 1
    assert r.shells == 2 and r.vertex_components == 1
    assert r.self_intersecting_faces == 0 and r.closed and r.oriented
    assert not r.printable


def test_cubes_glued_face_to_face():
    # Side by side along x: the squares at x = 1 coincide but are split by crossing diagonals,
    # so each triangle of one overlaps both of the other (coplanar overlap).
    r = check_mesh(soup_of(cube(), cube((1.0, 0.0, 0.0))))
    assert r.duplicate_faces == 0 and r.non_manifold_edges == 4 and not r.printable
    assert r.intersecting_pairs == 4 and r.self_intersecting_faces == 4
    # With the same diagonal the glued triangles are duplicates (opposite normals) instead.
    v, f = cube((1.0, 0.0, 0.0))
    f[10:12] = [[3, 0, 7], [0, 4, 7]]
    r = check_mesh(soup_of(cube(), (v, f)))
    assert r.duplicate_faces == 2 and r.self_intersecting_faces == 0 and not r.printable


def test_tetrahedron_has_no_intersections():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    r = check_mesh(Mesh(v, f))
    assert r.printable and r.self_intersecting_faces == 0 and r.intersecting_pairs == 0


def test_fold_over_on_shared_edge_intersects():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.4, 0.0]], dtype=float)
    folded, _ = self_intersecting_pairs(v, np.array([[0, 1, 2], [1, 0, 3]]))
    assert folded.tolist() == [[0, 1]]
    v[3] = [0.3, -0.4, 0.0]  # the same pair unfolded: only the edge is shared
    flat, _ = self_intersecting_pairs(v, np.array([[0, 1, 2], [1, 0, 3]]))
    assert flat.tolist() == []
    v[3] = [0.3, 0.4, 0.2]  # a sharp but proper crease
    crease, _ = self_intersecting_pairs(v, np.array([[0, 1, 2], [1, 0, 3]]))
    assert crease.tolist() == []


def test_shared_vertex_pairs():
    base = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    # sharing vertex 0 only and crossing the other triangle: intersect
    pierce = [[0, 0, 0], [0.2, 0.2, -1], [0.2, 0.2, 1]]
    cross = self_intersecting_pairs(*tri_mesh(base, pierce))[0]
    assert cross.tolist() == [[0, 1]]
    # sharing vertex 0, coplanar and overlapping near it: intersect
    over = self_intersecting_pairs(*tri_mesh(base, [[0, 0, 0], [1, 1, 0], [-1, 1, 0]]))[0]
    assert over.tolist() == [[0, 1]]
    # sharing vertex 0, coplanar, on opposite sides: touching only there
    apart = self_intersecting_pairs(*tri_mesh(base, [[0, 0, 0], [-1, 0, 0], [0, -1, 0]]))[0]
    assert apart.tolist() == []
    # an edge of one lying along an edge of the other beyond the shared vertex: intersect
    along = self_intersecting_pairs(*tri_mesh(base, [[0, 0, 0], [0.5, 0, 0], [0, 0, 1]]))[0]
    assert along.tolist() == [[0, 1]]


def test_nearly_coincident_triangles_are_disjoint():
    t = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    pairs, _ = self_intersecting_pairs(*tri_mesh(t, t + [0, 0, 1e-9]))
    assert pairs.tolist() == []
    pairs, _ = self_intersecting_pairs(*tri_mesh(t, t[::-1] + [1e-9, 1e-9, 0]))
    assert pairs.tolist() == [[0, 1]]  # the same, shifted within the plane: coplanar overlap


@pytest.mark.parametrize(
    ("dz", "expected"), [(2.0**-40, []), (0.0, [[0, 1]]), (-(2.0**-40), [[0, 1]])]
)
def test_exact_touching_far_from_origin(dz, expected):
    # A vertical triangle whose lowest vertex is just above / on / just below a horizontal one,
    # 400 mm from the origin where the float filter alone cannot decide.
    o = 400.0
    flat = [[o, o, o], [o + 1, o, o], [o, o + 1, o]]
    up = [[o + 0.25, o + 0.25, o + dz], [o + 0.25, o + 0.75, o + 1], [o + 0.5, o + 0.25, o + 1]]
    pairs, _ = self_intersecting_pairs(*tri_mesh(flat, up))
    assert pairs.tolist() == expected
    ref = exact_faces_intersect(np.array(flat), np.array(up), [])
    assert ref == bool(expected)


def test_vertex_on_edge_t_junction_touches():
    pairs, _ = self_intersecting_pairs(
        *tri_mesh([[0, 0, 0], [2, 0, 0], [0, 2, 0]], [[1, 0, 0], [1, -1, 0], [2, -1, 1]])
    )
    assert pairs.tolist() == [[0, 1]]


# ---------------------------------------------------------------------------------------------
# exactness of the predicates and of the whole pipeline
# ---------------------------------------------------------------------------------------------


def fraction_orient3d(p):
    a, b, c = ([Fraction(x) - Fraction(y) for x, y in zip(q, p[3], strict=True)] for q in p[:3])
    det = (
        a[2] * (b[0] * c[1] - c[0] * b[1])
        + b[2] * (c[0] * a[1] - a[0] * c[1])
        + c[2] * (a[0] * b[1] - b[0] * a[1])
    )
    return (det > 0) - (det < 0)


def test_orientation_predicates_are_exact():
    rng = np.random.default_rng(7)
    ws = np.empty(WS_SIZE)
    ambiguous = 0
    for n in range(1500):
        if n % 3 == 0:  # d near the plane of a, b, c, far from the origin
            p = rng.normal(size=(3, 3)) * rng.choice([1e-3, 1.0, 50.0])
            u, w = rng.random(2)
            d = p[0] + u * (p[1] - p[0]) + w * (p[2] - p[0]) + rng.normal(size=3) * 1e-16
            V = np.vstack([p, d]) + rng.choice([0.0, 400.0])
        elif n % 3 == 1:  # exactly coplanar / collinear points on a grid
            V = rng.integers(-3, 4, size=(4, 3)) * 0.1
            V[:, rng.integers(3)] = 0.3
        else:  # nearly collinear
            a, b = rng.normal(size=(2, 3))
            V = np.array([a + t * b for t in rng.random(4)]) + 100.0
        V = np.ascontiguousarray(V, dtype=float)
        ref = fraction_orient3d(V)
        assert o3d(V, 0, 1, 2, 3, ws) == ref
        assert predicates._exact_o3d(V, 0, 1, 2, 3, ws) == ref
        ambiguous += o3d(V, 0, 1, 2, 3, np.empty(0)) == AMBIG
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            fr = [[Fraction(V[r, i]), Fraction(V[r, j])] for r in range(3)]
            det = (fr[0][0] - fr[2][0]) * (fr[1][1] - fr[2][1]) - (fr[0][1] - fr[2][1]) * (
                fr[1][0] - fr[2][0]
            )
            assert o2d(V, 0, 1, 2, k, ws) == (det > 0) - (det < 0)
    assert ambiguous > 300  # the exact stage really was exercised


@pytest.mark.parametrize("seed", range(3))
def test_random_soups_broad_phase_equals_brute_force(seed):
    v, f = random_soup(seed)
    pairs, _ = self_intersecting_pairs(v, f)
    assert len(pairs) > 0
    np.testing.assert_array_equal(pairs, brute_force_pairs(v, f))  # same exact test, all pairs
    np.testing.assert_array_equal(pairs, fraction_reference(v, f))  # other algorithm, rational
    slow, n_exact = self_intersecting_pairs(v, f, numba_exact=False)  # filter + rational
    np.testing.assert_array_equal(pairs, slow)


def test_multi_level_grid_equals_brute_force():
    rng = np.random.default_rng(3)
    small = rng.random((300, 1, 3)) * [1, 1, 0.05] + 0.02 * rng.normal(size=(300, 3, 3))
    big = np.array(
        [
            [[-0.5, -0.5, 0.01], [1.5, -0.5, 0.03], [0.5, 1.5, 0.02]],
            [[0.2, 0.1, -0.4], [0.3, 0.9, 0.5], [0.35, 0.5, 0.45]],
            [[-1, 0.5, 0.02], [2, 0.5, 0.02], [0.5, 0.6, 0.03]],
        ]
    )
    v, f = tri_mesh(*small, *big)
    V, F = weld_vertices(v, f)
    lo, hi, ext = intersection._face_boxes(V, F)
    assert len(np.unique(intersection._grid_plan(lo, hi, ext).levels)) >= 3
    pairs, _ = self_intersecting_pairs(v, f)
    assert len(pairs) > 20
    np.testing.assert_array_equal(pairs, brute_force_pairs(v, f))


def test_results_are_deterministic_and_order_independent():
    mesh = load("trimesh_not_convex.obj")
    r1, r2 = check_mesh(mesh).to_dict(), check_mesh(mesh).to_dict()
    assert r1 == r2
    perm = np.random.default_rng(0).permutation(mesh.n_faces)
    r3 = check_mesh(Mesh(mesh.vertices, mesh.faces[perm])).to_dict()
    for k in CONTRACT_KEYS - {"volume_mm3", "edge_length_mm"}:
        assert r3[k] == r1[k], k
    assert r3["volume_mm3"] == pytest.approx(r1["volume_mm3"])


# ---------------------------------------------------------------------------------------------
# report contract and errors
# ---------------------------------------------------------------------------------------------


def test_report_json_contract():
    r = check_mesh(load("trimesh_wallhole.obj"))
    d = r.to_dict()
    assert CONTRACT_KEYS <= set(d)
    assert set(d["edge_length_mm"]) == {"min", "mean", "max"}
    assert json.loads(json.dumps(d)) == d
    assert d["printable"] is False and isinstance(d["shells"], int)


def test_self_intersections_can_be_skipped():
    r = check_mesh(load("trimesh_soup.stl"), self_intersections=False)
    assert r.self_intersecting_faces == 0 and not r.self_intersections_checked


def test_empty_and_single_face_meshes():
    r = check_mesh(Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)))
    assert r.triangles == 0 and r.shells == 0 and not r.printable
    r = check_mesh(Mesh(*tri_mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]])))
    assert r.boundary_edges == 3 and r.shells == 1 and not r.printable


def test_invalid_input_raises():
    v, f = cube()
    v[2, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        check_mesh(Mesh(v, f))
    v, f = cube()
    with pytest.raises(InputError, match="outside"):
        check_mesh(Mesh(v, np.vstack([f, [[0, 1, 8]]])))


# ---------------------------------------------------------------------------------------------
# cross-check with admesh
# ---------------------------------------------------------------------------------------------

ADMESH = shutil.which("admesh")
# CI sets this so that a missing cross-check tool fails the run instead of skipping quietly
REQUIRE_CROSSCHECKS = os.environ.get("BONESCAFFOLD_REQUIRE_CROSSCHECKS") == "1"
needs_admesh = pytest.mark.skipif(
    ADMESH is None and not REQUIRE_CROSSCHECKS,
    reason="admesh not installed: apt-get install admesh",
)
# a decimal number as printf("%f") or ("%g") writes it
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def write_binary_stl(path: Path, mesh: Mesh) -> Mesh:
    """Write a binary STL with numpy; returns the mesh as stored (float32 coordinates)."""
    t = mesh.vertices.astype(np.float32)[mesh.faces]
    rec = np.zeros(len(t), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])  # admesh's volume uses these normals
    rec["n"] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    rec["v"] = t
    with open(path, "wb") as fh:
        fh.write(b"bonescaffold test".ljust(80, b" "))
        fh.write(np.uint32(len(t)).tobytes())
        fh.write(rec.tobytes())
    return Mesh(t.reshape(-1, 3).astype(np.float64), np.arange(3 * len(t)).reshape(-1, 3))


def admesh_counts(path: Path) -> dict:
    if ADMESH is None:
        pytest.fail(
            "admesh not installed (BONESCAFFOLD_REQUIRE_CROSSCHECKS=1): apt-get install admesh"
        )
    raw = subprocess.run(
        [ADMESH, "--exact", "--normal-directions", str(path)],
        capture_output=True,
        timeout=120,
        check=False,  # admesh exits 0 whatever it finds
    ).stdout
    # admesh echoes the 80-byte header with whatever bytes follow it in memory (not
    # NUL-terminated), so the output is bytes, not text: decode leniently and parse only the
    # statistics after the "Size" banner, which the header cannot reach
    out = raw.decode("ascii", errors="replace")
    start = out.rfind("== Size ==")
    assert start >= 0, f"no statistics in admesh output:\n{out}"
    out = out[start:]

    def first(label: str) -> float:
        m = re.search(rf"^{re.escape(label)}\s*:\s*({_NUM})", out, re.MULTILINE)
        assert m, f"{label!r} missing from admesh output:\n{out}"
        return float(m.group(1))

    volume = re.search(rf"\bVolume\s*:\s*({_NUM})", out)
    assert volume, f"'Volume' missing from admesh output:\n{out}"

    return {
        "facets": int(first("Number of facets")),
        "disconnected": int(first("Total disconnected facets")),
        "three_free": int(first("Facets with 3 disconnected edges")),
        "parts": int(first("Number of parts")),
        "degenerate": int(first("Degenerate facets")),
        "reversed": int(first("Facets reversed")),
        "backwards": int(first("Backwards edges")),
        "volume": float(volume.group(1)),
    }


@needs_admesh
@pytest.mark.parametrize(
    "name",
    [
        "femur_shapeworks_m03_L_proximal.ply",
        "tibia_VHF_left_muscle-growth.stl",
        "trimesh_shared.STL",
        "trimesh_soup.stl",
        "flipped cube",
        "open cube",
    ],
)
def test_admesh_agrees(name, tmp_path):
    if name == "flipped cube":
        v, f = cube((10, 10, 10), 5.0)
        f[0] = f[0, ::-1]
        mesh = Mesh(v, f)
    elif name == "open cube":
        v, f = cube((10, 10, 10), 5.0)
        mesh = Mesh(v, f[1:])
    else:
        mesh = load(name)
    stored = write_binary_stl(tmp_path / "m.stl", mesh)
    a = admesh_counts(tmp_path / "m.stl")
    r = check_mesh(stored)
    assert a["facets"] == r.triangles
    assert a["parts"] == r.shells
    assert a["degenerate"] == r.zero_area_faces  # none of these has a collinear sliver
    assert (a["disconnected"] == 0) == r.closed
    if r.shells == r.triangles:  # a soup: every facet is alone
        assert a["three_free"] == r.triangles == r.boundary_edges // 3
    assert (a["reversed"] == 0 and a["backwards"] == 0) == r.oriented
    if r.closed and r.oriented:
        assert a["volume"] == pytest.approx(r.volume_mm3, rel=1e-4)
