"""Recipes and the stage graph: replay byte for byte, recompute only what an edit touches."""

import json
import textwrap

import numpy as np
import pytest

from bonescaffold.cli import main
from bonescaffold.errors import InputError, ParameterError
from bonescaffold.porous.api import PorousParams
from bonescaffold.workflow.demo import example_recipe_text, phantom_recipe
from bonescaffold.workflow.recipe import load_recipe, parse_recipe
from bonescaffold.workflow.run import Workflow, write_outputs

VOXEL = 0.6  # coarse: these tests are about the plumbing, not the geometry


@pytest.fixture(scope="module")
def recipe():
    return phantom_recipe(two_bodies=False, voxel=VOXEL, porous=False)


@pytest.fixture(scope="module")
def warm(recipe):
    wf = Workflow(recipe)
    wf.get("insertion")
    wf.get("solid_meshes")
    return wf


GEOMETRY_TAIL = {"solid_a", "solids", "solid_mesh_a", "solid_meshes", "insertion"}


def _all_flanges(wf) -> set[str]:
    return {f"flange_{i}" for i in range(len(wf.recipe.flange))}


def _rerun(warm, **update):
    r2 = warm.recipe.model_copy(update=update)
    wf2 = warm.edit(r2)
    wf2.get("insertion")
    wf2.get("solid_meshes")
    return set(wf2.graph.ran)


def test_unchanged_recipe_runs_nothing(warm):
    assert _rerun(warm) == set()


def test_flange_edit_reruns_flange_and_after(warm):
    f0 = warm.recipe.flange[0]
    flanges = [f0.model_copy(update={"width": 6.0}), *warm.recipe.flange[1:]]
    assert _rerun(warm, flange=flanges) == {"flange_0"} | GEOMETRY_TAIL


def test_approach_edit_reruns_shadow_and_after(warm):
    ap = warm.recipe.approach[0].model_copy(update={"angle_deg": 10.0})
    ran = _rerun(warm, approach=[ap])
    assert ran == {"shadow_a", "bodies"} | _all_flanges(warm) | GEOMETRY_TAIL


def test_guide_curve_edit_reruns_fill_and_after(warm):
    curve = [(x + 0.5, y, z) for x, y, z in warm.recipe.guided.curves[0]]
    guided = warm.recipe.guided.model_copy(update={"curves": (tuple(curve),)})
    ran = _rerun(warm, guided=guided)
    assert ran == {"guide_sections", "envelope", "bodies"} | _all_flanges(warm) | GEOMETRY_TAIL
    assert "bone" not in ran and "shadow_a" not in ran and "sections" not in ran


def _moved(f, dz: float):
    return f.model_copy(update={"line": tuple((x, y, z + dz) for x, y, z in f.line)})


@pytest.mark.parametrize(
    "edit",
    ["width", "move up", "move down", "screws"],
)
def test_flange_edit_patches_to_exactly_the_cold_result(edit):
    """Two bodies: a flange edit re-runs only its own body, and the patched solids are
    byte-identical to the edited recipe run from scratch (also when the box changes)."""
    r = phantom_recipe(two_bodies=True, voxel=VOXEL, porous=False)
    wf = Workflow(r)
    wf.get("solids")
    f0 = r.flange[0]
    # the body's clearance left islands: the patch puts them back and re-decides all of them
    assert len(wf.get(f"solid_{f0.body}").fixed) > 0
    new = {
        "width": f0.model_copy(update={"width": 6.0}),
        "move up": _moved(f0, 3.0),
        "move down": _moved(f0, -4.0),
        "screws": f0.model_copy(update={"screw_holes": 3, "screw_diameter": 2.0}),
    }[edit]
    r2 = r.model_copy(update={"flange": [new, *r.flange[1:]]})
    wf2 = wf.edit(r2)
    patched = wf2.get("solids")
    other = "b" if f0.body == "a" else "a"
    assert set(wf2.graph.ran) == {"flange_0", f"solid_{f0.body}", "solids"}
    assert f"solid_{other}" not in wf2.graph.ran
    assert wf2.get(f"solid_{f0.body}").patched is not None  # it really took the patch path
    cold = Workflow(r2).get("solids")
    for name in cold.solids:
        a, b = patched.solids[name], cold.solids[name]
        assert a.shape == b.shape and a.offset.tolist() == b.offset.tolist(), name
        assert a.values.tobytes() == b.values.tobytes(), name


def _guide_moved(r, dx: float, points: slice = slice(None)):
    curve = [list(p) for p in r.guided.curves[0]]
    for p in curve[points]:
        p[0] += dx
    curve = [tuple(p) for p in curve]
    return {"guided": r.guided.model_copy(update={"curves": (tuple(curve),)})}


