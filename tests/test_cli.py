"""The ``bonescaffold`` console script: its start-up imports and its exit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from bonescaffold.cli import build_parser
from bonescaffold.mesh.core import Mesh
from bonescaffold.mesh.io import write_stl
from bonescaffold.workflow.study import DEFAULT_RETRIES

SCRIPT = Path(sys.executable).with_name("bonescaffold")


def test_building_the_parser_imports_no_workflow_porous_or_scipy():
    """Every command pays for what the parser imports: the workflow, the porous builders and
    SciPy's modules are left to the commands that use them (Numba imports SciPy's package
    itself)."""
    code = (
        "import sys; from bonescaffold.cli import build_parser; build_parser(); "
        "print(' '.join(m for m in sys.modules if m.startswith(('bonescaffold.workflow', "
        "'bonescaffold.porous.api', 'bonescaffold.porous.builders', 'scipy.ndimage', "
        "'scipy.spatial', 'scipy.linalg', 'dask'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_the_study_retries_default_is_the_studys():
    help_text = build_parser()._subparsers._group_actions[0].choices["study"].format_help()
    assert f"default {DEFAULT_RETRIES})" in " ".join(help_text.split())


def _open_box(path: Path) -> None:
    """A unit cube with one face missing: read fine, not printable."""
    v = np.array([[x, y, z] for x in (0, 10) for y in (0, 10) for z in (0, 10)], dtype=float)
    f = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7]]
    )  # fmt: skip
    write_stl(Mesh(v, f), path)


def test_the_script_exits_with_mains_status_and_its_output_complete(tmp_path):
    """The quick exit keeps the exit status and every line printed (through a pipe, where
    output is block-buffered)."""
    bad = tmp_path / "open.stl"
    _open_box(bad)
    r = subprocess.run([str(SCRIPT), "check", str(bad)], capture_output=True, text=True)
    assert r.returncode == 1
    assert "printable" in r.stdout and r.stdout.endswith("\n")
    r = subprocess.run(
        [str(SCRIPT), "check", str(tmp_path / "missing.stl")], capture_output=True, text=True
    )
    assert r.returncode == 2 and "file not found" in r.stderr
    r = subprocess.run([str(SCRIPT), "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("bonescaffold ")
