"""`bonescaffold run` under faults: killed with SIGKILL at any stage, torn cache entries, a
full disk. Whatever happens, the previous outputs stay as they were until a complete new set
replaces them, and a run after the fault writes exactly the bytes of an uninterrupted run."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import resource
import select
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from bonescaffold.atomic import STAGING_PREFIX, atomic_open, remove_stale
from bonescaffold.cli import main
from bonescaffold.workflow.graph import CACHE_MAGIC, CACHE_TRAILER

CLI = [sys.executable, "-m", "bonescaffold.cli"]
TIMEOUT_S = 600  # the first run in a fresh environment also compiles the Numba kernels


@dataclass
class Result:
    returncode: int
    stderr: str


def _run(recipe: Path, out: Path) -> Result:
    """``bonescaffold run RECIPE --out OUT`` in this process (only a run to be killed needs a
    process of its own; this one saves the imports)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["run", str(recipe), "--out", str(out)])
    return Result(code, err.getvalue())


@pytest.fixture(scope="module")
def recipe(tmp_path_factory) -> Path:
    """The one-body phantom recipe made cheap: 0.5 mm, one flange, a small Voronoi."""
    path = tmp_path_factory.mktemp("recipe") / "case.toml"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["recipe", "init", str(path), "--one-body"]) == 0
    text = path.read_text()
    for key, value in (("voxel", "0.5"), ("n_layers", "12"), ("n_random", "400"),
                       ("n_surface", "200")):  # fmt: skip
        text, n = re.subn(rf"^{key} = \S+", f"{key} = {value}", text, flags=re.M)
        assert n == 1, key
    head, first, *more = text.split("[[flange]]")
    assert more, "the example recipe has two flanges"
    text = head + "[[flange]]" + first + more[-1][more[-1].index("[porous.a]") :]
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def reference(recipe, tmp_path_factory) -> Path:
    """An uninterrupted run into a fresh folder."""
    out = tmp_path_factory.mktemp("reference") / "out"
    r = _run(recipe, out)
    assert r.returncode == 0, r.stderr
    return out


