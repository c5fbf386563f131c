"""Mesh file input/output: real bone files, round trips, odd and broken files."""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest

from bonescaffold.errors import BonescaffoldError, InputError, ParameterError
from bonescaffold.mesh.core import Mesh
from bonescaffold.mesh.exchange import stl as xstl
from bonescaffold.mesh.exchange import threemf as x3mf
from bonescaffold.mesh.io import SUPPORTED_READ, read_mesh, write_3mf, write_mesh, write_stl

DATA = Path(__file__).resolve().parents[1] / "data"
FEMUR_PLY = DATA / "femur_shapeworks_m03_L_proximal.ply"
TIBIA_STL = DATA / "tibia_VHF_left_muscle-growth.stl"
SACRUM_STL = DATA / "sacrum_VHM_left_muscle-growth.stl"


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------


def octahedron(scale: float = 10.0) -> Mesh:
    """Closed, outward-oriented, float64 coordinates that are not float32-exact (mm)."""
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
    v = v * scale + np.array([0.1, 1 / 3, -2 / 7])
    f = np.array(
        [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
    )
    return Mesh(v, f)


def assert_input_error(path: Path, match: str, **kw) -> str:
    """read_mesh fails with a one-line InputError that starts with the file name."""
    with pytest.raises(InputError, match=match) as info:
        read_mesh(path, **kw)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(str(path))
    return text


def ascii_stl(triangles: np.ndarray, name: str = "part") -> str:
    lines = [f"solid {name}"]
    for t in triangles:
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {x!r} {y!r} {z!r}" for x, y, z in np.asarray(t).tolist()]
        lines += ["    endloop", "  endfacet"]
    lines.append(f"endsolid {name}")
    return "\n".join(lines) + "\n"


def binary_ply(
    vertices: np.ndarray, polygons: list[list[int]], order: str = "<", extra: bool = True
) -> bytes:
    """A binary PLY like the ShapeWorks femur: a per-face int property and extra elements
    whose lists vary in length (exercises the row-by-row path)."""
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[order]
    head = [
        "ply",
        f"format {fmt} 1.0",
        "comment made by the bonescaffold tests",
        f"element vertex {len(vertices)}",
        "property float32 x",
        "property float32 y",
        "property float32 z",
        f"element face {len(polygons)}",
        "property list uint8 int32 vertex_indices",
        "property int32 patch",
    ]
    params = [b"Id\0", b"material\0"]
    if extra:
        head += [f"element parameter {len(params)}", "property list uint8 int8 name"]
    head.append("end_header")
    out = bytearray(("\n".join(head) + "\n").encode())
    out += np.asarray(vertices, dtype=order + "f4").tobytes()
    for p in polygons:
        out += struct.pack(f"{order}B{len(p)}ii", len(p), *p, 7)
    if extra:
        for s in params:
            out += struct.pack(f"{order}B{len(s)}s", len(s), s)
    return bytes(out)


def model_3mf(body: str, unit: str = "millimeter") -> bytes:
    """A 3MF model XML with ``body`` inside <model>."""
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<model unit="{unit}" xmlns="{x3mf._NS_CORE}">{body}</model>'
    ).encode()


