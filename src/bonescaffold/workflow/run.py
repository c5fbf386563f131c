"""Run a recipe and write the output folder (the contract other tools read).

``DIR/bone.stl``, ``DIR/solid_<body>.stl`` (and ``.3mf``), ``DIR/insertion.json``,
``DIR/sections/*.png``, ``DIR/recipe.toml``; meshes are written only after the printability
checker passed them. A run writes all of them into a staging folder inside DIR first and
moves them into place only when every one is complete, so an interrupted or failed run (a
kill, a full disk) leaves the previous outputs as they were.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..atomic import staged_folder, write_text_atomic
from ..errors import BonescaffoldError
from ..runtime import tune_allocation
from .graph import Graph
from .recipe import Recipe, sha256_file, write_recipe
from .stages import build_stages


def versions() -> dict[str, str]:
    import numba
    import scipy
    import skimage

    return {
        "bonescaffold": __version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "scikit-image": skimage.__version__,
        "python": sys.version.split()[0],
    }


def resolve_input(recipe: Recipe) -> Recipe:
    """Record the input file's SHA-256 (refuse a recipe whose recorded hash no longer matches)."""
    src = recipe.input.mesh or recipe.input.volume
    if src is None:
        return recipe
    digest = sha256_file(src)
    if recipe.input.sha256 is not None and recipe.input.sha256 != digest:
        raise BonescaffoldError(
            f"input file changed since the recipe was written (sha256 {digest[:12]}… ≠ recorded "
            f"{recipe.input.sha256[:12]}…)",
            src,
        )
    return recipe.model_copy(update={"input": recipe.input.model_copy(update={"sha256": digest})})


@dataclass
class Workflow:
    """A recipe over the stage graph: ``Workflow(recipe).solid()`` etc. for apps and scripts."""

    recipe: Recipe
    cache_dir: Path | None = None
    graph: Graph = field(init=False)

    def __post_init__(self) -> None:
        tune_allocation()  # the workflow allocates hundreds of large grids
        self.recipe = resolve_input(self.recipe)
        self.graph = Graph(build_stages(self.recipe), self.recipe, self.cache_dir)

    def edit(self, recipe: Recipe) -> Workflow:
        """The same caches for an edited recipe: only what depends on the edit re-runs."""
        new = Workflow.__new__(Workflow)
        new.recipe = resolve_input(recipe)
        new.cache_dir = self.cache_dir
        new.graph = self.graph.with_recipe(new.recipe)
        new.graph.stages = build_stages(new.recipe)
        new.graph._keys = {}
        return new

    def get(self, stage: str):
        return self.graph.get(stage)

    def warm_up(self, max_bytes: int | None = None) -> float:
        """Prepare this process for a session of edits; returns the seconds it took.

        Maps the memory the result cache may still grow by (its budget minus what it holds,
        at most ``max_bytes``, default 1.5 GiB) once, now, so that the edits to come do not
        pay for first-touch page faults (see :func:`bonescaffold.runtime.prefault`). Call it
        after the first run, when the surgeon starts editing; a one-shot run has no use for
        it.
        """
        from ..runtime import prefault

        cap = int(1.5 * 2**30) if max_bytes is None else int(max_bytes)
        mem = self.graph.memory
        return prefault(min(max(mem.budget - mem.nbytes, 0), cap))

    def solid(self):
        return self.get("solids")

    def insertion(self):
        return self.get("insertion")


#: moved into DIR after the meshes and images: a reader that sees a new report or recipe sees
#: the outputs they describe
_WRITTEN_LAST = ("report.json", "report.html", "recipe.toml")


def write_outputs(wf: Workflow, out: Path, *, sections: bool = True) -> dict:
    """Compute what is missing and write the output folder; returns the report dict.

    Everything is written into a staging folder in ``out`` and replaces the previous files
    only once complete (:func:`bonescaffold.atomic.staged_folder`); staging folders of killed
    runs are removed. A full disk raises :class:`bonescaffold.atomic.DiskFullError`.
    """
    out = Path(out)
    r = wf.recipe
    protect = tuple(p for p in (r.input.mesh, r.input.volume) if p)
    with staged_folder(out, protect=protect, last=_WRITTEN_LAST) as stage:
        return _write_all(wf, stage, protect, sections=sections)


def failed_checks(rep: dict) -> list[str]:
    """What made a checker report (its dict) not printable, in words."""
    out = [k for k in ("closed", "oriented") if not rep[k]]
    for k in ("non_manifold_edges", "non_manifold_vertices", "degenerate_faces",
              "duplicate_faces", "self_intersecting_faces"):  # fmt: skip
        if rep[k]:
            out.append(f"{rep[k]} {k.replace('_', ' ')}")
    if rep.get("max_shells") is not None and rep["shells"] > rep["max_shells"]:
        out.append(f"{rep['shells']} shells, at most {rep['max_shells']} allowed")
    if rep["volume_mm3"] <= 0:
        out.append("no positive volume")
    return out or ["unknown"]


