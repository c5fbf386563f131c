"""The benchmark scripts name only what the package has: every ``from bonescaffold… import
name`` in ``benchmarks/`` resolves (they are not run by the tests, so a rename would
otherwise break them unnoticed)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _imports(path: Path) -> list[tuple[str, str | None]]:
    out: list[tuple[str, str | None]] = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("bonescaffold"):
            out += [(node.module, a.name) for a in node.names]
        elif isinstance(node, ast.Import):
            out += [(a.name, None) for a in node.names if a.name.startswith("bonescaffold")]
    return out


@pytest.mark.parametrize("script", sorted(BENCHMARKS.glob("*.py")), ids=lambda p: p.name)
def test_benchmark_imports_resolve(script: Path) -> None:
    for module, name in _imports(script):
        mod = importlib.import_module(module)
        if name is None or hasattr(mod, name):
            continue
        importlib.import_module(f"{module}.{name}")  # a submodule, or ImportError names it


def test_a_renamed_name_is_caught(tmp_path: Path) -> None:
    script = tmp_path / "bench_x.py"
    script.write_text("def f():\n    from bonescaffold.mesh.check import no_such_name\n")
    with pytest.raises(ImportError):
        test_benchmark_imports_resolve(script)