def write_zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def cube_object(object_id: int, object_type: str = "model") -> str:
    """A unit cube 0..10 mm as a 3MF <object>, outward oriented."""
    v = [(x, y, z) for x in (0, 10) for y in (0, 10) for z in (0, 10)]
    f = [
        (0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
        (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3),
    ]  # fmt: skip
    verts = "".join(f'<vertex x="{x}" y="{y}" z="{z}"/>' for x, y, z in v)
    tris = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>' for a, b, c in f)
    return (
        f'<object id="{object_id}" type="{object_type}"><mesh><vertices>{verts}</vertices>'
        f"<triangles>{tris}</triangles></mesh></object>"
    )


# ---------------------------------------------------------------------------------------
# real bone files
# ---------------------------------------------------------------------------------------


def test_supported_suffixes():
    assert SUPPORTED_READ == (".stl", ".obj", ".ply", ".3mf")


@pytest.mark.parametrize(
    ("path", "n_faces", "n_vertices", "genus"),
    [(TIBIA_STL, 59_456, 29_730, 0), (SACRUM_STL, 73_664, 36_796, 19)],
)
def test_real_stl_is_welded_exactly(path, n_faces, n_vertices, genus):
    m = read_mesh(path)
    assert m.n_faces == n_faces
    # Welding exactly-equal corners closes the soup: Euler V - E + F = 2 - 2g, E = 3F/2.
    assert m.n_vertices == n_vertices
    assert m.n_vertices - m.n_faces // 2 == 2 - 2 * genus
    assert m.volume > 0  # orientation as stored (outward)
    trimesh = pytest.importorskip("trimesh")
    ref = trimesh.load(path, process=False, force="mesh")
    np.testing.assert_array_equal(m.triangles, ref.vertices[ref.faces])


def test_femur_ply_with_extra_elements():
    m = read_mesh(FEMUR_PLY)
    assert (m.n_vertices, m.n_faces) == (15_002, 30_000)
    # "property float32 x": the text is read as the float32 it declares
    first = np.array([95.3253, -172.501, -737.264], dtype=np.float32)
    np.testing.assert_array_equal(m.vertices[0], first)
    np.testing.assert_array_equal(m.faces[0], [0, 438, 1])
    np.testing.assert_array_equal(m.faces[-1], [14937, 14967, 14968])
    assert m.n_vertices - m.n_faces // 2 == 2  # one closed genus-0 shell
    assert m.name == "femur_shapeworks_m03_L_proximal"
    trimesh = pytest.importorskip("trimesh")
    ref = trimesh.load(FEMUR_PLY, process=False, force="mesh")
    np.testing.assert_array_equal(m.vertices, ref.vertices)
    np.testing.assert_array_equal(m.faces, ref.faces)


def test_binary_ply_matches_ascii(tmp_path):
    ascii_mesh = read_mesh(FEMUR_PLY)
    polys = ascii_mesh.faces.tolist()
    for order in "<>":
        p = tmp_path / f"femur_{'le' if order == '<' else 'be'}.ply"
        p.write_bytes(binary_ply(ascii_mesh.vertices, polys, order))
        m = read_mesh(p)
        np.testing.assert_array_equal(m.faces, ascii_mesh.faces)
        np.testing.assert_array_equal(m.vertices, ascii_mesh.vertices.astype(np.float32))


def test_ply_polygons_are_fan_triangulated_in_order(tmp_path):
    v = [[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [5, 5, 10]]
    polys = [[0, 3, 2, 1], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]  # quad first
    p = tmp_path / "pyramid.ply"
    p.write_bytes(binary_ply(v, polys, ">", extra=False))
    m = read_mesh(p)
    np.testing.assert_array_equal(
        m.faces, [[0, 3, 2], [0, 2, 1], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
    )
    assert m.volume == pytest.approx(10 * 10 * 10 / 3)
    # the same as ASCII, with Windows line ends
    text = "\r\n".join(
        ["ply", "format ascii 1.0", "element vertex 5", "property float x", "property float y",
         "property float z", "element face 5", "property list uchar int vertex_index",
         "end_header"]
        + [" ".join(map(str, r)) for r in v]
        + [" ".join(map(str, [len(q), *q])) for q in polys]
    ) + "\r\n"  # fmt: skip
    p2 = tmp_path / "pyramid_ascii.ply"
    p2.write_text(text, newline="")
    np.testing.assert_array_equal(read_mesh(p2).faces, m.faces)


# ---------------------------------------------------------------------------------------
# STL
# ---------------------------------------------------------------------------------------


def test_stl_round_trip(tmp_path):
    ref = read_mesh(TIBIA_STL)  # float32-exact, vertices in first-appearance order
    out = tmp_path / "tibia.stl"
    write_stl(ref, out)
    back = read_mesh(out)
    np.testing.assert_array_equal(back.faces, ref.faces)
    np.testing.assert_array_equal(back.vertices, ref.vertices)


def test_stl_round_trip_float64(tmp_path):
    m = octahedron()
    write_stl(m, tmp_path / "o.stl")
    back = read_mesh(tmp_path / "o.stl")
    assert (back.n_vertices, back.n_faces) == (6, 8)
    # STL vertices are renumbered by first appearance; the triangles are the same
    np.testing.assert_allclose(back.triangles, m.triangles, rtol=2**-24, atol=0)
    np.testing.assert_array_equal(back.triangles, m.triangles.astype(np.float32))
    assert back.vertices.dtype == np.float64


def test_stl_binary_layout_and_normals(tmp_path):
    v = np.array([[0, 0, 0], [3, 0, 0], [0, 4, 0], [6, 0, 0]], dtype=float)
    m = Mesh(v, [[0, 1, 2], [0, 1, 3]])  # second one is degenerate (collinear)
    p = tmp_path / "t.stl"
    write_stl(m, p)
    data = p.read_bytes()
    assert len(data) == 84 + 2 * 50
    assert data[:80] == b"bonescaffold binary STL, units: mm".ljust(80, b" ")
    assert struct.unpack("<I", data[80:84]) == (2,)
    rec = np.frombuffer(data, xstl._STL_RECORD, offset=84)
    np.testing.assert_array_equal(rec["normal"], [[0, 0, 1], [0, 0, 0]])
    np.testing.assert_array_equal(rec["attr"], [0, 0])
    np.testing.assert_array_equal(rec["corners"][1], v[[0, 1, 3]])


def test_ascii_stl(tmp_path):
    m = octahedron()
    tri = m.triangles
    # a duplicate facet and a degenerate one must be kept: the checker sees the file as is
    tri = np.concatenate([tri, tri[:1], [[tri[0, 0], tri[0, 0], tri[0, 1]]]])
    text = ascii_stl(tri[:5], "first") + ascii_stl(tri[5:], "second").upper()
    p = tmp_path / "ascii.stl"
    p.write_text(text)
    back = read_mesh(p)
    assert back.n_faces == 10
    assert back.n_vertices == 6  # welded across both solids
    np.testing.assert_array_equal(back.triangles, tri)  # float64, repr-exact text
    np.testing.assert_array_equal(back.faces[8], back.faces[0])  # duplicate kept
    assert back.faces[9][0] == back.faces[9][1]  # degenerate kept


def test_binary_stl_whose_header_starts_with_solid(tmp_path):
    p = tmp_path / "solidworks.stl"
    write_stl(octahedron(), p)
    data = bytearray(p.read_bytes())
    data[:80] = b"solid made by a CAD program".ljust(80, b" ")
    p.write_bytes(bytes(data))
    assert read_mesh(p).n_faces == 8


def test_stl_soups_are_not_merged_by_tolerance(tmp_path):
    t = np.array([[[0, 0, 0], [10, 0, 0], [0, 10, 0]], [[0, 0, 1e-9], [0, 10, 0], [10, 0, 0]]])
    p = tmp_path / "near.stl"
    p.write_text(ascii_stl(t))
    m = read_mesh(p)
    assert m.n_vertices == 4  # (0, 0, 0) and (0, 0, 1e-9) stay apart
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [3, 2, 1]])
    shared = read_mesh(DATA / "trimesh_shared.STL")
    assert (shared.n_vertices, shared.n_faces) == (14, 24)  # two cubes sharing an edge


def test_negative_zero_welds_with_zero(tmp_path):
    t = np.array([[[0.0, 0, 0], [10, 0, 0], [0, 10, 0]], [[-0.0, 0, 0], [0, 0, 10], [10, 0, 0]]])
    p = tmp_path / "zero.stl"
    p.write_text(ascii_stl(t))
    m = read_mesh(p)
    assert m.n_vertices == 4
    assert not np.signbit(m.vertices).any()


# ---------------------------------------------------------------------------------------
# OBJ
# ---------------------------------------------------------------------------------------


def test_obj_real_file_with_polygons_and_continuations():
    m = read_mesh(DATA / "trimesh_wallhole.obj")
    assert (m.n_vertices, m.n_faces) == (92, 66)
    trimesh = pytest.importorskip("trimesh")
    ref = trimesh.load(DATA / "trimesh_wallhole.obj", process=False, force="mesh")
    np.testing.assert_array_equal(m.triangles, ref.vertices[ref.faces])


def test_obj_keeps_seams_connected(tmp_path):
    text = """# quad split by a UV seam and two materials
mtllib missing.mtl
o plate
v 0 0 0
v 10 0 0
v 0 10 0
vt 0 0
vt 1 0
vt 0 1
vt 0.5 0.5
vn 0 0 1
usemtl A
f 1/1/1 2/2/1 3/3/1
usemtl B
v 10 10 0 1.0
f -3/4/1 -1/2/1 -2/3/1
g rest
f 1 2 \\
  4 3
l 1 2
"""
    p = tmp_path / "seam.obj"
    p.write_text(text)
    m = read_mesh(p)
    assert m.n_vertices == 4  # no vertex split at the seam or the material boundary
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [1, 3, 2], [0, 1, 3], [0, 3, 2]])


