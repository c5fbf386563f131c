"""Two surgical approaches and the split plane (paper A.2.2, section 3.2).

Each body ``i`` can reach ``R_i = envelope − shadow_i``. With ``F`` the body inserted first
(the one that reaches more) and ``L`` the later one:

* ``F0 = (R_F ∩ side_F) ∪ (R_F − R_L)``: its side of the plane plus what L cannot reach
  (the paper's criss-cross extensions);
* ``L  = (R_L − F0) − sweep(F0, d_L)``: the rest of L's reach, minus whatever would make it
  strike the seated F on its way in along ``d_L``;
* ``F  = R_F − L``: F takes back all it can reach that L did not take.

The bodies are disjoint by construction; F avoids the bone (it lies in R_F) and goes in first;
L avoids the bone (it lies in R_L) and the seated F (what F took back lies in
sweep(F0, d_L), whose sweep is itself, which L avoids); and F ∪ L ⊇ R_F, so the two bodies
fill at least as much as the better single approach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..errors import ParameterError
from ..kernel import composite, fields, measure
from ..kernel.filter import rebuild
from ..kernel.levelset import LevelSet
from ..kernel.sweep import sweep
from .approach import SWEEP_STEP, keep_large_components, shadow
from .frame import Frame, rotate


class SplitPlaneParams(BaseModel):
    """User adjustments of the default split plane (through the axis, bisecting the approaches)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    offset_mm: float = Field(0.0, description="shift along the plane normal (toward body a)")
    rotation_deg: float = Field(0.0, ge=-180, le=180, description="turn about the ROI axis")
    tilt_deg: float = Field(0.0, ge=-80, le=80, description="tilt out of the axis")


@dataclass
class SplitPlane:
    point: np.ndarray  # world mm
    normal: np.ndarray  # unit, points to body a's side


@dataclass
class TwoBodies:
    bodies: dict[str, LevelSet]  # "a", "b"
    directions: dict[str, np.ndarray]
    order: list[str]  # insertion order, first to last
    plane: SplitPlane
    reach: dict[str, LevelSet]


def split_plane(
    frame: Frame, centre: np.ndarray, d_a: np.ndarray, d_b: np.ndarray, params: SplitPlaneParams
) -> SplitPlane:
    """The plane through ``centre`` that bisects the two approaches, then offset/rotated/tilted.

    Its normal is ``u_a − u_b`` (the surgeons' sides, ``u = −d``): for two approaches at the
    same elevation the plane contains the ROI axis; approaches from above and below the
    defect (elevations of opposite sign) split it across the axis instead.
    """
    a = frame.a
    ua = -np.asarray(d_a, dtype=np.float64)
    ub = -np.asarray(d_b, dtype=np.float64)
    ua, ub = ua / np.linalg.norm(ua), ub / np.linalg.norm(ub)
    n = ua - ub
    if np.linalg.norm(n) < 1e-3:
        raise ParameterError("the two approaches come from the same side: use a single body")
    n /= np.linalg.norm(n)
    n = rotate(n, a, params.rotation_deg)
    tilt_axis = np.cross(a, n)
    if np.linalg.norm(tilt_axis) < 1e-9:  # normal along the axis: tilt about e1
        tilt_axis = frame.e1
    n = rotate(n, tilt_axis / np.linalg.norm(tilt_axis), params.tilt_deg)
    return SplitPlane(np.asarray(centre, dtype=np.float64) + params.offset_mm * n, n)


def split_bodies(
    envelope: LevelSet,
    bone: LevelSet,
    d_a: np.ndarray,
    d_b: np.ndarray,
    plane: SplitPlane,
    *,
    shadows: dict[str, LevelSet] | None = None,
    min_fragment_mm3: float = np.pi / 6.0,
) -> TwoBodies:
    """Split the envelope into bodies ``a`` (approach ``d_a``) and ``b`` (``d_b``); see module."""
    dirs = {"a": np.asarray(d_a, float), "b": np.asarray(d_b, float)}
    sh = shadows or {k: shadow(bone, d, envelope) for k, d in dirs.items()}
    envelope = composite.crop_to_inside(envelope)  # every grid below lives on this box
    reach = {k: composite.difference(envelope, sh[k]) for k in dirs}
    vol = {k: measure.voxel_volume(reach[k]) for k in dirs}
    first = "a" if vol["a"] >= vol["b"] else "b"
    later = "b" if first == "a" else "a"
    towards = plane.normal if first == "b" else -plane.normal  # the half-space's outside
    side_first = fields.halfspace(plane.point, towards, like=envelope)
    f0 = composite.union(
        composite.intersection(reach[first], side_first),
        composite.difference(reach[first], reach[later]),
    )
    # F0 is a max/min of fields: off its surface its small positive values are only lower
    # bounds, which the sweep would smear and the margin below turn inside. Sweep a true
    # distance instead.
    blocked = sweep(rebuild(f0), dirs[later], box=envelope, step_voxels=SWEEP_STEP)
    # conservative by half a translate step, plus half a voxel between the bodies' paths
    blocked.values -= np.float32((0.5 * SWEEP_STEP + 0.5) * blocked.voxel)
    late = composite.difference(composite.difference(reach[later], f0), blocked)
    late, _ = keep_large_components(late, min_fragment_mm3)
    early = composite.difference(reach[first], late)
    early, _ = keep_large_components(early, min_fragment_mm3)
    bodies = {first: early, later: late}
    return TwoBodies(bodies, dirs, [first, later], plane, reach)
