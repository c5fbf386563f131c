"""The design studio without a browser: opening cases, clicks, undo, computing, saving.

The engine runs on the phantom at a coarse voxel, once per module: one studio computes and
the tests that need its results ask it again (served from its warm workflow).
"""

import shutil
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from bonescaffold.app.display import DISPLAY_TRIANGLES
from bonescaffold.app.edits import default_roi, point
from bonescaffold.app.studio import Preview, Studio, Superseded
from bonescaffold.design.frame import Cylinder
from bonescaffold.errors import BonescaffoldError, InputError, ParameterError
from bonescaffold.mesh.check import check_mesh
from bonescaffold.mesh.core import Mesh
from bonescaffold.mesh.io import read_mesh, write_mesh
from bonescaffold.workflow.demo import DEMO_VOXEL_MM, example_recipe_text
from bonescaffold.workflow.recipe import load_recipe, parse_recipe, recipe_to_toml
from bonescaffold.workflow.recipe_keys import set_key

DATA = Path(__file__).resolve().parents[1] / "data"
VOLUME = DATA / "vertebra_L2_verse004_seg_spineFE-benchmark.nii.gz"
#: two rays that meet the phantom's bone near the ROI's middle (z 48..112 on the z axis)
RAY_X = ((200.0, 0.0, 80.0), (-1.0, 0.0, 0.0))
RAY_Y = ((0.0, 200.0, 90.0), (0.0, -1.0, 0.0))