# ---------------------------------------------------------------------------------------
# 3MF
# ---------------------------------------------------------------------------------------


def test_3mf_round_trip_exact(tmp_path):
    m = octahedron()
    out = tmp_path / "o.3mf"
    write_3mf(m, out)
    back = read_mesh(out)
    np.testing.assert_array_equal(back.vertices, m.vertices)  # repr-exact
    np.testing.assert_array_equal(back.faces, m.faces)
    femur = read_mesh(FEMUR_PLY)
    write_mesh(femur, tmp_path / "femur.3mf")
    back = read_mesh(tmp_path / "femur.3mf")
    np.testing.assert_array_equal(back.vertices, femur.vertices)
    np.testing.assert_array_equal(back.faces, femur.faces)


def test_3mf_package_layout(tmp_path):
    out = tmp_path / "o.3mf"
    write_3mf(octahedron(), out)
    with zipfile.ZipFile(out) as zf:
        infos = zf.infolist()
        assert [i.filename for i in infos] == [
            "[Content_Types].xml",
            "_rels/.rels",
            "3D/3dmodel.model",
        ]
        assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in infos)
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in infos)
        model = zf.read("3D/3dmodel.model").decode()
    assert 'unit="millimeter"' in model
    assert f'xmlns="{x3mf._NS_CORE}"' in model
    assert '<vertex x="10.1" y="0.3333333333333333" z="-0.2857142857142857"/>' in model