@pytest.mark.parametrize("edit", ["guide", "guide end", "approach", "convexity"])
def test_body_edit_finishes_to_exactly_the_cold_result(edit):
    """A body edit: where the body changed in one place (a guide curve's end moved) its finish is
    patched, elsewhere it starts over; either way the solids are byte-identical to the edited
    recipe run from scratch."""
    r = phantom_recipe(two_bodies=True, voxel=0.4, porous=False)
    wf = Workflow(r)
    wf.get("solids")
    update = {
        "guide": _guide_moved(r, 0.6),
        "guide end": _guide_moved(r, 0.8, slice(-1, None)),
        "approach": {
            "approach": [r.approach[0].model_copy(update={"angle_deg": 10.0}), r.approach[1]]
        },
        "convexity": {"cavity": r.cavity.model_copy(update={"convexity": 0.3})},
    }[edit]
    r2 = r.model_copy(update=update)
    wf2 = wf.edit(r2)
    patched = wf2.get("solids")
    took_patch = [wf2.get(f"solid_{b}").patched is not None for b in r.bodies]
    if edit == "guide end":
        assert any(took_patch)
    cold = Workflow(r2).get("solids")
    for name in cold.solids:
        a, b = patched.solids[name], cold.solids[name]
        assert a.shape == b.shape and a.offset.tolist() == b.offset.tolist(), name
        assert a.values.tobytes() == b.values.tobytes(), name


def test_convexity_edit_keeps_sections(warm):
    cavity = warm.recipe.cavity.model_copy(update={"convexity": 0.3})
    ran = _rerun(warm, cavity=cavity)
    assert "sections" not in ran and "guide_sections" not in ran and "envelope" in ran


def test_recipe_round_trip_is_byte_identical(tmp_path, recipe):
    out1, out2 = tmp_path / "one", tmp_path / "two"
    write_outputs(Workflow(recipe), out1, sections=False)
    replay = load_recipe(out1 / "recipe.toml")
    assert replay.model_dump(exclude={"provenance"}) == recipe.model_dump(exclude={"provenance"})
    write_outputs(Workflow(replay), out2, sections=False)
    for name in ("bone.stl", "solid_a.stl", "insertion.json"):
        assert (out1 / name).read_bytes() == (out2 / name).read_bytes(), name
    doc = json.loads((out1 / "insertion.json").read_text())
    assert doc["order"] == ["a"]
    body = doc["bodies"]["a"]
    assert len(body["direction"]) == 3 and body["max_overlap_mm3"] <= 4 * VOXEL**3
    assert body["overlap_mm3"][-1] == 0.0
    text = (out1 / "recipe.toml").read_text()
    assert "[provenance]" in text and "numpy" in text


def test_disk_cache_between_runs(tmp_path, recipe):
    cache = tmp_path / "cache"
    wf = Workflow(recipe, cache_dir=cache)
    wf.get("bodies")
    assert any(cache.glob("bodies-*.pkl"))
    again = Workflow(recipe, cache_dir=cache)
    again.get("bodies")
    assert again.graph.ran == []


def test_example_recipe_parses_and_names_two_bodies():
    r = parse_recipe(example_recipe_text())
    assert r.bodies == ("a", "b") and len(r.flange) == 2


BASE = """
voxel = 0.5
[input]
phantom_seed = 0
[roi]
p0 = [0, 0, 48]
p1 = [0, 0, 112]
radius = 27.0
"""


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        ("\n[cavity]\nn_layers = 24\nconvexty = 0.2\n", "cavity.convexty"),
        ("\n[cavity]\nn_layers = 'many'\n", "cavity.n_layers"),
        (
            "\n[[approach]]\nangle_deg = 10\n[[flange]]\nline = [[1,0,0],[1,0,9]]\nbody = 'b'\n",
            "only one approach",
        ),
        ("\n[[approach]]\nangle_deg = 400\n", "approach.0.angle_deg"),
    ],
)
def test_malformed_recipe_names_the_key(extra, needle):
    with pytest.raises(InputError) as err:
        parse_recipe(BASE + extra, "case.toml")
    msg = str(err.value)
    assert needle in msg and "case.toml" in msg and "\n" not in msg


def test_malformed_recipe_names_the_line():
    text = BASE + "\n[cavity]\nn_layers = 24\nconvexty = 0.2\n"
    with pytest.raises(InputError, match=r"line 12, key cavity\.convexty"):
        parse_recipe(text, "case.toml")


def test_missing_input_file(tmp_path):
    p = tmp_path / "r.toml"
    p.write_text(BASE.replace("phantom_seed = 0", 'mesh = "nope.stl"'))
    with pytest.raises(InputError, match="input.mesh: file not found"):
        load_recipe(p)


