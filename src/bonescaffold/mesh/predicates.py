"""Exact geometric predicates: orientation signs and zero-area faces of float64 meshes.

Conventions
-----------
* Points are vertex indices into a (k, 3) float64 array ``V`` of coordinates in mm.
* Orientation predicates are evaluated in float64 with a static error bound (Shewchuk's
  filter); what the filter cannot certify is re-evaluated in exact floating-point expansion
  arithmetic (Shewchuk 1997), in Numba, because near-coplanar configurations are common (flat
  cuts, marching-cubes slivers). Without a workspace (``ws`` empty) an uncertain sign is
  returned as AMBIG for the caller to decide otherwise. Both stages are exact only while no
  coordinate can under/overflow (:func:`coords_safe`).
* Rational arithmetic (``fractions.Fraction``, points as 3-tuples) decides what expansions do
  not cover; it is slow, exact for any finite float.
"""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction

import numpy as np
from numba import njit, prange

__all__ = [
    "AMBIG",
    "WS_SIZE",
    "ZERO",
    "Point",
    "coords_safe",
    "cross",
    "dot",
    "fr",
    "o2d",
    "o3d",
    "sub",
    "zero_area_faces",
]

_EPS = 2.0**-53
#: Shewchuk's static error bounds for orient3d / orient2d evaluated with one rounding per op.
_O3D_BOUND = (7.0 + 56.0 * _EPS) * _EPS
_O2D_BOUND = (3.0 + 16.0 * _EPS) * _EPS
#: sign code of a predicate the float filter cannot certify
AMBIG = 2
#: nonzero |coordinates| outside this range could under/overflow the filter: decide exactly
_SAFE_MIN, _SAFE_MAX = 1e-60, 1e60


# --------------------------------------------------------------------------------------------
# Exact predicates by floating-point expansion arithmetic (Shewchuk 1997), for the pairs the
# filter cannot decide. An expansion is a sum of non-overlapping doubles, smallest first; its
# sign is the sign of its last component. Valid without under/overflow (see _SAFE_MIN/_MAX).
# --------------------------------------------------------------------------------------------

_SPLITTER = 134217729.0  # 2**27 + 1
#: workspace (float64 slots) for one exact predicate, see _exact_o3d
WS_SIZE = 384


@njit(cache=True, nogil=True)
def _two_sum(a, b):
    x = a + b
    bv = x - a
    av = x - bv
    return x, (a - av) + (b - bv)


@njit(cache=True, nogil=True)
def _two_product(a, b):
    x = a * b
    c = _SPLITTER * a
    ahi = c - (c - a)
    alo = a - ahi
    c = _SPLITTER * b
    bhi = c - (c - b)
    blo = b - bhi
    err = x - ahi * bhi
    err -= alo * bhi
    err -= ahi * blo
    return x, alo * blo - err


@njit(cache=True, nogil=True)
def _diff2(x, y, out, at):
    """out[at:at+2] = the exact x - y as a two-component expansion (tail, head)."""
    s = x - y
    bv = x - s
    av = s + bv
    out[at] = (x - av) + (bv - y)
    out[at + 1] = s


@njit(cache=True, nogil=True)
def _grow(h, hlen, b):
    """In place: h (length hlen) += b; returns the new length (zero components dropped)."""
    q = b
    n = 0
    for i in range(hlen):
        q, t = _two_sum(q, h[i])
        if t != 0.0:
            h[n] = t
            n += 1
    if q != 0.0 or n == 0:
        h[n] = q
        n += 1
    return n


@njit(cache=True, nogil=True)
def _add_into(h, hlen, f, flen):
    for j in range(flen):
        hlen = _grow(h, hlen, f[j])
    return hlen


