"""Benchmark: the first `bonescaffold demo` on a fresh clone, with and without the warm-up.

A new install has no compiled kernels: its first design compiles them one after the other.
`make` runs `bonescaffold warmup --jobs 2` after installing, which compiles them in parallel
processes. This script measures both on fresh clones of this repository (``git clone`` of
HEAD, the same interpreter and installed dependencies, the package imported from the clone so
that its kernel cache starts empty):

* baseline: `bonescaffold demo` on a clone without the warm-up (it compiles as it goes);
* warm-up: `bonescaffold warmup --jobs 2` on a second clone, then `bonescaffold demo` there
  (the first run a user sees after `make`), then the demo again (fully warm).

Usage: ``.venv/bin/python benchmarks/bench_first_run.py [--jobs 2]``; prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _clone(dest: Path) -> Path:
    subprocess.run(["git", "clone", "-q", str(REPO), str(dest)], check=True)
    return dest


def _timed(clone: Path, *args: str) -> float:
    env = {**os.environ, "PYTHONPATH": str(clone / "src")}
    env.pop("NUMBA_CACHE_DIR", None)  # the cache beside the clone's sources: empty at first
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "bonescaffold.cli", "-q", *args],
        check=True,
        cwd=clone,
        env=env,
        stdout=subprocess.DEVNULL,
    )
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = _clone(Path(tmp) / "baseline")
        rows.append(("first demo, no warm-up (baseline)", _timed(base, "demo", "--out", "o")))
        warm = _clone(Path(tmp) / "warm")
        rows.append(
            (f"warmup --jobs {args.jobs}", _timed(warm, "warmup", "--jobs", str(args.jobs)))
        )
        rows.append(("first demo after the warm-up", _timed(warm, "demo", "--out", "o")))
        rows.append(("second demo", _timed(warm, "demo", "--out", "o2")))
    print("| step (fresh clone, demo at 0.3 mm) | seconds |")
    print("|---|---|")
    for name, s in rows:
        print(f"| {name} | {s:.1f} |")


if __name__ == "__main__":
    main()
