"""Benchmark of :func:`bonescaffold.mesh.check.check_mesh` on large closed marching-cubes meshes.

Usage::

    .venv/bin/python benchmarks/bench_check.py [--sizes 1.2 4] [--repeat 2]

Builds a bumpy sphere by marching cubes (scikit-image) at a resolution giving about the requested
number of million triangles, plus the same sphere cut by a tilted plane (a large flat face whose
vertices are only approximately coplanar: the worst case for the float filter), and prints the
time of each phase after JIT warm-up. Times are wall-clock seconds on this machine.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np
from skimage.measure import marching_cubes

from bonescaffold.mesh import check as C
from bonescaffold.mesh import intersection as X
from bonescaffold.mesh import topology as T
from bonescaffold.mesh.core import Mesh
from bonescaffold.mesh.predicates import zero_area_faces
from bonescaffold.mesh.weld import weld_vertices


def bumpy_sphere(n: int, cut: bool = False) -> Mesh:
    """Closed marching-cubes mesh of a bumpy unit-ish sphere sampled on an n^3 grid (mm)."""
    x = np.linspace(-1.2, 1.2, n, dtype=np.float32)
    h = float(x[1] - x[0])
    f = np.empty((n, n, n), dtype=np.float32)
    y, z = np.meshgrid(x, x, indexing="ij")
    for i in range(n):  # slab by slab: keeps temporaries small at 4 M triangles
        r = np.sqrt(x[i] ** 2 + y * y + z * z)
        f[i] = r - 1.0 - 0.08 * np.sin(9 * x[i]) * np.sin(9 * y) * np.sin(9 * z)
        if cut:  # intersect with a tilted half-space: a big planar face
            f[i] = np.maximum(f[i], (0.3 * x[i] + 0.5 * y + 0.8 * z - 0.35) / 0.99)
    v, faces, _, _ = marching_cubes(f, 0.0, spacing=(h, h, h))
    del f
    mesh = Mesh(v.astype(np.float64) * 50.0, faces)  # ~120 mm across
    if mesh.volume < 0:
        mesh = Mesh(mesh.vertices, mesh.faces[:, ::-1])
    return mesh


def phases(mesh: Mesh) -> dict[str, tuple[float, float]]:
    """(wall, CPU) seconds of the phases of check_mesh, run one by one (same calls, order)."""
    t: dict[str, tuple[float, float]] = {}
    clock = [time.perf_counter(), time.process_time()]
    start = list(clock)

    def tick(name: str) -> None:
        now = [time.perf_counter(), time.process_time()]
        t[name] = (now[0] - clock[0], now[1] - clock[1])
        clock[:] = now

    wv, wf = weld_vertices(mesh.vertices, mesh.faces)
    tick("weld")
    topo = T.edge_topology(wf, wv)
    T.short_edge_faces(wf, topo, topo.edge_length, 1e-4)
    tick("edges")
    zero = zero_area_faces(wv, wf)
    tick("zero-area")
    T.vertex_fans(wf, topo, len(wv))
    tick("fans")
    T.shell_count(wf, topo)
    T.vertex_component_count(wf, len(wv))
    tick("shells")
    T.duplicate_faces(wf, len(wv))
    tick("duplicates")
    lo, hi, ext = X._face_boxes(wv, wf)
    plan = X._grid_plan(lo, hi, ext)
    tick("si: boxes")
    geo = (wv, wf, zero, lo, hi, plan.levels)
    grid_w = grid_c = scan_w = scan_c = 0.0
    n_found = n_tested = 0
    for level in np.unique(plan.levels):
        inv = 1.0 / (plan.base_cell * 2.0 ** int(level))
        dims = np.floor(plan.span * inv).astype(np.int64) + 1
        w0, c0 = time.perf_counter(), time.process_time()
        keys, tris = X._grid_entries(lo, hi, plan.levels, int(level), plan.origin, inv, dims)
        bits = max(1, int(np.ceil(np.log2(max(len(keys) // 4, 2)))))
        grid = X._bucket_sort(keys, tris, bits)
        w1, c1 = time.perf_counter(), time.process_time()
        found, tested = X._scan_all(geo, (int(level), plan.origin, inv, dims), grid, True)
        w2, c2 = time.perf_counter(), time.process_time()
        grid_w, grid_c = grid_w + w1 - w0, grid_c + c1 - c0
        scan_w, scan_c = scan_w + w2 - w1, scan_c + c2 - c1
        n_found += int(found.sum())
        n_tested += int(tested.sum())
    t["si: grid"] = (grid_w, grid_c)
    t["si: scan (parallel)"] = (scan_w, scan_c)
    clock[:] = [time.perf_counter(), time.process_time()]
    t["sum of phases"] = (clock[0] - start[0], clock[1] - start[1])
    nan = float("nan")
    t["grid levels"] = (float(len(np.unique(plan.levels))), nan)
    t["pairs tested (M)"] = (n_tested / 1e6, nan)
    t["pairs found"] = (float(n_found), nan)
    return t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1.2, 4.0], help="M triangles")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-cut", action="store_true", help="skip the planar-cut variants")
    args = ap.parse_args()
    print(f"numba threads: {numba.get_num_threads()}")
    C.check_mesh(bumpy_sphere(40))  # JIT compile (or load the cache) outside the timings
    rows = []
    for size in args.sizes:
        n = int(round(415 * np.sqrt(size / 1.2)))
        for cut in (False,) if args.no_cut else (False, True):
            t0 = time.perf_counter()
            mesh = bumpy_sphere(n, cut)
            build = time.perf_counter() - t0
            best = None
            for _ in range(args.repeat):
                w0, c0 = time.perf_counter(), time.process_time()
                rep = C.check_mesh(mesh)
                total = (time.perf_counter() - w0, time.process_time() - c0)
                ph = phases(mesh)
                ph["check_mesh total"] = total
                if best is None or total[0] < best["check_mesh total"][0]:
                    best = ph
            name = f"MC n={n}{' cut' if cut else ''}"
            rows.append((name, mesh.n_faces, best))
            print(
                f"{name}: {mesh.n_faces:,} triangles (built in {build:.1f} s): "
                f"printable={rep.printable}, degenerate={rep.degenerate_faces} "
                f"(short-edge {rep.short_edge_faces}, zero-area {rep.zero_area_faces}), "
                f"self-intersecting={rep.self_intersecting_faces}, exact_pairs={rep.exact_pairs}",
                flush=True,
            )
            del mesh
    print("\nwall / CPU seconds (CPU sums both threads; other processes' load inflates wall)")
    head = f"{'phase':<22}" + "".join(f"{r[0] + f' ({r[1] / 1e6:.2f}M)':>26}" for r in rows)
    print(head)
    print("-" * len(head))
    for k in rows[0][2]:
        cells = []
        for r in rows:
            w, c = r[2][k]
            cells.append(f"{w:9.3f} / {c:<8.3f}" if c == c else f"{w:9.3f}{'':11}")
        print(f"{k:<22}" + "".join(f"{x:>26}" for x in cells))


if __name__ == "__main__":
    main()
