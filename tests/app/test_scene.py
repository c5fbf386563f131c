"""What the studio sends to the scene when a design changes, without a browser: a mesh already
drawn is not sent again, a porous body made from a body's previous shape is hidden while its
solid stands in for it, and the engine gives the browser its paint window unless a newer edit
is waiting."""

from __future__ import annotations

import dataclasses
import time

import pytest

from bonescaffold.mesh.core import Mesh
from bonescaffold.workflow.demo import phantom_recipe
from bonescaffold.workflow.recipe import recipe_to_toml


@pytest.fixture(scope="module")
def app(tmp_path_factory, free_port):
    from bonescaffold.app.server import StudioApp
    from bonescaffold.app.studio import Studio

    work = tmp_path_factory.mktemp("studio")
    (work / "case.toml").write_text(recipe_to_toml(phantom_recipe(voxel=0.5)))
    studio = Studio.open(work, "case.toml", draft_voxel=1.0)
    a = StudioApp(studio, port=free_port(), settle_s=0.05, paint_s=0.0)
    assert a.worker.idle(900)
    assert a.studio.last is not None, a.status.content
    assert a.studio.last.complete and set(a.studio.last.porous) == {"a", "b"}
    yield a
    a.stop()


def _moved(m: Mesh) -> Mesh:
    """A new mesh object: the body's next shape (moved 0.5 mm)."""
    return Mesh(m.vertices + [0.5, 0.0, 0.0], m.faces)


def test_the_complete_design_shows_porous_bodies_in_place_of_their_solids(app):
    for b in ("a", "b"):
        assert app._nodes[f"porous/{b}"].visible
        assert not app._nodes[f"solid/{b}"].visible


def test_an_unchanged_mesh_is_not_sent_again(app):
    last = app.studio.last
    before = {k: app._nodes[k] for k in ("solid/a", "solid/b", "porous/a", "porous/b")}
    app._draw_solids(last)
    app._draw_porous(last)
    for k, node in before.items():
        assert app._nodes[k] is node, k


def test_a_new_solid_hides_the_porous_body_of_the_old_one(app):
    last = app.studio.last
    solid_b = app._nodes["solid/b"]
    edited = dataclasses.replace(
        last, solids={"a": _moved(last.solids["a"]), "b": last.solids["b"]}, porous={}
    )
    try:
        app._draw_solids(edited)
        # body a changed: its porous body is stale, its new solid stands in for it
        assert not app._nodes["porous/a"].visible
        assert app._nodes["solid/a"].visible
        # body b did not: nothing sent, its porous body still shows
        assert app._nodes["solid/b"] is solid_b and not solid_b.visible
        assert app._nodes["porous/b"].visible
    finally:
        app._draw_solids(last)
        app._draw_porous(last)
    assert app._nodes["porous/a"].visible and not app._nodes["solid/a"].visible


def test_the_paint_window_waits_unless_a_newer_edit_waits(app):
    app.paint_s = 0.4
    try:
        t = time.monotonic()
        app._yield_to_paint(lambda: True)
        assert time.monotonic() - t < 0.1
        t = time.monotonic()
        app._yield_to_paint(lambda: False)
        assert time.monotonic() - t >= 0.4
    finally:
        app.paint_s = 0.0


def test_a_mesh_reduced_as_it_was_made_is_the_one_drawn(app):
    from bonescaffold.app.display import display_mesh

    bone = app.studio.bone  # above the budget: reduced
    mesh = _moved(bone)
    app._reduce_soon("solid/x", mesh)
    pending = app._pending["solid/x"]
    assert pending[0] is mesh
    view = app._drawn("solid/x", mesh)
    assert "solid/x" not in app._pending
    assert view is pending[2].result()
    assert view.n_faces == display_mesh(mesh, app.studio.display_triangles).n_faces
    # a mesh within the budget is drawn as it is: nothing to start
    small = app.studio.last.solids["b"]
    app._reduce_soon("solid/y", small)
    assert "solid/y" not in app._pending
    # a pending reduction of another mesh is not taken for this one
    app._reduce_soon("solid/x", _moved(mesh))
    again = app._drawn("solid/x", _moved(bone))
    assert again.n_faces <= app.studio.display_triangles
    app._drawn_meshes.pop("solid/x")


def test_the_approach_arrows_change_with_the_bodies(app):
    import numpy as np

    last = app.studio.last
    before = app._nodes["approach"]
    edited = dataclasses.replace(
        last,
        solids={"a": _moved(last.solids["a"]), "b": last.solids["b"]},
        porous={},
        directions={"a": [0.0, 0.0, 1.0], "b": last.directions["b"]},
    )
    try:
        app._draw_solids(edited)
        arrows = app._nodes["approach"]
        assert arrows is not before
        shaft = np.asarray(arrows.points)[0]  # body a's arrow: its tail, then its head
        along = (shaft[1] - shaft[0]) / np.linalg.norm(shaft[1] - shaft[0])
        np.testing.assert_allclose(along, [0.0, 0.0, 1.0], atol=1e-6)
    finally:
        app._draw_solids(last)
        app._draw_porous(last)
