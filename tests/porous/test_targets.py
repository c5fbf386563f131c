"""Pore-diameter targets: porosity and mean pore diameter met together, pore diameter alone,
refusals below the nozzle, parameter validation and the CLI."""

import json

import numpy as np
import pytest
from pydantic import ValidationError

from bonescaffold.cli import main
from bonescaffold.errors import ParameterError
from bonescaffold.evaluate import pores as pm
from bonescaffold.kernel import fields
from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
from bonescaffold.mesh.io import write_stl
from bonescaffold.porous.api import PorousParams, make_porous
from bonescaffold.porous.common import porosity
from bonescaffold.porous.targets import interior_cells, pore_cells

H = 0.4


@pytest.fixture(scope="module")
def cube():
    """A 40 mm cube block, exact distance, voxel 0.4 mm."""
    return fields.box([0, 0, 0], [40, 40, 40], H, band=3 * H)


def _measured(solid, res):
    """(porosity, mean effective diameter of the whole cells' pores, mm), measured with the
    evaluation's functions on the output, independent of the solver's own bookkeeping."""
    a = res.params.architecture
    if a == "voronoi":
        from bonescaffold.porous.voronoi import voronoi_seeds

        p = res.params
        cells = pm.cells_voronoi(voronoi_seeds(solid, p.n_random, p.n_surface, p.seed))
    else:
        cells = pore_cells(a, solid, cell_size=res.params.cell_size)
    inner = interior_cells(solid, cells)
    stats = pm.pore_sizes(solid=inner, porous=res.levelset, cell_of=cells)
    return porosity(solid, res.levelset), float(stats.effective_diameter_mm.mean())


@pytest.mark.parametrize(
    ("architecture", "target_p", "target_d", "length_key"),
    [
        ("voronoi", 0.80, 5.0, "seeds_per_cm3"),
        ("bcc", 0.80, 5.0, "cell_size"),
        ("gyroid", 0.70, 8.0, "cell_size"),
    ],
)
def test_porosity_and_pore_diameter_met(cube, architecture, target_p, target_d, length_key):
    params = PorousParams(architecture=architecture, porosity=target_p, pore_diameter=target_d)
    res = make_porous(cube, params)
    p, d = _measured(cube, res)
    assert abs(p - target_p) <= 0.01
    assert abs(d / target_d - 1.0) <= 0.10
    # what is reported is what was built and measured
    assert res.achieved["porosity"] == pytest.approx(p)
    assert res.achieved["pore_diameter_mm"] == pytest.approx(d, rel=1e-6)
    size = res.params.size_name
    assert res.solved[size] == pytest.approx(res.size_mm) and res.size_mm >= 0.4
    assert length_key in res.solved
    if architecture != "voronoi":
        assert res.params.cell_size == pytest.approx(res.solved["cell_size"])
    else:
        assert res.params.n_random == res.solved["n_random"]
    assert res.achieved["thinnest_feature_mm"] >= 0.4


def test_pore_diameter_alone_keeps_the_thickness(cube):
    res = make_porous(cube, PorousParams(architecture="gyroid", thickness=0.9, pore_diameter=5.0))
    assert res.size_mm == pytest.approx(0.9) and res.solved["thickness"] == pytest.approx(0.9)
    _, d = _measured(cube, res)
    assert abs(d / 5.0 - 1.0) <= 0.10
    # a larger pore at the same wall: a larger cell and a higher porosity
    big = make_porous(cube, PorousParams(architecture="gyroid", thickness=0.9, pore_diameter=7.0))
    assert big.solved["cell_size"] > res.solved["cell_size"]
    assert big.porosity > res.porosity


def test_below_min_feature_refused_with_reachable_values(cube):
    params = PorousParams(architecture="bcc", porosity=0.8, pore_diameter=4.0, min_feature_mm=1.2)
    with pytest.raises(ParameterError) as exc:
        make_porous(cube, params)
    msg = str(exc.value)
    assert "\n" not in msg and exc.value.key == "min_feature_mm"
    assert "below min_feature_mm 1.2" in msg
    assert "smallest pore diameter is" in msg and "highest porosity is" in msg
    # the offered porosity at that pore diameter is reachable with struts of the nozzle's size
    best_p = float(msg.rsplit("highest porosity is", 1)[1].strip().split()[0])
    ok = make_porous(
        cube,
        PorousParams(
            architecture="bcc", porosity=best_p - 0.02, pore_diameter=4.0, min_feature_mm=1.2
        ),
    )
    assert ok.size_mm >= 1.2


