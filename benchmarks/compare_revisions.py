"""Time one benchmark script on this checkout and on a baseline revision, side by side.

    .venv/bin/python benchmarks/compare_revisions.py --baseline HEAD~3 --repeat 5 -- \\
        bench_porous_tpms.py --voxels 0.3 --kinds gyroid

The baseline is a git revision (checked out once into a worktree under ``.bench_worktrees/``)
or the path of another checkout. Each side runs the benchmark script of its own tree as a
whole process (``PYTHONPATH`` points at that tree's ``src/``, the interpreter is this one), the
two alternating so that a busy machine slows both alike; one untimed run each first compiles
and caches the Numba kernels. The table gives the median and range of the wall times and the
ratio of the medians (this checkout / baseline: below 1 is faster).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tree(baseline: str) -> Path:
    """A checkout of ``baseline``: the path itself, or a worktree of that revision."""
    path = Path(baseline)
    if (path / "src" / "bonescaffold").is_dir():
        return path.resolve()
    rev = subprocess.run(["git", "rev-parse", "--verify", f"{baseline}^{{commit}}"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    tree = ROOT / ".bench_worktrees" / rev[:12]
    if not tree.exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), rev], cwd=ROOT,
                       check=True, capture_output=True)  # fmt: skip
    return tree


def _run(tree: Path, script: str, args: list[str]) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, str(tree / "benchmarks" / script), *args], cwd=tree,
                          env=env, capture_output=True, text=True)  # fmt: skip
    dt = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{script} failed in {tree} ({done.returncode}):\n{done.stderr[-2000:]}")
    return dt


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", required=True, help="a git revision or another checkout")
    p.add_argument("--repeat", type=int, default=3, help="timed runs per side")
    p.add_argument("script", help="a script in benchmarks/")
    p.add_argument("args", nargs=argparse.REMAINDER, help="its arguments")
    a = p.parse_args()
    base = _tree(a.baseline)
    sides = {"this checkout": ROOT, f"baseline ({a.baseline})": base}
    for tree in sides.values():  # compile and cache the kernels, untimed
        _run(tree, a.script, a.args)
    times: dict[str, list[float]] = {name: [] for name in sides}
    for _ in range(a.repeat):
        for name, tree in sides.items():
            times[name].append(_run(tree, a.script, a.args))
    print(f"{a.script} {' '.join(a.args)}: whole process, {a.repeat} runs each, alternating")
    print("| tree | median s | range s |")
    print("|---|---|---|")
    for name, ts in times.items():
        print(f"| {name} | {statistics.median(ts):.2f} | {min(ts):.2f}–{max(ts):.2f} |")
    this, baseline = (statistics.median(ts) for ts in times.values())
    print(f"ratio this / baseline: {this / baseline:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
