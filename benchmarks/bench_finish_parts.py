"""Two steps every edit runs, each against a plain baseline in the same run, on the phantom's
demo recipe (two bodies, two flanges) at 0.4 / 0.3 / 0.2 mm:

- the flange plate's layer (``flanges.plate_layer``): heights bounded from a coarse lattice
  and measured exactly only near the upper face, against an exact nearest-site query of
  every candidate sample (same signs everywhere, same values within a voxel of the face);
- the small-component test of the finished bodies (``components.small_component_mask``):
  plane-parallel walks, against labelling every component with ``scipy.ndimage.label``
  (same mask).

Median of 5 interleaved runs.

    .venv/bin/python benchmarks/bench_finish_parts.py [--voxels 0.4 0.3 0.2]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree


def _plate_inputs(wf, r) -> list:
    """(support on the plate's box, sites, tube, thickness) of every flange, as built."""
    from bonescaffold.design import flanges

    out = []
    orig = flanges.plate_layer

    def grab(sup, sites, tube, t):
        out.append((sup, sites, tube, t))
        return orig(sup, sites, tube, t)

    flanges.plate_layer = grab
    try:
        for i in range(len(r.flange)):
            wf.get(f"flange_{i}")
    finally:
        flanges.plate_layer = orig
    return out


def _plate_baseline(sup, sites, tube, t):
    """Every candidate's exact height (one KD-tree query each)."""
    band = np.float32(sup.band)
    u = sup.values
    layer = np.full(u.shape, band, dtype=np.float32)
    inside = u <= 0
    layer[inside] = np.minimum(-u[inside], band)
    cand = np.argwhere((u > 0) & (tube.values < band))
    d = cKDTree(sites).query((cand + sup.offset) * sup.voxel, workers=-1)[0]
    idx = tuple(cand.T)
    layer[idx] = np.maximum(-u[idx], np.minimum(d - t, band).astype(np.float32))
    return layer


def _small_baseline(inside: np.ndarray, n_min: int) -> np.ndarray:
    labels, _ = ndimage.label(inside)
    sizes = np.bincount(labels.ravel())
    small = sizes < n_min
    small[0] = False
    return small[labels]


def _timed(f, g, n=5):
    tf, tg = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        a = f()
        t1 = time.perf_counter()
        b = g()
        tf.append(t1 - t0)
        tg.append(time.perf_counter() - t1)
    return statistics.median(tf), statistics.median(tg), a, b


def main() -> None:
    from bonescaffold.design import flanges
    from bonescaffold.kernel.components import inside_mask, min_samples, small_component_mask
    from bonescaffold.runtime import tune_allocation
    from bonescaffold.workflow.demo import phantom_recipe
    from bonescaffold.workflow.run import Workflow

    ap = argparse.ArgumentParser()
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.4, 0.3, 0.2])
    args = ap.parse_args()
    tune_allocation()
    plates, comps = [], []
    for h in args.voxels:
        r = phantom_recipe(voxel=h, porous=False, two_bodies=True)
        wf = Workflow(r)
        for k, (sup, sites, tube, t) in enumerate(_plate_inputs(wf, r)):
            tb, tn, ref, new = _timed(
                lambda sup=sup, sites=sites, tube=tube, t=t: _plate_baseline(sup, sites, tube, t),
                lambda sup=sup, sites=sites, tube=tube, t=t: flanges.plate_layer(
                    sup, sites, tube, t
                ),
            )
            plate_ref, plate_new = np.maximum(ref, tube.values), np.maximum(new, tube.values)
            near = np.abs(plate_ref) < h
            same = np.array_equal(plate_ref < 0, plate_new < 0) and np.array_equal(
                plate_ref[near], plate_new[near]
            )
            n_cand = int(((sup.values > 0) & (tube.values < sup.band)).sum())
            plates.append((h, k, n_cand, tb, tn, same))
        for name in r.bodies:
            fin = wf.get(f"solid_{name}")
            # the cleared field the test runs on: the solid with its dropped specks put back
            vals = fin.solid.values.copy()
            vals[tuple((fin.specks - fin.solid.offset).T)] = fin.speck_values
            n_min = min_samples(fin.min_fragment_mm3, h)
            tb, tn, ref, new = _timed(
                lambda v=vals, n=n_min: _small_baseline(v < 0, n),
                lambda v=vals, n=n_min: small_component_mask(inside_mask(v), n)[0],
            )
            n_small = len(fin.specks)
            comps.append((h, name, vals.size, n_small, tb, tn, bool(np.array_equal(ref, new))))
    print("Flange plate layer: exact height of every candidate vs bounds + exact near the face\n")
    print("| voxel | flange | candidates | every candidate (s) | bounds (s) | speed-up | same |")
    print("|---|---|---|---|---|---|---|")
    for h, k, n, tb, tn, same in plates:
        print(f"| {h} | {k} | {n} | {tb:.3f} | {tn:.3f} | {tb / tn:.1f}x | {same} |")
    print("\nSmall components of the finished bodies: scipy.ndimage.label vs plane walks\n")
    print(
        "| voxel | body | samples | in small components | ndimage.label (s) | plane walks (s) "
        "| speed-up | same |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for h, name, n, ns, tb, tn, same in comps:
        print(f"| {h} | {name} | {n} | {ns} | {tb:.3f} | {tn:.3f} | {tb / tn:.1f}x | {same} |")


if __name__ == "__main__":
    main()
