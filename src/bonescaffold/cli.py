"""The ``bonescaffold`` command line.

Every command validates its input up front; any problem is one line on stderr naming the file
and what is wrong, with exit status 2 (1 for ``check`` of a mesh that is not printable).
Outputs are written atomically and never over an input.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import json
import os
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NoReturn

from . import __version__
from .app.display import DISPLAY_TRIANGLES
from .errors import BonescaffoldError, ParameterError
from .runtime import tune_allocation

EXIT_ERROR = 2
EXIT_NOT_PRINTABLE = 1


class Progress:
    """Prints each long step and its duration to stderr (quiet=True silences it)."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self.timings: dict[str, float] = {}

    @contextlib.contextmanager
    def step(self, name: str) -> Iterator[None]:
        if not self.quiet:
            print(f"  {name} ...", end="", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        yield
        dt = time.perf_counter() - t0
        self.timings[name] = dt
        if not self.quiet:
            print(f" {dt:.2f} s", file=sys.stderr, flush=True)


class StageProgress:
    """``run_recipe``'s progress hooks: one line per stage on stderr, with its duration."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self.open: str | None = None  # the stage whose line is open

    def start(self, name: str) -> None:
        if not self.quiet:
            print(f"  {name} ...", end="", file=sys.stderr, flush=True)
            self.open = name

    def done(self, name: str, dt: float) -> None:
        if not self.quiet:
            print(f" {dt:.2f} s", file=sys.stderr, flush=True)
            self.open = None

    def stopped(self) -> None:
        """End the open line, so that an error is a line of its own."""
        if self.open is not None:
            print(" stopped", file=sys.stderr, flush=True)
            self.open = None

    @contextlib.contextmanager
    def run(self) -> Iterator[dict]:
        """The hooks to pass to ``run_recipe``; the open line is ended if it raises."""
        try:
            yield {"on_start": self.start, "on_done": self.done}
        except BaseException:
            self.stopped()
            raise


def _table(rows: list[tuple], header: tuple) -> str:
    cols = list(zip(header, *rows, strict=True))
    widths = [max(len(str(c)) for c in col) for col in cols]
    line = "  ".join(f"{h:<{w}}" for h, w in zip(header, widths, strict=True))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(f"{str(c):<{w}}" for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(out)


def print_summary(report: dict, out: Path, seconds: float) -> None:
    """The run's table: a row per body, the insertion order, the warnings, where to look."""
    rows = []
    for name, b in report["bodies"].items():
        pd = b.get("pore_diameter_mm") or {}
        rows.append(
            (
                name,
                b.get("architecture", "solid"),
                f"{b['solid_volume_mm3']:.0f}",
                f"{100 * b['porosity']:.1f}" if b.get("porosity") is not None else "-",
                f"{pd['mean']:.2f}" if pd.get("n") else "-",
                f"{b['triangles']:,}",
                "yes" if b["printability"]["printable"] else "NO",
                f"{b['insertion_max_overlap_mm3']:.3f}",
            )
        )
    head = ("body", "architecture", "solid mm3", "porosity %", "pore mm", "triangles",
            "printable", "max overlap mm3")  # fmt: skip
    print(_table(rows, head))
    print(f"insertion order: {' then '.join(report['order'])}")
    for w in report.get("warnings", []):
        print(f"warning: {w}")
    print(f"outputs in {out}/ ({seconds:.1f} s); open {out}/report.html")


def _run_and_summarise(run, args: argparse.Namespace, *a, **kw) -> int:
    """Run ``run(*a, **kw, on_start=..., on_done=...)`` with progress lines, print its summary."""
    with StageProgress(args.quiet).run() as hooks:
        res = run(*a, **kw, **hooks)
    print_summary(res.report, res.out, res.seconds)
    return 0


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
    return v


def _display_budget(text: str) -> int:
    try:
        v = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a whole number of triangles: {text!r}") from exc
    if v < 0 or 0 < v < 1000:
        raise argparse.ArgumentTypeError(f"give 0 (full detail) or at least 1000, not {v}")
    return v


def _report_lines(report: dict) -> list[str]:
    e = report["edge_length_mm"]
    rows = [
        ("printable", "yes" if report["printable"] else "NO"),
        ("triangles", f"{report['triangles']:,}"),
        (
            "shells",
            report["shells"]
            if report.get("max_shells") is None
            else f"{report['shells']} (at most {report['max_shells']})",
        ),
        ("closed", report["closed"]),
        ("oriented", report["oriented"]),
        ("non-manifold edges", report["non_manifold_edges"]),
        ("non-manifold vertices", report["non_manifold_vertices"]),
        ("degenerate faces", report["degenerate_faces"]),
        ("duplicate faces", report["duplicate_faces"]),
        ("self-intersecting faces", report["self_intersecting_faces"]),
        ("volume (mm^3)", f"{report['volume_mm3']:.3f}"),
        ("edge length min/mean/max (mm)", f"{e['min']:.4g} / {e['mean']:.4g} / {e['max']:.4g}"),
    ]
    return [f"  {k:<30} {v}" for k, v in rows]


# commands ----------------------------------------------------------------------------------
def cmd_phantom(args: argparse.Namespace) -> int:
    from .cases.phantom import malunited_femur
    from .mesh.io import write_mesh

    prog = Progress(args.quiet)
    with prog.step("phantom level set + mesh"):
        case = malunited_femur(seed=args.seed)
        mesh = case.mesh(voxel=args.voxel)
    with prog.step(f"write {args.out}"):
        write_mesh(mesh, args.out)
    print(f"wrote {args.out}: {mesh.n_faces:,} triangles (seed {args.seed})")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from .mesh.check import check_mesh
    from .mesh.io import read_mesh

    mesh = read_mesh(args.mesh, units=args.units)
    if args.max_shells is not None and args.max_shells < 1:
        raise ParameterError(f"--max-shells must be at least 1, got {args.max_shells}")
    report = check_mesh(mesh, max_shells=args.max_shells).to_dict()
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
    else:
        print(f"{args.mesh}:")
        print("\n".join(_report_lines(report)))
    return 0 if report["printable"] else EXIT_NOT_PRINTABLE


def cmd_remesh(args: argparse.Namespace) -> int:
    from .kernel.levelset import validate_voxel
    from .kernel.mesh_to_volume import mesh_to_levelset
    from .kernel.volume_to_mesh import levelset_to_mesh
    from .mesh.check import check_mesh
    from .mesh.io import MIN_EDGE_MM, as_stored, read_mesh, write_mesh

    if not 0.0 <= args.adaptivity <= 1.0:
        raise ParameterError(f"--adaptivity must be in [0, 1], got {args.adaptivity}")
    try:
        validate_voxel(args.voxel)
    except ParameterError as exc:
        raise ParameterError(str(exc), args.input) from exc
    prog = Progress(args.quiet)
    with prog.step(f"read {args.input}"):
        mesh = read_mesh(args.input, units=args.units)
    with prog.step(f"mesh -> level set (voxel {args.voxel} mm)"):
        ls = mesh_to_levelset(mesh, args.voxel, path=args.input)
    with prog.step(f"level set -> mesh (adaptivity {args.adaptivity})"):
        out = as_stored(levelset_to_mesh(ls, adaptivity=args.adaptivity))
    del ls  # the grid's memory serves the check
    with prog.step("printability check"):
        report = check_mesh(out, min_edge_tol=MIN_EDGE_MM)
    if not report.printable:  # never write a mesh we cannot vouch for
        raise BonescaffoldError(f"internal error: remeshed result is not printable: {report}")
    with prog.step(f"write {args.output}"):
        write_mesh(out, args.output, protect=(args.input,))
    print(f"wrote {args.output}: {out.n_faces:,} triangles, printable")
    return 0


def cmd_porous(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .kernel.levelset import validate_voxel
    from .kernel.mesh_to_volume import mesh_to_levelset
    from .kernel.volume_to_mesh import levelset_to_mesh
    from .mesh.check import check_mesh
    from .mesh.io import MIN_EDGE_MM, as_stored, read_mesh, write_mesh
    from .porous.api import PorousParams, make_porous

    try:
        params = PorousParams(
            architecture=args.architecture,
            cell_size=args.cell_size,
            strut_diameter=args.strut_diameter,
            thickness=args.thickness,
            porosity=args.porosity,
            n_surface=args.n_surface,
            seed=args.seed,
            # only the keys given: n_random's default must not count as a way of giving it
            **{
                k: v
                for k, v in (
                    ("n_random", args.n_random),
                    ("pore_diameter", args.pore_diameter),
                    ("pore_diameter_definition", args.pore_diameter_definition),
                    ("seeds_per_cm3", args.seeds_per_cm3),
                    ("seed_spacing_mm", args.seed_spacing),
                    ("min_feature_mm", args.min_feature),
                    ("boundary", args.boundary),
                )
                if v is not None
            },
        )
    except ValidationError as exc:
        e = exc.errors()[0]
        raise ParameterError(
            f"--{'-'.join(map(str, e['loc'])) or 'architecture'}: {e['msg']}"
        ) from exc
    try:
        voxel = validate_voxel(args.voxel)
    except ParameterError as exc:
        raise ParameterError(str(exc), args.solid) from exc
    prog = Progress(args.quiet)
    with prog.step(f"read {args.solid}"):
        mesh = read_mesh(args.solid, units=args.units)
        flange_mesh = read_mesh(args.flanges, units=args.units) if args.flanges else None
    with prog.step(f"solid -> level set (voxel {voxel} mm)"):
        solid = mesh_to_levelset(mesh, voxel, path=args.solid)
        region = mesh_to_levelset(flange_mesh, voxel, path=args.flanges) if flange_mesh else None
    with prog.step(f"{args.architecture} porous conversion"):
        res = make_porous(solid, params, region)
    with prog.step("level set -> mesh"):
        out = as_stored(levelset_to_mesh(res.levelset, adaptivity=args.adaptivity))
    with prog.step("printability check"):
        report = check_mesh(out, min_edge_tol=MIN_EDGE_MM, max_shells=1)
    if not report.printable:
        raise BonescaffoldError("internal error: the porous mesh is not printable")
    with prog.step(f"write {args.output}"):
        write_mesh(out, args.output, protect=tuple(p for p in (args.solid, args.flanges) if p))
    doc = {
        "architecture": args.architecture,
        "porosity": res.porosity,
        params.size_name: res.size_mm,
        "dropped_fragments": res.dropped_fragments,
        "printability": report.to_dict(),
    }
    if res.solved:
        doc["solved"] = res.solved
    if params.pore_diameter is not None:
        doc["achieved"] = res.achieved
    if args.json:
        print(json.dumps(doc, indent=2, sort_keys=True))
    else:
        print(
            f"wrote {args.output}: {args.architecture}, porosity {res.porosity:.1%}, "
            f"{params.size_name.replace('_', ' ')} {res.size_mm:.3g} mm, "
            + "".join(
                f"{k.replace('_', ' ')} {v:.4g}, "
                for k, v in res.solved.items()
                if k != params.size_name
            )  # fmt: skip
            + (
                f"mean pore diameter {res.achieved['pore_diameter_mm']:.3g} mm, "
                if "pore_diameter_mm" in res.achieved
                else ""
            )
            + f"{out.n_faces:,} triangles, printable"
        )
    return 0


def cmd_recipe_init(args: argparse.Namespace) -> int:
    from .atomic import write_text_atomic
    from .workflow.demo import example_recipe_text

    if args.recipe.exists() and not args.force:
        raise BonescaffoldError("already exists (pass --force to overwrite)", args.recipe)
    write_text_atomic(args.recipe, example_recipe_text(two_bodies=not args.one_body))
    print(
        f"wrote {args.recipe}: the phantom example; edit it, then `bonescaffold run {args.recipe}`"
    )
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from .workflow.recipe import load_recipe, with_voxel
    from .workflow.run import run_recipe

    recipe = load_recipe(args.recipe)
    if args.voxel is not None:  # validated as if the recipe said it
        recipe = with_voxel(recipe, args.voxel, args.recipe)
    return _run_and_summarise(run_recipe, args, recipe, args.out, cache=not args.no_cache)


def cmd_warmup(args: argparse.Namespace) -> int:
    from .warmup import warm_up

    if args.jobs < 1:
        raise ParameterError(f"--jobs must be at least 1, got {args.jobs}")
    report = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr))
    seconds = warm_up(args.jobs, report)
    if not args.quiet:
        print(f"kernels compiled and cached in {seconds['total']:.0f} s", file=sys.stderr)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .workflow.demo import run_demo, run_femur_demo

    run = run_femur_demo if args.case == "femur" else run_demo
    return _run_and_summarise(run, args, Path(args.out), voxel=args.voxel)


