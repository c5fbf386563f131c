"""The range in which the exact predicates' float filter and expansions are exact."""

from __future__ import annotations

import numpy as np
import pytest

from bonescaffold.mesh.predicates import coords_safe


@pytest.mark.parametrize(
    "coords,safe",
    [
        ([[0.0, 0.0, 0.0]], True),  # zeros are always safe
        ([[1.0, -2.0, 3.0]], True),
        ([[-1e-60, 1e60, 0.0]], True),  # the range's ends
        ([[1e-61, 0.0, 0.0]], False),
        ([[1.0, -1e61, 1.0]], False),
        ([[np.inf, 1.0, 1.0]], False),
        ([[np.nan, 1.0, 1.0]], True),  # not nonzero: the callers reject NaN themselves
        ([[np.nan, 1e-70, 1.0]], False),
    ],
)
def test_coords_safe(coords, safe):
    v = np.asarray(coords, dtype=np.float64)
    assert coords_safe(v) is safe
    big = np.repeat(v, 50_000, axis=0)  # the same verdict on many rows
    big[::7] = 1.0
    assert coords_safe(big) is safe
