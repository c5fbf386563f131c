"""Benchmark: every porous architecture on a 40 mm block, from the solid to a checked mesh.

Usage::

    .venv/bin/python benchmarks/bench_porous_block.py [--voxel 0.2] [--archs gyroid bcc ...]
        [--repeat 1] [--target 0.7]

For each architecture (default: all 15, at the sizes below) the porous body of a 40 mm cube
is made (:func:`bonescaffold.porous.api.make_porous`: the pattern, one shell kept, enclosed
voids filled), meshed at adaptivity 0 and proven printable by ``check_mesh``, each step timed
(wall-clock seconds, best of ``--repeat``, after one untimed run that compiles the kernels),
with the allocator settings every ``bonescaffold`` command runs with. Beside the proof from
the mesh's lattice cells, the same mesh is checked with its lattice claim removed (the
general broad phase): the baseline of the proof in the same run. ``--target``: the Voronoi,
gyroid and BCC again with that porosity as a target instead of their size (the solve): at most
twice the plain conversion's time is the aim.
"""

from __future__ import annotations

import argparse
import time

from bonescaffold.kernel import fields
from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
from bonescaffold.mesh.check import check_mesh
from bonescaffold.mesh.core import Mesh
from bonescaffold.porous.api import ARCHITECTURES, LATTICES, TPMS, PorousParams, make_porous
from bonescaffold.runtime import tune_allocation

#: sizes in the range of the paper's Table 2 (mm): TPMS cell and sheet wall, lattice cell and
#: strut, Voronoi seeds per cm³ of the block and strut
SIZES = {
    **{k: dict(cell_size=6.0, thickness=1.0) for k in TPMS},
    **{k: dict(cell_size=6.0, strut_diameter=1.2) for k in LATTICES},
    "voronoi": dict(seeds_per_cm3=10.0, strut_diameter=1.2, n_surface=600),
}


def _timed(fn, repeat: int):
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def run(arch: str, solid, repeat: int, extra: dict | None = None) -> dict:
    sizes = dict(SIZES[arch])
    if extra and "porosity" in extra:  # the target replaces the wall or strut
        sizes.pop("thickness" if arch in TPMS else "strut_diameter")
    params = PorousParams(architecture=arch, **sizes, **(extra or {}))
    make = lambda: make_porous(solid, params)  # noqa: E731
    make()  # compile and warm
    t_make, res = _timed(make, repeat)
    t_mesh, mesh = _timed(lambda: levelset_to_mesh(res.levelset), repeat)
    t_check, report = _timed(lambda: check_mesh(mesh, max_shells=1), repeat)
    plain = Mesh(mesh.vertices, mesh.faces)
    t_general, general = _timed(lambda: check_mesh(plain, max_shells=1), 1)
    assert report.to_dict() == general.to_dict(), arch
    return {
        "arch": arch,
        "target": extra,
        "make": t_make,
        "mesh": t_mesh,
        "check": t_check,
        "general": t_general,
        "total": t_make + t_mesh + t_check,
        "triangles": mesh.n_faces,
        "porosity": res.porosity,
        "printable": report.printable,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel", type=float, default=0.2)
    ap.add_argument("--archs", nargs="+", default=list(ARCHITECTURES), choices=ARCHITECTURES)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--target", type=float, default=0.7, help="porosity for the solved rows")
    args = ap.parse_args()
    tune_allocation()
    solid = fields.box([0.0] * 3, [40.0] * 3, args.voxel)
    rows = [run(a, solid, args.repeat) for a in args.archs]
    for a in ("voronoi", "gyroid", "bcc"):  # one of each family
        if a in args.archs:
            rows.append(run(a, solid, args.repeat, {"porosity": args.target}))
    print(f"40 mm block at {args.voxel:g} mm; seconds, best of {args.repeat}")
    print(
        "| architecture | porous body (s) | mesh (s) | check from cells (s) | total (s) "
        "| check, general broad phase (s) | triangles | porosity | printable |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        name = r["arch"] + (f", porosity {r['target']['porosity']:g} solved" if r["target"] else "")
        print(
            f"| {name} | {r['make']:.2f} | {r['mesh']:.2f} | {r['check']:.2f} | {r['total']:.2f} "
            f"| {r['general']:.2f} | {r['triangles'] / 1e6:.2f} M | {r['porosity']:.3f} "
            f"| {r['printable']} |"
        )


if __name__ == "__main__":
    main()
