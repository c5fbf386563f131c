"""The phantom case and its ROI cylinder, shared by the design tests (built once per module)."""

import pytest

from bonescaffold.cases.phantom import malunited_femur
from bonescaffold.design.frame import Cylinder


@pytest.fixture(scope="module")
def case():
    return malunited_femur(seed=0)


@pytest.fixture(scope="module")
def cyl(case):
    return Cylinder(p0=tuple(case.roi_p0), p1=tuple(case.roi_p1), radius=case.roi_radius)
