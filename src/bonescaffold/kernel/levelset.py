"""The level set: a signed distance field on one shared world lattice.

Conventions (every function in bonescaffold relies on them):

* Units are millimetres.
* Negative inside, zero on the surface, positive outside.
* Sample ``values[i, j, k]`` sits at world point ``(offset + (i, j, k)) * voxel``: every grid of a
  workflow lies on the lattice ``x = n * voxel`` (n an integer), so two grids of the same voxel size
  combine by index slicing, never by resampling.
* Values are exact distances (to sampling) within ``band`` mm of the surface and clamped to
  ``[-band, +band]`` beyond it. Outside its index box a level set is ``+band`` (background):
  a grid's box always contains its whole interior plus the band.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import psutil
from numba import njit, prange

from ..errors import ParameterError, ResourceError

DTYPE = np.float32
DEFAULT_BAND_VOXELS = 3.0
#: a single grid may take at most this share of the memory that is available now
MAX_GRID_SHARE_OF_RAM = 0.25


@njit(cache=True, nogil=True, parallel=True)
def index_bounds_below(values, level):  # pragma: no cover - jitted
    """(lo, hi) array indices (inclusive) of the samples < ``level``; hi[0] = -1 if none.

    One pass over the rows, stopping at the first and last hit of each (np.nonzero would
    allocate index arrays as large as the inside); the x-planes in parallel, each with its
    own bounds, reduced at the end.
    """
    nx, ny, nz = values.shape
    planes = np.empty((nx, 4), dtype=np.int64)  # per i: j_lo, j_hi (-1: none), k_lo, k_hi
    for i in prange(nx):
        jl, jh, kl, kh = ny, -1, nz, -1
        for j in range(ny):
            row = values[i, j]
            k0 = -1
            for k in range(nz):
                if row[k] < level:
                    k0 = k
                    break
            if k0 < 0:
                continue
            k1 = k0
            for k in range(nz - 1, k0 - 1, -1):
                if row[k] < level:
                    k1 = k
                    break
            jl, jh = min(jl, j), max(jh, j)
            kl, kh = min(kl, k0), max(kh, k1)
        planes[i, 0], planes[i, 1], planes[i, 2], planes[i, 3] = jl, jh, kl, kh
    lo = np.array([nx, ny, nz], dtype=np.int64)
    hi = np.array([-1, -1, -1], dtype=np.int64)
    for i in range(nx):
        if planes[i, 1] < 0:
            continue
        lo[0] = min(lo[0], i)
        hi[0] = max(hi[0], i)
        lo[1] = min(lo[1], planes[i, 0])
        hi[1] = max(hi[1], planes[i, 1])
        lo[2] = min(lo[2], planes[i, 2])
        hi[2] = max(hi[2], planes[i, 3])
    return lo, hi


def validate_voxel(voxel: float) -> float:
    """Return ``voxel`` as float or raise :class:`ParameterError` for a non-positive/NaN size."""
    v = float(voxel)
    if not np.isfinite(v) or v <= 0.0:
        raise ParameterError(f"voxel size must be a positive number of mm, got {voxel!r}")
    return v


def check_grid_memory(shape: tuple[int, ...], what: str = "level set") -> None:
    """Refuse a grid that would not fit comfortably in memory, naming the numbers."""
    nbytes = int(np.prod(np.asarray(shape, dtype=np.float64))) * np.dtype(DTYPE).itemsize
    avail = psutil.virtual_memory().available
    if nbytes > MAX_GRID_SHARE_OF_RAM * avail:
        raise ResourceError(
            f"a {what} of {shape[0]}x{shape[1]}x{shape[2]} voxels needs {nbytes / 2**30:.1f} GiB, "
            f"more than {MAX_GRID_SHARE_OF_RAM:.0%} of the {avail / 2**30:.1f} GiB available; "
            "use a larger voxel size or a smaller region of interest"
        )


def index_box(
    lo_mm: np.ndarray, hi_mm: np.ndarray, voxel: float, pad_mm: float = 0.0
) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Lattice index box (offset, shape) whose samples cover ``[lo - pad, hi + pad]`` (mm)."""
    voxel = validate_voxel(voxel)
    lo = np.floor((np.asarray(lo_mm, dtype=np.float64) - pad_mm) / voxel).astype(np.int64)
    hi = np.ceil((np.asarray(hi_mm, dtype=np.float64) + pad_mm) / voxel).astype(np.int64)
    shape = tuple(int(s) for s in (hi - lo + 1))
    return lo, shape  # type: ignore[return-value]


