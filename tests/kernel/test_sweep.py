"""The sweep (shadow) kernel against exact shadows: a ball's is a half-infinite capsule, a
cube's is found by brute force along each line on its analytic distance."""

import numpy as np
import pytest

from bonescaffold.errors import ParameterError
from bonescaffold.kernel import fields
from bonescaffold.kernel.levelset import LevelSet
from bonescaffold.kernel.sweep import sweep

H = 0.25
DIRECTIONS = [(1, 0, 0), (0, 0, -1), (0.6, 0.8, 0), (-0.82, 0, -0.57), (1, 1, 1), (0.3, -0.2, 0.93)]


def _unit(d) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    return d / np.linalg.norm(d)


@pytest.fixture(scope="module")
def ball():
    return fields.sphere((0.3, -0.2, 0.1), 3.0, voxel=H)


@pytest.fixture(scope="module")
def out_box():
    return LevelSet.empty(np.array([-40, -40, -40]), (80, 80, 80), H, 3 * H)


@pytest.mark.parametrize("d", DIRECTIONS)
def test_ball_shadow_is_the_capsule(ball, out_box, d):
    d = _unit(d)
    sh = sweep(ball, d, out_box)
    assert sh.shape == out_box.shape and np.array_equal(sh.offset, out_box.offset)
    c = np.array([0.3, -0.2, 0.1])
    exact = fields.capsule(c, c + 100 * d, 3.0, like=out_box)
    near = np.abs(exact.values) < 0.5 * exact.band  # away from the clamp
    err = (sh.values - exact.values)[near] / H
    assert err.max() <= 0.05  # (the ball is sampled: its trilinear field is a hair high)
    assert err.min() >= -0.15  # conservative, and only a small fraction of a voxel
    inside_exact = exact.values < -0.05 * H
    assert np.all(sh.values[inside_exact] < 0)


@pytest.mark.parametrize("d", [(0.6, 0.8, 0.1), (-0.82, 0.3, -0.57), (1, 1, 1)])
def test_cube_shadow_matches_brute_force(d):
    """Lines passing the cube's edges and corners dip between slices: the bound holds.
    The reference is the running minimum of the cube's own (trilinear) field in fine steps."""
    d = _unit(d)
    cube = fields.box((-2.0, -1.5, -1.0), (1.5, 2.0, 1.0), voxel=H)
    box = LevelSet.empty(np.array([-28, -28, -28]), (56, 56, 56), H, cube.band)
    sh = sweep(cube, d, box)
    idx = np.indices(box.shape).reshape(3, -1).T
    pts = (idx + box.offset) * H
    near = np.abs(sh.values.reshape(-1)) < 0.5 * cube.band
    pts = pts[near]
    best = np.full(len(pts), np.inf)
    for t in np.arange(0.0, 16.0, 0.05 * H):
        np.minimum(best, cube.sample(pts - t * d), out=best)
    err = (sh.values.reshape(-1)[near] - best) / H
    # the read-out interpolates the lines' minima once more: a hair high at swept edges
    assert err.max() <= 0.25
    assert err.min() >= -0.5  # the dip bound, at most half a step below


def test_solid_is_in_its_own_sweep(ball):
    sh = sweep(ball, _unit((0.3, -0.2, 0.93)))
    assert np.all(sh.values <= ball.values)


def test_nothing_upstream_of_the_solid(ball, out_box):
    d = _unit((1, 0, 0))
    sh = sweep(ball, d, out_box)
    x = (np.arange(out_box.shape[0]) + out_box.offset[0]) * H
    assert np.all(sh.values[x < 0.3 - 3.0 - 3 * H] == np.float32(ball.band))


@pytest.mark.parametrize("bad", [(0, 0, 0), (np.nan, 1, 0), (1, 0)])
def test_bad_direction_is_refused(ball, bad):
    with pytest.raises(ParameterError, match="direction"):
        sweep(ball, bad)


@pytest.mark.parametrize("d", DIRECTIONS)
def test_a_sweep_does_not_depend_on_its_box(ball, d):
    """Any box's samples are those of a larger box's sweep, bit for bit (the flanges cut
    their shadow from a sweep made around a previous plate)."""
    big = sweep(ball, _unit(d), box=(np.array([-30, -25, -35]), (61, 57, 66)))
    rng = np.random.default_rng(7)
    for _ in range(4):
        lo = rng.integers(0, 25, size=3)
        shape = tuple(int(x) for x in rng.integers(3, 30, size=3))
        small = sweep(ball, _unit(d), box=(big.offset + lo, shape))
        cut = big.values[tuple(slice(int(a), int(a) + n) for a, n in zip(lo, shape, strict=True))]
        assert small.values.tobytes() == cut.tobytes()
