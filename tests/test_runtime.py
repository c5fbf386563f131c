"""Process settings applied on import (bonescaffold.runtime), each with its opt-out."""

import os
import subprocess
import sys

import numba
import pytest

import bonescaffold  # noqa: F401  (the import applies the threading-layer priority)
from bonescaffold import runtime


def test_openmp_comes_first_unless_the_user_chose():
    if "NUMBA_THREADING_LAYER" in os.environ or "NUMBA_THREADING_LAYER_PRIORITY" in os.environ:
        pytest.skip("the user's choice stands (checked in a child process below)")
    assert numba.config.THREADING_LAYER_PRIORITY[0] == "omp"


def test_the_environment_overrides_the_threading_layer():
    code = "import numba, bonescaffold; print(numba.config.THREADING_LAYER_PRIORITY[0])"
    env = {**os.environ, "NUMBA_THREADING_LAYER_PRIORITY": "workqueue omp tbb"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "workqueue"


def test_freed_blocks_are_kept_on_glibc_and_the_opt_out_is_honoured(monkeypatch):
    import platform

    if platform.libc_ver()[0] == "glibc":
        assert runtime._keep_freed_blocks()
    monkeypatch.setenv("BONESCAFFOLD_MALLOC", "system")
    assert not runtime._keep_freed_blocks()
