"""The recipe: every design decision as a number or a curve, in a TOML file that replays it.

Validation happens before any computation; an error names the key and its line in the file.
The recipe written next to the outputs records the resolved value of every default, the
input's SHA-256 and the software versions, so ``bonescaffold run`` on it replays the design.
"""

from __future__ import annotations

import hashlib
import math
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ..atomic import write_text_atomic
from ..design.approach import ApproachParams
from ..design.cavity_fill import CavityFillParams, GuidedFillParams
from ..design.flanges import FlangeParams
from ..design.frame import Cylinder
from ..design.split import SplitPlaneParams
from ..errors import InputError, ResourceError
from ..porous.api import PorousParams

BODY_NAMES = ("a", "b")
#: grids of the bone box (the ROI cylinder's box plus the bone margin) a run holds at its
#: peak: measured 3.6 for two bodies at 0.3 mm without porous conversion, which adds more
WORKFLOW_GRIDS = 6
#: share of the available memory a run may plan to use
RUN_SHARE_OF_RAM = 0.8
#: a ROI cylinder whose diameter and length are both within this (mm) is not itself absurd:
#: when it does not fit, the voxel is what to change
PLAUSIBLE_ROI_MM = 400.0

#: margin (mm) around the ROI cylinder kept of the bone, for shadows cast from just outside it
BONE_MARGIN_MM = 15.0


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class InputSpec(_Strict):
    """Exactly one of: a bone mesh, a label volume, or the built-in phantom."""

    mesh: str | None = None
    volume: str | None = None
    labels: list[int] | None = Field(None, min_length=1)
    threshold: float | None = None
    phantom_seed: int | None = Field(None, ge=0)
    units: Literal["mm", "cm", "m", "in"] = "mm"
    sha256: str | None = Field(None, description="of the input file, recorded by run")

    @model_validator(mode="after")
    def _one_source(self):
        given = [k for k in ("mesh", "volume", "phantom_seed") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of input.mesh, input.volume, input.phantom_seed"
                + (f" (got {', '.join(given)})" if given else "")
            )
        if self.volume is None and (self.labels is not None or self.threshold is not None):
            raise ValueError("input.labels / input.threshold only apply to input.volume")
        return self


class ExportParams(_Strict):
    format: Literal["stl", "3mf", "both"] = "stl"
    adaptivity: float = Field(0.0, ge=0.0, le=1.0)
    min_edge_mm: float = Field(1e-3, gt=0.0, le=0.05)


class EvaluationParams(_Strict):
    nozzle_mm: float = Field(0.4, gt=0, le=5, description="printer nozzle: warn below it")
    min_pore_voxels: int = Field(8, ge=1, description="smaller pore pieces are slivers")
    histogram_bins: int = Field(20, ge=2, le=200)


class Recipe(_Strict):
    """A whole scaffold design (units: mm, degrees)."""

    input: InputSpec
    voxel: float = Field(0.3, gt=0.0, le=5.0, description="lattice spacing, mm")
    roi: Cylinder
    cavity: CavityFillParams = CavityFillParams()
    guided: GuidedFillParams = GuidedFillParams()
    approach: list[ApproachParams] = Field(default_factory=lambda: [ApproachParams()])
    split: SplitPlaneParams = SplitPlaneParams()
    flange: list[FlangeParams] = Field(default_factory=list)
    #: ≤ 0: a positive offset would grow the scaffold into the bone it has to slide past
    clearance_mm: float = Field(-0.1, ge=-2.0, le=0.0)
    porous: dict[str, PorousParams] = Field(
        default_factory=dict, description="architecture per body: [porous.a], [porous.b]"
    )
    evaluation: EvaluationParams = EvaluationParams()
    export: ExportParams = ExportParams()
    provenance: dict[str, str] = Field(
        default_factory=dict, description="versions that wrote it (not part of the design)"
    )

    @field_validator("approach")
    @classmethod
    def _n_approaches(cls, v):
        if not 1 <= len(v) <= 2:
            raise ValueError(f"give one or two [[approach]] tables, got {len(v)}")
        return v

    @model_validator(mode="after")
    def _bodies(self):
        bodies = self.bodies
        for i, f in enumerate(self.flange):
            if f.body not in bodies:
                raise ValueError(
                    f"flange {i} is on body {f.body!r} but there is only one approach (body 'a')"
                )
        for name in self.porous:
            if name not in bodies:
                raise ValueError(
                    f"porous.{name}: there is no body {name!r} "
                    f"({len(self.approach)} approach{'es' if len(self.approach) > 1 else ''}: "
                    f"bodies {', '.join(bodies)})"
                )
        return self

    @property
    def bodies(self) -> tuple[str, ...]:
        return BODY_NAMES[: len(self.approach)]


