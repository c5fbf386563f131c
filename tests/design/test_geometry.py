"""Scaffold geometry creation on the malunited femur phantom (paper A.1–A.2, A.4.3)."""

import numpy as np
import pytest

from bonescaffold.design import approach, cavity_fill, clearance, flanges, roi, split
from bonescaffold.design.frame import Cylinder, approach_direction
from bonescaffold.errors import ParameterError
from bonescaffold.evaluate.insertion import insertion_overlap
from bonescaffold.kernel import composite, measure
from bonescaffold.kernel.filter import rebuild

H = 0.5  # mm: coarse enough for CI, fine enough that the phantom's ridge and island resolve
#: "insertable": at most this many voxels of overlap anywhere along the path
TOL_VOXELS = 4


@pytest.fixture(scope="module")
def bone(case):
    return case.levelset(H)


@pytest.fixture(scope="module")
def envelope(bone, cyl):
    return cavity_fill.cavity_fill(bone, cyl, cavity_fill.CavityFillParams(n_layers=24))


def _tol():
    return TOL_VOXELS * H**3


def test_roi_is_bone_inside_cylinder(bone, cyl):
    r = roi.isolate_roi(bone, cyl)
    assert 0 < measure.volume(r) < measure.volume(bone)
    pts = np.argwhere(r.values < 0)[::97]
    world = (pts + r.offset) * H
    local = cyl.frame().to_local(world)
    assert np.all(np.hypot(local[:, 0], local[:, 1]) <= cyl.radius + H)
    assert np.all((local[:, 2] >= -H) & (local[:, 2] <= cyl.length + H))


def test_roi_without_bone_is_an_error(bone):
    far = Cylinder(p0=(200, 200, 0), p1=(200, 200, 10), radius=5)
    with pytest.raises(ParameterError, match="contains no bone"):
        roi.isolate_roi(bone, far)


def test_naive_scaffold_collides_and_approach_scaffold_does_not(case, bone, envelope, cyl):
    d = -case.lateral  # straight lateral insertion
    naive = approach.naive_scaffold(envelope.levelset, bone)
    hit = insertion_overlap(naive, bone, d)
    assert hit.max_overlap_mm3 > 50 * _tol(), "the phantom's ridge must block a naive scaffold"
    solid, _ = approach.solid_scaffold(envelope.levelset, bone, d)
    ok = insertion_overlap(solid, bone, d)
    assert ok.max_overlap_mm3 <= _tol()
    assert ok.overlap_mm3[-1] <= _tol()  # seated without interference
    assert measure.volume(solid) > 0.3 * measure.volume(naive)  # still fills the cavity


@pytest.mark.parametrize("angle", range(0, 360, 30))
def test_insertable_at_every_angle(angle, bone, envelope, cyl):
    d = approach_direction(cyl.frame(), angle)
    solid, _ = approach.solid_scaffold(envelope.levelset, bone, d)
    assert insertion_overlap(solid, bone, d, n_steps=24).max_overlap_mm3 <= _tol()


