"""Design studies on a 2-worker Dask LocalCluster: 2 cases × 3 configurations at 1 mm.

Every row is there; every design is the bytes ``bonescaffold run`` writes for its recipe
alone; a refused configuration is a row with the reason ``run`` gives; an interrupted study
continues with only what is missing; a worker killed mid-task loses nothing.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from bonescaffold.cli import add_study_parser, main
from bonescaffold.errors import BonescaffoldError, InputError, ParameterError
from bonescaffold.workflow import study as st
from bonescaffold.workflow.demo import phantom_recipe
from bonescaffold.workflow.recipe import Recipe, load_recipe, recipe_to_toml, sha256_file
from bonescaffold.workflow.recipe_keys import set_key

VOXEL = 1.0  # coarse: the plumbing is under test, not the geometry
CONFIGS = {
    # a porosity target: the sheet thickness is solved
    "gyroid": {"architecture": "gyroid", "cell_size": 10.0, "porosity": 0.25},
    "bcc": {"architecture": "bcc", "cell_size": 8.0, "strut_diameter": 2.0},
    # refused by the porous stage: struts of 1 mm are below 2 voxels at 1 mm
    "thin": {"architecture": "voronoi", "n_random": 300, "n_surface": 200,
             "strut_diameter": 1.0},
}  # fmt: skip
OK = ("gyroid", "bcc")
#: what differs between two runs of one recipe: stage timings (and the page that shows them)
TIMING_DEPENDENT = {"report.html"}


def _config_tables() -> str:
    out = []
    for name, table in CONFIGS.items():
        items = ", ".join(f"{k} = {json.dumps(v)}" for k, v in table.items())
        out.append(f'[[config]]\nname = "{name}"\n"porous.a" = {{ {items} }}\n')
    return "\n".join(out)


def _write_study(folder: Path, cases: str) -> Path:
    path = folder / "study.toml"
    path.write_text(f"voxel = {VOXEL}\n\n{cases}\n{_config_tables()}", encoding="utf-8")
    return path


PHANTOM_CASE = '[[case]]\nname = "phantom"\nphantom_seed = 0\ntwo_bodies = false\n'
SCAN_CASE = '[[case]]\nname = "scan"\nrecipe = "scan.toml"\n'


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """A folder with a mesh-input case (``scan.toml`` over ``scan.stl``: the phantom of seed 1
    as a mesh) and the study files."""
    from bonescaffold.cases.phantom import malunited_femur
    from bonescaffold.mesh.io import write_mesh

    folder = tmp_path_factory.mktemp("study-inputs")
    write_mesh(malunited_femur(seed=1).mesh(voxel=0.5), folder / "scan.stl")
    data = phantom_recipe(1, two_bodies=False, voxel=VOXEL).model_dump(mode="json")
    data["input"] = {"mesh": "scan.stl"}
    (folder / "scan.toml").write_text(recipe_to_toml(Recipe.model_validate(data)), encoding="utf-8")
    _write_study(folder, PHANTOM_CASE + "\n" + SCAN_CASE)
    return folder


@pytest.fixture(scope="module")
def cluster():
    """A 2-worker LocalCluster made the way ``bonescaffold study`` makes it."""
    with st.connect(workers=2) as (client, threads):
        yield client, threads


@pytest.fixture(scope="module")
def study_run(inputs, cluster, tmp_path_factory):
    client, threads = cluster
    out = tmp_path_factory.mktemp("study-out")
    study = st.load_study(inputs / "study.toml")
    res = st.run_study(
        study,
        out,
        client=client,
        threads=threads,
    )
    return study, out, res


def _by_label(rows: list[dict]) -> dict[tuple[str, str], dict]:
    return {(r["case"], r["config"]): r for r in rows}


def _deterministic(row: dict) -> dict:
    return {k: v for k, v in row.items() if k != "seconds"}


def _files(folder: Path) -> dict[str, Path]:
    return {
        p.relative_to(folder).as_posix(): p
        for p in sorted(folder.rglob("*"))
        if p.is_file() and ".cache" not in p.relative_to(folder).parts
    }


def _assert_same_design(got: Path, want: Path) -> None:
    """The files of two output folders are the same bytes (report.json: but its timings; the
    rows in done.json are compared as rows)."""
    a, b = _files(got), _files(want)
    assert set(a) - {st.DONE_NAME} == set(b) - {st.DONE_NAME}
    for name, path in b.items():
        if name in TIMING_DEPENDENT or name == st.DONE_NAME:
            continue
        if name == "report.json":
            ja, jb = (json.loads(p.read_text()) for p in (a[name], path))
            ja.pop("timings_s"), jb.pop("timings_s")
            assert ja == jb
        else:
            assert a[name].read_bytes() == path.read_bytes(), name


def _reference_recipe(inputs: Path, case: str, config: str):
    """The design's recipe built independently of the study's expansion."""
    if case == "phantom":
        base = phantom_recipe(0, two_bodies=False)
    else:
        base = load_recipe(inputs / "scan.toml")
    return set_key(set_key(base, "voxel", VOXEL), "porous.a", CONFIGS[config])


# expansion ------------------------------------------------------------------------------------
def test_grid_list_and_ranges_expand_in_order(tmp_path):
    text = textwrap.dedent(
        """
        voxel = 0.6
        [[case]]
        phantom_seed = 0
        two_bodies = false
        set = { "approach.0.angle_deg" = 10.0 }
        [grid]
        "porous.a.cell_size" = { start = 6.0, stop = 7.0, step = 0.5 }
        "porous.a.thickness" = { start = 1.0, stop = 1.2, num = 2 }
        [[config]]
        name = "g"
        "porous.a" = { architecture = "gyroid", cell_size = 8.0, thickness = 1.0 }
        [[config]]
        "porous.a" = { architecture = "schwarz-p", cell_size = 8.0, thickness = 1.0 }
        """
    )
    study = st.parse_study(text, tmp_path / "s.toml")
    designs = st.expand_study(study)
    assert len(designs) == 2 * 3 * 2
    assert [d.case for d in designs] == ["phantom0"] * 12
    first, last = designs[0].recipe, designs[-1].recipe
    assert first.voxel == 0.6 and first.approach[0].angle_deg == 10.0
    assert first.porous["a"].architecture == "gyroid"
    assert (first.porous["a"].cell_size, first.porous["a"].thickness) == (6.0, 1.0)
    assert last.porous["a"].architecture == "schwarz-p"
    assert (last.porous["a"].cell_size, last.porous["a"].thickness) == (7.0, 1.2)
    assert designs[0].label == "g" and designs[-1].label is None
    digests = [d.digest for d in designs]
    assert len(set(digests)) == 12
    # the hash is of the recipe: the same design expands to the same hash, provenance aside
    again = st.expand_study(st.parse_study(text, tmp_path / "s.toml"))
    assert [d.digest for d in again] == digests
    stamped = first.model_copy(update={"provenance": {"bonescaffold": "x"}})
    assert st.recipe_digest(stamped) == digests[0]
    assert st.recipe_digest(set_key(first, "clearance_mm", -0.2)) != digests[0]
    # --voxel overrides every design, after the configurations
    drafts = st.expand_study(st.parse_study(text, tmp_path / "s.toml", voxel=0.9))
    assert {d.recipe.voxel for d in drafts} == {0.9}


def test_refused_edits_are_designs_and_repeats_are_listed_once(tmp_path):
    text = textwrap.dedent(
        """
        [[case]]
        phantom_seed = 0
        two_bodies = false
        [grid]
        "porous.a.n_random" = [100, 100, -5]
        "approach.0.angle_deg" = [0.0]
        """
    )
    designs = st.expand_study(st.parse_study(text, tmp_path / "s.toml"))
    assert len(designs) == 2  # 100 twice is one design
    ok, bad = designs
    assert ok.recipe is not None and ok.refusal is None
    assert bad.recipe is None and "porous.a.n_random" in bad.refusal
    row = st.refused_row(bad, bad.refusal)
    assert row["outcome"] == "refused" and row["folder"] is None


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("[[case]]\n", "exactly one of recipe"),
        ('[[case]]\nphantom_seed = 0\n[[case]]\nphantom_seed = 0\n', "two cases are named"),
        ('[[case]]\nrecipe = "missing.toml"\n', "recipe file not found"),
        ("[[case]]\nphantom_seed = 0\n[grid]\nvoxel = { start = 1, stop = 0, step = 1 }\n",
         "start <= stop"),
        ('[[case]]\nphantom_seed = 0\n[grid]\nvoxel = [0.5]\n[[config]]\nvoxel = 0.4\n',
         "both set voxel"),
        ('[[case]]\nphantom_seed = 0\nset = { "roi.radius" = -1.0 }\n', "case.0.set.roi.radius"),
    ],
)  # fmt: skip
def test_bad_study_files_are_one_line_errors(tmp_path, text, says):
    with pytest.raises(InputError) as err:
        st.parse_study(text, tmp_path / "s.toml")
    assert says in str(err.value) and "\n" not in str(err.value)


def test_a_bad_voxel_override_refuses_the_study_not_each_design(tmp_path):
    with pytest.raises(InputError, match="--voxel 0"):
        st.parse_study("[[case]]\nphantom_seed = 0\n", tmp_path / "s.toml", voxel=0.0)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bonescaffold")
    p.add_argument("-q", "--quiet", action="store_true")
    add_study_parser(p.add_subparsers(dest="command", required=True))
    return p


def test_study_init_writes_a_study_that_expands(tmp_path, capsys):
    path = tmp_path / "STUDY.toml"
    args = _parser().parse_args(["study", "init", str(path)])
    assert args.func(args) == 0
    text = path.read_text()
    assert text.startswith("# bonescaffold design study")
    designs = st.expand_study(st.load_study(path))
    assert len(designs) == 4 and all(d.refusal is None for d in designs)
    assert {d.recipe.porous["a"].architecture for d in designs} == {"gyroid", "bcc"}
    with pytest.raises(BonescaffoldError, match="already exists"):
        args.func(args)
    args = _parser().parse_args(["study", str(path)])
    with pytest.raises(ParameterError, match="--out"):
        args.func(args)


# the study on the cluster ----------------------------------------------------------------------
def test_every_design_is_a_row_in_every_table(study_run):
    study, out, res = study_run
    assert len(res.rows) == 6 and res.reused == []
    rows = _by_label(res.rows)
    assert set(rows) == {(c, k) for c in ("phantom", "scan") for k in CONFIGS}
    for (_, config), r in rows.items():
        want = "refused" if config == "thin" else "ok"
        assert r["outcome"] == want, r["reason"]
        assert (out / r["folder"] / st.DONE_NAME).is_file()
        if want == "ok":
            assert r["a.architecture"] == CONFIGS[config]["architecture"]
            assert 0.05 < r["a.porosity"] < 0.95 and r["a.pore_diameter_mean_mm"] > 1.0
            assert r["a.printable"] is True and r["a.triangles"] > 1000
            assert r["a.insertion_max_overlap_mm3"] == pytest.approx(0.0, abs=0.5)
            assert r["a.interconnectivity"] > 0.5 and r["a.min_thickness_mm"] > 0
            assert r["seconds"] > 0 and r["reason"] is None
    # what the porosity target solved, and the input's hash of the mesh case
    assert rows["phantom", "gyroid"]["a.solved.thickness"] >= 2 * VOXEL
    assert rows["phantom", "gyroid"]["a.porosity"] == pytest.approx(0.25, abs=0.05)
    assert rows["scan", "bcc"]["input_sha256"] == sha256_file(study.path.parent / "scan.stl")
    import pyarrow.parquet as pq

    table = pq.read_table(out / "results.parquet").to_pylist()
    assert [_deterministic(r) for r in table] == [
        _deterministic({c: r.get(c) for c in table[0]}) for r in res.rows
    ]
    with open(out / "results.csv", newline="") as fh:
        csv_rows = list(csv.DictReader(fh))
    assert [(r["case"], r["config"], r["outcome"]) for r in csv_rows] == [
        (r["case"], r["config"], r["outcome"]) for r in res.rows
    ]
    page = (out / "study.html").read_text()
    assert page.count("<tr class=") == 6 and "data:image/png;base64," in page
    assert "<script>" in page and 'src="http' not in page and 'href="http' not in page


def test_designs_are_the_bytes_of_serial_runs(study_run, inputs, tmp_path):
    _, out, res = study_run
    rows = _by_label(res.rows)
    for case in ("phantom", "scan"):
        for config in OK:
            recipe = _reference_recipe(inputs, case, config)
            path = tmp_path / f"{case}-{config}.toml"
            path.write_text(recipe_to_toml(recipe), encoding="utf-8")
            ref = tmp_path / f"{case}-{config}"
            assert main(["-q", "run", str(path), "--out", str(ref)]) == 0
            row = rows[case, config]
            assert row["design"] == st.recipe_digest(load_recipe(path))[: st.FOLDER_DIGITS]
            _assert_same_design(out / row["folder"], ref)


def test_a_refused_design_is_a_row_with_the_reason_run_gives(study_run, inputs, tmp_path, capsys):
    _, out, res = study_run
    row = _by_label(res.rows)["phantom", "thin"]
    path = tmp_path / "thin.toml"
    path.write_text(recipe_to_toml(_reference_recipe(inputs, "phantom", "thin")))
    capsys.readouterr()
    assert main(["-q", "run", str(path), "--out", str(tmp_path / "thin")]) == 2
    said = capsys.readouterr().err.strip().removeprefix("bonescaffold: error: ")
    assert row["reason"] == said and "strut diameter" in said
    # nothing but its row in its folder: no meshes of a refused design
    assert sorted(p.name for p in (out / row["folder"]).iterdir()) == [st.DONE_NAME]


def test_a_second_run_reuses_every_design(study_run):
    study, out, res = study_run
    before = {p: p.stat().st_mtime_ns for p in out.rglob(st.DONE_NAME)}
    again = st.run_study(
        study,
        out,
    )  # nothing to run: no cluster is started
    assert again.computed == [] and len(again.reused) == 6  # refusals are reused too
    assert [_deterministic(r) for r in again.rows] == [_deterministic(r) for r in res.rows]
    assert {p: p.stat().st_mtime_ns for p in out.rglob(st.DONE_NAME)} == before


_DRIVER = """
import argparse, sys
from bonescaffold.cli import add_study_parser

