"""Random-recipe reliability sweep: every recipe ends in outputs that pass, or a clear refusal.

A recipe is drawn from an integer seed by :func:`generate_recipe` (a pure function of the seed
and the voxel range):

* the bone: the phantom (seeds 0-2), or a real bone of ``tests/data`` (the tibia STL, the
  ShapeWorks proximal femur PLY, the sacrum STL, the TotalSegmentator femur label volume),
  intact or, for three in five, with a seeded defect carved into it (``cut_defect`` for the
  meshes, balls of voxels cleared for the volume; made once, kept in ``--input-cache``);
* the ROI cylinder: the defect's fitted ROI jittered and tilted, or at a surface site with its
  axis along the bone's local or global principal direction (or tilted up to 35° from it),
  around the whole local section or around a part of it; radius at most 32 mm;
* one or two approaches over 0-360° and the elevation range ``ApproachParams`` allows (half
  aimed near the defect's outward side); convexity 0-1; 8-40 layers; 0-2 guide curves of 2-5
  points on the bone surface inside the ROI, lifted 0-3 mm; 0-2 flanges from over the defect
  (or the approach side) to the bone just past the ROI's end or across; a split plane offset
  sometimes; clearance mostly -0.2..0 mm within the schema's range; each body porous or not,
  any of the 15 architectures, explicit sizes (resolvable at the voxel nine times in ten) or a
  porosity target, an open boundary sometimes, a graded cell sometimes; export adaptivity 0
  or 0-1; STL or STL+3MF;
* the voxel: half of the recipes at 0.4 / 0.45 / 0.5 mm, 40 % uniform in 0.4-0.5, 10 % in
  0.3-0.4 (a different range, as in the test's cheap slice, is drawn uniformly).

:func:`run_one` runs it in-process (``Workflow(recipe)`` and ``write_outputs`` into a temporary
folder, stage results in memory only; the input bone mesh, a pure first stage, is kept across
recipes in the process) and classifies the outcome:

* ``pass``: every written mesh read back from its file is printable per
  :func:`bonescaffold.mesh.check.check_mesh` with no edge below 0.001 mm, each scaffold mesh
  (``solid_*``, ``porous_*``) is one shell (``bone.stl`` may have several), and the insertion,
  checked here with exact mesh Booleans (``manifold3d``), never overlaps the bone
  (``bone.stl``) or the bodies seated before it by more than 0.5 mm³ (each ``solid_*`` mesh at
  ``p − s·d`` for ``s`` = 0 and 36 steps to past every obstacle; a porous body lies inside its
  solid one);
* ``refused``: a :class:`~bonescaffold.errors.BonescaffoldError` on one line that names a key
  of this recipe (``key <name>``, or a key path such as ``roi.radius``, ``porous.a.cell_size``,
  ``flange.0.width``);
* ``defect``: anything else (another exception, a multi-shell or unprintable body, a short
  edge, a file that cannot be read back, an overlap, a refusal naming no key, a warning or any
  text on stderr).

Usage::

    .venv/bin/python benchmarks/sweep_recipes.py --n 1000 --start 0 --out sweep.jsonl [--jobs 1]
    .venv/bin/python benchmarks/sweep_recipes.py --seed 17 [--keep DIR] [--toml r.toml]

The JSON lines file is appended to as recipes finish; seeds already in it are skipped, so an
interrupted sweep resumes. The summary (counts by outcome, refusals and defects grouped by
their message with numbers stripped, every defect with its seed, the mean seconds per recipe)
is printed at the end. ``--seed`` runs one recipe and prints it and its record (the one-liner
that reproduces a finding; add the sweep's ``--voxel-range`` if it had one).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import re
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter, defaultdict
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"

#: mixed into every seed, so that the sweep's streams differ from other seeded generators
SWEEP_SALT = 0x5EED_B0E5
#: the voxel range of the sweep (mm); most recipes are drawn at 0.4-0.5 mm to keep runs cheap
DEFAULT_VOXEL_RANGE = (0.3, 0.5)
#: a body may overlap the bone and the bodies seated before it by at most this much (mm³)
MAX_OVERLAP_MM3 = 0.5
#: shortest edge allowed in a written mesh (mm, as read back from the file)
MIN_EDGE_MM = 1e-3
#: insertion steps between seated (s = 0) and clear of every obstacle
INSERTION_STEPS = 36
#: a porous body whose mesh porosity is below this is noted (not a defect) as having no pores
NO_PORES = 0.01

#: the bones a recipe is drawn on, and their weights
SOURCES = {
    "phantom": 0.30,
    "tibia": 0.20,
    "femur_ply": 0.20,
    "sacrum": 0.10,
    "femur_volume": 0.20,
}
MESH_FILES = {
    "tibia": "tibia_VHF_left_muscle-growth.stl",
    "femur_ply": "femur_shapeworks_m03_L_proximal.ply",
    "sacrum": "sacrum_VHM_left_muscle-growth.stl",
}
VOLUME_FILE = "femur_left_mask_3mm_TotalSegmentator.nii.gz"
#: the femur's label in the TotalSegmentator mask
VOLUME_LABEL = 1
PHANTOM_SEEDS = (0, 1, 2)
#: carved variants per real bone (cavity seed, cavity size mm)
CARVES = ((0, 12.0), (1, 16.0), (2, 20.0))
#: ROI radius cap (mm): larger ROIs are rare in practice and costly at 0.3 mm
MAX_ROI_RADIUS = 32.0


# ------------------------------------------------------------------------------------------
# bone models: a surface to place things on (generator side only)
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class BoneModel:
    """A bone's surface for placing an ROI, guide curves and flanges (world mm).

    Parameters
    ----------
    name : what the recipe is drawn on (e.g. ``"tibia"``, ``"tibia_carved1"``).
    input : the recipe's ``[input]`` table.
    points, normals, areas : face centroids (n, 3), unit outward normals (n, 3), areas (n,).
    site : for a carved bone, the defect's surface site (else None).
    site_normal : its outward normal.
    roi : for a carved bone, the ROI fitted over the defect: (p0, p1, radius).
    """

    name: str
    input: dict
    points: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    site: np.ndarray | None = None
    site_normal: np.ndarray | None = None
    roi: tuple | None = None


def _model_from_mesh(name: str, inp: dict, mesh, **extra) -> BoneModel:
    return BoneModel(
        name,
        inp,
        mesh.triangles.mean(axis=1),
        mesh.face_normals.copy(),
        mesh.face_areas.copy(),
        **extra,
    )


def _replace_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` whole or not at all (workers may make the same carve)."""
    part = path.with_name(f".{path.name}.{os.getpid()}")
    part.write_text(text)
    os.replace(part, path)


