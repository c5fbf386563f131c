"""The meshes drawn in the browser: reduced to a triangle budget, close to the engine's."""

import numpy as np
import pytest
import trimesh

from bonescaffold.app.display import DISPLAY_TRIANGLES, display_mesh
from bonescaffold.errors import ParameterError
from bonescaffold.mesh.core import Mesh


def _sphere(subdivisions: int = 5, radius: float = 10.0) -> Mesh:
    tm = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces), name="sphere")


def test_a_mesh_within_the_budget_is_drawn_as_it_is():
    mesh = _sphere(3)  # 1280 triangles
    assert display_mesh(mesh, max_triangles=1280) is mesh
    assert display_mesh(mesh) is mesh
    assert display_mesh(mesh, max_triangles=0) is mesh  # 0: full detail


def test_a_fine_mesh_is_reduced_to_the_budget_and_keeps_its_shape():
    mesh = _sphere(5)
    assert mesh.n_faces == 20480
    small = display_mesh(mesh, max_triangles=2000)
    assert 1800 <= small.n_faces <= 2000
    assert small.name == "sphere"
    f = small.faces
    assert f.min() >= 0 and f.max() < small.n_vertices
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    # quadric collapse keeps the vertices on the sphere (a vertex-clustering average or a
    # coarser icosphere would pull them inwards by far more)
    r = np.linalg.norm(small.vertices[np.unique(f)], axis=1)
    assert np.abs(r - 10.0).max() < 0.05
    # still a closed surface: every edge shared by two triangles
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert np.all(counts == 2)
    # consistently oriented outwards: the signed volume is the sphere's
    tm = trimesh.Trimesh(small.vertices, f, process=False)
    assert tm.volume == pytest.approx(4 / 3 * np.pi * 1000.0, rel=0.01)
    # the input is untouched
    assert mesh.n_faces == 20480


def test_the_default_budget_reduces_the_phantom_bone():
    from bonescaffold.app.studio import _bone_surface
    from bonescaffold.workflow.demo import phantom_recipe

    bone, _ = _bone_surface(phantom_recipe())
    assert bone.n_faces > 3 * DISPLAY_TRIANGLES
    view = display_mesh(bone)
    assert 0.9 * DISPLAY_TRIANGLES <= view.n_faces <= DISPLAY_TRIANGLES
    # the drawn bone spans the same box as the bone, to well under a voxel
    assert np.abs(view.vertices.min(0) - bone.vertices.min(0)).max() < 0.1
    assert np.abs(view.vertices.max(0) - bone.vertices.max(0)).max() < 0.1


def test_a_negative_budget_is_refused():
    with pytest.raises(ParameterError, match="max_triangles"):
        display_mesh(_sphere(2), max_triangles=-1)


def test_reductions_from_two_threads_give_what_each_gives_alone():
    """The library keeps its working mesh in globals: the engine thread and a page event
    reducing at once must not mix their meshes."""
    import threading

    a = _sphere(6)
    tm = trimesh.creation.capsule(height=30.0, radius=8.0, count=[160, 160])
    b = Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))
    alone = [display_mesh(m, max_triangles=4000) for m in (a, b)]
    for _ in range(4):
        out: list = [None, None]

        def run(i, m, out=out):
            out[i] = display_mesh(m, max_triangles=4000)

        threads = [threading.Thread(target=run, args=(i, m)) for i, m in enumerate((a, b))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for got, want in zip(out, alone, strict=True):
            assert np.array_equal(got.faces, want.faces)
            assert np.array_equal(got.vertices, want.vertices)