def test_3mf_components_transforms_and_units(tmp_path):
    body = (
        "<resources>" + cube_object(1) + cube_object(2, "support") + '<object id="3"><components>'
        '<component objectid="1" transform="1 0 0 0 1 0 0 0 1 100 0 0"/>'
        "</components></object>" + "</resources><build>"
        '<item objectid="1"/>'
        '<item objectid="2" transform="1 0 0 0 1 0 0 0 1 0 50 0"/>'
        '<item objectid="3" transform="-1 0 0 0 1 0 0 0 1 0 0 0"/>'  # mirrored
        "</build>"
    )
    p = write_zip(tmp_path / "parts.3mf", {"3D/3dmodel.model": model_3mf(body, "centimeter")})
    m = read_mesh(p)
    assert m.n_faces == 24  # the support object is skipped
    lo, hi = m.bounds
    np.testing.assert_allclose(lo, [-1100, 0, 0])  # centimetres -> mm
    np.testing.assert_allclose(hi, [100, 100, 100])
    # the mirrored copy keeps an outward orientation: both cubes count positive
    assert m.volume == pytest.approx(2 * 100.0**3)
    # --units overrides the declared unit (a mislabelled file)
    assert read_mesh(p, units="in").bounds[1][0] == pytest.approx(10 * 25.4)