def default_input_cache() -> Path:
    """Where carved bones are kept between runs (a folder in the temporary directory)."""
    return Path(tempfile.gettempdir()) / "bonescaffold-sweep-inputs"


@cache
def _phantom_model(seed: int) -> BoneModel:
    from bonescaffold.cases.phantom import malunited_femur

    case = malunited_femur(seed=seed)
    m = case.mesh(voxel=1.0)  # placement only: the workflow meshes the phantom itself
    roi = (case.roi_p0.copy(), case.roi_p1.copy(), float(case.roi_radius))
    return _model_from_mesh(
        f"phantom{seed}",
        {"phantom_seed": seed},
        m,
        site=case.cavity_center + np.array([15.0, 0.0, 0.0]),
        site_normal=case.lateral.copy(),
        roi=roi,
    )


@cache
def _mesh_model(kind: str) -> BoneModel:
    from bonescaffold.mesh.io import read_mesh

    path = DATA / MESH_FILES[kind]
    return _model_from_mesh(kind, {"mesh": str(path)}, read_mesh(path))


@cache
def _carved_mesh_model(kind: str, carve: int, cache_dir: str) -> BoneModel:
    """A seeded defect cut into a real bone (``cases.defect.cut_defect``), written once."""
    from bonescaffold.cases.defect import cut_defect
    from bonescaffold.mesh.io import read_mesh, write_mesh

    cseed, size = CARVES[carve]
    folder = Path(cache_dir)
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"{kind}_carved{cseed}_{size:g}mm.stl"
    meta = out.with_suffix(".json")
    if not (out.exists() and meta.exists()):
        case = cut_defect(read_mesh(DATA / MESH_FILES[kind]), cseed, voxel=0.5, size=size)
        write_mesh(case.mesh, out)
        info = {
            "site": case.site.tolist(),
            "lateral": case.lateral.tolist(),
            "roi": [case.roi_p0.tolist(), case.roi_p1.tolist(), float(case.roi_radius)],
        }
        _replace_text(meta, json.dumps(info))
    info = json.loads(meta.read_text())
    p0, p1, r = info["roi"]
    return _model_from_mesh(
        f"{kind}_carved{cseed}",
        {"mesh": str(out)},
        read_mesh(out),
        site=np.asarray(info["site"]),
        site_normal=np.asarray(info["lateral"]),
        roi=(np.asarray(p0), np.asarray(p1), float(r)),
    )


def _volume_mesh(path: Path):
    """The label volume's surface as the workflow sees it (its level set at 1 mm, meshed)."""
    from bonescaffold.design.label_volume import label_volume_to_levelset
    from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh

    return levelset_to_mesh(label_volume_to_levelset(path, labels=[VOLUME_LABEL], voxel=1.0))


@cache
def _volume_model(carve: int | None, cache_dir: str) -> BoneModel:
    """The TotalSegmentator femur mask, intact or with balls of voxels cleared at a seeded
    surface site (a defect in the segmentation itself)."""
    path = DATA / VOLUME_FILE
    inp = {"volume": str(path), "labels": [VOLUME_LABEL]}
    if carve is None:
        return _model_from_mesh("femur_volume", inp, _volume_mesh(path))
    import nibabel as nib

    cseed, size = CARVES[carve]
    folder = Path(cache_dir)
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"femur_volume_carved{cseed}_{size:g}mm.nii"
    meta = out.with_suffix(".json")
    if not (out.exists() and meta.exists()):
        intact = _volume_model(None, cache_dir)
        rng = np.random.default_rng([SWEEP_SALT, 7, cseed])
        site, normal = _pick_site(intact, rng)
        img = nib.load(path)
        data = np.asarray(img.dataobj).copy()
        ijk = np.stack(np.meshgrid(*map(np.arange, data.shape), indexing="ij"), -1)
        world = ijk.reshape(-1, 3) @ img.affine[:3, :3].T + img.affine[:3, 3]
        cut = np.zeros(len(world), bool)
        centre = site + 0.15 * size * normal
        balls = [(centre, 0.45 * size)]
        for _ in range(3):
            off = rng.normal(size=3)
            off -= (off @ normal) * normal
            balls.append((centre + 0.25 * size * off / np.linalg.norm(off), 0.3 * size))
        for c, r in balls:
            cut |= np.linalg.norm(world - c, axis=1) <= r
        data.reshape(-1)[cut] = 0
        part = out.with_name(f".{out.stem}.{os.getpid()}.nii")
        nib.save(nib.Nifti1Image(data, img.affine, img.header), part)
        os.replace(part, out)  # whole or absent, also with several workers
        _replace_text(meta, json.dumps({"site": site.tolist(), "lateral": normal.tolist()}))
    info = json.loads(meta.read_text())
    return _model_from_mesh(
        f"femur_volume_carved{cseed}",
        {"volume": str(out), "labels": [VOLUME_LABEL]},
        _volume_mesh(out),
        site=np.asarray(info["site"]),
        site_normal=np.asarray(info["lateral"]),
    )


# ------------------------------------------------------------------------------------------
# placement helpers
# ------------------------------------------------------------------------------------------
def _unit(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, float) / np.linalg.norm(v)


