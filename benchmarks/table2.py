"""The paper's Table 2 on the paper-scale case: 12 porous scaffolds, ours beside the paper's.

The case is :func:`bonescaffold.cases.femur_malunion.femur_malunion` (a real femur, malunited,
with two defects; seed 0) designed by :func:`~bonescaffold.workflow.demo.femur_recipe`
into two bodies, A (lateral approach) and B (anterior), with the paper's clearance of −0.1 mm.
Each of the paper's six architectures is built on both bodies by the workflow's own stages
(porous conversion with the flanges kept solid, mesh, printability check, evaluation):

* Vor1: 600 random + 600 surface seeds, seed 0, 2.0 mm struts; Vor2: 2000 + 600, seed 1,
  1.0 mm; SC 6 mm cell, 1.2 mm struts; BCC 8 mm, 1.2 mm; gyroid 8 mm, 1.0 mm sheet;
  Schwarz P 7 mm, 1.0 mm.

Then the same twelve by the surgeon's numbers: the paper's porosity and mean pore diameter of
each scaffold given as targets (``porosity`` + ``pore_diameter``), the cell size or the
Voronoi seed density and the strut/wall solved.

Columns: porosity (Eq. A3 from the written meshes, flanges excluded) and the paper's; the
mean effective pore diameter (equal-volume sphere) over all pores, those the body's surface
cuts included, which is the paper's definition (A.4.2: every cell ∩ solid − porous), and over
the pores of the cells wholly inside the body (what a ``pore_diameter`` target meets); output
triangles (adaptivity 0) and the paper's (Table 3); seconds from the solid body to the checked
porous mesh (conversion, meshing, printability check), and of the evaluation (porosity, pores,
interconnectivity, thickness). With targets: what was solved and what was reached.

Where a row is outside 5 points of porosity or 15 % of pore diameter of the paper, the script
measures why (``--no-explain`` skips it): the paper's bodies were larger than ours (its
TPMS meshes, whose sheet area is proportional to the volume, have K times our triangles at
the same voxel), so the paper's seed counts are a K times lower seed density in its bodies:
Vor1 and Vor2 are rebuilt with the counts divided by K; and the share of cut pores, which
pull the all-pore mean down, falls with the body's size: the cut and whole-cell pores are
counted and their means measured.

Usage::

    .venv/bin/python benchmarks/table2.py [--voxel 0.2] [--seed 0] [--only Vor1,SC]
        [--no-targets] [--no-explain] [--json results.json] [--work DIR]

The full run at 0.2 mm takes many minutes on 2 cores; ``--voxel 0.5`` is a quick check.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: the paper's Table 2 (parameters; per body: porosity %, mean effective pore diameter mm)
#: and Table 3 (output triangles at 0.2 mm)
CONFIGS = {
    "Vor1": {"architecture": "voronoi", "n_random": 600, "n_surface": 600, "seed": 0,
             "strut_diameter": 2.0},
    "Vor2": {"architecture": "voronoi", "n_random": 2000, "n_surface": 600, "seed": 1,
             "strut_diameter": 1.0},
    "SC": {"architecture": "simple-cubic", "cell_size": 6.0, "strut_diameter": 1.2},
    "BCC": {"architecture": "bcc", "cell_size": 8.0, "strut_diameter": 1.2},
    "Gyroid": {"architecture": "gyroid", "cell_size": 8.0, "thickness": 1.0},
    "SchwarzP": {"architecture": "schwarz-p", "cell_size": 7.0, "thickness": 1.0},
}  # fmt: skip
PAPER = {
    ("Vor1", "a"): (59.76, 3.00, 2_879_768), ("Vor1", "b"): (58.71, 2.89, 1_953_416),
    ("Vor2", "a"): (84.19, 3.74, 2_895_906), ("Vor2", "b"): (82.85, 3.51, 2_979_760),
    ("SC", "a"): (84.62, 4.50, 2_315_320), ("SC", "b"): (84.20, 4.40, 2_151_274),
    ("BCC", "a"): (83.30, 5.44, 2_605_634), ("BCC", "b"): (82.60, 5.36, 2_610_656),
    ("Gyroid", "a"): (58.51, 4.59, 3_277_250), ("Gyroid", "b"): (57.67, 4.52, 3_901_266),
    ("SchwarzP", "a"): (64.33, 4.59, 4_302_160), ("SchwarzP", "b"): (63.75, 4.28, 3_340_974),
}  # fmt: skip
PAPER_SOLID_TRIANGLES = {"a": 107_206, "b": 129_278}
#: the voxel of the paper's meshes (mm)
PAPER_VOXEL = 0.2
#: pore pieces from this volume on (mm³: the evaluation's 8-sample floor at 0.5 mm) for the
#: all-pore mean that does not depend on the voxel
MIN_PIECE_MM3 = 1.0
#: a row matches the paper within these
POROSITY_POINTS, DIAMETER_SHARE = 5.0, 0.15


def _mean(v) -> float | None:
    return float(np.mean(v)) if len(v) else None


def _pore_split(res, finished) -> dict:
    """Counts and mean effective diameters of the whole-cell and the cut pores of one body."""
    from bonescaffold.evaluate.pores import pore_sizes
    from bonescaffold.porous.targets import interior_cells

    cells = getattr(res, "cells", None)
    if cells is None:
        return {}
    solid, region = finished.solid, finished.region
    every = pore_sizes(solid, res.levelset, cells, region)
    inner = interior_cells(solid, cells, region)
    whole = pore_sizes(inner, res.levelset, cells) if not inner.is_empty else None
    d_all = every.effective_diameter_mm
    d_whole = np.zeros(0) if whole is None else whole.effective_diameter_mm
    # the cut pores: all pores minus the whole ones (a whole cell's pore is the same piece in
    # both decompositions)
    n_cut = len(d_all) - len(d_whole)
    sum_cut = float(d_all.sum() - d_whole.sum())
    return {
        "n_whole": len(d_whole),
        "n_cut": n_cut,
        "mean_whole": _mean(d_whole),
        "mean_cut": sum_cut / n_cut if n_cut > 0 else None,
    }


def measure(wf, recipe, params: dict, *, split: bool = False) -> dict:
    """Both bodies with the architecture ``params`` (a dict, or a dict per body)."""
    from bonescaffold.errors import BonescaffoldError
    from bonescaffold.porous.api import PorousParams

    per = params if set(params) == {"a", "b"} else {"a": params, "b": params}
    out = {}
    for b in ("a", "b"):
        pp = PorousParams(**per[b])
        w = wf.edit(recipe.model_copy(update={"porous": {b: pp}}))
        row: dict = {"params": pp.model_dump(exclude_none=True, mode="json")}
        t0 = time.perf_counter()
        try:
            res = w.get(f"porous_{b}")
            mesh = w.get(f"porous_mesh_{b}")
            check = w.get(f"check_porous_mesh_{b}")
        except BonescaffoldError as exc:
            out[b] = {**row, "refused": str(exc)}
            continue
        row["seconds"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ev = w.get(f"evaluation_{b}")
        row["eval_seconds"] = time.perf_counter() - t0
        pores = ev["pores"].effective_diameter_mm
        big = pores[ev["pores"].volume_mm3 >= MIN_PIECE_MM3]
        row.update(
            porosity=100.0 * ev["porosity"],
            porosity_field=100.0 * ev["porosity_field"],
            pore_all_mm=_mean(pores),
            pore_all_big_mm=_mean(big),
            pore_whole_mm=ev.get("pore_diameter_whole_cells_mm"),
            n_pores=len(pores),
            triangles=mesh.n_faces,
            printable=bool(check["printable"]),
            shells=check["shells"],
            solved=dict(res.solved),
            achieved={k: float(v) for k, v in res.achieved.items()},
        )
        if split:
            row["split"] = _pore_split(res, w.get(f"solid_{b}"))
        out[b] = row
    return out


def _within(ours: dict, paper: tuple) -> tuple[float, float, bool]:
    dp = ours["porosity"] - paper[0]
    dd = -1.0 if ours["pore_all_mm"] is None else ours["pore_all_mm"] / paper[1] - 1.0
    return dp, dd, abs(dp) <= POROSITY_POINTS and abs(dd) <= DIAMETER_SHARE


def _whole(r: dict) -> float | None:
    """The whole-cell mean: the evaluation's, else the split's."""
    if r.get("pore_whole_mm") is not None:
        return r["pore_whole_mm"]
    return (r.get("split") or {}).get("mean_whole")


def _f(v, fmt: str = ".2f", none: str = "–") -> str:
    return none if v is None else format(v, fmt)


def table_fixed(rows: dict) -> str:
    head = (
        "| scaffold | porosity % ours / paper | Δ points | mean pore Ø mm, all pores: ours / "
        "paper | Δ | whole cells mm | triangles ours / paper | s (solid → checked mesh) "
        "| s (evaluation) | within |"
    )
    lines = [head, "|" + "---|" * 10]
    for (name, b), r in rows.items():
        p = PAPER[(name, b)]
        label = f"{name}_{b.upper()}"
        if "refused" in r:
            lines.append(f"| {label} | refused: {r['refused']} |" + " |" * 8)
            continue
        dp, dd, ok = _within(r, p)
        lines.append(
            f"| {label} | {r['porosity']:.1f} / {p[0]:.2f} | {dp:+.1f} | "
            f"{_f(r['pore_all_mm'])} / {p[1]:.2f} | {100 * dd:+.0f} % | "
            f"{_f(_whole(r))} | {r['triangles']:,} / {p[2]:,} | {r['seconds']:.1f} | "
            f"{r['eval_seconds']:.1f} | {'yes' if ok else 'no'} |"
        )
    return "\n".join(lines)


def _solved_text(r: dict) -> str:
    s = r.get("solved", {})
    if "seeds_per_cm3" in s:
        return (
            f"{s['seeds_per_cm3']:.2f} seeds/cm³ ({s['n_random']} random + "
            f"{r['params']['n_surface']} surface), strut {s['strut_diameter']:.2f} mm"
        )
    size = "thickness" if "thickness" in s else "strut_diameter"
    cell, t = s.get("cell_size", float("nan")), s.get(size, float("nan"))
    return f"cell {cell:.2f} mm, {size.split('_')[0]} {t:.2f} mm"


def table_targets(rows: dict) -> str:
    head = (
        "| scaffold | targets: porosity % / pore Ø mm | solved | porosity % reached | "
        "pore Ø mm, whole cells (the target's) | pore Ø mm, all pores (the paper's) | "
        "triangles | s (solve → checked mesh) |"
    )
    lines = [head, "|" + "---|" * 8]
    for (name, b), r in rows.items():
        p = PAPER[(name, b)]
        label = f"{name}_{b.upper()}"
        if "refused" in r:
            lines.append(
                f"| {label} | {p[0]:.2f} / {p[1]:.2f} | refused: {r['refused']} |" + " |" * 5
            )
            continue
        a = r["achieved"]
        lines.append(
            f"| {label} | {p[0]:.2f} / {p[1]:.2f} | {_solved_text(r)} | {r['porosity']:.1f} | "
            f"{_f(a.get('pore_diameter_mm'))} | {_f(a.get('pore_diameter_all_mm'))} | "
            f"{r['triangles']:,} | {r['seconds']:.1f} |"
        )
    return "\n".join(lines)


def target_params(name: str, b: str) -> dict:
    """The paper's porosity and mean pore diameter of scaffold ``name`` on body ``b`` as
    targets (Voronoi keeps the paper's surface seeds and seed)."""
    c = CONFIGS[name]
    p = PAPER[(name, b)]
    out = {"architecture": c["architecture"], "porosity": p[0] / 100.0, "pore_diameter": p[1]}
    if c["architecture"] == "voronoi":
        out.update(n_surface=c["n_surface"], seed=c["seed"])
    return out


def scale_factor(rows: dict, voxel: float) -> float | None:
    """How many times our bodies' volume the paper's were, from the TPMS rows: a sheet's area,
    so its triangle count at one voxel, is proportional to the volume it fills; the count
    grows as 1 / voxel², so ours is scaled to the paper's 0.2 mm first."""
    ks = [
        PAPER[key][2] / (r["triangles"] * (voxel / PAPER_VOXEL) ** 2)
        for key, r in rows.items()
        if key[0] in ("Gyroid", "SchwarzP") and "triangles" in r
    ]
    return float(np.mean(ks)) if ks else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--voxel", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0, help="the case's seed")
    ap.add_argument("--only", default=None, help="comma-separated names, e.g. Vor1,SC")
    ap.add_argument("--no-targets", action="store_true")
    ap.add_argument("--no-explain", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="write every number here")
    ap.add_argument("--work", type=Path, default=None, help="folder for the case's mesh")
    ap.add_argument(
        "--scale", type=float, default=None,
        help="the paper's body volume / ours (default: from the TPMS rows' triangles)",
    )  # fmt: skip
    args = ap.parse_args()

    from machine import cpu_check, describe

    from bonescaffold.cases.femur_malunion import femur_malunion
    from bonescaffold.mesh.io import write_mesh
    from bonescaffold.workflow.demo import femur_recipe
    from bonescaffold.workflow.run import Workflow

    names = list(CONFIGS) if args.only is None else args.only.split(",")
    unknown = [n for n in names if n not in CONFIGS]
    if unknown:
        print(f"table2.py: unknown configuration(s) {', '.join(unknown)}", file=sys.stderr)
        return 2
    print(describe(cpu_check()), flush=True)
    t_start = time.perf_counter()
    work = args.work or Path(tempfile.mkdtemp(prefix="table2_"))
    work.mkdir(parents=True, exist_ok=True)
    case = femur_malunion(args.seed)
    mesh = case.mesh()
    path = work / f"femur_malunion_seed{args.seed}.stl"
    write_mesh(mesh, path)
    recipe = femur_recipe(path, args.seed, voxel=args.voxel, case=case)
    wf = Workflow(recipe)
    t0 = time.perf_counter()
    wf.get("solids")
    solid_meshes = wf.get("solid_meshes")
    ins = wf.get("insertion")
    doc: dict = {"voxel": args.voxel, "seed": args.seed, "case_triangles": mesh.n_faces}
    if args.scale is not None:
        doc["scale"] = args.scale
    doc["solid_s"] = time.perf_counter() - t0
    print(
        f"\ncase: seed {args.seed}, input mesh {mesh.n_faces:,} triangles; solid bodies at "
        f"{args.voxel} mm in {doc['solid_s']:.1f} s"
    )
    print(
        "\n| body | solid volume cm³ | triangles ours / paper | printable, shells "
        "| max overlap on the way in mm³ |"
    )
    print("|---|---|---|---|---|")
    doc["bodies"] = {}
    for b in ("a", "b"):
        m = solid_meshes[b]
        rep = wf.get(f"check_solid_mesh_{b}")
        doc["bodies"][b] = {"volume_mm3": float(m.volume), "triangles": m.n_faces,
                            "printable": bool(rep["printable"]), "shells": rep["shells"],
                            "max_overlap_mm3": float(ins[b].max_overlap_mm3)}  # fmt: skip
        print(
            f"| {b.upper()} | {m.volume / 1000:.2f} | {m.n_faces:,} / "
            f"{PAPER_SOLID_TRIANGLES[b]:,} | {'yes' if rep['printable'] else 'NO'}, "
            f"{rep['shells']} | {ins[b].max_overlap_mm3:.3f} |",
            flush=True,
        )

    fixed = {}
    for name in names:
        res = measure(wf, recipe, CONFIGS[name], split=not args.no_explain)
        for b in ("a", "b"):
            fixed[(name, b)] = res[b]
        print(f"  {name} done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr, flush=True)
    print(f"\n### The paper's parameters, voxel {args.voxel} mm\n")
    print(table_fixed(fixed), flush=True)
    ok = [r for key, r in fixed.items() if "refused" not in r and _within(r, PAPER[key])[2]]
    big = [
        r
        for key, r in fixed.items()
        if "refused" not in r and _within({**r, "pore_all_mm": r["pore_all_big_mm"]}, PAPER[key])[2]
    ]
    print(
        f"\nwithin {POROSITY_POINTS:g} points and {100 * DIAMETER_SHARE:g} %: {len(ok)} of "
        f"{len(fixed)} rows; with the pore mean over pieces of at least {MIN_PIECE_MM3:g} mm³: "
        f"{len(big)} of {len(fixed)}"
    )
    doc["fixed"] = {f"{k[0]}_{k[1]}": v for k, v in fixed.items()}
    _dump(args.json, doc)

    if not args.no_explain:
        explain(wf, recipe, fixed, doc)
        _dump(args.json, doc)

    if not args.no_targets:
        targets = {}
        for name in names:
            res = measure(wf, recipe, {b: target_params(name, b) for b in ("a", "b")})
            for b in ("a", "b"):
                targets[(name, b)] = res[b]
            print(f"  {name} targets done ({time.perf_counter() - t_start:.0f} s)",
                  file=sys.stderr, flush=True)  # fmt: skip
        print(
            "\n### By the surgeon's numbers (the paper's porosity and pore Ø as targets), "
            f"voxel {args.voxel} mm\n"
        )
        print(table_targets(targets), flush=True)
        doc["targets"] = {f"{k[0]}_{k[1]}": v for k, v in targets.items()}

    doc["total_s"] = time.perf_counter() - t_start
    print(f"\ntotal {doc['total_s']:.0f} s")
    print(describe(cpu_check()))
    _dump(args.json, doc)
    return 0


def _dump(path: Path | None, doc: dict) -> None:
    """Write what has been measured so far (a long run keeps its results if stopped)."""
    if path is not None:
        path.write_text(json.dumps(doc, indent=1, default=float) + "\n")


def explain(wf, recipe, fixed: dict, doc: dict) -> None:
    """Measurements behind the rows outside the tolerance."""
    out = {}
    k = doc.get("scale") or scale_factor(fixed, doc["voxel"])
    print("\n### Why rows differ\n")
    if k is not None:
        out["scale"] = k
        print(
            f"* Size: the paper's gyroid and Schwarz P meshes have {k:.1f}x our triangles at "
            f"its voxel (ours scaled as 1/voxel² to {PAPER_VOXEL} mm); a sheet's area is "
            f"proportional to the volume it fills, so the paper's bodies were ~{k:.1f}x ours."
        )

    def off(n: str, b: str) -> bool:
        r = fixed.get((n, b))
        return r is not None and "refused" not in r and not _within(r, PAPER[(n, b)])[2]

    bad_vor = [n for n in ("Vor1", "Vor2") if off(n, "a") or off(n, "b")]
    if k is not None and bad_vor:
        print(
            f"* Voronoi seed density: the paper's counts were seeds in a body {k:.1f}x larger "
            f"than ours, so a lower density. Ours at that density: the random seeds divided "
            f"by {k:.1f} (a box {k:.1f}x larger), the surface seeds by {k ** (2 / 3):.1f} (a "
            f"surface {k ** (2 / 3):.1f}x larger):\n"
        )
        from bonescaffold.porous.api import PorousParams

        variants = [("closed", {})]
        if "boundary" in PorousParams.model_fields:  # the pattern cut at the surface
            variants.append(("open", {"boundary": "open"}))
        print(
            "| scaffold | seeds (random + surface) | boundary | porosity % ours / paper "
            f"| mean pore Ø mm, all pores / pieces ≥ {MIN_PIECE_MM3:g} mm³ / paper |"
        )
        print("|---|---|---|---|---|")
        out["voronoi_scaled"] = {}
        for name in bad_vor:
            c = dict(CONFIGS[name])
            c["n_random"] = int(round(c["n_random"] / k))
            c["n_surface"] = int(round(c["n_surface"] / k ** (2.0 / 3.0)))
            seeds = f"{c['n_random']} + {c['n_surface']}"
            for label, extra in variants:
                res = measure(wf, recipe, {**c, **extra})
                for b in ("a", "b"):
                    r, p = res[b], PAPER[(name, b)]
                    out["voronoi_scaled"][f"{name}_{b}_{label}"] = r
                    if "refused" in r:
                        head = f"| {name}_{b.upper()} | {seeds} | {label}"
                        print(f"{head} | refused: {r['refused']} | |")
                        continue
                    print(
                        f"| {name}_{b.upper()} | {seeds} | {label} | {r['porosity']:.1f} / "
                        f"{p[0]:.2f} | {_f(r['pore_all_mm'])} / {_f(r['pore_all_big_mm'])} / "
                        f"{p[1]:.2f} |",
                        flush=True,
                    )
    rows = [(key, r) for key, r in fixed.items() if "refused" not in r and r.get("split")]
    if rows:
        print(
            "\n* Cut pores: the all-pore mean (the paper's definition) mixes the whole cells' "
            "pores with the smaller ones the body's surface cuts; their share falls as a body "
            f"grows (cut ∝ area ∝ V^(2/3), whole ∝ V). Measured per body; the all-pore "
            f"mean with the counts of a body {_f(k, '.1f', '?')}x larger (same means); and "
            f"the all-pore mean over the pieces of at least {MIN_PIECE_MM3:g} mm³ (the "
            "evaluation leaves out pieces under 8 samples, a floor that falls with the "
            "voxel, so that finer grids count more slivers the surface cuts off):\n"
        )
        print(
            "| scaffold | whole pores: n, mean mm | cut pores: n, mean mm | all pores mm "
            f"| at the paper's size mm | pieces ≥ {MIN_PIECE_MM3:g} mm³ mm | paper mm |"
        )
        print("|---|---|---|---|---|---|---|")
        out["split"] = {}
        for (name, b), r in rows:
            s = r["split"]
            est = None
            if k is not None and s["mean_whole"] is not None and s["mean_cut"] is not None:
                nw, nc = s["n_whole"] * k, s["n_cut"] * k ** (2.0 / 3.0)
                est = (nw * s["mean_whole"] + nc * s["mean_cut"]) / (nw + nc)
            out["split"][f"{name}_{b}"] = {**s, "at_paper_size_mm": est}
            print(
                f"| {name}_{b.upper()} | {s['n_whole']}, {_f(s['mean_whole'])} | "
                f"{s['n_cut']}, {_f(s['mean_cut'])} | {_f(r['pore_all_mm'])} | {_f(est)} | "
                f"{_f(r.get('pore_all_big_mm'))} | {PAPER[(name, b)][1]:.2f} |"
            )
    doc["explain"] = out


if __name__ == "__main__":
    sys.exit(main())
