"""Design studies: many recipes, one Dask task each, one results table.

A study file (TOML) names the cases (a recipe per patient or input) and the configurations
to try on each; ``bonescaffold study STUDY.toml --out DIR`` expands it into one recipe per
(case, configuration) — a *design* — and runs every design as one task on a Dask cluster
(``dask.distributed``): a :class:`~distributed.LocalCluster` on this machine by default, or
the cluster of a running scheduler (``--scheduler tcp://host:8786``).

The study file::

    voxel = 0.4                      # every design's voxel unless a configuration sets it

    [[case]]                         # one table per case
    name = "phantom"                 # its folder in DIR (default: the recipe's file name)
    phantom_seed = 0                 # the built-in phantom (two_bodies = false: one body) ...
    # recipe = "patient07.toml"      # ... or a recipe file, relative to the study file
    # set = { "approach.0.angle_deg" = 20.0 }   # edits of this case's recipe

    [grid]                           # every combination of these values
    "porous.a.cell_size" = [6.0, 8.0]
    "porous.a.thickness" = { start = 0.8, stop = 1.2, step = 0.2 }   # or num = 3; inclusive

    [[config]]                       # an explicit list; each one is crossed with the grid
    name = "gyroid"                  # optional label (the ``config`` column)
    "porous.a" = { architecture = "gyroid", cell_size = 8.0, thickness = 1.0 }

Keys are the recipe's dotted keys (:func:`bonescaffold.workflow.recipe_keys.set_key`: ``voxel``,
``porous.a.cell_size``, ``approach.0.angle_deg``, ``flange.0.width``, whole tables such as
``porous.a``). A design's edits are applied one after another, whole tables first, each
validated by the recipe's models; so change an architecture by giving its whole table. A
design the recipe's models refuse is a row with its reason, never a failed study.

The output folder::

    DIR/<case>/<design>/     what ``bonescaffold run`` writes for the design's recipe, and
                             done.json (the design's row, written last)
    DIR/.cache/              the stage cache every task shares (``--cache-dir``, ``--no-cache``)
    DIR/results.parquet      one row per design (and results.csv, the same table)
    DIR/study.html           plots and a sortable table, self-contained

``<design>`` is the first 12 hex digits of the design's hash: the SHA-256 of the canonical JSON
of its recipe, the input file entering by its SHA-256 rather than its path and the provenance
left out. A design whose folder holds a ``done.json`` of the same hash is not run again, so an
interrupted study continues where it stopped and a study extended by more values runs only
the new designs. A task runs exactly what ``bonescaffold run`` runs
(:func:`bonescaffold.workflow.run.write_outputs`), so its meshes and report are the bytes a run
of its ``recipe.toml`` alone writes (report timings aside).

Results columns: ``case``, ``design``, ``config``, ``outcome`` (``ok``, ``refused``,
``error``), ``reason`` (the refusal or error, one line), ``seconds``, ``input``,
``input_sha256``, ``voxel``, one column per varied key (its recipe key; whole tables as JSON),
then per body X: ``X.architecture``, ``X.cell_size_mm``, ``X.size_mm`` (strut diameter or
sheet thickness used), ``X.solved.*`` (what a porosity or pore-diameter target solved),
``X.porosity``, ``X.pore_diameter_mean_mm`` / ``_median_mm``, ``X.inscribed_diameter_mean_mm``,
``X.interconnectivity``, ``X.min_thickness_mm``, ``X.triangles``, ``X.printable``,
``X.insertion_max_overlap_mm3``, ``X.volume_mm3``; ``warnings``; ``folder``.

Failures: a refusal (:class:`~bonescaffold.errors.BonescaffoldError`) is a row with outcome
``refused``, recorded in done.json like a result (it is as reproducible). Any other exception
is retried by Dask (``retries``) and after the last try is a row with outcome ``error``, not
recorded, so the next run of the study tries it again. A worker that dies mid-task (killed,
out of memory) has its task rescheduled on another worker by the scheduler; a task whose
workers died ``distributed.scheduler.allowed-failures`` + 1 times is an ``error`` row.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import math
import os
import re
import time
import tomllib
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ..atomic import DiskFullError, write_bytes_atomic, write_text_atomic
from ..errors import BonescaffoldError, InputError, ParameterError
from .graph import canonical_json
from .recipe import Recipe, load_recipe, sha256_file, with_voxel

#: bump when the hash's payload changes (every design is then run again)
STUDY_HASH_VERSION = 1
#: hex digits of the design hash that name its folder
FOLDER_DIGITS = 12
#: a study expanding to more designs is refused (a typo in a range, most likely)
MAX_DESIGNS = 10_000
#: Dask retries of a task that raised something other than a refusal
DEFAULT_RETRIES = 2
#: ``on_progress(done, total, counts)``: designs finished, designs run, counts by outcome
Progress = Callable[[int, int, dict[str, int]], None]
DONE_NAME = "done.json"
DONE_VERSION = 1
#: test hook: a folder; the first attempt of each design ends its worker process (os._exit)
#: after its first stage, leaving a marker ``<hash>.crashed`` there
CRASH_ENV = "BONESCAFFOLD_STUDY_CRASH_ONCE"
CRASH_EXIT = 86
_CASE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
#: columns every row has, in this order (then the varied keys, the bodies', the rest)
HEAD_COLUMNS = ("case", "design", "config", "outcome", "reason", "seconds", "input",
                "input_sha256", "voxel")  # fmt: skip
TAIL_COLUMNS = ("warnings", "folder")
#: per-body result columns, in this order (``X.solved.*`` follow ``X.size_mm``)
BODY_COLUMNS = ("architecture", "cell_size_mm", "n_random", "size_mm", "porosity",
                "pore_diameter_mean_mm", "pore_diameter_median_mm", "inscribed_diameter_mean_mm",
                "interconnectivity", "min_thickness_mm", "triangles", "printable",
                "insertion_max_overlap_mm3", "volume_mm3")  # fmt: skip


# the study file ---------------------------------------------------------------------------------
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class CaseSpec(_Strict):
    """One case: a recipe file or the built-in phantom, and edits of it."""

    name: str | None = Field(None, pattern=_CASE_NAME.pattern)
    recipe: str | None = None
    phantom_seed: int | None = Field(None, ge=0)
    two_bodies: bool | None = None
    set: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _one_source(self):
        if (self.recipe is None) == (self.phantom_seed is None):
            raise ValueError("give exactly one of recipe (a file) or phantom_seed")
        if self.two_bodies is not None and self.phantom_seed is None:
            raise ValueError("two_bodies only applies to the phantom (phantom_seed)")
        return self


class RangeSpec(_Strict):
    """Values from ``start`` to ``stop`` inclusive, by ``step`` or ``num`` of them."""

    start: float
    stop: float
    step: float | None = Field(None, gt=0)
    num: int | None = Field(None, ge=1, le=MAX_DESIGNS)

    @model_validator(mode="after")
    def _one_way(self):
        if (self.step is None) == (self.num is None):
            raise ValueError("a range takes exactly one of step or num")
        if self.stop < self.start:
            raise ValueError(f"a range needs start <= stop (got {self.start} > {self.stop})")
        return self

    def values(self) -> list[float | int]:
        """The values (ints when start, stop and step are), rounded to 1e-9."""
        if self.num is not None:
            n = self.num
            vals = [self.start + (self.stop - self.start) * i / max(n - 1, 1) for i in range(n)]
        else:
            n = int(math.floor((self.stop - self.start) / self.step + 1e-9)) + 1
            if n > MAX_DESIGNS:
                raise ValueError(f"a range of {n} values (more than {MAX_DESIGNS})")
            vals = [self.start + i * self.step for i in range(n)]
        ints = all(float(v).is_integer() for v in (self.start, self.stop, self.step or 0.5))
        return [int(round(v)) if ints else round(v, 9) for v in vals]


def _axis_values(key: str, values: Any) -> list[Any]:
    """A grid axis's values: a non-empty list, or a range table (:class:`RangeSpec`)."""
    if isinstance(values, dict):
        try:
            return RangeSpec.model_validate(values).values()
        except ValidationError as exc:
            e = exc.errors()[0]
            where = ".".join(str(p) for p in e["loc"])
            msg = e["msg"].removeprefix("Value error, ")
            raise ValueError(f"grid.{key}{'.' + where if where else ''}: {msg}") from None
    if not isinstance(values, list) or not values:
        raise ValueError(f"grid.{key}: give a list of values or a range {{ start, stop, step }}")
    return values


