"""3MF in and out: the core specification's OPC zip package and its model XML.

Reading follows ``_rels/.rels`` to the model part (``3D/3dmodel.model`` by default), takes
every build item with its components and transforms (12 numbers, row-vector convention; a
mirroring one flips the winding), skips objects of type "support" and "other", and returns
the mesh in the unit its ``<model unit=...>`` attribute declares (millimeter when absent),
with that unit's scale to mm. Hostile archives are refused: entries are read through a
byte cap, DOCTYPE and ENTITY declarations are rejected, and component instancing is
counted before it is expanded.

Writing produces one object and one build item, unit="millimeter", coordinates printed
repr-exact (they read back as the same float64), in a deflated zip with fixed entry order
and timestamps: byte-identical for the same mesh.
"""

from __future__ import annotations

import io
import zipfile
import zlib
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from xml.parsers import expat

import numpy as np

from ...atomic import atomic_open
from ...errors import InputError
from ..core import Mesh
from .common import CHUNK, PathLike, check_writable, counted

# Millimetres per unit of the <model unit=...> attribute.
_3MF_UNITS = {
    "micron": 1e-3,
    "millimeter": 1.0,
    "centimeter": 10.0,
    "inch": 25.4,
    "foot": 304.8,
    "meter": 1000.0,
}

_NS_CORE = "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"
_NS_RELS = "http://schemas.openxmlformats.org/package/2006/relationships"
_NS_CT = "http://schemas.openxmlformats.org/package/2006/content-types"
_REL_MODEL = "http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"
_T = _NS_CORE + " "  # expat's "namespace local-name"
_VERTEX_TAG = _T + "vertex"
_TRIANGLE_TAG = _T + "triangle"
# Object types that are not part of the printed body (3MF core spec 4.1).
_3MF_SKIP_TYPES = ("support", "other")
# Largest model XML read (decompressed): ~10 M triangles as written by common tools, and
# about 3x that in memory while parsing. A zip entry of a few MB can inflate to many GB.
_3MF_MAX_MODEL_BYTES = 1 << 30
_3MF_MAX_RELS_BYTES = 1 << 20  # _rels/.rels lists a few relationships
# Components can instance an object many times at every level of nesting: the build is
# counted before it is expanded, so 10 instances nested 8 deep do not allocate 10^8 copies.
_3MF_MAX_TRIANGLES = 20_000_000


class _CappedReader:
    """A zip entry read as a stream that refuses to yield more than ``cap`` bytes.

    zipfile stops at the entry's declared size, but that size comes from the archive
    itself: counting here keeps the limit whatever the header says.
    """

    def __init__(self, fh, cap: int, what: str, path: Path) -> None:
        self._fh, self._left, self._cap, self._what, self._path = fh, cap, cap, what, path

    def __enter__(self) -> _CappedReader:
        return self

    def __exit__(self, *exc) -> None:
        self._fh.close()

    def read(self, n: int = -1) -> bytes:
        want = self._left + 1 if n is None or n < 0 else min(n, self._left + 1)
        data = self._fh.read(want)
        self._left -= len(data)
        if self._left < 0:
            raise _too_big(self._what, f"more than {_size_text(self._cap)}", self._cap, self._path)
        return data


def _size_text(n: float) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n / 2**10:.1f} KiB"


def _too_big(what: str, size: str, cap: int, path: Path) -> InputError:
    return InputError(
        f"not a valid 3MF file: {what} decompresses to {size}, over the {_size_text(cap)} "
        "limit (a damaged file or a zip bomb); if the mesh is real, decimate it or export it "
        "as binary STL",
        path,
    )


def _open_capped(zf: zipfile.ZipFile, name: str, cap: int, path: Path) -> _CappedReader:
    """Open a zip entry for streaming, refusing it up front when its declared size is over
    ``cap`` bytes and while reading when it inflates past ``cap``."""
    size = zf.getinfo(name).file_size
    if size > cap:
        raise _too_big(repr(name), _size_text(size), cap, path)
    return _CappedReader(zf.open(name), cap, repr(name), path)


