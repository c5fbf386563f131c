"""Printability checker: topology, degeneracies and exact self-intersections of a triangle mesh.

:func:`check_mesh` combines one module per operation into a :class:`PrintabilityReport`:

* :mod:`.weld`: vertices with exactly equal coordinates become one (``-0.0 == 0.0``), before
  any analysis. No tolerance is used, because merging by tolerance would hide the defects this
  module exists to find.
* :mod:`.topology`: edges, boundary / non-manifold / misoriented edges, vertex fans, shells,
  duplicate faces, short edges.
* :mod:`.predicates`: exact zero-area faces (and the exact orientation predicates).
* :mod:`.intersection`: exact self-intersecting face pairs; for a mesh that claims to be
  contoured on a voxel lattice (``Mesh.lattice_voxel``), :mod:`.lattice_intersection` finds
  the same pairs from its cells once it has verified the claim.

Conventions
-----------
* Coordinates are mm (float64); faces are counter-clockwise seen from outside.
* All geometric decisions are exact; results are deterministic and independent of the number
  of threads.
* Shells are components of faces joined across edges with exactly two faces (so two solids
  touching along an edge or at a vertex are two shells); ``vertex_components`` joins faces
  through shared vertices instead.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import InputError
from .core import Mesh
from .intersection import (
    brute_force_pairs,
    exact_faces_intersect,
    intersecting_pairs,
    self_intersecting_pairs,
)
from .lattice_intersection import lattice_intersecting_pairs
from .predicates import coords_safe, zero_area_faces
from .topology import (
    duplicate_faces,
    edge_topology,
    shell_count,
    short_edge_faces,
    vertex_component_count,
    vertex_fans,
)
from .weld import weld_vertices

__all__ = [
    "PrintabilityReport",
    "brute_force_pairs",
    "check_mesh",
    "exact_faces_intersect",
    "self_intersecting_pairs",
    "weld_vertices",
]


@dataclass
class PrintabilityReport:
    """What :func:`check_mesh` found. Field names are a stable JSON contract.

    Counts refer to the welded mesh. ``max_shells`` is the verdict's limit on ``shells`` (1 for
    a scaffold body: a loose sliver is debris in a wound; None for a bone, which may have
    several). ``degenerate_faces`` is the number of faces that have zero
    area *or* an edge shorter than ``min_edge_tol`` (each face counted once; the two causes are
    in ``zero_area_faces`` and ``short_edge_faces``). ``non_manifold_edges`` counts edges with
    more than two incident faces; edges with one face are ``boundary_edges``.
    """

    closed: bool
    oriented: bool
    non_manifold_edges: int
    non_manifold_vertices: int
    degenerate_faces: int
    duplicate_faces: int
    self_intersecting_faces: int
    shells: int
    volume_mm3: float
    triangles: int
    edge_length_mm: dict
    printable: bool
    boundary_edges: int = 0
    misoriented_edges: int = 0
    zero_area_faces: int = 0
    short_edge_faces: int = 0
    short_edges: int = 0
    intersecting_pairs: int = 0
    exact_pairs: int = 0
    welded_vertices: int = 0
    vertex_components: int = 0
    self_intersections_checked: bool = True
    max_shells: int | None = None
    notes: list = field(default_factory=list)

    def to_dict(self) -> dict:
        """Plain JSON-serialisable dict (Python ints, floats, bools, lists)."""
        d = asdict(self)
        d["edge_length_mm"] = {k: float(v) for k, v in self.edge_length_mm.items()}
        return d


def check_mesh(
    mesh: Mesh,
    *,
    min_edge_tol: float = 1e-4,
    self_intersections: bool = True,
    max_shells: int | None = None,
) -> PrintabilityReport:
    """Check that ``mesh`` can be printed without repair.

    Parameters
    ----------
    mesh : Mesh
        Vertices in mm; may be a triangle soup (it is welded exactly first).
    min_edge_tol : float
        Edges shorter than this (mm) make their faces degenerate.
    self_intersections : bool
        Run the exact self-intersection test (the expensive part). When False,
        ``self_intersecting_faces`` is 0, ``self_intersections_checked`` is False and
        ``printable`` only reflects the other checks.
    max_shells : int, optional
        A mesh with more shells is not printable (1 for a scaffold body). None: any number.

    Returns
    -------
    PrintabilityReport
        ``printable`` is True when the mesh is closed, oriented, free of every counted defect
        and encloses a positive volume (an inside-out mesh is not printable), and has at most
        ``max_shells`` shells.

    Raises
    ------
    InputError
        Non-finite coordinates or face indices out of range.
    """
    verts, faces = _validated_arrays(mesh)
    wv, wf = weld_vertices(verts, faces)
    topo = edge_topology(wf, wv)
    elen = topo.edge_length
    safe = coords_safe(wv)
    zero_area = zero_area_faces(wv, wf, safe)
    short_face = short_edge_faces(wf, topo, elen, min_edge_tol)
    degenerate = zero_area | short_face
    fans = vertex_fans(wf, topo, len(wv))
    notes: list[str] = []

    pairs = np.zeros((0, 2), dtype=np.int64)
    n_exact = 0
    if self_intersections and len(wf) > 1:
        found = None
        if mesh.lattice_voxel is not None and not zero_area.any() and safe:
            # a marching-cubes mesh: only triangles of one lattice cell can intersect, once its
            # structure is verified (None: it is not; the general test decides)
            found = lattice_intersecting_pairs(wv, wf, mesh.lattice_voxel)
        pairs, n_exact = found if found is not None else intersecting_pairs(wv, wf, zero_area)
    if n_exact:
        notes.append(f"{n_exact} face pairs decided in exact rational arithmetic")
    n_si = int(np.unique(pairs).size)

    counts = topo.edge_count
    boundary = int(np.count_nonzero(counts == 1))
    non_manifold = int(np.count_nonzero(counts > 2))
    # An edge is consistently oriented when its faces use it equally often in each direction.
    misoriented = int(np.count_nonzero((counts >= 2) & (2 * topo.edge_forward != counts)))
    volume = float(mesh.volume) if len(faces) else 0.0
    report = PrintabilityReport(
        closed=boundary == 0,
        oriented=misoriented == 0,
        non_manifold_edges=non_manifold,
        non_manifold_vertices=int(np.count_nonzero(fans > 1)),
        degenerate_faces=int(np.count_nonzero(degenerate)),
        duplicate_faces=duplicate_faces(wf, len(wv)),
        self_intersecting_faces=n_si,
        shells=shell_count(wf, topo),
        volume_mm3=volume,
        triangles=len(faces),
        edge_length_mm=_length_stats(elen),
        printable=False,
        boundary_edges=boundary,
        misoriented_edges=misoriented,
        zero_area_faces=int(np.count_nonzero(zero_area)),
        short_edge_faces=int(np.count_nonzero(short_face)),
        short_edges=int(np.count_nonzero(elen < min_edge_tol)) + topo.self_loops,
        intersecting_pairs=len(pairs),
        exact_pairs=n_exact,
        welded_vertices=len(wv),
        vertex_components=vertex_component_count(wf, len(wv)),
        self_intersections_checked=bool(self_intersections),
        max_shells=max_shells,
        notes=notes,
    )
    report.printable = bool(
        report.closed
        and report.oriented
        and non_manifold == 0
        and report.non_manifold_vertices == 0
        and report.degenerate_faces == 0
        and report.duplicate_faces == 0
        and n_si == 0
        and volume > 0.0
        and (max_shells is None or report.shells <= max_shells)
    )
    return report


def _validated_arrays(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    v, f = mesh.vertices, mesh.faces
    if not np.isfinite(v).all():
        bad = int(np.count_nonzero(~np.isfinite(v).all(axis=1)))
        raise InputError(f"mesh {mesh.name!r} has {bad} vertices with non-finite coordinates")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise InputError(f"mesh {mesh.name!r} has face indices outside 0..{len(v) - 1}")
    return v, f


def _length_stats(lengths: np.ndarray) -> dict:
    if lengths.size == 0:
        return {"min": 0.0, "mean": 0.0, "max": 0.0}
    return {
        "min": float(lengths.min()),
        "mean": float(lengths.mean()),
        "max": float(lengths.max()),
    }