def cmd_app(args: argparse.Namespace) -> int:
    import signal
    import webbrowser

    from .app.server import StudioApp
    from .app.studio import Studio

    workdir = args.workdir
    name = None
    if args.input is not None:
        src = args.input.resolve()
        if not src.exists():
            raise BonescaffoldError("no such file or folder", args.input)
        workdir = workdir or src.parent
        try:
            name = src.relative_to(Path(workdir).resolve()).as_posix()
        except ValueError:
            raise BonescaffoldError(
                f"not inside the working folder {Path(workdir).resolve()}: give --workdir a "
                "folder that holds it",
                args.input,
            ) from None
    workdir = Path(workdir or Path.cwd()).resolve()
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(
            f"bonescaffold: warning: --host {args.host} serves the studio (and the files of "
            f"{workdir}) to every machine that can reach this one; it has no login",
            file=sys.stderr,
        )
    studio = Studio.open(
        workdir,
        name,
        label=args.label,
        threshold=args.threshold,
        draft_voxel=args.draft_voxel,
        display_triangles=args.display_triangles,
    )
    app = StudioApp(studio, host=args.host, port=args.port)

    def stop(signum, frame):  # SIGTERM ends the app as Ctrl-C does
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    print(f"bonescaffold studio: {app.url}  (working folder {workdir}; Ctrl-C stops)", flush=True)
    if args.open:
        webbrowser.open(app.url)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("bonescaffold studio: stopped", file=sys.stderr, flush=True)
    finally:
        app.stop()
    return 0


