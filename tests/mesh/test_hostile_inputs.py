"""Hostile mesh files through the CLI: one line on stderr, exit 2, no traceback, nothing written.

Every bad file is built in tmp_path (most from the real tibia STL in tests/data) and given to
``bonescaffold check`` and ``bonescaffold remesh`` in-process. Memory-hungry attacks (a binary
STL whose header claims billions of triangles, zip bombs, entity expansion, nested 3MF
components) are also measured with tracemalloc: refusing them must not allocate what they ask.
"""

from __future__ import annotations

import io
import struct
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from bonescaffold.cli import main
from bonescaffold.errors import InputError
from bonescaffold.mesh.core import Mesh
from bonescaffold.mesh.exchange import stl as xstl
from bonescaffold.mesh.exchange import threemf as x3mf
from bonescaffold.mesh.io import write_3mf, write_stl

DATA = Path(__file__).resolve().parents[1] / "data"
TIBIA_STL = DATA / "tibia_VHF_left_muscle-growth.stl"
NS = x3mf._NS_CORE

# numpy or expat warnings printed on the way to the error would be more stderr lines
pytestmark = pytest.mark.filterwarnings("error")


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def tetra() -> Mesh:
    """A closed, outward-oriented tetrahedron 0..10 mm."""
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], dtype=float)
    return Mesh(v, np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]))


TETRA_OBJECT = (
    '<object id="1" type="model"><mesh><vertices>'
    '<vertex x="0" y="0" z="0"/><vertex x="10" y="0" z="0"/>'
    '<vertex x="0" y="10" z="0"/><vertex x="0" y="0" z="10"/></vertices><triangles>'
    '<triangle v1="0" v2="2" v3="1"/><triangle v1="0" v2="1" v3="3"/>'
    '<triangle v1="1" v2="2" v3="3"/><triangle v1="0" v2="3" v3="2"/></triangles></mesh></object>'
)


def model_xml(
    resources: str = TETRA_OBJECT, build: str = '<item objectid="1"/>', head: str = ""
) -> str:
    return (
        f'<?xml version="1.0" encoding="UTF-8"?>{head}<model unit="millimeter" xmlns="{NS}">'
        f"<resources>{resources}</resources><build>{build}</build></model>"
    )


def write_zip(path: Path, members: dict[str, bytes | str]) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def declare_size(path: Path, member: str, size: int) -> None:
    """Overwrite the uncompressed size that the zip's headers declare for ``member``."""
    data = bytearray(path.read_bytes())
    name = member.encode()
    # (signature, offset of the uncompressed size, of the name length, of the name)
    for sig, size_at, len_at, name_at in ((b"PK\x03\x04", 22, 26, 30), (b"PK\x01\x02", 24, 28, 46)):
        i = data.find(sig)
        while i >= 0:
            (n,) = struct.unpack_from("<H", data, i + len_at)
            if bytes(data[i + name_at : i + name_at + n]) == name:
                struct.pack_into("<I", data, i + size_at, size)
            i = data.find(sig, i + 4)
    path.write_bytes(bytes(data))


def refused(argv: list[str], capsys) -> str:
    """Run the CLI in-process; it must exit 2 with exactly one ``bonescaffold: error:`` line."""
    rc = main(argv)
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert rc == 2, captured.err
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("bonescaffold: error: ")
    assert "Traceback" not in captured.err
    return lines[0]


def assert_refused_everywhere(path: Path, words: str, capsys, tmp_path: Path) -> str:
    """``check`` and ``remesh`` both refuse ``path`` naming it and ``words``; no file appears."""
    before = sorted(tmp_path.rglob("*"))
    line = refused(["check", str(path)], capsys)
    assert str(path) in line and words in line, line
    out = tmp_path / "out" / "remeshed.stl"
    line2 = refused(["-q", "remesh", str(path), str(out), "--voxel", "1.0"], capsys)
    assert words in line2, line2
    assert not out.exists() and not out.parent.exists()
    assert sorted(tmp_path.rglob("*")) == before
    return line


def peak_bytes(fn: Callable[[], object]) -> int:
    """Peak traced allocation (bytes) while ``fn`` runs (numpy reports its buffers too)."""
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.fixture(scope="module", autouse=True)
def _warm(tmp_path_factory):
    """Import what the CLI imports lazily, so that the memory peaks measure only the read."""
    p = tmp_path_factory.mktemp("warm") / "tetra.stl"
    write_stl(tetra(), p)
    assert main(["check", str(p)]) == 0