def test_lateral_reference_is_world_x(cyl):
    np.testing.assert_allclose(approach_direction(cyl.frame(), 0.0), [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(approach_direction(cyl.frame(), 90.0), [0, -1, 0], atol=1e-12)


def test_envelope_contains_convex_hull_of_each_section(envelope):
    env = envelope.levelset
    uu, vv = np.meshgrid(envelope.grid_u, envelope.grid_v, indexing="ij")
    checked = 0
    for layer in envelope.layers[1:-1]:
        if len(layer.hull_polygon) < 3:
            continue
        inner = layer.hull < -H  # a voxel inside the hull
        q = np.stack([uu[inner], vv[inner], np.full(inner.sum(), layer.w)], axis=1)[::7]
        assert np.all(env.sample(envelope.frame.to_world(q)) < 0)
        checked += 1
    assert checked >= 10


def test_convexity_shrinks_the_envelope(bone, cyl, envelope):
    tight = cavity_fill.cavity_fill(bone, cyl, cavity_fill.CavityFillParams(convexity=0.6))
    v0, v1 = measure.volume(envelope.levelset), measure.volume(tight.levelset)
    assert v1 < v0
    cavity0 = measure.volume(approach.naive_scaffold(envelope.levelset, bone))
    cavity1 = measure.volume(approach.naive_scaffold(tight.levelset, bone))
    assert 0 < cavity1 < cavity0


def test_fill_ratio_reported(case, bone, envelope):
    solid, _ = approach.solid_scaffold(envelope.levelset, bone, -case.lateral)
    naive = approach.naive_scaffold(envelope.levelset, bone)
    ratio = measure.volume(solid) / measure.volume(naive)
    assert 0.3 < ratio < 1.0  # the ridge shadow costs some fill, never adds any


def test_guided_fill_reaches_every_guide_vertex(case, bone, cyl, envelope):
    guides = cavity_fill.GuidedFillParams(curves=(tuple(map(tuple, case.guide_curve)),))
    env = cavity_fill.cavity_fill(bone, cyl, cavity_fill.CavityFillParams(n_layers=24), guides)
    before = envelope.levelset.sample(case.guide_curve)
    after = env.levelset.sample(case.guide_curve)
    assert np.any(before > H), "the guide must lie outside the plain cavity fill"
    assert np.all(after <= H)
    assert measure.volume(env.levelset) > measure.volume(envelope.levelset)


def test_guide_curve_outside_roi_is_rejected(bone, cyl):
    bad = cavity_fill.GuidedFillParams(curves=(((0.0, 0.0, 80.0), (90.0, 0.0, 80.0)),))
    with pytest.raises(ParameterError, match="outside the ROI cylinder"):
        cavity_fill.cavity_fill(bone, cyl, guides=bad)


def test_two_bodies(bone, envelope, cyl):
    frame = cyl.frame()
    da, db = approach_direction(frame, 20.0), approach_direction(frame, 300.0)
    centre = 0.5 * (np.asarray(cyl.p0) + np.asarray(cyl.p1))
    plane = split.split_plane(frame, centre, da, db, split.SplitPlaneParams())
    two = split.split_bodies(envelope.levelset, bone, da, db, plane)
    a, b = two.bodies["a"], two.bodies["b"]
    # disjoint
    assert measure.voxel_volume(composite.intersection(a, b)) <= _tol()
    first, later = two.order
    # each insertable along its own direction, in the stated order
    assert (
        insertion_overlap(two.bodies[first], bone, two.directions[first]).max_overlap_mm3 <= _tol()
    )
    obstacle = composite.union(bone, two.bodies[first])
    late = insertion_overlap(two.bodies[later], obstacle, two.directions[later])
    assert late.max_overlap_mm3 <= _tol()
    # the reverse order is not guaranteed: the statement must mean something, so check it's
    # at least computed consistently (first goes in against bone only)
    together = measure.volume(composite.union(a, b))
    best_single = max(measure.volume(two.reach("a")), measure.volume(two.reach("b")))
    assert together >= best_single - _tol()
    assert measure.volume(a) > 0 and measure.volume(b) > 0


def test_two_bodies_from_one_side_is_an_error(cyl):
    frame = cyl.frame()
    d = approach_direction(frame, 10.0)
    with pytest.raises(ParameterError, match="same side"):
        split.split_plane(frame, np.zeros(3), d, d, split.SplitPlaneParams())


@pytest.fixture(scope="module")
def seated(case, bone, envelope):
    d = -case.lateral
    solid, sh = approach.solid_scaffold(envelope.levelset, bone, d)
    support = flanges.support_surface(bone, solid)
    return solid, sh, support


def _line(case) -> np.ndarray:
    """The phantom's proximal flange line, started over the cavity rim (on the scaffold)."""
    line = np.asarray(case.flange_lines[0], dtype=np.float64).copy()
    line[0, 2] = 0.5 * (case.roi_p0[2] + case.roi_p1[2]) + 7.0
    return line


def _flange(case, seated, **kw):
    solid, sh, support = seated
    p = flanges.FlangeParams(line=tuple(map(tuple, _line(case))), **kw)
    return p, flanges.build_flange(p, support, solid, shadow=sh)


def test_flange_off_the_scaffold_is_rejected(case, seated):
    solid, sh, support = seated
    p = flanges.FlangeParams(line=tuple(map(tuple, case.flange_lines[0])))  # over bone only
    with pytest.raises(ParameterError, match="does not touch scaffold body"):
        flanges.build_flange(p, support, solid, shadow=sh)


def test_flange_lies_on_the_surface_with_requested_size(case, seated):
    solid, sh, support = seated
    p, fl = _flange(case, seated, width=8.0, thickness=1.5)
    plate = fl.plate
    # never inside bone or scaffold by more than a voxel
    inside = plate.values < 0
    sup = support.sample((np.argwhere(inside) + plate.offset) * H)
    assert sup.min() >= -H
    # at the middle of the projected line: thickness and width within one voxel
    mid = len(fl.projected) // 2
    c, n = fl.projected[mid], fl.normals[mid]
    t = np.linspace(-1.0, 4.0, 501)
    col = plate.sample(c + t[:, None] * n) < 0
    assert abs(col.sum() * (t[1] - t[0]) - 1.5) <= H
    # underside: no gap above one voxel between the surface and the plate
    assert t[np.argmax(col)] <= H
    along = fl.projected[-1] - fl.projected[0]
    across = np.cross(n, along / np.linalg.norm(along))
    s = np.linspace(-8.0, 8.0, 801)
    row = plate.sample(c + 0.75 * n + s[:, None] * across) < 0
    assert abs(row.sum() * (s[1] - s[0]) - 8.0) <= 2 * H  # two edges, each within a voxel


def test_moving_the_line_moves_the_flange(case, seated):
    solid, sh, support = seated
    p0, f0 = _flange(case, seated)
    moved = _line(case) + [0.0, 0.0, 4.0]
    p1 = flanges.FlangeParams(line=tuple(map(tuple, moved)))
    f1 = flanges.build_flange(p1, support, solid, shadow=sh)

    def centroid(ls):
        return ((np.argwhere(ls.values < 0) + ls.offset) * H).mean(axis=0)

    shift = centroid(f1.plate) - centroid(f0.plate)
    assert abs(shift[2] - 4.0) < 1.0


def test_screw_holes_go_through(case, seated):
    p, fl = _flange(case, seated, screw_holes=2, screw_diameter=2.5)
    assert fl.holes.shape == (2, 2, 3)
    for a, b in fl.holes:
        t = np.linspace(0, 1, 200)[:, None]
        assert np.all(fl.plate.sample(a + t * (b - a)) > 0)  # the axis runs through the hole
    p0, solid_plate = _flange(case, seated)
    assert measure.volume(fl.plate) < measure.volume(solid_plate.plate)


def test_flange_region_is_plate_plus_root(case, seated):
    solid, sh, support = seated
    p, fl = _flange(case, seated, root=2.0)
    assert measure.volume(fl.solid_region) > measure.volume(fl.plate)
    merged, region = flanges.add_flanges(solid, [fl])
    assert measure.volume(merged) > measure.volume(solid)
    assert region is not None and not region.is_empty


def test_flange_line_far_from_bone_is_rejected(seated):
    solid, sh, support = seated
    p = flanges.FlangeParams(line=((300.0, 0, 0), (300.0, 0, 20)))
    with pytest.raises(ParameterError, match="misses the bone"):
        flanges.build_flange(p, support, solid, shadow=sh)


def test_clearance_shrinks_by_the_offset(seated):
    solid = rebuild(seated[0])  # a true distance, so that field integrals are right
    area = measure.area(solid)
    shrunk = clearance.apply_clearance(solid, -0.1)
    dv = measure.volume(solid) - measure.volume(shrunk)
    assert dv == pytest.approx(0.1 * area, rel=0.1)
    grown = clearance.apply_clearance(solid, 0.1)
    assert measure.volume(grown) - measure.volume(solid) == pytest.approx(0.1 * area, rel=0.1)
    with pytest.raises(ParameterError):
        clearance.apply_clearance(solid, float("nan"))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"p0": (0, 0, 0), "p1": (0, 0, 10), "radius": 0.0},
        {"p0": (0, 0, 0), "p1": (0, 0, 0), "radius": 5.0},
        {"p0": (0, float("nan"), 0), "p1": (0, 0, 10), "radius": 5.0},
    ],
)
def test_bad_cylinder(kwargs):
    with pytest.raises(ValueError):
        Cylinder(**kwargs)


def test_bad_angle():
    with pytest.raises(ValueError):
        approach.ApproachParams(angle_deg=float("nan"))
    with pytest.raises(ValueError):
        approach.ApproachParams(angle_deg=400)
