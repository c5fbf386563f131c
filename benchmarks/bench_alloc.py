"""Cost of allocating 0.2 mm-femur-sized grids under the allocation settings of
:mod:`bonescaffold.runtime`: NumPy's huge-page hint, and glibc returning freed grids.

Each setting runs in its own process. Two patterns, seconds per grid:

* **kept**: fresh grids kept alive (a cold run filling the cache);
* **cycled**: a grid filled and dropped, then the next one (an edit's temporaries).

    .venv/bin/python benchmarks/bench_alloc.py [--grids 12]
"""

from __future__ import annotations

import argparse
import subprocess
import sys

SHAPE = (279, 279, 329)  # the phantom's ROI box at 0.2 mm: 25.6 M float32 samples, 102 MB

CHILD = """
import os, sys, time
import numpy as np
if sys.argv[2] == "heap":
    from bonescaffold.runtime import _keep_freed_blocks
    assert _keep_freed_blocks()
np._core.multiarray._set_madvise_hugepage(sys.argv[1] == "1")
n = int(sys.argv[3])
keep, t_keep = [], 0.0
for _ in range(n):
    t0 = time.perf_counter()
    keep.append(np.full({shape}, 0.6, dtype=np.float32))
    t_keep += time.perf_counter() - t0
del keep
t_cyc = 0.0
for _ in range(n):
    t0 = time.perf_counter()
    g = np.full({shape}, 0.6, dtype=np.float32)
    t_cyc += time.perf_counter() - t0
    del g
print(t_keep / n, t_cyc / n)
"""

SETTINGS = (
    ("1", "system", "NumPy and glibc defaults (huge-page hint, freed grids returned)"),
    ("0", "system", "hint off"),
    ("0", "heap", "hint off, freed grids kept (bonescaffold)"),
)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grids", type=int, default=12)
    args = ap.parse_args()
    code = CHILD.format(shape=SHAPE)
    rows = []
    for hint, malloc, label in SETTINGS:
        out = subprocess.run(
            [sys.executable, "-c", code, hint, malloc, str(args.grids)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        kept, cycled = (float(x) for x in out.stdout.split())
        rows.append((label, kept, cycled))
    print(f"{SHAPE} float32 grid (102 MB), seconds per grid, {args.grids} of each\n")
    print("| setting | kept alive | filled and dropped in turn |")
    print("|---|---|---|")
    for label, kept, cycled in rows:
        print(f"| {label} | {kept:.3f} | {cycled:.3f} |")
    try:
        with open("/sys/kernel/mm/transparent_hugepage/defrag") as fh:
            print(f"\n(THP defrag on this machine: {fh.read().strip()})")
    except OSError:
        pass


if __name__ == "__main__":
    main()
