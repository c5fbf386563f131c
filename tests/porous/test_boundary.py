"""Open and closed boundaries: one printable shell each, flanges solid; slivers removed."""

import json

import numpy as np
import pytest
from conftest import blob_solid, flange_region
from pydantic import ValidationError
from scipy import ndimage

from bonescaffold.cli import main
from bonescaffold.kernel import composite, fields
from bonescaffold.kernel.levelset import resize
from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
from bonescaffold.mesh.check import check_mesh
from bonescaffold.mesh.io import read_mesh, write_stl
from bonescaffold.porous.api import PorousParams, make_porous
from bonescaffold.porous.slivers import remove_slivers

H = 0.4

CASES = [
    {"architecture": "voronoi", "n_random": 300, "n_surface": 200, "strut_diameter": 1.6},
    {"architecture": "bcc", "cell_size": 8.0, "strut_diameter": 1.6},
    {"architecture": "gyroid", "cell_size": 8.0, "thickness": 1.2},
]


@pytest.fixture(scope="module")
def solid(blob_04):
    return blob_04  # H = 0.4


@pytest.fixture(scope="module")
def region(blob_04):
    return flange_region(blob_04)


@pytest.mark.parametrize("params", CASES, ids=[c["architecture"] for c in CASES])
def test_open_and_closed_one_printable_shell(solid, region, params):
    poro = {}
    for boundary in ("closed", "open"):
        res = make_porous(solid, PorousParams(**params, boundary=boundary), region)
        rep = check_mesh(levelset_to_mesh(res.levelset))
        assert rep.printable and rep.shells == 1, (boundary, rep.to_dict())
        out = resize(res.levelset, region.offset, region.shape).values < 0
        assert np.all(out[region.values < 0]), f"{boundary}: the flange region is not solid"
        poro[boundary] = res.porosity
    # the closed boundary adds material along the surface (rim, surface struts) that the
    # open one leaves out
    assert poro["open"] > poro["closed"] + 0.02, poro


def test_default_is_closed_and_dump_unchanged(solid):
    p = PorousParams(architecture="bcc", cell_size=8.0, strut_diameter=1.6)
    assert p.closed and "boundary" not in p.model_dump(exclude_none=True)
    a = make_porous(solid, p).levelset.values
    b = make_porous(solid, p.model_copy(update={"boundary": "closed"})).levelset.values
    assert np.array_equal(a, b)


def test_bad_boundary_refused():
    with pytest.raises(ValidationError, match="boundary"):
        PorousParams(architecture="bcc", cell_size=8.0, strut_diameter=1.6, boundary="ajar")


def _box_and_struts(h: float):
    """A 20 mm box; one strut grazing its top face (0.15 mm of it inside: a lens far thinner
    than a nozzle) and one thick strut through it."""
    box = fields.box([-10, -10, -10], [10, 10, 10], h, band=3 * h)
    r = 0.8
    graze = fields.capsule([-6, -3, 10 + r - 0.15], [6, -3, 10 + r - 0.15], r, like=box)
    thick = fields.capsule([0, 4, -14], [0, 4, 14], r, like=box)
    pattern = composite.intersection(composite.union(graze, thick), box)
    return box, resize(pattern, box.offset, box.shape), thick


def test_sliver_removed_and_thick_strut_kept():
    h = 0.1
    box, pattern, thick = _box_and_struts(h)
    out = remove_slivers(pattern, box, 0.4)
    pts = (np.argwhere(pattern.values < 0) + pattern.offset) * h
    on_graze = pts[:, 1] < 0
    assert on_graze.sum() > 100  # the lens is there before
    kept = out.values < 0
    kept_pts = (np.argwhere(kept) + out.offset) * h
    assert not np.any(kept_pts[:, 1] < 0), "the grazing lens survived"
    # the thick strut is untouched: same samples inside, same values where it is inside
    strut = (pattern.values < 0) & ((np.indices(pattern.shape)[1] + pattern.offset[1]) * h > 0)
    assert np.array_equal(kept & strut, strut)
    assert np.array_equal(out.values[strut], pattern.values[strut])


def test_no_sliver_left_by_an_independent_opening(solid):
    """After removal, every pattern sample is within the reach of a ball of the minimum
    feature: checked with scipy's exact distance transform instead of the kernel's window."""
    h = 0.2
    s = blob_solid(h)
    p = PorousParams(
        architecture="bcc", cell_size=6.0, strut_diameter=1.0, boundary="open", min_feature_mm=0
    )
    raw = make_porous(s, p).levelset
    raw = resize(raw, s.offset, s.shape)
    r = 0.2
    rc = r - 0.5 * h

    def slivers(ls):
        centres = ls.values <= -rc
        dist = ndimage.distance_transform_edt(~centres) * h
        return (ls.values < 0) & (dist > rc + 2.0 * h + 1e-6)

    assert slivers(raw).sum() > 0  # the cut lattice has them
    cleaned = remove_slivers(raw, s, 2 * r)
    assert slivers(cleaned).sum() == 0


def test_zero_min_feature_keeps_everything():
    h = 0.2
    box, pattern, _ = _box_and_struts(h)
    out = remove_slivers(pattern, box, 0.0)
    assert np.array_equal(out.values, pattern.values)


def test_cli_open_boundary(tmp_path, solid, capsys):
    src = tmp_path / "solid.stl"
    write_stl(levelset_to_mesh(solid), src)
    out = tmp_path / "porous.stl"
    args = ["-q", "porous", str(src), str(out), "--architecture", "bcc", "--cell-size", "8",
            "--strut-diameter", "1.6", "--voxel", "0.4", "--json"]  # fmt: skip
    assert main([*args, "--boundary", "open"]) == 0
    assert json.loads(capsys.readouterr().out)["printability"]["printable"]
    assert check_mesh(read_mesh(out)).shells == 1
    with pytest.raises(SystemExit) as exc:
        main([*args, "--boundary", "ajar"])
    assert exc.value.code == 2 and "boundary" in capsys.readouterr().err
