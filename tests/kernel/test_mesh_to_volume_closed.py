"""The sign of a closed mesh counted along one axis: the same field as the vote of three."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from bonescaffold.kernel import mesh_to_volume as m2v
from bonescaffold.kernel.levelset import index_box
from bonescaffold.kernel.mesh_to_volume import mesh_to_levelset
from bonescaffold.mesh.core import Mesh
from bonescaffold.mesh.io import read_mesh

DATA = Path(__file__).resolve().parents[1] / "data"


def _sphere(radius: float = 6.0, centre=(0.13, -0.07, 0.02)) -> Mesh:
    tm = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    return Mesh(np.asarray(tm.vertices) + centre, np.asarray(tm.faces))


def _torus() -> Mesh:
    tm = trimesh.creation.torus(major_radius=8.0, minor_radius=2.5)
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))


def _two_spheres_touching_a_wall() -> Mesh:
    """Two closed spheres, one nested inside the other (a cavity: inner faces reversed)."""
    a, b = _sphere(6.0), _sphere(3.0)
    return Mesh(
        np.concatenate([a.vertices, b.vertices]),
        np.concatenate([a.faces, b.faces[:, ::-1] + len(a.vertices)]),
    )


def _three_axes(mesh: Mesh, voxel: float) -> tuple[np.ndarray, int]:
    """The field by the vote of three axes (the path for meshes that are not closed)."""
    v, f, _ = m2v._clean_for_sign(mesh)
    used = v[np.unique(f)]
    band = 3 * voxel
    offset, shape = index_box(used.min(axis=0), used.max(axis=0), voxel, pad_mm=band + voxel)
    values, _, abstained, _ = m2v._raster(
        v, f, offset, shape, np.zeros(3, np.int64), shape, voxel, band, True, closed=False
    )
    return values, abstained


CLOSED = {
    "sphere": (_sphere, 0.3),
    "torus": (_torus, 0.25),
    "sphere with a cavity": (_two_spheres_touching_a_wall, 0.3),
    "femur": (lambda: read_mesh(DATA / "femur_shapeworks_m03_L_proximal.ply"), 0.8),
    "sacrum": (lambda: read_mesh(DATA / "sacrum_VHM_left_muscle-growth.stl"), 0.8),
}


@pytest.mark.parametrize("name", list(CLOSED))
def test_closed_meshes_are_recognised_and_signed_as_by_the_vote(name):
    make, voxel = CLOSED[name]
    mesh = make()
    assert m2v._clean_for_sign(mesh)[2], "a closed, consistently oriented mesh"
    one = mesh_to_levelset(mesh, voxel).values
    three, abstained = _three_axes(mesh, voxel)
    assert abstained == 0
    assert one.shape == three.shape
    assert (one < 0).sum() > 1000 and (np.abs(one) < one.max()).sum() > 1000
    # the same distances everywhere; the sign too, but for samples within rounding of the
    # surface (1e-12 voxel), where the axes' crossings may round to either side of them
    np.testing.assert_array_equal(np.abs(one), np.abs(three))
    differ = np.signbit(one) != np.signbit(three)
    assert np.all(np.abs(one[differ]) <= 1e-12 * voxel) and differ.sum() <= 1e-4 * one.size


def test_a_mesh_with_an_inverted_patch_is_closed_once_repaired():
    mesh = _sphere()
    faces = mesh.faces.copy()
    faces[:40] = faces[:40, ::-1]
    assert m2v._clean_for_sign(Mesh(mesh.vertices, faces))[2]


@pytest.mark.parametrize(
    "what",
    ["hole", "boundary of a patch", "non-manifold edge"],
)
def test_meshes_that_are_not_closed_are_voted_on(what):
    mesh = _sphere()
    v, f = mesh.vertices, mesh.faces
    if what == "hole":
        f = f[5:]
    elif what == "boundary of a patch":
        f = f[: len(f) // 2]
    else:  # a fin: a third face on an edge of the sphere
        extra = np.asarray([v[f[0, 0]] + [0.0, 0.0, 3.0]])
        v = np.concatenate([v, extra])
        f = np.concatenate([f, [[f[0, 1], f[0, 0], len(v) - 1]]])
    assert not m2v._clean_for_sign(Mesh(v, f))[2]


def test_a_ray_that_does_not_close_falls_back_to_the_vote(monkeypatch):
    """Were a mesh taken for closed that is not (here: a sphere with a hole, declared closed),
    the z rays through the hole do not close, and the field is the vote's all the same."""
    mesh = _sphere()
    holed = Mesh(mesh.vertices, mesh.faces[3:])
    honest = mesh_to_levelset(holed, 0.3)
    real = m2v._clean_for_sign
    calls = []

    def claims_closed(m):
        v, f, closed = real(m)
        assert not closed
        calls.append(1)
        return v, f, True

    monkeypatch.setattr(m2v, "_clean_for_sign", claims_closed)
    fooled = mesh_to_levelset(holed, 0.3)
    assert calls == [1]
    np.testing.assert_array_equal(fooled.values, honest.values)
    assert (honest.values < 0).sum() > 1000