# parser ------------------------------------------------------------------------------------
def cmd_study_init(args: argparse.Namespace) -> int:
    """``bonescaffold study init STUDY.toml``: write the commented example."""
    from .atomic import write_text_atomic
    from .workflow.study import example_study_text

    path = Path(args.path)
    if path.exists() and not args.force:
        raise BonescaffoldError("already exists (pass --force to overwrite)", path)
    write_text_atomic(path, example_study_text())
    print(f"wrote {path}: the phantom × 4 configurations; `bonescaffold study {path} --out DIR`")
    return 0


@contextlib.contextmanager
def _design_bar(quiet: bool):
    """A progress bar over a study's designs on stderr (none when quiet)."""
    from tqdm import tqdm

    bar = None

    def update(done: int, total: int, counts: dict[str, int]) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, desc="designs", unit="design", disable=quiet,
                       file=sys.stderr, dynamic_ncols=True)  # fmt: skip
        bar.set_postfix(counts, refresh=False)
        bar.n = done
        bar.refresh()

    try:
        yield update
    finally:
        if bar is not None:
            bar.close()


def cmd_study(args: argparse.Namespace) -> int:
    """``bonescaffold study STUDY.toml --out DIR``: run the study, print its summary."""
    if args.target == "init":
        if args.path is None:
            raise ParameterError("bonescaffold study init STUDY.toml: name the file to write")
        return cmd_study_init(args)
    if args.path is not None:
        raise ParameterError(f"unexpected argument {args.path!r} (study STUDY.toml --out DIR)")
    if args.out is None:
        raise ParameterError("bonescaffold study STUDY.toml: --out DIR is required")
    if args.retries is not None and args.retries < 0:
        raise ParameterError(f"--retries must be at least 0, got {args.retries}")
    from .workflow.study import DEFAULT_RETRIES, load_study, run_study

    study = load_study(args.target, voxel=args.voxel)
    with _design_bar(getattr(args, "quiet", False)) as on_progress:
        res = run_study(
            study, args.out, scheduler=args.scheduler, workers=args.workers,
            cache=not args.no_cache, cache_dir=args.cache_dir,
            retries=DEFAULT_RETRIES if args.retries is None else args.retries,
            on_progress=on_progress,
        )  # fmt: skip
    out = Path(args.out)
    print(
        f"{len(res.rows)} designs: {res.count('ok')} ok, {res.count('refused')} refused, "
        f"{res.count('error')} errors ({len(res.computed)} run now, {len(res.reused)} already "
        f"done; {res.seconds:.1f} s)"
    )
    for r in res.rows:
        if r["outcome"] != "ok":
            print(f"  {r['case']}/{r['design']} {r['outcome']}: {r['reason']}")
    print(f"results in {out}/results.csv, {out}/results.parquet; open {out}/study.html")
    return 0


