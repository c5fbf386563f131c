"""Mesh files in and out: STL, OBJ, PLY and 3MF in; binary STL and 3MF out.

Readers return the file as it is (no merging by tolerance, no dropping of degenerate or
duplicate faces, orientation as stored) so that the checker sees what the user gave us.
The one exception is STL, a triangle soup by design: exactly-equal corner coordinates are
welded into shared vertices. Every problem with an input file is a one-line ``InputError``
naming the file.

The readers are our own rather than trimesh's: trimesh unmerges OBJ vertices at UV seams and
material boundaries, assumes one list length per element in binary PLY, does not report a
truncated binary STL as such, and needs lxml for 3MF. The tests cross-check the results
against trimesh on the real bone files where trimesh is right.

Writers are deterministic (byte-identical output for the same mesh) and atomic.

Each format is parsed and printed by its own module in :mod:`bonescaffold.mesh.exchange`;
this module picks the format by suffix and does what all formats share: reading the file,
validating the mesh, scaling to mm; the writers hold every file to the shortest-edge floor of
:mod:`bonescaffold.mesh.stored`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError, ParameterError
from .core import Mesh, column_bounds
from .exchange import obj, ply, stl, threemf
from .exchange.common import PathLike, counted
from .stored import (  # noqa: F401  (re-exported: the writers' floor)
    MIN_EDGE_MM,
    as_stored,
    check_min_edge,
    min_edge_as_stored,
    shortest_edge,
    stored_vertices,
)

SUPPORTED_READ = (".stl", ".obj", ".ply", ".3mf")
SUPPORTED_WRITE = (".stl", ".3mf")

# Millimetres per unit.
_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}


# ----------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------


def read_mesh(path: PathLike, *, units: str = "mm") -> Mesh:
    """Read a triangle mesh and return it in millimetres.

    Parameters
    ----------
    path : str or Path
        ``.stl`` (binary or ASCII), ``.obj``, ``.ply`` (ASCII or binary) or ``.3mf``.
    units : {"mm", "cm", "m", "in"}
        Unit of the coordinates in the file; they are scaled to mm. A 3MF file declares its
        own unit, which is used unless ``units`` is given as something other than "mm"
        (then ``units`` overrides a mislabelled file).

    Returns
    -------
    Mesh
        Vertices in mm, faces as stored (polygons fan-triangulated), ``name`` = file stem.

    Raises
    ------
    InputError
        One line naming the file: missing, a directory, unknown suffix, empty, corrupt or
        truncated, no triangles, NaN/inf coordinates, face indices out of range, or (with
        ``units="mm"``) a largest extent under 1 mm, which means the file is in metres.
    ParameterError
        ``units`` is not one of the supported units.
    """
    path = Path(path)
    scale = _unit_scale(units)
    data = _read_bytes(path)
    suffix = path.suffix.lower()
    if suffix == ".stl":
        vertices, faces = stl.read_stl(data, path)
    elif suffix == ".obj":
        vertices, faces = obj.read_obj(data, path)
    elif suffix == ".ply":
        vertices, faces = ply.read_ply(data, path)
    else:
        vertices, faces, file_scale = threemf.read_3mf(data, path)
        if units == "mm":
            scale = file_scale
    _validate(vertices, faces, path)
    vertices = vertices * scale
    if units == "mm":
        _check_not_metres(vertices, faces, path)
    return Mesh(vertices, faces, name=path.stem)


def _unit_scale(units: str) -> float:
    try:
        return _UNITS[units]
    except (KeyError, TypeError):
        raise ParameterError(f"unknown units {units!r}; use one of {', '.join(_UNITS)}") from None


def _read_bytes(path: Path) -> bytes:
    """The whole file, after the checks that do not need its content."""
    if path.is_dir():
        raise InputError("is a directory, not a mesh file", path)
    if not path.exists():
        raise InputError("file not found", path)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_READ:
        shown = repr(suffix) if suffix else "(no suffix)"
        raise InputError(
            f"unsupported mesh format {shown}; supported: {', '.join(SUPPORTED_READ)}", path
        )
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read the file: {err.strerror or err}", path) from None
    if not data:
        raise InputError("file is empty", path)
    return data


def _validate(vertices: np.ndarray, faces: np.ndarray, path: Path) -> None:
    """Checks every reader shares: some faces, finite coordinates, indices in range."""
    if len(faces) == 0:
        extra = f" (only {counted(len(vertices), 'vertex', 'vertices')})" if len(vertices) else ""
        raise InputError(f"contains no triangles{extra}", path)
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        which = counted(int(bad.sum()), "vertex has", "vertices have")
        raise InputError(f"{which} NaN or infinite coordinates", path)
    out = (faces < 0) | (faces >= len(vertices))
    if out.any():
        rows = out.any(axis=1)
        first = int(np.argmax(rows))
        index = int(faces[first][out[first]][0])
        raise InputError(
            f"{counted(int(rows.sum()), 'face uses', 'faces use')} vertex indices outside "
            f"0..{len(vertices) - 1} (first: face {first} uses {index})",
            path,
        )


def _check_not_metres(vertices: np.ndarray, faces: np.ndarray, path: Path) -> None:
    """A bone under 1 mm long is a file written in metres (or a broken one)."""
    referenced = np.zeros(len(vertices), dtype=bool)
    referenced[faces.ravel()] = True
    lo, hi = column_bounds(vertices if referenced.all() else vertices[referenced])
    with np.errstate(over="ignore"):  # +-1e308 coordinates: an infinite extent is not small
        extent = float((hi - lo).max())
    if extent == 0.0:
        raise InputError("all vertices coincide: the mesh has zero extent", path)
    if extent < 1.0:
        raise InputError(
            f"largest extent {extent:.4g} is under 1 mm: the file looks like metres; "
            "pass --units m to scale it",
            path,
        )


# ----------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------


def write_mesh(
    mesh: Mesh,
    path: PathLike,
    *,
    protect: tuple[PathLike, ...] = (),
    min_edge: float | None = MIN_EDGE_MM,
) -> None:
    """Write ``mesh`` (mm) as binary STL or 3MF, chosen by the suffix of ``path``.

    Every edge of the file as stored (float32 for STL; for 3MF both the written decimals and
    their float32 rounding) must be at least ``min_edge`` mm long (None: no check); see
    :func:`min_edge_as_stored`.

    Raises
    ------
    ParameterError
        The suffix is not ``.stl`` or ``.3mf``.
    BonescaffoldError
        An edge as stored is shorter than ``min_edge``; no file is written.
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".stl":
        write_stl(mesh, path, protect=protect, min_edge=min_edge)
    elif suffix == ".3mf":
        write_3mf(mesh, path, protect=protect, min_edge=min_edge)
    else:
        shown = repr(suffix) if suffix else "(no suffix)"
        raise ParameterError(
            f"cannot write mesh format {shown}; supported: {', '.join(SUPPORTED_WRITE)}", path
        )


