"""Porosity, pore sizes, interconnectivity and wall thickness (paper A.4.1–A.4.2), from the
level sets.

* Porosity (Eq. A3): (V_solid − V_porous) / V_solid with the flange region excluded.
* Pores are isolated per cell of the architecture, as the paper does with Booleans of the
  solid, the cells and the porous scaffold: per Voronoi cell (nearest seed), per unit cell
  (lattice index in the pattern frame), per TPMS channel (unit cell × labyrinth side). Each
  pore's effective diameter is that of the equal-volume sphere; its largest inscribed sphere
  comes from a Euclidean distance transform of the pore space.
* Interconnectivity: the share of the pore volume connected (6-connectivity of samples) to
  the outside of the solid; the rest are closed pores.
* Local thickness: twice the distance to the surface on the medial surface / axis of the
  inside (see :func:`local_thickness_mm`).

Everything runs on the bounding box of the inside samples (plus a margin) with the loops
compiled by Numba. The pore labelling and the pore-space distance transform give exactly what
``scipy.ndimage.label`` per cell and ``scipy.ndimage.distance_transform_edt`` give.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..errors import ParameterError
from ..kernel.components import face_neighbour
from ..kernel.levelset import LevelSet
from ..union_find import find, union


@dataclass
class PoreStats:
    effective_diameter_mm: np.ndarray  # per pore, equal-volume sphere
    inscribed_diameter_mm: np.ndarray  # per pore, largest inscribed sphere
    volume_mm3: np.ndarray  # per pore

    def summary(self, values: np.ndarray | None = None, bins: int = 20) -> dict:
        v = self.effective_diameter_mm if values is None else values
        if len(v) == 0:
            return {"n": 0}
        hist, edges = np.histogram(v, bins=bins)
        return {
            "n": int(len(v)),
            "mean": float(v.mean()),
            "median": float(np.median(v)),
            "p10": float(np.percentile(v, 10)),
            "p90": float(np.percentile(v, 90)),
            "histogram": {"counts": hist.tolist(), "edges_mm": [float(e) for e in edges]},
        }


# boxes and masks ------------------------------------------------------------------------------
def _inside_box(ls: LevelSet, pad: int) -> tuple[np.ndarray, tuple[int, int, int]] | None:
    """Lattice index box (offset, shape) of the inside samples grown by ``pad`` samples."""
    b = ls.index_bounds()
    if b is None:
        return None
    return b[0] - pad, tuple(int(n) for n in b[1] - b[0] + 2 * pad)


def _overlap(ls: LevelSet, offset: np.ndarray, shape: tuple[int, int, int]):
    """Slices (into the box, into ``ls.values``) of the common part, or None if disjoint."""
    lo = np.maximum(offset, ls.offset)
    hi = np.minimum(offset + np.asarray(shape), ls.offset + np.asarray(ls.shape))
    if np.any(hi <= lo):
        return None
    dst = tuple(slice(int(a - o), int(b - o)) for a, b, o in zip(lo, hi, offset, strict=True))
    src = tuple(slice(int(a - o), int(b - o)) for a, b, o in zip(lo, hi, ls.offset, strict=True))
    return dst, src


def _check_lattice(a: LevelSet, b: LevelSet) -> None:
    if abs(a.voxel - b.voxel) > 1e-12 * a.voxel:
        raise ParameterError(f"level sets on different lattices: voxel {a.voxel} vs {b.voxel}")


def _inside_on(ls: LevelSet, offset: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Boolean mask of the inside of ``ls`` on another index box (outside beyond its box)."""
    out = np.zeros(shape, dtype=bool)
    sl = _overlap(ls, offset, shape)
    if sl is not None:
        np.less(ls.values[sl[1]], 0, out=out[sl[0]])
    return out


