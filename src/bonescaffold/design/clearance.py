"""Clearance (paper A.2.3): offset the solid scaffold to compensate a printer's dimensional error.

Negative shrinks (the paper used −0.1 mm), positive dilates. The solid comes out of lofts,
sweeps and Booleans, whose fields are distances only up to a factor near seams and between
loft planes, so the offset always rebuilds a true signed distance first
(:func:`bonescaffold.kernel.filter.rebuild`): a 0.1 mm clearance is 0.1 mm everywhere.
"""

from __future__ import annotations

import numpy as np

from ..errors import ParameterError
from ..kernel.filter import rebuild
from ..kernel.levelset import LevelSet, resize

DEFAULT_CLEARANCE_MM = -0.1


def apply_clearance(
    solid: LevelSet, clearance_mm: float = DEFAULT_CLEARANCE_MM, box=None
) -> LevelSet:
    """The solid offset by ``clearance_mm`` (mm; < 0 shrinks), exact to the sampling.

    ``box``: (offset, shape) to compute on (see :func:`~bonescaffold.kernel.filter.rebuild`).
    """
    c = float(clearance_mm)
    if not np.isfinite(c) or abs(c) > 2.0:
        raise ParameterError(f"clearance must be within ±2 mm, got {clearance_mm!r}")
    if c == 0:
        return solid if box is None else resize(solid, *box)
    # one rebuild wide enough that the shifted field is still exact within solid.band (it
    # grows the box by |c|, room enough for a dilation too), shifted and clamped in its pass
    return rebuild(solid, band=solid.band + abs(c), box=box, shift=c, clamp=solid.band)