def write_stl(
    mesh: Mesh,
    path: PathLike,
    *,
    protect: tuple[PathLike, ...] = (),
    min_edge: float | None = None,
) -> None:
    """Write a binary STL (coordinates in mm, float32), byte-identical for the same mesh.

    The 80-byte header is fixed, normals are recomputed from the stored float32 corners
    (unit length, zero for degenerate triangles) and the attribute word is 0.

    Parameters
    ----------
    mesh : Mesh
        Vertices in mm.
    path : str or Path
        Output file; written to a temporary file and renamed, so it appears whole or not
        at all.
    protect : tuple of paths
        Input files that must never be overwritten.
    min_edge : float or None
        If given (mm), refuse a mesh with an edge shorter than this after float32 rounding
        (:func:`write_mesh` passes :data:`MIN_EDGE_MM`).

    Raises
    ------
    BonescaffoldError
        An edge is shorter than ``min_edge`` as stored; nothing is written.
    """
    stl.write_stl(
        mesh,
        path,
        protect=protect,
        before_write=lambda: check_min_edge(mesh, "stl", min_edge, path),
    )


def write_3mf(
    mesh: Mesh,
    path: PathLike,
    *,
    protect: tuple[PathLike, ...] = (),
    min_edge: float | None = None,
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
    min_edge : float or None
        If given (mm), refuse a mesh with an edge shorter than this as written or after
        float32 rounding (single-precision readers; :func:`write_mesh` passes
        :data:`MIN_EDGE_MM`).

    Raises
    ------
    BonescaffoldError
        An edge is shorter than ``min_edge`` as stored; nothing is written.
    """
    threemf.write_3mf(
        mesh,
        path,
        protect=protect,
        before_write=lambda: check_min_edge(mesh, "3mf", min_edge, path),
    )