# reading and writing ----------------------------------------------------------------------------
def _line_of(text: str, loc: tuple) -> int | None:
    """Best-effort line number (1-based) of the key at pydantic location ``loc`` in TOML text."""
    table: list[str] = []
    counts: dict[str, int] = {}
    keys = [str(p) for p in loc if not isinstance(p, int)]
    idx = [p for p in loc if isinstance(p, int)]
    want_table, want_key = keys[:-1], keys[-1] if keys else None
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        m = re.match(r"^\[\[\s*([^\]]+?)\s*\]\]$", line) or re.match(r"^\[\s*([^\]]+?)\s*\]$", line)
        if m:
            table = m.group(1).split(".")
            name = ".".join(table)
            counts[name] = counts.get(name, -1) + 1
            if table == keys and (not idx or counts[name] == idx[0]):
                return n
            continue
        if want_key and re.match(rf"^{re.escape(want_key)}\s*=", line):
            name = ".".join(table)
            if table == want_table and (not idx or counts.get(name, 0) == idx[0]):
                return n
            if not want_table and not table:
                return n
    return None


def _key_loc(data: Any, loc: tuple) -> tuple:
    """``loc`` up to the key whose line holds the error: an index into an array of tables
    (``flange.0``) is kept, an index into a value (``roi.p1.1``, a point of a curve) is not."""
    out: list = []
    node = data
    for part in loc:
        if isinstance(part, int):
            tables = isinstance(node, list) and node and all(isinstance(x, dict) for x in node)
            if not tables:
                break
            out.append(part)
            node = node[part] if 0 <= part < len(node) else None
            continue
        out.append(part)
        node = node.get(part) if isinstance(node, dict) else None
    return tuple(out)


def _format_error(err: ValidationError, text: str, path: Path) -> str:
    e = err.errors()[0]
    loc = tuple(e["loc"])
    key = ".".join(str(p) for p in loc) or "(top level)"
    try:
        line = _line_of(text, _key_loc(tomllib.loads(text), loc))
    except tomllib.TOMLDecodeError:  # validated dicts that did not come from TOML text
        line = None
    where = f"line {line}, " if line else ""
    msg = e["msg"].removeprefix("Value error, ")
    value = e.get("input")
    scalar = isinstance(value, bool | int | float) or (isinstance(value, str) and len(value) <= 40)
    if scalar and "got " not in msg:
        msg += f" (got {value!r})"  # the value as read: nan, inf, 1e300, 'many'
    more = f" (+{len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    return f"{where}key {key}: {msg}{more}"


