"""Voronoi seeds given as a density or a spacing: one count for one body, counts in proportion
to the seed box between bodies, the same pores in both, and one way of giving the count."""

import numpy as np
import pytest
from pydantic import ValidationError

from bonescaffold.evaluate import pores as pm
from bonescaffold.kernel import fields
from bonescaffold.porous.api import PorousParams, make_porous
from bonescaffold.porous.targets import interior_cells, seed_box_volume_mm3
from bonescaffold.porous.voronoi import voronoi_seeds

H = 0.5


def _cube(side: float):
    return fields.box([0, 0, 0], [side] * 3, H, band=3 * H)


@pytest.fixture(scope="module")
def big():
    return _cube(40.0)


@pytest.fixture(scope="module")
def small():
    return _cube(28.0)


def _voronoi(solid, **count):
    return make_porous(solid, PorousParams(architecture="voronoi", strut_diameter=1.0, **count))


def _interior_pore_mm(solid, res) -> float:
    p = res.params
    cells = pm.cells_voronoi(voronoi_seeds(solid, p.n_random, p.n_surface, p.seed))
    st = pm.pore_sizes(interior_cells(solid, cells), res.levelset, cells)
    return float(st.effective_diameter_mm.mean())


def test_density_and_spacing_give_the_same_count(big):
    by_density = _voronoi(big, seeds_per_cm3=8.0)
    by_spacing = _voronoi(big, seed_spacing_mm=5.0)  # 1 / 5³ per mm³ = 8 per cm³
    box = seed_box_volume_mm3(big)
    assert box == pytest.approx(40.0**3, rel=0.05)
    assert by_density.params.n_random == by_spacing.params.n_random == round(8e-3 * box)
    assert by_density.solved["n_random"] == by_density.params.n_random
    assert np.array_equal(by_density.levelset.values, by_spacing.levelset.values)
    # the count is the one built: the same as giving n_random directly
    direct = _voronoi(big, n_random=by_density.params.n_random)
    assert np.array_equal(direct.levelset.values, by_density.levelset.values)


def test_density_transfers_between_bodies(big, small):
    a = _voronoi(big, seed_spacing_mm=4.5, n_surface=0)
    b = _voronoi(small, seed_spacing_mm=4.5, n_surface=0)
    ratio = a.params.n_random / b.params.n_random
    assert ratio == pytest.approx(seed_box_volume_mm3(big) / seed_box_volume_mm3(small), rel=0.01)
    assert ratio == pytest.approx((40.0 / 28.0) ** 3, rel=0.05)
    # the same spacing makes the same pores in both (whole cells' mean, within 10 %)
    da, db = _interior_pore_mm(big, a), _interior_pore_mm(small, b)
    assert abs(da / db - 1.0) <= 0.10
    # while the same count would not: the small body's pores shrink
    c = _voronoi(small, n_random=a.params.n_random, n_surface=0)
    assert _interior_pore_mm(small, c) < 0.85 * db


def test_default_count_unchanged(big):
    p = PorousParams(architecture="voronoi", strut_diameter=1.0)
    assert (p.n_random, p.n_surface) == (600, 600)
    assert p.seeds_per_cm3 is None and p.seed_spacing_mm is None


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"n_random": 300, "seeds_per_cm3": 5.0}, "n_random and seeds_per_cm3"),
        ({"seeds_per_cm3": 5.0, "seed_spacing_mm": 4.0}, "seeds_per_cm3 and seed_spacing_mm"),
        ({"n_random": 600, "seed_spacing_mm": 4.0}, "one way only"),
        ({"seeds_per_cm3": 0.0}, "greater than 0"),
    ],
)
def test_one_way_of_giving_the_count(kwargs, needle):
    with pytest.raises(ValidationError) as exc:
        PorousParams(architecture="voronoi", strut_diameter=1.0, **kwargs)
    assert needle in str(exc.value)


def test_density_is_for_voronoi_only():
    with pytest.raises(ValidationError) as exc:
        PorousParams(architecture="bcc", cell_size=5.0, strut_diameter=1.0, seeds_per_cm3=5.0)
    assert "voronoi only" in str(exc.value)


def test_too_many_seeds_refused(big):
    from bonescaffold.errors import ParameterError

    with pytest.raises(ParameterError) as exc:
        _voronoi(big, seed_spacing_mm=0.5)
    assert "seed_spacing_mm" in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"architecture": "voronoi", "strut_diameter": 1.0},
        {"architecture": "voronoi", "strut_diameter": 1.0, "seeds_per_cm3": 5.0},
        {"architecture": "voronoi", "porosity": 0.8, "pore_diameter": 4.0},
        {"architecture": "bcc", "porosity": 0.8, "pore_diameter": 4.0, "min_feature_mm": 0.5},
    ],
)
def test_recipe_round_trip(kwargs):
    """A recipe stores the parameters' dump and builds them again from it."""
    p = PorousParams(**kwargs)
    assert PorousParams(**p.model_dump(mode="json")) == p