@dataclass(eq=False)
class LevelSet:
    """A narrow-band signed distance field on the world lattice (see module docstring).

    Parameters
    ----------
    values : (nx, ny, nz) float32 array, mm, negative inside, clamped to ``[-band, band]``.
    offset : (3,) int64, lattice index of ``values[0, 0, 0]``.
    voxel : lattice spacing h in mm.
    band : narrow-band half-width in mm.
    """

    values: np.ndarray
    offset: np.ndarray
    voxel: float
    band: float

    def __post_init__(self) -> None:
        self.values = np.ascontiguousarray(self.values, dtype=DTYPE)
        self.offset = np.asarray(self.offset, dtype=np.int64).reshape(3)
        self.voxel = validate_voxel(self.voxel)
        self.band = float(self.band)
        if self.values.ndim != 3:
            raise ParameterError(f"level set values must be 3-D, got shape {self.values.shape}")
        if not self.band > 0:
            raise ParameterError(f"band must be positive, got {self.band}")

    # construction ---------------------------------------------------------------------------
    @classmethod
    def empty(
        cls, offset: np.ndarray, shape: tuple[int, int, int], voxel: float, band: float
    ) -> LevelSet:
        """A level set that is all background (+band: outside everywhere)."""
        check_grid_memory(shape)
        shape = tuple(int(x) for x in shape)
        if math.prod(shape) < _PARALLEL_FILL:
            return cls(np.full(shape, band, dtype=DTYPE), offset, voxel, band)
        values = np.empty(shape, dtype=DTYPE)
        _fill(values, DTYPE(band))
        return cls(values, offset, voxel, band)

    @classmethod
    def around(
        cls, lo_mm: np.ndarray, hi_mm: np.ndarray, voxel: float, band: float | None = None
    ) -> LevelSet:
        """An empty level set whose box covers the world box [lo, hi] plus the band."""
        voxel = validate_voxel(voxel)
        band = DEFAULT_BAND_VOXELS * voxel if band is None else float(band)
        offset, shape = index_box(lo_mm, hi_mm, voxel, pad_mm=band + voxel)
        return cls.empty(offset, shape, voxel, band)

    def copy(self) -> LevelSet:
        return LevelSet(self.values.copy(), self.offset.copy(), self.voxel, self.band)

    def with_values(self, values: np.ndarray, band: float | None = None) -> LevelSet:
        """Same box and voxel, new values (clamped to the band)."""
        b = self.band if band is None else float(band)
        return LevelSet(
            np.clip(values, -b, b).astype(DTYPE, copy=False), self.offset, self.voxel, b
        )

    # geometry of the box ----------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.values.shape)  # type: ignore[return-value]

    @property
    def origin(self) -> np.ndarray:
        """World position (mm) of ``values[0, 0, 0]``."""
        return self.offset.astype(np.float64) * self.voxel

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World box (mm) spanned by the samples: (lo, hi)."""
        lo = self.origin
        return lo, lo + (np.asarray(self.shape, dtype=np.float64) - 1.0) * self.voxel

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World coordinates (mm) of the sample planes along x, y and z."""
        return tuple(
            (self.offset[a] + np.arange(self.shape[a], dtype=np.float64)) * self.voxel
            for a in range(3)
        )  # type: ignore[return-value]

    def world_to_index(self, points: np.ndarray) -> np.ndarray:
        """Continuous index coordinates into ``values`` of world points (mm)."""
        return np.asarray(points, dtype=np.float64) / self.voxel - self.offset

    # queries ------------------------------------------------------------------------------
    def sample(self, points: np.ndarray) -> np.ndarray:
        """Trilinear interpolation at world points (n, 3) in mm; +band outside the box."""
        from scipy.ndimage import map_coordinates

        idx = self.world_to_index(np.atleast_2d(points)).T
        return map_coordinates(
            self.values, idx, order=1, mode="constant", cval=self.band, prefilter=False
        )

    def gradient(self) -> np.ndarray:
        """Central-difference gradient (3, nx, ny, nz), 1/mm·mm = unitless (≈ unit normals)."""
        return np.stack(np.gradient(self.values, self.voxel), axis=0)

    @property
    def is_empty(self) -> bool:
        """True when no sample is inside (the solid has no volume at this resolution)."""
        return not bool((self.values < 0).any())

    def index_bounds(self, below: float = 0.0) -> tuple[np.ndarray, np.ndarray] | None:
        """Lattice index bounds [lo, hi) of the samples with value < ``below`` (default: the
        inside), or None when there are none."""
        lo, hi = index_bounds_below(self.values, DTYPE(below))
        if hi[0] < 0:
            return None
        return lo + self.offset, hi + 1 + self.offset

    def inside_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """World box (mm) of the samples that are inside, or None when empty."""
        b = self.index_bounds()
        if b is None:
            return None
        return b[0] * self.voxel, (b[1] - 1) * self.voxel

    def __repr__(self) -> str:
        return (
            f"LevelSet(shape={self.shape}, offset={self.offset.tolist()}, voxel={self.voxel}, "
            f"band={self.band})"
        )