def parse_recipe(text: str, path: str | Path = "<recipe>") -> Recipe:
    """Validate TOML text into a :class:`Recipe`, or raise one-line :class:`InputError`."""
    path = Path(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML: {exc}", path) from exc
    try:
        recipe = Recipe.model_validate(data)
    except ValidationError as exc:
        raise InputError(_format_error(exc, text, path), path) from exc
    check_resources(recipe, path, text)
    return recipe


def check_resources(recipe: Recipe, path: str | Path = "<recipe>", text: str = "") -> None:
    """Refuse a recipe whose grids would not fit in memory, before anything is computed.

    The largest grid of a run is the bone around the ROI cylinder (its box plus the bone
    margin, at ``voxel``); a run holds about ``WORKFLOW_GRIDS`` of those at its peak.

    Raises
    ------
    ResourceError
        One line naming the key to change (``roi.radius``, ``roi.p1`` or ``voxel``, with its
        line in ``text`` when given), the grid and the memory it needs.
    """
    import psutil

    from ..kernel.levelset import DEFAULT_BAND_VOXELS, DTYPE, index_box

    h = recipe.voxel
    lo, hi = recipe.roi.bounds()
    _, shape = index_box(
        lo - BONE_MARGIN_MM, hi + BONE_MARGIN_MM, h, pad_mm=(DEFAULT_BAND_VOXELS + 1) * h
    )
    grid = math.prod(shape) * np.dtype(DTYPE).itemsize
    need = WORKFLOW_GRIDS * grid
    avail = psutil.virtual_memory().available
    if need <= RUN_SHARE_OF_RAM * avail:
        return
    cyl = recipe.roi
    diameter, length = 2.0 * cyl.radius, cyl.length
    if max(diameter, length) <= PLAUSIBLE_ROI_MM:
        loc: tuple[str, ...] = ("voxel",)
    elif diameter >= length:
        loc = ("roi", "radius")
    else:
        loc = ("roi", "p1")
    line = _line_of(text, loc) if text else None
    where = f"line {line}, " if line else ""
    gib = 2.0**30
    raise ResourceError(
        f"{where}key {'.'.join(loc)}: the ROI cylinder (radius {cyl.radius:g} mm, length "
        f"{length:g} mm) plus the {BONE_MARGIN_MM:g} mm bone margin is a grid of "
        f"{'x'.join(map(str, shape))} voxels at voxel {h:g} mm: {grid / gib:.1f} GiB per grid, "
        f"about {need / gib:.1f} GiB for the run, more than {RUN_SHARE_OF_RAM:.0%} of the "
        f"{avail / gib:.1f} GiB available; make roi.radius or the ROI length (roi.p0 to "
        "roi.p1) smaller, or the voxel larger",
        path,
    )


def load_recipe(path: str | Path) -> Recipe:
    """Read and validate a recipe file; input paths are resolved relative to it."""
    path = Path(path)
    if not path.is_file():
        raise InputError("recipe file not found", path)
    recipe = parse_recipe(path.read_text(encoding="utf-8"), path)
    inp = recipe.input
    for key in ("mesh", "volume"):
        value = getattr(inp, key)
        if value is None:
            continue
        p = Path(value)
        if not p.is_absolute():
            p = (path.parent / p).resolve()
        if not p.exists():
            line = _line_of(path.read_text(encoding="utf-8"), ("input", key))
            where = f"line {line}, " if line else ""
            raise InputError(f"{where}key input.{key}: file not found: {p}", path)
        inp = inp.model_copy(update={key: str(p)})
    return recipe.model_copy(update={"input": inp})


def sha256_file(path: str | Path) -> str:
    """SHA-256 of an input file, or of a DICOM series folder: of the names and contents of
    the files the reader looks at (its visible top-level files, sorted by name)."""
    h = hashlib.sha256()
    path = Path(path)
    files = (
        sorted(q for q in path.iterdir() if q.is_file() and not q.name.startswith("."))
        if path.is_dir()
        else [path]
    )
    for f in files:
        if path.is_dir():  # name and size first: file boundaries are part of the digest
            h.update(f"{f.name}\0{f.stat().st_size}\0".encode())
        with open(f, "rb") as fh:
            for chunk in iter(lambda fh=fh: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def _clean(value: Any) -> Any:
    """JSON/TOML-friendly: drop None (TOML has no null), tuples to lists."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def recipe_to_toml(recipe: Recipe, header: str = "") -> str:
    body = tomli_w.dumps(_clean(recipe.model_dump(mode="json")))
    return header + body


def write_recipe(recipe: Recipe, path: str | Path, *, versions: dict[str, str]) -> None:
    """Write the resolved recipe (every default explicit, the input's SHA-256, versions)."""
    header = (
        "# bonescaffold resolved recipe: `bonescaffold run` on this file replays the design.\n\n"
    )
    resolved = recipe.model_copy(update={"provenance": dict(sorted(versions.items()))})
    write_text_atomic(path, recipe_to_toml(resolved, header))


def with_voxel(recipe: Recipe, voxel: float, path: str | Path = "<recipe>") -> Recipe:
    """``recipe`` at another voxel size (a draft), validated as if the file said it."""
    data = recipe.model_dump(mode="json")
    data["voxel"] = voxel
    try:
        out = Recipe.model_validate(data)
    except ValidationError as exc:
        raise InputError(f"--voxel {voxel}: {exc.errors()[0]['msg']}", path) from exc
    check_resources(out, path)
    return out