def test_3mf_model_named_by_relationships(tmp_path):
    rels = (
        f'<Relationships xmlns="{x3mf._NS_RELS}"><Relationship Target="/3D/Bone.model" '
        f'Id="r" Type="{x3mf._REL_MODEL}"/></Relationships>'
    ).encode()
    body = "<resources>" + cube_object(5) + '</resources><build><item objectid="5"/></build>'
    p = write_zip(tmp_path / "rel.3mf", {"_rels/.rels": rels, "3D/Bone.model": model_3mf(body)})
    assert read_mesh(p).n_faces == 12


def test_3mf_writer_rejects_invalid_meshes(tmp_path):
    with pytest.raises(ValueError, match="distinct"):
        write_3mf(Mesh(np.eye(3) * 10, [[0, 1, 1]]), tmp_path / "d.3mf")
    with pytest.raises(ValueError, match="at least one triangle"):
        write_3mf(Mesh(np.eye(3), np.zeros((0, 3))), tmp_path / "e.3mf")
    with pytest.raises(ValueError, match="NaN"):
        write_stl(Mesh([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]), tmp_path / "n.stl")
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------
# writing: determinism, atomicity, protection
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".stl", ".3mf"])
def test_writes_are_deterministic(tmp_path, suffix):
    m = read_mesh(SACRUM_STL)
    a, b = tmp_path / f"a{suffix}", tmp_path / f"b{suffix}"
    write_mesh(m, a)
    write_mesh(Mesh(m.vertices.copy(), m.faces.copy(), name="other"), b)
    assert a.read_bytes() == b.read_bytes()


def test_write_mesh_unknown_suffix(tmp_path):
    with pytest.raises(ParameterError, match=r"\.stl, \.3mf"):
        write_mesh(octahedron(), tmp_path / "o.ply")


def test_failed_stl_write_leaves_nothing(tmp_path, monkeypatch):
    calls = []

    def explode(vertices, faces):
        calls.append(len(faces))
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(xstl, "_stl_records", explode)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_stl(octahedron(), tmp_path / "o.stl")
    assert calls == [8]  # it failed after the header was written
    assert list(tmp_path.iterdir()) == []


def test_failed_3mf_write_keeps_the_old_file(tmp_path, monkeypatch):
    out = tmp_path / "o.3mf"
    out.write_bytes(b"previous")
    real = x3mf._model_blocks

    def explode(mesh):
        gen = real(mesh)
        yield next(gen)
        yield next(gen)
        raise RuntimeError("formatting failed")

    monkeypatch.setattr(x3mf, "_model_blocks", explode)
    with pytest.raises(RuntimeError, match="formatting failed"):
        write_3mf(octahedron(), out)
    assert [p.name for p in tmp_path.iterdir()] == ["o.3mf"]
    assert out.read_bytes() == b"previous"


def test_protect_refuses_to_overwrite_input(tmp_path):
    src = tmp_path / "bone.stl"
    src.write_bytes(TIBIA_STL.read_bytes())
    m = read_mesh(src)
    for writer in (write_stl, write_mesh):
        with pytest.raises(BonescaffoldError, match="refusing to overwrite"):
            writer(m, src, protect=(src,))
    assert src.read_bytes() == TIBIA_STL.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bone.stl"]


# ---------------------------------------------------------------------------------------
# units
# ---------------------------------------------------------------------------------------