def _files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` but the stage cache, hidden ones included, by path."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.relative_to(folder).parts[0] != ".cache"
    }


def _comparable(files: dict[str, bytes]) -> dict[str, bytes]:
    """The files with the stage timings (which vary run to run) taken out of the report."""
    out = dict(files)
    if "report.json" in out:
        doc = json.loads(out["report.json"])
        doc.pop("timings_s")
        out["report.json"] = json.dumps(doc, sort_keys=True).encode()
    if "report.html" in out:
        html, n = re.subn(
            rb"<h2>Timings</h2><table>.*?</table>", b"", out["report.html"], flags=re.S
        )
        assert n == 1
        out["report.html"] = html
    return out


def _leftovers(out: Path) -> list[str]:
    """Staging folders and temporaries in ``out`` and its stage cache."""
    found = [p.name for p in out.iterdir() if p.name.startswith(STAGING_PREFIX)]
    for folder in (out, out / ".cache", out / "sections"):
        if folder.is_dir():
            found += [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]
    return found


def _previous_outputs(out: Path, reference: Path) -> dict[str, bytes]:
    """Fill ``out`` with a stand-in for an earlier run's outputs: the same names with other
    contents, plus a file of the user's that no run writes."""
    for rel in _files(reference):
        p = out / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(f"previous run: {rel}\n".encode())
    (out / "notes.txt").write_text("the surgeon's notes\n")
    return _files(out)


def _kill_at(cmd: list[str], stage: str) -> str:
    """Start ``cmd``, SIGKILL it as soon as it announces ``stage`` on stderr; its stderr."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen, mark = b"", f"  {stage} ...".encode()
    deadline = time.monotonic() + TIMEOUT_S
    try:
        while mark not in seen:
            left = deadline - time.monotonic()
            assert left > 0, f"no {stage!r} after {TIMEOUT_S} s:\n{seen.decode()}"
            if select.select([proc.stderr], [], [], left)[0]:
                chunk = os.read(proc.stderr.fileno(), 65536)
                assert chunk, f"exited ({proc.wait()}) before {stage!r}:\n{seen.decode()}"
                seen += chunk
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    return seen.decode()


# ---------------------------------------------------------------------------------------------
# SIGKILL
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "stage",
    [
        "envelope",  # computing: the bone and its sections are cached, the rest is not
        "check_porous_mesh_a",  # writing the outputs: two meshes are written, the rest not
    ],
)
def test_sigkill_then_rerun_writes_the_bytes_of_an_uninterrupted_run(
    stage, recipe, reference, tmp_path
):
    out = tmp_path / "out"
    previous = _previous_outputs(out, reference)
    if stage.startswith("check_"):  # an earlier run cached all but this stage: get there fast
        shutil.copytree(reference / ".cache", out / ".cache")
        (entry,) = (out / ".cache").glob(f"{stage}-*.pkl")
        entry.unlink()
    _kill_at([*CLI, "run", str(recipe), "--out", str(out)], stage)
    staging = [p for p in out.iterdir() if p.name.startswith(STAGING_PREFIX)]
    assert len(staging) == 1  # the killed run had begun writing, into its staging folder
    if stage.startswith("check_"):
        assert (staging[0] / "bone.stl").stat().st_size > 0
    # nothing it wrote reached the outputs: they are the previous run's, byte for byte
    assert {k: v for k, v in _files(out).items() if not k.startswith(STAGING_PREFIX)} == previous

    r = _run(recipe, out)
    assert r.returncode == 0, r.stderr
    assert "  bone_mesh ..." not in r.stderr  # what is in the cache is reused
    assert _leftovers(out) == []
    got = _files(out)
    assert got.pop("notes.txt") == previous["notes.txt"]
    assert _comparable(got) == _comparable(_files(reference))


# ---------------------------------------------------------------------------------------------
# torn and stale cache entries
# ---------------------------------------------------------------------------------------------


def test_torn_cache_entries_are_recomputed_and_stale_temporaries_removed(
    recipe, reference, tmp_path
):
    out = tmp_path / "out"
    cache = out / ".cache"
    shutil.copytree(reference / ".cache", cache)

    def entry(stage: str) -> Path:
        (path,) = cache.glob(f"{stage}-*.pkl")
        return path

    size = {s: entry(s).stat().st_size for s in ("bone", "solids", "insertion")}
    with open(entry("bone"), "r+b") as fh:  # killed mid-write on a file system that lost it
        fh.truncate(size["bone"] // 2)
    data = bytearray(entry("solids").read_bytes())  # one flipped bit in the payload
    data[len(data) // 2] ^= 0x10
    entry("solids").write_bytes(bytes(data))
    junk = b"not a pickle"  # well framed, checksum right, but no longer unpickles
    entry("insertion").write_bytes(
        CACHE_MAGIC + junk + CACHE_TRAILER.pack(len(junk), hashlib.sha256(junk).digest())
    )
    (cache / ".bone_out_mesh-0123.pkl.abcd1234.tmp").write_bytes(b"\x80\x05 torn")
    (out / f"{STAGING_PREFIX}abcd1234").mkdir()
    (out / f"{STAGING_PREFIX}abcd1234" / "bone.stl").write_bytes(b"half a mesh")

    r = _run(recipe, out)
    assert r.returncode == 0, r.stderr
    ran = set(re.findall(r"^  (\w+) \.\.\.", r.stderr, re.M))
    assert {"bone", "solids", "insertion"} <= ran  # the damaged entries were misses
    assert not ran & {"bone_mesh", "bodies", "solid_a", "porous_a"}  # the intact ones hits
    assert _leftovers(out) == []
    assert {s: entry(s).stat().st_size for s in size} == size  # rewritten whole
    assert _comparable(_files(out)) == _comparable(_files(reference))


def test_remove_stale_keeps_what_a_live_writer_holds(tmp_path):
    stale = tmp_path / ".a.stl.k3j4h5g6.tmp"
    stale.write_bytes(b"from a killed run")
    mine = tmp_path / ".notes.tmp"  # not a name atomic_open makes
    mine.write_bytes(b"user data")
    with atomic_open(tmp_path / "b.stl") as fh:
        fh.write(b"being written")
        (live,) = tmp_path.glob(".b.stl.*.tmp")
        assert remove_stale(tmp_path) == [stale.name]
        assert live.exists()  # locked by this writer
    assert (tmp_path / "b.stl").read_bytes() == b"being written"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".notes.tmp", "b.stl"]


# ---------------------------------------------------------------------------------------------
# full disk
# ---------------------------------------------------------------------------------------------


def _prepare(out: Path, reference: Path, cache: Path) -> dict[str, bytes]:
    """``out`` holds a successful run's outputs; its stage cache is ``cache`` (a link)."""
    shutil.copytree(reference, out, ignore=shutil.ignore_patterns(".cache"))
    shutil.copytree(reference / ".cache", cache)
    (out / ".cache").symlink_to(cache)
    return _files(out)


def _one_error_line(r: Result) -> str:
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(lines) == 1 and r.stderr.rstrip().endswith(lines[0]), r.stderr
    return lines[0]


def test_full_disk_is_one_line_and_keeps_the_previous_outputs(recipe, reference, tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    # room for the previous outputs and the new bone.stl (the first output written), not the
    # next one: replacing the files one by one would fit, a complete second set does not
    files = _files(reference)
    kb = {k: -(-len(v) // 4096) * 4 for k, v in files.items()}  # tmpfs takes 4 kB pages
    need_kb = sum(kb.values()) + kb["bone.stl"] + 512
    assert kb["solid_a.stl"] > 512 + 64
    m = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={need_kb}k", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if m.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({m.stderr.strip()}); see the RLIMIT_FSIZE test")
    try:
        out = mnt / "out"
        previous = _prepare(out, reference, tmp_path / "cache")
        line = _one_error_line(_run(recipe, out))
        assert re.fullmatch(
            rf"bonescaffold: error: {re.escape(str(out))}: no space left on device while "
            r"writing solid_a\.stl: free \d+\.\d MB; free some space or write to another folder",
            line,
        ), line
        assert _files(out) == previous  # bone.stl, already written, was not moved in
        assert _leftovers(out) == []

        # no stage cache either: the first stage's entry does not fit
        (bone_mesh,) = (tmp_path / "cache").glob("bone_mesh-*.pkl")
        assert bone_mesh.stat().st_size > 2**10 * (kb["bone.stl"] + 512)
        (out / ".cache").unlink()
        line = _one_error_line(_run(recipe, out))
        assert re.fullmatch(
            rf"bonescaffold: error: {re.escape(str(out))}: no space left on device while "
            r"writing \.cache/bone_mesh-\w+\.pkl \(stage cache\): free \d+\.\d MB; free some "
            r"space or write to another folder, or run without the stage cache \(--no-cache\)",
            line,
        ), line
        assert _files(out) == previous
        assert _leftovers(out) == [] and list((out / ".cache").iterdir()) == []
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@contextlib.contextmanager
def _file_size_limit(nbytes: int):
    """RLIMIT_FSIZE on this process: a write past it fails with EFBIG (SIGXFSZ ignored)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, handler)


def test_file_size_limit_is_one_line_and_keeps_the_previous_outputs(recipe, reference, tmp_path):
    """Where no tmpfs can be mounted this is the full disk: a 1 MB file size limit."""
    out = tmp_path / "out"
    previous = _prepare(out, reference, tmp_path / "cache")
    with _file_size_limit(2**20):
        r = _run(recipe, out)
    line = _one_error_line(r)
    assert line == (
        f"bonescaffold: error: {out}: file too large while writing bone.stl: the file size "
        "limit (ulimit -f) is 1.0 MB; raise the limit"
    )
    assert _files(out) == previous
    assert _leftovers(out) == []
