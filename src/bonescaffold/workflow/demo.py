"""``bonescaffold demo``: the built-in phantom case end to end, and the example recipe."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .recipe import Recipe

#: the demo's lattice spacing (mm): ~17 s warm on 2 cores (0.2 mm, clinical: ~40 s), leaving
#: room for Numba's one-time compilation on a fresh checkout within the two-minute budget
DEMO_VOXEL_MM = 0.3


#: the demo's architectures: a Voronoi body and a gyroid body (paper Table 2 parameters)
DEMO_POROUS = {
    "a": {"architecture": "voronoi", "n_random": 2000, "n_surface": 600, "seed": 1,
          "strut_diameter": 1.0},
    "b": {"architecture": "gyroid", "cell_size": 8.0, "thickness": 1.0},
}  # fmt: skip


def phantom_recipe(
    seed: int = 0, *, two_bodies: bool = True, voxel: float = DEMO_VOXEL_MM, porous: bool = True
):
    """The recipe of the malunited-femur phantom: ROI, a guide curve, one or two approaches
    (antero- and postero-lateral), a flange per body (one flange on body a with one body),
    and (``porous``) a Voronoi body a and a gyroid body b."""
    from ..cases.phantom import malunited_femur

    case = malunited_femur(seed=seed)
    # two bodies: lateral approaches from above and below the long defect (they do not cross)
    approaches = (
        [{"angle_deg": 0.0, "elevation_deg": 35.0}, {"angle_deg": 0.0, "elevation_deg": -35.0}]
        if two_bodies
        else [{}]
    )
    # The phantom's own flange lines lie over bone just beyond the cavity; start each over the
    # cavity's rim so that the plate is fused to its scaffold body (the module checks it).
    lines = np.asarray(case.flange_lines, dtype=np.float64).copy()
    zc = 0.5 * (case.roi_p0[2] + case.roi_p1[2])
    lines[0, 0, 2] = zc + 7.0
    lines[1, 0, 2] = zc - 7.0
    flanges = [
        {"line": lines[0].tolist(), "width": 8.0, "thickness": 1.5, "screw_holes": 2,
         "body": "a"},
        {"line": lines[1].tolist(), "width": 8.0, "thickness": 1.5, "screw_holes": 2,
         "body": "b" if two_bodies else "a"},
    ]  # fmt: skip
    return Recipe.model_validate(
        {
            "input": {"phantom_seed": seed},
            "voxel": voxel,
            "roi": {
                "p0": case.roi_p0.tolist(),
                "p1": case.roi_p1.tolist(),
                "radius": case.roi_radius,
            },
            "cavity": {"n_layers": 24, "convexity": 0.0},
            "guided": {"curves": [case.guide_curve.tolist()], "n_affected": 8},
            "approach": approaches,
            "flange": flanges,
            "clearance_mm": -0.1,
            "porous": {k: v for k, v in DEMO_POROUS.items() if porous and (two_bodies or k == "a")},
        }
    )


def _vec(v) -> str:
    return "[" + ", ".join(f"{float(x):.4g}" for x in v) + "]"


def example_recipe_text(seed: int = 0, *, two_bodies: bool = True) -> str:
    """A commented recipe for the phantom (what ``bonescaffold recipe init`` writes)."""
    r = phantom_recipe(seed, two_bodies=two_bodies)
    curve = ",\n    ".join(_vec(p) for p in r.guided.curves[0])
    out = [
        "# bonescaffold recipe: every design decision of a scaffold, in millimetres and degrees.",
        "# Run it with `bonescaffold run THIS.toml --out DIR`; DIR/recipe.toml replays it exactly.",
        "",
        "# Lattice spacing of every level set (mm). 0.4 drafts fast; 0.2 is clinical resolution.",
        f"voxel = {r.voxel}",
        "# Offset of the solid scaffold to compensate the printer (mm, < 0 shrinks; paper: -0.1).",
        f"clearance_mm = {r.clearance_mm}",
        "",
        "[input]",
        '# One of: mesh = "bone.stl" (STL/OBJ/PLY/3MF, mm), volume = "seg.nii.gz" with',
        "# labels = [1] or threshold = 250 (HU), or the built-in phantom:",
        f"phantom_seed = {seed}",
        "",
        "[roi]  # the ROI cylinder over the defect: axis end points and radius (mm)",
        f"p0 = {_vec(r.roi.p0)}",
        f"p1 = {_vec(r.roi.p1)}",
        f"radius = {r.roi.radius}",
        "",
        "[cavity]",
        "n_layers = 24    # cutting planes between the cylinder's caps",
        "convexity = 0.0  # 0 = convex hull of each section ... 1 = tight to the bone",
        "",
        "[guided]  # guide curves the envelope must reach (world mm polylines)",
        "n_affected = 8   # contour vertices pulled either side of each crossing",
        f"curves = [[\n    {curve},\n]]",
        "",
        "# One [[approach]] per scaffold body (one or two). angle_deg: 0..360 about the ROI axis,",
        "# 0 = world +x projected normal to the axis; the scaffold travels toward the axis.",
    ]
    for ap in r.approach:
        out += [
            "[[approach]]",
            f"angle_deg = {ap.angle_deg}",
            f"elevation_deg = {ap.elevation_deg}",
        ]
    if len(r.approach) == 2:
        out += [
            "",
            "[split]  # the plane between the two bodies, bisecting the approaches",
            "offset_mm = 0.0",
            "rotation_deg = 0.0",
            "tilt_deg = 0.0",
        ]
    for f in r.flange:
        out += [
            "",
            "[[flange]]  # a line placed loosely over the bone; the plate is projected onto it",
            f"line = [{_vec(f.line[0])}, {_vec(f.line[1])}]",
            f'body = "{f.body}"',
            f"width = {f.width}",
            f"thickness = {f.thickness}",
            f"profile = {_vec(f.profile)}  # Bezier control values of the width along the line",
            f"screw_holes = {f.screw_holes}",
            f"screw_diameter = {f.screw_diameter}",
            f"root = {f.root}  # solid depth into the scaffold under the plate",
        ]
    for name, pp in r.porous.items():
        out += ["", f"[porous.{name}]  # architecture of body {name}"]
        for k, v in pp.model_dump(exclude_none=True, exclude_defaults=False).items():
            if k == "grading" or (
                k in ("n_random", "n_surface", "seed") and pp.architecture != "voronoi"
            ):
                continue
            out.append(f"{k} = " + (f'"{v}"' if isinstance(v, str) else f"{v}"))
    out += [
        "",
        "[evaluation]",
        "nozzle_mm = 0.4  # warn when a strut or wall is thinner than the printer's nozzle",
        "",
        "[export]",
        'format = "stl"     # stl, 3mf or both',
        "adaptivity = 0.0   # 0..1: fewer triangles on flat regions",
        "min_edge_mm = 0.001",
        "",
    ]
    return "\n".join(out)


def _table(rows: list[tuple], header: tuple) -> str:
    cols = list(zip(header, *rows, strict=True))
    widths = [max(len(str(c)) for c in col) for col in cols]
    line = "  ".join(f"{h:<{w}}" for h, w in zip(header, widths, strict=True))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(f"{str(c):<{w}}" for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(out)


def run_demo(out: Path, voxel: float | None = None, quiet: bool = False) -> int:
    from .run import run_recipe

    return run_recipe(phantom_recipe(voxel=voxel or DEMO_VOXEL_MM), out, quiet=quiet)


def print_summary(report: dict, out: Path, seconds: float) -> None:
    rows = []
    for name, b in report["bodies"].items():
        pd = b.get("pore_diameter_mm") or {}
        rows.append(
            (
                name,
                b.get("architecture", "solid"),
                f"{b['solid_volume_mm3']:.0f}",
                f"{100 * b['porosity']:.1f}" if b.get("porosity") is not None else "-",
                f"{pd['mean']:.2f}" if pd.get("n") else "-",
                f"{b['triangles']:,}",
                "yes" if b["printability"]["printable"] else "NO",
                f"{b['insertion_max_overlap_mm3']:.3f}",
            )
        )
    head = ("body", "architecture", "solid mm3", "porosity %", "pore mm", "triangles",
            "printable", "max overlap mm3")  # fmt: skip
    print(_table(rows, head))
    print(f"insertion order: {' then '.join(report['order'])}")
    for w in report.get("warnings", []):
        print(f"warning: {w}")
    print(f"outputs in {out}/ ({seconds:.1f} s); open {out}/report.html")
