"""Mesh → level set on a sub-box: bit-identical to the whole mesh's field cropped to the box."""

import hashlib
from pathlib import Path

import numba
import numpy as np
import pytest
import trimesh

from bonescaffold.errors import ParameterError, ResourceError
from bonescaffold.kernel import mesh_to_volume as m2v
from bonescaffold.kernel.levelset import LevelSet, resize
from bonescaffold.kernel.mesh_to_volume import mesh_to_levelset
from bonescaffold.mesh.core import Mesh

DATA = Path(__file__).resolve().parents[1] / "data"


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def _load(name: str, units: str = "mm") -> Mesh:
    from bonescaffold.mesh.io import read_mesh

    return read_mesh(DATA / name, units=units)


def _sphere(subdivisions: int = 4, radius: float = 7.0, centre=(0.3, -0.2, 0.1)) -> Mesh:
    tm = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(tm.vertices + np.asarray(centre), tm.faces)


def _holed_sphere() -> Mesh:
    sphere = _sphere()
    rng = np.random.default_rng(12)
    keep = np.ones(sphere.n_faces, dtype=bool)
    keep[rng.choice(sphere.n_faces, 12, replace=False)] = False
    return Mesh(sphere.vertices, sphere.faces[keep])


def _assert_bit_identical(got: LevelSet, whole: LevelSet, offset, shape) -> None:
    """``got`` is ``whole`` cropped to (offset, shape), bit for bit (the sign of zero too)."""
    ref = resize(whole, offset, tuple(shape))
    assert got.shape == tuple(shape) and got.values.dtype == np.float32
    np.testing.assert_array_equal(got.offset, np.asarray(offset))
    assert got.voxel == whole.voxel and got.band == whole.band
    diff = got.values.view(np.uint32) != ref.values.view(np.uint32)
    assert not diff.any(), (
        f"{diff.sum()} of {diff.size} samples differ, "
        f"{(np.signbit(got.values) != np.signbit(ref.values)).sum()} in sign"
    )


class _Paths:
    """Counts how the sub-box calls went: fallbacks to the whole box and abstentions."""

    def __init__(self, monkeypatch):
        self.whole = 0  # whole-box computations (the holes fallback, or no box)
        self.sub = []  # (abstaining samples, weak far samples) of each sub-box raster
        whole_fn, raster_fn = m2v._distance_and_sign, m2v._raster

        def whole(*a, **k):
            self.whole += 1
            return whole_fn(*a, **k)

        def raster(*a, **k):
            out = raster_fn(*a, **k)
            if tuple(a[5]) != tuple(a[3]):  # a sub-box, not the frame itself
                self.sub.append(out[2:])
            return out

        monkeypatch.setattr(m2v, "_distance_and_sign", whole)
        monkeypatch.setattr(m2v, "_raster", raster)


