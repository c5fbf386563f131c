"""The lattice path of the self-intersection test gives the general test's answer, or none.

Cross-checked against :func:`~bonescaffold.mesh.intersection.intersecting_pairs` (the general
broad phase and the same exact predicates) on kernel meshes as made and as stored, on kernel
meshes whose vertices are moved (along their lattice edges and inside their cells, which keeps
the structure, and anywhere, which breaks it), on every mesh in ``tests/data`` with a claimed
lattice, and on hand-made meshes that break each verified property.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bonescaffold.kernel import composite, fields
from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
from bonescaffold.mesh.check import check_mesh
from bonescaffold.mesh.core import Mesh
from bonescaffold.mesh.intersection import intersecting_pairs
from bonescaffold.mesh.io import read_mesh
from bonescaffold.mesh.lattice_intersection import lattice_intersecting_pairs
from bonescaffold.mesh.predicates import zero_area_faces
from bonescaffold.mesh.stored import as_stored
from bonescaffold.mesh.weld import weld_vertices

DATA = Path(__file__).resolve().parents[1] / "data"


def _blob(seed: int, voxel: float):
    """A union of random spheres and capsules (mm), meshed without decimation."""
    rng = np.random.default_rng(seed)
    like = fields.box([-12.0] * 3, [12.0] * 3, voxel)
    parts = [fields.sphere(rng.uniform(-5, 5, 3), rng.uniform(2, 6), like=like) for _ in range(3)]
    parts.append(fields.capsule(rng.uniform(-6, 6, 3), rng.uniform(-6, 6, 3), 1.5, like=like))
    return levelset_to_mesh(composite.union_all(parts))


def _general(mesh: Mesh) -> np.ndarray:
    v, f = weld_vertices(mesh.vertices, mesh.faces)
    return intersecting_pairs(v, f, zero_area_faces(v, f))[0]


def _lattice(mesh: Mesh, voxel: float):
    v, f = weld_vertices(mesh.vertices, mesh.faces)
    return lattice_intersecting_pairs(v, f, voxel)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("voxel", [0.37, 0.5])
def test_kernel_meshes_take_the_lattice_path_and_agree(seed, voxel):
    made = _blob(seed, voxel)
    assert made.lattice_voxel == voxel
    for mesh in (made, as_stored(made)):
        found = _lattice(mesh, voxel)
        assert found is not None, "a marching-cubes mesh is a lattice mesh"
        assert found[0].shape == (0, 2) and found[1] == 0
        assert _general(mesh).shape == (0, 2)
        plain = Mesh(mesh.vertices, mesh.faces)
        assert check_mesh(mesh).to_dict() == check_mesh(plain).to_dict()


def test_decimated_meshes_claim_no_lattice():
    like = fields.box([-8.0] * 3, [8.0] * 3, 0.5)
    mesh = levelset_to_mesh(fields.sphere([0.3, 0.1, -0.2], 5.0, like=like), adaptivity=0.5)
    assert mesh.lattice_voxel is None


def _moved_along_structure(mesh: Mesh, voxel: float, rng, scale: float) -> Mesh:
    """Each vertex moved within what holds it: along its lattice edge, or inside its cell."""
    v = mesh.vertices.copy()
    n = np.round(v / voxel)
    on = np.isclose(v, n * voxel, rtol=0.0, atol=1e-9)
    lo = np.floor(v / voxel) * voxel
    for a in range(3):
        free = ~on[:, a]
        t = (v[free, a] - lo[free, a]) / voxel + rng.uniform(-scale, scale, free.sum())
        v[free, a] = lo[free, a] + np.clip(t, 0.01, 0.99) * voxel
    return Mesh(v, mesh.faces)


@pytest.mark.parametrize("seed", range(6))
def test_moves_that_keep_the_structure_give_the_general_answer(seed):
    rng = np.random.default_rng(100 + seed)
    voxel = 0.5
    mesh = _moved_along_structure(_blob(seed, voxel), voxel, rng, scale=0.9)
    found = _lattice(mesh, voxel)
    general = _general(mesh)
    assert found is not None
    np.testing.assert_array_equal(found[0], general)


@pytest.mark.parametrize("seed", range(4))
def test_moves_that_break_the_structure_fall_back(seed):
    rng = np.random.default_rng(200 + seed)
    voxel = 0.5
    mesh = _blob(seed, voxel)
    v = mesh.vertices.copy()
    pick = rng.choice(len(v), size=max(1, len(v) // 50), replace=False)
    v[pick] += rng.normal(0.0, 0.4, (len(pick), 3))  # off their lattice edges
    moved = Mesh(v, mesh.faces, lattice_voxel=voxel)
    assert _lattice(moved, voxel) is None
    plain = Mesh(v, mesh.faces)
    assert check_mesh(moved).to_dict() == check_mesh(plain).to_dict()


@pytest.mark.parametrize("path", sorted(p for p in DATA.iterdir() if p.suffix in (".stl", ".ply")))
@pytest.mark.parametrize("voxel", [0.5, 1.0])
def test_meshes_of_other_tools_with_a_claimed_lattice_check_alike(path, voxel):
    units = "m" if "soup" in path.name else "mm"
    mesh = read_mesh(path, units=units)
    claimed = Mesh(mesh.vertices, mesh.faces, lattice_voxel=voxel)
    assert check_mesh(claimed).to_dict() == check_mesh(mesh).to_dict()


# hand-made lattice meshes, voxel 1: cells are unit boxes ------------------------------------
def _two_cells_crossing_in_their_face() -> Mesh:
    """Two triangles of the cells [0,1]³ and [1,2]×[0,1]², each with an edge in the shared
    face x = 1 joining opposite sides of it, the two edges crossing at (1, 0.5, 0.5)."""
    v = np.array(
        [
            [1.0, 0.0, 0.5],  # on the face's side y = 0
            [1.0, 1.0, 0.5],  # y = 1
            [0.5, 0.5, 0.5],  # centre of the first cell
            [1.0, 0.5, 0.0],  # z = 0
            [1.0, 0.5, 1.0],  # z = 1
            [1.5, 0.5, 0.5],  # centre of the second cell
        ]
    )
    return Mesh(v, np.array([[0, 1, 2], [3, 4, 5]]), lattice_voxel=1.0)


def test_edges_crossing_in_a_cell_face_fall_back_to_the_general_test():
    mesh = _two_cells_crossing_in_their_face()
    assert _lattice(mesh, 1.0) is None
    np.testing.assert_array_equal(_general(mesh), [[0, 1]])
    assert check_mesh(mesh).self_intersecting_faces == 2


def test_edges_meeting_in_a_cell_face_at_a_shared_vertex_take_the_lattice_path():
    v = _two_cells_crossing_in_their_face().vertices[[0, 1, 2, 3, 5]]
    # the second cell's edge in the face now runs from side z = 0 to the first's end on y = 1
    f = np.array([[0, 1, 2], [3, 1, 4]])
    found = lattice_intersecting_pairs(v, f, 1.0)
    assert found is not None and found[0].shape == (0, 2)
    assert _general(Mesh(v, f)).shape == (0, 2)


@pytest.mark.parametrize(
    "vertex",
    [
        [1.0, 0.3, 0.6],  # on one lattice plane only (inside a cell face)
        [1.0, 1.0, 1.0],  # on three (a lattice corner)
    ],
)
def test_a_vertex_neither_in_a_lattice_edge_nor_in_a_cell_falls_back(vertex):
    v = np.array([vertex, [0.5, 0.2, 0.3], [0.2, 0.6, 0.4], [0.7, 0.7, 0.1]])
    assert lattice_intersecting_pairs(v, np.array([[0, 1, 2], [1, 3, 2]]), 1.0) is None


def test_two_vertices_on_one_lattice_edge_fall_back():
    v = np.array([[0.2, 0.0, 0.0], [0.7, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, 0.4, 0.6]])
    assert lattice_intersecting_pairs(v, np.array([[0, 1, 2], [1, 3, 2]]), 1.0) is None


def test_a_triangle_spanning_two_cells_falls_back():
    v = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [0.5, 0.5, 0.3], [0.4, 0.2, 0.6]])
    assert lattice_intersecting_pairs(v, np.array([[0, 1, 2], [0, 2, 3]]), 1.0) is None


def test_intersecting_triangles_of_one_cell_are_found():
    # two triangles inside the cell [0,1]³ piercing each other, vertices on lattice edges
    v = np.array(
        [
            [0.5, 0.0, 0.0],  # edge along x at y = 0, z = 0
            [0.0, 1.0, 0.5],  # edge along z at x = 0, y = 1
            [1.0, 1.0, 0.5],  # edge along z at x = 1, y = 1
            [0.5, 1.0, 0.0],  # edge along x at y = 1, z = 0
            [0.0, 0.3, 1.0],  # edge along y at x = 0, z = 1
            [1.0, 0.3, 1.0],  # edge along y at x = 1, z = 1
        ]
    )
    f = np.array([[0, 1, 2], [3, 4, 5]])
    found = lattice_intersecting_pairs(v, f, 1.0)
    general = _general(Mesh(v, f))
    assert found is not None
    np.testing.assert_array_equal(found[0], general)
    np.testing.assert_array_equal(general, [[0, 1]])
