"""Process-level settings that make large level sets cheap to allocate.

A workflow allocates hundreds of 10–100 MB grids, and on a virtual machine the first touch of
each page can cost more than the computation (``benchmarks/bench_alloc.py``):

* **Huge-page hint.** NumPy asks the kernel for transparent huge pages on every large array
  (``madvise``). Where the kernel compacts memory synchronously for that (``defrag =
  madvise``, the default on many distributions and on our CI machines), a fresh 100 MB grid
  costs several times more in page faults than without the hint. We turn the hint off.
  ``BONESCAFFOLD_HUGEPAGES=1`` keeps NumPy's default.
* **Freed grids are kept for reuse.** glibc serves every block over 32 MB with its own
  ``mmap`` and returns it to the kernel on ``free``. The next grid of that size is then
  faulted in again, page by page, each time. We let the heap serve large blocks too
  (``M_MMAP_MAX = 0``) and keep up to 1 GiB of freed memory (``M_TRIM_THRESHOLD``), so an
  edit reuses the pages the previous one touched. The cost: the process holds on to its
  high-water mark. ``BONESCAFFOLD_MALLOC=system`` keeps glibc's defaults.
* **Pre-faulted heap for an editing session** (:func:`prefault`, called by
  :meth:`bonescaffold.workflow.run.Workflow.warm_up`). The results an edit keeps (new bodies,
  shadows, finished solids: ~240 MB for a two-body edit at 0.2 mm) are new memory until the
  result cache reaches its budget and starts recycling old results, and on a virtual machine
  a first touch of a page is slow. Touching that headroom once, up front, in one sequential
  pass (much faster per page than scattered first touches) and leaving it free in the heap
  moves that cost out of the edits.

One setting is about threads: our kernels open a parallel region per slice or per pass,
hundreds per stage. OpenMP starts a region in a fraction of TBB's time, and the line-march
sweep runs fastest with OpenMP, then TBB, then Numba's workqueue (``docs/performance.md``).
So OpenMP comes first in Numba's threading-layer priority, then TBB, then workqueue. It is
applied when bonescaffold is imported; ``NUMBA_THREADING_LAYER`` (or ``..._PRIORITY``) in
the environment wins. GNU OpenMP is thread-safe but not fork-safe: a program that forks
worker processes after running our kernels should use the ``spawn`` start method (or set
``NUMBA_THREADING_LAYER=tbb``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

import numpy as np

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
#: freed memory the heap keeps for reuse instead of returning it to the kernel
KEEP_FREED_BYTES = 2**30
#: what was applied to this process's allocator (process state: mallopt is per process)
_HEAP = {"keeps_freed": False, "trim": KEEP_FREED_BYTES}


def prefer_openmp() -> None:
    """Put OpenMP first in Numba's threading-layer priority, unless the user chose a layer."""
    if "NUMBA_THREADING_LAYER" in os.environ or "NUMBA_THREADING_LAYER_PRIORITY" in os.environ:
        return
    import numba

    if numba.config.THREADING_LAYER == "default":
        numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]


def tune_allocation() -> bool:
    """Apply the settings above to this process (idempotent); returns whether NumPy's
    huge-page hint was on before."""
    _keep_freed_blocks()
    setter = getattr(np._core.multiarray, "_set_madvise_hugepage", None)
    if setter is None or os.environ.get("BONESCAFFOLD_HUGEPAGES") == "1":
        return True
    return bool(setter(False))


def _keep_freed_blocks() -> bool:
    """glibc only: large blocks from the heap, freed memory kept. True when applied."""
    if os.environ.get("BONESCAFFOLD_MALLOC") == "system":
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        mallopt = getattr(libc, "mallopt", None)
        gnu = getattr(libc, "gnu_get_libc_version", None)
    except OSError:
        return False
    if mallopt is None or gnu is None:  # not glibc (musl, macOS): leave the allocator alone
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok = mallopt(_M_MMAP_MAX, 0) == 1
    ok = bool(ok and mallopt(_M_TRIM_THRESHOLD, max(KEEP_FREED_BYTES, _HEAP["trim"])) == 1)
    _HEAP["keeps_freed"] = ok
    _HEAP["mallopt"] = mallopt if ok else None
    return ok


def prefault(nbytes: int) -> float:
    """Map ``nbytes`` of heap now and leave them free for the grids to come; returns the
    seconds it took (0.0, doing nothing, where the heap does not keep freed blocks: another
    allocator, ``BONESCAFFOLD_MALLOC=system``, or :func:`tune_allocation` not applied).

    The block is allocated from the heap, one byte of every page written, and freed: the heap
    keeps it (its trim threshold is raised above ``nbytes``), so later allocations up to that
    size land on pages already mapped instead of faulting them in one by one.
    """
    import mmap
    import time

    n = int(nbytes)
    if n <= 0 or not _HEAP["keeps_freed"]:
        return 0.0
    t0 = time.perf_counter()
    trim = max(KEEP_FREED_BYTES, n + 2**28)
    if trim > _HEAP["trim"]:
        _HEAP["trim"] = trim
        _HEAP["mallopt"](_M_TRIM_THRESHOLD, min(trim, 2**31 - 1))
    block = np.empty(n, dtype=np.uint8)
    block[:: mmap.PAGESIZE] = 0
    del block
    return time.perf_counter() - t0
