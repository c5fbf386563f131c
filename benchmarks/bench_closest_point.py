"""The rebuild's exact band distance: the closest-point transform (kernel/closest_point.py)
against the triangle rasteriser it replaced (mesh_to_volume, kept for signed distances), on
the meshes the clearance rebuilds in the phantom's demo recipe at 0.4 / 0.3 / 0.2 mm.

For each finished body, the fused field (body ∪ flange plates, cropped) is contoured and the
distance to that mesh computed on the rebuild's box, within the clearance's band (the solid's
band + 0.1 mm), by both kernels: median of 5 interleaved runs, and the largest difference.

    .venv/bin/python benchmarks/bench_closest_point.py [--voxels 0.4 0.3 0.2] [--threads N]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numba
import numpy as np


def _fused_bodies(h: float) -> dict:
    from bonescaffold.design import finish
    from bonescaffold.workflow.demo import phantom_recipe
    from bonescaffold.workflow.run import Workflow

    r = phantom_recipe(voxel=h, porous=False)
    wf = Workflow(r)
    bodies = wf.get("bodies")
    flanges = [wf.get(f"flange_{i}") for i in range(len(r.flange))]
    out = {}
    for name, body in bodies.solids.items():
        plates = [f.plate for f, fp in zip(flanges, r.flange, strict=True) if fp.body == name]
        crop = finish._crop_box(body, finish._inside_box(body), plates)
        out[name] = finish._fused_on(body, plates, crop, crop)
    return out


def main() -> None:
    from bonescaffold.kernel import mesh_to_volume
    from bonescaffold.kernel.closest_point import band_distance
    from bonescaffold.kernel.filter import _grown_box
    from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
    from bonescaffold.runtime import tune_allocation

    ap = argparse.ArgumentParser()
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.4, 0.3, 0.2])
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    tune_allocation()
    if args.threads:
        numba.set_num_threads(args.threads)
    rows = []
    for h in args.voxels:
        for name, ls in _fused_bodies(h).items():
            band = ls.band + 0.1
            offset, shape = _grown_box(ls, band - ls.band)
            mesh = levelset_to_mesh(ls)

            def old(mesh=mesh, offset=offset, shape=shape, band=band, h=h):
                return mesh_to_volume._distance_and_sign(
                    mesh.vertices, mesh.faces, offset, shape, h, band, False, "raster"
                )

            def new(mesh=mesh, offset=offset, shape=shape, band=band, h=h):
                return band_distance(mesh.vertices, mesh.faces, offset, shape, h, band)

            t_old, t_new = [], []
            for _ in range(5):
                t0 = time.perf_counter()
                a = old()
                t1 = time.perf_counter()
                b = new()
                t_old.append(t1 - t0)
                t_new.append(time.perf_counter() - t1)
            n_band = int((b < np.float32(band)).sum())
            diff = float(np.abs(a.astype(np.float64) - b).max())
            rows.append((h, name, len(mesh.faces), n_band, t_old, t_new, diff, a.size))
    print(
        f"Exact distance to the fused body's mesh on the clearance's box, median of 5, "
        f"{numba.get_num_threads()} threads\n"
    )
    print(
        "| voxel | body | triangles | band samples / box | rasteriser (s) | closest-point "
        "transform (s) | speed-up | max difference (mm) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for h, name, nf, nb, to, tn, diff, size in rows:
        mo, mn = statistics.median(to), statistics.median(tn)
        print(
            f"| {h} | {name} | {nf} | {nb} / {size} | {mo:.3f} | {mn:.3f} | {mo / mn:.1f}x "
            f"| {diff:.1e} |"
        )


if __name__ == "__main__":
    main()