def test_cli_run_bad_recipe_exit_2(tmp_path, capsys):
    p = tmp_path / "r.toml"
    p.write_text(textwrap.dedent(BASE) + "bogus = 1\n")
    assert main(["run", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "bogus" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def porous_run(tmp_path_factory):
    r = phantom_recipe(two_bodies=False, voxel=VOXEL, porous=False)
    gyroid = {"architecture": "gyroid", "cell_size": 8.0, "thickness": 1.2}
    r = r.model_copy(update={"porous": {"a": PorousParams(**gyroid)}})
    out = tmp_path_factory.mktemp("porous_run")
    wf = Workflow(r)
    report = write_outputs(wf, out)
    return wf, out, report


def test_report_schema_and_files(porous_run):
    wf, out, report = porous_run
    doc = json.loads((out / "report.json").read_text())
    body = doc["bodies"]["a"]
    for key in (
        "volume_mm3",
        "porosity",
        "pore_diameter_mm",
        "pore_diameter_whole_cells_mm",
        "interconnectivity",
        "insertion_max_overlap_mm3",
        "printability",
        "triangles",
        "edge_length_mm",
    ):
        assert key in body, key  # fmt: skip
    for key in ("mean", "median", "p10", "p90", "histogram"):
        assert key in body["pore_diameter_mm"]
    assert body["printability"]["printable"] and body["printability"]["shells"] == 1
    # meshes (the headline) vs fields (sample counts): at this coarse 0.6 mm lattice a 1.2 mm
    # wall is two samples thick; 1 point at 0.3 mm is tested below
    assert abs(body["porosity"] - body["porosity_field"]) < 0.02
    assert body["interconnectivity"] > 0.99
    assert "timings_s" in doc and "evaluation" in doc["timings_s"]
    assert (out / "porous_a_gyroid.stl").exists() and (out / "solid_a.stl").exists()
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 5  # renders, sections, histograms embedded


def test_architecture_edit_reruns_only_porous(porous_run):
    wf = porous_run[0]
    wf.get("solid_meshes")  # (the output writer reads the per-body meshes, not the collection)
    pp = wf.recipe.porous["a"].model_copy(update={"architecture": "schwarz-p", "cell_size": 7.0})
    wf2 = wf.edit(wf.recipe.model_copy(update={"porous": {"a": pp}}))
    wf2.get("evaluation")
    wf2.get("solid_meshes")
    assert set(wf2.graph.ran) == {"porous_a", "porous_mesh_a", "evaluation_a", "evaluation"}
    # the new mesh is checked when the outputs are written; the unchanged ones are not again
    wf2.get("check_porous_mesh_a")
    wf2.get("check_solid_mesh_a")
    assert "check_porous_mesh_a" in wf2.graph.ran and "check_solid_mesh_a" not in wf2.graph.ran


def test_graded_cells_from_a_recipe(porous_run):
    """cell_grading reaches the porous step with the bone; the pores are measured per zone."""
    wf = porous_run[0]
    g = {"at_bone": 6.0, "far": 10.0, "distance": 10.0}
    pp = PorousParams(architecture="gyroid", thickness=1.2, cell_grading=g)
    wf2 = wf.edit(wf.recipe.model_copy(update={"porous": {"a": pp}}))
    ev = wf2.get("evaluation_a")
    assert len(ev["pores"].effective_diameter_mm) > 5 and ev["interconnectivity"] > 0.99
    check = wf2.get("check_porous_mesh_a")
    assert check["printable"] and check["shells"] == 1


def test_the_nozzle_is_the_porous_minimum_feature(porous_run):
    """A porosity solve whose walls come out thinner than the recipe's nozzle is refused."""
    wf = porous_run[0]
    pp = PorousParams(architecture="gyroid", cell_size=8.0, porosity=0.45)
    r = wf.recipe.model_copy(update={"porous": {"a": pp}})
    res = wf.edit(r).get("porous_a")  # the default nozzle (0.4 mm) takes it
    assert res.size_mm < 2.0
    wide = r.model_copy(update={"evaluation": r.evaluation.model_copy(update={"nozzle_mm": 2.0})})
    with pytest.raises(ParameterError, match="min_feature_mm 2"):
        wf.edit(wide).get("porous_a")


def test_flange_plates_are_trimmed_by_the_shadow_past_the_roi_box(warm):
    """No plate sample lies in its body's shadow, over the plate's whole box. The phantom's
    proximal plate reaches past the shadow stage's grid (the ROI box); the design test with
    a ball checks that the trimming there really comes from a fresh sweep."""
    from bonescaffold.kernel.sweep import sweep

    bodies = warm.get("bodies")
    past = 0
    for i, fp in enumerate(warm.recipe.flange):
        plate = warm.get(f"flange_{i}").plate
        grid = warm.get(f"shadow_{fp.body}")
        hi, ghi = plate.offset + np.asarray(plate.shape), grid.offset + np.asarray(grid.shape)
        past += int(np.any(plate.offset < grid.offset) or np.any(hi > ghi))
        sh = sweep(warm.get("bone"), bodies.directions[fp.body], box=plate)
        assert not np.any((plate.values < 0) & (sh.values < 0)), i
    assert past  # the case this is about really occurs


@pytest.mark.slow
def test_porosity_from_the_meshes_agrees_with_the_field_at_0_3_mm(tmp_path):
    """The headline porosity (Eq. A3 from the written meshes, the flanges' part excluded)
    and the field's sample-count estimate agree within 1 point at 0.3 mm, on the demo's
    two bodies (Voronoi with a flange, gyroid with a flange)."""
    r = phantom_recipe(two_bodies=True, voxel=0.3)
    report = write_outputs(Workflow(r), tmp_path, sections=False)
    for name in r.bodies:
        body = report["bodies"][name]
        assert abs(body["porosity"] - body["porosity_field"]) < 0.01, name
        assert body["printability"]["shells"] == 1