def _values_on(ls: LevelSet, offset: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """The values of ``ls`` on another index box (+band beyond its box)."""
    out = np.full(shape, ls.band, dtype=np.float32)
    sl = _overlap(ls, offset, shape)
    if sl is not None:
        out[sl[0]] = ls.values[sl[1]]
    return out


def _crop_masks(solid: LevelSet, porous: LevelSet, flange_region: LevelSet | None):
    """(offset, inside solid, inside solid minus flange region, inside porous) on the box of
    the solid's inside samples grown by one sample, or None when the solid is empty."""
    _check_lattice(solid, porous)
    if flange_region is not None:
        _check_lattice(solid, flange_region)
    box = _inside_box(solid, 1)
    if box is None:
        return None
    offset, shape = box
    s_all = _inside_on(solid, offset, shape)
    p = _inside_on(porous, offset, shape)
    s = s_all
    if flange_region is not None:
        s = s_all & ~_inside_on(flange_region, offset, shape)
    return offset, s_all, s, p


def pore_space(solid: LevelSet, porous: LevelSet, flange_region=None) -> np.ndarray:
    """Boolean mask (on the solid's box) of the samples inside the solid but not the porous."""
    out = np.zeros(solid.shape, dtype=bool)
    m = _crop_masks(solid, porous, flange_region)
    if m is None:
        return out
    offset, _, s, p = m
    sl = _overlap(solid, offset, s.shape)
    if sl is not None:
        out[sl[1]] = (s & ~p)[sl[0]]
    return out


# connected components -------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _label6(member, key, use_key):  # pragma: no cover - jitted
    """Labels 1..n of the 6-connected components of ``member`` (0 elsewhere), and n.

    With ``use_key`` two face neighbours join only when their ``key`` is equal. Components are
    numbered in raster order of their first sample, as ``scipy.ndimage.label`` numbers them.
    Union-find whose roots are each set's first sample in raster order.
    """
    nx, ny, nz = member.shape
    m = member.reshape(-1)
    kf = key.reshape(-1)
    syz = ny * nz
    parent = np.empty(m.size, dtype=np.int32)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                x = i * syz + j * nz + k
                if not m[x]:
                    continue
                parent[x] = x
                if k > 0 and m[x - 1] and (not use_key or kf[x - 1] == kf[x]):
                    union(parent, x - 1, x)
                if j > 0 and m[x - nz] and (not use_key or kf[x - nz] == kf[x]):
                    union(parent, x - nz, x)
                if i > 0 and m[x - syz] and (not use_key or kf[x - syz] == kf[x]):
                    union(parent, x - syz, x)
    labels = np.zeros(m.size, dtype=np.int32)
    n = 0
    for x in range(m.size):
        if m[x]:
            r = find(parent, x)
            if r == x:
                n += 1
                labels[x] = n
            else:
                labels[x] = labels[r]
    return labels.reshape(member.shape), n


@njit(cache=True, nogil=True)
def _open_components(labels, n, solid, porous, pores):  # pragma: no cover - jitted
    """(pore samples in components next to open space outside the solid, closed components
    that hold pore samples) for ``labels`` of the open samples inside the solid."""
    nx, ny, nz = labels.shape
    is_open = np.zeros(n + 1, dtype=np.bool_)
    has_pore = np.zeros(n + 1, dtype=np.bool_)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                lab = labels[i, j, k]
                if lab == 0:
                    continue
                if pores[i, j, k]:
                    has_pore[lab] = True
                if is_open[lab]:
                    continue
                for d in range(6):
                    a, b, c = face_neighbour(i, j, k, d)
                    if a < 0 or b < 0 or c < 0 or a >= nx or b >= ny or c >= nz:
                        is_open[lab] = True  # beyond the box: outside the solid, open
                        break
                    if not solid[a, b, c] and not porous[a, b, c]:
                        is_open[lab] = True
                        break
    connected = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if pores[i, j, k] and is_open[labels[i, j, k]]:
                    connected += 1
    closed = 0
    for lab in range(1, n + 1):
        if has_pore[lab] and not is_open[lab]:
            closed += 1
    return connected, closed


def interconnectivity(
    solid: LevelSet, porous: LevelSet, flange_region=None
) -> tuple[float, float, int]:
    """(share of pore volume open to the outside, closed pore volume mm³, closed pore count).

    A pore sample is open when the space not occupied by the porous scaffold connects it
    (6-connectivity) to a sample outside the solid; the closed pores are the connected pieces
    of open space inside the solid that hold pore samples and reach no such sample.
    """
    m = _crop_masks(solid, porous, flange_region)
    if m is None:
        return 1.0, 0.0, 0
    _, s_all, s, p = m
    pores = s & ~p
    total = int(np.count_nonzero(pores))
    if total == 0:
        return 1.0, 0.0, 0
    labels, n = _label6(s_all & ~p, np.zeros((1, 1, 1), dtype=np.int32), False)
    connected, closed = _open_components(labels, n, s_all, p, pores)
    h3 = solid.voxel**3
    return int(connected) / total, (total - int(connected)) * h3, int(closed)


# exact Euclidean distance transform -----------------------------------------------------------
@njit(cache=True, nogil=True)
def _envelope_1d(f, lo, hi, out, v, z, buf):  # pragma: no cover - jitted
    """Felzenszwalb–Huttenlocher lower envelope on ``f[lo:hi]`` (all finite), in place."""
    n = hi - lo
    for q in range(n):
        buf[q] = f[lo + q]
    k = 0
    v[0] = 0
    z[0] = -np.inf
    z[1] = np.inf
    for q in range(1, n):
        fq = buf[q] + q * q
        p = v[k]
        s = (fq - (buf[p] + p * p)) / (2.0 * (q - p))
        while s <= z[k]:  # z[0] = -inf ends it
            k -= 1
            p = v[k]
            s = (fq - (buf[p] + p * p)) / (2.0 * (q - p))
        k += 1
        v[k] = q
        z[k] = s
        z[k + 1] = np.inf
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        p = v[k]
        out[lo + q] = (q - p) * (q - p) + buf[p]


@njit(cache=True, nogil=True)
def squared_edt(mask):  # pragma: no cover - jitted
    """Exact squared Euclidean distance transform of a 3-D mask, in lattice samples.

    Parameters
    ----------
    mask : (nx, ny, nz) bool array
        The samples to measure (True); every sample on the box's border must be False (not
        checked).

    Returns
    -------
    (nx, ny, nz) float32 array
        For each True sample, the squared distance (samples²: multiply by voxel² for mm²) to
        the nearest False sample, as ``scipy.ndimage.distance_transform_edt(mask) ** 2``
        gives; 0 on False samples.

    Notes
    -----
    Felzenszwalb–Huttenlocher, one pass per axis. Only the lines that hold True samples are
    transformed, each between its first and last True sample.
    """
    nx, ny, nz = mask.shape
    g = np.zeros(mask.shape, dtype=np.float32)
    # pass 1, along k: distance to the nearest False sample in the row
    jlo = np.full((nx, nz), ny, dtype=np.int64)
    jhi = np.full((nx, nz), -1, dtype=np.int64)
    ilo = np.full((ny, nz), nx, dtype=np.int64)
    ihi = np.full((ny, nz), -1, dtype=np.int64)
    for i in range(nx):
        for j in range(ny):
            last = -(1 << 30)
            any_true = False
            for k in range(nz):
                if mask[i, j, k]:
                    any_true = True
                    g[i, j, k] = k - last
                    jlo[i, k] = min(jlo[i, k], j)
                    jhi[i, k] = max(jhi[i, k], j)
                    ilo[j, k] = min(ilo[j, k], i)
                    ihi[j, k] = max(ihi[j, k], i)
                else:
                    last = k
            if not any_true:
                continue
            last = 1 << 30
            for k in range(nz - 1, -1, -1):
                if mask[i, j, k]:
                    d = min(float(g[i, j, k]), float(last - k))
                    g[i, j, k] = d * d
                else:
                    last = k
    m = max(nx, ny, nz) + 2
    line = np.empty(m, dtype=np.float64)
    res = np.empty(m, dtype=np.float64)
    v = np.empty(m, dtype=np.int64)
    z = np.empty(m + 1, dtype=np.float64)
    buf = np.empty(m, dtype=np.float64)
    _line_pass(g, jlo, jhi, line, res, v, z, buf)  # pass 2, along j
    _line_pass(g.transpose(1, 0, 2), ilo, ihi, line, res, v, z, buf)  # pass 3, along i
    return g


@njit(cache=True, nogil=True)
def _line_pass(g, lo, hi, line, res, v, z, buf):  # pragma: no cover - jitted
    """One exact EDT pass along axis 1 of ``g`` (a view), in place, on the lines (p, ·, k)
    whose samples lo[p, k]..hi[p, k] are inside (hi < 0: none)."""
    n0, _, n2 = g.shape
    for p in range(n0):
        for k in range(n2):
            if hi[p, k] < 0:
                continue
            a, b = lo[p, k] - 1, hi[p, k] + 2
            for q in range(a, b):
                line[q] = g[p, q, k]
            _envelope_1d(line, a, b, res, v, z, buf)
            for q in range(a + 1, b - 1):
                g[p, q, k] = res[q]


@njit(cache=True, nogil=True)
def _piece_stats(labels, n, key, sq_edt):  # pragma: no cover - jitted
    """Per label 1..n: sample count, largest squared distance, key (index 0 unused)."""
    counts = np.zeros(n + 1, dtype=np.int64)
    r2 = np.zeros(n + 1, dtype=np.float64)
    keys = np.zeros(n + 1, dtype=np.int64)
    nx, ny, nz = labels.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                lab = labels[i, j, k]
                if lab == 0:
                    continue
                counts[lab] += 1
                r2[lab] = max(r2[lab], sq_edt[i, j, k])
                keys[lab] = key[i, j, k]
    return counts, r2, keys


def pore_sizes(
    solid: LevelSet,
    porous: LevelSet,
    cell_of: Callable[[np.ndarray], np.ndarray],
    flange_region: LevelSet | None = None,
    *,
    min_volume_voxels: int = 8,
    whole_cells: bool = False,
) -> PoreStats:
    """Pores as the pore space split by ``cell_of`` (world points (n,3) → integer cell id).

    Pieces of one cell that are not connected (6-connectivity) are separate pores; pieces
    smaller than ``min_volume_voxels`` samples (slivers at the solid's boundary) are left out.
    Pores are listed cell by cell (ascending id), within a cell in raster order. The inscribed
    diameter is twice the largest Euclidean distance from a pore sample to the nearest sample
    outside the pore space (of any cell).

    ``whole_cells``: only the pores of the cells wholly inside the solid (no sample of the cell
    outside it or in the flange region), the pores a design makes; the distances are still
    taken over the whole pore space, so a cut neighbour's pore space is no wall.
    """
    z = np.zeros(0)
    m = _crop_masks(solid, porous, flange_region)
    if m is None:
        return PoreStats(z, z, z)
    offset, _, s, p = m
    pores = s & ~p
    if not pores.any():
        return PoreStats(z, z, z)
    ijk = np.argwhere(pores)
    world = (ijk + offset) * solid.voxel
    cells = np.asarray(cell_of(world), dtype=np.int64)
    _, cid = np.unique(cells, return_inverse=True)
    key = np.full(pores.shape, -1, dtype=np.int32)
    key[tuple(ijk.T)] = cid.reshape(-1)
    labels, n = _label6(pores, key, True)
    counts, r2, piece_cell = _piece_stats(labels, n, key, squared_edt(pores))
    order = np.argsort(piece_cell[1:], kind="stable")  # cell by cell, raster order within
    counts = counts[1:][order]
    h = solid.voxel
    radius = np.sqrt(r2[1:][order]) * h
    keep = counts >= min_volume_voxels
    if whole_cells:
        keep &= ~_cut_cells(s, offset, h, cell_of, np.unique(cells))[piece_cell[1:][order]]
    vol = counts[keep] * h**3
    eff = (6.0 * vol / np.pi) ** (1.0 / 3.0)
    ins = 2.0 * radius[keep]
    return PoreStats(eff, ins, vol)


def _cut_cells(inside: np.ndarray, offset, h: float, cell_of, ids: np.ndarray) -> np.ndarray:
    """Per cell of ``ids`` (the pores' cells, sorted): whether any sample of the crop box
    outside ``inside`` (outside the solid, or in the flange region) falls in it. The box is
    the solid's inside grown by a sample, so a cell reaching past it is cut too."""
    out = ~inside
    out[[0, -1]] = out[:, [0, -1]] = out[:, :, [0, -1]] = True
    cut = np.zeros(len(ids), dtype=bool)
    ijk = np.argwhere(out)
    for q in range(0, len(ijk), 1 << 20):
        c = np.asarray(cell_of((ijk[q : q + (1 << 20)] + offset) * h), dtype=np.int64)
        pos = np.searchsorted(ids, c)
        hit = pos < len(ids)
        hit[hit] = ids[pos[hit]] == c[hit]
        cut[pos[hit]] = True
    return cut


def cells_lattice(cell_size: float, frame=None) -> Callable[[np.ndarray], np.ndarray]:
    """Cell id of world points for a periodic pattern of ``cell_size`` mm in ``frame``."""
    if cell_size <= 0:
        raise ParameterError("cell_size must be positive")

    def cell_of(p: np.ndarray) -> np.ndarray:
        q = p if frame is None else np.stack(frame.to_local(p[:, 0], p[:, 1], p[:, 2]), axis=1)
        idx = np.floor(q / cell_size).astype(np.int64) + (1 << 20)
        return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]

    return cell_of


