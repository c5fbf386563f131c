"""Flange geometry against analytic answers: a ball as the bone, a box as the scaffold."""

from __future__ import annotations

import numpy as np
import pytest

from bonescaffold.design import flanges
from bonescaffold.errors import ParameterError
from bonescaffold.kernel import fields

H = 0.25
R = 12.0


@pytest.fixture(scope="module")
def ball_and_block():
    bone = fields.sphere((0.0, 0.0, 0.0), R, H)
    block = fields.box((-4.0, -4.0, 10.5), (4.0, 4.0, 14.0), H)  # sits on the ball's top
    return bone, block


def test_projection_of_a_far_line_lands_on_the_closest_points(ball_and_block):
    bone, block = ball_and_block
    sup = flanges.support_surface(bone)
    line = ((18.0, -5.0, 4.0), (18.0, 5.0, 4.0))  # 6+ mm off the ball, outside the band
    proj = flanges.project_line(sup, line)
    r = np.linalg.norm(proj, axis=1)
    assert np.abs(r - R).max() <= 0.5 * H
    pts = np.asarray(line[0]) + np.linspace(0, 1, len(proj))[:, None] * np.subtract(*line[::-1])
    radial = pts / np.linalg.norm(pts, axis=1, keepdims=True) * R  # exact foot points
    assert np.linalg.norm(proj - radial, axis=1).max() <= H


def test_plate_layer_thickness_on_a_curved_surface(ball_and_block):
    bone, block = ball_and_block
    sup = flanges.support_surface(bone, block)
    line = ((R + 0.3, -6.0, 0.0), (R + 0.3, 6.0, 0.0))
    p = flanges.FlangeParams(line=line, width=6.0, thickness=2.0, root=0.0)
    # the block is far from this line, so the plate only has to touch the ball: use it as body
    fl = flanges.build_flange(p, sup, bone)
    inside = np.argwhere(fl.plate.values < 0)
    r = np.linalg.norm((inside + fl.plate.offset) * H, axis=1)
    assert r.min() >= R - H and r.max() <= R + 2.0 + H
    # radial columns through the footprint are 2 mm thick within a voxel
    for phi in np.linspace(-0.3, 0.3, 7):
        n = np.array([np.cos(phi), np.sin(phi), 0.0])
        t = np.linspace(R - 1.0, R + 4.0, 1001)
        col = fl.plate.sample(t[:, None] * n) < 0
        assert abs(col.sum() * (t[1] - t[0]) - 2.0) <= H


@pytest.mark.parametrize("thickness", [0.6, 2.0, 3.3])
def test_plate_layer_is_exact_near_its_upper_face(ball_and_block, thickness):
    """The coarse bounds decide only samples farther than a voxel from the upper face: there
    the sign is right, and within a voxel of it the height is the exact nearest-site distance
    (a plain nearest-neighbour query of every sample)."""
    from scipy.spatial import cKDTree

    from bonescaffold.kernel.levelset import LevelSet
    from bonescaffold.kernel.volume_to_mesh import surface_points

    bone, block = ball_and_block
    sup = flanges.support_surface(bone, block)
    # from the ball's flank to where the block sits on it: convex, concave and sharp parts
    ends = np.array([[1.0, -0.4, 0.6], [0.2, 0.1, 0.97]])
    seg = (R * ends / np.linalg.norm(ends, axis=1, keepdims=True))[None]
    tube = fields.capsules(seg, [3.0], H, band=sup.band)
    pad = int(np.ceil((thickness + sup.band) / H)) + 1
    box = sup.box(tube.offset - pad, tuple(int(x + 2 * pad) for x in tube.shape))
    sl = tuple(slice(pad, pad + n) for n in tube.shape)
    local = LevelSet(box.values[sl], tube.offset, H, box.band)
    sites = surface_points(box)
    layer = flanges.plate_layer(local, sites, tube, thickness)
    cand = np.argwhere((local.values > 0) & (tube.values < local.band))
    pts = (cand + local.offset) * H
    d = cKDTree(sites).query(pts)[0]
    got = layer[tuple(cand.T)]
    u = local.values[tuple(cand.T)]
    want = np.maximum(-u, np.minimum(d - thickness, local.band)).astype(np.float32)
    assert np.array_equal(got < 0, want < 0)
    near = np.abs(d - thickness) < H
    assert near.sum() > 100
    assert np.allclose(got[near], want[near], atol=1e-6)
    inside = local.values <= 0
    assert np.array_equal(layer[inside], np.minimum(-local.values[inside], local.band))