def _xml_parser(path: Path, part: str):
    """An expat parser that refuses any DOCTYPE or entity declaration.

    3MF (and OPC) XML never needs a DTD; one is only a way to read local files (external
    entities) or to expand a few bytes into gigabytes (nested entities).
    """
    parser = expat.ParserCreate(namespace_separator=" ")

    def refuse(*_args) -> None:
        raise InputError(
            f"not a valid 3MF file: {part} has a DOCTYPE or ENTITY declaration, which 3MF "
            "does not allow (it can read other files or expand without bound); re-export "
            "the file from the modelling program",
            path,
        )

    parser.StartDoctypeDeclHandler = refuse
    parser.EntityDeclHandler = refuse
    parser.ExternalEntityRefHandler = refuse
    return parser


class _ModelParts:
    """Objects and build items of one 3MF model XML, collected from expat callbacks.

    Expat calls back with plain (name, attributes) pairs, about twice as fast as
    ElementTree.iterparse, which builds an element per vertex. Objects are flat children
    of <resources>, so an object is complete when the next one starts or the parse ends.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.unit: str | None = None  # None until the 3MF core <model> element is seen
        self.meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.components: dict[str, list[tuple[str, np.ndarray]]] = {}
        self.types: dict[str, str] = {}
        self.build: list[tuple[str, np.ndarray]] = []
        self._object: str | None = None
        self._has_mesh = False
        self._coords: list[str | None] = []
        self._tris: list[str | None] = []
        self._parts: list[tuple[str, np.ndarray]] = []

    def parse(self, fh) -> _ModelParts:
        parser = _xml_parser(self.path, "the model XML")
        parser.StartElementHandler = self._start
        parser.ParseFile(fh)
        self._close_object()
        return self

    def _start(self, name: str, attrs: dict[str, str]) -> None:
        if name == _VERTEX_TAG:  # the hot path: one comparison and three lookups
            self._coords += (attrs.get("x"), attrs.get("y"), attrs.get("z"))
        elif name == _TRIANGLE_TAG:
            self._tris += (attrs.get("v1"), attrs.get("v2"), attrs.get("v3"))
        elif name == _T + "object":
            self._close_object()
            self._object = _attr(attrs, "id", "object", self.path)
            self.types[self._object] = attrs.get("type", "model")
        elif name == _T + "mesh":
            self._has_mesh = True
        elif name == _T + "component":
            if any(k.endswith(" path") for k in attrs):
                raise InputError(
                    "components in other model parts (production extension) are not supported",
                    self.path,
                )
            ref = _attr(attrs, "objectid", "component", self.path)
            self._parts.append((ref, _3mf_matrix(attrs, self.path)))
        elif name == _T + "item":
            ref = _attr(attrs, "objectid", "item", self.path)
            self.build.append((ref, _3mf_matrix(attrs, self.path)))
        elif name == _T + "model":
            self.unit = attrs.get("unit", "millimeter")

    def _close_object(self) -> None:
        obj = self._object
        if obj is not None and self._has_mesh:
            self.meshes[obj] = _3mf_arrays(obj, self._coords, self._tris, self.path)
        if obj is not None and self._parts:
            self.components[obj] = self._parts
        self._object, self._has_mesh, self._coords, self._tris, self._parts = (
            None, False, [], [], []
        )  # fmt: skip


def read_3mf(data: bytes, path: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """3MF core: every build item (with components and transforms) in one mesh.

    Returns vertices in the file's unit, faces, and mm per file unit. Support objects and
    objects of type "other" are not part of the body and are skipped.
    """
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            name = _3mf_model_name(zf, path)
            with _open_capped(zf, name, _3MF_MAX_MODEL_BYTES, path) as fh:
                parts = _ModelParts(path).parse(fh)
    except zipfile.BadZipFile as err:
        raise InputError(
            f"not a valid 3MF file: not a zip archive, or a damaged one ({err})", path
        ) from None
    except expat.ExpatError as err:
        raise InputError(f"not a valid 3MF file: model XML is malformed ({err})", path) from None
    except (ValueError, OSError, EOFError, RuntimeError, NotImplementedError, zlib.error) as err:
        # what zipfile raises for damaged headers, encrypted or exotically compressed entries
        raise InputError(f"not a valid 3MF file: damaged zip archive ({err})", path) from None
    if parts.unit is None:
        raise InputError("not a valid 3MF file: no 3MF core <model> element", path)
    if parts.unit not in _3MF_UNITS:
        raise InputError(f"not a valid 3MF file: unknown unit {parts.unit!r}", path)
    _check_3mf_expansion(parts, path)
    pieces = []
    for object_id, transform in parts.build:
        if parts.types.get(object_id, "model") in _3MF_SKIP_TYPES:
            continue
        for v, f in _resolve_object(parts, object_id, 0, path):
            pieces.append(_apply_3mf_transform(v, f, transform))
    vertices, faces = _concatenate(pieces)
    return vertices, faces, _3MF_UNITS[parts.unit]


def _3mf_model_name(zf: zipfile.ZipFile, path: Path) -> str:
    """The model part named by _rels/.rels (fallback 3D/3dmodel.model), case-tolerant."""
    names = {n.lower(): n for n in zf.namelist()}
    target = "3D/3dmodel.model"
    if "_rels/.rels" in names:
        found: list[str] = []

        def start(tag: str, attrs: dict[str, str]) -> None:
            if tag == f"{_NS_RELS} Relationship" and attrs.get("Type") == _REL_MODEL:
                if attrs.get("Target") and not found:
                    found.append(attrs["Target"].lstrip("/"))

        parser = _xml_parser(path, "_rels/.rels")
        parser.StartElementHandler = start
        try:
            with _open_capped(zf, names["_rels/.rels"], _3MF_MAX_RELS_BYTES, path) as fh:
                parser.ParseFile(fh)
        except expat.ExpatError:
            raise InputError("not a valid 3MF file: _rels/.rels is malformed", path) from None
        target = found[0] if found else target
    found = names.get(target.lower())
    if found is None:
        raise InputError(f"not a valid 3MF file: no model part {target!r}", path)
    return found


def _attr(attrs: dict[str, str], key: str, element: str, path: Path) -> str:
    value = attrs.get(key)
    if value is None:
        raise InputError(f"not a valid 3MF file: <{element}> without {key!r}", path)
    return value


def _3mf_arrays(
    obj: str, coords: list[str | None], tris: list[str | None], path: Path
) -> tuple[np.ndarray, np.ndarray]:
    if None in coords or None in tris:
        raise InputError(
            f"not a valid 3MF file: object {obj} has a vertex or triangle with a missing "
            "coordinate or index",
            path,
        )
    try:
        v = np.array(coords, dtype=np.float64).reshape(-1, 3)
        f = np.array(tris, dtype=np.int64).reshape(-1, 3)
    except ValueError:
        raise InputError(
            f"not a valid 3MF file: object {obj} has a coordinate or index that is not a number",
            path,
        ) from None
    # Checked per object: once objects are concatenated a bad index would silently point
    # into another object's vertices.
    out = ((f < 0) | (f >= len(v))).any(axis=1)
    if out.any():
        raise InputError(
            f"object {obj}: {counted(int(out.sum()), 'triangle uses', 'triangles use')} vertex "
            f"indices outside 0..{len(v) - 1}",
            path,
        )
    return v, f


def _3mf_matrix(attrs: dict[str, str], path: Path) -> np.ndarray:
    """4x4 column-vector matrix from a 3MF ``transform`` (row-vector, 12 numbers)."""
    text = attrs.get("transform")
    m = np.eye(4)
    if text is None:
        return m
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        values = np.zeros(0)
    if values.shape != (12,) or not np.isfinite(values).all():
        raise InputError(f"not a valid 3MF file: bad transform {text!r}", path)
    m[:3, :] = values.reshape(4, 3).T  # x' = m00 x + m10 y + m20 z + m30
    return m


def _check_3mf_expansion(parts: _ModelParts, path: Path) -> None:
    """Refuse a build whose components expand to more than ``_3MF_MAX_TRIANGLES`` triangles
    (or as many vertices), counted per object without building a single copy."""
    memo: dict[str, tuple[int, int]] = {}

    def count(object_id: str, depth: int) -> tuple[int, int]:
        if depth > 32:
            raise InputError("not a valid 3MF file: components nest too deep (a cycle?)", path)
        if object_id in memo:
            return memo[object_id]
        if object_id in parts.meshes:
            v, f = parts.meshes[object_id]
            n = (len(v), len(f))
        elif object_id in parts.components:
            n = (0, 0)
            for ref, _ in parts.components[object_id]:
                nv, nf = count(ref, depth + 1)
                n = (n[0] + nv, n[1] + nf)
        else:
            raise InputError(f"not a valid 3MF file: no object with id {object_id}", path)
        memo[object_id] = n
        return n

    total_v = total_f = 0
    for object_id, _ in parts.build:
        if parts.types.get(object_id, "model") not in _3MF_SKIP_TYPES:
            nv, nf = count(object_id, 0)
            total_v, total_f = total_v + nv, total_f + nf
    if max(total_v, total_f) > _3MF_MAX_TRIANGLES:
        raise InputError(
            f"not a valid 3MF file: its build expands through components to {total_f:,} "
            f"triangles and {total_v:,} vertices, over the limit of {_3MF_MAX_TRIANGLES:,}; "
            "export the part once, without nested instances",
            path,
        )


def _resolve_object(
    parts: _ModelParts, object_id: str, depth: int, path: Path
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Meshes of an object in its own frame, following components recursively."""
    if depth > 32:
        raise InputError("not a valid 3MF file: components nest too deep (a cycle?)", path)
    if object_id in parts.meshes:
        return [parts.meshes[object_id]]
    if object_id not in parts.components:
        raise InputError(f"not a valid 3MF file: no object with id {object_id}", path)
    out = []
    for ref, matrix in parts.components[object_id]:
        for v, f in _resolve_object(parts, ref, depth + 1, path):
            out.append(_apply_3mf_transform(v, f, matrix))
    return out


