"""The exact weld (bonescaffold.mesh.weld) gives, bit for bit, what each weld it replaced gave.

The references below are copies of those welds: the checker's hash weld, the STL reader's
lexsort weld of triangle-soup corners and the signed-distance clean-up's lexsort weld (sorted
vertices, collapsed faces dropped).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from numba import njit

from bonescaffold.kernel import mesh_to_volume
from bonescaffold.mesh.weld import weld_corners, weld_vertices

# ---------------------------------------------------------------------------------------------
# Copies of the replaced welds
# ---------------------------------------------------------------------------------------------


@njit
def _old_unique_rows(bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = bits.shape[0]
    size = 1
    while size < 2 * n + 2:
        size *= 2
    mask = np.uint64(size - 1)
    table = np.full(size, -1, dtype=np.int64)
    inverse = np.empty(n, dtype=np.int64)
    first = np.empty(n, dtype=np.int64)
    k = 0
    c1 = np.uint64(0x9E3779B97F4A7C15)
    c2 = np.uint64(0xC2B2AE3D27D4EB4F)
    c3 = np.uint64(0x165667B19E3779F9)
    s = np.uint64(31)
    for i in range(n):
        h = bits[i, 0] * c1 ^ bits[i, 1] * c2 ^ bits[i, 2] * c3
        h ^= h >> s
        slot = h & mask
        while True:
            u = table[slot]
            if u < 0:
                table[slot] = k
                first[k] = i
                inverse[i] = k
                k += 1
                break
            r = first[u]
            if bits[r, 0] == bits[i, 0] and bits[r, 1] == bits[i, 1] and bits[r, 2] == bits[i, 2]:
                inverse[i] = u
                break
            slot = (slot + np.uint64(1)) & mask
    return inverse, first[:k].copy()


def old_check_weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """bonescaffold.mesh.check.weld_vertices before the split."""
    v = np.ascontiguousarray(vertices, dtype=np.float64) + 0.0  # -0.0 -> +0.0
    inverse, first = _old_unique_rows(v.view(np.uint64).reshape(-1, 3))
    return v[first], inverse[np.asarray(faces, dtype=np.int64)]


def old_io_weld(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """bonescaffold.mesh.io._weld (the STL reader's)."""
    k = len(corners)
    if k == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    order = np.lexsort((corners[:, 2], corners[:, 1], corners[:, 0]))  # stable
    s = corners[order]
    new = np.empty(k, dtype=bool)
    new[0] = True
    np.any(s[1:] != s[:-1], axis=1, out=new[1:])
    group = np.cumsum(new) - 1
    first = order[new]  # stable sort: the earliest corner of each group
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    inverse = np.empty(k, dtype=np.int64)
    inverse[order] = rank[group]
    with np.errstate(invalid="ignore"):  # signalling NaNs in a broken file; reported later
        vertices = corners[np.sort(first)].astype(np.float64) + 0.0  # -0.0 + 0.0 is 0.0
    return vertices, inverse.reshape(-1, 3)


def old_m2v_weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """bonescaffold.kernel.mesh_to_volume._weld before the split."""
    v = vertices + 0.0  # turns -0.0 into +0.0 so that both weld
    order = np.lexsort((v[:, 2], v[:, 1], v[:, 0]))
    sv = v[order]
    new = np.ones(len(v), dtype=bool)
    new[1:] = np.any(sv[1:] != sv[:-1], axis=1)
    remap = np.empty(len(v), dtype=np.int64)
    remap[order] = np.cumsum(new) - 1
    f = remap[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    return np.ascontiguousarray(sv[new]), np.ascontiguousarray(f[keep])


# ---------------------------------------------------------------------------------------------
# Random meshes with many exact duplicates, -0.0 and NaNs
# ---------------------------------------------------------------------------------------------

_VALUES = np.array([0.0, 1.0, -2.5, 0.1, 1e-3, 400.25, -1e-300, 3.0e12, np.inf])
#: NaNs with different bits: quiet, negative, with a payload, signalling
_NANS64 = np.array(
    [0x7FF8000000000000, 0xFFF8000000000000, 0x7FF8000000000123, 0x7FF4000000000000],
    dtype=np.uint64,
).view(np.float64)
_NANS32 = np.array([0x7FC00000, 0xFFC00000, 0x7FC00123, 0x7FA00000], dtype=np.uint32).view(
    np.float32
)


def random_points(seed: int, n: int, *, nan: bool, dtype=np.float64) -> np.ndarray:
    """(n, 3) points drawn from a small pool (so most repeat), zeros of either sign."""
    rng = np.random.default_rng(seed)
    pool = rng.choice(_VALUES if seed % 2 else _VALUES[:-1], size=(max(n // 8, 2), 3))
    pool = np.concatenate([pool, rng.normal(size=(4, 3))])  # a few unique points
    v = pool[rng.integers(0, len(pool), n)].astype(dtype)
    zero = v == 0
    v[zero & (rng.random(v.shape) < 0.5)] = -0.0
    if nan:
        nans = _NANS64 if dtype == np.float64 else _NANS32
        rows = rng.integers(0, n, max(n // 20, 2))
        v[rows, rng.integers(0, 3, len(rows))] = nans[rng.integers(0, len(nans), len(rows))]
        v[rows[-1]] = v[rows[0]]  # the same NaN bits twice
    return v


def random_faces(seed: int, n_vertices: int, m: int) -> np.ndarray:
    return np.random.default_rng(seed + 1000).integers(0, n_vertices, size=(m, 3))


def assert_identical(new: tuple[np.ndarray, ...], old: tuple[np.ndarray, ...]) -> None:
    assert len(new) == len(old)
    for a, b in zip(new, old, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes()  # bit for bit: -0.0, NaN payloads, order


# ---------------------------------------------------------------------------------------------
# Bit-identity with each replaced weld
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("nan", [False, True])
@pytest.mark.filterwarnings("ignore:invalid value")  # signalling NaNs warn, in both
def test_weld_vertices_is_the_checkers_weld(seed, nan):
    v = random_points(seed, 3000, nan=nan)
    f = random_faces(seed, len(v), 1000)
    assert_identical(weld_vertices(v, f), old_check_weld(v, f))
    # int32 faces and float32 vertices are converted as before
    v32 = random_points(seed, 500, nan=nan, dtype=np.float32)
    f32 = random_faces(seed, len(v32), 200).astype(np.int32)
    assert_identical(weld_vertices(v32, f32), old_check_weld(v32, f32))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("nan", [False, True])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_weld_corners_is_the_stl_readers_weld(seed, nan, dtype):
    corners = random_points(seed, 3 * 1000, nan=nan, dtype=dtype)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # signalling NaNs pass silently
        new = weld_corners(corners)
    assert_identical(new, old_io_weld(corners))
    if nan:  # a corner with a NaN is a vertex of its own
        rows = np.isnan(corners).any(axis=1)
        assert len(np.unique(new[1].ravel()[rows])) == rows.sum()


def test_weld_corners_of_a_strided_binary_stl_record_array():
    rng = np.random.default_rng(5)
    records = np.zeros(400, dtype=[("normal", "<f4", 3), ("corners", "<f4", (3, 3)), ("a", "<u2")])
    records["corners"] = random_points(5, 1200, nan=True, dtype=np.float32).reshape(-1, 3, 3)
    records["normal"] = rng.normal(size=(400, 3))
    corners = records["corners"].reshape(-1, 3)
    assert_identical(weld_corners(corners), old_io_weld(corners))


@pytest.mark.parametrize("name", ["tibia_VHF_left_muscle-growth.stl", "trimesh_soup.stl"])
def test_weld_corners_of_real_binary_stl_files(name):
    data = (Path(__file__).resolve().parents[1] / "data" / name).read_bytes()
    record = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
    count = int.from_bytes(data[80:84], "little")
    corners = np.frombuffer(data, dtype=record, count=count, offset=84)["corners"].reshape(-1, 3)
    assert_identical(weld_corners(corners), old_io_weld(corners))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_weld_corners_empty(dtype):
    corners = np.zeros((0, 3), dtype=dtype)
    assert_identical(weld_corners(corners), old_io_weld(corners))


@pytest.mark.parametrize("seed", range(6))
def test_sorted_weld_is_the_signed_distance_weld(seed):
    v = random_points(seed, 3000, nan=False)  # the signed distance rejects NaN before
    f = random_faces(seed, len(v), 1000)
    new = mesh_to_volume._weld(v, f)
    assert_identical(new, old_m2v_weld(v, f))
    wv, wf = weld_vertices(v, f, sort=True)
    assert_identical((wv,), (old_m2v_weld(v, f)[0],))
    assert wf.shape == f.shape  # the weld itself keeps collapsed faces


def test_welds_agree_on_a_real_mesh():
    from bonescaffold.cases.defect import load_tibia

    mesh = load_tibia()
    rng = np.random.default_rng(0)
    v = mesh.vertices - mesh.vertices[0]
    v[rng.random(v.shape) < 0.02] = 0.0
    v[(v == 0) & (rng.random(v.shape) < 0.5)] = -0.0
    copies = rng.integers(0, len(v), 3000)  # exact copies, zeros of the other sign
    v = np.concatenate([v, np.where(v[copies] == 0, -v[copies], v[copies])])
    f = np.concatenate([mesh.faces, (len(mesh.vertices) + np.arange(3000)).reshape(-1, 3)])
    assert_identical(mesh_to_volume._weld(v, f), old_m2v_weld(v, f))
    assert_identical(weld_vertices(v, f), old_check_weld(v, f))
    assert_identical(weld_corners(v[f].reshape(-1, 3)), old_io_weld(v[f].reshape(-1, 3)))


# ---------------------------------------------------------------------------------------------
# The weld's own rules
# ---------------------------------------------------------------------------------------------


def test_signed_zeros_weld_and_become_positive():
    v = np.array([[0.0, -0.0, 1.0], [-0.0, 0.0, 1.0], [-0.0, -0.0, -0.0], [0.0, 0.0, 0.0]])
    f = np.array([[0, 1, 2], [1, 3, 2]])
    wv, wf = weld_vertices(v, f)
    np.testing.assert_array_equal(wf, [[0, 0, 1], [0, 1, 1]])
    assert wv.shape == (2, 3) and not np.signbit(wv).any()
    sv, sf = weld_vertices(v, f, sort=True)
    np.testing.assert_array_equal(sv, [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(sf, [[1, 1, 0], [1, 0, 0]])
    cv, cf = weld_corners(v[[0, 1, 2, 3, 0, 2]])
    np.testing.assert_array_equal(cf, [[0, 0, 1], [1, 0, 1]])


def test_nan_rows_weld_by_bits_but_corners_never():
    nan = np.nan
    v = np.array([[nan, 0.0, 0.0], [nan, 0.0, 0.0], [nan, -0.0, 0.0]])
    _, f = weld_vertices(v, np.array([[0, 1, 2]]))
    np.testing.assert_array_equal(f, [[0, 0, 0]])  # same bits (once -0.0 is +0.0)
    cv, cf = weld_corners(v)
    np.testing.assert_array_equal(cf, [[0, 1, 2]])
    assert np.isnan(cv[:, 0]).all()


@pytest.mark.parametrize("n_parts", [1, 2, 3, 7])
def test_unique_rows_do_not_depend_on_the_number_of_parts(n_parts):
    """Every split of the rows into parts gives the labels of the serial weld."""
    from bonescaffold.mesh.weld import _unique_rows_parallel

    rng = np.random.default_rng(n_parts)
    rows = rng.integers(0, 40, size=(200_000, 3)).astype(np.uint64)  # many repeats
    rows[::97] = rows[0]
    inverse, first = _unique_rows_parallel(rows, n_parts)
    old_inverse, old_first = _old_unique_rows(rows)
    assert np.array_equal(inverse, old_inverse) and np.array_equal(first, old_first)
    assert 1000 < len(first) < len(rows)
