"""Recipe edits by dotted key, and clicks on the bone turned into recipe edits."""

import numpy as np
import pydantic
import pytest

from bonescaffold.app.edits import NEW_FLANGE, Placement, default_roi, point, without_body_b
from bonescaffold.app.picking import Hit
from bonescaffold.errors import ParameterError
from bonescaffold.workflow.demo import phantom_recipe
from bonescaffold.workflow.recipe import Recipe
from bonescaffold.workflow.recipe_keys import get_key, set_key


@pytest.fixture(scope="module")
def two() -> Recipe:
    """The phantom's two-body recipe: flange 0 on a, flange 1 on b, porous a and b, one guide
    curve."""
    return phantom_recipe(voxel=0.8)


@pytest.fixture(scope="module")
def one(two) -> Recipe:
    """The same with one approach (body a only), built from its JSON form."""
    data = two.model_dump(mode="json")
    data["approach"] = data["approach"][:1]
    data["flange"] = [f for f in data["flange"] if f["body"] == "a"]
    del data["porous"]["b"]
    return Recipe.model_validate(data)


def hit(p, face: int = 0) -> Hit:
    return Hit(np.asarray(p, dtype=np.float64), face, 10.0, np.array([1.0, 0.0, 0.0]))


def unchanged(before: dict, after: Recipe) -> bool:
    return after.model_dump(mode="json") == before


# set_key -----------------------------------------------------------------------------------
def test_the_phantom_recipe_is_what_these_tests_expect(two, one):
    assert two.bodies == ("a", "b")
    assert [f.body for f in two.flange] == ["a", "b"]
    assert set(two.porous) == {"a", "b"}
    assert len(two.guided.curves) == 1
    assert one.bodies == ("a",)
    assert [f.body for f in one.flange] == ["a"]


@pytest.mark.parametrize(
    ("key", "value", "read"),
    [
        ("voxel", 0.5, lambda r: r.voxel),
        ("roi.radius", 20.0, lambda r: r.roi.radius),
        ("approach.0.angle_deg", 90.0, lambda r: r.approach[0].angle_deg),
        ("approach.1.elevation_deg", -20.0, lambda r: r.approach[1].elevation_deg),
        ("flange.0.width", 10.0, lambda r: r.flange[0].width),
        ("flange.1.screw_holes", 3, lambda r: r.flange[1].screw_holes),
        ("porous.a.cell_size", 5.0, lambda r: r.porous["a"].cell_size),
        ("porous.b.cell_size", 6.0, lambda r: r.porous["b"].cell_size),
        ("cavity.convexity", 0.5, lambda r: r.cavity.convexity),
        ("roi.p1", [0.0, 0.0, 100.0], lambda r: list(r.roi.p1)),
    ],
)
def test_set_key_sets_one_value(two, key, value, read):
    before = two.model_dump(mode="json")
    out = set_key(two, key, value)
    assert read(out) == value
    assert get_key(out, key) == value
    # everything else is as it was
    data = out.model_dump(mode="json")
    node = data
    parts = key.split(".")
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node[p]
    last = int(parts[-1]) if isinstance(node, list) else parts[-1]
    node[last] = get_key(two, key)
    assert data == before
    assert unchanged(before, two)


def test_adding_the_second_approach(one):
    out = set_key(one, "approach.1", {"angle_deg": 180.0, "elevation_deg": 10.0})
    assert out.bodies == ("a", "b")
    assert out.approach[1].angle_deg == 180.0
    assert out.approach[1].elevation_deg == 10.0
    assert out.approach[0] == one.approach[0]
    assert one.bodies == ("a",)


def test_deleting_a_flange_and_a_porous_body(two):
    out = set_key(two, "flange.1", None)
    assert list(out.flange) == [two.flange[0]]
    out = set_key(two, "porous.b", None)
    assert set(out.porous) == {"a"}
    assert out.porous["a"] == two.porous["a"]
    out = set_key(two, "flange.0", None)
    assert list(out.flange) == [two.flange[1]]
    assert len(two.flange) == 2


def test_appending_and_deleting_guide_curves(two):
    new = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    out = set_key(two, "guided.curves.1", new)
    assert len(out.guided.curves) == 2
    assert out.guided.curves[0] == two.guided.curves[0]
    np.testing.assert_array_equal(out.guided.curves[1], new)
    out = set_key(out, "guided.curves.0", None)
    assert len(out.guided.curves) == 1
    np.testing.assert_array_equal(out.guided.curves[0], new)


