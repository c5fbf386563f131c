"""Union-find over integer labels (components of samples, runs, cells, faces), in Numba.

The root of a set is its smallest member: unions keep the smaller root, so labellings built on
it do not depend on the order of the unions' arguments or on the number of threads.
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, nogil=True, inline="always")
def find(parent, x):  # pragma: no cover - jitted
    """Root of ``x`` (path halving: every other node on the way points to its grandparent)."""
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit(cache=True, nogil=True, inline="always")
def union(parent, a, b):  # pragma: no cover - jitted
    """Join the sets of ``a`` and ``b``; the smaller root becomes the root of both."""
    ra = find(parent, a)
    rb = find(parent, b)
    if ra < rb:
        parent[rb] = ra
    elif rb < ra:
        parent[ra] = rb