def test_below_two_voxels_refused(cube):
    with pytest.raises(ParameterError) as exc:
        make_porous(cube, PorousParams(architecture="gyroid", porosity=0.8, pore_diameter=3.0))
    assert "2 voxels" in str(exc.value) and "smaller voxel" in str(exc.value)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"architecture": "bcc", "pore_diameter": 3.0, "cell_size": 5.0, "porosity": 0.7},
         "cell_size"),
        ({"architecture": "bcc", "pore_diameter": 3.0}, "exactly one"),
        ({"architecture": "gyroid", "pore_diameter": 3.0, "thickness": 1.0, "porosity": 0.7},
         "exactly one"),
        ({"architecture": "voronoi", "pore_diameter": 3.0, "porosity": 0.7, "n_random": 100},
         "n_random"),
        ({"architecture": "gyroid", "pore_diameter": 3.0, "grading": {"at_bone": 1, "far": 2}},
         "grading"),
        ({"architecture": "gyroid", "pore_diameter": 3.0, "strut_diameter": 1.0}, "thickness"),
    ],
)  # fmt: skip
def test_params_validation(kwargs, needle):
    with pytest.raises(ValidationError) as exc:
        PorousParams(**kwargs)
    assert needle in str(exc.value)


def test_without_new_keys_nothing_changes(cube):
    """Old parameter sets build exactly what they built: the result equals the pattern made
    the way make_porous always made it."""
    from bonescaffold.porous.common import fill_enclosed_voids, keep_largest_component
    from bonescaffold.porous.tpms import tpms_sheet

    small = fields.box([0, 0, 0], [16, 16, 16], H, band=3 * H)
    res = make_porous(small, PorousParams(architecture="gyroid", cell_size=6.0, thickness=1.0))
    ref, _ = fill_enclosed_voids(keep_largest_component(tpms_sheet(small, "gyroid", 6.0, 1.0))[0])
    assert np.array_equal(res.levelset.values, ref.values)
    assert res.solved == {} and res.achieved == {"porosity": res.porosity}
    assert res.params == PorousParams(architecture="gyroid", cell_size=6.0, thickness=1.0)


def test_cli_pore_diameter_json(tmp_path, capsys):
    solid = fields.box([0, 0, 0], [30, 30, 30], 0.5, band=1.5)
    src = tmp_path / "solid.stl"
    write_stl(levelset_to_mesh(solid), src)
    out = tmp_path / "bcc.stl"
    argv = ["-q", "porous", str(src), str(out), "--architecture", "bcc", "--porosity", "0.8",
            "--pore-diameter", "6", "--min-feature", "0.5", "--voxel", "0.5", "--json"]  # fmt: skip
    assert main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["printability"]["printable"]
    assert doc["solved"]["cell_size"] > 0 and doc["solved"]["strut_diameter"] >= 0.5
    assert abs(doc["achieved"]["porosity"] - 0.8) <= 0.01
    assert abs(doc["achieved"]["pore_diameter_mm"] / 6.0 - 1.0) <= 0.10
    assert out.exists()
    rc = main(["porous", str(src), str(tmp_path / "o.stl"), "--architecture", "voronoi",
               "--strut-diameter", "1", "--n-random", "50", "--seeds-per-cm3", "5"])  # fmt: skip
    assert rc == 2
    assert "one way only" in capsys.readouterr().err


def test_inscribed_definition(cube):
    params = PorousParams(
        architecture="bcc", porosity=0.8, pore_diameter=5.0, pore_diameter_definition="inscribed"
    )
    res = make_porous(cube, params)
    cells = pore_cells("bcc", cube, cell_size=res.params.cell_size)
    st = pm.pore_sizes(interior_cells(cube, cells), res.levelset, cells)
    assert abs(float(st.inscribed_diameter_mm.mean()) / 5.0 - 1.0) <= 0.10
    assert abs(res.porosity - 0.8) <= 0.01
    # the largest inscribed sphere is smaller than the equal-volume one: a larger cell
    eff = make_porous(cube, PorousParams(architecture="bcc", porosity=0.8, pore_diameter=5.0))
    assert res.solved["cell_size"] > eff.solved["cell_size"]