def cells_tpms(cell_size: float, tpms_value, frame=None) -> Callable[[np.ndarray], np.ndarray]:
    """Unit cell × labyrinth side (sign of the TPMS function) for sheet TPMS."""
    base = cells_lattice(cell_size, frame)

    def cell_of(p: np.ndarray) -> np.ndarray:
        side = (tpms_value(p) > 0).astype(np.int64)
        return base(p) * 2 + side

    return cell_of


def cells_voronoi(seeds: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Nearest-seed id of world points."""
    from scipy.spatial import cKDTree

    tree = cKDTree(np.asarray(seeds, dtype=np.float64))

    def cell_of(p: np.ndarray) -> np.ndarray:
        return tree.query(p, workers=-1)[1]

    return cell_of


# local thickness --------------------------------------------------------------------------
#: the 13 lattice directions, one of each ± pair: 3 axes, 6 face and 4 body diagonals
_DIRECTIONS = np.array(
    [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1),
     (0, 1, 1), (0, 1, -1), (1, 1, 1), (1, 1, -1), (1, -1, 1), (1, -1, -1)],
    dtype=np.int64,
)  # fmt: skip
#: least ridge sharpness (sum of the depth's fall-off rates on the two sides, per mm) of a medial
#: sample: 2 sin(a) cos(b) for nearest-surface directions 2a apart seen along a lattice direction
#: b off the best one (b <= 27.6 deg): walls and struts give >= 1.77, a 90-degree edge <= 1.41
_MIN_RIDGE = 1.6
#: deep samples are measured through the tangent plane of their nearest exact sample when the
#: offset to it lies within acos(0.8) = 37 deg of that sample's normal
_PLANE_COS = 0.8
#: samples kept in the box around the inside (ridge tests reach two steps, a body diagonal)
_THICKNESS_PAD = 3


@njit(cache=True, nogil=True)
def _sift_up(heap, pos, key, i):  # pragma: no cover - jitted
    """Move ``heap[i]`` up the binary min-heap (ordered by ``key[node]``)."""
    node = heap[i]
    k = key[node]
    while i > 0:
        p = (i - 1) >> 1
        if key[heap[p]] <= k:
            break
        heap[i] = heap[p]
        pos[heap[i]] = i
        i = p
    heap[i] = node
    pos[node] = i


@njit(cache=True, nogil=True)
def _pop_min(heap, pos, key, n):  # pragma: no cover - jitted
    """Remove and return the root of the heap ``heap[:n]``; the size becomes ``n - 1``."""
    top = heap[0]
    pos[top] = -2
    n -= 1
    if n == 0:
        return top
    node = heap[n]
    k = key[node]
    i = 0
    while True:
        c = 2 * i + 1
        if c >= n:
            break
        if c + 1 < n and key[heap[c + 1]] < key[heap[c]]:
            c += 1
        if k <= key[heap[c]]:
            break
        heap[i] = heap[c]
        pos[heap[i]] = i
        i = c
    heap[i] = node
    pos[node] = i
    return top


@njit(cache=True, nogil=True)
def _signed_depth(f, exact, h):  # pragma: no cover - jitted
    """Depth below the surface (mm, negative outside) of every sample of the box ``f``.

    ``-f`` where the level set is exact (``f > -exact``); deeper inside (``f <= -exact``,
    ``f < 0``), the least ``|x - y| + depth(y)`` over the exact samples ``y``, by propagating
    nearest exact samples inwards from the boundary of the deep region in order of depth
    (Dijkstra on the 26-neighbourhood), then the depth through that sample's tangent plane
    (``depth(y) + (x - y)·n(y)``, exact for a flat wall) where ``x - y`` is close to the normal.
    Inside samples must lie >= 2 samples from the border.
    """
    nx, ny, nz = f.shape
    ff = f.reshape(-1)
    n = ff.size
    depth = np.empty(n, dtype=np.float32)
    n_deep = 0
    for x in range(n):
        if ff[x] < 0 and ff[x] <= -exact:
            depth[x] = np.inf
            n_deep += 1
        else:
            depth[x] = -ff[x]
    if n_deep == 0:
        return depth.reshape(f.shape)
    syz = ny * nz
    di = np.empty(26, dtype=np.int64)
    dj = np.empty(26, dtype=np.int64)
    dk = np.empty(26, dtype=np.int64)
    step = np.empty(26, dtype=np.int64)
    t = 0
    for a in range(-1, 2):
        for b in range(-1, 2):
            for c in range(-1, 2):
                if a != 0 or b != 0 or c != 0:
                    di[t], dj[t], dk[t] = a, b, c
                    step[t] = a * syz + b * nz + c
                    t += 1
    nearest = np.full(n, -1, dtype=np.int32)  # the exact sample a depth was measured from
    pos = np.full(n, -1, dtype=np.int32)  # heap position; -1 never queued, -2 final
    n_seed = 0
    for x in range(n):  # seeds: the exact samples next to a deep one
        if depth[x] != np.inf:
            continue
        for t in range(26):
            y = x + step[t]
            if depth[y] != np.inf and nearest[y] < 0:
                nearest[y] = y
                n_seed += 1
    heap = np.empty(n_seed + n_deep, dtype=np.int32)
    m = 0
    for x in range(n):
        if nearest[x] == x:
            heap[m] = x
            m += 1
            _sift_up(heap, pos, depth, m - 1)
    while m > 0:
        x = _pop_min(heap, pos, depth, m)
        m -= 1
        y0 = nearest[x]
        base = -ff[y0]
        fi, fj, fk = y0 // syz, (y0 // nz) % ny, y0 % nz
        xi, xj, xk = x // syz, (x // nz) % ny, x % nz
        for t in range(26):
            y = x + step[t]
            if pos[y] == -2 or not (ff[y] < 0 and ff[y] <= -exact):
                continue
            a, b, c = xi + di[t] - fi, xj + dj[t] - fj, xk + dk[t] - fk
            d = h * np.sqrt(float(a * a + b * b + c * c)) + base
            if d < depth[y]:
                depth[y] = d
                nearest[y] = y0
                if pos[y] == -1:
                    heap[m] = y
                    m += 1
                    _sift_up(heap, pos, depth, m - 1)
                else:
                    _sift_up(heap, pos, depth, pos[y])
    # a wall is flat at the scale of a voxel: measure through the exact sample's tangent plane
    # (the distance to a point is longer unless the sample lies on the normal through x)
    axis_step = np.array([syz, nz, 1], dtype=np.int64)
    grad = np.zeros(3, dtype=np.float64)
    for x in range(n):
        if not (ff[x] < 0 and ff[x] <= -exact):
            continue
        y = nearest[x]
        for a in range(3):
            fp, fm = ff[y + axis_step[a]], ff[y - axis_step[a]]
            if fp > -exact and fm > -exact:
                grad[a] = 0.5 * (fp - fm)
            elif fp > -exact:
                grad[a] = fp - ff[y]
            elif fm > -exact:
                grad[a] = ff[y] - fm
            else:
                grad[a] = 0.0
        norm = np.sqrt(grad[0] ** 2 + grad[1] ** 2 + grad[2] ** 2)
        if norm == 0.0:
            continue
        a = x // syz - y // syz
        b = (x // nz) % ny - (y // nz) % ny
        c = x % nz - y % nz
        along = -(a * grad[0] + b * grad[1] + c * grad[2]) / norm  # samples, inwards
        if along >= _PLANE_COS * np.sqrt(float(a * a + b * b + c * c)):
            depth[x] = min(depth[x], -ff[y] + h * along)
    return depth.reshape(f.shape)


@njit(cache=True, nogil=True)
def _medial_thickness(f, depth, dirs, h, band, min_ridge):  # pragma: no cover - jitted
    """Thickness (mm) at the medial samples of the inside of ``f``, in raster order.

    A sample is medial when along one of ``dirs`` its depth d0 is a local maximum (d0 >= the
    higher neighbour, > the lower one) with a sharp ridge: the fall-off rates on the lower side
    (d0 - d-) and on the far side of the crest (d+ - d++) add up to >= ``min_ridge`` per mm.
    The crest depth along that line is where the two sides' straight lines meet (exact for a
    wall); a sample's value is twice the largest crest over its directions, then the largest
    among the medial samples of its 26-neighbourhood (the samples off a strut's axis see a crest
    lower than the axis'). Inside samples must lie >= 3 samples from the border.
    """
    nx, ny, nz = f.shape
    ff = f.reshape(-1)
    dd = depth.reshape(-1)
    syz = ny * nz
    ne = dirs.shape[0]
    step = np.empty(ne, dtype=np.int64)
    length = np.empty(ne, dtype=np.float64)
    for e in range(ne):
        step[e] = dirs[e, 0] * syz + dirs[e, 1] * nz + dirs[e, 2]
        length[e] = h * np.sqrt(float(dirs[e, 0] ** 2 + dirs[e, 1] ** 2 + dirs[e, 2] ** 2))
    clamp = -band * (1.0 - 1e-5)
    crest = np.zeros(ff.size, dtype=np.float32)
    n_medial = 0
    for x in range(ff.size):
        if not ff[x] < 0:
            continue
        d0 = float(dd[x])
        best = 0.0
        for e in range(ne):
            o = step[e]
            dp = float(dd[x + o])
            dm = float(dd[x - o])
            if dp >= dm:
                if not (d0 >= dp and d0 > dm):
                    continue
                dpp = float(dd[x + 2 * o])
            else:
                if not d0 >= dm:
                    continue
                dp, dm = dm, dp
                dpp = float(dd[x - 2 * o])
            fall_near = d0 - dm
            fall_far = dp - dpp if dpp > clamp else fall_near  # clamped: assume symmetry
            if fall_far <= 0.0 or fall_near + fall_far < min_ridge * length[e]:
                continue
            s = (dp + fall_far - d0) / (fall_near + fall_far)  # crest, in steps from x
            s = min(max(s, 0.0), 1.0)
            best = max(best, d0 + fall_near * s)
        if best > 0.0:
            crest[x] = 2.0 * best
            n_medial += 1
    out = np.empty(n_medial, dtype=np.float64)
    where = np.empty(n_medial, dtype=np.int64)
    m = 0
    for x in range(ff.size):
        t0 = crest[x]
        if t0 <= 0.0:
            continue
        for a in range(-1, 2):
            for b in range(-1, 2):
                for c in range(-1, 2):
                    t0 = max(t0, crest[x + a * syz + b * nz + c])
        out[m] = t0
        where[m] = x
        m += 1
    return out, where


def medial_thickness_mm(ls: LevelSet, *, positions: bool = False):
    """Thickness (mm) at each medial sample of the inside of ``ls`` (see
    :func:`local_thickness_mm`), in raster order; with ``positions``, also their world
    coordinates (n, 3), mm."""
    box = _inside_box(ls, _THICKNESS_PAD)
    if box is None:
        return (np.zeros(0), np.zeros((0, 3))) if positions else np.zeros(0)
    offset, shape = box
    f = _values_on(ls, offset, shape)
    depth = _signed_depth(f, max(ls.band - ls.voxel, 0.0), ls.voxel)
    t, where = _medial_thickness(f, depth, _DIRECTIONS, ls.voxel, ls.band, _MIN_RIDGE)
    if not positions:
        return t
    ijk = np.stack(np.unravel_index(where, shape), axis=1)
    return t, (ijk + offset) * ls.voxel


def _deeper_than(ls: LevelSet, points: np.ndarray, depth_mm: float) -> np.ndarray:
    """Mask of ``points`` inside ``ls`` farther than ``depth_mm`` from its surface (the
    distance to the nearest zero crossing, so not limited by the band)."""
    from scipy.spatial import cKDTree

    from ..kernel.volume_to_mesh import surface_points

    keep = ls.sample(points) < 0
    sites = surface_points(ls)
    if len(sites) and keep.any() and depth_mm > 0:
        d, _ = cKDTree(sites).query(points[keep], distance_upper_bound=depth_mm, workers=-1)
        keep[np.flatnonzero(keep)[d <= depth_mm]] = False
    return keep


def local_thickness_mm(
    ls: LevelSet, percentile: float = 1.0, *, within: LevelSet | None = None, depth_mm: float = 0.0
) -> tuple[float, float]:
    """(low percentile, median) of the strut/wall thickness (mm): twice the distance to the
    surface on the medial surface / axis of the inside.

    The distance is the level set's own value where that is exact (within ``band - voxel`` of
    the surface: sub-voxel accurate) and deeper, the distance through the nearest exact sample
    (its tangent plane). The medial samples are the inside samples where that depth has a crest
    along one of the 13 lattice directions that is sharp enough for the mid-surface of a wall or
    the axis of a strut: both sides fall off at >= 1.6 mm per mm together (a θ-medial axis: the
    branches that run into convex edges of 90° or more, whose depth says how near the edge is
    rather than how thick the part is, are left out). Each crest's height is found between the
    samples, where its two straight flanks meet, and each medial sample takes the largest crest
    among its medial neighbours, so a flat wall or a round strut of thickness t measures t to a
    few hundredths of a voxel at any orientation and voxel size. The low percentile is thin
    material: a thin wall, or the wedge where the solid's surface cuts a wall at a glancing
    angle.

    ``within``, ``depth_mm``: count only the medial samples more than ``depth_mm`` inside
    ``within`` (e.g. the solid scaffold, to leave out the wedges at its cut surface).
    """
    t, at = medial_thickness_mm(ls, positions=True)
    if within is not None and len(t):
        t = t[_deeper_than(within, at, float(depth_mm))]
    if len(t) == 0:
        return 0.0, 0.0
    return float(np.percentile(t, percentile)), float(np.median(t))
