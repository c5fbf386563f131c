"""The paper-scale case: a real femur, malunited, with two defects, designed into two bodies."""

import json
from pathlib import Path

import numpy as np
import pytest

import bonescaffold.cases.femur_malunion as fm
import bonescaffold.workflow.demo as demo_mod
from bonescaffold.cli import main
from bonescaffold.errors import InputError, ParameterError
from bonescaffold.mesh.check import check_mesh
from bonescaffold.mesh.io import read_mesh
from bonescaffold.workflow.run import Workflow

H = 0.5  # workflow voxel of these tests, mm
DATA = Path(__file__).resolve().parents[1] / "data"
CM3 = 1000.0


@pytest.fixture(scope="module")
def case():
    return fm.femur_malunion(0)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """``bonescaffold demo --case femur`` at 0.5 mm: the output folder."""
    out = tmp_path_factory.mktemp("femur_demo")
    assert main(["-q", "demo", "--case", "femur", "--out", str(out), "--voxel", str(H)]) == 0
    return out


@pytest.fixture(scope="module")
def wf(demo, case):
    """The demo's workflow over its own stage cache (nothing is recomputed)."""
    path = demo_mod.case_mesh_path(demo)
    r = demo_mod.femur_recipe(path, voxel=H, porous=demo_mod.DEMO_POROUS, case=case)
    return Workflow(r, cache_dir=demo / ".cache")


def _shaft_coords(case, pts):
    """(axial from the fracture, azimuth in degrees, radius) of world points."""
    g = case.geometry
    fr = g.frame
    q = pts - fr.origin
    s = q @ fr.axis - (g.s_end + g.layout.fracture_above_end)
    u, v = q @ fr.e1, q @ fr.e2
    return s, np.degrees(np.arctan2(v, u)) % 360.0, np.hypot(u, v)


def test_packaged_femur_is_the_test_data_with_attribution():
    assert fm.femur_path().read_bytes() == (DATA / fm.FEMUR_FILE).read_bytes()
    readme = (fm.femur_path().parent / "README.md").read_text()
    assert fm.FEMUR_FILE in readme and "ShapeWorks" in readme and "MIT" in readme
    assert "70ca4f87c68f71e4e55c1fcd18bc9fec5fd88b9d" in readme


def test_case_is_deterministic_and_seeded(case):
    again = fm.femur_malunion(0)
    for name in ("roi_p0", "roi_p1", "defect_centers", "openings", "flange_lines"):
        assert np.array_equal(getattr(case, name), getattr(again, name)), name
    for name in ("lobes_a", "lobes_b", "bump_centers", "rotation", "shift"):
        assert np.array_equal(getattr(case.geometry, name), getattr(again.geometry, name)), name
    a = case.levelset(1.0)
    fm.source_levelset.cache_clear()  # rasterise the real bone again
    b = again.levelset(1.0)
    assert np.array_equal(a.offset, b.offset) and a.values.tobytes() == b.values.tobytes()
    # another seed: other defects and bumps on the same layout and ROI
    other = fm.femur_malunion(1)
    assert not np.allclose(other.geometry.lobes_a[0], case.geometry.lobes_a[0])
    assert not np.allclose(other.geometry.bump_centers, case.geometry.bump_centers)
    assert np.array_equal(other.roi_p0, case.roi_p0) and other.approaches == case.approaches


def test_malunion_angulates_and_shifts_the_distal_fragment(case):
    g = case.geometry
    tilt = np.degrees(np.arccos(np.clip(g.distal_axis @ g.frame.axis, -1.0, 1.0)))
    assert tilt == pytest.approx(g.layout.angulation_deg, abs=1e-9)
    assert np.linalg.norm(g.shift) == pytest.approx(np.linalg.norm(g.layout.translation))
    # far below the callus the shaft is the real section, moved with the distal fragment: a
    # 12 mm circle round the moved axis is all bone, one round the unmoved axis is not
    fr = g.frame
    s = -60.0
    on_distal = g.pivot + g.shift + s * g.distal_axis
    on_proximal = g.pivot + s * fr.axis
    assert np.linalg.norm(on_distal - on_proximal) > 6.0
    ang = np.radians(np.arange(0.0, 360.0, 2.0))
    ring = 12.0 * (np.cos(ang)[:, None] * fr.e1 + np.sin(ang)[:, None] * fr.e2)
    for centre, all_bone in ((on_distal, True), (on_proximal, False)):
        pts = centre + ring
        f = case.field(pts[:, 0], pts[:, 1], pts[:, 2])
        assert bool((f < 0).all()) == all_bone


