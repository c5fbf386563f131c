"""The working folder: names resolved inside it, the entries listed, uploads written."""

import os

import pytest

from bonescaffold.app import workdir
from bonescaffold.app.workdir import inside, kind_of, list_inputs, save_upload
from bonescaffold.errors import InputError


@pytest.fixture
def root(tmp_path):
    r = tmp_path / "work"
    r.mkdir()
    return r


# inside --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["bone.stl", "cases/femur/bone.stl", "a b+c_d-1.toml", "out"])
def test_plain_names_are_accepted(root, name):
    assert inside(root, name) == (root / name).resolve()


@pytest.mark.parametrize(
    "name",
    [
        "/etc/passwd",
        "../outside.stl",
        "cases/../../outside.stl",
        "cases/..",
        ".hidden.stl",
        "cases/.git/config",
        "",
        "bone\0.stl",
        "bone;rm.stl",
        "~/bone.stl",
        "-rf",
    ],
)
def test_names_that_could_leave_are_refused(root, name):
    with pytest.raises(InputError) as exc:
        inside(root, name)
    assert "\n" not in str(exc.value)


def test_a_name_that_is_not_a_string_is_refused(root):
    with pytest.raises(InputError):
        inside(root, None)
    with pytest.raises(InputError):
        inside(root, root / "bone.stl")


