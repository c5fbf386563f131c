"""Sweep a solid to infinity along a direction: the shadow S = {b + t·d : b in B, t >= 0}.

As a field, S(x) = min over t >= 0 of f(x − t·d): a running minimum along the lines parallel
to d. Outside the shadow this is the exact distance to it wherever f is exact (the distance to
a union of translates is the least of their distances), which is all the surgical-approach
module needs.

The lines are marched slice by slice along the lattice axis closest to d (a shear-warp
traversal). Each line keeps its own running minimum, so f is interpolated once per line and
slice, and the result once per output voxel. There is no interpolation of interpolated values,
so nothing diffuses along the sweep, however long it is. A line is only visited in the slices
where it passes near the solid (its per-slice rectangle of near values); elsewhere its state
cannot change. The doubling scheme this replaced needed ~11 trilinear passes over the whole
box (``benchmarks/bench_sweep.py`` runs both).

Between two slices a line travels ``s = h·|d|/|d_k|`` (h to √3·h), and f can dip below both
end samples in that gap where the line passes a bone feature. There f is convex along the line,
and the two neighbouring chords, extended, lie below it: their crossing bounds the dip from
below (never lower than the 1-Lipschitz bound). Where the line runs along a surface, f is flat
and the samples' minimum is exact.

Accuracy near the surface (``tests/kernel/test_sweep.py``): a swept ball is within 0.15 voxel
of the exact capsule distance, and almost everywhere within 0.03. A cube, whose edges and
corners are the worst case, is within −0.5/+0.25 voxel of a brute-force running minimum of
its own field. The read-out interpolates between lines, and across a swept sharp edge that
comes out a hair high. The solid itself (t = 0) is always in its sweep exactly.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import ParameterError
from .levelset import LevelSet


@njit(cache=True, nogil=True, inline="always")
def _segment_min(f2, f1, f0, c, s, far):  # pragma: no cover - jitted
    """Least value of f on the segment between samples f1 and f0 (``s`` mm apart).

    ``f2`` and ``c`` are the samples one step before and after. Where f dips between samples
    (the two outer chords fall toward the segment), f is convex there (a line passing a bone
    feature), and extended chords of a convex function lie below it: the segment's minimum is
    at least their crossing. 1-Lipschitz bounds it from below by (f1 + f0 − s)/2 as well.
    Elsewhere the minimum of the end samples stands (a line along a surface: f flat).
    """
    m = f1 if f1 < f0 else f0
    if m >= far:
        return far
    g1 = f1 - f2
    g2 = c - f0
    if g1 < 0.0 and g2 > 0.0:
        t = (f0 - g2 - f1) / (g1 - g2)
        if 0.0 < t < 1.0:
            v = f1 + g1 * t
            floor = 0.5 * (f1 + f0 - s)
            v = v if v > floor else floor
            m = v if v < m else m
    return m


@njit(cache=True, nogil=True, inline="always")
def _slice_sample(src, kb, x, y, rect, far):  # pragma: no cover - jitted
    """Bilinear sample of ``src[:, :, kb]`` at fractional (x, y); ``far`` off the grid and
    outside the slice's rectangle of near values ``rect[kb]``."""
    n0, n1, n2 = src.shape
    if kb < 0 or kb >= n2:
        return far
    if x <= rect[kb, 0] - 1 or x >= rect[kb, 1] + 1 or y <= rect[kb, 2] - 1 or y >= rect[kb, 3] + 1:
        return far
    x0 = int(np.floor(x))
    y0 = int(np.floor(y))
    fx = x - x0
    fy = y - y0
    acc = 0.0
    for di in range(2):
        ii = x0 + di
        wi = fx if di else 1.0 - fx
        for dj in range(2):
            jj = y0 + dj
            wj = fy if dj else 1.0 - fy
            if 0 <= ii < n0 and 0 <= jj < n1:
                v = src[ii, jj, kb]
            else:
                v = far
            acc += wi * wj * v
    return acc


@njit(cache=True, nogil=True, parallel=True)
def _near_rects(src, far, u0, nu, v0, nv, a, b):  # pragma: no cover - jitted
    """Per slice k of ``src`` (axis 2): [i_lo, i_hi, j_lo, j_hi] of the values below ``far``
    within the footprint of the lines (u + a·k, v + b·k), u in [u0, u0 + nu), v likewise:
    nothing outside it is ever sampled. An empty slice gets lo > hi."""
    n0, n1, n2 = src.shape
    rect = np.empty((n2, 4), dtype=np.float64)
    for k in prange(n2):
        i0 = max(int(np.floor(u0 + a * k)) - 1, 0)
        i1 = min(int(np.ceil(u0 + nu - 1 + a * k)) + 2, n0)
        j0 = max(int(np.floor(v0 + b * k)) - 1, 0)
        j1 = min(int(np.ceil(v0 + nv - 1 + b * k)) + 2, n1)
        ilo, ihi, jlo, jhi = n0, -1, n1, -1
        for i in range(i0, i1):
            for j in range(j0, j1):
                if src[i, j, k] < far:
                    ilo = min(ilo, i)
                    ihi = max(ihi, i)
                    jlo = min(jlo, j)
                    jhi = max(jhi, j)
        rect[k, 0] = ilo
        rect[k, 1] = ihi
        rect[k, 2] = jlo
        rect[k, 3] = jhi
    return rect