def test_an_absent_entry_deleted_and_a_new_body_table(one):
    out = set_key(one, "porous.b", None)  # deleting an absent entry changes nothing
    assert out == one
    r = set_key(one, "approach.1", {})
    r = set_key(r, "porous.b", {"architecture": "gyroid", "cell_size": 7.0, "thickness": 0.8})
    assert r.porous["b"].cell_size == 7.0


@pytest.mark.parametrize(
    ("key", "value", "names"),
    [
        ("roi.radius", -1.0, "radius"),
        ("roi.radius", float("nan"), ""),
        ("flange.0.thickness", 0.0, "greater than 0"),
        ("voxel", 0.0, "greater than 0"),
        ("voxel", "fine", "number"),
        ("approach.0.elevation_deg", 90.0, "89"),
        ("approach.0.angle_deg", 400.0, "360"),
        ("porous.a.architecture", "gyroid", "gyroid"),
        ("roi.colour", 1, "Extra inputs"),
        ("nonsense", 1, "Extra inputs"),
        ("voxel.a", 1, "not a recipe key"),
        ("flange.x.width", 1.0, "not a list index"),
        ("flange.5.width", 1.0, "no item 5"),
        ("flange.3", {"line": [[0, 0, 0], [1, 0, 0]]}, "no item 3"),
        ("approach.-1", None, "no item -1"),
        ("approach.2", {}, "one or two"),
        ("approach.1", None, "body 'b'"),  # flange 1 is on body b
        ("porous.c", {"architecture": "gyroid", "cell_size": 5.0, "thickness": 1.0}, "body 'c'"),
        ("guided.curves.0", [[1.0, 2.0, 3.0]], "at least 2 points"),
        ("flange.0.line", [[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]], "must differ"),
        ("roi.p1", [0.0, 0.0, 1e9], ""),
    ],
)
def test_refused_values_name_the_key(two, key, value, names):
    before = two.model_dump(mode="json")
    with pytest.raises(ParameterError) as exc:
        set_key(two, key, value)
    err = exc.value
    assert err.key == key
    assert "\n" not in str(err)
    assert str(err)
    assert names in str(err)
    assert unchanged(before, two)


def test_a_memory_refusal_names_the_key(two):
    # a ROI cylinder of a kilometre at 0.8 mm does not fit in memory
    with pytest.raises(ParameterError) as exc:
        set_key(two, "roi.radius", 9.0e4)
    assert exc.value.key == "roi.radius"
    assert "GiB" in str(exc.value)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("key", ["flange.0", "flange.0.width"])
def test_an_absent_item_of_an_empty_list_is_refused(one, key):
    r = set_key(one, "flange.0", None)
    assert len(r.flange) == 0
    with pytest.raises(ParameterError) as exc:
        set_key(r, key, None if key == "flange.0" else 5.0)
    assert exc.value.key == key


def test_an_index_out_of_range_says_how_many_items_there_are(one):
    assert len(one.approach) == 1
    with pytest.raises(ParameterError) as exc:
        set_key(one, "approach.2", {})
    assert "there are 1" in str(exc.value)


def test_recipes_are_frozen(two):
    with pytest.raises(pydantic.ValidationError):
        two.voxel = 0.1
    with pytest.raises(pydantic.ValidationError):
        two.roi.radius = 1.0


def test_get_key(two):
    assert get_key(two, "voxel") == 0.8
    assert get_key(two, "flange.1.body") == "b"
    assert get_key(two, "flange.7.body") is None
    assert get_key(two, "porous.c") is None
    assert get_key(two, "voxel.x") is None
    assert get_key(two, "roi.p0") == list(two.roi.p0)


# without_body_b ------------------------------------------------------------------------------
def test_without_body_b(two, one):
    out = without_body_b(two)
    assert out.bodies == ("a",)
    assert out.approach[0] == two.approach[0]
    assert all(f.body == "a" for f in out.flange)
    assert list(out.flange) == [two.flange[0]]
    assert set(out.porous) == {"a"}
    assert out == one
    assert without_body_b(one) == one
    assert two.bodies == ("a", "b")


