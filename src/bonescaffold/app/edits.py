"""Edits of a recipe by key, and clicks on the bone turned into recipe edits.

Keys are dotted paths into the recipe's tables as the TOML file spells them: ``voxel``,
``roi.radius``, ``approach.1.angle_deg``, ``flange.0.line``, ``porous.a.cell_size``,
``guided.curves.0``. Every edit is validated by the recipe's own models; a refused value is a
:class:`~bonescaffold.errors.ParameterError` whose ``key`` is the key edited, so the app shows
it next to the control that made it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..errors import ParameterError
from ..workflow.recipe import Recipe
from ..workflow.recipe_keys import set_key, validated
from .picking import Hit

#: parameters of a new flange placed by two clicks (the recipe's defaults otherwise)
NEW_FLANGE = {"width": 8.0, "thickness": 1.5, "screw_holes": 2}


def without_body_b(recipe: Recipe) -> Recipe:
    """``recipe`` with one approach: body b's approach, flanges and porous table removed."""
    data = recipe.model_dump(mode="json")
    data["approach"] = data["approach"][:1]
    data["flange"] = [f for f in data["flange"] if f["body"] == "a"]
    data["porous"].pop("b", None)
    return validated(data, "approach.1")


def point(hit: Hit) -> list[float]:
    """A picked point as the recipe stores it (mm, rounded to 1 µm so files stay readable)."""
    return [round(float(x), 3) for x in hit.point]


Tool = Literal["none", "roi", "roi_p0", "roi_p1", "guide", "flange"]


@dataclass
class Placement:
    """What the next clicks on the bone do.

    - ``roi``: two clicks set the ROI axis's end points p0 then p1 (each at the middle of the
      bone under the pointer);
    - ``roi_p0`` / ``roi_p1``: one click moves that end point;
    - ``guide``: each click adds a surface point to guide curve ``curve`` (a new curve when
      ``curve`` is past the last one); ``move`` set to a point's index moves that point
      instead;
    - ``flange``: two clicks set a flange line's ends: of flange ``flange`` when it exists,
      else a new flange on ``body``.
    """

    tool: Tool = "none"
    curve: int = 0
    move: int | None = None
    flange: int | None = None
    body: str = "a"
    pending: list[list[float]] = field(default_factory=list)

    def prompt(self) -> str:
        """What the next click does, in words (shown beside the tool)."""
        if self.tool == "roi":
            return "click the bone at the ROI axis's " + (
                "second end" if self.pending else "first end"
            )
        if self.tool in ("roi_p0", "roi_p1"):
            return f"click the bone where ROI end {self.tool[-2:]} goes"
        if self.tool == "guide":
            if self.move is not None:
                return f"click the bone where point {self.move} of guide curve {self.curve} goes"
            return f"click the bone to add a point to guide curve {self.curve}"
        if self.tool == "flange":
            which = (
                f"flange {self.flange}"
                if self.flange is not None
                else f"a new flange on body {self.body}"
            )
            end = "second end" if self.pending else "first end"
            return f"click the bone at the {end} of {which}'s line"
        return "choose a tool to place points on the bone"

    def click(self, recipe: Recipe, surface: Hit, center: Hit | None) -> tuple[Recipe | None, str]:
        """Apply one click: the new recipe (None while a two-click tool waits for its second
        point) and a label for the history."""
        if self.tool == "none":
            return None, ""
        if self.tool in ("roi", "roi_p0", "roi_p1"):
            p = point(center or surface)
            if self.tool == "roi" and not self.pending:
                self.pending = [p]
                return None, ""
            if self.tool == "roi":
                (p0,), p1 = self.pending, p
                self.pending = []
                self.tool = "none"
                roi = recipe.roi.model_dump(mode="json")
                return set_key(recipe, "roi", {**roi, "p0": p0, "p1": p1}), "ROI axis placed"
            end = self.tool[-2:]
            self.tool = "none"
            return set_key(recipe, f"roi.{end}", p), f"ROI {end} moved"
        if self.tool == "guide":
            p = point(surface)
            curves = [list(c) for c in recipe.guided.curves]
            if self.move is not None:
                c = curves[self.curve]
                c[self.move] = p
                out = set_key(recipe, f"guided.curves.{self.curve}", c)
                label = f"guide curve {self.curve}: point {self.move} moved"
                self.move = None
                return out, label
            if self.curve >= len(curves):
                self.curve = len(curves)
                self.pending.append(p)
                if len(self.pending) < 2:  # a curve needs two points to be one
                    return None, ""
                new, self.pending = self.pending, []
                return set_key(
                    recipe, f"guided.curves.{self.curve}", new
                ), f"guide curve {self.curve} started"
            c = [*curves[self.curve], p]
            out = set_key(recipe, f"guided.curves.{self.curve}", c)
            return out, f"guide curve {self.curve}: point {len(c) - 1} added"
        if self.tool == "flange":
            p = point(surface)
            if not self.pending:
                self.pending = [p]
                return None, ""
            line = [self.pending[0], p]
            self.pending = []
            self.tool = "none"
            if self.flange is not None and self.flange < len(recipe.flange):
                return set_key(
                    recipe, f"flange.{self.flange}.line", line
                ), f"flange {self.flange}: line placed"
            i = len(recipe.flange)
            out = set_key(recipe, f"flange.{i}", {**NEW_FLANGE, "line": line, "body": self.body})
            self.flange = i
            return out, f"flange {i} added on body {self.body}"
        raise ParameterError(f"unknown tool {self.tool!r}")


def default_roi(vertices: np.ndarray) -> dict:
    """A starting ROI for a bone with no recipe: along the bone's long (principal) axis, the
    middle third of its length, radius 0.8× the bone's largest half-width across that axis,
    so that the first design is visible at once and the engineer then points it at the defect."""
    v = np.asarray(vertices, dtype=np.float64)
    c = v.mean(axis=0)
    _, _, vt = np.linalg.svd(v - c, full_matrices=False)
    axis = vt[0] * (1.0 if vt[0][int(np.argmax(np.abs(vt[0])))] > 0 else -1.0)
    s = (v - c) @ axis
    lo, hi = float(s.min()), float(s.max())
    mid, third = 0.5 * (lo + hi), (hi - lo) / 6.0
    across = (v - c) - np.outer(s, axis)
    radius = 0.8 * float(np.linalg.norm(across, axis=1).max())
    p0 = c + (mid - third) * axis
    p1 = c + (mid + third) * axis
    return {
        "p0": [round(float(x), 3) for x in p0],
        "p1": [round(float(x), 3) for x in p1],
        "radius": round(max(radius, 1.0), 3),
    }