# ---------------------------------------------------------------------------------------------
# STL
# ---------------------------------------------------------------------------------------------
def _truncated_binary_stl(tmp: Path) -> Path:
    p = tmp / "cut.stl"
    p.write_bytes(TIBIA_STL.read_bytes()[: 84 + 50 * 1000 + 17])
    return p


def _garbage_stl(tmp: Path) -> Path:
    p = tmp / "garbage.stl"
    p.write_bytes(np.random.default_rng(0).bytes(4000))
    return p


def _tiny_garbage_stl(tmp: Path) -> Path:
    p = tmp / "png_named.stl"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR")
    return p


def _ascii_stl(tmp: Path) -> str:
    tri = TIBIA_STL.read_bytes()[84 : 84 + 50 * 20]
    rec = np.frombuffer(tri, dtype=xstl._STL_RECORD)
    lines = ["solid tibia"]
    for c in rec["corners"].astype(np.float64):
        lines += ["facet normal 0 0 0", "outer loop"]
        lines += [f"vertex {x!r} {y!r} {z!r}" for x, y, z in c]
        lines += ["endloop", "endfacet"]
    return "\n".join(lines + ["endsolid tibia"]) + "\n"


def _truncated_ascii_stl(tmp: Path) -> Path:
    p = tmp / "cut_ascii.stl"
    text = _ascii_stl(tmp)
    p.write_text(text[: len(text) // 2])
    return p


def _garbage_ascii_stl(tmp: Path) -> Path:
    p = tmp / "words.stl"
    p.write_text(_ascii_stl(tmp).replace("vertex", "vertex nan-ish", 1))
    return p


def _ascii_stl_without_facets(tmp: Path) -> Path:
    p = tmp / "prose.stl"
    p.write_text("solid but this is a letter, not a mesh\nkind regards\nendsolid\n")
    return p


# ---------------------------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------------------------
PLY_HEAD = (
    "ply\nformat {fmt} 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\n"
    "property float z\nelement face {nf}\nproperty list uchar int vertex_indices\nend_header\n"
)


def _ascii_ply(faces: str = "3 0 2 1\n3 0 1 3\n3 1 2 3\n3 0 3 2\n") -> str:
    head = PLY_HEAD.format(fmt="ascii", nv=4, nf=faces.count("\n"))
    return head + "0 0 0\n10 0 0\n0 10 0\n0 0 10\n" + faces


def _binary_ply(nf_declared: int | None = None) -> bytes:
    m = tetra()
    head = PLY_HEAD.format(fmt="binary_little_endian", nv=4, nf=nf_declared or 4).encode()
    body = m.vertices.astype("<f4").tobytes()
    for f in m.faces:
        body += struct.pack("<B3i", 3, *f)
    return head + body


def _truncated_ascii_ply(tmp: Path) -> Path:
    p = tmp / "cut.ply"
    p.write_text(_ascii_ply()[:-10])
    return p


def _truncated_binary_ply(tmp: Path) -> Path:
    p = tmp / "cut_bin.ply"
    p.write_bytes(_binary_ply()[:-7])
    return p


def _garbage_header_ply(tmp: Path) -> Path:
    p = tmp / "header.ply"
    p.write_text(_ascii_ply().replace("property float y", "property flaot y"))
    return p


def _garbage_ply(tmp: Path) -> Path:
    p = tmp / "garbage.ply"
    p.write_bytes(b"ply\n" + np.random.default_rng(1).bytes(2000))
    return p


def _ply_index_out_of_range(tmp: Path) -> Path:
    p = tmp / "range.ply"
    p.write_text(_ascii_ply("3 0 2 1\n3 0 1 3\n3 1 2 9\n3 0 3 2\n"))
    return p


def _ply_negative_index(tmp: Path) -> Path:
    p = tmp / "negative.ply"
    p.write_text(_ascii_ply("3 0 2 1\n3 0 1 3\n3 1 2 -1\n3 0 3 2\n"))
    return p


# ---------------------------------------------------------------------------------------------
# OBJ
# ---------------------------------------------------------------------------------------------
OBJ_V = "v 0 0 0\nv 10 0 0\nv 0 10 0\nv 0 0 10\n"


def _garbage_obj(tmp: Path) -> Path:
    p = tmp / "garbage.obj"
    p.write_bytes(np.random.default_rng(2).bytes(3000))
    return p


def _obj_index_out_of_range(tmp: Path) -> Path:
    p = tmp / "range.obj"
    p.write_text(OBJ_V + "f 1 3 2\nf 1 2 40\n")
    return p


def _obj_index_zero(tmp: Path) -> Path:
    p = tmp / "zero.obj"
    p.write_text(OBJ_V + "f 0 1 2\n")
    return p


def _obj_negative_beyond_count(tmp: Path) -> Path:
    p = tmp / "negative.obj"
    p.write_text(OBJ_V + "f -1 -2 -9\n")
    return p


def _obj_huge_index(tmp: Path) -> Path:
    p = tmp / "huge.obj"
    p.write_text(OBJ_V + "f 1 2 99999999999999999999999\n")
    return p


# ---------------------------------------------------------------------------------------------
# 3MF
# ---------------------------------------------------------------------------------------------
def _not_a_zip_3mf(tmp: Path) -> Path:
    p = tmp / "text.3mf"
    p.write_text(model_xml())  # the model XML itself, never zipped
    return p


def _truncated_zip_3mf(tmp: Path) -> Path:
    p = tmp / "cut.3mf"
    write_3mf(tetra(), p)
    p.write_bytes(p.read_bytes()[:-40])
    return p


def _bomb_declared_3mf(tmp: Path) -> Path:
    """A model entry that declares 3 GiB (over the 1 GiB limit): refused before inflating."""
    p = write_zip(tmp / "bomb.3mf", {"3D/3dmodel.model": model_xml()})
    declare_size(p, "3D/3dmodel.model", 3 << 30)
    return p


def _bomb_lying_header_3mf(tmp: Path) -> Path:
    """Inflates to 64 MiB but declares 4 KiB: the reader must stop at what is declared."""
    pad = b" " * (64 << 20)
    xml = model_xml().encode()
    p = write_zip(tmp / "liar.3mf", {"3D/3dmodel.model": xml[:-8] + pad + xml[-8:]})
    declare_size(p, "3D/3dmodel.model", 4096)
    return p


def _bomb_rels_3mf(tmp: Path) -> Path:
    rels = (
        '<?xml version="1.0"?><Relationships xmlns="http://schemas.openxmlformats.org/package/'
        '2006/relationships">' + " " * (8 << 20) + "</Relationships>"
    )
    return write_zip(tmp / "rels_bomb.3mf", {"_rels/.rels": rels, "3D/3dmodel.model": model_xml()})


def _xxe_3mf(tmp: Path) -> Path:
    head = '<!DOCTYPE model [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>'
    xml = model_xml(head=head).replace(
        "<resources>", '<metadata name="x">&xxe;</metadata><resources>'
    )
    return write_zip(tmp / "xxe.3mf", {"3D/3dmodel.model": xml})


def _billion_laughs_3mf(tmp: Path) -> Path:
    ents = ['<!ENTITY l0 "ha">'] + [f'<!ENTITY l{i} "{f"&l{i - 1};" * 10}">' for i in range(1, 10)]
    head = "<!DOCTYPE model [" + "".join(ents) + "]>"
    xml = model_xml(head=head).replace(
        "<resources>", '<metadata name="x">&l9;</metadata><resources>'
    )
    return write_zip(tmp / "laughs.3mf", {"3D/3dmodel.model": xml})


def _doctype_only_3mf(tmp: Path) -> Path:
    xml = model_xml(head='<!DOCTYPE model SYSTEM "http://127.0.0.1:9/model.dtd">')
    return write_zip(tmp / "dtd.3mf", {"3D/3dmodel.model": xml})


def _xxe_rels_3mf(tmp: Path) -> Path:
    rels = (
        '<?xml version="1.0"?><!DOCTYPE r [<!ENTITY t SYSTEM "file:///etc/hostname">]>'
        '<Relationships xmlns="http://schemas.openxmlformats.org/package/2006/relationships">'
        f'<Relationship Target="/3D/3dmodel.model" Id="r0" Type="{x3mf._REL_MODEL}"/>'
        "<Relationship Target='&t;' Id='r1' Type='x'/></Relationships>"
    )
    return write_zip(tmp / "xxe_rels.3mf", {"_rels/.rels": rels, "3D/3dmodel.model": model_xml()})


def _nested_components_3mf(tmp: Path) -> Path:
    """10 instances at each of 8 levels of one tetrahedron: 4e8 triangles if expanded."""
    objects = [TETRA_OBJECT]
    for level in range(2, 10):
        comps = "".join(f'<component objectid="{level - 1}"/>' for _ in range(10))
        objects.append(f'<object id="{level}"><components>{comps}</components></object>')
    xml = model_xml("".join(objects), '<item objectid="9"/>')
    return write_zip(tmp / "nested.3mf", {"3D/3dmodel.model": xml})


def _3mf_index_out_of_range(tmp: Path) -> Path:
    xml = model_xml(TETRA_OBJECT.replace('v3="3"/>', 'v3="30"/>', 1))
    return write_zip(tmp / "range.3mf", {"3D/3dmodel.model": xml})


def _garbage_xml_3mf(tmp: Path) -> Path:
    return write_zip(
        tmp / "garbage_xml.3mf", {"3D/3dmodel.model": np.random.default_rng(3).bytes(500)}
    )


CASES = [
    (_truncated_binary_stl, "truncated binary STL"),
    (_garbage_stl, "not an STL"),
    (_tiny_garbage_stl, "shorter than a binary header"),
    (_truncated_ascii_stl, "truncated ASCII STL"),
    (_garbage_ascii_stl, "not a number"),
    (_ascii_stl_without_facets, "no triangles"),
    (_truncated_ascii_ply, "truncated PLY"),
    (_truncated_binary_ply, "truncated PLY"),
    (_garbage_header_ply, "header line 5 'property flaot y'"),
    (_garbage_ply, "not a valid PLY"),
    (_ply_index_out_of_range, "vertex indices outside 0..3 (first: face 2 uses 9)"),
    (_ply_negative_index, "vertex indices outside 0..3 (first: face 2 uses -1)"),
    (_garbage_obj, "not a valid OBJ"),
    (_obj_index_out_of_range, "vertex indices outside 0..3"),
    (_obj_index_zero, "line 5: face index 0 (OBJ indices start at 1)"),
    (_obj_negative_beyond_count, "vertex indices outside 0..3"),
    (_obj_huge_index, "too large to be a vertex index"),
    (_not_a_zip_3mf, "not a zip archive"),
    (_truncated_zip_3mf, "not a valid 3MF file"),
    (_bomb_declared_3mf, "decompresses to 3.0 GiB, over the 1.0 GiB limit"),
    (_bomb_lying_header_3mf, "damaged"),
    (_bomb_rels_3mf, "'_rels/.rels' decompresses to 8.0 MiB, over the 1.0 MiB limit"),
    (_xxe_3mf, "the model XML has a DOCTYPE or ENTITY declaration"),
    (_billion_laughs_3mf, "the model XML has a DOCTYPE or ENTITY declaration"),
    (_doctype_only_3mf, "the model XML has a DOCTYPE or ENTITY declaration"),
    (_xxe_rels_3mf, "_rels/.rels has a DOCTYPE or ENTITY declaration"),
    (_nested_components_3mf, "expands through components to 400,000,000 triangles"),
    (_3mf_index_out_of_range, "object 1: 1 triangle uses vertex indices outside 0..3"),
    (_garbage_xml_3mf, "malformed"),
]


@pytest.mark.parametrize(("make", "words"), CASES, ids=[m.__name__.strip("_") for m, _ in CASES])
def test_hostile_mesh_is_one_line_exit_2_nothing_written(tmp_path, capsys, make, words):
    path = make(tmp_path)
    assert_refused_everywhere(path, words, capsys, tmp_path)


# ---------------------------------------------------------------------------------------------
# attacks on memory: refused without allocating what they claim
# ---------------------------------------------------------------------------------------------
def test_binary_stl_claiming_40_million_triangles_allocates_nothing(tmp_path, capsys):
    p = tmp_path / "claims.stl"
    three = TIBIA_STL.read_bytes()[84 : 84 + 150]
    p.write_bytes(b"x" * 80 + struct.pack("<I", 40_000_000) + three)  # 2 GB of records claimed
    peak = peak_bytes(lambda: refused(["check", str(p)], capsys))
    assert peak < 16 << 20, peak
    line = refused(["check", str(p)], capsys)
    assert "40000000 triangles (2000000084 bytes) but the file has only 234 bytes" in line


def test_ply_claiming_billions_of_faces_allocates_nothing(tmp_path, capsys):
    p = tmp_path / "claims.ply"
    p.write_bytes(_binary_ply(nf_declared=4_000_000_000))
    peak = peak_bytes(lambda: refused(["check", str(p)], capsys))
    assert peak < 16 << 20, peak


@pytest.mark.parametrize(
    "make", [_bomb_lying_header_3mf, _billion_laughs_3mf, _nested_components_3mf, _bomb_rels_3mf]
)
def test_3mf_bombs_allocate_little(tmp_path, capsys, make):
    p = make(tmp_path)
    peak = peak_bytes(lambda: refused(["check", str(p)], capsys))
    assert peak < 16 << 20, peak


def test_zip_bomb_is_refused_by_its_declared_size_before_inflating(tmp_path, capsys, monkeypatch):
    """A genuine bomb (32 MiB of model that deflates to ~32 KiB), with the limit lowered to
    1 MiB so the test stays small: refused from the declared size, nothing inflated."""
    monkeypatch.setattr(x3mf, "_3MF_MAX_MODEL_BYTES", 1 << 20)
    xml = model_xml().encode()
    p = write_zip(
        tmp_path / "bomb.3mf", {"3D/3dmodel.model": xml[:-8] + b" " * (32 << 20) + xml[-8:]}
    )
    assert p.stat().st_size < 100_000
    inflated: list[int] = []
    real_open = zipfile.ZipFile.open

    def counting_open(self, name, *args, **kwargs):
        fh = real_open(self, name, *args, **kwargs)
        inflated.append(0)
        real_read = fh.read

        def read(n=-1):
            data = real_read(n)
            inflated[-1] += len(data)
            return data

        fh.read = read
        return fh

    monkeypatch.setattr(zipfile.ZipFile, "open", counting_open)
    line = refused(["check", str(p)], capsys)
    assert "decompresses to 32.0 MiB, over the 1.0 MiB limit" in line
    assert sum(inflated) == 0


def test_capped_reader_stops_an_entry_that_inflates_past_its_declaration(tmp_path):
    """The stream cap holds even when the archive's declared size is not trusted."""
    reader = x3mf._CappedReader(
        io.BytesIO(b"x" * 5000), 4096, "'3D/3dmodel.model'", tmp_path / "b.3mf"
    )
    got = b""
    with pytest.raises(InputError, match="over the 4.0 KiB limit|more than"):
        while chunk := reader.read(1000):
            got += chunk
    assert len(got) <= 4096
    ok = x3mf._CappedReader(io.BytesIO(b"x" * 4096), 4096, "m", tmp_path / "b.3mf")
    assert ok.read() == b"x" * 4096


def test_xxe_does_not_leak_the_file(tmp_path, capsys):
    secret = tmp_path / "secret.txt"
    secret.write_text("TOP-SECRET-CONTENT")
    head = f'<!DOCTYPE model [<!ENTITY x SYSTEM "{secret.as_uri()}">]>'
    xml = model_xml(head=head).replace('<object id="1"', '<object id="&x;"')
    p = write_zip(tmp_path / "leak.3mf", {"3D/3dmodel.model": xml})
    line = refused(["check", str(p)], capsys)
    assert "DOCTYPE" in line and "TOP-SECRET" not in line


# ---------------------------------------------------------------------------------------------
# good files through the same readers still work
# ---------------------------------------------------------------------------------------------
def test_good_files_still_read(tmp_path, capsys):
    m = tetra()
    write_3mf(m, tmp_path / "good.3mf")
    rels = (
        '<?xml version="1.0" encoding="UTF-8"?>'
        '<Relationships xmlns="http://schemas.openxmlformats.org/package/2006/relationships">'
        f'<Relationship Target="/3D/part.model" Id="rel0" Type="{x3mf._REL_MODEL}"/>'
        "</Relationships>"
    )
    write_zip(tmp_path / "rels.3mf", {"_rels/.rels": rels, "3D/part.model": model_xml()})
    comps = "".join(
        f'<component objectid="1" transform="1 0 0 0 1 0 0 0 1 {20 * i} 0 0"/>' for i in range(3)
    )
    nested = model_xml(
        TETRA_OBJECT + f'<object id="2"><components>{comps}</components></object>',
        '<item objectid="2"/>',
    )
    write_zip(tmp_path / "instances.3mf", {"3D/3dmodel.model": nested})
    (tmp_path / "good.ply").write_text(_ascii_ply())
    (tmp_path / "good_bin.ply").write_bytes(_binary_ply())
    (tmp_path / "good.obj").write_text(OBJ_V + "f 1 3 2\nf 1 2 4\nf 2 3 4\nf -4 -1 -2\n")
    (tmp_path / "good.stl").write_text(
        "solid t\n"
        + "".join(
            "facet normal 0 0 0\nouter loop\n"
            + "".join(f"vertex {x} {y} {z}\n" for x, y, z in m.vertices[f])
            + "endloop\nendfacet\n"
            for f in m.faces
        )
        + "endsolid t\n"
    )
    for name in ("good.3mf", "rels.3mf", "good.ply", "good_bin.ply", "good.obj", "good.stl"):
        assert main(["check", str(tmp_path / name), "--json"]) == 0, name
        assert '"printable": true' in capsys.readouterr().out
    assert main(["check", str(tmp_path / "instances.3mf"), "--json"]) == 0
    assert '"shells": 3' in capsys.readouterr().out
    out = tmp_path / "tibia.stl"
    assert main(["-q", "remesh", str(TIBIA_STL), str(out), "--voxel", "2.0"]) == 0
    assert out.exists()
