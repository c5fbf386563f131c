"""Cost of allocating fresh 0.2 mm-femur-sized grids with and without NumPy's huge-page hint.

Each setting runs in its own process (the hint only affects new mappings). Prints a table.

    .venv/bin/python benchmarks/bench_alloc.py [--grids 12]
"""

from __future__ import annotations

import argparse
import subprocess
import sys

SHAPE = (279, 279, 329)  # the phantom's ROI box at 0.2 mm: 25.6 M float32 samples, 102 MB

CHILD = """
import sys, time
import numpy as np
np._core.multiarray._set_madvise_hugepage(sys.argv[1] == "1")
keep, t = [], 0.0
for _ in range(int(sys.argv[2])):
    t0 = time.perf_counter()
    keep.append(np.full({shape}, 0.6, dtype=np.float32))
    t += time.perf_counter() - t0
print(t / int(sys.argv[2]))
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grids", type=int, default=12)
    args = ap.parse_args()
    code = CHILD.format(shape=SHAPE)
    rows = []
    for flag, label in (("1", "NumPy default (huge-page hint)"), ("0", "hint off (bonescaffold)")):
        out = subprocess.run(
            [sys.executable, "-c", code, flag, str(args.grids)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        rows.append((label, float(out.stdout)))
    print(f"Fresh {SHAPE} float32 grid ({args.grids} kept alive), seconds per grid\n")
    print("| setting | s per grid |")
    print("|---|---|")
    for label, t in rows:
        print(f"| {label} | {t:.3f} |")
    try:
        with open("/sys/kernel/mm/transparent_hugepage/defrag") as fh:
            print(f"\n(THP defrag on this machine: {fh.read().strip()})")
    except OSError:
        pass


if __name__ == "__main__":
    main()