# Placement ---------------------------------------------------------------------------------
def test_point_rounds_to_a_micrometre():
    assert point(hit([1.23449, -2.00049, 3.0])) == [1.234, -2.0, 3.0]
    assert all(type(x) is float for x in point(hit(np.float32([1, 2, 3]))))


def test_no_tool_does_nothing(two):
    pl = Placement()
    assert pl.click(two, hit([1.0, 2.0, 3.0]), None) == (None, "")
    assert pl.pending == []
    assert "choose a tool" in pl.prompt()


def test_roi_two_clicks_place_the_axis_at_the_centres(two):
    pl = Placement(tool="roi")
    assert "first end" in pl.prompt()
    first = pl.click(two, hit([5.0, 0.0, 40.0]), hit([0.12341, 0.5, 40.00049]))
    assert first == (None, "")
    assert "second end" in pl.prompt()
    new, label = pl.click(two, hit([5.0, 0.0, 120.0]), hit([-0.2, 1.23456, 119.9996]))
    assert new is not None and label == "ROI axis placed"
    assert new.roi.p0 == (0.123, 0.5, 40.0)
    assert new.roi.p1 == (-0.2, 1.235, 120.0)
    assert new.roi.radius == two.roi.radius
    assert pl.tool == "none" and pl.pending == []
    # nothing else changed
    assert new.model_copy(update={"roi": two.roi}) == two


def test_roi_without_a_centre_uses_the_surface_point(two):
    pl = Placement(tool="roi")
    pl.click(two, hit([1.0, 2.0, 30.0]), None)
    new, _ = pl.click(two, hit([1.0, 2.0, 130.0]), None)
    assert new.roi.p0 == (1.0, 2.0, 30.0)
    assert new.roi.p1 == (1.0, 2.0, 130.0)


def test_roi_one_end_moved(two):
    pl = Placement(tool="roi_p1")
    assert "p1" in pl.prompt()
    new, label = pl.click(two, hit([9.0, 9.0, 9.0]), hit([0.0, 1.0, 130.0]))
    assert label == "ROI p1 moved"
    assert new.roi.p1 == (0.0, 1.0, 130.0)
    assert new.roi.p0 == two.roi.p0
    assert pl.tool == "none"


def test_roi_with_equal_ends_is_refused(two):
    pl = Placement(tool="roi")
    pl.click(two, hit([0.0, 0.0, 50.0]), None)
    with pytest.raises(ParameterError) as exc:
        pl.click(two, hit([0.0, 0.0, 50.0001]), None)  # the same point once rounded
    assert exc.value.key == "roi"


def test_flange_two_clicks_add_a_flange_on_the_chosen_body(two):
    pl = Placement(tool="flange", body="b")
    assert "a new flange on body b" in pl.prompt()
    # the surface points are used, never the centres
    assert pl.click(two, hit([20.0, 1.0, 60.0]), hit([0.0, 0.0, 60.0])) == (None, "")
    new, label = pl.click(two, hit([19.00049, 1.0, 45.1234]), hit([0.0, 0.0, 45.0]))
    assert label == "flange 2 added on body b"
    assert len(new.flange) == 3
    f = new.flange[2]
    assert f.line == ((20.0, 1.0, 60.0), (19.0, 1.0, 45.123))
    assert f.body == "b"
    for k, v in NEW_FLANGE.items():
        assert getattr(f, k) == v
    assert new.flange[:2] == two.flange
    assert pl.flange == 2 and pl.tool == "none" and pl.pending == []


def test_flange_set_replaces_that_flanges_line(two):
    pl = Placement(tool="flange", flange=1)
    assert "flange 1" in pl.prompt()
    pl.click(two, hit([10.0, 0.0, 50.0]), None)
    new, label = pl.click(two, hit([12.0, 0.0, 70.0]), None)
    assert label == "flange 1: line placed"
    assert len(new.flange) == 2
    assert new.flange[1].line == ((10.0, 0.0, 50.0), (12.0, 0.0, 70.0))
    assert new.flange[1].model_copy(update={"line": two.flange[1].line}) == two.flange[1]
    assert new.flange[0] == two.flange[0]