def test_a_symlink_pointing_outside_is_refused(root, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.stl").write_bytes(b"x")
    (root / "link").symlink_to(outside, target_is_directory=True)
    (root / "file-link.stl").symlink_to(outside / "secret.stl")
    for name in ("link", "link/secret.stl", "link/new.toml", "file-link.stl"):
        with pytest.raises(InputError) as exc:
            inside(root, name)
        assert "outside" in str(exc.value)


def test_a_symlink_inside_the_folder_is_followed(root):
    (root / "cases").mkdir()
    (root / "cases" / "bone.stl").write_bytes(b"x")
    (root / "alias").symlink_to(root / "cases", target_is_directory=True)
    assert inside(root, "alias/bone.stl") == (root / "cases" / "bone.stl").resolve()


def test_the_root_may_itself_be_a_symlink(tmp_path, root):
    link = tmp_path / "root-link"
    link.symlink_to(root, target_is_directory=True)
    assert inside(link, "bone.stl") == root.resolve() / "bone.stl"


# list_inputs ---------------------------------------------------------------------------------
def make_tree(root):
    (root / "bone.stl").write_bytes(b"solid")
    (root / "Femur.OBJ").write_bytes(b"v 0 0 0")
    (root / "design.toml").write_text("voxel = 0.3\n")
    (root / "seg.nii.gz").write_bytes(b"\x1f\x8b")
    (root / "scan.nrrd").write_bytes(b"NRRD")
    (root / "notes.txt").write_text("not an input")
    (root / ".hidden.stl").write_bytes(b"x")
    (root / ".cache").mkdir()
    (root / ".cache" / "inside.stl").write_bytes(b"x")
    # a DICOM series: a .dcm file is enough, or the DICM magic at byte 128
    (root / "ct").mkdir()
    (root / "ct" / "IM0001.dcm").write_bytes(b"\0" * 132)
    (root / "ct2").mkdir()
    (root / "ct2" / "IM0001").write_bytes(b"\0" * 128 + b"DICM" + b"\0" * 16)
    # a run's output folder: left out whole
    (root / "run1").mkdir()
    (root / "run1" / "report.json").write_text("{}")
    (root / "run1" / "recipe.toml").write_text("voxel = 0.3\n")
    (root / "run1" / "solid_a.stl").write_bytes(b"x")
    # nested cases, two levels deep are listed, three are not
    (root / "cases" / "left" / "deeper").mkdir(parents=True)
    (root / "cases" / "tibia.ply").write_bytes(b"ply")
    (root / "cases" / "left" / "femur.3mf").write_bytes(b"PK")
    (root / "cases" / "left" / "deeper" / "far.stl").write_bytes(b"x")
    (root / "empty").mkdir()


def test_list_inputs(root):
    make_tree(root)
    assert list_inputs(root) == [
        ("Femur.OBJ", "mesh"),
        ("bone.stl", "mesh"),
        ("cases/left/femur.3mf", "mesh"),
        ("cases/tibia.ply", "mesh"),
        ("ct", "dicom"),
        ("ct2", "dicom"),
        ("design.toml", "recipe"),
        ("scan.nrrd", "volume"),
        ("seg.nii.gz", "volume"),
    ]


def test_list_inputs_depth(root):
    make_tree(root)
    names = [n for n, _ in list_inputs(root, max_depth=3)]
    assert "cases/left/deeper/far.stl" in names
    names = [n for n, _ in list_inputs(root, max_depth=0)]
    assert "cases/tibia.ply" not in names
    assert "bone.stl" in names


def test_list_inputs_leaves_out_symlinks(root, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.stl").write_bytes(b"x")
    (root / "link").symlink_to(outside, target_is_directory=True)
    (root / "bone-link.stl").symlink_to(outside / "secret.stl")
    assert list_inputs(root) == []


def test_list_inputs_of_an_empty_folder(root):
    assert list_inputs(root) == []


@pytest.mark.parametrize(
    ("name", "kind"),
    [
        ("a.stl", "mesh"),
        ("a.STL", "mesh"),
        ("a.3mf", "mesh"),
        ("a.toml", "recipe"),
        ("a.nii", "volume"),
        ("a.nhdr", "volume"),
        ("a.txt", None),
        ("a.gz", None),
    ],
)
def test_kind_of(root, name, kind):
    assert kind_of(root / name) == kind


# save_upload ---------------------------------------------------------------------------------
def test_an_upload_goes_into_uploads(root):
    path = save_upload(root, "bone.stl", b"solid bone")
    assert path == root.resolve() / "uploads" / "bone.stl"
    assert path.read_bytes() == b"solid bone"
    assert ("uploads/bone.stl", "mesh") in list_inputs(root)


def test_an_upload_never_overwrites(root):
    first = save_upload(root, "bone.stl", b"one")
    second = save_upload(root, "bone.stl", b"two")
    third = save_upload(root, "bone.stl", b"three")
    assert second.name == "bone-1.stl"
    assert third.name == "bone-2.stl"
    assert first.read_bytes() == b"one"
    assert second.read_bytes() == b"two"
    assert third.read_bytes() == b"three"
    seg = save_upload(root, "seg.nii.gz", b"a")
    seg2 = save_upload(root, "seg.nii.gz", b"b")
    assert (seg.name, seg2.name) == ("seg.nii.gz", "seg-1.nii.gz")


def test_an_upload_keeps_only_the_file_name(root):
    path = save_upload(root, "../../elsewhere/bone.stl", b"x")
    assert path == root.resolve() / "uploads" / "bone.stl"
    assert not (root.parent / "elsewhere").exists()


@pytest.mark.parametrize("name", ["tool.exe", "notes.txt", "archive.gz", "noext"])
def test_an_upload_of_an_unknown_kind_is_refused(root, name):
    with pytest.raises(InputError) as exc:
        save_upload(root, name, b"x")
    assert "\n" not in str(exc.value)
    assert not (root / "uploads").exists()


def test_a_hidden_upload_name_is_refused(root):
    with pytest.raises(InputError):
        save_upload(root, ".bone.stl", b"x")
    assert not (root / "uploads" / ".bone.stl").exists()


def test_an_upload_over_the_limit_is_refused(root, monkeypatch):
    monkeypatch.setattr(workdir, "UPLOAD_LIMIT_MB", 1)
    limit = 2**20
    with pytest.raises(InputError) as exc:
        save_upload(root, "big.stl", b"\0" * (limit + 1))
    assert "1 MiB" in str(exc.value)
    assert not (root / "uploads" / "big.stl").exists()
    path = save_upload(root, "big.stl", b"\0" * limit)
    assert os.path.getsize(path) == limit


def test_an_upload_into_a_symlinked_uploads_folder_is_refused(root, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (root / "uploads").symlink_to(outside, target_is_directory=True)
    with pytest.raises(InputError):
        save_upload(root, "bone.stl", b"x")
    assert list(outside.iterdir()) == []
