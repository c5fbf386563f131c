"""The seeds and their geometry made once serve every strut diameter: the same struts."""

from __future__ import annotations

import hashlib

import numpy as np

from bonescaffold.kernel import fields
from bonescaffold.porous.voronoi import seed_solid, voronoi_seeds, voronoi_struts


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_struts_from_shared_seeds_equal_fresh_ones_whatever_the_order():
    solid = fields.sphere([0.0, 0.0, 0.0], 7.0, 0.25)
    args = (solid, 40, 40, 3)
    seeded = seed_solid(*args)
    geo = seeded.geometry
    before = _digest(geo.foot_grid, geo.dist2_grid, geo.depth_grid, seeded.seeds)
    # thick struts first: their deeper propagation must not leak into the thinner ones
    for d in (1.6, 0.6, 1.0):
        shared = voronoi_struts(*args, d, seeded=seeded)
        fresh = voronoi_struts(*args, d)
        assert np.array_equal(shared.values, fresh.values)
        assert (shared.values < 0).sum() > 1000
    assert _digest(geo.foot_grid, geo.dist2_grid, geo.depth_grid, seeded.seeds) == before
    assert np.array_equal(seeded.seeds, voronoi_seeds(*args))


def test_graded_random_points_share_alike():
    solid = fields.box([-6.0, -5.0, -4.0], [6.0, 5.0, 4.0], 0.25)
    pts = np.random.default_rng(1).uniform([-6, -5, -4], [6, 5, 4], size=(30, 3))
    seeded = seed_solid(solid, 0, 30, 5, pts)
    shared = voronoi_struts(solid, 0, 30, 5, 1.0, random_points=pts, seeded=seeded)
    fresh = voronoi_struts(solid, 0, 30, 5, 1.0, random_points=pts)
    assert np.array_equal(shared.values, fresh.values)
    assert np.array_equal(seeded.seeds[:30], pts)