def _pca(points: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from bonescaffold.cases.defect import principal_axis

    return principal_axis(points, weights)


def _pick_site(model: BoneModel, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """An area-uniform surface point away from the bone's ends (10-90 % of its length along
    the principal axis) and its outward normal, smoothed over 4 mm."""
    mean, axis = _pca(model.points, model.areas)
    t = (model.points - mean) @ axis
    lo, hi = np.quantile(t, [0.1, 0.9])
    idx = np.flatnonzero((t >= lo) & (t <= hi))
    f = int(rng.choice(idx, p=model.areas[idx] / model.areas[idx].sum()))
    site = model.points[f]
    near = np.linalg.norm(model.points - site, axis=1) <= 4.0
    n = (model.normals[near] * model.areas[near, None]).sum(axis=0)
    return site, _unit(n) if np.linalg.norm(n) > 0 else model.normals[f]


def _perpendicular(axis: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    v -= (v @ axis) * axis
    return _unit(v)


def _tilt(axis: np.ndarray, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    """``axis`` tilted by up to ``max_deg`` degrees in a random direction."""
    ang = math.radians(rng.uniform(0.0, max_deg))
    return _unit(math.cos(ang) * axis + math.sin(ang) * _perpendicular(axis, rng))


def _axial_radial(p: np.ndarray, c: np.ndarray, axis: np.ndarray):
    d = p - c
    t = d @ axis
    return t, np.linalg.norm(d - t[:, None] * axis, axis=1)


def _place_roi(model: BoneModel, rng: np.random.Generator, voxel: float) -> dict:
    """An ROI cylinder on the bone: the carved defect's fitted ROI jittered, or a seeded
    surface site with an axis along the local principal direction (or tilted from it), around
    the whole local section or around a part of it."""
    if model.roi is not None and rng.random() < 0.7:
        p0, p1, r = (np.asarray(x, float) if i < 2 else x for i, x in enumerate(model.roi))
        c = 0.5 * (p0 + p1) + rng.normal(scale=1.5, size=3)
        axis = _tilt(_unit(p1 - p0), 12.0, rng)
        half = 0.5 * np.linalg.norm(p1 - p0) * rng.uniform(0.8, 1.3)
        r = float(np.clip(r * rng.uniform(0.8, 1.15), 6.0, MAX_ROI_RADIUS))
        return {"p0": c - half * axis, "p1": c + half * axis, "radius": r, "mode": "fitted"}
    if model.site is not None and rng.random() < 0.6:
        site, normal = model.site, model.site_normal
    else:
        site, normal = _pick_site(model, rng)
    near = np.linalg.norm(model.points - site, axis=1) <= 30.0
    mean, axis = _pca(model.points[near], model.areas[near])
    u = rng.random()
    if u < 0.6:
        mode = "local"
    elif u < 0.8:
        mode, axis = "tilted", _tilt(axis, 35.0, rng)
    else:
        mode, axis = "global", _pca(model.points, model.areas)[1]
    half = 0.5 * rng.uniform(max(12.0, 6 * voxel), 56.0)
    if rng.random() < 0.5:  # around the whole local section
        c = mean + ((site - mean) @ axis) * axis
        t, rad = _axial_radial(model.points, c, axis)
        sect = (np.abs(t) <= half) & near
        r = float(rad[sect].max() if sect.any() else 15.0) + rng.uniform(1.0, 6.0)
        mode += "-section"
    else:  # around a part of it: the axis a little inside the surface
        r = rng.uniform(7.0, 22.0)
        c = site - rng.uniform(0.0, 0.6) * r * normal
        mode += "-part"
    r = float(min(r, MAX_ROI_RADIUS))
    return {"p0": c - half * axis, "p1": c + half * axis, "radius": r, "mode": mode}


def _angle_of(u: np.ndarray, roi) -> float:
    """The approach angle (deg, 0..360) of the outward direction ``u`` about the ROI axis."""
    fr = roi.frame()
    return float(np.degrees(np.arctan2(u @ fr.e2, u @ fr.e1)) % 360.0)


def _approaches(rng: np.random.Generator, roi, toward: np.ndarray) -> list[dict]:
    """One or two approaches over 0..360° and ±89°; half aimed at the defect's side."""
    from bonescaffold.design.approach import ApproachParams

    e_lo, e_hi = field_bounds(ApproachParams, "elevation_deg")
    n = 1 if rng.random() < 0.6 else 2
    base = _angle_of(toward, roi)
    out = []
    for _ in range(n):
        if rng.random() < 0.5:
            angle = (base + rng.normal(scale=35.0)) % 360.0
        else:
            angle = rng.uniform(0.0, 360.0)
        if rng.random() < 0.15:
            elev = rng.uniform(e_lo, e_hi)
        else:
            elev = float(np.clip(rng.normal(scale=25.0), max(e_lo, -70.0), min(e_hi, 70.0)))
        out.append({"angle_deg": round(float(angle), 3), "elevation_deg": round(elev, 3)})
    return out


def _in_roi(points: np.ndarray, roi, inset: float) -> np.ndarray:
    p0 = np.asarray(roi.p0)
    t, rad = _axial_radial(points, p0, roi.axis)
    return (t >= inset) & (t <= roi.length - inset) & (rad <= roi.radius - inset)


def _guide_curves(rng: np.random.Generator, model: BoneModel, roi) -> list[list]:
    """0-2 polylines of 2-5 points near the bone surface inside the ROI, ordered along the
    axis, lifted 0-3 mm off the surface."""
    n = int(rng.choice([0, 1, 2], p=[0.5, 0.3, 0.2]))
    inside = np.flatnonzero(_in_roi(model.points, roi, 1.5))
    curves = []
    for _ in range(n):
        if len(inside) < 5:
            break
        seed_pt = model.points[int(rng.choice(inside))]
        near = inside[np.linalg.norm(model.points[inside] - seed_pt, axis=1) <= 14.0]
        k = int(rng.integers(2, 6))
        if len(near) < k:
            continue
        pick = rng.choice(near, size=k, replace=False)
        pts = model.points[pick] + rng.uniform(0.0, 3.0, size=(k, 1)) * model.normals[pick]
        pts = pts[np.argsort((pts - np.asarray(roi.p0)) @ roi.axis)]
        # keep every point inside the cylinder (the module refuses points outside it)
        c0 = np.asarray(roi.p0)
        t, rad = _axial_radial(pts, c0, roi.axis)
        radial = pts - c0 - t[:, None] * roi.axis
        scale = np.minimum(1.0, (roi.radius - 0.5) / np.maximum(rad, 1e-9))
        pts = c0 + t[:, None] * roi.axis + radial * scale[:, None]
        if np.min(np.linalg.norm(np.diff(pts, axis=0), axis=1)) < 0.5:
            continue
        curves.append(np.round(pts, 3).tolist())
    return curves


def _surface_along(model: BoneModel, origin: np.ndarray, u: np.ndarray) -> np.ndarray | None:
    """The outermost surface point near the ray ``origin + s·u`` (s ≥ 0): within 2.5 mm of
    it, or (over an opening, where the ray meets no surface) within 6 or 12 mm: the rim."""
    d = model.points - origin
    s = d @ u
    off = np.linalg.norm(d - s[:, None] * u, axis=1)
    for tol in (2.5, 6.0, 12.0):
        hit = np.flatnonzero((s >= 0) & (off <= tol))
        if len(hit):
            best = hit[np.argmax(s[hit])]
            return origin + s[best] * u  # on the ray, at the outermost surface's level
    return None


def _hull_level(model: BoneModel, roi, origin: np.ndarray, u: np.ndarray) -> np.ndarray | None:
    """The point on the ray ``origin + s·u`` at the extent along ``u`` of the bone's section
    within the ROI (its convex hull's support: over a defect, the level the cavity fill
    reaches, so a line there lies over the scaffold); None where the slab holds no bone."""
    t, rad = _axial_radial(model.points, origin, roi.axis)
    slab = (np.abs(t) <= 2.0) & (rad <= roi.radius)
    if not slab.any():
        return None
    return origin + float(((model.points[slab] - origin) @ u).max()) * u


def _flanges(
    rng: np.random.Generator, model: BoneModel, roi, outward: dict[str, np.ndarray]
) -> list[dict]:
    """0-2 flanges: a line from over the scaffold (over the defect's opening when the bone has
    one, else on the approach side, within the ROI) to the bone surface just beyond the ROI's
    end (or across, turned about the axis), 1 mm above the surface."""
    n = int(rng.choice([0, 1, 2], p=[0.35, 0.4, 0.25]))
    c = 0.5 * (np.asarray(roi.p0) + np.asarray(roi.p1))
    a, half = roi.axis, 0.5 * roi.length
    site_t = None
    if model.site is not None:
        t, rad = _axial_radial(model.site[None], c, a)
        if abs(t[0]) < half and rad[0] < roi.radius + 5.0:
            site_t = float(t[0])
    out = []
    for _ in range(n):
        body = str(rng.choice(sorted(outward)))
        toward = outward[body]
        t_mid = 0.0
        if site_t is not None and rng.random() < 0.9:
            toward, t_mid = model.site_normal, site_t
        u = toward - (toward @ a) * a
        u = _unit(u) if np.linalg.norm(u) > 1e-6 else _perpendicular(a, rng)
        sign = 1.0 if rng.random() < 0.5 else -1.0
        t0 = t_mid + sign * rng.uniform(0.0, 0.2) * half
        start = _hull_level(model, roi, c + t0 * a, u)
        if rng.random() < 0.75:  # along the axis, past the ROI's end
            end_origin = c + sign * (half + rng.uniform(3.0, 20.0)) * a
            end = _surface_along(model, end_origin, u)
        else:  # across: turned about the axis
            from bonescaffold.design.frame import rotate

            v = rotate(u, a, float(rng.choice([-1, 1]) * rng.uniform(25.0, 60.0)))
            end = _surface_along(model, c + t0 * a, v)
        if start is None or end is None or np.linalg.norm(end - start) < 4.0:
            continue
        line = [np.round(start + 1.0 * u, 3).tolist(), np.round(end + 1.0 * u, 3).tolist()]
        f = {
            "line": line,
            "body": body,
            "width": round(float(rng.uniform(4.0, 12.0)), 2),
            "thickness": round(float(rng.uniform(1.0, 3.0)), 2),
            "screw_holes": int(rng.integers(0, 4)),
            "screw_diameter": round(float(rng.uniform(1.5, 3.5)), 2),
            "root": round(float(rng.uniform(0.0, 4.0)), 2),
        }
        if rng.random() < 0.3:
            f["profile"] = [round(float(x), 3) for x in rng.uniform(0.5, 1.6, 4)]
        if rng.random() < 0.2:
            f["split_travel"] = round(float(rng.uniform(-3.0, 3.0)), 2)
            f["split_rot_x"] = round(float(rng.uniform(-30.0, 30.0)), 2)
            f["split_rot_y"] = round(float(rng.uniform(-30.0, 30.0)), 2)
            f["split_scale"] = round(float(rng.uniform(0.7, 1.5)), 2)
        out.append(f)
    return out


def _porous(rng: np.random.Generator, voxel: float) -> dict:
    """One body's architecture: any of the 15, with explicit sizes (mostly resolvable at the
    voxel; one draw in ten ignores the voxel) or a porosity target."""
    from bonescaffold.porous.api import ARCHITECTURES, TPMS

    arch = str(rng.choice(ARCHITECTURES))
    h = voxel if rng.random() < 0.9 else 0.0  # 0: sizes drawn regardless of the voxel
    p: dict[str, Any] = {"architecture": arch}
    target = rng.random() < 0.3
    if arch == "voronoi":
        p["n_random"] = int(rng.integers(100, 2000))
        p["n_surface"] = int(rng.integers(100, 1000))
        p["seed"] = int(rng.integers(0, 1000))
        if target:
            p["porosity"] = round(float(rng.uniform(0.5, 0.85)), 3)
        else:
            p["strut_diameter"] = round(float(rng.uniform(max(2.2 * h, 0.6), 2.5)), 3)
        return p
    # a porosity target needs room for pores beside walls of at least two voxels
    cell = float(rng.uniform(max((10.0 if target else 5.0) * h, 3.0), 10.0))
    p["cell_size"] = round(cell, 3)
    if target:
        p["porosity"] = round(float(rng.uniform(0.5, 0.85)), 3)
    elif arch in TPMS:
        lo = max(2.2 * h, 0.5)
        p["thickness"] = round(float(rng.uniform(lo, max(lo, min(0.4 * cell, 1.6)))), 3)
    else:
        lo = max(2.2 * h, 0.6)
        p["strut_diameter"] = round(float(rng.uniform(lo, max(lo, min(0.45 * cell, 2.5)))), 3)
    return p


def _porous_extras(rng: np.random.Generator, p: dict) -> dict:
    """Boundary and cell grading, from their own stream (the other draws of a seed stay as
    they were): an open boundary one body in four, a graded cell one in five (from the drawn
    cell, or a 3-8 mm seed spacing, growing 1.2-2x over 4-20 mm)."""
    p = dict(p)
    if rng.random() < 0.25:
        p["boundary"] = "open"
    if rng.random() < 0.2:
        if p["architecture"] == "voronoi":
            at_bone = float(rng.uniform(3.0, 8.0))
            p.pop("n_random", None)
        else:
            at_bone = p.pop("cell_size")
        p["cell_grading"] = {
            "at_bone": round(at_bone, 3),
            "far": round(at_bone * float(rng.uniform(1.2, 2.0)), 3),
            "distance": round(float(rng.uniform(4.0, 20.0)), 2),
        }
    return p


def _voxel(rng: np.random.Generator, voxel_range: tuple[float, float]) -> float:
    lo, hi = voxel_range
    if (lo, hi) != DEFAULT_VOXEL_RANGE:
        return round(float(rng.uniform(lo, hi)), 3)
    u = rng.random()
    if u < 0.5:
        return float(rng.choice([0.4, 0.45, 0.5]))
    if u < 0.9:
        return round(float(rng.uniform(0.4, 0.5)), 3)
    return round(float(rng.uniform(0.3, 0.4)), 3)


def field_bounds(model: type, name: str) -> tuple[float, float]:
    """The (ge, le) bounds a pydantic model declares on a field (±inf where it has none), so
    that the generator follows the schema as it is."""
    lo, hi = -math.inf, math.inf
    for m in model.model_fields[name].metadata:
        lo = max(lo, float(getattr(m, "ge", getattr(m, "gt", -math.inf))))
        hi = min(hi, float(getattr(m, "le", getattr(m, "lt", math.inf))))
    return lo, hi


def _clearance(rng: np.random.Generator) -> float:
    """Mostly -0.2..0 mm; one in ten -0.6..-0.2; one in twenty the schema's upper bound."""
    from bonescaffold.workflow.recipe import Recipe

    lo, hi = field_bounds(Recipe, "clearance_mm")
    u = rng.random()
    if u < 0.85:
        c = rng.uniform(-0.2, 0.0)
    elif u < 0.95:
        c = rng.uniform(-0.6, -0.2)
    else:
        c = min(hi, 0.15)
    return round(float(np.clip(c, lo, hi)), 3)


# ------------------------------------------------------------------------------------------
# the generator
# ------------------------------------------------------------------------------------------
def bone_model(rng: np.random.Generator, input_cache: Path | None = None) -> tuple[str, BoneModel]:
    """The bone a recipe is drawn on: a source by weight, then a phantom seed or a carve."""
    cache = str(input_cache or default_input_cache())
    names = list(SOURCES)
    w = np.array([SOURCES[k] for k in names])
    kind = str(rng.choice(names, p=w / w.sum()))
    if kind == "phantom":
        return kind, _phantom_model(int(rng.choice(PHANTOM_SEEDS)))
    carve = int(rng.integers(0, len(CARVES))) if rng.random() < 0.6 else None
    if kind == "femur_volume":
        return kind, _volume_model(carve, cache)
    if carve is None:
        return kind, _mesh_model(kind)
    return kind, _carved_mesh_model(kind, carve, cache)


def generate_recipe(
    seed: int,
    *,
    voxel_range: tuple[float, float] = DEFAULT_VOXEL_RANGE,
    input_cache: Path | None = None,
):
    """The seed's random recipe (deterministic: the same seed and range give the same recipe).

    Parameters
    ----------
    seed : any integer ≥ 0.
    voxel_range : (lo, hi) mm of the drawn voxel; the default draws most recipes at 0.4-0.5.
    input_cache : folder of the carved bones (made on first use, then reused).

    Returns
    -------
    (Recipe, dict) : the recipe and a short summary of what was drawn (for the results file).
    """
    from bonescaffold.design.frame import Cylinder, approach_direction
    from bonescaffold.workflow.recipe import Recipe

    rng = np.random.default_rng([SWEEP_SALT, int(seed)])
    kind, model = bone_model(rng, input_cache)
    voxel = _voxel(rng, voxel_range)
    roi_d = _place_roi(model, rng, voxel)
    roi = Cylinder(
        p0=tuple(np.round(roi_d["p0"], 3)),
        p1=tuple(np.round(roi_d["p1"], 3)),
        radius=round(roi_d["radius"], 3),
    )
    toward = model.site_normal if model.site_normal is not None else _perpendicular(roi.axis, rng)
    approaches = _approaches(rng, roi, toward)
    bodies = ("a", "b")[: len(approaches)]
    fr = roi.frame()
    outward = {
        b: -approach_direction(fr, ap["angle_deg"], ap["elevation_deg"])
        for b, ap in zip(bodies, approaches, strict=True)
    }
    data: dict[str, Any] = {
        "input": dict(model.input),
        "voxel": voxel,
        "roi": roi.model_dump(),
        "cavity": {
            "n_layers": int(rng.integers(8, 41)),
            "convexity": 0.0 if rng.random() < 0.3 else round(float(rng.uniform(0, 1)), 3),
        },
        "guided": {
            "curves": _guide_curves(rng, model, roi),
            "n_affected": int(rng.integers(2, 21)),
        },
        "approach": approaches,
        "flange": _flanges(rng, model, roi, outward),
        "clearance_mm": _clearance(rng),
        "porous": {b: _porous(rng, voxel) for b in bodies if rng.random() < 0.5},
    }
    if len(bodies) == 2 and rng.random() < 0.3:
        data["split"] = {
            "offset_mm": round(float(rng.uniform(-3.0, 3.0)), 2),
            "rotation_deg": round(float(rng.uniform(-30.0, 30.0)), 2),
            "tilt_deg": round(float(rng.uniform(-20.0, 20.0)), 2),
        }
    if rng.random() < 0.25:
        data["export"] = {"adaptivity": round(float(rng.uniform(0.0, 1.0)), 3)}
    if rng.random() < 0.1:
        data.setdefault("export", {})["format"] = "both"
    extras = np.random.default_rng([SWEEP_SALT, int(seed), 1])
    data["porous"] = {b: _porous_extras(extras, p) for b, p in data["porous"].items()}
    recipe = Recipe.model_validate(data)
    summary = {
        "bone": model.name,
        "source": kind,
        "voxel": voxel,
        "roi": roi_d["mode"],
        "roi_radius_mm": roi.radius,
        "roi_length_mm": round(roi.length, 2),
        "approaches": len(approaches),
        "guides": len(recipe.guided.curves),
        "flanges": len(recipe.flange),
        "clearance_mm": recipe.clearance_mm,
        "porous": {b: p.architecture for b, p in recipe.porous.items()},
        "adaptivity": recipe.export.adaptivity,
        "format": recipe.export.format,
    }
    return recipe, summary


# ------------------------------------------------------------------------------------------
# refusals: does the message name a recipe key?
# ------------------------------------------------------------------------------------------
def recipe_key_paths(recipe) -> set[str]:
    """Every key path of ``recipe`` (``roi.radius``, ``flange.0.width``, ``porous.a.seed``,
    and the tables themselves: ``roi``, ``flange.0``, ``porous.a``)."""
    from pydantic import BaseModel

    paths: set[str] = set()

    def walk(value, prefix: str) -> None:
        if prefix:
            paths.add(prefix)
        if isinstance(value, BaseModel):
            for name in type(value).model_fields:
                walk(getattr(value, name), f"{prefix}.{name}" if prefix else name)
        elif isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{prefix}.{k}")
        elif isinstance(value, list | tuple) and prefix.split(".")[-1] in (
            "approach",
            "flange",
            "curves",
        ):
            for i, v in enumerate(value):
                walk(v, f"{prefix}.{i}")

    walk(recipe, "")
    return paths


_KEY_WORD = re.compile(r"\bkeys?\s+`?([A-Za-z_][\w.\[\]]*)")
_PATH = re.compile(r"\b[A-Za-z_]\w*(?:(?:\.\w+)|(?:\[\d+\]))+")
#: top-level keys that cannot be mistaken for an ordinary word
_DISTINCT_TOP = ("clearance_mm",)


def _norm_path(p: str) -> str:
    return re.sub(r"\[(\d+)\]", r".\1", p).strip(".`'\"")


def named_keys(message: str, recipe) -> list[str]:
    """The recipe key paths that ``message`` names (see the module docstring)."""
    valid = recipe_key_paths(recipe)
    found = []
    for m in _KEY_WORD.finditer(message):
        p = _norm_path(m.group(1))
        if p in valid:
            found.append(p)
    for m in _PATH.finditer(message):
        p = _norm_path(m.group(0))
        if "." in p and p in valid:
            found.append(p)
    for k in _DISTINCT_TOP:
        if re.search(rf"\b{k}\b", message):
            found.append(k)
    return sorted(set(found))


def normalise_reason(message: str) -> str:
    """A refusal or defect message with numbers, coordinates and paths stripped (groups)."""
    s = re.sub(r"(?:/[\w.+\-]+)+/?", "<path>", message)
    while re.search(r"\[[^\[\]]*\]", s):  # innermost brackets first: nested lists collapse
        s = re.sub(r"\[[^\[\]]*\]", "\x00", s)
    s = s.replace("\x00", "[…]")
    s = re.sub(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", "#", s)
    s = re.sub(r"'[^'\s]*'", "'…'", s)  # quoted names ('a'), not possessives
    return " ".join(s.split())[:200]


# ------------------------------------------------------------------------------------------
# the independent checks of the written outputs
# ------------------------------------------------------------------------------------------
def _manifold(mesh):
    import manifold3d as m3d

    m = m3d.Manifold(
        m3d.Mesh(
            vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float32),
            tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint32),
        )
    )
    status = m.status()
    if status != m3d.Error.NoError:
        raise ValueError(f"manifold3d rejects it: {status.name}")
    return m


def insertion_overlaps(
    bone, bodies: dict, directions: dict, order: list[str], steps: int = INSERTION_STEPS
) -> dict[str, dict]:
    """Per body (in insertion order): the largest overlap volume (mm³) of its mesh, slid back
    to ``p − s·d`` for ``s`` from 0 to past every obstacle, with the bone and the bodies seated
    before it, by exact mesh Booleans; and the travel where it happens.

    Parameters
    ----------
    bone : the bone mesh (``bone.stl``, read back), any number of shells.
    bodies : name → body mesh (read back).
    directions : name → unit insertion direction (``insertion.json``).
    order : insertion order.
    """
    import manifold3d as m3d

    obstacle = _manifold(bone)
    out = {}
    for name in order:
        body = _manifold(bodies[name])
        d = np.asarray(directions[name], float)
        d = d / np.linalg.norm(d)
        bv = np.asarray(bodies[name].vertices)
        ov = obstacle.to_mesh().vert_properties[:, :3]
        s_end = float((bv @ d).max() - (ov @ d).min()) + 1.0 if len(ov) else 0.0
        travels = np.concatenate([[0.0], np.linspace(s_end / steps, s_end, steps)])
        # the obstacle within the region the body sweeps (exact: every position lies in it)
        lo, hi = bv.min(axis=0), bv.max(axis=0)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])  # fmt: skip
        swept = m3d.Manifold.hull_points(np.vstack([corners, corners - s_end * d]))
        near = obstacle ^ swept
        worst, at = 0.0, 0.0
        if not near.is_empty():
            for s in travels:
                v = (body.translate(tuple(-s * d)) ^ near).volume()
                if v > worst:
                    worst, at = float(v), float(s)
        out[name] = {"max_overlap_mm3": worst, "at_travel_mm": at, "travel_end_mm": s_end}
        obstacle = obstacle + body
    return out


def check_outputs(folder: Path, recipe) -> tuple[list[str], dict]:
    """The defects of a written output folder (empty when it passes) and the measurements."""
    from bonescaffold.errors import BonescaffoldError
    from bonescaffold.mesh.check import check_mesh
    from bonescaffold.mesh.io import read_mesh

    problems: list[str] = []
    details: dict[str, Any] = {"meshes": {}}
    fmts = ["stl", "3mf"] if recipe.export.format == "both" else [recipe.export.format]
    stems = [f"solid_{b}" for b in recipe.bodies]
    stems += [f"porous_{b}_{recipe.porous[b].architecture}" for b in recipe.porous]
    read: dict[str, Any] = {}
    for stem in ["bone", *stems]:
        for fmt in fmts:
            path = folder / f"{stem}.{fmt}"
            if not path.exists():
                problems.append(f"{path.name} was not written")
                continue
            try:
                mesh = read_mesh(path)
            except BonescaffoldError as err:  # the reader refuses what the run wrote
                problems.append(f"{path.name} cannot be read back: {err}".replace(str(folder), ""))
                continue
            rep = check_mesh(mesh)
            e_min = float(rep.edge_length_mm["min"])
            details["meshes"][path.name] = {
                "triangles": rep.triangles,
                "shells": rep.shells,
                "printable": rep.printable,
                "min_edge_mm": e_min,
            }
            if not rep.printable:
                bad = {k: getattr(rep, k) for k in (
                    "boundary_edges", "misoriented_edges", "non_manifold_edges",
                    "non_manifold_vertices", "degenerate_faces", "duplicate_faces",
                    "self_intersecting_faces") if getattr(rep, k)}  # fmt: skip
                problems.append(f"{path.name} read back is not printable: {bad}")
            if stem != "bone" and rep.shells != 1:
                problems.append(f"{path.name} has {rep.shells} shells")
            if e_min < MIN_EDGE_MM:
                problems.append(f"{path.name} has an edge of {e_min:.2e} mm (< {MIN_EDGE_MM})")
            if fmt == "stl":
                read[stem] = mesh
    # not a defect by the sweep's rules, but worth a look: a porous body without pores
    for b, pp in recipe.porous.items():
        solid, porous = read.get(f"solid_{b}"), read.get(f"porous_{b}_{pp.architecture}")
        if solid is not None and porous is not None and solid.volume > 0:
            poro = 1.0 - porous.volume / solid.volume
            details.setdefault("porosity_mesh", {})[b] = round(float(poro), 4)
            if poro < NO_PORES:
                details.setdefault("notes", []).append(
                    f"porous body {b} ({pp.architecture}) has no pores: mesh porosity {poro:.3f}"
                )
    ins_path = folder / "insertion.json"
    if not ins_path.exists():
        problems.append("insertion.json was not written")
        return problems, details
    ins = json.loads(ins_path.read_text())
    solids = {b: read.get(f"solid_{b}") for b in recipe.bodies}
    if "bone" in read and all(m is not None for m in solids.values()):
        dirs = {b: ins["bodies"][b]["direction"] for b in ins["order"]}
        try:
            ov = insertion_overlaps(read["bone"], solids, dirs, ins["order"])
        except ValueError as err:
            problems.append(f"insertion check: {err}")
            ov = {}
        details["insertion"] = {
            b: {**v, "reported_mm3": ins["bodies"][b]["max_overlap_mm3"]} for b, v in ov.items()
        }
        for b, v in ov.items():
            if v["max_overlap_mm3"] > MAX_OVERLAP_MM3:
                problems.append(
                    f"body {b} overlaps by {v['max_overlap_mm3']:.2f} mm³ at "
                    f"{v['at_travel_mm']:.1f} mm of travel (insertion.json reports "
                    f"{ins['bodies'][b]['max_overlap_mm3']:.2f} mm³)"
                )
    return problems, details


# ------------------------------------------------------------------------------------------
# running one recipe
# ------------------------------------------------------------------------------------------
#: the input bone meshes of this process, by their stage key (the workflow's first stage is
#: pure; keeping it spares re-meshing the phantom for every recipe drawn on it)
_BONE_MESHES: dict[str, Any] = {}


@contextlib.contextmanager
def _captured_stderr():
    """Everything written to stderr (Python and file-descriptor level) and every warning."""
    buf = io.StringIO()
    sys.stderr.flush()
    saved = os.dup(2)
    tmp = tempfile.TemporaryFile(mode="w+b")
    os.dup2(tmp.fileno(), 2)
    result: dict[str, Any] = {}
    try:
        with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stderr(buf):
            warnings.resetwarnings()
            warnings.simplefilter("always")
            for cat in (DeprecationWarning, PendingDeprecationWarning, ImportWarning,
                        ResourceWarning):  # fmt: skip
                warnings.simplefilter("ignore", cat)  # hidden from users by default too
            yield result
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        tmp.seek(0)
        text = tmp.read().decode("utf-8", "replace") + buf.getvalue()
        tmp.close()
        result["stderr"] = text
        result["warnings"] = [f"{w.category.__name__}: {w.message}" for w in caught]


def _run_workflow(recipe, out: Path, timings: dict) -> None:
    """``Workflow(recipe)`` and ``write_outputs`` into ``out``; the stage times into
    ``timings`` (also when a stage raises)."""
    from bonescaffold.workflow.run import Workflow, write_outputs

    wf = Workflow(recipe)
    key = wf.graph.key("bone_mesh")
    if key in _BONE_MESHES:
        wf.graph.memory.put(key, _BONE_MESHES[key], set())
    try:
        write_outputs(wf, out)
    finally:
        timings.update(wf.graph.timings)
        if key not in _BONE_MESHES and key in wf.graph.memory:
            _BONE_MESHES[key] = wf.graph.memory[key]


def run_one(
    seed: int,
    *,
    voxel_range: tuple[float, float] = DEFAULT_VOXEL_RANGE,
    input_cache: Path | None = None,
    keep: Path | None = None,
) -> dict:
    """Generate, run and classify one recipe; the results-file record.

    Parameters
    ----------
    seed : the recipe's seed.
    voxel_range : passed to :func:`generate_recipe`.
    input_cache : folder of the carved bones.
    keep : write the outputs here (and keep them) instead of a temporary folder.
    """
    from bonescaffold.errors import BonescaffoldError

    rec: dict[str, Any] = {"seed": int(seed), "voxel_range": list(voxel_range)}
    try:
        recipe, summary = generate_recipe(seed, voxel_range=voxel_range, input_cache=input_cache)
    except Exception as exc:  # the sweep's own fault (e.g. a schema it does not follow)
        reason = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
        rec.update(bone="?", source="?", voxel=None, seconds=0.0, outcome="generator-error",
                   reason=reason[:500], group=normalise_reason(reason), details={})  # fmt: skip
        return rec
    rec.update(summary)
    outcome, reason, details = "pass", "", {}
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        if keep is None:
            out = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="sweep-")))
        else:
            out = Path(keep)
        err: BaseException | None = None
        timings: dict[str, float] = {}
        with _captured_stderr() as captured:
            try:
                _run_workflow(recipe, out, timings)
            except Exception as exc:  # classified below, never re-raised
                err = exc
                tb = traceback.format_exc()
        rec["seconds"] = round(time.perf_counter() - t0, 3)
        slow = sorted(timings.items(), key=lambda kv: -kv[1])[:4]
        rec["slowest_stages"] = {k: round(v, 2) for k, v in slow}
        if isinstance(err, BonescaffoldError):
            msg = str(err)
            keys = named_keys(msg, recipe)
            if "\n" in msg:
                outcome, reason = "defect", f"refusal on several lines: {msg!r}"
            elif not keys:
                outcome, reason = "defect", f"refusal names no recipe key: {msg}"
            else:
                outcome, reason = "refused", msg
                details["keys"] = keys
        elif err is not None:
            outcome = "defect"
            reason = f"{type(err).__name__}: {err}"
            details["traceback"] = tb[-4000:]
        else:
            t1 = time.perf_counter()
            try:
                problems, details = check_outputs(out, recipe)
            except Exception as exc:  # an output the checks cannot even take in
                problems = [f"checking the outputs fails: {type(exc).__name__}: {exc}"]
                details = {"traceback": traceback.format_exc()[-4000:]}
            rec["check_seconds"] = round(time.perf_counter() - t1, 3)
            if problems:
                outcome, reason = "defect", "; ".join(problems)
        noise = [w for w in captured["warnings"]]
        if captured["stderr"].strip():
            noise.append("stderr: " + captured["stderr"].strip()[-500:])
        if noise:
            details["stderr"] = noise
            if outcome != "defect":
                outcome, reason = "defect", "printed to stderr: " + " | ".join(noise)[:500]
    rec.update(outcome=outcome, reason=reason, group=normalise_reason(reason), details=details)
    return rec