def test_flange_index_past_the_end_adds_one(one):
    pl = Placement(tool="flange", flange=5)
    pl.click(one, hit([10.0, 0.0, 50.0]), None)
    new, label = pl.click(one, hit([12.0, 0.0, 70.0]), None)
    assert len(new.flange) == len(one.flange) + 1
    assert label == f"flange {len(one.flange)} added on body a"


def test_guide_click_adds_a_point_to_a_curve(two):
    n = len(two.guided.curves[0])
    pl = Placement(tool="guide", curve=0)
    new, label = pl.click(two, hit([20.0, -5.0, 95.0]), hit([0.0, 0.0, 0.0]))
    assert label == f"guide curve 0: point {n} added"
    assert len(new.guided.curves[0]) == n + 1
    assert new.guided.curves[0][:n] == two.guided.curves[0]
    assert new.guided.curves[0][-1] == (20.0, -5.0, 95.0)
    # the tool stays on: the next click adds another point
    assert pl.tool == "guide"
    newer, _ = pl.click(new, hit([19.0, -5.0, 97.0]), None)
    assert len(newer.guided.curves[0]) == n + 2


def test_guide_new_curve_needs_two_clicks(two):
    pl = Placement(tool="guide", curve=4)  # past the last curve: a new one
    assert pl.click(two, hit([1.0, 2.0, 3.0]), None) == (None, "")
    assert pl.curve == 1
    new, label = pl.click(two, hit([1.0, 2.0, 6.0]), None)
    assert label == "guide curve 1 started"
    assert len(new.guided.curves) == 2
    assert new.guided.curves[1] == ((1.0, 2.0, 3.0), (1.0, 2.0, 6.0))
    assert new.guided.curves[0] == two.guided.curves[0]
    assert pl.pending == []
    # further clicks extend the new curve
    newer, label = pl.click(new, hit([1.0, 2.0, 9.0]), None)
    assert label == "guide curve 1: point 2 added"
    assert len(newer.guided.curves[1]) == 3


def test_guide_move_point(two):
    pl = Placement(tool="guide", curve=0, move=2)
    assert "point 2" in pl.prompt()
    new, label = pl.click(two, hit([25.0, -6.0, 74.0]), None)
    assert label == "guide curve 0: point 2 moved"
    c_old, c_new = two.guided.curves[0], new.guided.curves[0]
    assert len(c_new) == len(c_old)
    assert c_new[2] == (25.0, -6.0, 74.0)
    assert c_new[:2] == c_old[:2] and c_new[3:] == c_old[3:]
    assert pl.move is None


def test_an_unknown_tool_is_refused(two):
    pl = Placement(tool="lasso")
    with pytest.raises(ParameterError):
        pl.click(two, hit([1.0, 2.0, 3.0]), None)


# default_roi -------------------------------------------------------------------------------
def test_default_roi_runs_along_the_long_axis():
    u = np.array([1.0, 2.0, 2.0]) / 3.0  # its largest component (y) is positive
    a = np.cross(u, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(u, a)
    c = np.array([10.0, -20.0, 30.0])
    s = np.linspace(-50.0, 50.0, 101)
    phi = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    ring = 5.0 * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b)
    pts = (c + s[:, None, None] * u + ring[None, :, :]).reshape(-1, 3)
    roi = default_roi(pts)
    p0, p1 = np.array(roi["p0"]), np.array(roi["p1"])
    # the middle third of the length, centred
    np.testing.assert_allclose(0.5 * (p0 + p1), c, atol=2e-3)
    np.testing.assert_allclose(p1 - p0, (100.0 / 3.0) * u, atol=2e-3)
    assert roi["radius"] == pytest.approx(0.8 * 5.0, abs=1e-3)
    # the values are as a recipe stores them
    assert all(round(x, 3) == x for x in roi["p0"] + roi["p1"])
    # a recipe accepts it
    r = Recipe.model_validate({"input": {"phantom_seed": 0}, "roi": roi})
    assert r.roi.length == pytest.approx(100.0 / 3.0, abs=2e-3)


def test_default_roi_of_a_reversed_cloud_points_the_same_way():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(2000, 3)) * [1.0, 2.0, 20.0]
    fwd, back = default_roi(pts), default_roi(-pts)
    for roi in (fwd, back):
        d = np.subtract(roi["p1"], roi["p0"])
        d /= np.linalg.norm(d)
        assert d[2] > 0.99  # along +z either way
