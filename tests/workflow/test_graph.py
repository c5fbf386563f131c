"""The stage graph's memory: results within a byte budget, the current recipe's never dropped."""

import numpy as np

from bonescaffold.workflow.graph import Graph, ResultCache, Stage, result_nbytes

MB = 2**20


def _stages(calls: list[str]) -> dict[str, Stage]:
    def grid(p):
        calls.append("grid")
        return np.full(p["n"], p["v"], dtype=np.float64)

    def doubled(p, g):
        calls.append("doubled")
        return {"values": 2.0 * g, "note": "x2"}

    return {
        "grid": Stage("grid", (), lambda r: {"n": r["n"], "v": r["v"]}, grid),
        "doubled": Stage("doubled", ("grid",), lambda r: {}, doubled),
    }


def test_result_nbytes_counts_each_array_once():
    a = np.zeros(1000)
    assert result_nbytes({"a": a, "b": [a, (a,)], "c": 3}) == a.nbytes


def test_old_results_are_dropped_beyond_the_budget_and_recomputed_when_needed():
    calls: list[str] = []
    n = MB // 8  # 1 MB per array
    g = Graph(_stages(calls), {"n": n, "v": 0.0}, memory=ResultCache(budget_bytes=5 * MB))
    g.get("doubled")
    for v in range(1, 6):  # five edits: 2 MB of new results each
        g = g.with_recipe({"n": n, "v": float(v)})
        assert g.get("doubled")["values"][0] == 2.0 * v
    assert g.memory.nbytes <= 5 * MB
    assert len(calls) == 12
    # the latest recipe's results are still there; the first one's are gone and come back
    g.get("doubled")
    assert len(calls) == 12
    g0 = g.with_recipe({"n": n, "v": 0.0})
    assert g0.get("doubled")["values"][0] == 0.0
    assert g0.ran == ["grid", "doubled"]


def test_the_current_recipe_is_kept_even_over_budget():
    calls: list[str] = []
    n = MB // 8
    g = Graph(_stages(calls), {"n": n, "v": 1.0}, memory=ResultCache(budget_bytes=MB // 2))
    g.get("doubled")
    assert len(g.memory) == 2  # both over budget, both in use
    g.get("doubled")
    assert calls == ["grid", "doubled"]


def test_coming_back_to_a_recipe_makes_its_incremental_results_the_ones_patched():
    """Serving a cached result marks the incremental stages under it as last seen: the next
    edit patches what the user is looking at, not what was computed most recently."""
    seen: list = []

    def patched(p, g, prev=None):
        seen.append(None if prev is None else prev["v"])
        return {"v": p["v"], "g": g}

    stages = {
        "grid": Stage("grid", (), lambda r: {"n": 4, "v": r["g"]}, lambda p: np.full(4, p["v"])),
        "inc": Stage("inc", ("grid",), lambda r: {"v": r["v"]}, patched, incremental=True),
        "out": Stage("out", ("inc",), lambda r: {}, lambda p, x: x["v"]),
    }
    g = Graph(stages, {"g": 0.0, "v": 1})
    assert g.get("out") == 1
    g2 = g.with_recipe({"g": 0.0, "v": 2})
    assert g2.get("out") == 2
    g.get("out")  # back to the first recipe: cached, nothing runs
    assert seen == [None, 1]
    g3 = g.with_recipe({"g": 0.0, "v": 3})
    assert g3.get("out") == 3
    assert seen == [None, 1, 1]  # patched from v=1, the recipe on screen, not v=2


def test_a_budget_never_drops_the_incremental_results_under_a_result_it_keeps():
    """Coming back to a recipe after other edits filled the budget: its output is served from
    the cache only while the incremental results under it are there too, so the next edit
    still patches the recipe on screen (the budget drops oldest first; serving a result
    touches its upstream results after it)."""
    seen: list = []

    def patched(p, g, prev=None):
        seen.append(None if prev is None else prev["v"])
        return {"v": p["v"], "g": g}

    stages = {
        "grid": Stage(
            "grid", (), lambda r: {"n": MB // 8, "v": r["g"]}, lambda p: np.full(p["n"], p["v"])
        ),
        "inc": Stage("inc", ("grid",), lambda r: {"v": r["v"]}, patched, incremental=True),
        "out": Stage("out", ("inc",), lambda r: {}, lambda p, x: {"v": x["v"], "a": x["g"] + 1}),
    }
    g = Graph(stages, {"g": 0.0, "v": 1}, memory=ResultCache(budget_bytes=int(4.5 * MB)))
    g.get("out")
    for v in range(2, 5):  # each edit adds ~1 MB (inc) + 1 MB (out) + 1 MB (grid)
        g.with_recipe({"g": float(v), "v": v}).get("out")
        g.get("out")  # back to the first recipe, as a surgeon comparing options
    g.with_recipe({"g": 0.0, "v": 9}).get("out")
    assert seen[-1] == 1  # patched from the recipe on screen