def add_study_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``study`` (and ``study init``) to the ``bonescaffold`` command's subparsers."""
    s = subparsers.add_parser(
        "study",
        help="run a design study (cases × configurations) on Dask; `study init` writes one",
        description="`bonescaffold study init STUDY.toml` writes a commented example; "
        "`bonescaffold study STUDY.toml --out DIR` runs every design not done yet.",
    )
    s.add_argument("target", metavar="STUDY.toml | init", help="the study file, or `init`")
    s.add_argument("path", nargs="?", default=None, help="with init: the study file to write")
    s.add_argument(
        "--out", type=Path, default=None, metavar="DIR", help="the study's output folder"
    )
    s.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="local cluster workers (default: one per core)",
    )
    s.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="a running Dask scheduler's address (tcp://host:8786) instead",
    )
    s.add_argument(
        "--voxel",
        type=float,
        default=None,
        metavar="V",
        help="every design at this voxel (mm), after the configurations",
    )
    s.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="the stage cache the tasks share (default: DIR/.cache)",
    )
    s.add_argument("--no-cache", action="store_true", help="no stage cache")
    s.add_argument(
        "--retries",
        type=int,
        default=None,
        metavar="N",
        help="Dask retries of a task that crashed (not of a refusal; default 2)",
    )
    s.add_argument("--force", action="store_true", help="with init: overwrite the file")
    s.set_defaults(func=cmd_study)
    return s


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bonescaffold",
        description="Patient-specific porous 3D-printable bone scaffolds (units: mm).",
    )
    p.add_argument("--version", action="version", version=f"bonescaffold {__version__}")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("phantom", help="write the malunited femoral shaft phantom mesh")
    s.add_argument("out", type=Path, help="output mesh (.stl or .3mf)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--voxel", type=_positive_float, default=None, help="mesh resolution (mm)")
    s.set_defaults(func=cmd_phantom)

    s = sub.add_parser("check", help="printability report of a mesh (exit 1 if not printable)")
    s.add_argument("mesh", type=Path)
    s.add_argument("--json", action="store_true", help="machine-readable report")
    s.add_argument("--units", default="mm", choices=["mm", "cm", "m", "in"])
    s.add_argument(
        "--max-shells", type=int, default=None,
        help="not printable with more shells (1 for a scaffold; a bone may have several)",
    )  # fmt: skip
    s.set_defaults(func=cmd_check)

    s = sub.add_parser("remesh", help="mesh -> level set -> printable mesh")
    s.add_argument("input", type=Path)
    s.add_argument("output", type=Path)
    s.add_argument("--voxel", type=_positive_float, required=True, help="voxel size (mm)")
    s.add_argument("--adaptivity", type=_positive_float, default=0.0, help="0..1")
    s.add_argument("--units", default="mm", choices=["mm", "cm", "m", "in"])
    s.set_defaults(func=cmd_remesh)

    from .porous.names import ARCHITECTURES

    s = sub.add_parser("porous", help="solid scaffold mesh -> porous scaffold mesh")
    s.add_argument("solid", type=Path, help="closed solid scaffold mesh")
    s.add_argument("output", type=Path, help="porous scaffold mesh (.stl or .3mf)")
    s.add_argument("--architecture", required=True, choices=ARCHITECTURES)
    s.add_argument("--cell-size", type=float, default=None, help="mm (lattices, TPMS)")
    s.add_argument("--strut-diameter", type=float, default=None, help="mm (voronoi, lattices)")
    s.add_argument("--thickness", type=float, default=None, help="sheet wall, mm (TPMS)")
    s.add_argument("--porosity", type=float, default=None, help="target 0..1 instead of a size")
    s.add_argument(
        "--pore-diameter",
        type=float,
        default=None,
        help="target mean pore diameter, mm (solves the cell size / seed density)",
    )
    s.add_argument(
        "--pore-diameter-definition",
        default=None,
        choices=["effective", "inscribed"],
        help="equal-volume (default) or inscribed",
    )
    s.add_argument("--n-random", type=int, default=None, help="voronoi random seeds (600)")
    s.add_argument(
        "--seeds-per-cm3",
        type=float,
        default=None,
        help="voronoi random seeds per cm^3 of the body's box (instead of --n-random)",
    )
    s.add_argument(
        "--seed-spacing",
        type=float,
        default=None,
        help="voronoi mean random seed spacing, mm (instead of --n-random)",
    )
    s.add_argument(
        "--min-feature", type=float, default=None, help="thinnest printable strut/wall, mm (0.4)"
    )
    s.add_argument(
        "--boundary",
        default=None,
        choices=["closed", "open"],
        help="closed (default): cut ends joined along the surface; open: cut at the surface, "
        "slivers under --min-feature removed",
    )
    s.add_argument("--n-surface", type=int, default=600, help="voronoi surface seeds")
    s.add_argument("--seed", type=int, default=0, help="voronoi random seed")
    s.add_argument("--flanges", type=Path, default=None, help="mesh of the regions kept solid")
    s.add_argument("--voxel", type=float, default=0.2, help="voxel size (mm)")
    s.add_argument("--adaptivity", type=float, default=0.0, help="0..1")
    s.add_argument("--units", default="mm", choices=["mm", "cm", "m", "in"])
    s.add_argument("--json", action="store_true", help="porosity, size and checker report")
    s.set_defaults(func=cmd_porous)

    s = sub.add_parser("recipe", help="recipe files")
    rsub = s.add_subparsers(dest="recipe_command", required=True)
    s = rsub.add_parser("init", help="write a commented example recipe (the phantom)")
    s.add_argument("recipe", type=Path)
    s.add_argument("--one-body", action="store_true", help="one approach instead of two")
    s.add_argument("--force", action="store_true", help="overwrite an existing file")
    s.set_defaults(func=cmd_recipe_init)

    s = sub.add_parser("run", help="run a recipe into an output folder")
    s.add_argument("recipe", type=Path)
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--voxel", type=_positive_float, default=None, help="override (mm): draft")
    s.add_argument("--no-cache", action="store_true", help="ignore and keep no stage cache")
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("demo", help="run a built-in example case end to end")
    s.add_argument("--out", type=Path, default=Path("demo_out"))
    s.add_argument("--voxel", type=_positive_float, default=None, help="voxel size (mm)")
    s.add_argument(
        "--case", choices=["phantom", "femur"], default="phantom",
        help="phantom: the procedural malunited shaft; femur: a real femur, malunited, with "
        "two defects (its bone mesh is written into --out)",
    )  # fmt: skip
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser("warmup", help="compile the Numba kernels once, in parallel (make runs it)")
    s.add_argument("--jobs", type=int, default=2, help="parallel processes (2)")
    s.set_defaults(func=cmd_warmup)

    s = sub.add_parser("app", help="the design studio: a local web page over one warm workflow")
    s.add_argument(
        "input",
        type=Path,
        nargs="?",
        help="a recipe (.toml), bone mesh, label volume or DICOM folder (default: the phantom)",
    )
    s.add_argument("--port", type=int, default=8080)
    s.add_argument("--host", default="127.0.0.1", help="0.0.0.0 serves other machines too")
    s.add_argument("--open", action="store_true", help="open the page in a browser")
    s.add_argument(
        "--workdir", type=Path, default=None,
        help="the only folder the page may read and write (default: the input's folder)",
    )  # fmt: skip
    s.add_argument("--label", type=int, default=None, help="the bone's label in a label volume")
    s.add_argument("--threshold", type=float, default=None, help="CT: bone from this HU up")
    s.add_argument(
        "--draft-voxel", type=_positive_float, default=0.4,
        help="voxel (mm) of the preview while a control moves",
    )  # fmt: skip
    s.add_argument(
        "--display-triangles", type=_display_budget, default=DISPLAY_TRIANGLES,
        help="the most triangles drawn per mesh, for the eye only (0: full detail; "
        f"default {DISPLAY_TRIANGLES})",
    )  # fmt: skip
    s.set_defaults(func=cmd_app)
    add_study_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    tune_allocation()
    try:
        return int(args.func(args))
    except BonescaffoldError as err:
        print(f"bonescaffold: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as err:  # a write no atomic helper saw: still one line if the disk is full
        from .atomic import disk_full_error

        full = disk_full_error(err)
        if full is None:
            raise
        print(f"bonescaffold: error: {full}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("bonescaffold: interrupted", file=sys.stderr)
        return 130


def run() -> NoReturn:
    """The ``bonescaffold`` console script: :func:`main`, then a quick exit.

    Once ``main`` has returned, every output is written, synced and closed (the atomic
    writers see to it), and what is left of the process's exit is the interpreter's
    teardown, which disposes of the JIT's compiled code one object at a time: a tenth of a
    second on every command. So, when no other Python thread is alive (whose work an
    immediate exit could cut short), the exit handlers libraries registered are run, the
    streams flushed and the process ends at once. ``SystemExit`` from the argument parser
    (``--help``, usage errors) and any uncaught exception leave the normal way.
    """
    code = main()
    if threading.active_count() == 1:
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
