"""Compile the Numba kernels once, in parallel processes, so that the first design is fast.

The kernels are compiled on first use and cached on disk (``cache=True``). A new install pays
that compilation on its first design (minutes on two cores), one kernel after the other.
:func:`warm_up` pays it up front instead, with the work split into independent parts run in
parallel processes, each compiling its kernels by running small but real work through them
(the same argument types as a design's): a real bone into a level set, contouring and
checking a mesh, the porous architectures with their evaluation, and the built-in case's
design stages. A last pass runs the built-in case end to end at a coarse voxel in this process,
which compiles whatever the parts did not reach and loads the rest from the cache.

``make`` runs it after installing (``bonescaffold warmup``).
"""

from __future__ import annotations

import multiprocessing
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

#: the built-in case's end-to-end pass: coarse, but fine enough for its 1 mm struts
FINAL_VOXEL_MM = 0.5


def _bone_to_levelset() -> None:
    """Mesh → level set (closest-point transform, sign) of the packaged tibia. (Not back: the
    mesher is the next part's, and a kernel two parts compile at once is compiled twice.)"""
    from .cases.defect import load_tibia
    from .kernel.mesh_to_volume import mesh_to_levelset

    mesh_to_levelset(load_tibia(), 1.0)


def _contour_and_check() -> None:
    """Level set → mesh (plain and adaptive), the printability proof, STL and 3MF."""
    from .kernel import composite, fields
    from .kernel.levelset import resize
    from .kernel.volume_to_mesh import levelset_to_mesh
    from .mesh.check import check_mesh
    from .mesh.io import read_mesh, write_mesh

    a = fields.sphere([0.0, 0.0, 0.0], 6.0, 0.4)
    b = fields.box([2.0, -3.0, -3.0], [9.0, 3.0, 3.0], like=a)
    solid = composite.union(a, b)
    resize(solid, solid.offset - 2, tuple(int(n) + 4 for n in solid.shape))
    with tempfile.TemporaryDirectory() as tmp:
        for adaptivity in (0.0, 0.5):
            mesh = levelset_to_mesh(solid, adaptivity=adaptivity)
            check_mesh(mesh)
            for ext in ("stl", "3mf"):
                path = Path(tmp) / f"m{adaptivity}.{ext}"
                write_mesh(mesh, path)
                check_mesh(read_mesh(path), max_shells=1)


def _porous_patterns() -> None:
    """One architecture of each family on a small block, flanges fused, and the evaluation's
    pore measures."""
    from .evaluate import pores as pm
    from .kernel import composite, fields
    from .porous.api import PorousParams, make_porous

    h = 0.4
    solid = fields.box([-9.0, -7.0, -8.0], [9.0, 7.0, 8.0], h)
    region = composite.intersection(solid, fields.box([-10, -4, -4], [-7, 4, 4], like=solid))
    bone = fields.box([-20.0, -10.0, -10.0], [-9.0, 10.0, 10.0], h)
    for params in (
        {"architecture": "voronoi", "n_random": 60, "n_surface": 60, "strut_diameter": 1.0},
        {"architecture": "gyroid", "cell_size": 6.0, "thickness": 1.0},
        {"architecture": "bcc", "cell_size": 6.0, "strut_diameter": 1.0},
    ):
        res = make_porous(solid, PorousParams(**params), region, bone=bone)
        pm.pore_sizes(solid, res.levelset, res.cells, region, whole_cells=True)
        pm.interconnectivity(solid, res.levelset, region)
        pm.local_thickness_mm(res.levelset, within=solid, depth_mm=1.0)


def _design_stages() -> None:
    """The built-in case's design stages (ROI, cavity fill, approaches, split, flanges)."""
    from .workflow.demo import phantom_recipe
    from .workflow.run import Workflow

    wf = Workflow(phantom_recipe(voxel=0.6, porous=False))
    wf.get("solids")
    wf.get("insertion")


#: the parts, longest first; the first two share only the small vertex weld (they start
#: together), the later ones find theirs cached
PARTS: dict[str, Callable[[], None]] = {
    "bone to level set": _bone_to_levelset,
    "contour and check": _contour_and_check,
    "design stages": _design_stages,
    "porous patterns": _porous_patterns,
}


def _run_part(name: str) -> tuple[str, float]:
    t0 = time.perf_counter()
    PARTS[name]()
    return name, time.perf_counter() - t0


def _final_pass() -> None:
    from .workflow.demo import phantom_recipe
    from .workflow.run import Workflow, write_outputs

    with tempfile.TemporaryDirectory() as tmp:
        write_outputs(Workflow(phantom_recipe(voxel=FINAL_VOXEL_MM)), Path(tmp) / "out")


def warm_up(jobs: int = 2, report: Callable[[str], None] = lambda s: None) -> dict[str, float]:
    """Compile the kernels (see the module docstring); returns seconds per part.

    Parameters
    ----------
    jobs : parallel processes (1: every part in this process, one after the other).
    report : called with one line per finished part.
    """
    if jobs < 1:
        raise ValueError("jobs must be at least 1")
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    if jobs == 1:
        for name in PARTS:
            seconds[name] = _run_part(name)[1]
            report(f"{name}: {seconds[name]:.0f} s")
    else:
        # spawned, not forked: the parent may already run Numba's threads
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            for fut in as_completed([pool.submit(_run_part, n) for n in PARTS]):
                name, s = fut.result()
                seconds[name] = s
                report(f"{name}: {s:.0f} s")
    t1 = time.perf_counter()
    _final_pass()
    seconds["built-in case end to end"] = time.perf_counter() - t1
    report(f"built-in case end to end: {seconds['built-in case end to end']:.0f} s")
    seconds["total"] = time.perf_counter() - t0
    return seconds


__all__ = ["PARTS", "warm_up"]
