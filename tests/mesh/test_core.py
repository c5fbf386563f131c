"""Mesh basics: the per-axis bounds by one parallel pass."""

from __future__ import annotations

import numpy as np
import pytest

from bonescaffold.mesh.core import Mesh, column_bounds


@pytest.mark.parametrize("n", [1, 2, 7, 16_384, 16_385, 300_001])
def test_column_bounds_are_numpys(n):
    rng = np.random.default_rng(n)
    v = rng.normal(size=(n, 3)) * rng.choice([1e-9, 1.0, 1e9], size=(n, 1))
    lo, hi = column_bounds(v)
    assert np.array_equal(lo, v.min(axis=0)) and np.array_equal(hi, v.max(axis=0))
    assert lo.dtype == hi.dtype == np.float64


def test_a_nan_makes_its_column_nan_as_in_numpy():
    v = np.random.default_rng(0).normal(size=(100_000, 3))
    v[70_000, 1] = np.nan
    v[0, 2] = np.nan  # the first value of a chunk, too
    lo, hi = column_bounds(v)
    np.testing.assert_array_equal(lo, v.min(axis=0))
    np.testing.assert_array_equal(hi, v.max(axis=0))
    assert np.isfinite(lo[0]) and np.isnan(lo[1:]).all() and np.isnan(hi[1:]).all()


def test_mesh_bounds_and_volume_use_them():
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 3, 0], [0, 0, 4]], dtype=float) + 1e4
    m = Mesh(v, [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    lo, hi = m.bounds
    np.testing.assert_array_equal(lo, [1e4, 1e4, 1e4])
    np.testing.assert_array_equal(hi, [1e4 + 2, 1e4 + 3, 1e4 + 4])
    assert m.volume == pytest.approx(4.0, rel=1e-12)  # 2 * 3 * 4 / 6
