"""Virtual insertion (paper A.4.3): slide the scaffold in along its approach and measure.

(a) the overlap volume between the obstacle (bone, plus bodies already seated) and the scaffold
at every step from fully outside to seated — the number that replaces inspection by eye;
(b) section images on any plane at chosen steps, bone and scaffold in two colours (Fig. 8A).

A scaffold that is ``s`` mm short of its seat occupies ``P − s·d`` where ``P`` is its seated
inside region and ``d`` the insertion direction.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit, prange

from ..atomic import atomic_open
from ..errors import ParameterError
from ..kernel.levelset import LevelSet


@dataclass
class InsertionResult:
    direction: np.ndarray  # unit, world: the way the scaffold travels
    travel_mm: np.ndarray  # remaining travel per step, from fully outside down to 0 (seated)
    overlap_mm3: np.ndarray  # obstacle ∩ scaffold volume per step
    max_overlap_mm3: float

    def to_dict(self) -> dict:
        return {
            "direction": [float(x) for x in self.direction],
            "travel_mm": [round(float(x), 6) for x in self.travel_mm],
            "overlap_mm3": [round(float(x), 6) for x in self.overlap_mm3],
            "max_overlap_mm3": round(float(self.max_overlap_mm3), 6),
        }


@njit(cache=True, nogil=True, parallel=True)
def _count_inside(points, shift, values, offset, h, threshold):  # pragma: no cover - jitted
    """Number of world points (after adding ``shift``) where the trilinear field < threshold."""
    n = points.shape[0]
    nx, ny, nz = values.shape
    hits = np.zeros(n, dtype=np.uint8)
    for p in prange(n):
        x = (points[p, 0] + shift[0]) / h - offset[0]
        y = (points[p, 1] + shift[1]) / h - offset[1]
        z = (points[p, 2] + shift[2]) / h - offset[2]
        i, j, k = int(np.floor(x)), int(np.floor(y)), int(np.floor(z))
        if i < 0 or j < 0 or k < 0 or i >= nx - 1 or j >= ny - 1 or k >= nz - 1:
            continue
        fx, fy, fz = x - i, y - j, z - k
        v = (
            (1 - fx) * ((1 - fy) * ((1 - fz) * values[i, j, k] + fz * values[i, j, k + 1])
                        + fy * ((1 - fz) * values[i, j + 1, k] + fz * values[i, j + 1, k + 1]))
            + fx * ((1 - fy) * ((1 - fz) * values[i + 1, j, k] + fz * values[i + 1, j, k + 1])
                    + fy * ((1 - fz) * values[i + 1, j + 1, k] + fz * values[i + 1, j + 1, k + 1]))
        )  # fmt: skip
        if v < threshold:
            hits[p] = 1
    return hits.sum()


def inside_points(ls: LevelSet) -> np.ndarray:
    """World positions (mm) of the samples inside ``ls``: its voxel-centred volume elements."""
    ijk = np.argwhere(ls.values < 0)
    return (ijk + ls.offset) * ls.voxel


def insertion_overlap(
    scaffold: LevelSet,
    obstacle: LevelSet,
    direction,
    *,
    n_steps: int = 40,
    start_travel_mm: float | None = None,
) -> InsertionResult:
    """Overlap (mm³) of ``obstacle`` with ``scaffold`` sliding in along ``direction``.

    Parameters
    ----------
    start_travel_mm : travel at the first step; default: far enough that the scaffold starts
        clear of the whole obstacle box along −d.
    """
    d = np.asarray(direction, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
        raise ParameterError(f"insertion direction must be a non-zero 3-vector, got {direction}")
    d = d / np.linalg.norm(d)
    if n_steps < 1:
        raise ParameterError("n_steps must be at least 1")
    pts = inside_points(scaffold)
    if start_travel_mm is None:
        lo, hi = obstacle.bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])  # fmt: skip
        span_obstacle = corners @ d
        span_scaffold = pts @ d if len(pts) else np.zeros(1)
        start_travel_mm = (
            max(0.0, float(span_scaffold.max() - span_obstacle.min())) + obstacle.voxel
        )
    travel = np.linspace(float(start_travel_mm), 0.0, n_steps + 1)
    vals = obstacle.values
    off = obstacle.offset.astype(np.float64)
    cell = obstacle.voxel**3 if abs(obstacle.voxel - scaffold.voxel) < 1e-12 else scaffold.voxel**3
    overlap = np.array(
        [_count_inside(pts, -s * d, vals, off, obstacle.voxel, 0.0) * cell for s in travel]
    )
    return InsertionResult(d, travel, overlap, float(overlap.max()) if len(overlap) else 0.0)


def section_image(
    path: str | Path,
    bone: LevelSet,
    scaffolds: dict[str, tuple[LevelSet, np.ndarray, float]],
    plane_point,
    plane_normal,
    *,
    title: str = "",
    half_size_mm: float | None = None,
) -> None:
    """PNG of the section of bone and scaffold(s) on a plane (Fig. 8A).

    ``scaffolds`` maps a name to (level set, insertion direction, travel mm still to go): each
    is drawn ``travel`` mm short of its seat along its own direction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = np.asarray(plane_point, dtype=np.float64)
    n = np.asarray(plane_normal, dtype=np.float64)
    n /= np.linalg.norm(n)
    ref = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(n, ref)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    if half_size_mm is None:
        lo, hi = next(iter(scaffolds.values()))[0].bounds
        half_size_mm = 0.75 * float(np.linalg.norm(hi - lo))
    h = bone.voxel
    g = np.arange(-half_size_mm, half_size_mm + h, h)
    uu, vv = np.meshgrid(g, g, indexing="ij")
    world = p + uu[..., None] * e1 + vv[..., None] * e2
    flat = world.reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(5, 5), dpi=100)
    ax.contourf(uu, vv, bone.sample(flat).reshape(uu.shape), levels=[-1e9, 0],
                colors=["#d9c7a0"])  # fmt: skip
    colours = ["#3a7bd5", "#2eaa6b", "#c0392b"]
    for (name, (ls, d, travel)), c in zip(scaffolds.items(), colours, strict=False):
        dd = np.asarray(d, dtype=np.float64)
        f = ls.sample(flat + travel * dd / np.linalg.norm(dd)).reshape(uu.shape)
        if (f < 0).any():
            ax.contourf(uu, vv, f, levels=[-1e9, 0], colors=[c], alpha=0.85)
        ax.plot([], [], color=c, lw=6, label=f"scaffold {name}")
    ax.plot([], [], color="#d9c7a0", lw=6, label="bone")
    ax.set_aspect("equal")
    ax.set_xlabel("mm")
    ax.set_ylabel("mm")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    with atomic_open(path) as fh:
        fig.savefig(fh, format="png", metadata={"Software": None})
    plt.close(fig)