@njit(cache=True, nogil=True, inline="always")
def _active_lines(rect, kb, step, a, u0, nu, lo_col, hi_col):  # pragma: no cover - jitted
    """[first, last] line index along one lateral axis whose sample at slice kb − step, kb or
    kb + step falls near ``rect``'s columns ``lo_col``/``hi_col`` (axis offset a per slice);
    other lines only ever see far values there, which change nothing."""
    n2 = rect.shape[0]
    lo, hi = np.inf, -np.inf
    for kk in (kb - step, kb, kb + step):
        if 0 <= kk < n2 and rect[kk, lo_col] <= rect[kk, hi_col]:
            lo = min(lo, rect[kk, lo_col] - 2.0 - a * kk)
            hi = max(hi, rect[kk, hi_col] + 2.0 - a * kk)
    if lo > hi:
        return 0, -1
    return max(int(np.floor(lo)) - u0, 0), min(int(np.ceil(hi)) - u0, nu - 1)


@njit(cache=True, nogil=True, parallel=True)
def _march(
    src, rect, out, o0, o1, o2, a, b, step, u0, v0, nu, nv, k_first, k_last, s, far
):  # pragma: no cover - jitted
    """Running minimum of ``src`` along lines (u + a·k, v + b·k, k), read out into ``out``.

    Axis 2 of both (transposed) views is the march axis; output index (i, j, k) is source
    index (i + o0, j + o1, k + o2). Lines are the integer (u, v) at source slice 0, offset by
    (u0, v0). Slices run from ``k_first`` to ``k_last`` inclusive by ``step`` (±1, the sign of
    d along the axis).
    """
    m0, m1, m2 = out.shape
    n0, n1, n2 = src.shape
    state = np.full((nu, nv), far, dtype=np.float64)
    f2 = np.full((nu, nv), far, dtype=np.float64)  # samples at k - 2 step, k - step, k
    f1 = np.full((nu, nv), far, dtype=np.float64)
    f0 = np.empty((nu, nv), dtype=np.float64)
    for iu in prange(nu):
        for iv in range(nv):
            f0[iu, iv] = _slice_sample(
                src, k_first, iu + u0 + a * k_first, iv + v0 + b * k_first, rect, far
            )
    kb = k_first
    # every line outside [lu0, lu1] × [lv0, lv1] has never been visited: its state is far
    lu0, lu1, lv0, lv1 = nu, -1, nv, -1
    while True:
        kn = kb + step  # look one slice ahead to bound the dip before this one
        # a line whose samples at kb − step, kb and kb + step are all far keeps its state and
        # its (far) history: only the lines near this slice's bone are visited
        iu0, iu1 = _active_lines(rect, kb, step, a, u0, nu, 0, 1)
        iv0, iv1 = _active_lines(rect, kb, step, b, v0, nv, 2, 3)
        if iu0 <= iu1 and iv0 <= iv1:
            lu0, lu1 = min(lu0, iu0), max(lu1, iu1)
            lv0, lv1 = min(lv0, iv0), max(lv1, iv1)
        for iu in prange(iu0, iu1 + 1):
            u = iu + u0
            for iv in range(iv0, iv1 + 1):
                if state[iu, iv] <= -far:
                    continue  # deep inside: nothing can lower it
                c = _slice_sample(src, kn, u + a * kn, iv + v0 + b * kn, rect, far)
                e = _segment_min(f2[iu, iv], f1[iu, iv], f0[iu, iv], c, s, far)
                if e < state[iu, iv]:
                    state[iu, iv] = e
                f2[iu, iv] = f1[iu, iv]
                f1[iu, iv] = f0[iu, iv]
                f0[iu, iv] = c
        k = kb - o2
        if 0 <= k < m2:
            # the output slice's voxels sit at one fractional offset from the lines, taken from
            # the slice alone so that a sample's value does not depend on the box
            ta, tb = -a * kb, -b * kb
            fa, fb = np.floor(ta), np.floor(tb)
            fx, fy = ta - fa, tb - fb
            fx0 = int(fa) + o0 - u0
            fy0 = int(fb) + o1 - v0
            # the read-out where all four lines are far, in the same arithmetic
            acc_far = 0.0
            for di in range(2):
                wi = fx if di else 1.0 - fx
                for dj in range(2):
                    wj = fy if dj else 1.0 - fy
                    acc_far += wi * wj * far
            for i in prange(m0):
                # the j whose lines (j + fy0, j + fy0 + 1) may have been visited, if row i's do
                j0, j1 = 0, -1
                if lu0 <= i + fx0 + 1 and i + fx0 <= lu1:
                    j0, j1 = max(lv0 - fy0 - 1, 0), min(lv1 - fy0, m1 - 1)
                for j in range(m1):
                    if j < j0 or j > j1:
                        acc = acc_far
                        si, sj = i + o0, j + o1
                        if 0 <= si < n0 and 0 <= sj < n1 and 0 <= kb < n2:
                            v = src[si, sj, kb]
                            acc = v if v < acc else acc
                        out[i, j, k] = acc
                        continue
                    acc = 0.0
                    for di in range(2):
                        wi = fx if di else 1.0 - fx
                        ii = i + fx0 + di
                        for dj in range(2):
                            wj = fy if dj else 1.0 - fy
                            jj = j + fy0 + dj
                            if 0 <= ii < nu and 0 <= jj < nv:
                                acc += wi * wj * state[ii, jj]
                            else:
                                acc += wi * wj * far
                    # the t = 0 term exactly: the solid itself is always in its sweep
                    si, sj = i + o0, j + o1
                    if 0 <= si < n0 and 0 <= sj < n1 and 0 <= kb < n2:
                        v = src[si, sj, kb]
                        acc = v if v < acc else acc
                    out[i, j, k] = acc
        if kb == k_last:
            break
        kb = kn


