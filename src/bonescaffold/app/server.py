"""The design studio's page: viser panels and a 3-D scene bound to a :class:`Studio`.

Every control is bound to one recipe key. Moving a control edits the recipe (validated at
once; a refused value is shown next to the control and changes nothing) and queues a
computation on the one engine worker, latest wins: while a slider moves, at the draft voxel;
once it has rested for ``settle_s``, at the recipe's voxel. The last good result stays drawn
until a new one is complete. The edited bodies are drawn first; the rest of the design (porous
bodies, evaluation) waits ``paint_s`` so that the browser, which shares the machine's cores with
the engine, draws them before the engine takes those cores again. Clicks on the scene arrive as
rays and are intersected with the full-resolution bone here (:mod:`bonescaffold.app.picking`).
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import BonescaffoldError
from ..porous.api import ARCHITECTURES, TPMS
from .display import DISPLAY_CHOICES, display_mesh
from .edits import without_body_b
from .studio import Preview, Studio, Superseded
from .workdir import list_inputs, save_upload
from .worker import LatestWins

#: seconds the engine waits after sending the edited bodies before the rest of the design: about
#: one frame of software WebGL, which is what a browser on the engine's own cores draws with
PAINT_S = 0.3

#: the sky/ground light that stands in for the environment map's fill
FILL_LIGHT = {"sky_color": (255, 255, 255), "ground_color": (120, 110, 100), "intensity": 1.5}

BONE_RGB = (232, 222, 200)
BODY_RGB = {"a": (66, 135, 245), "b": (245, 146, 56)}
POROUS_RGB = {"a": (36, 96, 200), "b": (214, 110, 30)}
COLLIDE_RGB = (230, 30, 30)
SOLID = "none (solid)"
#: starting sizes when an architecture is chosen in the page (mm): the paper's ranges
NEW_POROUS = {
    "voronoi": {"strut_diameter": 1.0, "n_random": 600, "n_surface": 600},
    "lattice": {"cell_size": 4.0, "strut_diameter": 1.0},
    "tpms": {"cell_size": 6.0, "thickness": 1.0},
}
#: the thinnest strut or wall the engine resolves, in voxels (a smaller starting size is
#: raised to it, so that a newly chosen architecture is not refused at once)
MIN_SIZE_VOXELS = 2.0
#: starting grading when it is switched on (mm)
NEW_GRADING = {"at_bone": 1.2, "far": 0.8, "distance": 10.0}
#: an engine message that names its recipe key ("... key flange.0.line: ...")
_KEY_IN_MESSAGE = re.compile(r"\bkey ([a-z_]+(?:\.[A-Za-z0-9_]+)*):")
#: recipe tables a refusal is shown under (longest prefix wins)
GROUPS = (
    "input",
    "roi",
    "cavity",
    "guided",
    "approach",
    "split",
    "flange",
    "clearance_mm",
    "voxel",
    "porous",
    "export",
    "evaluation",
)


@dataclass
class Binding:
    """A control bound to a recipe key: ``read(recipe)`` gives the control's value,
    ``write(value)`` the recipe value (identity by default)."""

    handle: Any
    key: Callable[[], str | None]
    read: Callable[[Any], Any]
    write: Callable[[Any], Any] = lambda v: v
    dragging: bool = False  # a slider: its values come while it moves


def _same_drawing(a: tuple, b: tuple) -> bool:
    """Two ``(engine mesh, budget, colour, section)`` keys draw the same: the same mesh object
    (meshes are never changed in place), budget, colour and section plane."""
    return a[0] is b[0] and a[1:] == b[1:]


class StudioApp:
    """The studio served on ``host:port`` (127.0.0.1 by default)."""

    def __init__(
        self,
        studio: Studio,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        settle_s: float = 0.25,
        paint_s: float = PAINT_S,
    ) -> None:
        import viser

        self.studio = studio
        self.settle_s = settle_s
        self.paint_s = paint_s
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.server.scene.set_up_direction("+z")
        # shadows cost a second render pass per frame and say nothing about the fit
        self.server.scene.configure_default_lights(cast_shadow=False)
        # no image-based lighting: sampling the environment map is about half of each frame's cost
        # in a software renderer (WebGL without a GPU), and a sky/ground fill light shows the
        # bone's relief as well
        self.server.scene.configure_environment_map(hdri=None)
        self.server.scene.add_light_hemisphere("/fill", **FILL_LIGHT)
        self.worker = LatestWins(on_error=self._job_failed)
        self._lock = threading.RLock()  # the studio's recipe/history between GUI threads
        self._timer: threading.Timer | None = None
        #: per recipe key: the engine's seconds to the meshes after its last final edit; a
        #: key whose edits take less than ``live_s`` is previewed at the recipe's voxel
        #: while its control moves (a draft would not be sooner on screen)
        self._cost: dict[str, float] = {}
        self.live_s = 0.3
        self._edited: str | None = None  # the key of the last edit
        self._draft_waits = False  # a draft was queued: the final design follows at rest
        self._last_drag = -float("inf")  # time.monotonic() of a slider's last value
        self._bindings: list[Binding] = []
        self._nodes: dict[str, Any] = {}
        self._drawn_meshes: dict[str, tuple] = {}  # node -> (engine mesh, budget, drawn mesh)
        self._sent: dict[str, tuple] = {}  # node -> (engine mesh, budget, colour, section)
        # meshes are reduced for display on their own thread as soon as the engine makes them,
        # while it goes on with the next body (node -> (engine mesh, budget, future))
        self._reducer = ThreadPoolExecutor(1, thread_name_prefix="display")
        self._pending: dict[str, tuple] = {}
        self._porous_for: dict[str, Any] = {}  # body -> the solid its drawn porous body is of
        self._approach_of: Preview | None = None  # the design the approach arrows show
        self._draw_lock = threading.RLock()  # the scene's nodes between GUI and engine threads
        self._handles: dict[str, Any] = {}  # the ROI end points' drag handles
        self._export_to: str | None = None  # an output folder asked for, written after a design
        self._play: threading.Thread | None = None
        self.last_drawn: float = 0.0  # time.time() when the last meshes were sent
        self.events: list[tuple[float, str]] = []  # (time, what) for benchmarks and tests
        self._build_gui()
        self._draw_bone()
        self._draw_guides()
        self.server.scene.on_click()(self._on_click)
        self.server.on_client_connect(self._on_connect)
        self._sync_controls()
        self.recompute(draft=False)

    # lifecycle -----------------------------------------------------------------------------
    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self.worker.stop()
        self._reducer.shutdown(wait=True, cancel_futures=True)
        self.server.stop()

    # GUI -----------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        r = self.studio.recipe
        self.status = gui.add_markdown("starting …")
        with gui.add_folder("Edit", expand_by_default=True):
            self.undo_btn = gui.add_button("Undo", icon=None)
            self.redo_btn = gui.add_button("Redo")
            self.undo_btn.on_click(lambda e: self._undo_redo(self.studio.undo, e))
            self.redo_btn.on_click(lambda e: self._undo_redo(self.studio.redo, e))
            self.history_md = gui.add_markdown("")
        tabs = gui.add_tab_group()
        self.refusal_md: dict[str, Any] = {}
        with tabs.add_tab("Design"):
            self.tool = gui.add_button_group(
                "Place", ("ROI axis", "Guide point", "Flange line", "Off")
            )
            self.tool.on_click(self._on_tool)
            self.prompt = gui.add_markdown(self.studio.placement.prompt())
            with gui.add_folder("ROI"):
                self._slider("roi.radius", "radius (mm)", 2.0, 80.0, 0.5, lambda r: r.roi.radius)
                b0 = gui.add_button("Move end p0 (next click)")
                b1 = gui.add_button("Move end p1 (next click)")
                b0.on_click(lambda e: self._set_tool("roi_p0"))
                b1.on_click(lambda e: self._set_tool("roi_p1"))
                self._refusal_slot("roi")
            with gui.add_folder("Cavity fill"):
                self._slider("cavity.n_layers", "layers", 2, 120, 1, lambda r: r.cavity.n_layers)
                self._slider(
                    "cavity.convexity", "convexity", 0.0, 1.0, 0.05, lambda r: r.cavity.convexity
                )
                self._refusal_slot("cavity")
            with gui.add_folder("Guide curves"):
                self.curve_sel = gui.add_dropdown("curve", self._curve_options(r))
                self.curve_sel.on_update(lambda e: self._on_curve_sel())
                self._slider(
                    "guided.n_affected", "reach (vertices)", 0, 60, 1, lambda r: r.guided.n_affected
                )
                self.point_sel = gui.add_number("point", 0, min=0, step=1)
                mv = gui.add_button("Move point (next click)")
                mv.on_click(lambda e: self._move_guide_point())
                dl = gui.add_button("Delete last point")
                dl.on_click(lambda e: self._delete_guide(last_point=True))
                dc = gui.add_button("Delete curve")
                dc.on_click(lambda e: self._delete_guide(last_point=False))
                self._refusal_slot("guided")
            with gui.add_folder("Approaches"):
                for i, b in enumerate(("a", "b")):
                    self._slider(
                        f"approach.{i}.angle_deg",
                        f"{b}: angle (°)",
                        0.0,
                        360.0,
                        1.0,
                        lambda r, i=i: r.approach[i].angle_deg if i < len(r.approach) else 0.0,
                    )
                    self._slider(
                        f"approach.{i}.elevation_deg",
                        f"{b}: elevation (°)",
                        -89.0,
                        89.0,
                        1.0,
                        lambda r, i=i: r.approach[i].elevation_deg if i < len(r.approach) else 0.0,
                    )
                self.two = gui.add_checkbox("second approach (body b)", len(r.approach) == 2)
                self.two.on_update(self._on_two_bodies)
                self._refusal_slot("approach")
            with gui.add_folder("Split plane"):
                self._slider(
                    "split.offset_mm", "offset (mm)", -30.0, 30.0, 0.5, lambda r: r.split.offset_mm
                )
                self._slider(
                    "split.rotation_deg",
                    "rotation (°)",
                    -180.0,
                    180.0,
                    1.0,
                    lambda r: r.split.rotation_deg,
                )
                self._slider(
                    "split.tilt_deg", "tilt (°)", -80.0, 80.0, 1.0, lambda r: r.split.tilt_deg
                )
                self._refusal_slot("split")
            with gui.add_folder("Flanges"):
                self.flange_sel = gui.add_dropdown("flange", self._flange_options(r))
                self.flange_sel.on_update(lambda e: self._sync_controls())
                self.flange_body = gui.add_dropdown("new flange's body", tuple(r.bodies))
                self.replace_line = gui.add_button("Re-place its line (next two clicks)")
                self.replace_line.on_click(
                    lambda e: self._set_tool("flange", flange=self._flange_index())
                )
                fl = self._flange_key
                self._slider(fl("width"), "width (mm)", 1.0, 30.0, 0.5, self._flange_read("width"))
                self._slider(
                    fl("thickness"), "thickness (mm)", 0.4, 6.0, 0.1, self._flange_read("thickness")
                )
                self._slider(fl("root"), "root (mm)", 0.0, 10.0, 0.5, self._flange_read("root"))
                self._number(
                    fl("screw_holes"), "screw holes", 0, 20, 1, self._flange_read("screw_holes")
                )
                self._slider(
                    fl("screw_diameter"),
                    "screw Ø (mm)",
                    1.0,
                    8.0,
                    0.1,
                    self._flange_read("screw_diameter"),
                )
                for j in range(4):
                    self._slider(
                        self._profile_key(j),
                        f"profile {j}",
                        0.1,
                        3.0,
                        0.05,
                        self._profile_read(j),
                        write=self._profile_write(j),
                    )
                self.delete_flange = gui.add_button("Delete flange")
                self.delete_flange.on_click(lambda e: self._delete_flange())
                self._refusal_slot("flange")
            with gui.add_folder("Finish"):
                self._slider(
                    "clearance_mm", "clearance (mm)", -2.0, 0.0, 0.05, lambda r: r.clearance_mm
                )
                self._slider("voxel", "voxel (mm)", 0.1, 1.0, 0.05, lambda r: r.voxel)
                self._refusal_slot("clearance_mm")
                self._refusal_slot("voxel")
        with tabs.add_tab("Porous"):
            self.porous_body = gui.add_dropdown("body", tuple(r.bodies))
            self.porous_body.on_update(lambda e: self._sync_controls())
            self.arch = gui.add_dropdown("architecture", (SOLID, *ARCHITECTURES))
            self.arch.on_update(self._on_architecture)
            pk = self._porous_key
            self._slider(
                pk("cell_size"),
                "cell size (mm)",
                1.0,
                15.0,
                0.25,
                self._porous_read("cell_size", 4.0),
            )
            self._slider(
                pk("size"), "strut / wall (mm)", 0.2, 5.0, 0.05, self._porous_read("size", 1.0)
            )
            self._slider(
                pk("porosity"),
                "porosity target",
                0.05,
                0.95,
                0.01,
                self._porous_read("porosity", 0.7),
            )
            self.use_target = gui.add_checkbox("solve the size for the porosity target", False)
            self.use_target.on_update(self._on_target_toggle)
            self.use_pore = gui.add_checkbox("solve the cell (seed spacing) for a pore Ø", False)
            self.use_pore.on_update(self._on_pore_toggle)
            self._slider(
                pk("pore_diameter"),
                "pore Ø target (mm)",
                0.5,
                12.0,
                0.1,
                self._porous_read("pore_diameter", 4.0),
            )
            self._number(
                pk("n_random"), "seeds inside", 0, 20000, 50, self._porous_read("n_random", 600)
            )
            self._number(
                pk("n_surface"),
                "seeds on the surface",
                0,
                20000,
                50,
                self._porous_read("n_surface", 600),
            )
            self._number(pk("seed"), "random seed", 0, 10**6, 1, self._porous_read("seed", 0))
            self._dropdown(
                pk("boundary"),
                "boundary (open: cut at the surface)",
                ("closed", "open"),
                self._porous_read("boundary", "closed"),
            )
            self.graded = gui.add_checkbox("grade the size with distance to the bone", False)
            self.graded.on_update(self._on_grading_toggle)
            self._grading_sliders("grading", "", (0.2, 5.0, 0.05), (1.2, 0.8))
            self.cell_graded = gui.add_checkbox("grade the cell with distance to the bone", False)
            self.cell_graded.on_update(self._on_cell_grading_toggle)
            self._grading_sliders("cell_grading", "cell ", (1.0, 15.0, 0.1), (4.0, 8.0))
            self._refusal_slot("porous")
        with tabs.add_tab("View"):
            self.show_bone = gui.add_checkbox("bone", True)
            self.translucent = gui.add_checkbox("bone translucent", False)
            self.show_solid = gui.add_checkbox("solid bodies", True)
            self.show_porous = gui.add_checkbox("porous bodies", True)
            for h in (self.show_bone, self.translucent, self.show_solid, self.show_porous):
                h.on_update(lambda e: self._redraw_views())
            budgets = sorted({*DISPLAY_CHOICES, self.studio.display_triangles}, key=_order)
            self._budgets = {_detail_label(n): n for n in budgets}  # label -> triangles
            self.detail = gui.add_dropdown(
                "detail drawn",
                tuple(self._budgets),
                initial_value=_detail_label(self.studio.display_triangles),
                hint="the most triangles drawn per mesh; picking and the outputs keep full detail",
            )
            self.detail.on_update(self._on_detail)
            self.clip_on = gui.add_checkbox("cross-section", False)
            self.clip_axis = gui.add_dropdown("section normal", ("x", "y", "z"), initial_value="y")
            self.clip_at = gui.add_slider("section at (%)", 0.0, 100.0, 1.0, 50.0)
            for h in (self.clip_on, self.clip_axis, self.clip_at):
                h.on_update(lambda e: self._redraw_views())
            with gui.add_folder("Virtual insertion") as self._insertion_box:
                self.travel = gui.add_slider("insertion (%)", 0.0, 100.0, 1.0, 100.0)
                self.travel.on_update(lambda e: self._draw_insertion())
                play = gui.add_button("Play insertion")
                play.on_click(lambda e: self._play_insertion())
                self.insertion_md = gui.add_markdown("")
                self.insertion_plot = None
        with tabs.add_tab("Results") as self._results_tab:
            self.results_md = gui.add_markdown("computing …")
            self.hist_plot = None
            self.out_name = gui.add_text("output folder", "studio_out")
            ex = gui.add_button("Write outputs")
            ex.on_click(lambda e: self._export())
            self.export_md = gui.add_markdown("")
            self._refusal_slot("export")
            self._refusal_slot("evaluation")
        with tabs.add_tab("Case"):
            self.entries = gui.add_dropdown("open", self._entry_options())
            self.label_no = gui.add_number("label (volumes)", 0, min=0, step=1)
            self.threshold = gui.add_number("CT threshold (HU; 0: none)", 0, step=10)
            op = gui.add_button("Open")
            op.on_click(lambda e: self._open_entry())
            up = gui.add_upload_button("Upload a bone or recipe")
            up.on_upload(self._on_upload)
            self.recipe_name = gui.add_text("recipe file", "design.toml")
            sv = gui.add_button("Save recipe")
            sv.on_click(lambda e: self._save())
            self.case_md = gui.add_markdown(f"working folder: `{self.studio.workdir}`")
            self._refusal_slot("input")

    # control helpers ---------------------------------------------------------------------
    def _slider(self, key, label, lo, hi, step, read, write=lambda v: v) -> Any:
        h = self.server.gui.add_slider(
            label, lo, hi, step, _clamp(read(self.studio.recipe), lo, hi)
        )
        self._bind(h, key, read, write, dragging=True)
        return h

    def _number(self, key, label, lo, hi, step, read) -> Any:
        h = self.server.gui.add_number(
            label, int(read(self.studio.recipe)), min=lo, max=hi, step=step
        )
        self._bind(h, key, read, lambda v: int(v), dragging=False)
        return h

    def _dropdown(self, key, label, options, read) -> Any:
        h = self.server.gui.add_dropdown(label, options, initial_value=read(self.studio.recipe))
        self._bind(h, key, read, lambda v: v, dragging=False)
        return h

    def _bind(self, handle, key, read, write, *, dragging: bool) -> None:
        keyf = key if callable(key) else (lambda k=key: k)
        b = Binding(handle, keyf, read, write, dragging)
        self._bindings.append(b)
        handle.on_update(lambda e, b=b: self._on_control(e, b))

    def _refusal_slot(self, group: str) -> None:
        self.refusal_md[group] = self.server.gui.add_markdown("")

    def _flange_index(self) -> int | None:
        v = self.flange_sel.value
        return int(v.split()[1]) if v.startswith("flange ") else None

    def _flange_key(self, name: str) -> Callable[[], str | None]:
        return lambda: (
            None if self._flange_index() is None else f"flange.{self._flange_index()}.{name}"
        )

    def _flange_read(self, name: str) -> Callable:
        from ..design.flanges import FlangeParams

        default = FlangeParams.model_fields[name].default

        def read(r):
            i = self._flange_index() if hasattr(self, "flange_sel") else None
            return getattr(r.flange[i], name) if i is not None and i < len(r.flange) else default

        return read

    def _profile_key(self, j: int) -> Callable[[], str | None]:
        return self._flange_key("profile")

    def _profile_read(self, j: int) -> Callable:
        prof = self._flange_read("profile")
        return lambda r: prof(r)[j]

    def _profile_write(self, j: int) -> Callable:
        def write(v):
            i = self._flange_index()
            cur = list(self.studio.recipe.flange[i].profile)
            cur[j] = float(v)
            return cur

        return write

    def _porous_key(self, name: str) -> Callable[[], str | None]:
        def key():
            b = self.porous_body.value
            p = self.studio.recipe.porous.get(b)
            if p is None:
                return None
            if name == "size":
                return (
                    None
                    if p.grading is not None or p.porosity is not None
                    else f"porous.{b}.{p.size_name}"
                )
            if name in ("n_random", "n_surface", "seed") and p.architecture != "voronoi":
                return None
            if name in ("porosity", "pore_diameter", "n_random"):  # only when given
                return f"porous.{b}.{name}" if getattr(p, name) is not None else None
            if name == "cell_size" and (
                p.architecture == "voronoi" or p.pore_diameter or p.cell_grading
            ):
                return None
            return f"porous.{b}.{name}"

        return key

    def _porous_read(self, name: str, default) -> Callable:
        def read(r):
            b = self.porous_body.value if hasattr(self, "porous_body") else "a"
            p = r.porous.get(b)
            if p is None:
                return default
            v = getattr(p, p.size_name) if name == "size" else getattr(p, name)
            return default if v is None else v

        return read

    def _grading_sliders(self, field: str, prefix: str, limits, defaults) -> None:
        """The three sliders of a grading table (``grading``: the size; ``cell_grading``: the
        cell): at the bone, far, and over what distance."""
        lo, hi, step = limits
        key, read = self._grading_key, self._grading_read
        self._slider(key(field, "at_bone"), f"{prefix}at the bone (mm)", lo, hi, step,
                     read(field, "at_bone", defaults[0]))  # fmt: skip
        self._slider(key(field, "far"), f"{prefix}far (mm)", lo, hi, step,
                     read(field, "far", defaults[1]))  # fmt: skip
        self._slider(key(field, "distance"), f"{prefix}over (mm)", 1.0, 40.0, 0.5,
                     read(field, "distance", 10.0))  # fmt: skip

    def _grading_key(self, field: str, name: str) -> Callable[[], str | None]:
        def key():
            b = self.porous_body.value
            p = self.studio.recipe.porous.get(b)
            return None if p is None or getattr(p, field) is None else f"porous.{b}.{field}.{name}"

        return key

    def _grading_read(self, field: str, name: str, default) -> Callable:
        def read(r):
            b = self.porous_body.value if hasattr(self, "porous_body") else "a"
            p = r.porous.get(b)
            g = None if p is None else getattr(p, field)
            return default if g is None else getattr(g, name)

        return read

    def _curve_options(self, r) -> tuple[str, ...]:
        return (*(f"curve {i}" for i in range(len(r.guided.curves))), "new curve")

    def _flange_options(self, r) -> tuple[str, ...]:
        return tuple(f"flange {i} (body {f.body})" for i, f in enumerate(r.flange)) or (
            "no flange",
        )

    def _entry_options(self) -> tuple[str, ...]:
        return ("phantom", *(f"{name}" for name, _ in list_inputs(self.studio.workdir)))

    # events ------------------------------------------------------------------------------
    def _on_control(self, event, b: Binding) -> None:
        if event.client is None:  # set by the app itself (undo, a new selection)
            return
        key = b.key()
        if key is None:  # the control does not apply to the current selection
            self._sync_controls()
            return
        self.edit(key, b.write(b.handle.value), dragging=b.dragging)

    def edit(self, key: str, value, *, dragging: bool = False, label: str | None = None) -> bool:
        """Apply one edit from the page; False (and the refusal shown) when it is refused."""
        self.events.append((time.time(), f"edit {key}"))
        with self._lock:
            try:
                self.studio.edit(key, value, label, dragging=dragging)
            except BonescaffoldError as err:
                self._show_refusal(key, str(err))
                self._sync_controls()
                return False
        self._show_refusal(None, "")
        self._edited = key
        self._after_edit(dragging)
        return True

    def _after_edit(self, dragging: bool) -> None:
        self._sync_history()
        if dragging:
            # the first value of a gesture is computed in full: a typed value or a click on
            # the track is the only one; the values that follow while it moves are drafts
            now = time.monotonic()
            moving = now - self._last_drag < self.settle_s
            self._last_drag = now
            live = not moving or self._cost.get(self._edited or "", float("inf")) <= self.live_s
            self._draft_waits = not live
            self.recompute(draft=not live)
            if self._timer is not None:
                self._timer.cancel()
            self._timer = threading.Timer(self.settle_s, self._settled)
            self._timer.daemon = True
            self._timer.start()
        else:
            self.recompute(draft=False)

    def _settled(self) -> None:
        with self._lock:
            self.studio.end_gesture()
        if self._draft_waits:
            self._draft_waits = False
            self.recompute(draft=False)

    def _undo_redo(self, fn, event) -> None:
        with self._lock:
            if fn() is None:
                return
        self._sync_controls()
        self._draw_guides()
        self._after_edit(False)

    def _on_tool(self, event) -> None:
        names = {"ROI axis": "roi", "Guide point": "guide", "Flange line": "flange", "Off": "none"}
        self._set_tool(names[self.tool.value])

    def _set_tool(self, tool: str, *, flange: int | None = None) -> None:
        """Arm the next clicks: ``flange`` is the flange whose line they re-place (None: a
        new flange on the body chosen for new flanges)."""
        with self._lock:
            p = self.studio.placement
            p.tool, p.pending, p.move = tool, [], None
            if tool == "flange":
                p.flange = flange
                p.body = self.flange_body.value
            if tool == "guide":
                p.curve = self._curve_index()
        self.prompt.content = self.studio.placement.prompt()

    def _curve_index(self) -> int:
        v = self.curve_sel.value
        return (
            int(v.split()[1]) if v.startswith("curve ") else len(self.studio.recipe.guided.curves)
        )

    def _on_curve_sel(self) -> None:
        self.studio.placement.curve = self._curve_index()
        self.prompt.content = self.studio.placement.prompt()
        self._sync_controls()  # the point number's range is the curve's

    def _move_guide_point(self) -> None:
        i = self._curve_index()
        curves = self.studio.recipe.guided.curves
        k = int(self.point_sel.value)
        if i >= len(curves) or not 0 <= k < len(curves[i]):
            self._show_refusal("guided", f"guide curve {i} has no point {k}")
            return
        self._set_tool("guide")
        self.studio.placement.move = k
        self.prompt.content = self.studio.placement.prompt()

    def _delete_guide(self, *, last_point: bool) -> None:
        i = self._curve_index()
        curves = self.studio.recipe.guided.curves
        if i >= len(curves):
            return
        if last_point and len(curves[i]) > 2:
            self.edit(
                f"guided.curves.{i}",
                [list(p) for p in curves[i][:-1]],
                label=f"guide curve {i}: last point deleted",
            )
        else:
            self.edit(f"guided.curves.{i}", None, label=f"guide curve {i} deleted")
        self._sync_controls()
        self._draw_guides()

    def _delete_flange(self) -> None:
        i = self._flange_index()
        if i is not None:
            self.edit(f"flange.{i}", None, label=f"flange {i} deleted")
            self._sync_controls()
            self._draw_guides()

    def _on_two_bodies(self, event) -> None:
        if event.client is None:
            return
        r = self.studio.recipe
        if self.two.value and len(r.approach) == 1:
            a0 = r.approach[0]
            self.edit(
                "approach.1",
                {"angle_deg": (a0.angle_deg + 180.0) % 360.0, "elevation_deg": a0.elevation_deg},
                label="second approach added",
            )
        elif not self.two.value and len(r.approach) == 2:
            with self._lock:
                try:
                    self.studio.apply(without_body_b(r), "second approach removed")
                except BonescaffoldError as err:
                    self._show_refusal("approach", str(err))
                    self._sync_controls()
                    return
            self._show_refusal(None, "")
            self._after_edit(False)
        # body b's sliders, flanges and porous table came or went with it
        self._sync_controls()
        self._draw_guides()

    def _on_architecture(self, event) -> None:
        if event.client is None:
            return
        b = self.porous_body.value
        a = self.arch.value
        if a == SOLID:
            self.edit(f"porous.{b}", None, label=f"body {b}: solid")
        else:
            family = "voronoi" if a == "voronoi" else "tpms" if a in TPMS else "lattice"
            start = dict(NEW_POROUS[family])
            size = "thickness" if family == "tpms" else "strut_diameter"
            start[size] = self._resolvable(start[size])
            self.edit(f"porous.{b}", {"architecture": a, **start}, label=f"body {b}: {a}")
        self._sync_controls()

    def _resolvable(self, size: float) -> float:
        """``size`` (mm) raised to the thinnest strut or wall the recipe's voxel resolves."""
        least = MIN_SIZE_VOXELS * self.studio.recipe.voxel
        return max(size, float(np.ceil(least * 20.0 - 1e-9) / 20.0))

    def _on_target_toggle(self, event) -> None:
        if event.client is None:
            return
        b = self.porous_body.value
        p = self.studio.recipe.porous.get(b)
        if p is None:
            self._sync_controls()
            return
        d = p.model_dump(mode="json")
        d.pop("grading", None)
        if self.use_target.value:
            d.pop(p.size_name, None)
            d["porosity"] = 0.7
        else:
            d.pop("porosity", None)
            d[p.size_name] = self._resolvable(1.0)
        self.edit(
            f"porous.{b}",
            d,
            label=f"body {b}: " + ("porosity target" if self.use_target.value else "explicit size"),
        )
        self._sync_controls()

    def _porous_table(self, event):
        """(body, its porous params, their table without unset keys) for a toggle the
        browser changed; None (the controls put back) for the app's own or a solid body."""
        if event.client is None:
            return None
        b = self.porous_body.value
        p = self.studio.recipe.porous.get(b)
        if p is None:
            self._sync_controls()
            return None
        return b, p, {k: v for k, v in p.model_dump(mode="json").items() if v is not None}

    def _on_pore_toggle(self, event) -> None:
        """A pore-diameter target solves the cell size (the seed spacing for Voronoi) in
        place of the one given; off again, the cell (seed count) is given."""
        table = self._porous_table(event)
        if table is None:
            return
        b, p, d = table
        d.pop("grading", None)
        if p.grading is not None:
            d[p.size_name] = self._resolvable(1.0)
        if self.use_pore.value:
            for k in ("cell_size", "n_random", "seeds_per_cm3", "seed_spacing_mm"):
                d.pop(k, None)
            d["pore_diameter"] = 4.0
        else:
            _give_the_cell(d, p)
        on = self.use_pore.value
        self.edit(f"porous.{b}", d, label=f"body {b}: " + ("pore Ø target" if on else "cell given"))
        self._sync_controls()

    def _on_grading_toggle(self, event) -> None:
        table = self._porous_table(event)
        if table is None:
            return
        b, p, d = table
        if self.graded.value:
            d.pop(p.size_name, None)
            d.pop("porosity", None)
            if p.pore_diameter is not None:
                _give_the_cell(d, p)
            far = self._resolvable(NEW_GRADING["far"])
            at_bone = max(self._resolvable(NEW_GRADING["at_bone"]), 1.5 * far)
            d["grading"] = {**NEW_GRADING, "at_bone": round(at_bone, 2), "far": far}
        else:
            d.pop("grading", None)
            d[p.size_name] = self._resolvable(1.0)
        self.edit(
            f"porous.{b}", d, label=f"body {b}: " + ("graded" if self.graded.value else "uniform")
        )
        self._sync_controls()

    def _on_cell_grading_toggle(self, event) -> None:
        """On: the cell (seed spacing) grows from the one given at the bone to twice it over
        10 mm; off: the cell (seed count) is given again."""
        table = self._porous_table(event)
        if table is None:
            return
        b, p, d = table
        if self.cell_graded.value:
            start = p.cell_size or 4.0
            for k in ("cell_size", "n_random", "seeds_per_cm3", "seed_spacing_mm",
                      "pore_diameter", "pore_diameter_definition"):  # fmt: skip
                d.pop(k, None)
            d["cell_grading"] = {"at_bone": start, "far": round(2.0 * start, 2), "distance": 10.0}
        else:
            d.pop("cell_grading", None)
            _give_the_cell(d, p)
        on = self.cell_graded.value
        self.edit(f"porous.{b}", d, label=f"body {b}: " + ("graded cell" if on else "uniform cell"))
        self._sync_controls()

    def _on_click(self, event) -> None:
        with self._lock:
            tool = self.studio.placement.tool
            try:
                hit, new = self.studio.click(event.ray_origin, event.ray_direction)
            except BonescaffoldError as err:
                self._show_refusal(_group_of(tool), str(err))
                self.prompt.content = self.studio.placement.prompt()
                return
        prompt = self.studio.placement.prompt()
        if hit is None and tool != "none":
            prompt = "the click missed the bone: " + prompt
        self.prompt.content = prompt
        if hit is not None and tool != "none":
            with self._draw_lock:
                self._nodes["pick"] = self.server.scene.add_icosphere(
                    "/pick", radius=0.8, color=(250, 40, 120), position=tuple(hit.point)
                )
        if new is None:
            self._draw_guides()  # a first end waits for its second
            return
        self._show_refusal(None, "")
        self._sync_controls()
        self._select_placed(tool)
        self._draw_guides()
        self._after_edit(False)

    def _select_placed(self, tool: str) -> None:
        """Select what a click just made (a new guide curve, a new flange) in its dropdown,
        so that the controls below it edit that one."""
        p = self.studio.placement
        if tool == "guide":
            self.curve_sel.value = f"curve {p.curve}"
        elif tool == "flange" and p.flange is not None:
            options = self._flange_options(self.studio.recipe)
            if p.flange < len(options):
                self.flange_sel.value = options[p.flange]

    def _on_connect(self, client) -> None:
        """Look at the ROI from where body a comes in: the defect faces the viewer."""
        from ..workflow.stages import directions

        v = self.studio.bone.vertices
        r = self.studio.recipe
        look = 0.5 * (np.asarray(r.roi.p0) + np.asarray(r.roi.p1))
        span = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
        d = np.asarray(directions(r)["a"], dtype=np.float64)
        d /= np.linalg.norm(d)
        client.camera.far = 10.0 * span
        client.camera.near = 0.05
        client.camera.up_direction = (0.0, 0.0, 1.0)
        client.camera.position = tuple(look - 0.8 * span * d + np.array([0.0, 0.0, 0.1 * span]))
        client.camera.look_at = tuple(look)

    def _on_upload(self, event) -> None:
        f = self.server.gui  # noqa: F841 - the handle holds the file
        up = event.target.value
        try:
            path = save_upload(self.studio.workdir, up.name, up.content)
        except BonescaffoldError as err:
            self._show_refusal("input", str(err))
            return
        self.entries.options = self._entry_options()
        self.entries.value = path.relative_to(self.studio.workdir).as_posix()
        self.case_md.content = f"uploaded `{self.entries.value}`: press Open"

    def _open_entry(self) -> None:
        name = self.entries.value
        label = int(self.label_no.value) or None
        threshold = float(self.threshold.value) or None
        self.case_md.content = f"opening `{name}` …"
        try:
            new = Studio.open(
                self.studio.workdir,
                None if name == "phantom" else name,
                label=label,
                threshold=threshold,
                cache_dir=self.studio.cache_dir,
                draft_voxel=self.studio.draft_voxel,
            )
        except BonescaffoldError as err:
            self._show_refusal("input", str(err))
            self.case_md.content = ""
            return
        if self._timer is not None:
            self._timer.cancel()
        with self._lock:
            self.studio = new  # a job still running on the old case stops at its next step
            self._export_to = None
        self._clear_design()
        self.case_md.content = f"opened `{name}`" + (
            f" (labels {', '.join(map(str, new.labels))})" if new.labels else ""
        )
        self._draw_bone()
        self._draw_guides()
        self._sync_controls()
        for client in self.server.get_clients().values():
            self._on_connect(client)
        self.recompute(draft=False)

    def _clear_design(self) -> None:
        """Nothing of the closed case left on screen: its bodies, picks, plots and messages."""
        with self._draw_lock:
            for k in list(self._nodes):
                if k != "bone":
                    self._nodes.pop(k).remove()
        for plot in (self.insertion_plot, self.hist_plot):
            if plot is not None:
                plot.remove()
        self.insertion_plot = self.hist_plot = None
        self._show_refusal(None, "")
        self.status.content = "computing the first design …"
        self.results_md.content = "computing …"
        self.insertion_md.content = self.export_md.content = ""

    def _save(self) -> None:
        try:
            path = self.studio.save(self.recipe_name.value)
        except BonescaffoldError as err:
            self._show_refusal("input", str(err))
            return
        self.case_md.content = f"saved `{path.relative_to(self.studio.workdir)}`"
        self.entries.options = self._entry_options()

    def _export(self) -> None:
        """Write the outputs once the current design is computed: the request rides on the
        engine's queue, so that neither it nor a design waiting there is dropped for the
        other (latest wins)."""
        self._export_to = self.out_name.value
        self.export_md.content = "writing outputs …"
        self.recompute(draft=False)

    def _write_outputs(self) -> None:
        name, self._export_to = self._export_to, None
        if name is None:
            return
        t0 = time.perf_counter()
        try:
            report = self.studio.export(name)
        except BonescaffoldError as err:
            self.export_md.content = f"**refused:** {_md(str(err))}"
            return
        ok = all(m.get("printable", False) for m in report.get("meshes", {}).values())
        self.export_md.content = f"wrote `{name}/` in {time.perf_counter() - t0:.1f} s: " + (
            "every mesh passed the printability check" if ok else "**a mesh failed the check**"
        )
        self.entries.options = self._entry_options()
        self.events.append((time.time(), "exported"))

    # computing -----------------------------------------------------------------------------
    def recompute(self, *, draft: bool) -> None:
        with self._lock:
            recipe, studio, key = self.studio.recipe, self.studio, self._edited
        self.worker.submit(lambda superseded: self._job(studio, recipe, draft, superseded, key))

    def _job(self, studio: Studio, recipe, draft: bool, superseded, key: str | None = None) -> None:
        """One engine job: the design of ``recipe``, then the outputs if they were asked for
        (a draft leaves them to the final design that follows it)."""
        self._compute(studio, recipe, draft, superseded, key)
        if not draft and studio is self.studio and not superseded():
            self._write_outputs()
        if not draft and studio is self.studio and not superseded():
            studio.warm_draft(recipe, superseded)

    def _compute(
        self, studio: Studio, recipe, draft: bool, superseded, key: str | None = None
    ) -> None:
        t0 = time.perf_counter()
        voxel = studio.draft_voxel if draft and studio.draft_voxel > recipe.voxel else recipe.voxel

        def on_stage(name: str) -> None:
            self.status.content = f"**computing** `{name}` (voxel {voxel:g} mm) …"

        def on_meshes(prev: Preview) -> None:
            if studio is self.studio:  # (not a case closed meanwhile)
                self._draw_solids(prev)
                if not prev.draft:  # (a draft's next value should not wait)
                    self._yield_to_paint(superseded)

        try:
            prev = studio.compute(
                recipe,
                draft=draft,
                superseded=lambda: superseded() or studio is not self.studio,
                on_stage=on_stage,
                on_meshes=on_meshes,
                on_mesh=self._reduce_soon,
            )
        except Superseded:
            return
        except BonescaffoldError as err:
            self._show_refusal(_refusal_key(err), str(err))
            kept = "the last good design stays on screen" if studio.last else "no design yet"
            self.status.content = f"**refused** ({kept}): " + _md(str(err))
            if studio.last is None:
                self.results_md.content = "no design yet: see the refusal above"
            return
        if studio is not self.studio:
            return
        if key is not None and not prev.draft and prev.stages:
            self._cost[key] = prev.solids_seconds
        ran = sorted(prev.stages, key=lambda s: -s[1])[:4]
        self.status.content = (
            f"**{'draft' if prev.draft else 'design'}** at {prev.voxel:g} mm: "
            f"{prev.seconds:.2f} s"
            + ("; " + ", ".join(f"{n} {s:.2f} s" for n, s in ran) if ran else " (all cached)")
        )
        self._show_refusal(None, "")
        self._draw_porous(prev)
        self._draw_insertion_plot(prev)
        self._draw_insertion()
        self._draw_results(prev)
        self._draw_guides()
        self.events.append(
            (time.time(), f"{'draft' if prev.draft else 'final'} {time.perf_counter() - t0:.3f}")
        )

    def _yield_to_paint(self, superseded: Callable[[], bool]) -> None:
        """Wait up to ``paint_s`` (less once a newer edit arrives) after meshes were sent:
        the browser draws on the same cores, with software WebGL a frame there takes a few
        tenths of a second, and the engine's next stages would slow it to twice that."""
        end = time.monotonic() + self.paint_s
        while not superseded() and time.monotonic() < end:
            time.sleep(0.01)

    def _job_failed(self, exc: BaseException) -> None:
        self.status.content = (
            f"**internal error** (the last good design stays on screen): {_md(repr(exc))}"
        )

    # drawing -------------------------------------------------------------------------------
    def _draw_bone(self) -> None:
        with self._draw_lock:
            m = self._clipped(self.studio.bone_view, self._clip_plane())
            self._nodes["bone"] = self.server.scene.add_mesh_simple(
                "/bone",
                m.vertices.astype(np.float32),
                m.faces.astype(np.uint32),
                color=BONE_RGB,
                opacity=0.35 if self.translucent.value else None,
                visible=self.show_bone.value,
                side="double" if self.clip_on.value else "front",
            )

    def _draw_solids(self, prev: Preview) -> None:
        with self._draw_lock:
            self._draw_solids_now(prev)

    def _draw_solids_now(self, prev: Preview) -> None:
        for b, m in prev.solids.items():
            porous = self._nodes.get(f"porous/{b}")
            if porous is not None and self._porous_for.get(b) is not m:
                # the porous body drawn was made from the body's previous shape: the new solid
                # stands in for it until its own porous body arrives
                porous.visible = False
                visible = self.show_solid.value or self.show_porous.value
            elif porous is not None:
                visible = self.show_solid.value and not self.show_porous.value
            else:
                visible = self.show_solid.value
            self._mesh_node(f"solid/{b}", m, BODY_RGB[b], visible)
        for b in ("a", "b"):
            if b not in prev.solids:
                node = self._nodes.pop(f"solid/{b}", None)
                if node is not None:
                    node.remove()
        self._draw_approach(prev)
        self.last_drawn = time.time()
        self.events.append((self.last_drawn, f"solids {'draft' if prev.draft else 'final'}"))

    def _draw_porous(self, prev: Preview) -> None:
        if prev.draft:
            return
        with self._draw_lock:
            self._draw_porous_now(prev)

    def _draw_porous_now(self, prev: Preview) -> None:
        for b in ("a", "b"):
            m = prev.porous.get(b)
            if m is None:
                node = self._nodes.pop(f"porous/{b}", None)
                if node is not None:
                    node.remove()
                continue
            self._mesh_node(f"porous/{b}", m, POROUS_RGB[b], self.show_porous.value)
            self._porous_for[b] = prev.solids.get(b)
        # a porous body replaces its solid in the view
        for b in prev.porous:
            node = self._nodes.get(f"solid/{b}")
            if node is not None:
                node.visible = self.show_solid.value and not self.show_porous.value

    def _mesh_node(self, name: str, m, rgb, visible: bool) -> None:
        """Draw engine mesh ``m`` as scene node ``name``; a mesh already drawn there with the
        same budget, colour and section is not sent again (only its visibility)."""
        plane = self._clip_plane()
        sent = (m, self.studio.display_triangles, tuple(rgb), plane)
        node = self._nodes.get(name)
        held = self._sent.get(name)
        if node is not None and held is not None and _same_drawing(held, sent):
            if node.visible != visible:
                node.visible = visible
            return
        view = self._clipped(self._drawn(name, m), plane)
        self._nodes[name] = self.server.scene.add_mesh_simple(
            f"/{name}",
            view.vertices.astype(np.float32),
            view.faces.astype(np.uint32),
            color=rgb,
            visible=visible,
            side="double" if plane is not None else "front",
        )
        self._sent[name] = sent

    def _drawn(self, name: str, m):
        """``m`` reduced to the display budget, reduced once per mesh and budget (or taken
        from the reduction :meth:`_reduce_soon` started)."""
        budget = self.studio.display_triangles
        held = self._drawn_meshes.get(name)
        if held is not None and held[0] is m and held[1] == budget:
            return held[2]
        with self._draw_lock:
            pending = self._pending.pop(name, None)
        if pending is not None and pending[0] is m and pending[1] == budget:
            view = pending[2].result()
        else:
            view = display_mesh(m, budget)
        self._drawn_meshes[name] = (m, budget, view)
        return view

    def _reduce_soon(self, name: str, m) -> None:
        """Start reducing engine mesh ``m`` for node ``name`` in the background (the engine's
        thread calls this as each mesh is made; :meth:`_drawn` collects it)."""
        budget = self.studio.display_triangles
        if budget == 0 or m.n_faces <= budget:
            return
        with self._draw_lock:
            held = self._drawn_meshes.get(name)
            if held is not None and held[0] is m and held[1] == budget:
                return
            self._pending[name] = (m, budget, self._reducer.submit(display_mesh, m, budget))

    def _clip_plane(self) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """The cross-section's plane (a point and the normal, mm), None when it is off."""
        if not self.clip_on.value:
            return None
        ax = "xyz".index(self.clip_axis.value)
        lo, hi = self.studio.bone.vertices.min(axis=0), self.studio.bone.vertices.max(axis=0)
        r = self.studio.recipe.roi
        a = np.minimum(r.p0, r.p1)[ax] - r.radius
        b = np.maximum(r.p0, r.p1)[ax] + r.radius
        a, b = max(a, lo[ax]), min(b, hi[ax])
        at = a + (b - a) * self.clip_at.value / 100.0
        normal = np.zeros(3)
        normal[ax] = 1.0
        return tuple(float(x) for x in at * normal), tuple(float(x) for x in normal)

    @staticmethod
    def _clipped(m, plane):
        """``m`` cut by the cross-section ``plane`` (:meth:`_clip_plane`); ``m`` when None."""
        if plane is None:
            return m
        from .section import clip_mesh

        return clip_mesh(m, np.asarray(plane[0]), np.asarray(plane[1]))

    def _on_detail(self, event) -> None:
        with self._draw_lock:
            self.studio.set_display_triangles(self._budgets[self.detail.value])
            self._redraw_views_now()

    def _redraw_views(self) -> None:
        """The scene again for the View tab's toggles and cross-section."""
        with self._draw_lock:
            self._redraw_views_now()

    def _redraw_views_now(self) -> None:
        self._draw_bone()
        prev = self.studio.last
        if prev is None:
            return
        self._draw_solids_now(prev)
        self._draw_porous(prev)
        self._draw_insertion()

    def _draw_guides(self) -> None:
        """The ROI axis and end points, the guide curves, the flange lines, the approach
        arrows and the split plane."""
        with self._draw_lock:
            self._draw_guides_now()

    def _draw_guides_now(self) -> None:
        scene = self.server.scene
        r = self.studio.recipe
        p0, p1 = np.asarray(r.roi.p0), np.asarray(r.roi.p1)
        scene.add_line_segments(
            "/roi/axis", np.array([[p0, p1]], np.float32), (40, 160, 60), thickness=0.6
        )
        for name, p in (("p0", p0), ("p1", p1)):
            self._roi_handle(name, p)
        for k in list(self._nodes):
            if k.startswith(("guide/", "guide_points/", "flange/")):
                self._nodes.pop(k).remove()
        for i, c in enumerate(r.guided.curves):
            pts = np.asarray(c, np.float32)
            seg = np.stack([pts[:-1], pts[1:]], axis=1)
            self._nodes[f"guide/{i}"] = scene.add_line_segments(
                f"/guide/{i}", seg, (150, 60, 200), thickness=0.5
            )
            self._nodes[f"guide_points/{i}"] = scene.add_point_cloud(
                f"/guide_points/{i}", pts, (150, 60, 200), point_size=1.2, point_shape="circle"
            )
        for i, f in enumerate(r.flange):
            seg = np.asarray([f.line], np.float32)
            self._nodes[f"flange/{i}"] = scene.add_line_segments(
                f"/flange/{i}", seg, BODY_RGB[f.body], thickness=0.8
            )
        self._draw_approach(self.studio.last)

    def _draw_approach(self, prev: Preview | None) -> None:
        """The approach arrows and the split plane of the design ``prev`` (drawn with its
        bodies, so that they change together while the rest of the design computes); not
        again for the design they already show."""
        if prev is not None and prev is self._approach_of and "approach" in self._nodes:
            return
        self._approach_of = prev
        node = self._nodes.pop("approach", None)
        if node is not None:
            node.remove()
        if prev is None or not prev.directions:
            return
        roi = prev.recipe.roi
        mid = 0.5 * (np.asarray(roi.p0) + np.asarray(roi.p1))
        span = max(1.2 * roi.radius, 15.0)
        arrows = np.array(
            [
                [mid - span * np.asarray(d) * 1.6, mid - span * np.asarray(d) * 0.8]
                for d in prev.directions.values()
            ],
            np.float32,
        )
        colors = np.array([BODY_RGB[b] for b in prev.directions], np.uint8)
        self._draw_split_plane(prev, span)
        self._nodes["approach"] = self.server.scene.add_arrows(
            "/approach", arrows, colors, shaft_radius=0.6, head_radius=1.6, head_length=3.0
        )

    def _roi_handle(self, name: str, p: np.ndarray) -> None:
        """The drag handle of ROI end ``name`` at ``p``: made once and moved after, so that a
        design arriving while the engineer drags it does not snatch it from under the pointer;
        drawn through the bone, which hides the axis it sits on."""
        h = self._handles.get(name)
        if h is None:
            h = self.server.scene.add_transform_controls(
                f"/roi/{name}",
                scale=8.0,
                disable_rotations=True,
                depth_test=False,
                position=tuple(p),
            )
            h.on_update(lambda e, name=name: self._on_drag_end(e, name))
            self._handles[name] = h
        elif np.abs(np.asarray(h.position) - p).max() > 1e-3:
            h.position = tuple(float(x) for x in p)

    def _draw_split_plane(self, prev: Preview, span: float) -> None:
        """The plane between the two bodies (a translucent square through its point)."""
        node = self._nodes.pop("split", None)
        if node is not None:
            node.remove()
        if prev.plane is None:
            return
        point, normal = prev.plane
        n = np.asarray(normal, dtype=np.float64)
        u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        c = np.asarray(point, dtype=np.float64)
        corners = np.array(
            [c + span * (a * u + b * v) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        )
        self._nodes["split"] = self.server.scene.add_mesh_simple(
            "/split",
            corners.astype(np.float32),
            np.array([[0, 1, 2], [0, 2, 3]], np.uint32),
            color=(120, 200, 120),
            opacity=0.3,
            side="double",
        )

    def _on_drag_end(self, event, name: str) -> None:
        """A ROI end handle let go: its end point moves there (a refused position puts the
        handle back)."""
        if getattr(event, "phase", "end") != "end":
            return
        pos = [round(float(x), 3) for x in event.target.position]
        self.edit(f"roi.{name}", pos, label=f"ROI {name} dragged")
        self._draw_guides()

    def _draw_insertion_plot(self, prev: Preview) -> None:
        if not prev.insertion:
            return
        lines = []
        for b, res in prev.insertion.items():
            lines.append(
                f"body {b}: peak overlap {res['max_overlap_mm3']:.2f} mm³ over "
                f"{res['travel_mm'][0]:.0f} mm of travel"
            )
        order = " then ".join(prev.order)
        self.insertion_md.content = f"order: {order}  \n" + "  \n".join(lines)
        first = next(iter(prev.insertion.values()))
        x = np.asarray(first["travel_mm"], np.float64)[::-1]
        ys = []
        for res in prev.insertion.values():
            t = np.asarray(res["travel_mm"], np.float64)[::-1]
            ys.append(np.interp(x, t, np.asarray(res["overlap_mm3"], np.float64)[::-1]))
        data = (x, *ys)
        series = (
            {"label": "travel (mm)"},
            *({"label": f"overlap {b} (mm³)", "stroke": _hex(BODY_RGB[b])} for b in prev.insertion),
        )
        if self.insertion_plot is not None:
            self.insertion_plot.remove()
        with self._insertion_box:  # (this thread's GUI elements go into the folder)
            self.insertion_plot = self.server.gui.add_uplot(
                data,
                series,
                title="overlap vs remaining travel",
                scales={"x": {"time": False}},
                axes=({"label": "remaining travel (mm)"}, {"label": "overlap (mm³)"}),
                aspect=1.6,
                order=self.insertion_md.order + 0.01,
            )

    def _draw_insertion(self) -> None:
        """Bodies moved along their paths for the insertion slider (0 %: all outside, 100 %:
        all seated, one body after the other in their order) and the colliding samples."""
        with self._draw_lock:
            self._draw_insertion_now()

    def _draw_insertion_now(self) -> None:
        prev = self.studio.last
        if prev is None or not prev.insertion:
            return
        n = len(prev.order)
        f = self.travel.value / 100.0 * n
        moving, travel_now = None, 0.0
        for k, b in enumerate(prev.order):
            res = prev.insertion[b]
            start = float(res["travel_mm"][0])
            s = start * (1.0 - float(np.clip(f - k, 0.0, 1.0)))
            if 0.0 < f - k < 1.0:
                moving, travel_now = b, s
            d = np.asarray(prev.directions[b])
            for kind in ("solid", "porous"):
                node = self._nodes.get(f"{kind}/{b}")
                if node is not None:
                    node.position = tuple(-s * d)
        pts = self.studio.colliding_points(moving, travel_now) if moving else np.zeros((0, 3))
        old = self._nodes.pop("collide", None)
        if old is not None:
            old.remove()
        if len(pts):
            self._nodes["collide"] = self.server.scene.add_point_cloud(
                "/collide", pts.astype(np.float32), COLLIDE_RGB, point_size=1.0
            )

    def _play_insertion(self) -> None:
        if self._play is not None and self._play.is_alive():
            return

        def run():
            for v in np.linspace(0.0, 100.0, 41):
                self.travel.value = float(v)
                time.sleep(0.1)

        self._play = threading.Thread(target=run, daemon=True)
        self._play.start()

    def _draw_results(self, prev: Preview) -> None:
        rows = [
            "| body | triangles | printable | porosity | pore Ø | connected | thinnest |",
            "|---|---|---|---|---|---|---|",
        ]
        nozzle = prev.recipe.evaluation.nozzle_mm
        for b, m in prev.solids.items():
            chk = prev.checks.get(f"solid_{b}")
            ok = "—" if chk is None else ("yes" if chk["printable"] else "**NO**")
            ev = prev.evaluation.get(b)
            if ev is None:
                rows.append(f"| {b} solid | {m.n_faces:,} | {ok} | — | — | — | — |")
                continue
            pm = prev.porous[b]
            pchk = prev.checks.get(f"porous_{b}")
            pok = "—" if pchk is None else ("yes" if pchk["printable"] else "**NO**")
            pores = ev["pores"].effective_diameter_mm
            mean = f"{pores.mean():.2f} mm" if len(pores) else "no pore"
            whole = ev.get("pore_diameter_whole_cells_mm")
            mean += f" ({whole:.2f})" if whole is not None else " (no whole cell)"
            t = ev["min_thickness_mm"]
            thin = f"{t:.2f} mm" + (" **< nozzle**" if t < nozzle else "")
            rows.append(f"| {b} solid | {m.n_faces:,} | {ok} | | | | |")
            rows.append(
                f"| {b} {ev['architecture']} | {pm.n_faces:,} | {pok} | {ev['porosity']:.1%} | "
                f"{mean} | {ev['interconnectivity']:.1%} | {thin} |"
            )
        note = (
            ""
            if not prev.draft
            else "\n\n(draft: porous bodies and evaluation follow when the control rests)"
        )
        legend = (
            f"\n\npore Ø: the mean over all pores (in brackets: over the cells wholly inside "
            f"the body, what a pore-diameter target meets); nozzle {nozzle:g} mm"
        )
        self.results_md.content = "\n".join(rows) + legend + note
        if not prev.draft:
            self._draw_histogram(prev)

    def _draw_histogram(self, prev: Preview) -> None:
        """The pore sizes of the porous bodies (none: no plot, not the last one's)."""
        if self.hist_plot is not None:
            self.hist_plot.remove()
            self.hist_plot = None
        pores = [ev["pores"].effective_diameter_mm for ev in prev.evaluation.values()]
        allv = np.concatenate(pores) if pores else np.zeros(0)
        if len(allv) == 0:
            return
        edges = np.histogram_bin_edges(allv, bins=prev.recipe.evaluation.histogram_bins)
        centers = 0.5 * (edges[:-1] + edges[1:])
        ys = [
            np.histogram(ev["pores"].effective_diameter_mm, bins=edges)[0].astype(np.float64)
            for ev in prev.evaluation.values()
        ]
        series = (
            {"label": "pore Ø (mm)"},
            *(
                {
                    "label": f"pores {b}",
                    "stroke": _hex(POROUS_RGB[b]),
                    "fill": _hex(POROUS_RGB[b]) + "55",
                }
                for b in prev.evaluation
            ),
        )
        with self._results_tab:  # (this thread's GUI elements go into the tab)
            self.hist_plot = self.server.gui.add_uplot(
                (centers, *ys),
                series,
                title="effective pore diameter (count)",
                scales={"x": {"time": False}},
                axes=({"label": "pore Ø (mm)"}, {"label": "count"}),
                aspect=1.6,
                order=self.results_md.order + 0.01,
            )

    # state → controls ------------------------------------------------------------------------
    def _sync_controls(self) -> None:
        """Every control shows the current recipe (after undo/redo, a selection, a refusal)."""
        r = self.studio.recipe
        self.flange_sel.options = self._flange_options(r)
        self.curve_sel.options = self._curve_options(r)
        self.porous_body.options = r.bodies  # (body b only with its approach)
        self.flange_body.options = r.bodies
        self.two.value = len(r.approach) == 2
        p = r.porous.get(self.porous_body.value)
        self.arch.value = SOLID if p is None else p.architecture
        self.use_target.value = p is not None and p.porosity is not None
        self.graded.value = p is not None and p.grading is not None
        self.use_pore.value = p is not None and p.pore_diameter is not None
        self.cell_graded.value = p is not None and p.cell_grading is not None
        self.use_target.disabled = self.graded.disabled = self.cell_graded.disabled = p is None
        self.use_pore.disabled = p is None or p.grading is not None or p.cell_grading is not None
        i = self._curve_index()
        n_points = len(r.guided.curves[i]) if i < len(r.guided.curves) else 0
        self.point_sel.max = max(n_points - 1, 0)
        self.point_sel.value = min(int(self.point_sel.value), max(n_points - 1, 0))
        self.point_sel.disabled = n_points == 0
        self.replace_line.disabled = self.delete_flange.disabled = not r.flange
        for b in self._bindings:
            key = b.key()
            b.handle.disabled = key is None or (
                key.startswith("approach.1") and len(r.approach) < 2
            )
            try:
                v = b.read(r)
            except (IndexError, KeyError, AttributeError):
                continue
            h = b.handle
            if hasattr(h, "min") and h.min is not None:
                v = _clamp(v, h.min, h.max)
            h.value = v
        self._sync_history()

    def _sync_history(self) -> None:
        h = self.studio.history
        self.undo_btn.disabled = not h.can_undo
        self.redo_btn.disabled = not h.can_redo
        labels = h.labels()[-8:]
        self.history_md.content = "  \n".join(
            ("**→ " + t + "**") if cur else t for t, cur in labels
        )

    def _show_refusal(self, key: str | None, message: str) -> None:
        group = _group_of(key or "")
        for g, md in self.refusal_md.items():
            md.content = f"**refused:** {_md(message)}" if message and g == group else ""
        if message and group not in self.refusal_md:
            self.status.content = f"**refused:** {_md(message)}"


def _refusal_key(err: BonescaffoldError) -> str:
    """The recipe key an engine refusal names: its own, else the one its message spells."""
    if err.full_key:
        return err.full_key
    m = _KEY_IN_MESSAGE.search(str(err))
    return m.group(1) if m else ""


def _give_the_cell(d: dict, p) -> None:
    """``d`` (a porous table of architecture ``p``) without its pore-diameter target and with
    the cell given again: the starting cell size, or seed count for Voronoi."""
    d.pop("pore_diameter", None)
    d.pop("pore_diameter_definition", None)
    if p.architecture == "voronoi":
        d["n_random"] = NEW_POROUS["voronoi"]["n_random"]
    else:
        family = "tpms" if p.architecture in TPMS else "lattice"
        d["cell_size"] = NEW_POROUS[family]["cell_size"]


def _group_of(key: str) -> str:
    if key in ("roi", "roi_p0", "roi_p1"):
        return "roi"
    if key == "guide":
        return "guided"
    head = key.split(".")[0]
    return head if head in GROUPS else ""


def _clamp(v, lo, hi):
    return min(max(v, lo), hi)


def _hex(rgb) -> str:
    return "#" + "".join(f"{c:02x}" for c in rgb)


def _md(text: str) -> str:
    return text.replace("|", "\\|").replace("*", "\\*").replace("_", "\\_")


def _detail_label(n: int) -> str:
    """The View tab's name of a display budget: ``full`` or ``≤ 100 k triangles``."""
    if n == 0:
        return "full"
    return f"≤ {n // 1000} k triangles" if n % 1000 == 0 else f"≤ {n} triangles"


def _order(n: int) -> float:
    """Budgets from full detail (0) down to the smallest."""
    return -float("inf") if n == 0 else -n