@pytest.fixture(scope="module")
def wd(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("studio").resolve()


@pytest.fixture(scope="module")
def opened(wd) -> Studio:
    """``Studio.open`` on the phantom (read only: tests do not edit it)."""
    return Studio.open(wd, draft_voxel=1.0)


@pytest.fixture(scope="module")
def phantom(opened) -> tuple[Mesh, list[int]]:
    """The phantom's bone surface and labels as ``opened`` built them: the other studios on
    the phantom are given them (``bone=``) instead of building the phantom again."""
    return opened.bone, opened.labels


@pytest.fixture(scope="module")
def coarse(opened):
    """The phantom's recipe at 0.8 mm without the porous conversion."""
    r = set_key(opened.recipe, "voxel", 0.8)
    r = set_key(r, "porous.a", None)
    return set_key(r, "porous.b", None)


@pytest.fixture(scope="module")
def computed(coarse, wd, phantom):
    """A studio on the coarse recipe and its first computation."""
    s = Studio(coarse, wd, draft_voxel=1.0, bone=phantom)
    return s, s.compute()


@pytest.fixture(scope="module")
def bone_stl(opened, wd) -> Path:
    path = wd / "bone.stl"
    write_mesh(opened.bone, path)
    return path


def on_face(mesh: Mesh, p, face: int, tol: float = 1e-6) -> bool:
    """True when ``p`` lies in triangle ``face`` of ``mesh`` (its plane and barycentrics)."""
    a, b, c = mesh.vertices[mesh.faces[face]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    if abs(float(np.dot(p - a, n))) > tol:
        return False
    uv, *_ = np.linalg.lstsq(np.column_stack([b - a, c - a]), p - a, rcond=None)
    return uv[0] >= -tol and uv[1] >= -tol and uv.sum() <= 1.0 + tol


# opening -----------------------------------------------------------------------------------
def test_open_the_phantom(opened, wd):
    assert opened.workdir == wd
    assert opened.recipe.input.phantom_seed == 0
    assert opened.recipe.voxel == DEMO_VOXEL_MM
    assert opened.recipe.bodies == ("a", "b")
    assert opened.labels == []
    assert opened.source is None
    assert opened.bone.n_faces > 1000
    # the phantom's 375 k triangles are drawn reduced to the default budget
    assert 0.9 * DISPLAY_TRIANGLES <= opened.bone_view.n_faces <= DISPLAY_TRIANGLES
    assert opened.history.labels() == [("opened", True)]
    assert opened.refusal is None and opened.last is None
    # the ROI's axis runs through the bone
    mid = 0.5 * (np.array(opened.recipe.roi.p0) + np.array(opened.recipe.roi.p1))
    lo, hi = opened.bone.vertices.min(axis=0), opened.bone.vertices.max(axis=0)
    assert np.all(mid > lo) and np.all(mid < hi)


def test_open_refuses_what_it_cannot_open(wd):
    (wd / "notes.txt").write_text("not a case")
    (wd / "bad.toml").write_text("[input]\nphantom_seed = 0\n\nvoxel = -1\n")
    for name in ("missing.stl", "notes.txt", "../elsewhere.stl", "/etc/hostname"):
        with pytest.raises(InputError) as exc:
            Studio.open(wd, name)
        assert "\n" not in str(exc.value)
    with pytest.raises(InputError) as exc:
        Studio.open(wd, "bad.toml")
    assert "\n" not in str(exc.value)


def test_open_a_mesh_file(bone_stl, opened, wd):
    s = Studio.open(wd, "bone.stl")
    assert s.recipe.input.mesh == str(bone_stl)
    assert s.recipe.input.phantom_seed is None
    assert s.bone.n_faces == opened.bone.n_faces
    assert s.recipe.roi == Cylinder(**default_roi(s.bone.vertices))
    # the femur's long axis is z: the default ROI runs along it, inside the bone's extent
    assert abs(s.recipe.roi.axis[2]) > 0.95
    lo, hi = s.bone.vertices.min(axis=0), s.bone.vertices.max(axis=0)
    for p in (s.recipe.roi.p0, s.recipe.roi.p1):
        assert np.all(np.array(p) > lo) and np.all(np.array(p) < hi)
    assert s.recipe.roi.length == pytest.approx((hi[2] - lo[2]) / 3.0, rel=0.05)
    # saved next to the mesh, the recipe names it relative to itself
    saved = s.save("from-mesh.toml")
    assert 'mesh = "bone.stl"' in saved.read_text()
    assert load_recipe(saved) == s.recipe


def test_open_a_label_volume(wd):
    path = wd / "vertebra.nii.gz"
    shutil.copyfile(VOLUME, path)
    data = np.asarray(nib.load(path).dataobj)
    want = sorted(int(v) for v in np.unique(data) if v != 0)
    assert len(want) > 1
    s = Studio.open(wd, "vertebra.nii.gz")
    assert s.labels == want
    assert s.recipe.input.volume == str(path)
    assert s.recipe.input.labels is None
    assert s.bone.n_faces > 0
    one = Studio.open(wd, "vertebra.nii.gz", label=want[0])
    assert one.recipe.input.labels == [want[0]]
    assert one.labels == want
    assert 0 < one.bone.n_faces < s.bone.n_faces
    lo, hi = s.bone.vertices.min(axis=0), s.bone.vertices.max(axis=0)
    assert np.all(one.bone.vertices.min(axis=0) >= lo - 1.5)
    assert np.all(one.bone.vertices.max(axis=0) <= hi + 1.5)


# pointing, history -------------------------------------------------------------------------
def test_two_flange_clicks_add_a_flange_and_undo_redo(coarse, wd, phantom):
    s = Studio(coarse, wd, bone=phantom)
    s.placement.tool = "flange"
    first, none = s.click(*RAY_X)
    assert none is None
    assert first is not None
    # the hit is the nearest crossing of the ray with the bone, on its face
    o, d = (np.array(v) for v in RAY_X)
    np.testing.assert_allclose(first.point, o + first.distance * d, atol=1e-9)
    assert on_face(s.bone, first.point, first.face)
    assert all(h.distance >= first.distance for h in s.picker.hits(*RAY_X))
    assert s.placement.pending == [point(first)]
    assert len(s.history.steps) == 1

    second, new = s.click(*RAY_Y)
    assert on_face(s.bone, second.point, second.face)
    assert new is not None
    assert len(new.flange) == len(coarse.flange) + 1
    f = new.flange[-1]
    assert f.line == (tuple(point(first)), tuple(point(second)))
    np.testing.assert_allclose(f.line[0], first.point, atol=5e-4)
    np.testing.assert_allclose(f.line[1], second.point, atol=5e-4)
    assert f.body == "a"
    assert list(new.flange[:-1]) == list(coarse.flange)
    assert s.recipe == new
    assert s.history.labels()[-1] == (f"flange {len(coarse.flange)} added on body a", True)

    assert s.undo() == coarse
    assert s.recipe == coarse
    assert s.undo() is None
    assert s.redo() == new
    assert s.recipe == new
    assert s.redo() is None


def test_a_click_that_misses_the_bone_changes_nothing(coarse, wd, phantom):
    s = Studio(coarse, wd, bone=phantom)
    s.placement.tool = "flange"
    origin, _ = RAY_X
    assert s.click(origin, (1.0, 0.0, 0.0)) == (None, None)  # pointing away from the bone
    assert s.placement.pending == []
    assert s.recipe == coarse and len(s.history.steps) == 1


def test_roi_clicks_use_the_middle_of_the_bone(coarse, wd, phantom):
    s = Studio(coarse, wd, bone=phantom)
    s.placement.tool = "roi"
    low = ((200.0, 0.0, 60.0), (-1.0, 0.0, 0.0))
    high = ((200.0, 0.0, 120.0), (-1.0, 0.0, 0.0))
    c0, c1 = s.picker.pick_center(*low), s.picker.pick_center(*high)
    surface, new = s.click(*low)
    assert new is None
    assert not np.allclose(surface.point, c0.point)  # the centre is inside, not on the surface
    _, new = s.click(*high)
    assert new.roi.p0 == tuple(point(c0))
    assert new.roi.p1 == tuple(point(c1))
    assert new.roi.radius == coarse.roi.radius
    assert s.history.labels()[-1] == ("ROI axis placed", True)


def test_a_dragged_control_is_one_history_step(coarse, wd, phantom):
    s = Studio(coarse, wd, bone=phantom)
    for v in (20.0, 21.0, 22.0):
        s.edit("roi.radius", v, dragging=True)
    assert len(s.history.steps) == 2
    assert s.recipe.roi.radius == 22.0
    assert s.history.labels()[-1] == ("roi.radius = 22", True)
    s.end_gesture()
    s.edit("roi.radius", 23.0, dragging=True)
    assert len(s.history.steps) == 3
    s.edit("voxel", 0.9)
    assert len(s.history.steps) == 4
    with pytest.raises(ParameterError) as exc:
        s.edit("roi.radius", -1.0)
    assert exc.value.key == "roi.radius"
    assert len(s.history.steps) == 4
    assert s.recipe.roi.radius == 23.0
    assert s.undo().voxel == 0.8
    assert s.undo().roi.radius == 22.0


# computing ---------------------------------------------------------------------------------
def test_compute_gives_one_mesh_per_body(computed, coarse):
    s, prev = computed
    assert isinstance(prev, Preview)
    assert prev.complete
    assert prev.recipe == coarse
    assert prev.voxel == 0.8 and not prev.draft
    assert set(prev.solids) == {"a", "b"}
    for mesh in prev.solids.values():
        assert mesh.n_faces > 100
        assert np.all(np.isfinite(mesh.vertices))
    names = [name for name, _ in prev.stages]
    for stage in ("bone", "roi", "bodies", "solid_mesh_a", "solid_mesh_b", "insertion"):
        assert stage in names
    assert sorted(prev.order) == ["a", "b"]
    for d in prev.directions.values():
        assert np.linalg.norm(d) == pytest.approx(1.0)
    assert set(prev.insertion) == {"a", "b"}
    assert set(prev.checks) == {"solid_a", "solid_b"}
    assert all(c["printable"] for c in prev.checks.values())
    assert prev.porous == {} and prev.evaluation == {}


def test_an_unchanged_recipe_is_served_warm(computed):
    s, first = computed
    seen, each = [], []
    again = s.compute(on_meshes=seen.append, on_mesh=lambda node, m: each.append((node, m)))
    assert again.complete
    assert again.stages == []  # nothing ran again
    assert seen == [again]
    # each body's mesh, as it was made (this recipe has no porous bodies)
    assert [n for n, _ in each] == ["solid/a", "solid/b"]
    assert all(m is again.solids[n[-1]] for n, m in each)
    assert s.last is again
    for b in ("a", "b"):
        np.testing.assert_array_equal(again.solids[b].vertices, first.solids[b].vertices)
        np.testing.assert_array_equal(again.solids[b].faces, first.solids[b].faces)


def test_a_refusal_keeps_the_last_good_preview(computed):
    s, _ = computed
    good = s.compute()
    far = set_key(s.recipe, "roi.p0", [500.0, 0.0, 48.0])
    far = set_key(far, "roi.p1", [500.0, 0.0, 112.0])
    try:
        with pytest.raises(BonescaffoldError) as exc:
            s.compute(far)
        assert "\n" not in str(exc.value)
        assert s.refusal is not None
        assert s.refusal.key.startswith("roi")
        assert s.refusal.concerns("roi")
        assert not s.refusal.concerns("flange")
        assert s.refusal.message == str(exc.value)
        assert "roi.p0" in s.refusal.message
        assert s.last is good
        assert s.recipe == good.recipe  # computing another recipe records nothing
    finally:
        back = s.compute()
    assert s.refusal is None
    assert back.complete and s.last is back


def test_a_superseded_computation_stops(computed):
    s, _ = computed
    good = s.compute()
    with pytest.raises(Superseded):
        s.compute(superseded=lambda: True)
    assert s.last is good
    calls = []

    def after_one_step():
        calls.append(1)
        return len(calls) > 1

    with pytest.raises(Superseded) as exc:
        s.compute(superseded=after_one_step)
    assert exc.value.args == ("solid_mesh_a",)  # stopped right after the bodies
    assert s.last is good


def test_colliding_points(computed, coarse, wd, phantom):
    fresh = Studio(coarse, wd, bone=phantom)
    assert fresh.colliding_points("a", 5.0).shape == (0, 3)  # nothing computed
    s, _ = computed
    prev = s.compute()
    first = prev.order[0]
    seated = s.colliding_points(first, 0.0)
    assert seated.ndim == 2 and seated.shape[1] == 3
    # pushed 3 mm past its seat, the first body is in the bone
    pushed = s.colliding_points(first, -3.0)
    assert pushed.shape[1] == 3 and len(pushed) > 10
    bone = s.workflow(s.recipe).get("bone")
    assert np.all(bone.sample(pushed) < 0)
    few = s.colliding_points(first, -3.0, max_points=10)
    assert 0 < len(few) <= 10
    assert {tuple(p) for p in few} <= {tuple(p) for p in pushed}


def test_export_writes_printable_bodies(computed, wd):
    s, _ = computed
    s.compute()
    report = s.export("out")
    out = wd / "out"
    assert set(report["bodies"]) == {"a", "b"}
    for b in ("a", "b"):
        mesh = read_mesh(out / f"solid_{b}.stl")
        rep = check_mesh(mesh, max_shells=1)
        assert rep.printable
        assert rep.shells == 1
    assert (out / "bone.stl").is_file()
    assert load_recipe(out / "recipe.toml").voxel == 0.8
    for name in (".", "../elsewhere", "/tmp/out"):
        with pytest.raises(InputError):
            s.export(name)


# saving ------------------------------------------------------------------------------------
def test_a_recipe_file_saved_unchanged_is_the_same_bytes(opened, wd, phantom):
    r = set_key(opened.recipe, "voxel", 0.8)
    text = recipe_to_toml(r)
    (wd / "r.toml").write_bytes(text.encode("utf-8"))
    s = Studio.open(wd, "r.toml", bone=phantom)
    assert s.recipe == r
    assert s.source == (wd / "r.toml", text)
    copy = s.save("copy.toml")
    assert copy == wd / "copy.toml"
    assert copy.read_bytes() == (wd / "r.toml").read_bytes()


def hand_written() -> str:
    text = example_recipe_text()
    assert "voxel = 0.3\n" in text
    return text.replace("voxel = 0.3\n", "voxel = 0.8\n")


def test_a_hand_written_recipe_saved_unchanged_keeps_its_comments(wd, phantom):
    text = hand_written()
    (wd / "hand.toml").write_bytes(text.encode("utf-8"))
    s = Studio.open(wd, "hand.toml", bone=phantom)
    assert s.recipe.voxel == 0.8
    assert s.save("hand-copy.toml").read_bytes() == text.encode("utf-8")
    # an edit undone is no change either
    s.edit("roi.radius", 25.0)
    s.undo()
    assert s.save("hand-copy2.toml").read_bytes() == text.encode("utf-8")


def test_an_edited_recipe_saves_what_was_edited(wd, phantom):
    (wd / "hand2.toml").write_bytes(hand_written().encode("utf-8"))
    s = Studio.open(wd, "hand2.toml", bone=phantom)
    s.edit("roi.radius", 25.0)
    s.edit("flange.1", None)
    saved = s.save("edited.toml")
    text = saved.read_text(encoding="utf-8")
    assert parse_recipe(text) == s.recipe
    assert s.recipe.roi.radius == 25.0 and len(s.recipe.flange) == 1
    # saving again gives the same bytes, and so does the file opened and saved unchanged
    assert s.save("edited-twice.toml").read_bytes() == saved.read_bytes()
    again = Studio.open(wd, "edited.toml", bone=phantom)
    assert again.recipe == s.recipe
    assert again.save("edited-again.toml").read_bytes() == saved.read_bytes()


def test_save_refuses_names_outside_or_not_toml(coarse, wd, phantom):
    s = Studio(coarse, wd, bone=phantom)
    for name in ("../outside.toml", "/tmp/outside.toml", ".hidden.toml", "design.txt", "design"):
        with pytest.raises(InputError) as exc:
            s.save(name)
        assert "\n" not in str(exc.value)
    assert not (wd.parent / "outside.toml").exists()
    assert not (wd / "design.txt").exists() and not (wd / "design").exists()


def test_an_unchanged_recipe_saved_in_another_folder_still_finds_its_input(bone_stl, wd):
    case = wd / "cases" / "case.toml"
    case.parent.mkdir(exist_ok=True)
    roi = default_roi(read_mesh(bone_stl).vertices)
    case.write_text(
        '[input]\nmesh = "../bone.stl"\n\n'
        f"[roi]\np0 = {roi['p0']}\np1 = {roi['p1']}\nradius = {roi['radius']}\n"
    )
    s = Studio.open(wd, "cases/case.toml")
    assert s.recipe.input.mesh == str(bone_stl)
    saved = s.save("design.toml")  # the page's default name: in the working folder
    assert load_recipe(saved).input.mesh == str(bone_stl)