@njit(cache=True, nogil=True)
def _scale(e, elen, b, h):
    """h = e * b exactly; returns the length."""
    q, t = _two_product(e[0], b)
    n = 0
    if t != 0.0:
        h[n] = t
        n += 1
    for i in range(1, elen):
        p1, p0 = _two_product(e[i], b)
        s, t = _two_sum(q, p0)
        if t != 0.0:
            h[n] = t
            n += 1
        q = p1 + s  # fast two-sum: |p1| >= |s|
        t = s - (q - p1)
        if t != 0.0:
            h[n] = t
            n += 1
    if q != 0.0 or n == 0:
        h[n] = q
        n += 1
    return n


@njit(cache=True, nogil=True)
def _mul(e, elen, f, flen, out, tmp):
    """out = e * f exactly; ``tmp`` holds 2*elen slots; returns the length."""
    n = 0
    for j in range(flen):
        t = _scale(e, elen, f[j], tmp)
        n = _add_into(out, n, tmp, t) if n else _copy(tmp, t, out)
    return n


@njit(cache=True, nogil=True)
def _copy(src, n, dst):
    for i in range(n):
        dst[i] = src[i]
    return n


@njit(cache=True, nogil=True)
def _minor(x1, y1, x2, y2, out, q, tmp):
    """out (16 slots) = x1*y1 - x2*y2 for two-component expansions; q: 8, tmp: 4 slots."""
    n = _mul(x1, 2, y1, 2, out, tmp)
    m = _mul(x2, 2, y2, 2, q, tmp)
    for i in range(m):
        q[i] = -q[i]
    return _add_into(out, n, q, m)


@njit(cache=True, nogil=True)
def _exact_o3d(V, a, b, c, d, ws):
    """Exact sign of det[a-d; b-d; c-d]."""
    for k in range(3):
        _diff2(V[a, k], V[d, k], ws, 2 * k)
        _diff2(V[b, k], V[d, k], ws, 6 + 2 * k)
        _diff2(V[c, k], V[d, k], ws, 12 + 2 * k)
    exact_diffs = True
    for k in range(0, 18, 2):
        exact_diffs &= ws[k] == 0.0
    if exact_diffs:  # the common near-degenerate case: nearby points (Sterbenz)
        return _exact_o3d_doubles(ws)
    ax, ay, az = ws[0:2], ws[2:4], ws[4:6]
    bx, by, bz = ws[6:8], ws[8:10], ws[10:12]
    cx, cy, cz = ws[12:14], ws[14:16], ws[16:18]
    q, mnr, tmp, term, det = ws[18:26], ws[26:42], ws[42:74], ws[74:138], ws[138:330]
    n = 0
    for z, x1, y1, x2, y2 in ((az, bx, cy, cx, by), (bz, cx, ay, ax, cy), (cz, ax, by, bx, ay)):
        m = _minor(x1, y1, x2, y2, mnr, q, tmp)
        t = _mul(mnr, m, z, 2, term, tmp)
        n = _add_into(det, n, term, t) if n else _copy(term, t, det)
    top = det[n - 1]
    return 1 if top > 0.0 else (-1 if top < 0.0 else 0)


@njit(cache=True, nogil=True)
def _exact_o3d_doubles(ws):
    """Exact orient3d sign when the 9 differences (heads at ws[1::2][:9]) are exact doubles."""
    mnr, term, det = ws[18:22], ws[22:30], ws[30:54]
    n = 0
    # (z, x1, y1, x2, y2) slots of the heads: adz*(bdx*cdy - cdx*bdy) + ... (see o3d)
    for z, x1, y1, x2, y2 in ((5, 7, 15, 13, 9), (11, 13, 3, 1, 15), (17, 1, 9, 7, 3)):
        h1, t1 = _two_product(ws[x1], ws[y1])
        h2, t2 = _two_product(ws[x2], ws[y2])
        mnr[0] = t1
        mnr[1] = h1
        m = _grow(mnr, 2, -t2)
        m = _grow(mnr, m, -h2)
        t = _scale(mnr, m, ws[z], term)
        n = _add_into(det, n, term, t) if n else _copy(term, t, det)
    top = det[n - 1]
    return 1 if top > 0.0 else (-1 if top < 0.0 else 0)


