"""The bone's shadow along an approach: the line-march sweep against the doubling sweep it
replaced (session 2's kernel, kept here as the baseline), on the phantom at 0.4 / 0.3 / 0.2 mm.

Both compute the shadow of the workflow's bone grid on the ROI cylinder's box, for the demo's
antero-lateral approach. The table prints each one's time (best of 3) and how far apart they
are near the shadow's surface. The doubling sweep subtracted a 0.125-voxel margin, and the
line march adds none.

    .venv/bin/python benchmarks/bench_sweep.py [--voxels 0.4 0.3 0.2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from numba import njit, prange

from bonescaffold.kernel.levelset import LevelSet, resize


@njit(cache=True, parallel=True)
def _shifted_min(src, dst, sx, sy, sz, background):  # pragma: no cover - jitted
    """dst = min(src, src sampled at (i - sx, j - sy, k - sz)), trilinear (the baseline)."""
    nx, ny, nz = src.shape
    for i in prange(nx):
        x = i - sx
        x0 = int(np.floor(x))
        fx = x - x0
        for j in range(ny):
            y = j - sy
            y0 = int(np.floor(y))
            fy = y - y0
            for k in range(nz):
                z = k - sz
                z0 = int(np.floor(z))
                fz = z - z0
                acc = 0.0
                for di in range(2):
                    wi = fx if di else 1.0 - fx
                    ii = x0 + di
                    for dj in range(2):
                        wj = fy if dj else 1.0 - fy
                        jj = y0 + dj
                        for dk in range(2):
                            wk = fz if dk else 1.0 - fz
                            kk = z0 + dk
                            if 0 <= ii < nx and 0 <= jj < ny and 0 <= kk < nz:
                                v = src[ii, jj, kk]
                            else:
                                v = background
                            acc += wi * wj * wk * v
                cur = src[i, j, k]
                dst[i, j, k] = acc if acc < cur else cur


def doubling_shadow(bone: LevelSet, d: np.ndarray, box: tuple) -> LevelSet:
    """Session 2's shadow: the corridor of the bone, ~11 doubling passes, the margin."""
    offset, shape = np.asarray(box[0]), tuple(box[1])
    blo, bhi = bone.offset, bone.offset + np.asarray(bone.shape)
    hi = offset + np.asarray(shape)
    reach = float(np.linalg.norm(bhi - blo)) / max(float(np.abs(d).max()), 1e-12)
    back = -d * reach
    clo = np.maximum(np.minimum(offset, np.floor(offset + back)).astype(np.int64), blo)
    chi = np.minimum(np.maximum(hi, np.ceil(hi + back)).astype(np.int64), bhi)
    lo = np.minimum(clo, offset)
    top = np.maximum(chi, hi)
    cur = resize(resize(bone, clo, tuple(int(x) for x in chi - clo)), lo, tuple(top - lo)).values
    nxt = np.empty_like(cur)
    steps = float(np.abs(d) @ np.asarray(cur.shape, dtype=np.float64))
    k, step = 0.25, 0.25
    while k < steps:
        _shifted_min(cur, nxt, k * d[0], k * d[1], k * d[2], np.float32(bone.band))
        cur, nxt = nxt, cur
        k *= 2.0
    out = LevelSet(cur, lo, bone.voxel, bone.band)
    out.values -= np.float32(0.5 * step * bone.voxel)
    return resize(out, offset, shape)


def _best(fn, reps: int = 3) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    from bonescaffold.design.approach import shadow
    from bonescaffold.runtime import tune_allocation
    from bonescaffold.workflow.demo import phantom_recipe
    from bonescaffold.workflow.run import Workflow
    from bonescaffold.workflow.stages import _cylinder_box

    ap = argparse.ArgumentParser()
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.4, 0.3, 0.2])
    args = ap.parse_args()
    tune_allocation()
    rows = []
    for h in args.voxels:
        wf = Workflow(phantom_recipe(voxel=h, porous=False))
        bone = wf.get("bone")
        p = wf.graph.stages["shadow_a"].params(wf.recipe)
        d = np.asarray(p["direction"], dtype=np.float64)
        box = _cylinder_box(p, bone.band)
        doubling_shadow(bone, d, box)  # compile
        shadow(bone, d, box)
        t_old, old = _best(lambda: doubling_shadow(bone, d, box))  # noqa: B023
        t_new, new = _best(lambda: shadow(bone, d, box))  # noqa: B023
        near = np.abs(new.values) < 0.5 * bone.band
        diff = (new.values[near] - old.values[near]) / h
        inside = (new.values < 0).sum(), (old.values < 0).sum()
        rows.append((h, int(np.prod(box[1])), t_old, t_new, diff, inside))
    print("Shadow of the phantom's bone on the ROI box (antero-lateral approach), best of 3\n")
    print("| voxel | samples | doubling (s) | line march (s) | speed-up | new − old near the "
          "surface, voxels (p1 / median / p99) | inside samples new / old |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for h, n, t_old, t_new, diff, (ni, oi) in rows:
        q = np.percentile(diff, [1, 50, 99])
        print(
            f"| {h} | {n / 1e6:.1f} M | {t_old:.3f} | {t_new:.3f} | {t_old / t_new:.1f}x | "
            f"{q[0]:+.3f} / {q[1]:+.3f} / {q[2]:+.3f} | {ni / oi:.4f} |"
        )


if __name__ == "__main__":
    main()