def sweep(
    ls: LevelSet, direction, box: LevelSet | tuple[np.ndarray, tuple[int, int, int]] | None = None
) -> LevelSet:
    """The solid ``ls`` swept along ``direction`` (unit vector, world frame), on ``box``.

    Parameters
    ----------
    ls : the solid (mm, negative inside); outside its grid it is background (``+band``).
    direction : the sweep direction d; the shadow is ``{b + t d, t >= 0}``.
    box : the index box of the result: a level set's, or (offset, shape) on ``ls``'s lattice
        (default ``ls``'s own box). Only
        ``ls`` casts the shadow, so translates from beyond its grid are not seen.

    Returns
    -------
    LevelSet on ``box``'s index box with ``ls``'s band (accuracy: module docstring).
    """
    d = np.asarray(direction, dtype=np.float64).reshape(-1)
    n = np.linalg.norm(d)
    if d.shape != (3,) or not np.isfinite(n) or n == 0:
        raise ParameterError(f"sweep direction must be a non-zero 3-vector, got {direction!r}")
    d = d / n
    if box is None:
        box = ls
    if isinstance(box, LevelSet):
        if not np.isclose(box.voxel, ls.voxel):
            raise ParameterError(f"sweep box voxel {box.voxel} differs from the solid's {ls.voxel}")
        box = (box.offset, box.shape)
    box_offset = np.asarray(box[0], dtype=np.int64).reshape(3)
    box_shape = tuple(int(n) for n in box[1])
    axis = int(np.argmax(np.abs(d)))
    perm = [x for x in range(3) if x != axis] + [axis]  # march along the last view axis
    src = ls.values.transpose(perm)
    out_values = np.empty(box_shape, dtype=ls.values.dtype)
    out = out_values.transpose(perm)
    off = (box_offset - np.asarray(ls.offset))[perm]
    dk = d[axis]
    a, b = d[perm[0]] / dk, d[perm[1]] / dk  # lateral index shift per slice
    step = 1 if dk > 0 else -1
    m0, m1, m2 = out.shape
    n2 = src.shape[2]
    # slices: from the upstream end of (source ∪ output) to the output's downstream end
    k_lo, k_hi = min(0, off[2]), max(n2 - 1, off[2] + m2 - 1)
    if step > 0:
        k_first, k_last = k_lo, off[2] + m2 - 1
    else:
        k_first, k_last = k_hi, off[2]
    # lines: every one that passes an output voxel, at its source-slice-0 coordinate
    ks = np.array([off[2], off[2] + m2 - 1], dtype=np.float64)
    us = np.concatenate([off[0] - a * ks, off[0] + m0 - 1 - a * ks])
    vs = np.concatenate([off[1] - b * ks, off[1] + m1 - 1 - b * ks])
    u0, v0 = int(np.floor(us.min())) - 1, int(np.floor(vs.min())) - 1
    nu, nv = int(np.ceil(us.max())) + 2 - u0, int(np.ceil(vs.max())) + 2 - v0
    s = ls.voxel * float(np.linalg.norm([a, b, 1.0]))
    # the background as the grid stores it: float(band) may lie just above float32(band)
    # (0.9 does), and then every background sample would count as near the solid
    far = float(np.float32(ls.band))
    rect = _near_rects(src, far, u0, nu, v0, nv, a, b)
    _march(
        src, rect, out, int(off[0]), int(off[1]), int(off[2]), a, b, step,
        u0, v0, nu, nv, int(k_first), int(k_last), s, far,
    )  # fmt: skip
    return LevelSet(out_values, box_offset.copy(), ls.voxel, ls.band)
