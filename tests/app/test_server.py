"""The studio's page without a browser: its handlers called as the browser's events would
call them, checking the recipe, the history, the controls' state and where a refusal is
shown, and that the engine keeps working after one."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from bonescaffold.workflow.demo import phantom_recipe
from bonescaffold.workflow.recipe import recipe_to_toml

CLIENT = SimpleNamespace(client_id=1)  # an event from a browser (the app's own have None)


@pytest.fixture(scope="module")
def app(tmp_path_factory, free_port):
    from bonescaffold.app.server import StudioApp
    from bonescaffold.app.studio import Studio

    work = tmp_path_factory.mktemp("studio")
    (work / "case.toml").write_text(recipe_to_toml(phantom_recipe(voxel=1.0, porous=False)))
    studio = Studio.open(work, "case.toml", draft_voxel=1.0)
    a = StudioApp(studio, port=free_port(), settle_s=0.05)
    assert a.worker.idle(900)  # a new install compiles its kernels on the first design
    yield a
    a.stop()


def _settle(app) -> None:
    """Wait for the draft, the timer that ends the gesture and the final design."""
    import time

    time.sleep(0.2)
    assert app.worker.idle(600)


def _from_browser(handle, value) -> None:
    """As if the browser set ``handle`` to ``value``: its callbacks see a client."""
    handle._impl.value = value
    for cb in list(handle._impl.update_cb):
        cb(SimpleNamespace(client=CLIENT, client_id=1, target=handle))


def _control(app, label: str):
    return next(b.handle for b in app._bindings if b.handle.label == label)


def _refusals(app) -> dict[str, str]:
    return {g: md.content for g, md in app.refusal_md.items() if md.content}


def test_first_design_is_drawn(app):
    assert app.studio.last is not None and app.studio.last.complete
    assert {"bone", "solid/a", "solid/b"} <= set(app._nodes)
    assert app.status.content.startswith("**design**")
    assert app.undo_btn.disabled and app.redo_btn.disabled
    assert app.insertion_plot is not None
    # the plot sits in the insertion folder, not below the tabs
    assert app.insertion_plot._impl.parent_container_id == app._insertion_box._impl.uuid


def test_validation_refusal_shown_by_its_group_and_changes_nothing(app):
    before = app.studio.recipe
    assert not app.edit("roi.radius", -3.0)
    assert app.studio.recipe == before
    assert "refused" in app.refusal_md["roi"].content
    assert set(_refusals(app)) == {"roi"}
    assert _control(app, "radius (mm)").value == before.roi.radius
    assert app.edit("roi.radius", before.roi.radius + 1.0)
    assert _refusals(app) == {}
    _settle(app)
    app._undo_redo(app.studio.undo, None)
    assert app.studio.recipe == before
    _settle(app)


def test_engine_refusal_keeps_last_design_and_recovers(app):
    good = app.studio.last
    n = len(app.studio.recipe.flange)
    assert n >= 1
    assert app.edit("flange.0.line", [[60.0, 60.0, 200.0], [70.0, 60.0, 200.0]])
    _settle(app)
    assert "refused" in app.refusal_md["flange"].content
    assert set(_refusals(app)) == {"flange"}
    assert "last good design stays" in app.status.content
    assert app.studio.last is good  # still what is drawn
    app._undo_redo(app.studio.undo, None)
    _settle(app)
    assert _refusals(app) == {}
    assert app.status.content.startswith("**design**")
    assert app.studio.last.recipe == app.studio.recipe


def test_engine_refusal_named_only_in_its_message_goes_to_its_group(app, monkeypatch):
    from bonescaffold.errors import ParameterError

    err = ParameterError("body b, finish: key clearance_mm: body b is (nearly) empty")
    assert err.full_key is None  # the recipe key is only spelled in the message
    good = app.studio.last

    def refuse(*args, **kwargs):
        raise err

    with monkeypatch.context() as mp:  # the engine refuses the next design
        mp.setattr(app.studio, "compute", refuse)
        app.recompute(draft=False)
        _settle(app)
        assert set(_refusals(app)) == {"clearance_mm"}
        assert "is (nearly) empty" in app.refusal_md["clearance_mm"].content
        assert "last good design stays" in app.status.content
        assert app.studio.last is good
    app.recompute(draft=False)
    _settle(app)
    assert _refusals(app) == {}
    assert app.status.content.startswith("**design**")


def test_second_approach_off_and_on(app):
    r0 = app.studio.recipe
    _from_browser(app.two, False)
    r = app.studio.recipe
    assert len(r.approach) == 1 and all(f.body == "a" for f in r.flange)
    assert _control(app, "b: angle (°)").disabled
    assert app.porous_body.options == ("a",) and app.flange_body.options == ("a",)
    _settle(app)
    assert "solid/b" not in app._nodes and "split" not in app._nodes
    _from_browser(app.two, True)
    r = app.studio.recipe
    assert len(r.approach) == 2
    angle = _control(app, "b: angle (°)")
    assert not angle.disabled and angle.value == r.approach[1].angle_deg
    assert app.porous_body.options == ("a", "b")
    _settle(app)
    assert "solid/b" in app._nodes
    while app.studio.recipe != r0:
        app._undo_redo(app.studio.undo, None)
    _settle(app)


def test_architecture_switches_enable_the_right_controls(app):
    _from_browser(app.porous_body, "a")
    assert app.use_target.disabled and app.graded.disabled  # solid: nothing to solve or grade
    _from_browser(app.arch, "bcc")
    p = app.studio.recipe.porous["a"]
    assert p.architecture == "bcc"
    assert p.strut_diameter >= 2 * app.studio.recipe.voxel  # a size the voxel resolves
    assert not _control(app, "cell size (mm)").disabled
    assert _control(app, "seeds inside").disabled
    assert not app.use_target.disabled
    boundary = _control(app, "boundary (open: cut at the surface)")
    assert not boundary.disabled and boundary.value == "closed"
    _from_browser(boundary, "open")
    assert app.studio.recipe.porous["a"].boundary == "open"
    _from_browser(app.arch, "gyroid")
    p = app.studio.recipe.porous["a"]
    assert p.thickness is not None and p.strut_diameter is None
    _from_browser(app.use_target, True)
    assert app.studio.recipe.porous["a"].porosity == 0.7
    assert _control(app, "strut / wall (mm)").disabled
    assert not _control(app, "porosity target").disabled
    _from_browser(app.use_target, False)
    _from_browser(app.graded, True)
    g = app.studio.recipe.porous["a"].grading
    assert g is not None and g.far >= 2 * app.studio.recipe.voxel
    assert not _control(app, "at the bone (mm)").disabled
    _from_browser(app.graded, False)
    _from_browser(app.arch, "voronoi")
    assert not _control(app, "seeds inside").disabled
    assert _control(app, "cell size (mm)").disabled
    _from_browser(app.arch, "none (solid)")
    assert "a" not in app.studio.recipe.porous
    assert app.arch.value == "none (solid)"
    labels = [t for t, _ in app.studio.history.labels()]
    assert labels[-1] == "body a: solid"
    _settle(app)
    assert app.studio.refusal is None


def test_pore_diameter_target_replaces_the_given_cell_and_back(app):
    _from_browser(app.porous_body, "a")
    _from_browser(app.arch, "gyroid")
    assert not app.use_pore.disabled
    _from_browser(app.use_pore, True)
    p = app.studio.recipe.porous["a"]
    assert p.pore_diameter == 4.0 and p.cell_size is None and p.thickness is not None
    assert _control(app, "cell size (mm)").disabled
    assert not _control(app, "pore Ø target (mm)").disabled
    _from_browser(app.use_pore, False)
    p = app.studio.recipe.porous["a"]
    assert p.pore_diameter is None and p.cell_size is not None
    _from_browser(app.arch, "voronoi")
    _from_browser(app.use_pore, True)
    p = app.studio.recipe.porous["a"]
    assert p.pore_diameter == 4.0 and p.n_random is None
    assert _control(app, "seeds inside").disabled
    _from_browser(app.use_pore, False)
    assert app.studio.recipe.porous["a"].n_random == 600
    _from_browser(app.cell_graded, True)
    p = app.studio.recipe.porous["a"]
    assert p.cell_grading is not None and p.n_random is None
    assert app.use_pore.disabled and _control(app, "seeds inside").disabled
    assert not _control(app, "cell far (mm)").disabled
    _from_browser(_control(app, "cell far (mm)"), 9.0)
    assert app.studio.recipe.porous["a"].cell_grading.far == 9.0
    _from_browser(app.cell_graded, False)
    p = app.studio.recipe.porous["a"]
    assert p.cell_grading is None and p.n_random == 600
    assert _control(app, "cell far (mm)").disabled
    _from_browser(app.arch, "none (solid)")
    assert app.use_pore.disabled
    _settle(app)


def _ray_at(point, direction=(1.0, 0.0, 0.0)):
    d = np.asarray(direction, dtype=np.float64)
    d /= np.linalg.norm(d)
    return SimpleNamespace(
        ray_origin=tuple(np.asarray(point) - 200.0 * d), ray_direction=tuple(d), client=CLIENT
    )


def test_guide_curve_by_clicks_is_selected_and_editable(app):
    r = app.studio.recipe
    mid = 0.5 * (np.asarray(r.roi.p0) + np.asarray(r.roi.p1))
    n = len(r.guided.curves)
    _from_browser(app.curve_sel, "new curve")
    app._set_tool("guide")
    app._on_click(_ray_at(mid + [0.0, 0.0, -4.0]))
    assert len(app.studio.recipe.guided.curves) == n  # one point is not a curve yet
    app._on_click(_ray_at(mid + [0.0, 0.0, -8.0]))
    assert len(app.studio.recipe.guided.curves) == n + 1
    assert app.curve_sel.value == f"curve {n}"  # the new curve is the one selected
    assert app.point_sel.max == 1
    app._delete_guide(last_point=False)
    assert len(app.studio.recipe.guided.curves) == n
    assert app.studio.history.labels()[-1][0] == f"guide curve {n} deleted"
    _settle(app)


def test_missed_click_says_so(app):
    app._set_tool("roi_p0")
    far = np.asarray(app.studio.recipe.roi.p0) + [0.0, 0.0, 1000.0]
    before = app.studio.recipe
    app._on_click(_ray_at(far))
    assert app.prompt.content.startswith("the click missed the bone")
    assert app.studio.recipe == before
    app._set_tool("none")


def test_flange_by_clicks_is_selected_and_deleted(app):
    r = app.studio.recipe
    n = len(r.flange)
    mid = 0.5 * (np.asarray(r.roi.p0) + np.asarray(r.roi.p1))
    app._set_tool("flange")
    app._on_click(_ray_at(mid + [0.0, 0.0, 5.0]))
    app._on_click(_ray_at(mid + [0.0, 0.0, 25.0]))
    assert len(app.studio.recipe.flange) == n + 1
    assert app.flange_sel.value.startswith(f"flange {n} ")
    assert _control(app, "width (mm)").value == app.studio.recipe.flange[n].width
    _from_browser(_control(app, "width (mm)"), 9.5)
    assert app.studio.recipe.flange[n].width == 9.5
    assert app.studio.recipe.flange[0].width == r.flange[0].width  # not another flange
    app._delete_flange()
    assert len(app.studio.recipe.flange) == n
    _settle(app)


def test_roi_handle_drag_end_edits_and_a_refusal_puts_it_back(app):
    h = app._handles["p0"]
    p0 = np.asarray(app.studio.recipe.roi.p0)
    start = SimpleNamespace(phase="start", target=h, client=CLIENT)
    app._on_drag_end(start, "p0")  # only the release moves the end point
    assert np.allclose(app.studio.recipe.roi.p0, p0)
    h.position = tuple(app.studio.recipe.roi.p1)  # onto the other end: refused
    app._on_drag_end(SimpleNamespace(phase="end", target=h, client=CLIENT), "p0")
    assert np.allclose(app.studio.recipe.roi.p0, p0)
    assert "refused" in app.refusal_md["roi"].content
    assert np.allclose(h.position, p0, atol=1e-3)
    h.position = tuple(p0 + [0.0, 0.0, 2.0])
    app._on_drag_end(SimpleNamespace(phase="end", target=h, client=CLIENT), "p0")
    assert np.allclose(app.studio.recipe.roi.p0, p0 + [0.0, 0.0, 2.0], atol=1e-3)
    assert app.studio.history.labels()[-1][0] == "ROI p0 dragged"
    _settle(app)
    app._undo_redo(app.studio.undo, None)
    assert np.allclose(h.position, p0, atol=1e-3)
    _settle(app)


def test_undo_redo_and_history_list(app):
    r0 = app.studio.recipe
    _from_browser(_control(app, "offset (mm)"), 3.0)
    _settle(app)
    assert "**→ split.offset_mm = 3**" in app.history_md.content
    app._undo_redo(app.studio.undo, None)
    assert app.studio.recipe == r0 and not app.redo_btn.disabled
    assert _control(app, "offset (mm)").value == r0.split.offset_mm
    app._undo_redo(app.studio.redo, None)
    assert app.studio.recipe.split.offset_mm == 3.0
    assert _control(app, "offset (mm)").value == 3.0
    app._undo_redo(app.studio.undo, None)
    _settle(app)


def test_save_export_and_open_another_entry(app):
    from bonescaffold.cases.phantom import malunited_femur
    from bonescaffold.mesh.io import write_mesh

    app._save()
    assert (app.studio.workdir / "design.toml").exists()
    assert "design.toml" in app.entries.options
    app.out_name.value = "out"
    app._export()
    _settle(app)
    assert app.export_md.content.startswith("wrote `out/`"), app.export_md.content
    assert (app.studio.workdir / "out" / "report.html").exists()
    write_mesh(malunited_femur().mesh(), app.studio.workdir / "femur.stl")
    app.entries.options = app._entry_options()
    app.entries.value = "femur.stl"
    app._open_entry()
    assert app.studio.recipe.input.mesh is not None
    assert app.studio.history.labels() == [("opened", True)]
    assert app.porous_body.options == ("a",)
    assert app.insertion_plot is None and "solid/b" not in app._nodes
    _settle(app)
    assert app.studio.last is not None and app.studio.last.complete
    assert "solid/a" in app._nodes
    # the server keeps working after a refused open
    app.entries.options = ("phantom", "nothing.stl")
    app.entries.value = "nothing.stl"
    app._open_entry()
    assert "refused" in app.refusal_md["input"].content
    assert app.studio.recipe.input.mesh is not None


def test_results_show_both_pore_means(app):
    _from_browser(app.porous_body, "a")
    _from_browser(app.arch, "gyroid")
    _settle(app)
    text = app.results_md.content
    row = next(line for line in text.splitlines() if "a gyroid" in line)
    assert "(" in row and "mm" in row, row  # all pores, and the whole cells in brackets
    assert "wholly inside" in text
    _from_browser(app.arch, "none (solid)")
    _settle(app)


def test_first_value_of_a_drag_is_computed_in_full_and_the_rest_as_drafts(app, monkeypatch):
    import time

    key = "roi.radius"
    r0 = app.studio.recipe.roi.radius
    calls: list[bool] = []
    monkeypatch.setattr(app, "recompute", lambda draft: calls.append(draft))
    app._cost[key] = 10.0  # a slow control: its values while it moves are drafts
    app._last_drag = -float("inf")
    assert app.edit(key, r0 + 0.5, dragging=True)  # a typed value or a click on the track
    assert calls == [False]
    assert app.edit(key, r0 + 1.0, dragging=True)  # the slider moves on
    assert calls == [False, True]
    time.sleep(app.settle_s + 0.3)  # at rest: the recipe's voxel follows the draft
    assert calls == [False, True, False]
    # after a rest, a new gesture starts in full again
    assert app.edit(key, r0 + 1.5, dragging=True)
    assert calls[-1] is False
    time.sleep(app.settle_s + 0.3)
    monkeypatch.undo()
    app._cost.pop(key)
    assert app.edit(key, r0)
    _settle(app)
    assert app.studio.last.recipe.roi.radius == r0


def test_detail_drawn_reduces_the_drawn_meshes_only(app):
    from bonescaffold.app.display import DISPLAY_TRIANGLES

    bone = app.studio.bone
    assert bone.n_faces > DISPLAY_TRIANGLES  # the phantom's 375 k triangles
    assert app.detail.value == f"≤ {DISPLAY_TRIANGLES // 1000} k triangles"
    assert 0 < len(app._nodes["bone"].faces) <= DISPLAY_TRIANGLES
    _from_browser(app.detail, "full")
    assert len(app._nodes["bone"].faces) == bone.n_faces
    assert app.studio.display_triangles == 0
    for b, m in app.studio.last.solids.items():
        assert len(app._nodes[f"solid/{b}"].faces) == m.n_faces
    _from_browser(app.detail, "≤ 50 k triangles")
    assert len(app._nodes["bone"].faces) <= 50_000
    # picking and the engine keep the full-resolution bone
    assert app.studio.bone is bone
    hit = app.studio.picker.pick(*_ray_at_bone(bone))
    assert hit is not None and 0 <= hit.face < bone.n_faces
    _from_browser(app.detail, f"≤ {DISPLAY_TRIANGLES // 1000} k triangles")


def _ray_at_bone(bone):
    """A ray from outside the bone's box at its centre line, towards it (origin, direction)."""
    lo, hi = bone.vertices.min(axis=0), bone.vertices.max(axis=0)
    mid = 0.5 * (lo + hi)
    origin = np.array([mid[0], lo[1] - 50.0, mid[2]])
    return origin, np.array([0.0, 1.0, 0.0])