def test_metres_detected_and_scaled(tmp_path):
    femur = read_mesh(FEMUR_PLY)
    p = tmp_path / "femur_m.3mf"  # 3MF declares mm here, so the numbers alone decide
    write_3mf(Mesh(femur.vertices / 1000.0, femur.faces), p)
    text = assert_input_error(p, "looks like metres")
    assert "--units m" in text
    scaled = read_mesh(p, units="m")
    np.testing.assert_allclose(scaled.vertices, femur.vertices, rtol=1e-12)
    stl = tmp_path / "femur_m.stl"
    write_stl(Mesh(femur.vertices / 1000.0, femur.faces), stl)
    assert_input_error(stl, "under 1 mm")
    np.testing.assert_allclose(read_mesh(stl, units="m").extent, femur.extent, rtol=1e-6)


def test_other_units(tmp_path):
    p = tmp_path / "o.stl"
    write_stl(octahedron(1.0), p)  # extent 2
    base = read_mesh(p).vertices
    np.testing.assert_allclose(read_mesh(p, units="cm").vertices, base * 10)
    np.testing.assert_allclose(read_mesh(p, units="in").vertices, base * 25.4)
    with pytest.raises(ParameterError, match="km"):
        read_mesh(p, units="km")


def test_small_test_meshes_need_explicit_units():
    # trimesh's soup is 0.997 units across: under 1 mm it can only be read with units
    soup = DATA / "trimesh_soup.stl"
    assert_input_error(soup, "looks like metres")
    m = read_mesh(soup, units="m")
    assert (m.n_vertices, m.n_faces) == (300, 100)


# ---------------------------------------------------------------------------------------
# bad input: one line, names the file
# ---------------------------------------------------------------------------------------


def test_missing_directory_and_suffix(tmp_path):
    assert_input_error(tmp_path / "nope.stl", "file not found")
    d = tmp_path / "folder.stl"
    d.mkdir()
    assert_input_error(d, "directory")
    odd = tmp_path / "bone.xyz"
    odd.write_text("1 2 3\n")
    text = assert_input_error(odd, "unsupported mesh format")
    assert all(s in text for s in SUPPORTED_READ)


@pytest.mark.parametrize("suffix", SUPPORTED_READ)
def test_empty_file(tmp_path, suffix):
    p = tmp_path / f"empty{suffix}"
    p.write_bytes(b"")
    assert_input_error(p, "empty")


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("solid.stl", "solid x\nendsolid x\n", "no triangles"),
        ("points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangles"),
        ("points.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
         "property float y\nproperty float z\nend_header\n1 2 3\n", "no triangles"),
    ],
)  # fmt: skip
def test_no_faces(tmp_path, name, content, match):
    p = tmp_path / name
    p.write_text(content)
    assert_input_error(p, match)


def test_corrupt_files(tmp_path):
    rng = np.random.default_rng(1)
    junk = rng.integers(0, 256, 1000, dtype=np.uint8).tobytes()
    for suffix, match in [
        (".stl", "not an STL"),
        (".ply", "not a valid PLY"),
        (".3mf", "not a zip archive"),
        (".obj", "not a valid OBJ"),
    ]:
        p = tmp_path / f"junk{suffix}"
        p.write_bytes(junk)
        assert_input_error(p, match)
    tiny = tmp_path / "tiny.stl"
    tiny.write_bytes(b"\0" * 10)
    assert_input_error(tiny, "shorter than a binary header")


def test_corrupt_ascii_files(tmp_path):
    tri = octahedron().triangles
    bad_number = tmp_path / "badnum.stl"
    bad_number.write_text(ascii_stl(tri).replace("vertex 10.1", "vertex ten", 1))
    assert_input_error(bad_number, "not a number")
    four = tmp_path / "four.stl"
    four.write_text(ascii_stl(tri).replace("endloop", "vertex 0 0 0\n endloop", 1))
    assert_input_error(four, "exactly 3 vertices")
    cut = tmp_path / "cut.stl"
    cut.write_text(ascii_stl(tri)[:-200])
    assert_input_error(cut, "truncated ASCII STL")
    obj = tmp_path / "bad.obj"
    obj.write_text("v 0 0 0\nv 1 0\nf 1 2 3\n")
    assert_input_error(obj, "line 2: a vertex needs 3 coordinates")
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n")
    assert_input_error(obj, "line 4: a face index is not an integer")
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    assert_input_error(obj, "start at 1")
    obj.write_text("v 0 0 0\nv 10 0 0\nv 0 10 0\nf 1 2\n")
    assert_input_error(obj, "fewer than 3 vertices")