def _apply_3mf_transform(
    v: np.ndarray, f: np.ndarray, matrix: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    if np.array_equal(matrix, np.eye(4)):
        return v, f
    v = v @ matrix[:3, :3].T + matrix[:3, 3]
    # A mirroring transform turns outward normals inward unless the winding is flipped.
    return v, (f[:, ::-1] if np.linalg.det(matrix[:3, :3]) < 0 else f)


def _concatenate(pieces: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    if not pieces:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    offsets = np.cumsum([0] + [len(v) for v, _ in pieces[:-1]])
    vertices = np.concatenate([v for v, _ in pieces])
    faces = np.concatenate([f + o for (_, f), o in zip(pieces, offsets, strict=True)])
    return vertices, faces


# --- Writing ----------------------------------------------------------------------------

_CONTENT_TYPES = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    f'<Types xmlns="{_NS_CT}">'
    '<Default Extension="rels" '
    'ContentType="application/vnd.openxmlformats-package.relationships+xml"/>'
    '<Default Extension="model" '
    'ContentType="application/vnd.ms-package.3dmanufacturing-3dmodel+xml"/>'
    "</Types>\n"
).encode()
_RELS = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    f'<Relationships xmlns="{_NS_RELS}">'
    f'<Relationship Target="/3D/3dmodel.model" Id="rel0" Type="{_REL_MODEL}"/>'
    "</Relationships>\n"
).encode()
_MODEL_HEAD = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    f'<model unit="millimeter" xml:lang="en-US" xmlns="{_NS_CORE}">\n'
    ' <metadata name="Application">bonescaffold</metadata>\n'
    " <resources>\n"
    '  <object id="1" type="model">\n'
    "   <mesh>\n"
    "    <vertices>\n"
).encode()
_MODEL_MIDDLE = b"    </vertices>\n    <triangles>\n"
_MODEL_TAIL = (
    b'    </triangles>\n   </mesh>\n  </object>\n </resources>\n <build>\n  <item objectid="1"/>\n'
    b" </build>\n</model>\n"
)
# %r of a Python float is the shortest text that reads back to the same float64.
_VERTEX = '<vertex x="%r" y="%r" z="%r"/>\n'
_TRIANGLE = '<triangle v1="%d" v2="%d" v3="%d"/>\n'
_ZIP_LEVEL = 1  # deflate level: 6 is 5x slower on big meshes for ~10 % smaller files
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def write_3mf(
    mesh: Mesh,
    path: PathLike,
    *,
    protect: tuple[PathLike, ...] = (),
    before_write: Callable[[], None] | None = None,
) -> None:
    """Write a 3MF (core spec, unit="millimeter"), byte-identical for the same mesh.

    One object, one build item. Coordinates are printed repr-exact, so reading the file
    back gives the same float64 vertices and the same faces. The zip has fixed entry order
    and timestamps, and is deflated.

    Parameters
    ----------
    mesh : Mesh
        Vertices in mm; at least one face, and no face may repeat a vertex index (the
        3MF core spec forbids both).
    path : str or Path
        Output file; written atomically.
    protect : tuple of paths
        Input files that must never be overwritten.
    before_write : callable or None
        Called once the mesh is known to be valid 3MF and before the file is opened;
        whatever it raises leaves nothing written (:func:`bonescaffold.mesh.io.write_3mf`
        checks the shortest edge as stored here).

    Raises
    ------
    ValueError
        The mesh has NaN or infinite coordinates, dangling face indices, no faces, or a face
        that repeats a vertex index.
    """
    check_writable(mesh)
    if mesh.n_faces == 0:
        raise ValueError("a 3MF object needs at least one triangle")
    f = mesh.faces
    repeated = int(((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])).sum())
    if repeated:
        # 3MF core 4.1.4: "The indices v1, v2 and v3 MUST be distinct."
        raise ValueError(f"3MF needs distinct vertex indices per triangle; {repeated} repeat one")
    if before_write is not None:
        before_write()
    # Upper bound of the model size decides ZIP64 up front (it cannot be switched later).
    big = 100 * mesh.n_vertices + 90 * mesh.n_faces + 4096 > zipfile.ZIP64_LIMIT
    with atomic_open(path, protect=protect) as fh, zipfile.ZipFile(fh, "w") as zf:
        zf.writestr(_zip_info("[Content_Types].xml"), _CONTENT_TYPES)
        zf.writestr(_zip_info("_rels/.rels"), _RELS)
        with zf.open(_zip_info("3D/3dmodel.model"), "w", force_zip64=big) as out:
            _write_pipelined(out, _model_blocks(mesh))