def test_a_flange_is_reused_only_when_nothing_it_reads_changed(ball_and_block):
    bone, block = ball_and_block
    line = ((R + 0.3, -6.0, 0.0), (R + 0.3, 6.0, 0.0))
    p = flanges.FlangeParams(line=line, width=6.0, thickness=2.0, root=1.0)
    fl = flanges.build_flange(p, flanges.support_surface(bone, block), bone)
    # a part 8 mm off the plate: inside the line's search box, outside what the plate reads
    far = fields.box((R + 6.0, -3.0, 8.0), (R + 9.0, 3.0, 11.0), H)
    assert flanges.build_flange(p, flanges.support_surface(bone, block, far), bone, prev=fl) is fl
    # other parameters, or a part next to the plate: rebuilt, as from scratch
    near = fields.box((R - 0.5, 7.0, -1.0), (R + 1.0, 9.0, 1.0), H)
    for q, sup in (
        (p.model_copy(update={"width": 5.0}), flanges.support_surface(bone, block)),
        (p, flanges.support_surface(bone, block, near)),
    ):
        again = flanges.build_flange(q, sup, bone, prev=fl)
        cold = flanges.build_flange(q, sup, bone)
        assert again is not fl
        assert again.plate.offset.tolist() == cold.plate.offset.tolist()
        assert again.plate.values.tobytes() == cold.plate.values.tobytes()
        assert again.solid_region.values.tobytes() == cold.solid_region.values.tobytes()
    # the disk cache pickles flanges; what was read is left out (a loaded flange is rebuilt)
    import pickle

    loaded = pickle.loads(pickle.dumps(fl))
    assert loaded.reads is None and loaded.plate.values.tobytes() == fl.plate.values.tobytes()


def test_flange_rejects_a_line_far_from_everything(ball_and_block):
    bone, _ = ball_and_block
    sup = flanges.support_surface(bone)
    p = flanges.FlangeParams(line=((80.0, 0, 0), (80.0, 0, 10)))
    with pytest.raises(ParameterError, match="misses the bone"):
        flanges.build_flange(p, sup, bone)
    p = flanges.FlangeParams(line=((R + 40.0, 0, 0), (R + 1.0, 0, 0)))
    with pytest.raises(ParameterError, match="mm from the surface"):
        flanges.build_flange(p, sup, bone)


def test_support_is_the_union_where_sampled(ball_and_block):
    bone, block = ball_and_block
    sup = flanges.support_surface(bone, block)
    pts = np.random.default_rng(0).integers(-60, 60, size=(500, 3)) * H  # lattice points
    want = np.minimum(bone.sample(pts), block.sample(pts))
    assert np.allclose(sup.sample(pts), np.minimum(want, sup.band))
    box = sup.box(np.array([-64, -64, -64]), (129, 129, 129))  # lattice indices: ±16 mm
    assert np.allclose(box.sample(pts), np.minimum(want, sup.band), atol=1e-5)


def test_a_plate_past_the_shadow_grid_is_still_trimmed(ball_and_block):
    """The workflow's shadow grid covers the ROI box only. A plate beyond it must still be
    trimmed: :class:`Shadow` sweeps the bone over the plate's own box there."""
    from bonescaffold.design.approach import Shadow
    from bonescaffold.kernel.levelset import LevelSet
    from bonescaffold.kernel.sweep import sweep

    bone, _ = ball_and_block
    sup = flanges.support_surface(bone)
    line = ((R + 0.3, -6.0, 0.0), (R + 0.3, 6.0, 0.0))  # on the ball's +x side
    p = flanges.FlangeParams(line=line, width=6.0, thickness=2.0, root=0.0)
    d = np.array([1.0, 0.0, 0.0])  # the ball's shadow runs along +x, over the whole plate
    far = LevelSet.empty(np.array([-60, -10, -10]), (20, 20, 20), H, bone.band)  # x < 0 only
    grid = sweep(bone, d, far)
    untrimmed = flanges.build_flange(p, sup, bone, shadow=grid)  # the bare grid misses it
    assert np.any(untrimmed.plate.values < 0)
    with pytest.raises(ParameterError, match="empty after trimming"):
        flanges.build_flange(p, sup, bone, shadow=Shadow(grid, bone, d))
    # and where the grid does cover a box, it is used as it is
    box = (np.array([-55, -5, -5]), (10, 10, 10))
    assert Shadow(grid, bone, d).on(*box) is grid
