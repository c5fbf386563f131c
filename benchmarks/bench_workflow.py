"""Whole-workflow benchmark on the phantom recipe at voxel 0.4 / 0.3 / 0.2 mm.

For each voxel size (in a fresh process, so peak memory is its own): every stage's time on a
cold run, then the latency of the surgeon's edits with the cache warm — flange, guide curve,
approach angle, cavity convexity, architecture — each as the time until the solid scaffold and
its meshes are updated (what the surgeon looks at), the time until everything is (insertion
check, porous bodies, evaluation), and the list of stages that re-ran.

Each edit is made ``--reps`` times with a slightly different value (a cached result would
otherwise answer the second time), each time from the original recipe, and the median is
printed: single timings on a virtual machine swing by ±30 % with the cost of page faults.
``--one-body`` runs the single-approach recipe (the geometry issue's demo) instead of the
two-body one. Before the edits the workflow is warmed up for a session
(:meth:`Workflow.warm_up`: the memory the result cache may grow by is mapped once, so edits do
not pay for first-touch page faults); ``--no-warm-up`` skips that, for comparison. The
machine check of ``machine.py`` (how much the two CPUs slow each other down) is printed from
before and after the runs.

    .venv/bin/python benchmarks/bench_workflow.py [--voxels 0.4 0.3 0.2] [--no-porous]
        [--reps 3] [--one-body] [--no-warm-up]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def _edits(r, rep: int = 0):
    """The edits, the ``rep``-th variant of each (a slightly different value)."""
    f0 = r.flange[0]
    e = 0.1 * rep
    curve = [(x + 0.7 + e, y, z) for x, y, z in r.guided.curves[0]]
    ap = r.approach[0]
    moved = tuple(tuple(c + [0, 0, 2.0 + e][i] for i, c in enumerate(p)) for p in f0.line)
    out = {
        "flange width 8 -> 7 mm": {
            "flange": [f0.model_copy(update={"width": 7.0 - e}), *r.flange[1:]]
        },
        "flange line moved 2 mm": {
            "flange": [f0.model_copy(update={"line": moved}), *r.flange[1:]]
        },
        "guide curve moved 0.7 mm": {
            "guided": r.guided.model_copy(update={"curves": (tuple(curve),)})
        },
        "approach angle +10 deg": {
            "approach": [
                ap.model_copy(update={"angle_deg": ap.angle_deg + 10.0 + rep}),
                *r.approach[1:],
            ]
        },
        "convexity 0 -> 0.3": {"cavity": r.cavity.model_copy(update={"convexity": 0.3 + e})},
    }
    if r.porous:
        name = next(iter(r.porous))
        pp = r.porous[name]
        alt = (
            {
                "architecture": "gyroid", "cell_size": 8.0 + e, "thickness": 1.0,
                "strut_diameter": None,
            }
            if pp.architecture != "gyroid"
            else {"architecture": "schwarz-p", "cell_size": 7.0 + e}
        )  # fmt: skip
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


def one(
    voxel: float, porous: bool, reps: int = 3, two_bodies: bool = True, warm_up: bool = True
) -> dict:
    import statistics

    from bonescaffold.workflow.demo import phantom_recipe
    from bonescaffold.workflow.run import Workflow

    r = phantom_recipe(voxel=voxel, porous=porous, two_bodies=two_bodies)
    rest = ["insertion"] + (["evaluation"] if porous else [])
    # JIT warm-up on a coarse copy, the edits included (their incremental paths), so compile
    # and cache-loading time is not counted as stage time
    wr = phantom_recipe(voxel=0.5, porous=porous, two_bodies=two_bodies)
    warm = Workflow(wr)
    _timed(warm, GEOMETRY + rest)
    for update in _edits(wr).values():
        _timed(warm.edit(wr.model_copy(update=update)), GEOMETRY + rest)
    wf = Workflow(r)
    t_solid = _timed(wf, GEOMETRY)
    t_rest = _timed(wf, rest)
    timings = dict(wf.graph.timings)
    rss_cold = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res = {
        "cold_s": t_solid + t_rest,
        "solid_cold_s": t_solid,
        "cavity_fill_s": sum(
            timings.get(s, 0.0) for s in ("sections", "guide_sections", "envelope")
        ),
        "stages": timings,
        "edits": {},
        "warm_up_s": wf.warm_up() if warm_up else 0.0,
    }
    runs: dict[str, list] = {}
    for rep in range(reps):
        for label, update in _edits(r, rep).items():
            wf2 = wf.edit(r.model_copy(update=update))
            geo = _timed(wf2, GEOMETRY)
            solid_stages = dict(wf2.graph.timings)
            full = geo + _timed(wf2, rest)
            runs.setdefault(label, []).append((geo, full, sorted(wf2.graph.ran), solid_stages))
            # the next edit starts again from the original recipe, as a surgeon trying options
            _timed(wf, GEOMETRY + rest)
    for label, rr in runs.items():
        names = {n for x in rr for n in x[3]}
        per_stage = {n: statistics.median(x[3].get(n, 0.0) for x in rr) for n in names}
        res["edits"][label] = (
            statistics.median(x[0] for x in rr), statistics.median(x[1] for x in rr), rr[0][2],
            per_stage,
        )  # fmt: skip
    res["peak_rss_cold_mb"] = rss_cold
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.4, 0.3, 0.2])
    ap.add_argument("--no-porous", action="store_true")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--one-body", action="store_true")
    ap.add_argument("--no-warm-up", action="store_true")
    ap.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one is not None:
        res = one(args.one, not args.no_porous, args.reps, not args.one_body, not args.no_warm_up)
        print(json.dumps(res))
        return
    from machine import cpu_check, describe

    before = cpu_check()
    results = {}
    for h in args.voxels:
        cmd = [sys.executable, __file__, "--one", str(h), "--reps", str(args.reps)]
        cmd += ["--no-porous"] if args.no_porous else []
        cmd += ["--one-body"] if args.one_body else []
        cmd += ["--no-warm-up"] if args.no_warm_up else []
        p = subprocess.run(cmd, capture_output=True, text=True, check=True)
        results[h] = json.loads(p.stdout.strip().splitlines()[-1])
    hs = args.voxels
    stages = list(results[hs[0]]["stages"])
    print("Cold run, seconds per stage (JIT warmed up on a 0.5 mm copy and its edits first)\n")
    print("| stage | " + " | ".join(f"{h} mm" for h in hs) + " |")
    print("|---|" + "---|" * len(hs))
    for s in stages:
        print(f"| {s} | " + " | ".join(f"{results[h]['stages'].get(s, 0):.2f}" for h in hs) + " |")
    for key, label in (
        ("cavity_fill_s", "cavity fill (sections, guide sections, envelope)"),
        ("solid_cold_s", "whole solid scaffold incl. meshes, from the input"),
        ("cold_s", "**whole recipe**"),
    ):
        print(f"| {label} | " + " | ".join(f"{results[h][key]:.2f}" for h in hs) + " |")
    print(
        "| memory warm-up before the edits (s) | "
        + " | ".join(f"{results[h]['warm_up_s']:.2f}" for h in hs)
        + " |"
    )
    for key, label in (
        ("peak_rss_cold_mb", "peak RSS MB, cold run"),
        ("peak_rss_mb", "peak RSS MB, after the edits (all results cached)"),
    ):
        print(f"| {label} | " + " | ".join(f"{results[h][key]:.0f}" for h in hs) + " |")
    print(
        f"\nWarm edits, median of {args.reps}: seconds until the solid scaffold and its meshes "
        "are updated, and (after /)"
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
    edits = results[hs[-1]]["edits"]
    order = [s for s in stages if any(e[3].get(s, 0.0) >= 0.005 for e in edits.values())]
    print(
        f"\nWhere the solid geometry's time goes at {hs[-1]} mm: median seconds of each stage "
        "(blank: not re-run)\n"
    )
    print("| stage | " + " | ".join(edits) + " |")
    print("|---|" + "---|" * len(edits))
    for st in order:
        cells = " | ".join(f"{e[3][st]:.3f}" if st in e[3] else "" for e in edits.values())
        print(f"| {st} | {cells} |")
    print(f"\nbefore: {describe(before)}\nafter:  {describe(cpu_check())}")


if __name__ == "__main__":
    main()
