"""``bonescaffold demo``: the built-in cases as recipes (the phantom, the femur malunion), run
end to end, and the example recipe."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import ValidationError

from ..cases.femur_malunion import N_LAYERS, MalunionCase, femur_malunion
from ..errors import InputError, ParameterError
from .recipe import Recipe
from .run import RunResult, run_recipe

#: the demo's lattice spacing (mm): coarser than a clinical 0.2 mm, so that the built-in case
#: runs end to end in seconds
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


def run_demo(out: Path, voxel: float | None = None, **hooks) -> RunResult:
    """``bonescaffold demo``: the phantom recipe at the demo's voxel (or ``voxel``) into
    ``out``; ``hooks`` are :func:`~bonescaffold.workflow.run.run_recipe`'s progress hooks."""
    return run_recipe(phantom_recipe(voxel=voxel or DEMO_VOXEL_MM), out, **hooks)


# ------------------------------------------------------------------------------------------
# the design
# ------------------------------------------------------------------------------------------
def femur_recipe(
    mesh_path: str | Path,
    seed: int = 0,
    *,
    voxel: float = 0.3,
    porous: dict | None = None,
    case: MalunionCase | None = None,
):
    """The two-body design of the case as a :class:`~bonescaffold.workflow.recipe.Recipe`:
    its ROI, one approach per defect (body A lateral, body B anterior, both normal to the
    shaft), the default split plane, a flange per body (8 mm wide, 1.5 mm thick, two screw
    holes), :data:`N_LAYERS` cavity planes, clearance −0.1 mm (paper section 2.4), and the
    architectures ``porous`` (``{"a": {...}, "b": {...}}`` as ``[porous.a]``/``[porous.b]``
    tables; default none: solid bodies).

    ``mesh_path`` is the case's bone mesh as written (:meth:`MalunionCase.mesh`, the same
    ``seed``); ``case`` the case already built, to save building it again.

    Raises
    ------
    ParameterError
        A value the recipe refuses (``voxel``, a ``porous`` key), naming the key.
    """

    if not Path(mesh_path).is_file():
        raise InputError("the case's bone mesh is not there: write case.mesh() first", mesh_path)
    c = femur_malunion(seed) if case is None else case
    flanges = [
        {"line": c.flange_lines[i].tolist(), "width": 8.0, "thickness": 1.5, "screw_holes": 2,
         "body": body}
        for i, body in enumerate(("a", "b"))
    ]  # fmt: skip
    data = {
        "input": {"mesh": str(mesh_path)},
        "voxel": voxel,
        "roi": {"p0": c.roi_p0.tolist(), "p1": c.roi_p1.tolist(), "radius": c.roi_radius},
        "cavity": {"n_layers": N_LAYERS, "convexity": 0.0},
        "approach": [{"angle_deg": a, "elevation_deg": e} for a, e in c.approaches],
        "flange": flanges,
        "clearance_mm": -0.1,
        "porous": porous or {},
    }
    try:
        return Recipe.model_validate(data)
    except ValidationError as exc:
        e = exc.errors()[0]
        key = ".".join(str(p) for p in e["loc"]) or "(recipe)"
        msg = e["msg"].removeprefix("Value error, ")
        raise ParameterError(f"key {key}: {msg}") from exc


def case_mesh_path(out: str | Path, seed: int = 0) -> Path:
    """Where :func:`run_femur_demo` writes the case's bone mesh in its output folder."""
    return Path(out) / f"femur_malunion_seed{int(seed)}.stl"


def run_femur_demo(
    out: str | Path, voxel: float | None = None, seed: int = 0, **hooks
) -> RunResult:
    """``bonescaffold demo --case femur``: write the case's bone mesh into ``out`` and run its
    two-body recipe there (the demo's architectures: a Voronoi body A and a gyroid body B, at
    the demo's voxel unless ``voxel`` is given). The mesh is byte-identical on every run, so
    the stage cache in ``out/.cache`` (keyed by the input's SHA-256) stays valid."""
    from ..mesh.io import write_mesh
    from .recipe import check_resources

    case = femur_malunion(seed)
    path = case_mesh_path(out, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_mesh(case.mesh(), path)
    recipe = femur_recipe(path, seed, voxel=voxel or DEMO_VOXEL_MM, porous=DEMO_POROUS, case=case)
    check_resources(recipe)
    return run_recipe(recipe, Path(out), **hooks)