@njit(cache=True, nogil=True)
def _exact_o2d(V, a, b, c, i, j, ws):
    """Exact sign of (a_i - c_i)(b_j - c_j) - (a_j - c_j)(b_i - c_i)."""
    _diff2(V[a, i], V[c, i], ws, 0)
    _diff2(V[b, j], V[c, j], ws, 2)
    _diff2(V[a, j], V[c, j], ws, 4)
    _diff2(V[b, i], V[c, i], ws, 6)
    out, q, tmp = ws[8:24], ws[24:32], ws[32:36]
    n = _minor(ws[0:2], ws[2:4], ws[4:6], ws[6:8], out, q, tmp)
    top = out[n - 1]
    return 1 if top > 0.0 else (-1 if top < 0.0 else 0)


# --------------------------------------------------------------------------------------------
# Filtered orientation predicates (Numba). Points are vertex indices into V (k, 3).
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, inline="always")
def o3d(V, a, b, c, d, ws):
    """Exact sign of det[a-d; b-d; c-d] (+1: d below the plane of counter-clockwise a, b, c).

    Float filter first; expansion arithmetic when it cannot tell, or AMBIG if ``ws`` is empty.

    Parameters
    ----------
    V : (k, 3) float64
        Vertex coordinates, mm (see :func:`coords_safe` for the valid range).
    a, b, c, d : int
        Vertex indices into ``V``.
    ws : (WS_SIZE,) float64
        Workspace of the exact stage; empty: no exact stage.

    Returns
    -------
    int
        +1, -1 or 0; AMBIG when the filter cannot decide and ``ws`` is empty.
    """
    adx = V[a, 0] - V[d, 0]
    ady = V[a, 1] - V[d, 1]
    adz = V[a, 2] - V[d, 2]
    bdx = V[b, 0] - V[d, 0]
    bdy = V[b, 1] - V[d, 1]
    bdz = V[b, 2] - V[d, 2]
    cdx = V[c, 0] - V[d, 0]
    cdy = V[c, 1] - V[d, 1]
    cdz = V[c, 2] - V[d, 2]
    bdxcdy = bdx * cdy
    cdxbdy = cdx * bdy
    cdxady = cdx * ady
    adxcdy = adx * cdy
    adxbdy = adx * bdy
    bdxady = bdx * ady
    det = adz * (bdxcdy - cdxbdy) + bdz * (cdxady - adxcdy) + cdz * (adxbdy - bdxady)
    perm = (
        (abs(bdxcdy) + abs(cdxbdy)) * abs(adz)
        + (abs(cdxady) + abs(adxcdy)) * abs(bdz)
        + (abs(adxbdy) + abs(bdxady)) * abs(cdz)
    )
    err = _O3D_BOUND * perm
    if det > err:
        return 1
    if -det > err:
        return -1
    if perm == 0.0:  # every monomial has an exactly-zero factor (differences are exact zeros)
        return 0
    if ws.shape[0] == 0:
        return AMBIG
    return _exact_o3d(V, a, b, c, d, ws)


@njit(cache=True, nogil=True, inline="always")
def o2d(V, a, b, c, k, ws):
    """Exact sign of the orientation of a, b, c projected along axis ``k`` (as o3d).

    Parameters
    ----------
    V : (k, 3) float64
        Vertex coordinates, mm.
    a, b, c : int
        Vertex indices into ``V``.
    k : int
        The axis projected away (0, 1, 2): the sign of
        ``(a_i - c_i)(b_j - c_j) - (a_j - c_j)(b_i - c_i)`` with ``i, j = k + 1, k + 2 (mod 3)``.
    ws : (WS_SIZE,) float64
        Workspace of the exact stage; empty: no exact stage.

    Returns
    -------
    int
        +1, -1 or 0; AMBIG when the filter cannot decide and ``ws`` is empty.
    """
    i = (k + 1) % 3
    j = (k + 2) % 3
    left = (V[a, i] - V[c, i]) * (V[b, j] - V[c, j])
    right = (V[a, j] - V[c, j]) * (V[b, i] - V[c, i])
    det = left - right
    err = _O2D_BOUND * (abs(left) + abs(right))
    if det > err:
        return 1
    if -det > err:
        return -1
    if left == 0.0 and right == 0.0:
        return 0
    if ws.shape[0] == 0:
        return AMBIG
    return _exact_o2d(V, a, b, c, i, j, ws)


