"""The design studio's state, without a browser: the case, the recipe and its history, the
warm workflow, what the last computation showed and what the engine refused.

The page (:mod:`bonescaffold.app.server`) only turns controls and clicks into calls of
:class:`Studio` and draws what :meth:`Studio.compute` returns; everything here is testable
without one.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import BonescaffoldError, InputError, ParameterError
from ..mesh.core import Mesh
from ..workflow.recipe import Recipe, load_recipe, parse_recipe, recipe_to_toml, with_voxel
from ..workflow.recipe_keys import set_key
from ..workflow.run import Workflow, write_outputs
from .display import DISPLAY_TRIANGLES, display_mesh
from .edits import Placement, default_roi
from .history import History
from .picking import Hit, RayPicker
from .workdir import inside, kind_of

#: voxel (mm) of the preview while a control is being dragged
DRAFT_VOXEL_MM = 0.4
#: a volume's bone surface for pointing and display is contoured at its own spacing, but at
#: least this fine (mm) and at most this coarse
VOLUME_VIEW_VOXEL_MM = (0.5, 1.5)


class Superseded(Exception):
    """A newer edit is waiting: this computation stopped between two stages."""


@dataclass
class Preview:
    """What one computation produced for the page (meshes in mm, as the files store them)."""

    recipe: Recipe
    voxel: float
    draft: bool
    solids: dict[str, Mesh] = field(default_factory=dict)
    porous: dict[str, Mesh] = field(default_factory=dict)
    insertion: dict[str, dict] = field(default_factory=dict)
    order: tuple[str, ...] = ()
    directions: dict[str, list[float]] = field(default_factory=dict)
    plane: tuple[list[float], list[float]] | None = None  # the split plane: point, normal
    evaluation: dict[str, dict] = field(default_factory=dict)
    checks: dict[str, dict] = field(default_factory=dict)
    stages: list[tuple[str, float]] = field(default_factory=list)  # what ran, seconds each
    seconds: float = 0.0  # the whole computation
    solids_seconds: float = 0.0  # until the solid bodies were meshed (what the page shows first)
    complete: bool = False  # every step ran (not stopped by a newer edit or a refusal)


@dataclass
class Refusal:
    """The engine's last refusal: the recipe key it names (from the root, e.g.
    ``flange.0.line``; empty when it names none) and the one-line message."""

    key: str
    message: str

    def concerns(self, prefix: str) -> bool:
        """True when the refusal belongs to the control group of ``prefix`` (``flange``,
        ``approach.1``, ``porous.a``, …)."""
        return self.key == prefix or self.key.startswith(prefix + ".")


class Studio:
    """One case being designed: its bone, recipe history and warm workflow.

    Parameters
    ----------
    recipe : the starting recipe (input paths absolute).
    workdir : the folder the page may read and write (see :mod:`bonescaffold.app.workdir`).
    source : the recipe's file and text when it was opened from one (saving an unchanged
        recipe writes that text back byte for byte).
    cache_dir : the workflow's disk cache (None: memory only).
    draft_voxel : the lattice spacing (mm) of the drafts shown while a control is dragged
        (used when it is coarser than the recipe's voxel).
    bone : the bone surface (world mm) and the labels of its label volume ([] for a mesh or
        the phantom), when already at hand; None: read or built from ``recipe.input``.
    display_triangles : the most triangles of a mesh drawn in the browser (0: full detail);
        see :mod:`.display`.
    """

    def __init__(
        self,
        recipe: Recipe,
        workdir: Path,
        *,
        source: tuple[Path, str] | None = None,
        cache_dir: Path | None = None,
        draft_voxel: float = DRAFT_VOXEL_MM,
        bone: tuple[Mesh, list[int]] | None = None,
        display_triangles: int = DISPLAY_TRIANGLES,
    ) -> None:
        self.workdir = Path(workdir).resolve()
        self.source = source
        self.history = History.start(recipe)
        self.placement = Placement()
        self.draft_voxel = float(draft_voxel)
        self.cache_dir = cache_dir
        self.refusal: Refusal | None = None
        self.last: Preview | None = None
        self._wf: Workflow | None = None
        self._gesture: str | None = None  # the key of the control being dragged
        self._draft_warm = False  # the draft voxel's upstream stages are cached
        # (``bone``: the surface and labels :meth:`open` already read, not read again)
        self.bone, self.labels = _bone_surface(recipe) if bone is None else bone
        self.picker = RayPicker(self.bone)
        self.display_triangles = 0
        self.bone_view = self.bone
        self.set_display_triangles(display_triangles)

    def set_display_triangles(self, n: int) -> None:
        """Draw every mesh with at most ``n`` triangles (0: full detail); the bone's drawn
        mesh (:attr:`bone_view`) follows. Picking keeps the full-resolution bone."""
        n = int(n)
        if n == self.display_triangles:
            return
        self.bone_view = display_mesh(self.bone, n)
        self.display_triangles = n

    # opening ---------------------------------------------------------------------------
    @classmethod
    def open(
        cls,
        workdir: Path,
        name: str | None = None,
        *,
        label: int | None = None,
        threshold: float | None = None,
        **kw,
    ) -> Studio:
        """A studio on an entry of ``workdir``: a recipe (``.toml``), a bone mesh, a label
        volume or DICOM folder (``label``: the bone's label, default all non-zero; or
        ``threshold``: bone from this intensity up, e.g. 250 HU for a CT series), or the
        phantom (``name`` None)."""
        workdir = Path(workdir).resolve()
        if name is None:
            from ..workflow.demo import phantom_recipe

            return cls(phantom_recipe(), workdir, **kw)
        path = inside(workdir, name)
        if not path.exists():
            raise InputError(f"{name}: no such file in the working folder {workdir}")
        kind = kind_of(path)
        if kind == "recipe":
            text = path.read_text(encoding="utf-8")
            parse_recipe(text, path)  # the one-line error names the line
            return cls(load_recipe(path), workdir, source=(path, text), **kw)
        if kind == "mesh":
            from ..mesh.io import read_mesh

            mesh = read_mesh(path)
            data = {"input": {"mesh": str(path)}, "roi": default_roi(mesh.vertices)}
            return cls(Recipe.model_validate(data), workdir, bone=(mesh, []), **kw)
        if kind in ("volume", "dicom"):
            spec = {"volume": str(path)}
            if label is not None:
                spec["labels"] = [int(label)]
            if threshold is not None:
                spec["threshold"] = float(threshold)
            surface, labels = _volume_surface(spec)
            data = {"input": spec, "roi": default_roi(surface.vertices)}
            return cls(Recipe.model_validate(data), workdir, bone=(surface, labels), **kw)
        raise InputError(
            f"{name}: open a recipe (.toml), a bone mesh (.stl, .obj, .ply, .3mf), a label "
            "volume (.nii, .nii.gz, .nrrd) or a DICOM folder"
        )

    # the recipe and its history ----------------------------------------------------------
    @property
    def recipe(self) -> Recipe:
        return self.history.current

    def edit(self, key: str, value, label: str | None = None, *, dragging: bool = False) -> Recipe:
        """Set one recipe key (see :func:`bonescaffold.app.edits.set_key`) as a new history
        step; a refused value raises :class:`ParameterError` naming ``key`` and changes
        nothing. ``dragging``: the value comes from a control still moving, so successive
        values of one drag are one step of the history."""
        new = set_key(self.recipe, key, value)
        merge = dragging and self._gesture == key
        self.history.push(label or f"{key} = {_shown(value)}", new, key=key, merge=merge)
        self._gesture = key if dragging else None
        return new

    def end_gesture(self) -> None:
        """The control being dragged was let go: its next edit is a new history step."""
        self._gesture = None

    def apply(self, recipe: Recipe, label: str) -> bool:
        """Record ``recipe`` as the next step (False when nothing changed)."""
        self._gesture = None
        return self.history.push(label, recipe)

    def undo(self) -> Recipe | None:
        self._gesture = None
        return self.history.undo()

    def redo(self) -> Recipe | None:
        self._gesture = None
        return self.history.redo()

    # pointing ----------------------------------------------------------------------------
    def click(self, origin, direction) -> tuple[Hit | None, Recipe | None]:
        """A click on the scene: the bone point hit (None: the ray missed the bone) and, when
        the click completes a placement, the new recipe (recorded in the history)."""
        hit = self.picker.pick(origin, direction)
        if hit is None:
            return None, None
        center = (
            self.picker.pick_center(origin, direction)
            if self.placement.tool.startswith("roi")
            else None
        )
        new, label = self.placement.click(self.recipe, hit, center)
        if new is not None:
            self.apply(new, label)
        return hit, new

    # computing ---------------------------------------------------------------------------
    def workflow(self, recipe: Recipe) -> Workflow:
        """The warm workflow, moved to ``recipe`` (only stages that depend on what changed
        re-run)."""
        if self._wf is None:
            self._wf = Workflow(recipe, cache_dir=self.cache_dir)
        else:
            self._wf = self._wf.edit(recipe)
        return self._wf

    def compute(
        self,
        recipe: Recipe | None = None,
        *,
        draft: bool = False,
        superseded: Callable[[], bool] = lambda: False,
        on_stage: Callable[[str], None] | None = None,
        on_meshes: Callable[[Preview], None] | None = None,
        on_mesh: Callable[[str, Mesh], None] | None = None,
        evaluate: bool = True,
    ) -> Preview:
        """Run the engine on ``recipe`` (default the current one) and return what to draw.

        ``draft``: at :attr:`draft_voxel` when that is coarser than the recipe's, without the
        porous conversion and the evaluation (a preview while a control moves). Between
        stages the computation stops (raises :class:`Superseded`) when ``superseded()`` says
        a newer edit waits. ``on_meshes`` is called as soon as the solid bodies are meshed;
        ``on_mesh(node, mesh)`` as soon as each mesh is (``solid/a``, ``porous/b``, …), while
        the engine goes on with the next one.
        A refusal of the engine is recorded in :attr:`refusal` and raised; the last good
        preview stays in :attr:`last`.
        """
        recipe = self.recipe if recipe is None else recipe
        run = recipe
        if draft and self.draft_voxel > recipe.voxel:
            run = with_voxel(recipe, self.draft_voxel)
        t0 = time.perf_counter()
        prev = Preview(recipe=recipe, voxel=run.voxel, draft=run is not recipe)
        wf = self.workflow(run)
        g = wf.graph

        def started(name: str) -> None:
            if on_stage is not None:
                on_stage(name)

        g.on_start = started
        g.on_done = lambda name, dt: prev.stages.append((name, dt))

        def step(name: str):
            if superseded():
                raise Superseded(name)
            return g.get(name)

        try:
            bodies = step("bodies")
            prev.order = tuple(bodies.order)
            prev.directions = {k: [float(x) for x in v] for k, v in bodies.directions.items()}
            if bodies.plane is not None:
                prev.plane = (bodies.plane.point.tolist(), bodies.plane.normal.tolist())
            for b in run.bodies:
                prev.solids[b] = step(f"solid_mesh_{b}")
                if on_mesh is not None:
                    on_mesh(f"solid/{b}", prev.solids[b])
            prev.seconds = prev.solids_seconds = time.perf_counter() - t0
            if on_meshes is not None:
                on_meshes(prev)
            for b, res in step("insertion").items():
                prev.insertion[b] = res.to_dict()
            if not prev.draft and evaluate:
                for b in run.bodies:
                    if b in run.porous:
                        prev.porous[b] = step(f"porous_mesh_{b}")
                        if on_mesh is not None:
                            on_mesh(f"porous/{b}", prev.porous[b])
                for b in run.bodies:
                    if b in run.porous:
                        prev.evaluation[b] = step(f"evaluation_{b}")
                for b in run.bodies:
                    prev.checks[f"solid_{b}"] = step(f"check_solid_mesh_{b}")
                    if b in run.porous:
                        prev.checks[f"porous_{b}"] = step(f"check_porous_mesh_{b}")
        except BonescaffoldError as err:
            self.refusal = Refusal(err.full_key or "", str(err))
            raise
        finally:
            g.on_start = g.on_done = None
        prev.complete = True
        prev.seconds = time.perf_counter() - t0
        self.refusal = None
        self.last = prev
        return prev

    def warm_draft(self, recipe: Recipe, superseded: Callable[[], bool] = lambda: False) -> bool:
        """Compute ``recipe``'s draft once, unseen, so that the first drag of a control finds
        the draft voxel's bone and cavity fill ready; True when it ran to the end. Stops
        between stages when ``superseded()``; a refusal is left to the real computation."""
        if self._draft_warm or not self.draft_voxel > recipe.voxel:
            return False
        g = self.workflow(with_voxel(recipe, self.draft_voxel)).graph
        try:
            for b in recipe.bodies:
                if superseded():
                    return False
                g.get(f"solid_mesh_{b}")
        except BonescaffoldError:
            return False
        self._draft_warm = True
        return True

    def colliding_points(self, body: str, travel_mm: float, max_points: int = 20_000) -> np.ndarray:
        """Where ``body``, ``travel_mm`` short of its seat on its way in, overlaps the bone or
        a body seated before it (world mm, (n, 3), at most ``max_points``, evenly thinned):
        the samples the insertion check counts at that step."""
        from ..evaluate.insertion import inside_points

        if self._wf is None:
            return np.zeros((0, 3))
        g = self._wf.graph
        bodies, solids, bone = g.get("bodies"), g.get("solids"), g.get("bone")
        d = np.asarray(bodies.directions[body], dtype=np.float64)
        d = d / np.linalg.norm(d)
        pts = inside_points(solids.solids[body]) - float(travel_mm) * d
        if len(pts) == 0:
            return pts
        hit = bone.sample(pts) < 0
        for other in bodies.order[: bodies.order.index(body)]:
            hit |= solids.solids[other].sample(pts) < 0
        out = pts[hit]
        step = max(1, int(np.ceil(len(out) / max_points)))
        return out[::step]

    # saving ------------------------------------------------------------------------------
    def recipe_text(self, target: Path) -> str:
        """The TOML to save at ``target``: the opened file's own text when the recipe is
        unchanged, else the recipe with its input path relative to ``target``'s folder."""
        unchanged = self.recipe == self.history.steps[0].recipe
        if unchanged and self.source is not None:
            # the file's own text (comments, order) unless its relative input paths would
            # point elsewhere from another folder
            inp = self.recipe.input
            relative = any(
                getattr(inp, k) is not None
                and not Path(_source_value(self.source[1], k)).is_absolute()
                for k in ("mesh", "volume")
            )
            if target.parent.resolve() == self.source[0].parent.resolve() or not relative:
                return self.source[1]
        r = self.recipe
        inp = r.input
        for key in ("mesh", "volume"):
            p = getattr(inp, key)
            if p is not None and Path(p).is_absolute():
                try:
                    rel = Path(p).resolve().relative_to(target.parent.resolve())
                except ValueError:
                    continue
                inp = inp.model_copy(update={key: rel.as_posix()})
        return recipe_to_toml(r.model_copy(update={"input": inp}))

    def save(self, name: str) -> Path:
        """Write the recipe to ``workdir/name`` (atomically; never over the input)."""
        from ..atomic import write_text_atomic

        if not name.endswith(".toml"):
            raise InputError(f"{name}: a recipe's name ends with .toml")
        target = inside(self.workdir, name)
        protect = tuple(p for p in (self.recipe.input.mesh, self.recipe.input.volume) if p)
        write_text_atomic(target, self.recipe_text(target), protect=protect)
        return target

    def export(self, name: str) -> dict:
        """Write the full outputs of the current recipe (meshes, insertion.json, report.html,
        recipe.toml) into the folder ``workdir/name``, atomically; returns the report."""
        target = inside(self.workdir, name)
        if target == self.workdir:
            raise InputError(f"{name}: give a folder for the outputs, not the working folder")
        wf = self.workflow(self.recipe)
        try:
            return write_outputs(wf, target)
        except BonescaffoldError as err:
            self.refusal = Refusal(err.full_key or "", str(err))
            raise


def _source_value(text: str, key: str) -> str:
    """``input.<key>`` as the recipe file spells it."""
    import tomllib

    return str(tomllib.loads(text).get("input", {}).get(key, ""))


def _shown(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list | tuple) and len(value) > 4:
        return f"[{len(value)} values]"
    return str(value)


def _bone_surface(recipe: Recipe) -> tuple[Mesh, list[int]]:
    """The bone to point at and draw (mm), and the labels of a label volume (else [])."""
    inp = recipe.input
    if inp.phantom_seed is not None:
        from ..cases.phantom import malunited_femur

        return malunited_femur(seed=inp.phantom_seed).mesh(), []
    if inp.mesh is not None:
        from ..mesh.io import read_mesh

        return read_mesh(inp.mesh, units=inp.units), []
    spec = {"volume": inp.volume, "labels": inp.labels, "threshold": inp.threshold}
    return _volume_surface(spec)


def _volume_surface(spec: dict) -> tuple[Mesh, list[int]]:
    """The bone surface of a label volume at its own resolution (within
    :data:`VOLUME_VIEW_VOXEL_MM`), for pointing and display, and the volume's labels (the
    image read once for both)."""
    from ..design.label_volume import label_volume_to_levelset, read_label_image
    from ..kernel.volume_to_mesh import levelset_to_mesh

    img = read_label_image(spec["volume"])
    lo, hi = VOLUME_VIEW_VOXEL_MM
    h = float(np.clip(img.spacing.min(), lo, hi))
    ls = label_volume_to_levelset(
        img, labels=spec.get("labels"), threshold=spec.get("threshold"), voxel=h
    )
    mesh = levelset_to_mesh(ls)
    if mesh.n_faces == 0:
        raise ParameterError(
            "the label volume has no bone to show for the labels chosen", spec["volume"]
        )
    return mesh, _labels_of(img)


def _labels_of(img) -> list[int]:
    """The labels of a label map (at most 256), or [] for an intensity image (CT)."""
    from ..design.label_volume import looks_like_intensities

    if img.intensities or looks_like_intensities(img.data):
        return []
    data = img.data[np.isfinite(img.data)] if img.data.dtype.kind == "f" else img.data
    return [int(v) for v in np.unique(data) if v != 0][:256]