class StudySpec(_Strict):
    """A study file: cases, and configurations as a grid and/or an explicit list."""

    voxel: float | None = Field(None, gt=0, le=5)
    case: list[CaseSpec] = Field(min_length=1)
    grid: dict[str, Any] = Field(default_factory=dict)
    config: list[dict[str, Any]] = Field(default_factory=list)

    @model_validator(mode="after")
    def _axes(self):
        for key, values in self.grid.items():
            _axis_values(key, values)
        for i, cfg in enumerate(self.config):
            name = cfg.get("name")
            if name is not None and not isinstance(name, str):
                raise ValueError(f"config.{i}.name: a string, got {name!r}")
            both = sorted(set(cfg) & set(self.grid))
            if both:
                raise ValueError(f"config.{i} and the grid both set {both[0]}")
        return self

    def grid_values(self) -> dict[str, list[Any]]:
        return {k: _axis_values(k, v) for k, v in self.grid.items()}

    def configurations(self) -> list[tuple[str | None, dict[str, Any]]]:
        """(label, edits) of every configuration: each list entry crossed with the grid."""
        grid = self.grid_values()
        combos = [dict(zip(grid, vals, strict=True)) for vals in itertools.product(*grid.values())]
        listed = self.config or [{}]
        n = len(listed) * len(combos)
        if n * len(self.case) > MAX_DESIGNS:
            raise ValueError(
                f"{n} configurations × {len(self.case)} cases is more than {MAX_DESIGNS} designs"
            )
        out = []
        for cfg in listed:
            edits = {k: v for k, v in cfg.items() if k != "name"}
            for combo in combos:
                out.append((cfg.get("name"), {**edits, **combo}))
        return out