def repro_command(seed: int, voxel_range: tuple[float, float]) -> str:
    """The one-liner that reruns one recipe."""
    extra = (
        ""
        if tuple(voxel_range) == DEFAULT_VOXEL_RANGE
        else (f" --voxel-range {voxel_range[0]:g} {voxel_range[1]:g}")
    )
    return f".venv/bin/python benchmarks/sweep_recipes.py --seed {seed}{extra}"


# ------------------------------------------------------------------------------------------
# the sweep
# ------------------------------------------------------------------------------------------
def read_results(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            with contextlib.suppress(json.JSONDecodeError):  # a line cut by an interrupt
                out.append(json.loads(line))
    return out


def summary_text(records: list[dict]) -> str:
    """Counts by outcome and by refusal reason, defects by class with example seeds, timing."""
    lines = []
    n = len(records)
    by = Counter(r["outcome"] for r in records)
    secs = [r["seconds"] + r.get("check_seconds", 0.0) for r in records]
    kinds = ["pass", "refused", "defect", *sorted(set(by) - {"pass", "refused", "defect"})]
    lines.append(f"{n} recipes: " + ", ".join(f"{by[k]} {k}" for k in kinds))
    if n:
        run = [r["seconds"] for r in records]
        chk = [r.get("check_seconds", 0.0) for r in records]
        lines.append(
            f"seconds per recipe: mean {np.mean(secs):.1f} (workflow {np.mean(run):.1f} + "
            f"checks {np.mean(chk):.1f}), median {np.median(secs):.1f}, max {np.max(secs):.1f}"
        )
        by_src = defaultdict(Counter)
        for r in records:
            by_src[r["source"]][r["outcome"]] += 1
        lines.append("by source: " + "; ".join(
            f"{s} {c['pass']}/{c['refused']}/{c['defect']}" for s, c in sorted(by_src.items())
        ) + "  (pass/refused/defect)")  # fmt: skip
    for outcome in kinds[1:]:
        groups: dict[str, list[dict]] = defaultdict(list)
        for r in records:
            if r["outcome"] == outcome:
                groups[r["group"]].append(r)
        if not groups:
            continue
        lines.append("")
        lines.append(f"{outcome} by reason:")
        for g, rs in sorted(groups.items(), key=lambda kv: -len(kv[1])):
            seeds = ", ".join(str(r["seed"]) for r in rs[:8]) + (" …" if len(rs) > 8 else "")
            lines.append(f"  {len(rs):4d}  {g}")
            lines.append(f"        seeds {seeds}")
    noted: dict[str, list[int]] = defaultdict(list)
    for r in records:
        for note in r.get("details", {}).get("notes", []):
            noted[normalise_reason(note)].append(r["seed"])
    if noted:
        lines.append("")
        lines.append("notes (outputs that pass, but worth a look):")
        for g, seeds in sorted(noted.items(), key=lambda kv: -len(kv[1])):
            more = " …" if len(seeds) > 8 else ""
            lines.append(f"  {len(seeds):4d}  {g}")
            lines.append(f"        seeds {', '.join(map(str, seeds[:8]))}{more}")
    defects = [r for r in records if r["outcome"] == "defect"]
    if defects:
        lines.append("")
        lines.append("defects:")
        for r in defects:
            lines.append(f"  seed {r['seed']} ({r['bone']}, voxel {r['voxel']}): "
                         f"{r['reason'][:300]}")  # fmt: skip
    return "\n".join(lines)


def _work(args: tuple) -> dict:
    seed, voxel_range, cache = args
    return run_one(seed, voxel_range=tuple(voxel_range), input_cache=Path(cache))


def sweep(
    seeds: list[int],
    out: Path,
    *,
    jobs: int = 1,
    voxel_range: tuple[float, float] = DEFAULT_VOXEL_RANGE,
    input_cache: Path | None = None,
    progress: bool = True,
) -> list[dict]:
    """Run the seeds not yet in ``out`` (appending a line each), return every record of
    ``seeds`` in the file."""
    done = {r["seed"] for r in read_results(out)}
    todo = [s for s in seeds if s not in done]
    cache = str(input_cache or default_input_cache())
    out.parent.mkdir(parents=True, exist_ok=True)

    def record(rec: dict, fh) -> None:
        fh.write(json.dumps(rec) + "\n")
        fh.flush()
        if progress:
            print(f"seed {rec['seed']:5d} {rec['outcome']:8s} {rec['seconds']:6.1f} s  "
                  f"{rec['bone']:22s} {rec['reason'][:90]}", flush=True)  # fmt: skip

    with open(out, "a", encoding="utf-8") as fh:
        if jobs <= 1:
            for s in todo:
                record(run_one(s, voxel_range=voxel_range, input_cache=Path(cache)), fh)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            # the cores are shared between the workers: give each its share of threads
            share = str(max(1, (os.cpu_count() or 2) // jobs))
            os.environ["NUMBA_NUM_THREADS"] = share
            os.environ["OMP_NUM_THREADS"] = share
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
                futs = [pool.submit(_work, (s, voxel_range, cache)) for s in todo]
                for f in as_completed(futs):
                    record(f.result(), fh)
    wanted = set(seeds)
    return [r for r in read_results(out) if r["seed"] in wanted]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100, help="number of seeds")
    ap.add_argument("--start", type=int, default=0, help="first seed")
    ap.add_argument("--out", type=Path, default=Path("sweep.jsonl"), help="JSON lines results")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    ap.add_argument("--voxel-range", type=float, nargs=2, default=DEFAULT_VOXEL_RANGE,
                    metavar=("LO", "HI"), help="voxel range, mm (default 0.3 0.5)")  # fmt: skip
    ap.add_argument("--input-cache", type=Path, default=None, help="folder of carved bones")
    ap.add_argument("--seed", type=int, default=None, help="run and show this one recipe")
    ap.add_argument("--keep", type=Path, default=None, help="with --seed: keep outputs here")
    ap.add_argument("--toml", type=Path, default=None, help="with --seed: write the recipe")
    a = ap.parse_args(argv)
    vr = (float(a.voxel_range[0]), float(a.voxel_range[1]))
    if a.seed is not None:
        from bonescaffold.workflow.recipe import recipe_to_toml

        recipe, _ = generate_recipe(a.seed, voxel_range=vr, input_cache=a.input_cache)
        text = recipe_to_toml(recipe)
        if a.toml:
            a.toml.write_text(text)
        print(text)
        rec = run_one(a.seed, voxel_range=vr, input_cache=a.input_cache, keep=a.keep)
        print(json.dumps(rec, indent=1))
        return 0 if rec["outcome"] != "defect" else 1
    seeds = list(range(a.start, a.start + a.n))
    t0 = time.perf_counter()
    records = sweep(seeds, a.out, jobs=a.jobs, voxel_range=vr, input_cache=a.input_cache)
    print()
    print(summary_text(records))
    print(f"wall time of this invocation: {time.perf_counter() - t0:.0f} s; results in {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