def test_two_pronounced_defects_open_outwards(case):
    removed = case.removed_volumes(H)
    assert set(removed) == {"a", "b"}
    for name, v in removed.items():
        assert v > 12.0 * CM3, (name, v)  # measured 18.0 and 24.1 cm³ (seed 0)
    src = fm.source_levelset(fm.DEFAULT_MESH_VOXEL)
    g = case.geometry
    for c, d in zip(case.defect_centers, case.openings, strict=True):
        f = case.field(*c)
        assert f > 0  # the defect's centre is outside the bone now ...
        assert g.bone_uncut(src, *c) < -2.0  # ... and was deep in the healed bone
        ray = c + np.linspace(0.0, 40.0, 161)[:, None] * d
        assert (case.field(ray[:, 0], ray[:, 1], ray[:, 2]) > 0).all()  # open outwards
    # on different sides of the shaft: each needs its own approach
    cos = case.openings[0] @ case.openings[1]
    assert np.degrees(np.arccos(cos)) > 60.0
    s, az, _ = _shaft_coords(case, case.defect_centers)
    assert s[0] > 0 > s[1]  # A proximal of the fracture, B distal of it


def test_bad_input_is_one_line_naming_the_key(case, tmp_path):
    with pytest.raises(ParameterError, match="key seed"):
        fm.femur_malunion(-1)
    with pytest.raises(ParameterError, match="key seed"):
        fm.femur_malunion(1.5)
    with pytest.raises(ParameterError, match="key band"):
        case.levelset(0.5, band=5.0)  # more than the real bone's 3 mm band
    with pytest.raises(InputError, match="case's bone mesh"):
        demo_mod.femur_recipe(tmp_path / "missing.stl", case=case)
    path = tmp_path / "bone.stl"
    path.write_bytes(b"")  # only its existence is looked at before the run reads it
    with pytest.raises(ParameterError, match="key voxel"):
        demo_mod.femur_recipe(path, voxel=0.0, case=case)
    with pytest.raises(ParameterError, match="porous.c"):
        demo_mod.femur_recipe(path, case=case, porous={"c": {"architecture": "gyroid"}})
    err = None
    try:
        demo_mod.femur_recipe(path, voxel=-1.0, case=case)
    except ParameterError as exc:
        err = str(exc)
    assert err is not None and "\n" not in err


def test_demo_writes_two_printable_bodies_of_paper_scale(demo):
    report = json.loads((demo / "report.json").read_text())
    assert sorted(report["bodies"]) == ["a", "b"]
    for name, b in report["bodies"].items():
        # 10-30 cm³ each (measured at 0.5 mm: 14.8 and 19.0 cm³)
        assert 10.0 * CM3 <= b["solid_volume_mm3"] <= 30.0 * CM3, (name, b["solid_volume_mm3"])
        assert b["printability"]["printable"], name
        assert b["printability"]["shells"] == 1, name
    for stem in ("solid_a", "solid_b", "porous_a_voronoi", "porous_b_gyroid"):
        rep = check_mesh(read_mesh(demo / f"{stem}.stl"), max_shells=1)
        assert rep.printable and rep.shells == 1, stem
    # the case's own bone mesh next to the outputs, read back: closed, as the run read it
    bone = read_mesh(demo_mod.case_mesh_path(demo))
    assert check_mesh(bone).closed and bone.n_faces > 300_000


def test_each_body_goes_in_along_its_own_approach(demo, wf, case):
    ins = json.loads((demo / "insertion.json").read_text())
    assert sorted(ins["order"]) == ["a", "b"]
    tol = H**3  # zero to voxel tolerance
    for name, b in ins["bodies"].items():
        assert b["max_overlap_mm3"] <= tol, (name, b["max_overlap_mm3"])
    # the workflow's insertion evaluation: along the whole path, bone and seated bodies
    for name, res in wf.insertion().items():
        assert res.max_overlap_mm3 <= tol, name
        assert len(res.travel_mm) > 10 and max(res.travel_mm) > 20.0
    bodies = wf.get("bodies")
    d = {k: np.asarray(v) for k, v in bodies.directions.items()}
    assert d["a"] @ -case.openings[0] > 0.99 and d["b"] @ -case.openings[1] > 0.99


def test_bodies_fill_their_own_defect_with_a_flange_each(wf, case):
    solids = wf.solid()
    for name, azimuth in (("a", case.approaches[0][0]), ("b", case.approaches[1][0])):
        ls = solids.solids[name]
        pts = (np.argwhere(ls.values < 0) + ls.offset) * ls.voxel
        _, az, _ = _shaft_coords(case, pts.mean(axis=0)[None, :])
        off = (az[0] - azimuth + 180.0) % 360.0 - 180.0
        assert abs(off) < 45.0, (name, az[0])  # the body sits over its own defect
        region = solids.flange_regions[name]
        assert region is not None and not region.is_empty, name  # its flange, kept solid
        assert len(solids.flanges[name]) == 1
    # the two bodies never overlap
    a, b = solids.solids["a"], solids.solids["b"]
    pa = (np.argwhere(a.values < 0) + a.offset) * a.voxel
    assert (b.sample(pa) >= 0).all()