def overlap_slices(
    a: LevelSet, b: LevelSet
) -> tuple[tuple[slice, slice, slice], tuple[slice, slice, slice]] | None:
    """Index slices of the common part of two boxes on the same lattice, or None if disjoint."""
    if abs(a.voxel - b.voxel) > 1e-12 * a.voxel:
        raise ParameterError(f"level sets on different lattices: voxel {a.voxel} vs {b.voxel}")
    lo = np.maximum(a.offset, b.offset)
    hi = np.minimum(a.offset + a.shape, b.offset + b.shape)
    if np.any(hi <= lo):
        return None
    sa = tuple(slice(int(l - o), int(h - o)) for l, h, o in zip(lo, hi, a.offset, strict=True))
    sb = tuple(slice(int(l - o), int(h - o)) for l, h, o in zip(lo, hi, b.offset, strict=True))
    return sa, sb  # type: ignore[return-value]


#: grids of at least this many samples are filled by all threads (below, one is faster)
_PARALLEL_FILL = 2_000_000


@njit(cache=True, nogil=True, parallel=True)
def _fill(out, value):  # pragma: no cover - jitted
    """out[...] = value, the x-planes in parallel (``np.full`` fills on one thread)."""
    for i in prange(out.shape[0]):
        out[i] = value


@njit(cache=True, nogil=True, parallel=True)
def _resized(src, off, out, background):  # pragma: no cover - jitted
    """out[i, j, k] = src[(i, j, k) + off] where that is in src, else background; every
    sample written once, the x-planes in parallel (a fill then a copy would write twice,
    both on one thread)."""
    nx, ny, nz = out.shape
    sx, sy, sz = src.shape
    for i in prange(nx):
        a = i + off[0]
        for j in range(ny):
            b = j + off[1]
            if 0 <= a < sx and 0 <= b < sy:
                for k in range(nz):
                    c = k + off[2]
                    out[i, j, k] = src[a, b, c] if 0 <= c < sz else background
            else:
                for k in range(nz):
                    out[i, j, k] = background


def resize(ls: LevelSet, offset: np.ndarray, shape: tuple[int, int, int]) -> LevelSet:
    """The same field on another index box: copied where the boxes overlap, background elsewhere."""
    offset = np.array(offset, dtype=np.int64).reshape(3)  # (a copy: never the caller's)
    shape = tuple(int(x) for x in shape)
    check_grid_memory(shape)
    out = np.empty(shape, dtype=DTYPE)
    _resized(ls.values, offset - ls.offset, out, DTYPE(ls.band))
    return LevelSet(out, offset, ls.voxel, ls.band)
