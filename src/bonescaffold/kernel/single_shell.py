"""One solid, one shell: keep a level set's largest inside component and fill its voids.

A level set whose inside samples form one 6-connected component, and whose outside samples
form one 6-connected component reaching the grid's border, meshes into exactly one shell:

* the mesher (:mod:`.volume_to_mesh`) never separates two face-adjacent samples of one side
  (their lattice edge has no crossing), so each side's region has at most as many components
  as that side's 6-connected sample sets; it may join diagonal samples, never split them;
* the boundary between one connected solid and its one connected complement is connected.

:func:`single_shell` makes that so: it sets every inside sample outside the largest component
to the background (+band: an island dropped), then every outside sample not connected to the
border to −band (a closed void filled). Inside is ``value < 0``, as everywhere.

Method: components of *runs*. Each grid row (i, j) is cut into runs of consecutive samples of
one side along k; two runs of adjacent rows (i−1, j) or (i, j−1) overlapping in k are
6-connected. Runs are found in parallel over rows, then joined by a union-find over runs (a
few hundred thousand for a body at 0.2 mm, against millions of samples), so the pass costs
about one read of the grid. Roots are the smallest run index of their component, components
of equal size are ranked by that root: the result does not depend on the number of threads.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from ..union_find import find, union
from .levelset import LevelSet


class ShellFix(NamedTuple):
    """What :func:`single_shell` changed, to put it back (``values[index] = former``)."""

    index: np.ndarray  # (k, 3) local (i, j, k) indices of the changed samples, C order
    former: np.ndarray  # (k,) their values before
    islands: int  # inside components dropped
    island_samples: int
    voids: int  # closed outside components filled
    void_samples: int


@njit(cache=True, nogil=True, parallel=True)
def _run_counts(values, inside):  # pragma: no cover - jitted
    """Runs of samples with ``(value < 0) == inside`` per row (i, j), row-major."""
    nx, ny, nz = values.shape
    counts = np.zeros(nx * ny, dtype=np.int64)
    for i in prange(nx):
        for j in range(ny):
            c = 0
            prev = False
            for k in range(nz):
                cur = (values[i, j, k] < 0) == inside
                if cur and not prev:
                    c += 1
                prev = cur
            counts[i * ny + j] = c
    return counts


@njit(cache=True, nogil=True, parallel=True)
def _runs(values, inside, ptr, starts, ends):  # pragma: no cover - jitted
    """Fill [start, end) of every run, rows in order (``ptr``: first run of each row)."""
    nx, ny, nz = values.shape
    for i in prange(nx):
        for j in range(ny):
            q = ptr[i * ny + j]
            prev = False
            for k in range(nz):
                cur = (values[i, j, k] < 0) == inside
                if cur and not prev:
                    starts[q] = k
                if prev and not cur:
                    ends[q] = k
                    q += 1
                prev = cur
            if prev:
                ends[q] = nz


@njit(cache=True, nogil=True)
def _join_rows(parent, ptr, starts, ends, a, b):  # pragma: no cover - jitted
    """Union the overlapping runs of rows ``a`` and ``b`` (two sorted run lists)."""
    p, pe = ptr[a], ptr[a + 1]
    q, qe = ptr[b], ptr[b + 1]
    while p < pe and q < qe:
        if starts[p] < ends[q] and starts[q] < ends[p]:
            union(parent, p, q)
        if ends[p] <= ends[q]:
            p += 1
        else:
            q += 1


@njit(cache=True, nogil=True)
def _label(ptr, starts, ends, nx, ny):  # pragma: no cover - jitted
    """Root (smallest run index of its component) of every run."""
    n = starts.shape[0]
    parent = np.arange(n)
    for i in range(nx):
        for j in range(ny):
            r = i * ny + j
            if j > 0:
                _join_rows(parent, ptr, starts, ends, r, r - 1)
            if i > 0:
                _join_rows(parent, ptr, starts, ends, r, r - ny)
    for x in range(n):
        parent[x] = find(parent, x)
    return parent


@njit(cache=True, nogil=True)
def _row_of_runs(ptr, n):  # pragma: no cover - jitted
    row = np.empty(n, dtype=np.int64)
    for r in range(ptr.shape[0] - 1):
        for q in range(ptr[r], ptr[r + 1]):
            row[q] = r
    return row


@njit(cache=True, nogil=True)
def _flip(values, row, starts, ends, flip, ny, value, idx, former, at):  # pragma: no cover
    """Set the samples of the runs with ``flip[run]`` to ``value``, recording them from ``at``."""
    q = at
    for r in range(starts.shape[0]):
        if not flip[r]:
            continue
        i, j = row[r] // ny, row[r] % ny
        for k in range(starts[r], ends[r]):
            idx[q, 0], idx[q, 1], idx[q, 2] = i, j, k
            former[q] = values[i, j, k]
            values[i, j, k] = value
            q += 1
    return q


def _components(values: np.ndarray, inside: bool):
    """(row of each run, starts, ends, root of each run) of the side's 6-connected sets."""
    nx, ny, _ = values.shape
    counts = _run_counts(values, inside)
    ptr = np.zeros(nx * ny + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    n = int(ptr[-1])
    starts = np.empty(n, dtype=np.int64)
    ends = np.empty(n, dtype=np.int64)
    _runs(values, inside, ptr, starts, ends)
    roots = _label(ptr, starts, ends, nx, ny)
    return _row_of_runs(ptr, n), starts, ends, roots


def single_shell(ls: LevelSet) -> ShellFix:
    """Make ``ls`` (in place) one inside component without closed voids (module docstring).

    Parameters
    ----------
    ls : LevelSet
        Signed distances in mm, negative inside. Its values are modified in place: dropped
        islands become ``+band``, filled voids ``-band``.

    Returns
    -------
    ShellFix
        The changed samples (local indices into ``ls.values``) with their former values, and
        how many islands and voids there were. Nothing changes for an empty level set.
    """
    values = ls.values
    if values.size == 0:
        return _no_fix()
    nx, ny, nz = values.shape
    band = np.float32(ls.band)
    row, starts, ends, roots = _components(values, True)
    if len(starts) == 0:
        return _no_fix()
    size = np.bincount(roots, weights=(ends - starts).astype(np.float64), minlength=len(roots))
    keep = int(np.argmax(size))  # the first of the largest: the smallest root
    drop = roots != keep
    n_islands = int(np.unique(roots[drop]).size)
    n_drop = int((ends - starts)[drop].sum())
    # voids: outside runs whose component never reaches the grid's border (after the drop)
    idx_parts, former_parts = [], []
    if n_drop:
        idx = np.empty((n_drop, 3), dtype=np.int64)
        former = np.empty(n_drop, dtype=np.float32)
        _flip(values, row, starts, ends, drop, ny, band, idx, former, 0)
        idx_parts.append(idx)
        former_parts.append(former)
    orow, ostarts, oends, oroots = _components(values, False)
    i, j = orow // ny, orow % ny
    border = (i == 0) | (i == nx - 1) | (j == 0) | (j == ny - 1) | (ostarts == 0) | (oends == nz)
    open_root = np.zeros(len(oroots), dtype=np.bool_)
    open_root[oroots[border]] = True
    closed = ~open_root[oroots]
    n_fill = int((oends - ostarts)[closed].sum())
    n_voids = int(np.unique(oroots[closed]).size) if n_fill else 0
    if n_fill:
        idx = np.empty((n_fill, 3), dtype=np.int64)
        former = np.empty(n_fill, dtype=np.float32)
        _flip(values, orow, ostarts, oends, closed, ny, -band, idx, former, 0)
        idx_parts.append(idx)
        former_parts.append(former)
    if not idx_parts:
        return _no_fix()
    return ShellFix(
        np.concatenate(idx_parts), np.concatenate(former_parts), n_islands, n_drop, n_voids, n_fill
    )


def _no_fix() -> ShellFix:
    return ShellFix(np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.float32), 0, 0, 0, 0)


def component_count(ls: LevelSet, inside: bool = True) -> int:
    """Number of 6-connected components of the inside (or outside) samples."""
    if ls.values.size == 0:
        return 0
    _, starts, _, roots = _components(ls.values, inside)
    return int(np.unique(roots).size) if len(starts) else 0
