"""Process-level settings that make large level sets cheap to allocate.

NumPy asks the kernel for transparent huge pages on every large array (``madvise``). Where the
kernel compacts memory synchronously to satisfy that (``defrag = madvise``, the default on many
distributions and on our CI machines), each fresh 100 MB grid costs ~0.2 s of page faults
instead of ~0.04 s (benchmarks/bench_alloc.py), and a workflow allocates hundreds of them.
The app and the benchmarks therefore turn the hint off; set ``BONESCAFFOLD_HUGEPAGES=1`` to
keep NumPy's default.
"""

from __future__ import annotations

import os

import numpy as np


def tune_allocation() -> bool:
    """Turn NumPy's huge-page hint off for this process (unless asked not to); returns the
    setting that was in effect before."""
    setter = getattr(np._core.multiarray, "_set_madvise_hugepage", None)
    if setter is None or os.environ.get("BONESCAFFOLD_HUGEPAGES") == "1":
        return True
    return bool(setter(False))
