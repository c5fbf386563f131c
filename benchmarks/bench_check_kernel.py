"""Benchmark: the printability proof of meshes the kernel made, lattice path against general.

Usage::

    .venv/bin/python benchmarks/bench_check_kernel.py [--voxels 0.3 0.2] [--repeat 3]

For each voxel the phantom bone (mesh → level set → marching cubes, adaptivity 0, as stored
in an STL: float32) and a gyroid body on a 40 mm block are checked by ``check_mesh`` twice
over, alternating: as made (the mesh claims its lattice, so the self-intersection test runs
on its cells, :mod:`bonescaffold.mesh.lattice_intersection`) and with the claim removed (the
general broad phase of :mod:`bonescaffold.mesh.intersection`). Both must give the same report.
Wall-clock medians after a warm-up, with the allocator settings every ``bonescaffold``
command applies (:func:`bonescaffold.runtime.tune_allocation`); the self-intersection test
alone is timed the same way,
and the rest of the check (weld, edges, fans, shells, duplicates) is their difference.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numba
import numpy as np

from bonescaffold.cases.phantom import malunited_femur
from bonescaffold.kernel import fields
from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
from bonescaffold.mesh.check import check_mesh
from bonescaffold.mesh.core import Mesh
from bonescaffold.mesh.intersection import intersecting_pairs
from bonescaffold.mesh.lattice_intersection import lattice_intersecting_pairs
from bonescaffold.mesh.stored import as_stored
from bonescaffold.mesh.weld import weld_vertices
from bonescaffold.porous.tpms import tpms_sheet
from bonescaffold.runtime import tune_allocation


def meshes(voxel: float) -> dict[str, Mesh]:
    bone = malunited_femur(seed=0).levelset(voxel=voxel)
    block = fields.box([0.0] * 3, [40.0] * 3, voxel)
    gyroid = tpms_sheet(block, "gyroid", 5.0, 1.0)
    return {
        "phantom bone": as_stored(levelset_to_mesh(bone)),
        "gyroid, 40 mm block": as_stored(levelset_to_mesh(gyroid)),
    }


def _medians(calls: list, repeat: int) -> list[float]:
    """Median wall time of each call, the calls run in turn ``repeat`` times."""
    ts: list[list[float]] = [[] for _ in calls]
    for _ in range(repeat):
        for k, (fn, *a) in enumerate(calls):
            t0 = time.perf_counter()
            fn(*a)
            ts[k].append(time.perf_counter() - t0)
    return [statistics.median(t) for t in ts]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.3, 0.2])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    tune_allocation()  # the allocator settings every bonescaffold command runs with
    print(f"numba threads: {numba.get_num_threads()}")
    rows = []
    for voxel in args.voxels:
        for name, mesh in meshes(voxel).items():
            plain = Mesh(mesh.vertices, mesh.faces)
            assert check_mesh(mesh).to_dict() == check_mesh(plain).to_dict()  # and warm up
            v, f = weld_vertices(mesh.vertices, mesh.faces)
            zero = np.zeros(len(f), dtype=bool)
            assert lattice_intersecting_pairs(v, f, voxel) is not None, "not a lattice mesh"
            lat_si, gen_si, lat, gen = _medians(
                [(lattice_intersecting_pairs, v, f, voxel), (intersecting_pairs, v, f, zero),
                 (check_mesh, mesh), (check_mesh, plain)],
                args.repeat,
            )  # fmt: skip
            rows.append((voxel, name, mesh.n_faces, gen, lat, gen_si, lat_si))
            print(f"{voxel} mm {name}: {mesh.n_faces:,} triangles", flush=True)
    print()
    print(
        "| voxel | mesh | triangles | check, general s | check, lattice s | M tri/s "
        "general / lattice | self-intersections general / lattice s | rest of the check s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for voxel, name, m, gen, lat, gsi, lsi in rows:
        print(
            f"| {voxel} | {name} | {m / 1e6:.2f} M | {gen:.2f} | {lat:.2f} | "
            f"{m / gen / 1e6:.2f} / {m / lat / 1e6:.2f} | {gsi:.2f} / {lsi:.2f} | "
            f"{lat - lsi:.2f} |"
        )


if __name__ == "__main__":
    main()