def _write_all(wf: Workflow, out: Path, protect: tuple, *, sections: bool) -> dict:
    """Compute what is missing and write every output file into the folder ``out``."""
    from ..mesh.io import write_mesh

    r = wf.recipe
    bodies = wf.get("bodies")
    solids = wf.get("solids")
    ins = wf.get("insertion")
    # file stem -> the stage that makes the mesh; its check is a stage too (cached with it)
    stage_of = {"bone": "bone_out_mesh", **{f"solid_{b}": f"solid_mesh_{b}" for b in r.bodies}}
    porous = {b: r.porous[b].architecture for b in r.bodies if b in r.porous}
    for b, arch in porous.items():
        stage_of[f"porous_{b}_{arch}"] = f"porous_mesh_{b}"
    named = {stem: wf.get(st) for stem, st in stage_of.items()}
    evaluation = wf.get("evaluation") if porous else {}
    fmts = ["stl", "3mf"] if r.export.format == "both" else [r.export.format]
    reports = {}
    for stem, mesh in named.items():
        rep = wf.get(f"check_{stage_of[stem]}")
        if not rep["printable"]:  # never hand the printing lab a mesh we cannot vouch for
            raise BonescaffoldError(
                f"internal error: {stem} mesh failed the printability check "
                f"({', '.join(failed_checks(rep))}); nothing written"
            )
        reports[stem] = rep
        for fmt in fmts:
            write_mesh(mesh, out / f"{stem}.{fmt}", protect=protect, min_edge=r.export.min_edge_mm)
    doc = {
        "order": bodies.order,
        "bodies": {
            name: {
                **ins[name].to_dict(),
                "direction": [float(x) for x in bodies.directions[name]],
            }
            for name in bodies.order
        },
    }
    write_text_atomic(out / "insertion.json", json.dumps(doc, indent=2) + "\n")
    report = _report_doc(wf, bodies, ins, named, reports, evaluation)
    images = {}
    if sections:
        images.update(_write_sections(out / "sections", wf, bodies, solids, ins))
    images.update(_renders(named, porous))
    images.update(_histograms(evaluation))
    from ..evaluate.report import write_report

    write_report(out, report, images=images, params=_param_rows(r))
    write_recipe(r, out / "recipe.toml", versions=versions())
    return report


def _report_doc(wf, bodies, ins, named, reports, evaluation) -> dict:
    r = wf.recipe
    warn = []
    out = {}
    # fill left out to keep each body one piece: pieces its approach reaches only detached
    # from the rest, and what the clearance or a flange detaches
    islands = {
        name: float(bodies.islands_mm3.get(name, 0.0)) + wf.get(f"solid_{name}").islands_mm3
        for name in r.bodies
    }
    for name, v in islands.items():
        if v >= 1.0:
            warn.append(
                f"body {name}: {v:.1f} mm³ of the fill was left out as loose pieces (the body "
                "is kept in one piece); change its approach"
                + (" or the split" if len(r.bodies) == 2 else "")
                + " to reach them from the body"
            )
    for name in r.bodies:
        stem = f"porous_{name}_{r.porous[name].architecture}" if name in r.porous else None
        main = named[stem] if stem else named[f"solid_{name}"]
        rep = reports[stem or f"solid_{name}"]
        b = {
            "volume_mm3": float(main.volume),
            "solid_volume_mm3": float(named[f"solid_{name}"].volume),
            "triangles": main.n_faces,
            "edge_length_mm": rep["edge_length_mm"],
            "printability": rep,
            "insertion_max_overlap_mm3": ins[name].max_overlap_mm3,
            "islands_mm3": islands[name],
            "porosity": None,
            "pore_diameter_mm": None,
            "interconnectivity": None,
        }
        ev = evaluation.get(name)
        if ev is not None:
            bins = r.evaluation.histogram_bins
            stats = ev["pores"]
            b.update(
                architecture=ev["architecture"],
                porosity=ev["porosity"],
                porosity_field=ev["porosity_field"],
                size_mm=ev["size_mm"],
                pore_diameter_mm=stats.summary(bins=bins),
                pore_diameter_whole_cells_mm=ev["pore_diameter_whole_cells_mm"],
                inscribed_diameter_mm=stats.summary(stats.inscribed_diameter_mm, bins=bins),
                interconnectivity=ev["interconnectivity"],
                closed_pores=ev["closed_pores"],
                closed_pore_volume_mm3=ev["closed_pore_volume_mm3"],
                **{"specific_surface_mm-1": ev["specific_surface_mm-1"]},
                min_thickness_mm=ev["min_thickness_mm"],
                min_thickness_at_surface_mm=ev["min_thickness_at_surface_mm"],
                median_thickness_mm=ev["median_thickness_mm"],
            )
            if ev["porosity"] < 0.01:
                warn.append(
                    f"body {name}: the {ev['architecture']} pattern leaves no pore open "
                    f"(porosity {ev['porosity']:.3f}: the body is thinner than its cells, whose "
                    f"walls seal them); use a smaller porous.{name}.cell_size or thinner walls"
                )
            if ev["min_thickness_mm"] < r.evaluation.nozzle_mm:
                warn.append(
                    f"body {name}: thinnest strut/wall {ev['min_thickness_mm']:.2f} mm (1st "
                    f"percentile, inside the scaffold) is below the {r.evaluation.nozzle_mm} mm "
                    "nozzle"
                )
        out[name] = b
    timings = {k: round(v, 3) for k, v in wf.graph.timings.items()}
    return {
        "order": bodies.order,
        "bodies": out,
        "meshes": reports,
        "timings_s": timings,
        "warnings": warn,
    }


