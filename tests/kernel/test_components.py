"""Small connected components against scipy.ndimage.label (6-connected)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from bonescaffold.kernel.components import (
    drop_small_components,
    inside_mask,
    min_samples,
    small_component_mask,
)
from bonescaffold.kernel.levelset import LevelSet


def _blobs(seed: int, shape=(40, 37, 45), density=0.3) -> np.ndarray:
    """Random inside masks with components of every size: smoothed noise, thresholded."""
    rng = np.random.default_rng(seed)
    noise = ndimage.gaussian_filter(rng.normal(size=shape), sigma=1.2 + seed % 3)
    return noise > np.quantile(noise, 1.0 - density)


def _reference(inside, n_min, region=None):
    labels, n = ndimage.label(inside)
    sizes = np.bincount(labels.ravel())
    if region is None:
        touched = np.ones(n + 1, dtype=bool)
    else:
        lo, hi = region
        sub = labels[tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))]
        touched = np.zeros(n + 1, dtype=bool)
        touched[np.unique(sub)] = True
    small = (sizes < n_min) & touched
    small[0] = False
    return small[labels], int(small.sum())


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("n_min", [1, 2, 9, 65, 400])
def test_small_components_match_labelling(seed, n_min):
    inside = _blobs(seed, density=0.15 + 0.05 * seed)
    want, n_want = _reference(inside, n_min)
    got, n = small_component_mask(inside, n_min)
    assert n == n_want
    assert np.array_equal(got, want)


@pytest.mark.parametrize("seed", range(4))
def test_small_components_in_a_region(seed):
    inside = _blobs(seed)
    rng = np.random.default_rng(seed + 10)
    for _ in range(5):
        lo = rng.integers(0, 20, size=3)
        hi = lo + rng.integers(1, 20, size=3)
        want, n_want = _reference(inside, 30, (lo, hi))
        got, n = small_component_mask(inside, 30, (lo, hi))
        assert n == n_want
        assert np.array_equal(got, want)


def test_components_that_are_flat_in_every_plane_are_walked_in_3d():
    """Rods along x: one sample per x-plane, so every plane's piece is small, yet a long rod
    is one large component; and a short one that is small."""
    inside = np.zeros((30, 8, 8), dtype=bool)
    inside[:, 2, 2] = True  # 30 samples
    inside[:, 2, 3] = inside[::7, 2, 4] = True  # the same rod, with side branches
    inside[:3, 6, 6] = True  # 3 samples: small for n_min > 3
    got, n = small_component_mask(inside, 10)
    want, n_want = _reference(inside, 10)
    assert (n, n_want) == (1, 1)
    assert np.array_equal(got, want)
    assert got[:3, 6, 6].all() and not got[:, 2].any()


def test_empty_region_and_inside_mask():
    values = np.random.default_rng(0).normal(size=(5, 6, 7)).astype(np.float32)
    assert np.array_equal(inside_mask(values), values < 0)
    got, n = small_component_mask(values < 0, 5, (np.array([2, 2, 2]), np.array([2, 4, 4])))
    assert n == 0 and not got.any()


def test_drop_small_components_sets_background():
    inside = _blobs(3)
    values = np.where(inside, -0.1, 0.1).astype(np.float32)
    ls = LevelSet(values, np.zeros(3, dtype=np.int64), 0.5, 1.0)
    n_min = min_samples(20 * 0.125, 0.5)
    out, n = drop_small_components(ls, 20 * 0.125)
    want, n_want = _reference(inside, n_min)
    assert n == n_want > 0
    assert np.all(out.values[want] == np.float32(1.0))
    assert np.array_equal(out.values[~want], values[~want])
    assert np.array_equal(ls.values, values)  # not in place
