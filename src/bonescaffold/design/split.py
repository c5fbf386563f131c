"""Two surgical approaches and the split plane (paper A.2.2, section 3.2).

Each body ``i`` can reach ``R_i = envelope − shadow_i``. With ``F`` the body inserted first
(the one that reaches more) and ``L`` the later one:

* ``F0 = (R_F ∩ side_F) ∪ (R_F − R_L)``: its side of the plane plus what L cannot reach
  (the paper's criss-cross extensions);
* ``L  = (R_L − F0) − sweep(F0, d_L)``: the rest of L's reach, minus whatever would make it
  strike the seated F on its way in along ``d_L``;
* ``F  = R_F − (L + gap)``: F takes back all it can reach that L did not take, up to
  ``GAP_VOXELS`` from L.

The bodies are disjoint by construction, ``GAP_VOXELS`` apart; F avoids the bone (it lies in
R_F) and goes in first; L avoids the bone (it lies in R_L) and the seated F (what F took back
lies in sweep(F0, d_L) grown by the gap, whose sweep is itself, which L avoids); and F ∪ L
covers R_F but for the gap along L's surface, so the two bodies fill as much as the better
single approach, less that slit. Without the gap F would end on L's surface exactly, and L
slides along that surface on its way in (the sides of a sweep along d_L are parallel to d_L):
two meshes of one surface sliding along each other overlap by their sampling error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from pydantic import BaseModel, ConfigDict, Field

from ..errors import ParameterError
from ..kernel import composite
from ..kernel.components import drop_small_components
from ..kernel.levelset import LevelSet, resize
from ..kernel.sweep import sweep
from .approach import on_box, reach_box, shadow
from .frame import Frame, rotate


class SplitPlaneParams(BaseModel):
    """User adjustments of the default split plane (through the axis, bisecting the approaches)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    offset_mm: float = Field(
        0.0, ge=-1000, le=1000, description="shift along the plane normal (toward body a)"
    )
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
    envelope: LevelSet  # cropped to its inside
    shadows: dict[str, LevelSet]

    def reach(self, body: str) -> LevelSet:
        """What ``body``'s approach alone can fill: envelope − its shadow."""
        return composite.difference(self.envelope, self.shadows[body])


@njit(cache=True, nogil=True, parallel=True)
def _first_body(env, sf, sl, p0, n, h, band):  # pragma: no cover - jitted
    """F0 = max(env, −sh_F, min(side_F, sh_L)), clamped: the first body's side of the plane
    (``side_F = (x − p0)·n``, index coordinates of ``env``) and what L cannot reach, both
    within F's reach. Written as one composition of the original fields, so no sheet of
    near-zero values appears where two derived fields share a surface."""
    nx, ny, nz = env.shape
    out = np.empty((nx, ny, nz), dtype=np.float32)
    for i in prange(nx):
        for j in range(ny):
            base = (i - p0[0]) * n[0] + (j - p0[1]) * n[1]
            for k in range(nz):
                side = (base + (k - p0[2]) * n[2]) * h
                v = sl[i, j, k]
                v = side if side < v else v
                w = -sf[i, j, k]
                v = w if w > v else v
                w = env[i, j, k]
                v = w if w > v else v
                out[i, j, k] = min(max(v, -band), band)
    return out


@njit(cache=True, nogil=True, parallel=True)
def _minus_all(env, a, b, c, margin, band):  # pragma: no cover - jitted
    """max(env, −a, −b, margin − c), clamped: the envelope minus three solids (the last one
    grown by ``margin``). L = env − sh_L − F0 − (blocked + margin); F = env − sh_F − L."""
    nx, ny, nz = env.shape
    out = np.empty((nx, ny, nz), dtype=np.float32)
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                v = env[i, j, k]
                w = -a[i, j, k]
                v = w if w > v else v
                w = -b[i, j, k]
                v = w if w > v else v
                w = margin - c[i, j, k]
                v = w if w > v else v
                out[i, j, k] = min(max(v, -band), band)
    return out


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


#: voxels between the seated first body and the later body's way in (see split_bodies)
GAP_VOXELS = 0.75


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
    """Split the envelope into bodies ``a`` (approach ``d_a``) and ``b`` (``d_b``); see module.

    ``shadows`` (the bone swept along each direction) must cover the envelope's inside box;
    they are computed when not given.
    """
    dirs = {"a": np.asarray(d_a, float), "b": np.asarray(d_b, float)}
    sh = shadows or {k: shadow(bone, d, envelope) for k, d in dirs.items()}
    box, (ca, cb) = reach_box(envelope, [sh["a"], sh["b"]], min_fragment_mm3)
    if box is None:
        raise ParameterError("neither approach reaches any of the cavity: no scaffold to split")
    envelope = resize(envelope, *box)  # every grid below lives on the reaches' box
    h, band = envelope.voxel, envelope.band
    sub = {k: on_box(v, *box) for k, v in sh.items()}
    first = "a" if ca >= cb else "b"
    later = "b" if first == "a" else "a"
    towards = plane.normal if first == "b" else -plane.normal  # the half-space's outside
    p0 = np.asarray(plane.point, dtype=np.float64) / h - envelope.offset
    f0 = LevelSet(
        _first_body(envelope.values, sub[first], sub[later], p0, towards, h, np.float32(band)),
        envelope.offset.copy(), h, band,
    )  # fmt: skip
    blocked = sweep(f0, dirs[later], box=envelope)
    # GAP_VOXELS between the seated F and L's path: the sweep is within a quarter voxel at swept
    # sharp edges and each mesh within a fraction of one of its field, so the meshes neither
    # touch nor overlap on the way in
    late = _minus_all(
        envelope.values, sub[later], f0.values, blocked.values, np.float32(GAP_VOXELS * h),
        np.float32(band),
    )  # fmt: skip
    late = LevelSet(late, envelope.offset.copy(), h, band)
    late, _ = drop_small_components(late, min_fragment_mm3, inplace=True)
    # F takes back what L did not take, but not up to L's surface: where the two would share
    # it, L slides along it on its way in (the sides of F0's sweep are parallel to d_L), and
    # two meshes of one surface sliding along each other overlap by their sampling error
    early = _minus_all(
        envelope.values, sub[first], late.values, late.values, np.float32(GAP_VOXELS * h),
        np.float32(band),
    )  # fmt: skip
    early = LevelSet(early, envelope.offset.copy(), h, band)
    early, _ = drop_small_components(early, min_fragment_mm3, inplace=True)
    bodies = {first: early, later: late}
    return TwoBodies(bodies, dirs, [first, later], plane, envelope, sh)