def test_truncated_binary_stl(tmp_path):
    p = tmp_path / "cut.stl"
    p.write_bytes(TIBIA_STL.read_bytes()[:-1000])
    text = assert_input_error(p, "truncated binary STL")
    assert "59456 triangles" in text
    longer = tmp_path / "long.stl"
    longer.write_bytes(TIBIA_STL.read_bytes() + b"\0" * 7)
    assert_input_error(longer, "not a valid binary or ASCII STL")


def test_truncated_ply(tmp_path):
    text = FEMUR_PLY.read_bytes()
    cut = tmp_path / "cut.ply"
    cut.write_bytes(text[: len(text) // 2])
    assert_input_error(cut, "truncated PLY")
    m = read_mesh(FEMUR_PLY)
    data = binary_ply(m.vertices, m.faces.tolist())
    for n in (len(data) // 2, len(data) - 3):  # inside the faces / the extra element
        cut.write_bytes(data[:n])
        assert_input_error(cut, "truncated PLY")
    cut.write_bytes(data + b"\x01\x02")
    assert_input_error(cut, "after the last element")
    cut.write_bytes(text.replace(b"format ascii 1.0", b"format ascii 2.0"))
    assert_input_error(cut, "header line 2")


def test_corrupt_3mf(tmp_path):
    p = tmp_path / "bad.3mf"
    write_zip(p, {"readme.txt": b"hello"})
    assert_input_error(p, "no model part")
    write_zip(p, {"3D/3dmodel.model": b"<model><resources>"})
    assert_input_error(p, "malformed")
    write_zip(p, {"3D/3dmodel.model": b"<model/>"})
    assert_input_error(p, "no 3MF core <model>")
    body = '<resources><object id="1"><mesh><vertices><vertex x="1" y="2"/></vertices>'
    body += '</mesh></object></resources><build><item objectid="1"/></build>'
    write_zip(p, {"3D/3dmodel.model": model_3mf(body)})
    assert_input_error(p, "missing coordinate")
    body = "<resources>" + cube_object(1) + '</resources><build><item objectid="9"/></build>'
    write_zip(p, {"3D/3dmodel.model": model_3mf(body)})
    assert_input_error(p, "no object with id 9")
    body = "<resources>" + cube_object(1) + "</resources><build/>"
    write_zip(p, {"3D/3dmodel.model": model_3mf(body)})
    assert_input_error(p, "no triangles")


def test_nan_and_inf_coordinates(tmp_path):
    p = tmp_path / "nan.obj"
    p.write_text("v nan 0 0\nv 1 inf 0\nv 0 1 0\nv 0 0 -inf\nf 1 2 3\nf 1 3 4\n")
    assert_input_error(p, "^.*: 3 vertices have NaN or infinite coordinates$")
    stl = tmp_path / "nan.stl"
    write_stl(octahedron(), stl)
    data = bytearray(stl.read_bytes())
    data[84 + 12 : 84 + 16] = struct.pack("<f", float("nan"))  # first corner's x
    stl.write_bytes(bytes(data))
    assert_input_error(stl, "1 vertex has NaN")


def test_face_indices_out_of_range(tmp_path):
    obj = tmp_path / "range.obj"
    obj.write_text("v 0 0 0\nv 10 0 0\nv 0 10 0\nf 1 2 3\nf 1 2 99\nf -7 1 2\n")
    text = assert_input_error(obj, "2 faces use vertex indices outside 0..2")
    assert "face 1 uses 98" in text
    m = read_mesh(FEMUR_PLY)
    faces = m.faces.tolist()
    faces[5][1] = 15_002
    ply = tmp_path / "range.ply"
    ply.write_bytes(binary_ply(m.vertices, faces))
    assert_input_error(ply, "outside 0..15001")
    body = cube_object(1).replace('v3="3"', 'v3="30"', 1)
    body = "<resources>" + body + '</resources><build><item objectid="1"/></build>'
    tmf = write_zip(tmp_path / "range.3mf", {"3D/3dmodel.model": model_3mf(body)})
    assert_input_error(tmf, "object 1: 1 triangle uses vertex indices outside 0..7")


def test_unreadable_file(tmp_path, monkeypatch):
    p = tmp_path / "locked.stl"
    write_stl(octahedron(), p)

    def denied(self):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "read_bytes", denied)  # chmod 0 does not stop root
    assert_input_error(p, "cannot read the file: Permission denied")


def test_damaged_files_only_ever_raise_input_error(tmp_path):
    """Truncations, byte flips, insertions and deletions: a mesh or an InputError."""
    m = octahedron()
    write_stl(m, tmp_path / "seed.stl")
    write_3mf(m, tmp_path / "seed.3mf")
    obj = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in m.vertices.tolist())
    obj += "".join(f"f {a}/1 {b}/1 {c}/1\n" for a, b, c in (m.faces + 1).tolist())
    seeds = {
        ".stl": (tmp_path / "seed.stl").read_bytes(),
        ".3mf": (tmp_path / "seed.3mf").read_bytes(),
        ".ply": binary_ply(m.vertices, [[0, 2, 4, 1], *m.faces.tolist()], ">"),
        ".obj": obj.encode(),
    }
    seeds[".STL"] = ascii_stl(m.triangles).encode()
    rng = np.random.default_rng(7)
    for suffix, data in seeds.items():
        for trial in range(60):
            b = bytearray(data)
            i = int(rng.integers(0, len(b)))
            if trial % 4 == 0:
                del b[i:]
            elif trial % 4 == 1:
                b[i] = int(rng.integers(0, 256))
            elif trial % 4 == 2:
                b[i:i] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
            else:
                del b[i : i + 8]
            p = tmp_path / f"damaged{suffix}"
            p.write_bytes(bytes(b))
            try:
                read_mesh(p)
            except InputError as err:
                assert "\n" not in str(err) and str(err).startswith(str(p))


def _stl_records_reference(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """Binary STL records by plain NumPy: float32 corners, the float64 normal of the rounded
    corners (``numpy.cross`` and ``numpy.linalg.norm``), zero where degenerate."""
    corners = vertices[faces].astype(np.float32)
    c = corners.astype(np.float64)
    n = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    np.divide(n, length, out=n, where=length > 0)
    n[length[:, 0] == 0] = 0.0
    rec = np.zeros(len(faces), dtype=xstl._STL_RECORD)
    rec["normal"] = n
    rec["corners"] = corners
    return rec.tobytes()


@pytest.mark.parametrize("scale", [1e-4, 1.0, 1e3])
def test_stl_records_are_numpys_bit_for_bit(scale):
    """The parallel record writer gives exactly the bytes of the NumPy formulation, over
    random triangles of every size and orientation, degenerate ones included."""
    rng = np.random.default_rng(7)
    v = rng.normal(size=(500, 3)) * scale * rng.choice([1e-3, 1.0, 1e2], size=(500, 1))
    f = rng.integers(0, 500, size=(20_000, 3))
    f[:50, 1] = f[:50, 0]  # repeated corner: zero normal
    v[1] = v[0] * (1 + 1e-12)  # equal after float32 rounding
    f[50:60] = [0, 1, 2]
    got = xstl._stl_records(v, f).tobytes()
    assert got == _stl_records_reference(v, f)
    normals = np.frombuffer(got, dtype=xstl._STL_RECORD)["normal"]
    assert np.all(normals[:60] == 0) and (np.abs(normals[60:]).sum(axis=1) > 0).mean() > 0.99