def _param_rows(r: Recipe) -> dict:
    rows = {"voxel (mm)": r.voxel, "ROI": r.roi.model_dump(), "cavity": r.cavity.model_dump()}
    rows["guide curves"] = len(r.guided.curves)
    for name, ap in zip(r.bodies, r.approach, strict=True):
        rows[f"approach {name}"] = ap.model_dump()
    for i, f in enumerate(r.flange):
        rows[f"flange {i}"] = {k: v for k, v in f.model_dump().items() if k != "line"}
    rows["clearance (mm)"] = r.clearance_mm
    for name, pp in r.porous.items():
        rows[f"porous {name}"] = pp.model_dump(exclude_none=True)
    rows["export"] = r.export.model_dump()
    return rows


def _renders(named: dict, porous: dict) -> dict[str, bytes]:
    from ..evaluate.render import png_bytes, render

    bone = (named["bone"], (0.86, 0.79, 0.63))
    colours = {"a": (0.23, 0.48, 0.84), "b": (0.18, 0.67, 0.42)}
    solids = [(m, colours.get(k[6:], (0.7, 0.3, 0.3))) for k, m in named.items()
              if k.startswith("solid_")]  # fmt: skip
    images = {
        "bone with the solid scaffold(s) in place": png_bytes(
            render([bone, *solids], view=(-1.0, 0.35, -0.25))
        )
    }
    for b, arch in porous.items():
        m = named[f"porous_{b}_{arch}"]
        images[f"porous scaffold {b}: {arch}"] = png_bytes(
            render([(m, colours.get(b, (0.6, 0.6, 0.6)))], view=(-1.0, 0.35, -0.25))
        )
    return images


def _histograms(evaluation: dict) -> dict[str, bytes]:
    if not evaluation:
        return {}
    from ..evaluate.report import histogram_png

    eff = {k: v["pores"].effective_diameter_mm for k, v in evaluation.items()}
    ins = {k: v["pores"].inscribed_diameter_mm for k, v in evaluation.items()}
    return {
        "effective pore diameter (equal-volume sphere)": histogram_png(eff, "diameter (mm)"),
        "largest inscribed sphere per pore": histogram_png(ins, "diameter (mm)"),
    }


def _write_sections(folder: Path, wf: Workflow, bodies, solids, ins) -> dict[str, bytes]:
    """Sections through the ROI axis along each approach, at three steps of its insertion,
    with the bodies inserted before it already seated (paper Fig. 8A)."""
    from ..evaluate.insertion import section_image

    r = wf.recipe
    bone = wf.get("bone")
    centre = 0.5 * (np.asarray(r.roi.p0) + np.asarray(r.roi.p1))
    images = {}
    for i, name in enumerate(bodies.order):
        d = bodies.directions[name]
        normal = np.cross(r.roi.axis, d)  # the plane holds the axis and the approach
        start = float(ins[name].travel_mm[0])
        for label, frac in (("start", 0.5), ("half", 0.15), ("seated", 0.0)):
            shown = {k: (solids.solids[k], bodies.directions[k], 0.0) for k in bodies.order[:i]}
            shown[name] = (solids.solids[name], d, frac * start)
            path = folder / f"body_{name}_{label}.png"
            title = f"body {name}: {frac * start:.1f} mm before seated"
            section_image(path, bone, shown, centre, normal, title=title)
            images[f"section, {title}"] = path.read_bytes()
    return images


@dataclass(frozen=True)
class RunResult:
    """What :func:`run_recipe` wrote: the report (as in ``report.json``), where, how long."""

    report: dict
    out: Path
    seconds: float


def run_recipe(
    recipe: Recipe,
    out: Path,
    *,
    cache: bool = True,
    on_start: Callable[[str], None] | None = None,
    on_done: Callable[[str, float], None] | None = None,
) -> RunResult:
    """``bonescaffold run``: compute (reusing the stage cache in ``out/.cache`` unless
    ``cache`` is False) and write the output folder.

    ``on_start(stage)`` and ``on_done(stage, seconds)`` are told of each stage computed (not of
    those the cache holds).
    """
    import time

    t0 = time.perf_counter()
    out = Path(out)
    wf = Workflow(recipe, cache_dir=out / ".cache" if cache else None)
    wf.graph.on_start, wf.graph.on_done = on_start, on_done
    report = write_outputs(wf, out)
    return RunResult(report, out, time.perf_counter() - t0)