if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="bonescaffold")
    p.add_argument("-q", "--quiet", action="store_true")
    add_study_parser(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(sys.argv[1:])
    sys.exit(args.func(args))
"""


def test_an_interrupted_study_continues_with_what_is_missing(study_run, inputs, cluster, tmp_path):
    client, threads = cluster
    _, first_out, first = study_run
    folder = tmp_path / "in"
    folder.mkdir()
    study_file = _write_study(folder, PHANTOM_CASE)
    out = tmp_path / "out"
    script = tmp_path / "driver.py"
    script.write_text(_DRIVER)
    proc = subprocess.Popen(
        [sys.executable, str(script), "-q", "study", str(study_file), "--out", str(out),
         "--workers", "2"],
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 400
        while not list(out.glob(f"*/*/{st.DONE_NAME}")):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no design finished"
            time.sleep(0.1)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver, its scheduler and its workers at once
        proc.wait()
    done = {p.parent.relative_to(out).as_posix(): p.stat().st_mtime_ns
            for p in out.glob(f"*/*/{st.DONE_NAME}")}  # fmt: skip
    assert 1 <= len(done) < 3 and not (out / "results.csv").exists()
    res = st.run_study(
        st.load_study(study_file),
        out,
        client=client,
        threads=threads,
    )
    assert sorted(res.reused) == sorted(done)
    assert sorted(res.computed) == sorted({r["folder"] for r in res.rows} - set(done))
    assert {p.parent.relative_to(out).as_posix(): p.stat().st_mtime_ns
            for p in out.glob(f"*/*/{st.DONE_NAME}") if p.parent.relative_to(out).as_posix()
            in done} == done  # fmt: skip
    # the same rows and bytes as the uninterrupted study
    want = {k: v for k, v in _by_label(first.rows).items() if k[0] == "phantom"}
    got = _by_label(res.rows)
    assert {k: _deterministic(v) for k, v in got.items()} == {
        k: _deterministic(v) for k, v in want.items()
    }
    for key in (("phantom", c) for c in OK):
        _assert_same_design(out / got[key]["folder"], first_out / want[key]["folder"])
    assert not list(out.rglob(".staging-*")) and not list(out.rglob(".*.tmp"))


def test_a_worker_killed_mid_task_loses_nothing(study_run, cluster, tmp_path):
    client, threads = cluster
    study, first_out, first = study_run
    want = _by_label(first.rows)["phantom", "bcc"]
    design = next(d for d in st.expand_study(study) if d.folder == want["folder"])
    markers = tmp_path / "markers"
    markers.mkdir()
    workers_before = set(client.scheduler_info()["workers"])
    client.run(lambda: os.environ.__setitem__(st.CRASH_ENV, str(markers)))
    try:
        res = st.run_designs([design], tmp_path / "out", client=client, threads=threads,
                             )  # fmt: skip
    finally:
        client.run(lambda: os.environ.pop(st.CRASH_ENV, None))
    crashed = markers / f"{design.digest}.crashed"
    assert crashed.is_file(), "the first attempt did not end its worker"
    dead = int(crashed.read_text())
    with pytest.raises(ProcessLookupError):
        os.kill(dead, 0)
    (row,) = res.rows
    assert row["outcome"] == "ok", row["reason"]
    assert _deterministic(row) == _deterministic(want)
    _assert_same_design(tmp_path / "out" / row["folder"], first_out / want["folder"])
    # the nanny replaced the worker that died
    deadline = time.monotonic() + 60
    while len(client.scheduler_info()["workers"]) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    workers_after = set(client.scheduler_info()["workers"])
    assert len(workers_after) == 2 and workers_after != workers_before


def test_an_unexpected_error_is_a_row_and_is_tried_again_next_time(inputs, cluster, tmp_path):
    client, threads = cluster
    mesh = tmp_path / "gone.stl"
    mesh.write_bytes((inputs / "scan.stl").read_bytes())
    data = load_recipe(inputs / "scan.toml").model_dump(mode="json")
    data["input"] = {"mesh": "gone.stl"}
    (tmp_path / "gone.toml").write_text(recipe_to_toml(Recipe.model_validate(data)))
    path = tmp_path / "s.toml"
    bcc = '{ architecture = "bcc", cell_size = 8.0, strut_diameter = 2.0 }'
    path.write_text(f'[[case]]\nrecipe = "gone.toml"\n[grid]\n"porous.a" = [{bcc}]\n')
    designs = st.expand_study(st.load_study(path))
    mesh.unlink()  # the input goes away after the study was expanded
    out = tmp_path / "out"
    # through the scheduler's address, as `bonescaffold study --scheduler ADDRESS` connects
    res = st.run_designs(
        designs,
        out,
        scheduler=client.scheduler.address,
        retries=1,
    )
    (row,) = res.rows
    assert row["outcome"] == "error" and row["reason"].startswith("FileNotFoundError")
    assert "gone.stl" in row["reason"]
    assert not (out / designs[0].folder / st.DONE_NAME).exists()  # not recorded
    mesh.write_bytes((inputs / "scan.stl").read_bytes())  # back: the next run tries again
    res = st.run_designs(
        designs,
        out,
        client=client,
        threads=threads,
    )
    assert res.computed == [designs[0].folder] and res.rows[0]["outcome"] == "ok"


def test_a_design_whose_workers_keep_dying_is_an_error_row(study_run, tmp_path):
    import dask

    study, _, first = study_run
    want = _by_label(first.rows)["scan", "bcc"]
    design = next(d for d in st.expand_study(study) if d.folder == want["folder"])
    markers = tmp_path / "markers"
    markers.mkdir()
    # a scheduler that gives a task up after its first worker died
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with st.connect(workers=1) as (client, threads):
            client.run(lambda: os.environ.__setitem__(st.CRASH_ENV, str(markers)))
            res = st.run_designs([design], tmp_path / "out", client=client, threads=threads,
                                 )  # fmt: skip
    (row,) = res.rows
    assert (markers / f"{design.digest}.crashed").is_file()
    assert row["outcome"] == "error" and "died once" in row["reason"]
    assert (tmp_path / "out" / "results.csv").is_file()  # the study completed
