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
