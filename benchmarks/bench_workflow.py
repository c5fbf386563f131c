"""Whole-workflow benchmark on the phantom recipe at voxel 0.4 / 0.3 / 0.2 mm.

For each voxel size (in a fresh process, so peak memory is its own): every stage's time on a
cold run, then the latency of the surgeon's edits with the cache warm — flange, guide curve,
approach angle, cavity convexity, architecture — each as the time until the solid scaffold and
its meshes are updated (what the surgeon looks at), the time until everything is (insertion
check, porous bodies, evaluation), and the list of stages that re-ran.

    .venv/bin/python benchmarks/bench_workflow.py [--voxels 0.4 0.3 0.2] [--no-porous]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def _edits(r):
    f0 = r.flange[0]
    curve = [(x + 0.7, y, z) for x, y, z in r.guided.curves[0]]
    ap = r.approach[0]
    out = {
        "flange width 8 -> 7 mm": {"flange": [f0.model_copy(update={"width": 7.0}), *r.flange[1:]]},
        "flange line moved 2 mm": {
            "flange": [
                f0.model_copy(
                    update={
                        "line": tuple(
                            tuple(c + [0, 0, 2.0][i] for i, c in enumerate(p)) for p in f0.line
                        )
                    }  # fmt: skip
                ),
                *r.flange[1:],
            ]
        },
        "guide curve moved 0.7 mm": {
            "guided": r.guided.model_copy(update={"curves": (tuple(curve),)})
        },
        "approach angle +10 deg": {
            "approach": [ap.model_copy(update={"angle_deg": ap.angle_deg + 10.0}), *r.approach[1:]]
        },
        "convexity 0 -> 0.3": {"cavity": r.cavity.model_copy(update={"convexity": 0.3})},
    }
    if r.porous:
        name = next(iter(r.porous))
        pp = r.porous[name]
        alt = (
            {"architecture": "gyroid", "cell_size": 8.0, "thickness": 1.0, "strut_diameter": None}
            if pp.architecture != "gyroid"
            else {"architecture": "schwarz-p", "cell_size": 7.0}
        )
        out[f"architecture {name}: {pp.architecture} -> {alt['architecture']}"] = {
            "porous": {**r.porous, name: pp.model_copy(update=alt)}
        }
    return out


GEOMETRY = ["solids", "solid_meshes"]  # what the surgeon looks at after an edit


def _timed(wf, targets) -> float:
    t0 = time.perf_counter()
    for t in targets:
        wf.get(t)
    return time.perf_counter() - t0


def one(voxel: float, porous: bool) -> dict:
    from bonescaffold.workflow.demo import phantom_recipe
    from bonescaffold.workflow.run import Workflow

    r = phantom_recipe(voxel=voxel, porous=porous)
    rest = ["insertion"] + (["evaluation"] if porous else [])
    # JIT warm-up on a coarse copy so compile time is not counted as stage time
    warm = Workflow(phantom_recipe(voxel=0.5, porous=porous))
    for t in GEOMETRY + rest:
        warm.get(t)
    wf = Workflow(r)
    t_solid = _timed(wf, GEOMETRY)
    t_rest = _timed(wf, rest)
    timings = dict(wf.graph.timings)
    res = {
        "cold_s": t_solid + t_rest,
        "solid_cold_s": t_solid,
        "cavity_fill_s": timings.get("sections", 0.0) + timings.get("envelope", 0.0),
        "stages": timings,
        "edits": {},
    }
    for label, update in _edits(r).items():
        wf2 = wf.edit(r.model_copy(update=update))
        geo = _timed(wf2, GEOMETRY)
        full = geo + _timed(wf2, rest)
        res["edits"][label] = (geo, full, sorted(wf2.graph.ran))
        # the next edit starts again from the original recipe, as a surgeon trying options
        _timed(wf, GEOMETRY + rest)
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.4, 0.3, 0.2])
    ap.add_argument("--no-porous", action="store_true")
    ap.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one is not None:
        print(json.dumps(one(args.one, not args.no_porous)))
        return
    results = {}
    for h in args.voxels:
        cmd = [sys.executable, __file__, "--one", str(h)] + (
            ["--no-porous"] if args.no_porous else []
        )
        p = subprocess.run(cmd, capture_output=True, text=True, check=True)
        results[h] = json.loads(p.stdout.strip().splitlines()[-1])
    hs = args.voxels
    stages = list(results[hs[0]]["stages"])
    print("Cold run, seconds per stage (JIT warmed up on a 0.5 mm copy first)\n")
    print("| stage | " + " | ".join(f"{h} mm" for h in hs) + " |")
    print("|---|" + "---|" * len(hs))
    for s in stages:
        print(f"| {s} | " + " | ".join(f"{results[h]['stages'].get(s, 0):.2f}" for h in hs) + " |")
    for key, label in (
        ("cavity_fill_s", "cavity fill (sections + envelope)"),
        ("solid_cold_s", "whole solid scaffold incl. meshes, from the input"),
        ("cold_s", "**whole recipe**"),
    ):
        print(f"| {label} | " + " | ".join(f"{results[h][key]:.2f}" for h in hs) + " |")
    print("| peak RSS MB | " + " | ".join(f"{results[h]['peak_rss_mb']:.0f}" for h in hs) + " |")
    print(
        "\nWarm edits: seconds until the solid scaffold and its meshes are updated, and (after /)"
    )
    print("until everything is (insertion check, porous bodies, evaluation)\n")
    print("| edit | " + " | ".join(f"{h} mm" for h in hs) + " | stages re-run |")
    print("|---|" + "---|" * len(hs) + "---|")
    for label in results[hs[0]]["edits"]:
        cells = " | ".join(
            f"{results[h]['edits'][label][0]:.2f} / {results[h]['edits'][label][1]:.2f}" for h in hs
        )
        ran = ", ".join(results[hs[-1]]["edits"][label][2])
        print(f"| {label} | {cells} | {ran} |")


if __name__ == "__main__":
    main()