def coords_safe(V: np.ndarray) -> bool:
    """All nonzero |coordinates| lie where the float filter and expansions cannot under/overflow.

    Parameters
    ----------
    V : (k, 3) float64
        Vertex coordinates, mm.

    Returns
    -------
    bool
        True when every nonzero ``|V|`` is within [1e-60, 1e60] mm: the float filter and the
        expansion arithmetic are exact there; outside, decide in rational arithmetic.
    """
    return bool(_coords_safe(np.ascontiguousarray(V, dtype=np.float64).reshape(-1)))


@njit(cache=True, nogil=True)
def _coords_safe(flat):  # pragma: no cover - jitted
    """:func:`coords_safe` in one pass that stops at the first unsafe coordinate (a NaN is
    not nonzero, as NumPy's ``a > 0`` has it)."""
    for i in range(flat.shape[0]):
        a = abs(flat[i])
        if a > 0.0 and not (a >= _SAFE_MIN and a <= _SAFE_MAX):
            return False
    return True


# --------------------------------------------------------------------------------------------
# Zero-area faces
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, parallel=True)
def _face_degeneracy(V, F, exact):
    """(m,) uint8: 0 non-degenerate, 1 exactly zero area, 2 undecided (only if not ``exact``).
    Parallel over chunks of faces, each with its own workspace."""
    m = F.shape[0]
    out = np.empty(m, dtype=np.uint8)
    nchunk = max(1, min(m, 256))
    for c in prange(nchunk):
        ws = np.empty(WS_SIZE if exact else 0)
        for f in range(c * m // nchunk, (c + 1) * m // nchunk):
            out[f] = _face_code(V, F, f, ws)
    return out


@njit(cache=True, nogil=True)
def _face_code(V, F, f, ws):
    amb = False
    for k in range(3):
        s = o2d(V, F[f, 0], F[f, 1], F[f, 2], k, ws)
        if s == 1 or s == -1:
            return 0
        if s == AMBIG:
            amb = True
    return 2 if amb else 1


def zero_area_faces(V: np.ndarray, F: np.ndarray, numba_exact: bool = True) -> np.ndarray:
    """Faces of exactly zero area (collinear or repeated vertices).

    Parameters
    ----------
    V : (k, 3) float64
        Welded vertex coordinates, mm.
    F : (m, 3) int64
        Faces.
    numba_exact : bool
        Decide what the float filter cannot in expansion arithmetic (Numba); False, or
        coordinates outside :func:`coords_safe`'s range: in rational arithmetic.

    Returns
    -------
    (m,) bool
    """
    if len(F) == 0:
        return np.zeros(0, dtype=bool)
    code = _face_degeneracy(V, F, numba_exact)
    zero = code == 1
    for f in np.flatnonzero(code == 2):
        p, q, r = (fr(V[v]) for v in F[f])
        zero[f] = cross(sub(q, p), sub(r, p)) == ZERO
    return zero


# --------------------------------------------------------------------------------------------
# Rational arithmetic on points (3-tuples of Fraction)
# --------------------------------------------------------------------------------------------


ZERO = (0, 0, 0)
Point = tuple


def fr(p: Sequence[float]) -> Point:
    """The point ``p`` (three floats, mm) with exact rational coordinates."""
    return (Fraction(float(p[0])), Fraction(float(p[1])), Fraction(float(p[2])))


def sub(a: Point, b: Point) -> Point:
    """Exact difference ``a - b`` of two rational points."""
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def dot(a: Point, b: Point):
    """Exact dot product of two rational vectors."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a: Point, b: Point) -> Point:
    """Exact cross product ``a x b`` of two rational vectors (ZERO: parallel or null)."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