def _random_boxes(ls: LevelSet, n: int, seed: int):
    """Boxes of every size (1 sample up to beyond the whole box), partly outside it too."""
    rng = np.random.default_rng(seed)
    shp = np.asarray(ls.shape)
    for _ in range(n):
        offset = ls.offset + rng.integers(-shp // 4, shp)
        yield offset, tuple(int(s) for s in rng.integers(1, shp + 3))


# ---------------------------------------------------------------------------------------------
# (a) the phantom femur: a closed mesh, the case of the workflow
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def phantom():
    from bonescaffold.cases.phantom import malunited_femur

    mesh = malunited_femur(seed=0).mesh()
    return mesh, mesh_to_levelset(mesh, 0.5)


def test_phantom_box_around_its_middle_is_bit_identical(phantom, monkeypatch):
    mesh, whole = phantom
    paths = _Paths(monkeypatch)
    shp = np.asarray(whole.shape)
    # the middle third along the shaft (z), cutting x and y a little: every axis is cut
    offset = whole.offset + np.array([5, 7, shp[2] // 3])
    shape = (int(shp[0]) - 13, int(shp[1]) - 9, int(shp[2]) // 3)
    ls = mesh_to_levelset(mesh, 0.5, box=(offset, shape))
    _assert_bit_identical(ls, whole, offset, shape)
    assert paths.whole == 0 and paths.sub == [(0, 0)]  # closed: no ray abstains
    v = ls.values
    assert (v == -ls.band).sum() > 10_000 and (v == ls.band).sum() > 10_000
    assert (np.abs(v) < ls.band).sum() > 10_000
    # smaller boxes inside the bone's middle, down to a single column and a single sample
    mid = whole.offset + shp // 2
    for off, sh in [
        (mid - 10, (20, 20, 20)),
        (mid - [0, 0, 40], (1, 1, 80)),
        (mid + [3, -2, 5], (1, 1, 1)),
        (mid - [30, 0, 0], (60, 1, 1)),
    ]:
        _assert_bit_identical(mesh_to_levelset(mesh, 0.5, box=(off, sh)), whole, off, sh)
    assert paths.whole == 0


def test_workflow_bone_levelset_equals_the_whole_bone_cropped(phantom):
    from bonescaffold.design.frame import Cylinder
    from bonescaffold.workflow.stages import BONE_MARGIN_MM, bone_levelset

    mesh, whole = phantom
    roi = {"p0": [0.0, 0.0, 48.0], "p1": [0.0, 0.0, 112.0], "radius": 27.0}
    ls = bone_levelset({"roi": roi, "voxel": 0.5, "mesh": None}, mesh)
    lo, hi = Cylinder(**roi).bounds()
    keep = LevelSet.around(lo - BONE_MARGIN_MM, hi + BONE_MARGIN_MM, 0.5, whole.band)
    _assert_bit_identical(ls, whole, keep.offset, keep.shape)
    assert (ls.values < 0).sum() > 100_000


# ---------------------------------------------------------------------------------------------
# (b) meshes from tests/data with holes and duplicate faces
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def holed_tibia():
    """The tibia with 40 faces removed (holes), 500 copied and 50 copied reversed."""
    tibia = _load("tibia_VHF_left_muscle-growth.stl")
    rng = np.random.default_rng(0)
    f = tibia.faces
    keep = np.setdiff1d(np.arange(len(f)), rng.choice(len(f), 40, replace=False))
    dup = rng.choice(keep, 500, replace=False)
    mesh = Mesh(tibia.vertices, np.concatenate([f[keep], f[dup], f[dup[:50], ::-1]]))
    return mesh, mesh_to_levelset(mesh, 0.8)


def test_holed_tibia_with_duplicate_faces_every_box_bit_identical(holed_tibia, monkeypatch):
    mesh, whole = holed_tibia
    paths = _Paths(monkeypatch)
    shp = np.asarray(whole.shape)
    boxes = [(whole.offset + [x, 30, z], (20, 20, 20)) for x in (40, 60) for z in (100, 260, 280)]
    boxes += [
        (whole.offset + [0, 0, 180], (int(shp[0]), int(shp[1]), 60)),  # a 48 mm slice
        (whole.offset - 2, (8, 9, 10)),  # a corner, partly outside
        (whole.offset + shp - 5, (9, 8, 7)),  # the opposite corner
        (whole.offset + [60, 50, -20], (3, 3, int(shp[2]) + 40)),  # a column through it all
    ]
    for offset, shape in boxes:
        ls = mesh_to_levelset(mesh, 0.8, box=(offset, shape))
        _assert_bit_identical(ls, whole, offset, shape)
    # both ways a sub-box can go were taken: rays through the holes abstain in some boxes that
    # hold no far sample with a weak vote (the far-region step is skipped), and in others far
    # samples have weak votes (the whole box is computed and cropped)
    assert any(ab > 0 and wf == 0 for ab, wf in paths.sub)
    assert paths.whole == sum(wf > 0 for _, wf in paths.sub) >= 1


def test_wallhole_with_duplicated_faces_random_boxes():
    wall = _load("trimesh_wallhole.obj")
    mesh = Mesh(wall.vertices, np.concatenate([wall.faces, wall.faces[::4]]))
    whole = mesh_to_levelset(mesh, 0.2)
    assert (whole.values < 0).any()
    for offset, shape in _random_boxes(whole, 20, seed=3):
        _assert_bit_identical(
            mesh_to_levelset(mesh, 0.2, box=(offset, shape)), whole, offset, shape
        )


def test_holed_sphere_random_boxes(monkeypatch):
    mesh = _holed_sphere()
    whole = mesh_to_levelset(mesh, 0.3)
    paths = _Paths(monkeypatch)
    for offset, shape in _random_boxes(whole, 25, seed=4):
        _assert_bit_identical(
            mesh_to_levelset(mesh, 0.3, box=(offset, shape)), whole, offset, shape
        )
    assert any(ab > 0 for ab, _ in paths.sub)


def test_soup_far_regions_cut_by_the_box_would_change_signs_so_the_whole_box_decides():
    """On an open triangle soup, far regions cut at the box faces vote differently: running the
    far-region step on the box alone flips signs, which is why such a box is computed whole."""
    mesh = _load("trimesh_soup.stl", units="m")
    h, band = 20.0, 60.0
    whole = mesh_to_levelset(mesh, h)
    offset, shape = whole.offset + 14, (29, 29, 29)
    _assert_bit_identical(mesh_to_levelset(mesh, h, box=(offset, shape)), whole, offset, shape)
    # what a box-local far-region step would give
    v, f, _ = m2v._clean_for_sign(mesh)
    local, weak, abstained, weak_far = m2v._raster(
        v, f, whole.offset, whole.shape, np.full(3, 14), shape, h, band, with_sign=True
    )
    assert abstained > 0 and weak_far > 0
    m2v._settle_far_regions(local, weak, band)
    ref = resize(whole, offset, shape).values
    assert 0 < (np.sign(local) != np.sign(ref)).sum() < 100


def test_holes_fallback_that_does_not_fit_in_memory_says_why(holed_tibia, monkeypatch):
    mesh, whole = holed_tibia
    real = m2v.check_grid_memory

    def small_memory(shape, what="level set"):  # the whole mesh's grid does not fit
        if np.prod(shape) >= np.prod(whole.shape):
            raise ResourceError(f"a {what} of {shape} voxels needs too much")
        real(shape, what)

    monkeypatch.setattr(m2v, "check_grid_memory", small_memory)
    offset, shape = whole.offset + [0, 0, 180], (whole.shape[0], whole.shape[1], 60)
    with pytest.raises(ResourceError, match="holes whose rays reach the box") as err:
        mesh_to_levelset(mesh, 0.8, box=(offset, shape), path="holed.stl")
    assert "holed.stl" in str(err.value)


# ---------------------------------------------------------------------------------------------
# (c) boxes partly outside, tiny, covering everything; no box
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def torus():
    tm = trimesh.creation.torus(major_radius=8.0, minor_radius=3.0, major_sections=96)
    mesh = Mesh(np.asarray(tm.vertices) + [0.13, -0.4, 0.05], np.asarray(tm.faces))
    return mesh, mesh_to_levelset(mesh, 0.3)


def test_boxes_partly_outside_tiny_and_covering_everything(torus, monkeypatch):
    mesh, whole = torus
    paths = _Paths(monkeypatch)
    o, s = whole.offset, np.asarray(whole.shape)
    boxes = [(o - 5, tuple(s + 10)), (o, tuple(s))]  # covering everything; the mesh's box
    for axis in range(3):  # half outside below, half outside above, along each axis
        lo, hi = o.copy(), o.copy()
        lo[axis] -= s[axis] // 2
        hi[axis] += s[axis] // 2 + 1
        boxes += [(lo, tuple(s)), (hi, tuple(s))]
    boxes += [(o + s // 2, (1, 1, 1)), (o + s // 3, (1, 2, 1)), (o - 1, (1, 1, 1))]
    boxes += [(o + s // 2 - [0, 0, 30], (1, 1, 60)), (o + s // 2 - [30, 0, 0], (60, 1, 1))]
    boxes += [(o + [0, s[1] // 2, 0], (int(s[0]), 1, int(s[2])))]  # one plane
    for offset, shape in boxes + list(_random_boxes(whole, 20, seed=5)):
        _assert_bit_identical(
            mesh_to_levelset(mesh, 0.3, box=(offset, shape)), whole, offset, shape
        )
    assert paths.whole == 2  # only the two boxes holding the mesh's whole box
    assert all(ab == 0 for ab, _ in paths.sub)


def test_box_outside_the_mesh_is_background(torus):
    mesh, whole = torus
    offset = whole.offset + np.array([0, whole.shape[1], 0])  # just beyond, along y
    ls = mesh_to_levelset(mesh, 0.3, box=(offset, (4, 5, 6)))
    assert ls.shape == (4, 5, 6) and np.all(ls.values == np.float32(ls.band))
    np.testing.assert_array_equal(ls.offset, offset)


def test_box_result_does_not_depend_on_the_number_of_threads(torus):
    mesh, whole = torus
    offset, shape = whole.offset + [7, 3, 2], (40, 50, 20)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = mesh_to_levelset(mesh, 0.3, box=(offset, shape))
    finally:
        numba.set_num_threads(before)
    many = mesh_to_levelset(mesh, 0.3, box=(offset, shape))
    np.testing.assert_array_equal(one.values.view(np.uint32), many.values.view(np.uint32))
    _assert_bit_identical(many, whole, offset, shape)


def _digest(ls: LevelSet) -> str:
    h = hashlib.sha256(ls.values.tobytes())
    h.update(ls.offset.astype("<i8").tobytes())
    h.update(str(ls.shape).encode())
    return h.hexdigest()[:32]


def _host_has_fma() -> bool:
    import llvmlite.binding as llvm

    return bool(llvm.get_host_cpu_features().get("fma", False))


@pytest.mark.skipif(not _host_has_fma(), reason="digests taken with fused multiply-add")
@pytest.mark.parametrize(
    ("name", "voxel", "digest"),
    [
        ("sphere", 0.3, "ca20c2c0f5405728dbbcb8ced5cbed58"),
        ("holed sphere", 0.3, "f7090c736e947a192d26f425b92e8b70"),
        ("tibia", 1.0, "d7d8e331bf804a4f82468b51a49a0a29"),
    ],
)
def test_no_box_gives_the_field_of_the_implementation_before_sub_boxes(name, voxel, digest):
    """Digests of ``mesh_to_levelset(mesh, voxel)`` taken with the code before ``box`` existed
    (x86-64 with FMA): adding the sub-box mode changed no bit of the whole-box field."""
    mesh = {
        "sphere": _sphere,
        "holed sphere": _holed_sphere,
        "tibia": lambda: _load("tibia_VHF_left_muscle-growth.stl"),
    }[name]()
    assert _digest(mesh_to_levelset(mesh, voxel)) == digest


def test_box_equal_to_the_mesh_box_is_the_whole_field():
    mesh = _holed_sphere()
    whole = mesh_to_levelset(mesh, 0.3)
    same = mesh_to_levelset(mesh, 0.3, box=(whole.offset, whole.shape))
    np.testing.assert_array_equal(same.values.view(np.uint32), whole.values.view(np.uint32))


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(0, 4, 4), (4, -1, 4), (3, 3, 0)])
def test_non_positive_box_shape(shape):
    with pytest.raises(ParameterError, match=r"box shape must be three positive sizes") as err:
        mesh_to_levelset(_sphere(1), 0.5, box=((0, 0, 0), shape), path="bone.stl")
    assert str(shape) in str(err.value) and "bone.stl" in str(err.value)


@pytest.mark.parametrize(
    ("box", "needle"),
    [
        (((0, 0), (4, 4, 4)), "box offset must be three integers"),
        (((0, 0, 0.5), (4, 4, 4)), "box offset must be three integers"),
        (((0, 0, 0), (4, 4, 4, 4)), "box shape must be three integers"),
        (((0, 0, 0), (4, 4, float("nan"))), "box shape must be three integers"),
        ((0, 0, 0), r"box must be \(offset, shape\)"),
        (((0, 0, 0), (4, 4, 4), (1, 1, 1)), r"box must be \(offset, shape\)"),
    ],
)
def test_malformed_box(box, needle):
    with pytest.raises(ParameterError, match=needle):
        mesh_to_levelset(_sphere(1), 0.5, box=box)


def test_box_is_keyword_only():
    with pytest.raises(TypeError):
        mesh_to_levelset(_sphere(1), 0.5, None, ((0, 0, 0), (2, 2, 2)))  # type: ignore[misc]


def _triangle_boxes_numpy(V, F, lo, shp, b, with_sign):
    """The triangles' boxes by plain NumPy (the kernel's reference)."""
    va, vb, vc = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    t_min = np.minimum(np.minimum(va, vb), vc)
    t_max = np.maximum(np.maximum(va, vb), vc)
    tri_lo = np.maximum(np.ceil(t_min - b) - lo, 0.0)
    tri_hi = np.minimum(np.floor(t_max + b) - lo, shp - 1.0)
    lo_i = np.clip(tri_lo[:, 0] - 1, 0, shp[0] - 1).astype(np.int64)
    hi_i = np.clip(tri_hi[:, 0] + 1, 0, shp[0] - 1).astype(np.int64)
    hit = np.all(tri_hi >= tri_lo, axis=1)
    if with_sign:
        meets = (np.floor(t_max) - lo >= 0) & (np.ceil(t_min) - lo <= shp - 1)
        hit |= meets.sum(axis=1) >= 2
    return tri_lo, tri_hi, lo_i, hi_i, hit


@pytest.mark.parametrize("with_sign", [True, False])
def test_triangle_boxes_of_the_whole_box_and_of_sub_boxes(with_sign):
    rng = np.random.default_rng(3)
    V = rng.uniform(-20.0, 120.0, size=(5000, 3))
    F = rng.integers(0, 5000, size=(40_000, 3))
    for lo, shp in (([0, 0, 0], [100, 100, 100]), ([30, 10, 50], [20, 7, 33])):
        lo, shp = np.asarray(lo, np.int64), np.asarray(shp, np.int64)
        got = m2v._triangle_boxes(V, F, lo, shp, 3.0, with_sign)
        ref = _triangle_boxes_numpy(V, F, lo, shp, 3.0, with_sign)
        assert all(np.array_equal(g, r) for g, r in zip(got, ref, strict=True))
        assert 0 < ref[4].sum() < len(F)
