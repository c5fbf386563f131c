"""The porosity solve: bracketed regula falsi (Illinois), few builds, the target met."""

import pytest

from bonescaffold.errors import ParameterError
from bonescaffold.kernel import fields
from bonescaffold.porous.common import porosity, solve_for_porosity


def _ball_in_box():
    """A 20 mm box solid; ``build(r)``: a centred ball of radius r (off the lattice's
    symmetry, so its sample count grows nearly continuously), so that the porosity
    1 - (4/3) pi r^3 / 20^3 falls smoothly with r as a strut pattern's does."""
    solid = fields.box([0.0] * 3, [20.0] * 3, 0.2)
    calls: list[float] = []

    def build(r: float):
        calls.append(r)
        return fields.sphere([10.03, 9.91, 10.07], r, 0.2)

    return solid, build, calls


@pytest.mark.parametrize("target", [0.55, 0.7, 0.9])
def test_target_met_in_a_few_builds(target):
    solid, build, calls = _ball_in_box()
    t, ls, p = solve_for_porosity(build, solid, target, 1.0, 9.5, tol=0.002)
    assert abs(p - target) <= 0.002
    assert 1.0 < t < 9.5
    assert abs(porosity(solid, ls, None) - p) < 1e-12
    # the two ends and at most five steps (bisection needs eight or more for this tolerance)
    assert len(calls) <= 7, calls
    assert len(set(calls)) == len(calls)  # no size built twice


def test_a_target_out_of_reach_is_refused_after_the_two_ends():
    solid, build, calls = _ball_in_box()
    with pytest.raises(ParameterError, match="out of reach"):
        solve_for_porosity(build, solid, 0.3, 1.0, 9.5)
    assert calls == [1.0, 9.5]
