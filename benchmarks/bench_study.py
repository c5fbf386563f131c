"""A 12-design study of the demo case, serial and on Dask: wall time and per-task overhead.

The demo case (the phantom, two bodies) with the paper's six Table 2 architectures on both
bodies, each at its Table 2 size and at a coarser one (cells ×1.25, Voronoi seeds ÷2): 12
designs, one recipe each. Each mode starts from an empty output folder and stage cache:

* ``serial``: :func:`bonescaffold.workflow.study.run_design` called for each design in turn
  in this process, no Dask (what the study's tasks do, one after another, Numba on every
  core);
* ``dask, N worker(s)``: ``bonescaffold study``'s code path (:func:`run_study`) on a
  LocalCluster of N one-thread worker processes, each design's kernels on cores/N threads.

Columns: wall time (the cluster's start-up separately: it is paid once per study), the sum of
the tasks' own times (``seconds`` of the rows: inside :func:`run_design`), the per-task
overhead ``(wall × workers − Σ task) / tasks`` (worker time spent outside the tasks:
scheduling, transfer, start-up of the worker processes, idle workers at the end) and the
speed-up over serial. Every mode's meshes are checked to be the same bytes as the serial
run's.

    .venv/bin/python benchmarks/bench_study.py [--voxel 0.4] [--workers 1 2] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

#: the paper's Table 2 architectures and parameters (both bodies)
TABLE2 = {
    "Vor1": {"architecture": "voronoi", "n_random": 600, "n_surface": 600, "seed": 0,
             "strut_diameter": 2.0},
    "Vor2": {"architecture": "voronoi", "n_random": 2000, "n_surface": 600, "seed": 1,
             "strut_diameter": 1.0},
    "SC": {"architecture": "simple-cubic", "cell_size": 6.0, "strut_diameter": 1.2},
    "BCC": {"architecture": "bcc", "cell_size": 8.0, "strut_diameter": 1.2},
    "Gyroid": {"architecture": "gyroid", "cell_size": 8.0, "thickness": 1.0},
    "SchwarzP": {"architecture": "schwarz-p", "cell_size": 7.0, "thickness": 1.0},
}  # fmt: skip


def coarser(table: dict) -> dict:
    """The same architecture with larger pores: cells ×1.25, or half the Voronoi seeds."""
    out = dict(table)
    if "cell_size" in out:
        out["cell_size"] = round(1.25 * out["cell_size"], 3)
    else:
        out["n_random"] //= 2
    return out


def _inline(table: dict) -> str:
    import json

    return "{ " + ", ".join(f"{k} = {json.dumps(v)}" for k, v in table.items()) + " }"


def study_text(voxel: float) -> str:
    """The study file: the demo case × 12 configurations (an explicit list)."""
    out = [f"voxel = {voxel}", "", "[[case]]", 'name = "demo"', "phantom_seed = 0", ""]
    for name, table in TABLE2.items():
        for label, t in ((name, table), (f"{name}-coarse", coarser(table))):
            out += ["[[config]]", f'name = "{label}"']
            out += [f'"porous.{b}" = {_inline(t)}' for b in ("a", "b")]
            out.append("")
    return "\n".join(out)


def run_serial(designs, out: Path) -> tuple[float, list[dict]]:
    from bonescaffold.workflow import study as st

    t0 = time.perf_counter()
    rows = []
    for d in designs:
        rows.append(st.run_design(st.DesignTask(d, str(out), str(out / ".cache"))))
    st.write_results(out, rows, title="serial")
    return time.perf_counter() - t0, rows


def run_dask(study, out: Path, workers: int) -> tuple[float, float, list[dict]]:
    """(cluster start-up s, study wall s, rows)."""
    from bonescaffold.workflow import study as st

    t0 = time.perf_counter()
    with st.connect(workers=workers) as (client, threads):
        client.wait_for_workers(workers)
        t1 = time.perf_counter()
        res = st.run_study(
            study,
            out,
            client=client,
            threads=threads,
        )
        t2 = time.perf_counter()
    return t1 - t0, t2 - t1, res.rows


def same_meshes(a: Path, b: Path, rows: list[dict]) -> bool:
    for r in rows:
        if r["outcome"] != "ok":
            continue
        for mesh in sorted((a / r["folder"]).glob("*.stl")):
            if mesh.read_bytes() != (b / r["folder"] / mesh.name).read_bytes():
                return False
    return True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--voxel", type=float, default=0.4, help="mm (the demo's own is 0.3)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--keep", type=Path, default=None, help="keep the outputs in this folder")
    args = p.parse_args(argv)

    from machine import cpu_check, describe

    from bonescaffold.workflow import study as st

    print(describe(cpu_check()), flush=True)
    work = Path(args.keep or tempfile.mkdtemp(prefix="bench-study-"))
    work.mkdir(parents=True, exist_ok=True)
    path = work / "study.toml"
    path.write_text(study_text(args.voxel), encoding="utf-8")
    study = st.load_study(path)
    designs = st.expand_study(study)
    n = len(designs)
    print(f"{n} designs of the demo case at voxel {args.voxel} mm, {os.cpu_count()} cores")

    results = []
    serial_out = work / "serial"
    shutil.rmtree(serial_out, ignore_errors=True)
    wall, rows = run_serial(designs, serial_out)
    results.append(("serial (no Dask)", 1, 0.0, wall, rows, True))
    print(f"  serial: {wall:.1f} s", flush=True)
    for w in args.workers:
        out = work / f"dask{w}"
        shutil.rmtree(out, ignore_errors=True)
        start, wall_w, rows_w = run_dask(study, out, w)
        same = same_meshes(out, serial_out, rows_w)
        results.append((f"dask, {w} worker{'s' * (w > 1)}", w, start, wall_w, rows_w, same))
        print(f"  dask {w}: start {start:.1f} s, study {wall_w:.1f} s", flush=True)

    base = results[0][3]
    print()
    print("| mode | workers | cluster start s | wall s | Σ task s | overhead per task s "
          "| speed-up | outcomes | meshes = serial |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|---|---|")
    for name, w, start, wall, rows, same in results:
        task = sum(r["seconds"] or 0.0 for r in rows)
        overhead = (wall * w - task) / n
        outcomes = ", ".join(
            f"{sum(r['outcome'] == k for r in rows)} {k}" for k in ("ok", "refused", "error")
        )
        print(
            f"| {name} | {w} | {start:.1f} | {wall:.1f} | {task:.1f} | {overhead:.2f} | "
            f"{base / wall:.2f}× | {outcomes} | {'yes' if same else 'NO'} |"
        )
    print()
    print(describe(cpu_check()))
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if all(r[5] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
