"""SHA-256 of every output bonescaffold writes on a fixed set of runs.

Run it before and after a change that must not change behaviour, and compare the two JSON
files: every byte of every output must be the same.

    .venv/bin/python benchmarks/output_digest.py --out before.json
    .venv/bin/python benchmarks/output_digest.py --out after.json --compare before.json

The runs: the phantom demo and the femur case at 0.3 mm (every stage, report and mesh), each
of the 15 architectures on the demo's first solid body at 0.4 mm (``bonescaffold porous
--json``, also with a porosity target, a pore-diameter target, an open boundary and graded
cells), ``remesh`` with and without adaptivity written as STL and 3MF, and ``check --json`` on
every mesh of ``tests/data``. The report files are hashed with their timing fields removed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARCHITECTURES = (
    "voronoi", "simple-cubic", "bcc", "fcc", "octet", "diamond", "tetrahedral", "kelvin",
    "gyroid", "schwarz-p", "schwarz-d", "neovius", "iwp", "fischer-koch-s", "lidinoid",
)  # fmt: skip
# fields that hold wall-clock time or a host's path, not the design
_VOLATILE = re.compile(
    rb'"(seconds|elapsed_s|wall_s|time_s|started|finished|duration_s)"\s*:\s*[-0-9.eE+]+,?'
    rb'|"timings_s"\s*:\s*\{[^{}]*\},?'  # the report's seconds per stage
    rb"|<h2>Timings</h2><table>.*?</table>"
    rb"|\([0-9]+\.[0-9] s\)"  # the run summary's "(12.3 s)"
)


def _bonescaffold(*args: str) -> str:
    """The command's exit status, stdout and stderr (a refusal is an output too)."""
    cmd = [sys.executable, "-m", "bonescaffold.cli", "-q", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if done.returncode not in (0, 1, 2) or "Traceback" in done.stderr:
        raise SystemExit(f"{' '.join(args)} failed ({done.returncode}): {done.stderr.strip()}")
    return _unplaced(f"exit {done.returncode}\n{done.stdout}\n{done.stderr}".encode()).decode()


#: folders that differ between two runs or checkouts, not between two designs
_PLACES: list[bytes] = [str(ROOT).encode()]


def _unplaced(data: bytes) -> bytes:
    for place in _PLACES:
        data = data.replace(place, b"PLACE")
    return data


#: the phantom recipe at 0.5 mm with graded cells: body a, body b
GRADED = {
    "voronoi+gyroid": {
        "a": {"architecture": "voronoi", "n_surface": 300, "strut_diameter": 1.0,
              "cell_grading": {"at_bone": 2.5, "far": 4.0, "distance": 8.0}},
        "b": {"architecture": "gyroid", "thickness": 1.0,
              "cell_grading": {"at_bone": 4.0, "far": 6.0, "distance": 8.0}},
    },
    "bcc+schwarz-p-open": {
        "a": {"architecture": "bcc", "strut_diameter": 1.0, "boundary": "open",
              "cell_grading": {"at_bone": 4.0, "far": 6.0, "distance": 8.0}},
        "b": {"architecture": "schwarz-p", "porosity": 0.6, "cell_size": 5.0},
    },
}  # fmt: skip


def _write_recipe(path: Path, porous: dict) -> None:
    """The phantom recipe at 0.5 mm with ``porous`` as its bodies' tables, as TOML."""
    code = (
        "import json, sys; from pathlib import Path\n"
        "from bonescaffold.workflow.demo import phantom_recipe\n"
        "from bonescaffold.workflow.recipe import Recipe, recipe_to_toml\n"
        "d = phantom_recipe(voxel=0.5).model_dump(mode='json', exclude_none=True)\n"
        "d['porous'] = json.loads(sys.argv[2])\n"
        "Path(sys.argv[1]).write_text(recipe_to_toml(Recipe.model_validate(d)))\n"
    )
    subprocess.run([sys.executable, "-c", code, str(path), json.dumps(porous)], check=True,
                   cwd=ROOT)  # fmt: skip


def _digest(path: Path) -> str:
    data = path.read_bytes()
    if path.suffix in (".json", ".html", ".toml"):
        data = _unplaced(data)
    if path.suffix in (".json", ".html"):
        data = _VOLATILE.sub(b"", data)
    return hashlib.sha256(data).hexdigest()


def _folder(folder: Path, prefix: str, out: dict[str, str]) -> None:
    for f in sorted(folder.rglob("*")):
        if f.is_file() and ".cache" not in f.parts and ".staging" not in f.name:
            out[f"{prefix}/{f.relative_to(folder)}"] = _digest(f)


def _strip_json(text: str) -> str:
    return hashlib.sha256(_VOLATILE.sub(b"", text.encode())).hexdigest()


def collect(tmp: Path, quick: bool) -> dict[str, str]:
    _PLACES.insert(0, str(tmp).encode())
    out: dict[str, str] = {}
    demo = tmp / "demo"
    _bonescaffold("demo", "--out", str(demo))
    _folder(demo, "demo", out)
    if not quick:
        femur = tmp / "femur"
        _bonescaffold("demo", "--case", "femur", "--out", str(femur))
        _folder(femur, "femur", out)
    if not quick:
        for name, porous in GRADED.items():
            recipe = tmp / f"graded_{name}.toml"
            _write_recipe(recipe, porous)
            folder = tmp / f"graded_{name}"
            out[f"graded/{name}/stdout"] = _strip_json(
                _bonescaffold("run", str(recipe), "--out", str(folder), "--no-cache")
            )
            if folder.exists():
                _folder(folder, f"graded/{name}", out)
    solid = demo / "solid_a.stl"
    runs: dict[str, list[str]] = {}
    for a in ARCHITECTURES:
        if a == "voronoi":
            size = ["--seeds-per-cm3", "300", "--strut-diameter", "1.0"]
        elif a in ARCHITECTURES[1:8]:
            size = ["--cell-size", "4", "--strut-diameter", "1.0"]
        else:
            size = ["--cell-size", "5", "--thickness", "0.9"]
        runs[a] = size
        if not quick:
            runs[f"{a}+open"] = [*size, "--boundary", "open"]
    extra = {
        "gyroid+porosity": ["--cell-size", "6", "--porosity", "0.6"],
        "bcc+porosity": ["--cell-size", "5", "--porosity", "0.7"],
        "voronoi+porosity": ["--seeds-per-cm3", "300", "--porosity", "0.6"],
        "schwarz-p+pore": ["--pore-diameter", "2.5", "--thickness", "0.9"],
        "octet+pore": ["--pore-diameter", "2.0", "--strut-diameter", "1.0"],
    }
    for name, size in {**runs, **(extra if not quick else {})}.items():
        arch = name.split("+")[0]
        target = tmp / f"porous_{name}.stl"
        text = _bonescaffold(
            "porous", str(solid), str(target), "--architecture", arch, "--voxel", "0.4",
            "--json", *size,
        )  # fmt: skip
        out[f"porous/{name}.json"] = _strip_json(text)
        if target.exists():
            out[f"porous/{name}.stl"] = _digest(target)
    bone = ROOT / "tests" / "data" / "tibia_VHF_left_muscle-growth.stl"
    for adapt in ("0", "0.5"):
        for suffix in (".stl", ".3mf"):
            target = tmp / f"remesh_{adapt}{suffix}"
            _bonescaffold("remesh", str(bone), str(target), "--voxel", "0.5", "--adaptivity", adapt)
            out[f"remesh/{adapt}{suffix}"] = _digest(target)
    for mesh in sorted((ROOT / "tests" / "data").iterdir()):
        if mesh.suffix.lower() in (".stl", ".obj", ".ply", ".3mf"):
            out[f"check/{mesh.name}"] = _strip_json(_bonescaffold("check", str(mesh), "--json"))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="JSON file of digests")
    p.add_argument("--compare", type=Path, default=None, help="an earlier JSON to compare with")
    p.add_argument("--quick", action="store_true", help="the phantom demo and one run each")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        digests = collect(Path(tmp), args.quick)
    args.out.write_text(json.dumps(digests, indent=1, sort_keys=True) + "\n")
    print(f"{len(digests)} outputs hashed into {args.out}")
    if args.compare is None:
        return 0
    before = json.loads(args.compare.read_text())
    keys = sorted(set(before) | set(digests))
    changed = [k for k in keys if before.get(k) != digests.get(k)]
    for k in changed:
        was, now = before.get(k, "(absent)"), digests.get(k, "(absent)")
        print(f"DIFFERENT {k}: {was[:12]} -> {now[:12]}")
    print(f"{len(keys) - len(changed)} of {len(keys)} outputs identical")
    return 1 if changed else 0


if __name__ == "__main__":
    raise SystemExit(main())
