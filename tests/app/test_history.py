"""The recipe history behind undo and redo."""

import pytest

from bonescaffold.app.history import History
from bonescaffold.workflow.recipe import Recipe
from bonescaffold.workflow.recipe_keys import set_key


@pytest.fixture(scope="module")
def base() -> Recipe:
    return Recipe.model_validate(
        {
            "input": {"phantom_seed": 0},
            "roi": {"p0": [0.0, 0.0, 0.0], "p1": [0.0, 0.0, 40.0], "radius": 10.0},
            "voxel": 0.5,
        }
    )


def with_voxel(r: Recipe, v: float) -> Recipe:
    return set_key(r, "voxel", v)


def test_start(base):
    h = History.start(base)
    assert h.current == base
    assert not h.can_undo and not h.can_redo
    assert h.undo() is None and h.redo() is None
    assert h.labels() == [("opened", True)]


def test_push_undo_redo(base):
    h = History.start(base)
    r1, r2 = with_voxel(base, 0.6), with_voxel(base, 0.7)
    assert h.push("voxel 0.6", r1)
    assert h.push("voxel 0.7", r2)
    assert h.current == r2
    assert h.labels() == [("opened", False), ("voxel 0.6", False), ("voxel 0.7", True)]
    assert h.undo() == r1
    assert h.undo() == base
    assert h.undo() is None
    assert h.current == base
    assert h.can_redo and not h.can_undo
    assert h.redo() == r1
    assert h.redo() == r2
    assert h.redo() is None
    assert h.current == r2


def test_a_new_edit_after_undo_drops_the_redo_steps(base):
    h = History.start(base)
    r1, r2, r3 = (with_voxel(base, v) for v in (0.6, 0.7, 0.8))
    h.push("a", r1)
    h.push("b", r2)
    h.undo()
    assert h.push("c", r3)
    assert not h.can_redo
    assert [label for label, _ in h.labels()] == ["opened", "a", "c"]
    assert h.undo() == r1
    assert h.redo() == r3


def test_pushing_an_equal_recipe_records_nothing(base):
    h = History.start(base)
    same = Recipe.model_validate(base.model_dump(mode="json"))
    assert same is not base and same == base
    assert h.push("nothing", same) is False
    assert len(h.steps) == 1
    r1 = with_voxel(base, 0.6)
    h.push("a", r1)
    assert h.push("again", with_voxel(base, 0.6)) is False
    assert [label for label, _ in h.labels()] == ["opened", "a"]


def test_merge_replaces_the_top_step_of_the_same_key(base):
    h = History.start(base)
    values = (0.6, 0.7, 0.8)
    for v in values:
        assert h.push(f"voxel = {v}", with_voxel(base, v), key="voxel", merge=True)
    # one step for the whole drag, holding its last value
    assert len(h.steps) == 2
    assert h.current.voxel == 0.8
    assert h.steps[-1].label == "voxel = 0.8"
    assert h.steps[-1].key == "voxel"
    assert h.undo() == base


def test_merge_back_to_the_start_drops_the_step(base):
    h = History.start(base)
    h.push("voxel = 0.6", with_voxel(base, 0.6), key="voxel", merge=True)
    h.push("voxel = 0.7", with_voxel(base, 0.7), key="voxel", merge=True)
    assert h.push("voxel = 0.5", with_voxel(base, 0.5), key="voxel", merge=True)
    assert len(h.steps) == 1
    assert h.current == base
    assert not h.can_undo


def test_merge_with_another_key_is_a_new_step(base):
    h = History.start(base)
    h.push("voxel", with_voxel(base, 0.6), key="voxel", merge=True)
    r = set_key(h.current, "roi.radius", 12.0)
    h.push("radius", r, key="roi.radius", merge=True)
    assert len(h.steps) == 3
    assert h.undo().voxel == 0.6


def test_merge_after_undo_is_a_new_step(base):
    h = History.start(base)
    h.push("voxel 0.6", with_voxel(base, 0.6), key="voxel")
    h.push("voxel 0.7", with_voxel(base, 0.7), key="voxel")
    h.undo()
    # the top step set voxel too, but something was undone since: no merge
    h.push("voxel 0.9", with_voxel(base, 0.9), key="voxel", merge=True)
    assert [label for label, _ in h.labels()] == ["opened", "voxel 0.6", "voxel 0.9"]
    assert h.undo().voxel == 0.6


def test_merge_never_replaces_the_opened_step(base):
    h = History.start(base)
    # the first step has no key; a merge with key None is an ordinary push
    h.push("a", with_voxel(base, 0.6), merge=True)
    h.push("b", with_voxel(base, 0.7), merge=True)
    assert len(h.steps) == 3
