"""Process settings applied on import (bonescaffold.runtime), each with its opt-out."""

import os
import subprocess
import sys

import numba
import pytest

import bonescaffold  # noqa: F401  (the import applies the threading-layer priority)


def test_openmp_comes_first_unless_the_user_chose():
    if "NUMBA_THREADING_LAYER" in os.environ or "NUMBA_THREADING_LAYER_PRIORITY" in os.environ:
        pytest.skip("the user's choice stands (checked in a child process below)")
    assert numba.config.THREADING_LAYER_PRIORITY[0] == "omp"


def test_the_environment_overrides_the_threading_layer():
    code = "import numba, bonescaffold; print(numba.config.THREADING_LAYER_PRIORITY[0])"
    env = {**os.environ, "NUMBA_THREADING_LAYER_PRIORITY": "workqueue omp tbb"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "workqueue"


_HEAP_CHILD = """
from bonescaffold import runtime
runtime.tune_allocation()
print(runtime.prefault(2**20))
"""


def _prefault_seconds(malloc: str | None) -> float:
    """What ``prefault`` of 1 MB returns in a fresh process after ``tune_allocation`` (the
    heap settings are process state), with ``BONESCAFFOLD_MALLOC`` set to ``malloc``."""
    env = {k: v for k, v in os.environ.items() if k != "BONESCAFFOLD_MALLOC"}
    if malloc is not None:
        env["BONESCAFFOLD_MALLOC"] = malloc
    out = subprocess.run(
        [sys.executable, "-c", _HEAP_CHILD], env=env, capture_output=True, text=True, check=True
    )
    return float(out.stdout)


def test_freed_blocks_are_kept_on_glibc_and_the_opt_out_is_honoured():
    import platform

    # prefault maps ahead (and takes time) only where the heap keeps freed blocks
    assert (_prefault_seconds(None) > 0.0) == (platform.libc_ver()[0] == "glibc")
    assert _prefault_seconds("system") == 0.0


_PREFAULT_CHILD = """
import resource, sys, numpy as np
from bonescaffold import runtime
runtime.tune_allocation()
n = 256 * 2**20
spent = runtime.prefault(n)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = np.empty(n // 2, np.uint8); a[::4096] = 1; b = np.empty(n // 4, np.uint8); b[::4096] = 1
f1 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
print(spent, f1 - f0)
"""


def _prefault_child(env_extra: dict) -> tuple[float, int]:
    env = {k: v for k, v in os.environ.items() if k != "BONESCAFFOLD_MALLOC"}
    out = subprocess.run(
        [sys.executable, "-c", _PREFAULT_CHILD], env={**env, **env_extra},
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    spent, faults = out.stdout.split()
    return float(spent), int(faults)


def test_prefaulted_heap_serves_later_grids_without_page_faults():
    """After prefault(256 MB), 192 MB of new grids fault in almost no pages (~49k without)."""
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("the heap is only tuned on glibc")
    spent, faults = _prefault_child({})
    assert spent > 0
    assert faults < 2000
    spent, faults = _prefault_child({"BONESCAFFOLD_MALLOC": "system"})
    assert spent == 0.0  # the opt-out: nothing is mapped ahead
    assert faults > 40_000  # (so the check above can fail)