@dataclass(frozen=True)
class Study:
    """A validated study file: its cases' base recipes and its configurations."""

    path: Path
    spec: StudySpec
    cases: dict[str, Recipe]  # name -> base recipe (study voxel and the case's edits applied)
    #: the configurations (label, edits) in the order of the file
    configs: list[tuple[str | None, dict[str, Any]]]
    voxel_override: float | None = None  # --voxel: applied to every design last


def parse_study(text: str, path: str | Path = "<study>", *, voxel: float | None = None) -> Study:
    """Validate study TOML text (case recipe files relative to ``path``), or raise one-line
    :class:`~bonescaffold.errors.InputError`."""
    path = Path(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML: {exc}", path) from exc
    try:
        spec = StudySpec.model_validate(data)
        configs = spec.configurations()
    except ValidationError as exc:
        e = exc.errors()[0]
        key = f"key {'.'.join(str(p) for p in e['loc'])}: " if e["loc"] else ""
        raise InputError(f"{key}{e['msg'].removeprefix('Value error, ')}", path) from exc
    except ValueError as exc:
        raise InputError(str(exc), path) from exc
    cases: dict[str, Recipe] = {}
    for i, cs in enumerate(spec.case):
        name, recipe = _case_recipe(cs, i, path, spec.voxel)
        if name in cases:
            raise InputError(f"key case.{i}.name: two cases are named {name!r}", path)
        if voxel is not None:  # a bad --voxel is the command's error, not every design's
            with_voxel(recipe, voxel, path)
        cases[name] = recipe
    return Study(path, spec, cases, configs, voxel)


def load_study(path: str | Path, *, voxel: float | None = None) -> Study:
    """Read and validate a study file; ``voxel`` (``--voxel``) overrides every design's."""
    path = Path(path)
    if not path.is_file():
        raise InputError("study file not found", path)
    return parse_study(path.read_text(encoding="utf-8"), path, voxel=voxel)


def _case_recipe(cs: CaseSpec, i: int, path: Path, voxel: float | None) -> tuple[str, Recipe]:
    """A case's name and base recipe: the study's voxel, then the case's own edits."""
    from .recipe_keys import set_key

    if cs.recipe is not None:
        src = Path(cs.recipe)
        src = src if src.is_absolute() else path.parent / src
        recipe = load_recipe(src)
        name = cs.name or re.sub(r"[^A-Za-z0-9._-]", "_", src.stem)
    else:
        from .demo import phantom_recipe

        two = True if cs.two_bodies is None else cs.two_bodies
        recipe = phantom_recipe(cs.phantom_seed, two_bodies=two)
        name = cs.name or f"phantom{cs.phantom_seed}"
    if not _CASE_NAME.match(name):
        raise InputError(f"key case.{i}.name: give the case a name of letters, digits, . _ -", path)
    if voxel is not None:
        recipe = with_voxel(recipe, voxel, path)
    for key, value in _ordered(cs.set).items():
        try:
            recipe = set_key(recipe, key, value)
        except ParameterError as exc:
            raise InputError(f"key case.{i}.set.{key}: {exc.text}", path) from exc
    return name, recipe


def _ordered(edits: dict[str, Any]) -> dict[str, Any]:
    """Edits whole tables first (fewer dots), the file's order otherwise."""
    return dict(sorted(edits.items(), key=lambda kv: kv[0].count(".")))


# expansion and hashing --------------------------------------------------------------------------
@dataclass(frozen=True)
class Design:
    """One (case, configuration): its recipe and hash, or the refusal that stopped it."""

    case: str
    label: str | None
    edits: dict[str, Any]
    digest: str  # SHA-256 hex of the canonical recipe (of the edits when refused)
    recipe: Recipe | None
    refusal: str | None = None
    input_sha256: str | None = None  # of the input file (None: the phantom)

    @property
    def folder(self) -> str:
        """Its folder, relative to the study's output folder."""
        return f"{self.case}/{self.digest[:FOLDER_DIGITS]}"


def recipe_digest(recipe: Recipe, input_sha256: str | None = None) -> str:
    """The design hash: SHA-256 of the canonical JSON of ``recipe`` without its provenance,
    the input file (mesh or volume) entering by its SHA-256 instead of its path."""
    data = recipe.model_dump(mode="json")
    data.pop("provenance", None)
    inp = data["input"]
    src = recipe.input.mesh or recipe.input.volume
    if src is not None:
        inp["mesh" if recipe.input.mesh else "volume"] = "file"
        inp["sha256"] = input_sha256 or recipe.input.sha256 or sha256_file(src)
    payload = canonical_json({"v": STUDY_HASH_VERSION, "recipe": data})
    return hashlib.sha256(payload.encode()).hexdigest()


def expand_study(study: Study) -> list[Design]:
    """Every design of ``study``, cases outer, configurations inner, in the file's order.

    A configuration that repeats an earlier design of its case (the same recipe) is listed
    once. A refused edit is a design with ``refusal`` set and no recipe.
    """
    digests: dict[str, str] = {}  # input file -> its SHA-256 (each read once)
    out: list[Design] = []
    seen: set[tuple[str, str]] = set()
    for case, base in study.cases.items():
        for label, edits in study.configs:
            d = _design(case, base, label, edits, study.voxel_override, digests)
            if (case, d.digest) in seen:
                continue
            seen.add((case, d.digest))
            out.append(d)
    return out


def _design(case, base, label, edits, voxel, digests) -> Design:
    from .recipe_keys import set_key

    recipe = base
    try:
        for key, value in _ordered(edits).items():
            recipe = set_key(recipe, key, value)
        if voxel is not None:
            recipe = with_voxel(recipe, voxel)
    except BonescaffoldError as exc:
        reason = exc.text.removeprefix("<recipe>: ")
        if exc.key and f"key {exc.key}" not in reason:
            reason = f"key {exc.key}: {reason}"
        payload = canonical_json({"v": STUDY_HASH_VERSION, "base": recipe_digest(base),
                                  "edits": edits, "voxel": voxel})  # fmt: skip
        digest = hashlib.sha256(payload.encode()).hexdigest()
        return Design(case, label, edits, digest, None, reason)
    src = recipe.input.mesh or recipe.input.volume
    sha = None
    if src is not None:
        if src not in digests:
            digests[src] = sha256_file(src)
        sha = digests[src]
    return Design(case, label, edits, recipe_digest(recipe, sha), recipe, input_sha256=sha)


# rows ------------------------------------------------------------------------------------------
def _scalar(value: Any) -> Any:
    """A table cell: numbers, strings and booleans as they are, anything else as JSON."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return json.dumps(value, sort_keys=True)


def base_row(d: Design) -> dict[str, Any]:
    """The columns of a design known before it runs: case, hash, inputs, varied keys."""
    r = d.recipe
    inp = r.input if r is not None else None
    if inp is None:
        source = None
    elif inp.phantom_seed is not None:
        source = f"phantom seed {inp.phantom_seed}"
    else:
        source = inp.mesh or inp.volume
    row: dict[str, Any] = {
        "case": d.case,
        "design": d.digest[:FOLDER_DIGITS],
        "config": d.label,
        "outcome": None,
        "reason": None,
        "seconds": None,
        "input": source,
        "input_sha256": d.input_sha256,
        "voxel": r.voxel if r is not None else None,
    }
    row.update({k: _scalar(v) for k, v in d.edits.items()})
    row["folder"] = d.folder if r is not None else None
    return row


def refused_row(d: Design, reason: str, seconds: float | None = None) -> dict[str, Any]:
    return {**base_row(d), "outcome": "refused", "reason": reason, "seconds": seconds}


def error_row(d: Design, reason: str) -> dict[str, Any]:
    return {**base_row(d), "outcome": "error", "reason": reason}


def result_fields(report: dict, porous: dict[str, Any]) -> dict[str, Any]:
    """The result columns of a design from its ``report.json`` dict and its bodies' porous
    results (:class:`bonescaffold.porous.api.PorousResult`, by body; solid bodies absent)."""
    out: dict[str, Any] = {}
    for name, b in report["bodies"].items():
        res = porous.get(name)
        pd = b.get("pore_diameter_mm") or {}
        ins = b.get("inscribed_diameter_mm") or {}
        vals = {
            "architecture": b.get("architecture", "solid"),
            "cell_size_mm": res.params.cell_size if res is not None else None,
            "n_random": res.params.n_random
            if res is not None and res.params.architecture == "voronoi"
            else None,
            "size_mm": b.get("size_mm"),
            "porosity": b.get("porosity"),
            "pore_diameter_mean_mm": pd.get("mean"),
            "pore_diameter_median_mm": pd.get("median"),
            "inscribed_diameter_mean_mm": ins.get("mean"),
            "interconnectivity": b.get("interconnectivity"),
            "min_thickness_mm": b.get("min_thickness_mm"),
            "triangles": b["triangles"],
            "printable": b["printability"]["printable"],
            "insertion_max_overlap_mm3": b["insertion_max_overlap_mm3"],
            "volume_mm3": b["volume_mm3"],
        }
        for key in BODY_COLUMNS:
            out[f"{name}.{key}"] = vals[key]
            if key == "size_mm" and res is not None:
                for k, v in sorted(res.solved.items()):
                    out[f"{name}.solved.{k}"] = _scalar(v)
    out["warnings"] = " | ".join(report.get("warnings", [])) or None
    return out


def read_done(folder: Path, digest: str) -> dict[str, Any] | None:
    """The row recorded in ``folder/done.json`` if it is whole and of design ``digest`` (and,
    for a result, the report it describes is there), else None."""
    try:
        doc = json.loads((Path(folder) / DONE_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("v") != DONE_VERSION or doc.get("digest") != digest:
        return None
    row = doc.get("row")
    if not isinstance(row, dict):
        return None
    if row.get("outcome") == "ok" and not (Path(folder) / "report.json").is_file():
        return None
    return row


def _write_done(folder: Path, digest: str, row: dict[str, Any]) -> None:
    doc = {"v": DONE_VERSION, "digest": digest, "row": row}
    write_text_atomic(folder / DONE_NAME, json.dumps(doc, indent=1, sort_keys=True) + "\n")


# the task ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DesignTask:
    """What a worker needs to run one design (small and picklable)."""

    design: Design
    out: str  # the study's output folder (absolute: workers may run elsewhere)
    cache_dir: str | None  # the shared stage cache, None for none
    numba_threads: int | None = None  # threads per design (None: Numba's default)


def run_design(task: DesignTask) -> dict[str, Any]:
    """Run one design into ``out/<case>/<design>/`` as ``bonescaffold run`` would; its row.

    A design already done (``done.json`` of the same hash) is not run again. A refusal is a
    row and is recorded like a result; any other exception propagates (Dask retries it).
    """
    d = task.design
    folder = Path(task.out) / d.folder
    row = read_done(folder, d.digest)
    if row is not None:
        return row
    if task.numba_threads:
        import numba

        numba.set_num_threads(min(task.numba_threads, numba.config.NUMBA_NUM_THREADS))
    t0 = time.perf_counter()
    try:
        row = _compute(task, folder, t0)
    except DiskFullError:
        raise  # not the design's fault: retried, and not recorded
    except BonescaffoldError as exc:
        row = refused_row(d, exc.text, round(time.perf_counter() - t0, 3))
    _maybe_crash(d.digest)
    _write_done(folder, d.digest, row)
    return row


def _compute(task: DesignTask, folder: Path, t0: float) -> dict[str, Any]:
    from .run import Workflow, write_outputs

    d = task.design
    wf = Workflow(d.recipe, cache_dir=Path(task.cache_dir) if task.cache_dir else None)
    if os.environ.get(CRASH_ENV):
        wf.graph.on_done = lambda name, dt: _maybe_crash(d.digest)
    report = write_outputs(wf, folder)
    porous = {b: wf.get(f"porous_{b}") for b in wf.recipe.bodies if b in wf.recipe.porous}
    row = {**base_row(d), "outcome": "ok", "input_sha256": wf.recipe.input.sha256}
    row.update(result_fields(report, porous))
    row["folder"] = d.folder
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


def _maybe_crash(digest: str) -> None:
    """The test hook of :data:`CRASH_ENV`: end this process on a design's first attempt."""
    folder = os.environ.get(CRASH_ENV)
    if not folder:
        return
    marker = Path(folder) / f"{digest}.crashed"
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    os._exit(CRASH_EXIT)


# the driver -------------------------------------------------------------------------------------
@dataclass
class StudyResult:
    """Rows in the designs' order; which designs ran now and which were already done."""

    rows: list[dict[str, Any]]
    computed: list[str] = field(default_factory=list)  # folders of the designs run now
    reused: list[str] = field(default_factory=list)  # folders of the designs already done
    seconds: float = 0.0

    def count(self, outcome: str) -> int:
        return sum(r["outcome"] == outcome for r in self.rows)


def default_workers() -> int:
    """Workers of the local cluster: one per core."""
    return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def connect(scheduler: str | None = None, workers: int | None = None) -> Iterator[tuple]:
    """``(client, numba threads per design)``: a client of the scheduler at ``scheduler``, or
    of a new :class:`~distributed.LocalCluster` of ``workers`` one-thread worker processes
    (default: one per core), each design's kernels then using ``cores // workers`` threads."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler is not None:
        if workers is not None:
            raise ParameterError("--workers sizes the local cluster; not with --scheduler")
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise BonescaffoldError(
                f"cannot reach the Dask scheduler at {scheduler}: {exc}"
            ) from exc
        with client:
            yield client, None
        return
    n = default_workers() if workers is None else workers
    if n < 1:
        raise ParameterError(f"--workers must be at least 1, got {n}")
    # no memory limit: a design's memory is checked against the machine before it is
    # submitted, and the heap keeps freed grids for reuse, which would pause a limited worker
    cluster = LocalCluster(
        n_workers=n, threads_per_worker=1, processes=True, memory_limit=0,
        dashboard_address=":0", silence_logs=logging.ERROR,
    )  # fmt: skip
    with cluster, Client(cluster) as client:
        yield client, max(1, (os.cpu_count() or 1) // n)


def run_study(
    study: Study,
    out: str | Path,
    *,
    client=None,
    scheduler: str | None = None,
    workers: int | None = None,
    cache: bool = True,
    cache_dir: str | Path | None = None,
    retries: int = DEFAULT_RETRIES,
    threads: int | None = None,
    on_progress: Progress | None = None,
) -> StudyResult:
    """Expand ``study``, run what is not done yet on Dask, write the results table and page.

    ``client``: an existing :class:`distributed.Client` (else :func:`connect` makes one from
    ``scheduler`` / ``workers`` and chooses ``threads``). The stage cache is ``out/.cache``
    unless ``cache_dir`` (or none, ``cache=False``). ``threads``: Numba threads per design
    (None: Numba's default, every core of the worker's machine). ``on_progress(done, total,
    counts)`` is told of each design finished (``counts``: by outcome, ok / refused / error).
    """
    return run_designs(
        expand_study(study), out, client=client, scheduler=scheduler, workers=workers,
        cache=cache, cache_dir=cache_dir, retries=retries, threads=threads, on_progress=on_progress,
        title=study.path.name,
    )  # fmt: skip


def run_designs(
    designs: list[Design],
    out: str | Path,
    *,
    client=None,
    scheduler: str | None = None,
    workers: int | None = None,
    cache: bool = True,
    cache_dir: str | Path | None = None,
    retries: int = DEFAULT_RETRIES,
    threads: int | None = None,
    on_progress: Progress | None = None,
    title: str = "study",
) -> StudyResult:
    """:func:`run_study` for designs already expanded."""
    t0 = time.perf_counter()
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    cache_path = None if not cache else Path(cache_dir).resolve() if cache_dir else out / ".cache"
    rows: dict[int, dict[str, Any]] = {}
    result = StudyResult([])
    todo = []
    for i, d in enumerate(designs):
        done = read_done(out / d.folder, d.digest) if d.recipe is not None else None
        if d.recipe is None:
            rows[i] = refused_row(d, d.refusal)
        elif done is not None:
            rows[i] = done
            result.reused.append(d.folder)
        else:
            todo.append(i)
    if todo:
        with contextlib.ExitStack() as stack:
            if client is None:
                client, threads = stack.enter_context(connect(scheduler, workers))
            tasks = {i: DesignTask(designs[i], str(out), cache_path and str(cache_path),
                                   threads) for i in _interleaved(designs, todo)}  # fmt: skip
            rows.update(_gather(client, tasks, retries, on_progress))
        result.computed = [designs[i].folder for i in todo]
    result.rows = [rows[i] for i in range(len(designs))]
    write_results(out, result.rows, title=title)
    result.seconds = time.perf_counter() - t0
    return result


def _interleaved(designs: list[Design], todo: list[int]) -> list[int]:
    """``todo`` reordered round-robin over the cases: the first wave of tasks starts as many
    different cases as it can, so workers do not compute one case's shared stages side by
    side before the stage cache holds them."""
    by_case: dict[str, list[int]] = {}
    for i in todo:
        by_case.setdefault(designs[i].case, []).append(i)
    waves = itertools.zip_longest(*by_case.values())
    return [i for wave in waves for i in wave if i is not None]


def _gather(client, tasks: dict[int, DesignTask], retries: int, on_progress) -> dict:
    """Submit one task per design and collect the rows as they finish."""
    from distributed import as_completed

    index = {}
    for i, task in tasks.items():
        d = task.design
        key = f"design-{d.case}-{d.digest[:FOLDER_DIGITS]}-{uuid.uuid4().hex[:8]}"
        fut = client.submit(run_design, task, key=key, retries=retries, pure=False)
        index[fut.key] = (i, fut)
    rows: dict[int, dict[str, Any]] = {}
    counts = {"ok": 0, "refused": 0, "error": 0}
    report = on_progress or (lambda done, total, counts: None)
    report(0, len(tasks), dict(counts))
    for fut in as_completed([f for _, f in index.values()]):
        i, _ = index[fut.key]
        rows[i] = _row_of(fut, tasks[i].design)
        counts[rows[i]["outcome"]] += 1
        report(len(rows), len(tasks), dict(counts))
        fut.release()
    return rows


def _row_of(fut, d: Design) -> dict[str, Any]:
    """A finished future's row: its result, or an error row saying why it has none."""
    from distributed import KilledWorker

    if fut.status == "finished":
        return fut.result()
    if fut.status == "cancelled":
        return error_row(d, "cancelled (the cluster went away)")
    exc = fut.exception()
    if isinstance(exc, KilledWorker):
        import dask

        n = int(dask.config.get("distributed.scheduler.allowed-failures")) + 1
        times = "once" if n == 1 else f"{n} times"
        return error_row(
            d, f"the worker running it died {times} (killed, or out of memory); "
            "rerun the study to try it again",
        )  # fmt: skip
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return error_row(d, text)


# the results table -----------------------------------------------------------------------------
def columns_of(rows: list[dict[str, Any]]) -> list[str]:
    """The table's columns: the fixed head, the varied keys, the bodies', then the rest."""
    seen: dict[str, None] = {}
    for r in rows:
        seen.update(dict.fromkeys(r))
    head = [c for c in HEAD_COLUMNS]
    body = sorted((c for c in seen if _body_column(c)), key=_body_rank)
    tail = list(TAIL_COLUMNS)
    params = [c for c in seen if c not in head and c not in tail and c not in body]
    return head + params + body + tail


def _body_column(c: str) -> bool:
    parts = c.split(".")
    return (
        len(parts) >= 2
        and len(parts[0]) == 1
        and (parts[1] in BODY_COLUMNS or parts[1] == "solved")
    )


def _body_rank(c: str) -> tuple:
    body, rest = c.split(".", 1)
    if rest.startswith("solved."):
        return body, BODY_COLUMNS.index("size_mm") + 0.5, rest
    return body, BODY_COLUMNS.index(rest), ""


def write_results(out: Path, rows: list[dict[str, Any]], *, title: str = "study") -> None:
    """``results.parquet``, ``results.csv`` and ``study.html`` in ``out`` (each atomically)."""
    from ..evaluate.study_report import write_study_html

    cols = columns_of(rows)
    write_bytes_atomic(out / "results.parquet", parquet_bytes(rows, cols))
    write_text_atomic(out / "results.csv", csv_text(rows, cols))
    write_study_html(out / "study.html", rows, cols, title=title)


def parquet_bytes(rows: list[dict[str, Any]], cols: list[str]) -> bytes:
    """The table as Parquet: a column of mixed types (numbers and text) is text."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = []
    for c in cols:
        vals = [r.get(c) for r in rows]
        try:
            arrays.append(pa.array(vals))
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            arrays.append(pa.array([None if v is None else str(v) for v in vals], pa.string()))
    table = pa.table(dict(zip(cols, arrays, strict=True)))
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def csv_text(rows: list[dict[str, Any]], cols: list[str]) -> str:
    """The table as CSV (empty cells for missing values, floats as Python prints them)."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
    return buf.getvalue()


# the command line -------------------------------------------------------------------------------
def example_study_text() -> str:
    """A commented study of the phantom (what ``bonescaffold study init`` writes)."""
    return """\
# bonescaffold design study: every case × every configuration is one design, one recipe, run
# as one Dask task. Run it with `bonescaffold study THIS.toml --out DIR`; DIR/results.csv (and
# .parquet) has a row per design, DIR/study.html plots them, DIR/<case>/<design>/ holds what
# `bonescaffold run` writes for that design. Running it again runs only what is missing.

# The voxel (mm) of every design, unless a configuration sets one (`--voxel` overrides all).
voxel = 0.4

# One [[case]] per patient or input: a recipe file (`recipe = "patient07.toml"`, relative to
# this file; `bonescaffold recipe init` writes one), or the built-in phantom.
[[case]]
name = "phantom"        # its folder in DIR
phantom_seed = 0
two_bodies = false      # one approach, one body (a)
# edits of this case's recipe alone, by dotted recipe key:
set = { "approach.0.angle_deg" = 0.0 }

# [[case]]
# recipe = "patient07.toml"

# Configurations: an explicit list ([[config]]), each crossed with every combination of the
# grid's values. Keys are dotted recipe keys; give a whole table to change an architecture.
[[config]]
name = "gyroid"
"porous.a" = { architecture = "gyroid", cell_size = 8.0, thickness = 1.0 }

[[config]]
name = "bcc"
"porous.a" = { architecture = "bcc", cell_size = 8.0, strut_diameter = 1.2 }

[grid]
"porous.a.cell_size" = [6.0, 8.0]
# a range, stop included: { start = 6.0, stop = 10.0, step = 2.0 } or { ..., num = 3 }
# "approach.0.angle_deg" = { start = -20.0, stop = 20.0, step = 20.0 }
"""