def _zip_info(name: str) -> zipfile.ZipInfo:
    """A zip entry whose metadata does not depend on the clock or the platform."""
    zi = zipfile.ZipInfo(name, date_time=_ZIP_TIME)
    zi.compress_type = zipfile.ZIP_DEFLATED
    zi.create_system = 3
    zi.external_attr = 0o644 << 16
    # ZipFile.open(ZipInfo) ignores ZipFile(compresslevel=); the level lives on the entry
    # (public ``compress_level`` from Python 3.13, ``_compresslevel`` before).
    setattr(zi, "compress_level" if hasattr(zi, "compress_level") else "_compresslevel", _ZIP_LEVEL)
    return zi


def _model_blocks(mesh: Mesh) -> Iterator[bytes]:
    """The model XML in blocks, each formatted by one C-level ``%`` over a chunk."""
    yield _MODEL_HEAD
    v = mesh.vertices
    for s in range(0, len(v), CHUNK):
        block = v[s : s + CHUNK]
        yield ((_VERTEX * len(block)) % tuple(block.ravel().tolist())).encode("ascii")
    yield _MODEL_MIDDLE
    f = mesh.faces
    for s in range(0, len(f), CHUNK):
        block = f[s : s + CHUNK]
        yield ((_TRIANGLE * len(block)) % tuple(block.ravel().tolist())).encode("ascii")
    yield _MODEL_TAIL


def _write_pipelined(out, blocks: Iterator[bytes]) -> None:
    """Write blocks in order while the next one is formatted: deflate and CRC release the
    GIL, so compression runs on the second core."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending: Future | None = None
        for block in blocks:
            if pending is not None:
                pending.result()
            pending = pool.submit(out.write, block)
        if pending is not None:
            pending.result()
