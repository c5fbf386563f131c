"""Surgical approach (paper A.2.2, Eq. A2): solid scaffold = envelope − shadow of the bone.

The paper's "projected ROI mesh" (first hits of rays cast along the approach, a fabric draped
over the bone) bounds the bone swept along the insertion direction d: the shadow
``S = {b + t·d : b in bone, t >= 0}``. Every point of ``envelope − S`` can travel back along −d
without meeting bone, so the scaffold slides in unobstructed; undercuts and the islands they
would cut off disappear by construction.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..errors import ParameterError
from ..kernel import composite
from ..kernel.components import drop_small_components
from ..kernel.levelset import LevelSet
from ..kernel.sweep import sweep
from .frame import Frame, approach_direction


class ApproachParams(BaseModel):
    """One surgical approach: angle about the ROI axis and elevation out of that plane (deg)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    angle_deg: float = Field(0.0, description="0..360 about the axis from the reference e1")
    elevation_deg: float = Field(0.0, ge=-89.0, le=89.0)

    @field_validator("angle_deg", "elevation_deg")
    @classmethod
    def _finite(cls, v):
        if not np.isfinite(v):
            raise ValueError(f"approach angles must be finite degrees, got {v}")
        return float(v)

    @field_validator("angle_deg")
    @classmethod
    def _range(cls, v):
        if not 0.0 <= v <= 360.0:
            raise ValueError(f"approach angle must be within 0..360 degrees, got {v}")
        return v

    def direction(self, frame: Frame) -> np.ndarray:
        return approach_direction(frame, self.angle_deg, self.elevation_deg)


def shadow(bone: LevelSet, direction: np.ndarray, box: LevelSet) -> LevelSet:
    """The bone swept along the insertion ``direction``, on ``box`` (mm, negative inside).

    The sweep reads the bone grid in place and marches only the lines that reach ``box``.
    On smooth bone it is within a few hundredths of a voxel of the exact shadow, and within a
    quarter voxel along swept sharp edges (:mod:`~..kernel.sweep`). No margin is added here:
    the clearance step sets the scaffold back from every surface.
    """
    return sweep(bone, direction, box=box)


def keep_large_components(ls: LevelSet, min_volume_mm3: float) -> tuple[LevelSet, int]:
    """Drop inside components smaller than ``min_volume_mm3``; returns (result, n dropped)."""
    return drop_small_components(ls, min_volume_mm3)


def solid_scaffold(
    envelope: LevelSet,
    bone: LevelSet,
    direction: np.ndarray,
    *,
    min_fragment_mm3: float | None = None,
) -> tuple[LevelSet, LevelSet]:
    """(solid scaffold, shadow) for one insertion direction (Eq. A2).

    ``min_fragment_mm3`` drops pieces of the solid too small to print or place (default: a
    ball of 1 mm diameter); each remaining piece is still insertable along ``direction``.
    """
    d = np.asarray(direction, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
        raise ParameterError(f"insertion direction must be a non-zero 3-vector, got {direction}")
    sh = shadow(bone, d, envelope)
    solid = composite.difference(envelope, sh)
    if min_fragment_mm3 is None:
        min_fragment_mm3 = np.pi / 6.0
    solid, _ = keep_large_components(solid, min_fragment_mm3)
    return solid, sh


def naive_scaffold(envelope: LevelSet, bone: LevelSet) -> LevelSet:
    """Envelope − bone: the paper's Eq. 1 scaffold, which ignores how it gets in."""
    return composite.difference(envelope, bone)
