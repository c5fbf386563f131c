"""The workflow's stages in order (paper Fig. 2), each a pure function of its parameters and
upstream results; :func:`build_stages` wires them into a :class:`~.graph.Graph`.

Stage parameters are exactly what the stage reads from the recipe, so an edit re-runs only the
stages that read it and those downstream (e.g. a flange edit: flanges → solids → meshes →
insertion; nothing before).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..design import approach as approach_mod
from ..design import cavity_fill, flanges, split
from ..design.finish import FinishedBody, finish_body
from ..design.frame import Cylinder, Frame
from ..design.roi import isolate_roi
from ..design.split import GAP_VOXELS
from ..errors import ParameterError
from ..kernel import composite
from ..kernel.levelset import LevelSet, resize
from ..kernel.single_shell import single_shell
from ..kernel.sweep import sweep
from .graph import Stage
from .recipe import BONE_MARGIN_MM, Recipe


@dataclass
class Bodies:
    """Solid bodies (before flanges and clearance) and how each goes in."""

    solids: dict[str, LevelSet]
    directions: dict[str, np.ndarray]
    order: list[str]
    plane: split.SplitPlane | None
    #: volume (mm³) of the pieces of each body's reach not connected to its largest piece,
    #: left out so that the body is one piece (no loose part in the wound)
    islands_mm3: dict[str, float] = field(default_factory=dict)


@dataclass
class Solids:
    """Final solid scaffold per body (flanges fused, clearance applied) + regions kept solid."""

    solids: dict[str, LevelSet]
    flange_regions: dict[str, LevelSet | None]
    flanges: dict[str, list[flanges.Flange]]


# stage functions --------------------------------------------------------------------------
def load_bone_mesh(p: dict):
    """The input bone as a mesh (None for a label volume)."""
    if p["phantom_seed"] is not None:
        from ..cases.phantom import malunited_femur

        return malunited_femur(seed=p["phantom_seed"]).mesh()
    if p["mesh"] is not None:
        from ..mesh.io import read_mesh

        return read_mesh(p["mesh"], units=p["units"])
    return None


def bone_levelset(p: dict, mesh) -> LevelSet:
    """The bone's level set around the ROI cylinder (the ROI plus a corridor margin).

    A mesh is rasterised on that box only (bit-identical to rasterising the whole bone and
    cropping, see :func:`~..kernel.mesh_to_volume.mesh_to_levelset`); a label volume is
    converted whole and cropped.
    """
    cyl = Cylinder(**p["roi"])
    voxel = p["voxel"]
    lo, hi = cyl.bounds()
    lo, hi = lo - BONE_MARGIN_MM, hi + BONE_MARGIN_MM
    if mesh is not None:
        from ..kernel.levelset import DEFAULT_BAND_VOXELS, index_box, validate_voxel
        from ..kernel.mesh_to_volume import mesh_to_levelset

        h = validate_voxel(voxel)
        band = DEFAULT_BAND_VOXELS * h  # mesh_to_levelset's default band
        keep = index_box(lo, hi, h, pad_mm=band + h)  # the box of LevelSet.around(lo, hi, h, band)
        return mesh_to_levelset(mesh, h, band, box=keep, path=p["mesh"])
    from ..design.label_volume import label_volume_to_levelset

    ls = label_volume_to_levelset(
        p["volume"], labels=p["labels"], threshold=p["threshold"], voxel=voxel
    )
    keep = LevelSet.around(lo, hi, voxel, ls.band)
    return resize(ls, keep.offset, keep.shape)


def roi_stage(p: dict, bone: LevelSet, mesh=None) -> LevelSet:
    """The bone inside the ROI cylinder; refuses a cylinder that meets no bone, saying where
    the bone is (the input mesh's extent when given, else the bone near the cylinder)."""
    bounds = None if mesh is None else (mesh.vertices.min(axis=0), mesh.vertices.max(axis=0))
    return isolate_roi(bone, Cylinder(**p["roi"]), bone_bounds=bounds)


def sections_stage(p: dict, bone: LevelSet, roi: LevelSet | None = None):
    """The base planes' bone sections and hulls: independent of the guide curves, so a guide
    edit does not re-run it."""
    return cavity_fill.compute_sections(bone, Cylinder(**p["roi"]), p["n_layers"])


def guide_sections_stage(p: dict, sections, bone: LevelSet):
    """The base sections plus one at every guide-curve vertex: independent of the convexity,
    so a convexity edit does not re-run it."""
    layers, frame, gu, gv = sections
    cyl = Cylinder(**p["roi"])
    guides = cavity_fill.GuidedFillParams(**p["guided"])
    return cavity_fill.add_guide_planes(layers, bone, cyl, frame, gu, gv, guides), frame, gu, gv


def envelope_stage(p: dict, sections) -> LevelSet:
    """The fill (hulls pulled toward the bone by the convexity, the guide curves' pull) and
    the loft."""
    layers, frame, gu, gv = sections
    cyl = Cylinder(**p["roi"])
    guides = cavity_fill.GuidedFillParams(**p["guided"])
    if p["convexity"] != 0.0:  # the guide planes' bone fields, kept on the cached sections
        cavity_fill.keep_bone_far(layers, gu, gv)
    layers = [replace(la, fill=None) for la in layers]  # never touch their fills
    cavity_fill.apply_fill(layers, gu, gv, frame, p["convexity"], guides)
    return cavity_fill.loft(layers, frame, gu, gv, cyl, p["voxel"], p["band"])


def _cylinder_box(p: dict, band: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The index box of ``LevelSet.around`` the ROI cylinder (no grid allocated)."""
    from ..kernel.levelset import index_box

    lo, hi = Cylinder(**p["roi"]).bounds()
    return index_box(lo, hi, p["voxel"], pad_mm=band + p["voxel"])


def shadow_stage(p: dict, bone: LevelSet) -> LevelSet:
    return approach_mod.shadow(bone, np.asarray(p["direction"]), _cylinder_box(p, bone.band))


def bodies_stage(p: dict, envelope: LevelSet, bone: LevelSet, *shadows: LevelSet) -> Bodies:
    dirs = {k: np.asarray(d) for k, d in p["directions"].items()}
    if len(dirs) == 1:
        solid = approach_mod.reach(envelope, shadows[0], np.pi / 6.0)
        islands = {"a": _one_piece(solid)}
        _refuse_empty({"a": solid})
        return Bodies({"a": composite.crop_to_inside(solid)}, dirs, ["a"], None, islands)
    cyl = Cylinder(**p["roi"])
    centre = 0.5 * (np.asarray(cyl.p0) + np.asarray(cyl.p1))
    plane = split.split_plane(
        cyl.frame(), centre, dirs["a"], dirs["b"], split.SplitPlaneParams(**p["split"])
    )
    two = split.split_bodies(
        envelope, bone, dirs["a"], dirs["b"], plane, shadows={"a": shadows[0], "b": shadows[1]}
    )
    islands = {k: _one_piece(v) for k, v in two.bodies.items()}
    _refuse_empty(two.bodies)
    # cropped: every later step (flanges, clearance, porous, insertion) scales with the box
    cropped = {k: composite.crop_to_inside(v) for k, v in two.bodies.items()}
    return Bodies(cropped, two.directions, two.order, plane, islands)


#: a body smaller than this across (mm) is a fragment, not a part to print and place
MIN_BODY_MM = 2.0


def _extent_mm(ls: LevelSet) -> float:
    """Largest extent (mm) of a level set's inside samples (0 when empty)."""
    box = ls.index_bounds()
    return 0.0 if box is None else float(np.max(box[1] - box[0] - 1)) * ls.voxel


def _refuse_empty(bodies: dict[str, LevelSet]) -> None:
    """A body its approach reaches nothing (or only a fragment) of is refused, naming the
    approach to change."""
    for name, ls in sorted(bodies.items()):
        i = "ab".index(name)
        size = _extent_mm(ls)
        if size < MIN_BODY_MM:
            what = "empty" if ls.is_empty else f"only {size:.2g} mm across"
            raise ParameterError(
                f"key approach.{i}: body {name} is {what}: along this approach the bone hides "
                "(nearly) all of the fill, or the other body takes it; change approach."
                f"{i}.angle_deg / elevation_deg, or the split"
            )


def _one_piece(body: LevelSet) -> float:
    """Keep ``body``'s largest piece (in place); the volume (mm³) of what was left out."""
    return single_shell(body).island_samples * float(body.voxel) ** 3


def flange_stage(
    p: dict, bone: LevelSet, bodies: Bodies, shadow: LevelSet, prev=None
) -> flanges.Flange:
    """One flange on bone ∪ bodies, trimmed by its body's shadow over the whole plate; the
    previous flange itself when the edit did not reach what it is built from."""
    fp = flanges.FlangeParams(**p["flange"])
    support = flanges.support_surface(bone, *bodies.solids.values())
    sh = approach_mod.Shadow(shadow, bone, bodies.directions[fp.body])
    base = None if prev is None else (prev.uncut or prev)
    built = flanges.build_flange(fp, support, bodies.solids[fp.body], shadow=sh, prev=base)
    return _clear_of_other_body(built, fp, bodies)


def _clear_of_other_body(f: flanges.Flange, fp, bodies: Bodies) -> flanges.Flange:
    """With two bodies, cut a flange clear of the other body's way in (``GAP_VOXELS`` apart, as
    the split keeps the bodies): a plate of the body seated first must not lie in the path of
    the one inserted after it, and a plate of the later body must not run into the first on
    its way in. (Each plate is already clear of the bone along its own body's path.)"""
    if len(bodies.order) < 2:
        return f
    first, later = bodies.order
    me = fp.body
    other = later if me == first else first
    d = bodies.directions[later]
    # the later body's path: it swept back along -d; the first body as the later one sees it:
    # swept along d (what the later body's plate, travelling along d, must stay out of)
    way = -d if me == first else d
    h = f.plate.voxel
    gap = np.float32(GAP_VOXELS * h)

    def cut(ls: LevelSet) -> LevelSet:
        x = sweep(bodies.solids[other], way, box=(ls.offset, ls.shape))
        out = ls.copy()
        np.maximum(out.values, gap - x.values, out=out.values)
        return out

    plate = cut(f.plate)
    if plate.is_empty:
        raise ParameterError(
            f"the plate lies in body {later}'s way in (body {first} is seated first); move "
            "the line off the other body's side",
            key="line",
        )
    return replace(f, plate=plate, solid_region=cut(f.solid_region), reads=None, uncut=f)


def solid_body_stage(p: dict, bodies: Bodies, *flange_list, prev=None) -> FinishedBody:
    """One body finished (flanges fused, clearance, one shell); patched on flange edits."""
    out = finish_body(bodies.solids[p["body"]], list(flange_list), p["clearance_mm"], prev=prev)
    if _extent_mm(out.solid) < MIN_BODY_MM:
        raise ParameterError(
            f"key clearance_mm: body {p['body']} is (nearly) empty after a clearance of "
            f"{p['clearance_mm']} mm (it is thinner than twice that); use a smaller clearance"
        )
    return out


def solids_stage(p: dict, *finished: FinishedBody) -> Solids:
    names = p["bodies"]
    by_name = dict(zip(names, finished, strict=True))
    return Solids(
        {k: f.solid for k, f in by_name.items()},
        {k: f.region for k, f in by_name.items()},
        {k: list(f.flanges) for k, f in by_name.items()},
    )


def _mesh(ls: LevelSet, p: dict):
    """A body's mesh as the files store it (float32 coordinates), so that its check is the
    check of what prints.

    With ``adaptivity`` > 0 the decimated surface strays up to the decimator's tolerance
    either side of the one it contours; the body is contoured that much inside its level set,
    so that its mesh never grows past the designed surface: the clearance to the bone and to
    the other body stays what the recipe says, or more (and struts and walls are thinner by
    twice the tolerance: ``adaptivity**2 * voxel`` each side)."""
    from ..kernel.volume_to_mesh import levelset_to_mesh
    from ..mesh.io import as_stored

    a = p["adaptivity"]
    if a > 0:
        ls, tol = _inside_by_decimation_tolerance(ls, a)
        single_shell(ls)  # the offset can cut thin necks
        if _extent_mm(ls) < MIN_BODY_MM:
            raise ParameterError(
                f"the body is (nearly all) thinner than twice the decimation tolerance "
                f"({tol:.2g} mm at adaptivity {a:g}): lower export.adaptivity",
                key="adaptivity",
            )
    return as_stored(levelset_to_mesh(ls, adaptivity=a, min_edge=p["min_edge_mm"]))


def _inside_by_decimation_tolerance(ls: LevelSet, adaptivity: float) -> tuple[LevelSet, float]:
    """``ls`` offset inward by the decimator's tolerance at ``adaptivity`` (a new grid), and
    that tolerance (mm): what a body is contoured at so that its decimated mesh stays inside
    the designed surface (see :func:`_mesh`)."""
    from ..kernel.decimate import tolerance

    tol = np.float32(tolerance(adaptivity, ls.voxel, ls.band, 0.0))
    return ls.with_values(ls.values + tol), float(tol)


def mesh_roi_stage(p: dict, bone: LevelSet):
    """The host bone around the ROI (cylinder box + margin), closed where the box cuts it:
    never decimated, as it is the reference the bodies' fit and insertion are judged by."""
    return _mesh(bone, {**p, "adaptivity": 0.0})


def mesh_solid_stage(p: dict, finished: FinishedBody):
    return _mesh(finished.solid, p)


def check_stage(p: dict, mesh) -> dict:
    """The printability checker's report (its stable keys) of one output mesh: a scaffold
    body must be one shell; every edge at least the export's minimum edge."""
    from ..mesh.check import check_mesh

    return check_mesh(mesh, min_edge_tol=p["min_edge_mm"], max_shells=p["max_shells"]).to_dict()


def collect_stage(p: dict, *results) -> dict:
    """The per-body results of one kind as a dict by body name."""
    return dict(zip(p["bodies"], results, strict=True))


def insertion_stage(p: dict, bone: LevelSet, bodies: Bodies, solids: Solids) -> dict:
    """Per body, in insertion order: overlap with the bone and the bodies already seated."""
    from ..evaluate.insertion import insertion_overlap

    out, seated = {}, bone
    for k, name in enumerate(bodies.order):
        res = insertion_overlap(
            solids.solids[name], seated, bodies.directions[name], n_steps=p["n_steps"]
        )
        out[name] = res
        if k + 1 < len(bodies.order):  # (a copy of the bone's grid: only for a body to come)
            seated = composite.union(seated, solids.solids[name])
    return out


def porous_stage(p: dict, finished: FinishedBody, bone: LevelSet):
    from ..porous.api import PorousParams, make_porous
    from ..porous.common import LatticeFrame

    cyl = Cylinder(**p["roi"])
    # the pattern's z' along the ROI axis, through its first end
    origin = np.asarray(cyl.p0, dtype=np.float64)
    frame = LatticeFrame(origin, Frame.from_axis(origin, np.asarray(cyl.axis, np.float64)).matrix)
    return make_porous(
        finished.solid, PorousParams(**p["porous"]), finished.region, frame=frame, bone=bone
    )


def porous_mesh_stage(p: dict, result):
    return _mesh(result.levelset, p)


def evaluation_stage(p: dict, finished: FinishedBody, solid_mesh, res, mesh) -> dict:
    """One porous body: porosity (level sets and meshes), pores, interconnectivity, thickness."""
    from ..evaluate import pores as pm

    solid, region = finished.solid, finished.region
    # Eq. A3 from what prints: the written meshes' volumes, the part kept solid (flanges and
    # roots, within the solid) excluded through the volume of its own mesh
    v_flange = _kept_solid_volume(region, p)
    v_solid_mesh = solid_mesh.volume
    poro_mesh = (v_solid_mesh - mesh.volume) / (v_solid_mesh - v_flange)
    cell_of = res.cells
    stats = pm.pore_sizes(solid, res.levelset, cell_of, region,
                          min_volume_voxels=p["min_pore_voxels"])  # fmt: skip
    # the pores the design makes (cells wholly inside the body), as a pore-diameter target is
    # met; the cut cells at the body's surface are what the cut leaves
    whole = pm.pore_sizes(solid, res.levelset, cell_of, region, whole_cells=True,
                          min_volume_voxels=p["min_pore_voxels"]).effective_diameter_mm  # fmt: skip
    inter, closed_vol, closed_n = pm.interconnectivity(solid, res.levelset, region)
    t_all, t_med = pm.local_thickness_mm(res.levelset)
    # the interior: one median strut/wall away from the cut surface, where the pattern meets
    # the scaffold's boundary at glancing angles and leaves thin wedges by construction
    t_low, _ = pm.local_thickness_mm(res.levelset, within=solid, depth_mm=t_med)
    return {
        "architecture": res.params.architecture,
        "porosity": poro_mesh,
        "porosity_field": res.porosity,
        "size_mm": res.size_mm,
        "dropped_fragments": res.dropped_fragments,
        "pores": stats,
        "pore_diameter_whole_cells_mm": None
        if whole is None or not len(whole)
        else float(whole.mean()),
        "interconnectivity": inter,
        "closed_pore_volume_mm3": closed_vol,
        "closed_pores": closed_n,
        "specific_surface_mm-1": mesh.area / mesh.volume,
        "min_thickness_mm": t_low,
        "min_thickness_at_surface_mm": t_all,
        "median_thickness_mm": t_med,
    }


def _kept_solid_volume(region: LevelSet | None, p: dict) -> float:
    """Volume (mm³) of the flanges' kept-solid part as the bodies' meshes hold it: contoured
    as they are (the decimation tolerance inside, with adaptivity), never decimated (only its
    volume is wanted), any number of pieces; 0 when nothing of it is left."""
    from ..kernel.volume_to_mesh import levelset_to_mesh

    if region is None or region.is_empty:
        return 0.0
    if p["adaptivity"] > 0:
        region, _ = _inside_by_decimation_tolerance(region, p["adaptivity"])
        if region.is_empty:
            return 0.0
    return float(levelset_to_mesh(region, min_edge=p["min_edge_mm"]).volume)


# wiring ----------------------------------------------------------------------------------
def _input_params(r: Recipe) -> dict:
    return r.input.model_dump(mode="json")


def _export(r: Recipe) -> dict:
    return {"adaptivity": r.export.adaptivity, "min_edge_mm": r.export.min_edge_mm}


def _geo(r: Recipe) -> dict:
    return {"roi": r.roi.model_dump(mode="json"), "voxel": r.voxel}


def directions(r: Recipe) -> dict[str, list[float]]:
    frame = r.roi.frame()
    return {
        name: [float(x) for x in ap.direction(frame)]
        for name, ap in zip(r.bodies, r.approach, strict=True)
    }


def band_of(r: Recipe) -> float:
    from ..kernel.levelset import DEFAULT_BAND_VOXELS

    return DEFAULT_BAND_VOXELS * r.voxel


def build_stages(r: Recipe) -> dict[str, Stage]:
    """The stage graph for a recipe (the number of shadow stages follows its bodies)."""
    bodies = r.bodies
    shadow_names = tuple(f"shadow_{b}" for b in bodies)
    stages = [
        Stage("bone_mesh", (), _input_params, load_bone_mesh),
        Stage(
            "bone",
            ("bone_mesh",),
            lambda r: {**_input_params(r), **_geo(r)},
            bone_levelset,
        ),
        Stage("roi", ("bone", "bone_mesh"), _geo, roi_stage),
        Stage(
            "sections",
            ("bone", "roi"),  # (the ROI stage refuses a cylinder that meets no bone)
            lambda r: {**_geo(r), "n_layers": r.cavity.n_layers},
            sections_stage,
        ),
        Stage(
            "guide_sections",
            ("sections", "bone"),
            lambda r: {**_geo(r), "guided": r.guided.model_dump(mode="json")},
            guide_sections_stage,
        ),
        Stage(
            "envelope",
            ("guide_sections",),
            lambda r: {
                **_geo(r),
                "convexity": r.cavity.convexity,
                "guided": r.guided.model_dump(mode="json"),
                "band": band_of(r),
            },
            envelope_stage,
        ),
    ]
    for name in bodies:
        stages.append(
            Stage(
                f"shadow_{name}",
                ("bone",),
                lambda r, name=name: {**_geo(r), "direction": directions(r)[name]},
                shadow_stage,
            )
        )
    stages.append(
        Stage(
            "bodies",
            ("envelope", "bone", *shadow_names),
            lambda r: {
                **_geo(r),
                "directions": directions(r),
                "split": r.split.model_dump(mode="json") if len(r.bodies) == 2 else None,
            },
            bodies_stage,
        )
    )
    for i, f in enumerate(r.flange):
        stages.append(
            Stage(
                f"flange_{i}",
                ("bone", "bodies", f"shadow_{f.body}"),
                lambda r, i=i: {"flange": r.flange[i].model_dump(mode="json")},
                flange_stage,
                incremental=True,
            )
        )
    for name in bodies:
        mine = tuple(f"flange_{i}" for i, f in enumerate(r.flange) if f.body == name)
        stages.append(
            Stage(
                f"solid_{name}",
                ("bodies", *mine),
                lambda r, name=name: {"body": name, "clearance_mm": r.clearance_mm},
                solid_body_stage,
                incremental=True,
            )
        )
    stages += [
        Stage(
            "solids",
            tuple(f"solid_{b}" for b in bodies),
            lambda r: {"bodies": list(r.bodies)},
            solids_stage,
        ),
        Stage(
            "bone_out_mesh",
            ("bone",),
            lambda r: {"min_edge_mm": r.export.min_edge_mm},
            mesh_roi_stage,
        ),  # fmt: skip
        *(
            Stage(f"solid_mesh_{b}", (f"solid_{b}",), lambda r: _export(r), mesh_solid_stage)
            for b in bodies
        ),
        Stage(
            "solid_meshes",
            tuple(f"solid_mesh_{b}" for b in bodies),
            lambda r: {"bodies": list(r.bodies)},
            collect_stage,
        ),
        Stage(
            "insertion",
            ("bone", "bodies", "solids"),
            lambda r: {"n_steps": 40},
            insertion_stage,
        ),
    ]
    porous_bodies = [b for b in bodies if b in r.porous]
    for name in porous_bodies:
        stages += [
            Stage(
                f"porous_{name}",
                (f"solid_{name}", "bone"),
                lambda r, name=name: {
                    **_geo(r),
                    "body": name,
                    "porous": _porous_params(r, name),
                },
                porous_stage,
            ),
            Stage(f"porous_mesh_{name}", (f"porous_{name}",), _export, porous_mesh_stage),
            Stage(
                f"evaluation_{name}",
                (f"solid_{name}", f"solid_mesh_{name}", f"porous_{name}", f"porous_mesh_{name}"),
                lambda r: {
                    **_geo(r),
                    **_export(r),
                    "min_pore_voxels": r.evaluation.min_pore_voxels,
                },
                evaluation_stage,
            ),
        ]
    if porous_bodies:
        stages.append(
            Stage(
                "evaluation",
                tuple(f"evaluation_{b}" for b in porous_bodies),
                lambda r: {"bodies": [b for b in r.bodies if b in r.porous]},
                collect_stage,
            )
        )
    outputs = ["bone_out_mesh", *(f"solid_mesh_{b}" for b in bodies)]
    outputs += [f"porous_mesh_{b}" for b in porous_bodies]
    stages += [
        Stage(
            f"check_{m}",
            (m,),
            lambda r, m=m: {
                "min_edge_mm": r.export.min_edge_mm,
                "max_shells": None if m == "bone_out_mesh" else 1,
            },
            check_stage,
        )
        for m in outputs
    ]
    return {s.name: replace(s, **_context(s.name, r)) for s in stages}


def _porous_params(r: Recipe, body: str) -> dict:
    """A body's porous table; its minimum feature is the evaluation's nozzle unless given (the
    default nozzle is the porous default already, so such recipes keep their cache keys)."""
    from ..porous.targets import DEFAULT_MIN_FEATURE_MM

    d = r.porous[body].model_dump(mode="json")
    if d.get("min_feature_mm") is None and r.evaluation.nozzle_mm != DEFAULT_MIN_FEATURE_MM:
        d["min_feature_mm"] = r.evaluation.nozzle_mm
    return d


def _context(stage: str, r: Recipe) -> dict[str, str]:
    """What a refusal of ``stage`` names: the body and step, and the recipe table its
    parameters come from (see :meth:`bonescaffold.errors.BonescaffoldError.in_stage`)."""
    fixed = {
        "bone_mesh": ("reading the input", "input"),
        "bone": ("the bone level set", "input"),
        "roi": ("the ROI", "roi"),
        "sections": ("the cavity fill", "cavity"),
        "guide_sections": ("the guided fill", "guided"),
        "envelope": ("the cavity fill", "cavity"),
        "bodies": ("the approach", "approach"),
        "solids": ("the bodies", ""),
        "insertion": ("the insertion check", "approach"),
        "bone_out_mesh": ("the bone mesh", "export"),
        "solid_meshes": ("the bodies' meshes", "export"),
        "evaluation": ("the evaluation", "evaluation"),
    }
    if stage in fixed:
        where, key = fixed[stage]
        return {"where": where, "key": key}
    head, _, tail = stage.rpartition("_")
    if head == "flange":
        i = int(tail)
        return {"where": f"body {r.flange[i].body}, flange {i}", "key": f"flange.{i}"}
    if head == "shadow":
        return {"where": f"body {tail}, approach", "key": f"approach.{r.bodies.index(tail)}"}
    table = {"solid": "", "solid_mesh": "export", "porous": f"porous.{tail}",
             "porous_mesh": "export", "evaluation": "evaluation"}  # fmt: skip
    step = {"solid": "finish (flanges, clearance)", "solid_mesh": "mesh", "porous": "porous",
            "porous_mesh": "porous mesh", "evaluation": "evaluation"}  # fmt: skip
    if head.startswith("check_"):
        return {"where": f"the printability check of {head[6:]}_{tail}", "key": "export"}
    if head in step:
        return {"where": f"body {tail}, {step[head]}", "key": table[head]}
    return {"where": f"stage {stage}", "key": ""}
