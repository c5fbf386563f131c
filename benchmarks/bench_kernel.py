"""Kernel benchmark on the phantom (375 k triangles) at voxel 0.4 / 0.3 / 0.2 mm.

Ours vs OpenVDB 10 (Debian's ``vdb_tool``, same meshes, same voxel and band, its own
``-verbose`` timings, so file reading is excluded on both sides). Each voxel size runs in a
fresh process so that the peak memory (max RSS) is that size's own.

Then the whole-process round trip, as a user runs it: ``bonescaffold remesh`` (read, mesh →
level set, level set → mesh, the exact printability check, write) against ``vdb_tool -read
-mesh2ls -ls2mesh -write`` (no check; binary PLY, as its meshes have quads, which STL cannot
hold), each a fresh process, alternating, wall-clock medians and each process's own peak
memory. ``vdb_tool`` comes from Debian's ``libopenvdb-tools``, installed here when missing
(as root, or with password-less sudo).

    .venv/bin/python benchmarks/bench_kernel.py [--voxels 0.4 0.3 0.2]
        [--round-trip-voxels 0.2] [--adaptivity 0 0.5] [--repeats 5] [--round-trip-only]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OPS = [
    "mesh -> level set",
    "union",
    "difference",
    "offset +0.5 mm",
    "level set -> mesh a=0",
    "level set -> mesh a=0.5",
    "check (a=0 mesh)",
]


def _median_time(fn, repeat: int = 3):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def run_ours(voxel: float, mesh_a: Path, mesh_b: Path) -> dict:
    from bonescaffold.kernel import composite, filter
    from bonescaffold.kernel.mesh_to_volume import mesh_to_levelset
    from bonescaffold.kernel.volume_to_mesh import levelset_to_mesh
    from bonescaffold.mesh.check import check_mesh
    from bonescaffold.mesh.io import read_mesh

    ma, mb = read_mesh(mesh_a), read_mesh(mesh_b)
    # warm the JIT on a coarse grid so that compile time is not counted
    warm = mesh_to_levelset(ma, 2.0)
    check_mesh(levelset_to_mesh(composite.union(warm, warm), adaptivity=0.5))
    res: dict = {}
    t, a = _median_time(lambda: mesh_to_levelset(ma, voxel))
    res["mesh -> level set"] = (t, int(np.prod(a.shape)))
    b = mesh_to_levelset(mb, voxel)
    t, u = _median_time(lambda: composite.union(a, b))
    res["union"] = (t, int(np.prod(u.shape)))
    t, d = _median_time(lambda: composite.difference(a, b))
    res["difference"] = (t, int(np.prod(d.shape)))
    t, o = _median_time(lambda: filter.offset(a, 0.5), repeat=1)
    res["offset +0.5 mm"] = (t, int(np.prod(o.shape)))
    t, m0 = _median_time(lambda: levelset_to_mesh(a, adaptivity=0.0))
    res["level set -> mesh a=0"] = (t, m0.n_faces)
    t, m5 = _median_time(lambda: levelset_to_mesh(a, adaptivity=0.5), repeat=1)
    res["level set -> mesh a=0.5"] = (t, m5.n_faces)
    t, rep = _median_time(lambda: check_mesh(m0), repeat=1)
    res["check (a=0 mesh)"] = (t, int(rep.printable))
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return res


def _parse_vdb_times(text: str) -> list[tuple[str, float]]:
    out = []
    for line in text.splitlines():
        m = re.match(r"^(.*?) \.\.\. completed in (.*)$", line.strip())
        if not m:
            continue
        ms = re.search(r"\(([\d.]+)ms\)", m.group(2)) or re.search(
            r"([\d.]+) milliseconds", m.group(2)
        )
        out.append((m.group(1).strip(), float(ms.group(1)) / 1000 if ms else float("nan")))
    return out


def run_openvdb(voxel: float, mesh_a: Path, mesh_b: Path) -> dict | None:
    exe = shutil.which("vdb_tool")
    if exe is None:
        return None
    radius = 0.5 / voxel
    cmd = [
        exe, "-verbose",
        "-read", str(mesh_a), "-mesh2ls", f"voxel={voxel}", "width=3",
        "-read", str(mesh_b), "-mesh2ls", f"voxel={voxel}", "width=3",
        "-union", "keep=1",
        "-difference", "vdb=1,2", "keep=1",
        "-dilate", f"radius={radius}", "vdb=2",
        "-ls2mesh", "adapt=0", "vdb=0", "keep=1",
        "-ls2mesh", "adapt=0.5", "vdb=0",
    ]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    times = _parse_vdb_times(p.stdout + p.stderr)
    get = [t for name, t in times if name != "Read geometry"]
    if len(get) < 7:
        return {"error": (p.stdout + p.stderr)[-400:]}
    return {
        "mesh -> level set": get[0],
        "union": get[2],
        "difference": get[3],
        "offset +0.5 mm": get[4],
        "level set -> mesh a=0": get[5],
        "level set -> mesh a=0.5": get[6],
    }


def ensure_vdb_tool() -> str | None:
    """The path of ``vdb_tool``, installing Debian's ``libopenvdb-tools`` if it is missing."""
    exe = shutil.which("vdb_tool")
    if exe is not None or shutil.which("apt-get") is None:
        return exe
    sudo = [] if os.geteuid() == 0 else ["sudo", "-n"]
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    install = ["apt-get", "install", "-y", "-q", "libopenvdb-tools"]
    for cmd in (["apt-get", "update", "-q"], install):
        if subprocess.run(sudo + cmd, capture_output=True, env=env).returncode != 0:
            return None
    return shutil.which("vdb_tool")


def _timed_process(cmd: list[str]) -> tuple[float, float]:
    """Wall-clock seconds and peak memory (MB, max RSS) of one process; it must succeed."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    err = p.stderr.read().decode(errors="replace") if p.stderr else ""
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {err[-400:]}")
    return wall, usage.ru_maxrss / 1024


def round_trip(src: Path, voxel: float, adaptivity: float, repeats: int, vdb: str | None):
    """Medians (seconds, MB) of the whole-process remesh, ours and OpenVDB's, alternating."""
    out = src.with_name(f"rt_{voxel}_{adaptivity}")
    ours = [
        str(Path(sys.executable).with_name("bonescaffold")), "-q", "remesh", str(src),
        f"{out}_ours.stl", "--voxel", str(voxel), "--adaptivity", str(adaptivity),
    ]  # fmt: skip
    theirs = [
        vdb or "vdb_tool",
        "-read",
        str(src),
        "-mesh2ls",
        f"voxel={voxel}",
        "width=3",
        "-ls2mesh",
        f"adapt={adaptivity:g}",
        "-write",
        f"{out}_vdb.ply",
    ]  # fmt: skip  (binary PLY: vdb_tool's meshes have quads, which STL cannot hold)
    runs: dict[str, list[tuple[float, float]]] = {"ours": [], "openvdb": []}
    _timed_process(ours)  # a first run loads the kernels' cache from disk into the page cache
    for _ in range(repeats):
        runs["ours"].append(_timed_process(ours))
        if vdb:
            runs["openvdb"].append(_timed_process(theirs))
    return {
        k: (statistics.median(t for t, _ in v), max(m for _, m in v)) if v else None
        for k, v in runs.items()
    }


def print_round_trips(src: Path, voxels, adaptivities, repeats: int) -> None:
    vdb = ensure_vdb_tool()
    print(
        f"\nWhole-process remesh of the phantom, read to written file, median of {repeats} "
        f"alternating runs (OpenVDB: {vdb or 'absent'})\n"
    )
    print("| voxel | adaptivity | ours (s) | OpenVDB (s) | ours / OpenVDB | ours peak MB | "
          "OpenVDB peak MB |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for h in voxels:
        for a in adaptivities:
            r = round_trip(src, h, a, repeats, vdb)
            (to, mo), theirs = r["ours"], r["openvdb"]
            tv, mv = theirs if theirs else (float("nan"), float("nan"))
            print(f"| {h} | {a} | {to:.2f} | {tv:.2f} | {to / tv:.2f} | {mo:.0f} | {mv:.0f} |")


def one(voxel: float, mesh_a: Path, mesh_b: Path) -> None:
    print(
        json.dumps(
            {"ours": run_ours(voxel, mesh_a, mesh_b), "openvdb": run_openvdb(voxel, mesh_a, mesh_b)}
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.4, 0.3, 0.2])
    ap.add_argument("--round-trip-voxels", type=float, nargs="+", default=[0.2])
    ap.add_argument("--adaptivity", type=float, nargs="+", default=[0.0, 0.5])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--round-trip-only", action="store_true")
    ap.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--meshes", nargs=2, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one is not None:
        one(args.one, Path(args.meshes[0]), Path(args.meshes[1]))
        return
    from bonescaffold.cases.phantom import malunited_femur
    from bonescaffold.mesh.core import Mesh
    from bonescaffold.mesh.io import write_stl

    tmp = Path(tempfile.mkdtemp(prefix="bench_kernel_"))
    m = malunited_femur(seed=0).mesh()
    a, b = tmp / "phantom.stl", tmp / "phantom_shifted.stl"
    write_stl(m, a)
    write_stl(Mesh(m.vertices + [4.0, 3.0, 20.0], m.faces), b)
    ensure_vdb_tool()
    print(f"phantom mesh: {m.n_faces:,} triangles; OpenVDB: {shutil.which('vdb_tool') or 'absent'}")
    if args.round_trip_only:
        print_round_trips(a, args.round_trip_voxels, args.adaptivity, args.repeats)
        shutil.rmtree(tmp)
        return
    rows = []
    for h in args.voxels:
        p = subprocess.run(
            [sys.executable, __file__, "--one", str(h), "--meshes", str(a), str(b)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        r = json.loads(p.stdout.strip().splitlines()[-1])
        for op in OPS:
            t, n = r["ours"][op]
            ov = (r["openvdb"] or {}).get(op)
            ratio = f"{t / ov:.2f}" if isinstance(ov, float) and ov > 0 else "-"
            ovs = f"{ov:.3f}" if isinstance(ov, float) else "-"
            rows.append(
                (h, op, f"{t:.3f}", ovs, ratio, f"{n:,}", f"{r['ours']['peak_rss_mb']:.0f}")
            )
    head = (
        "voxel mm",
        "operation",
        "ours s",
        "OpenVDB s",
        "ours/OpenVDB",
        "voxels|faces",
        "peak MB",
    )
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=True)]
    fmt = "| " + " | ".join(f"{{:<{w}}}" for w in widths) + " |"
    print(fmt.format(*head))
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for row in rows:
        print(fmt.format(*row))
    print_round_trips(a, args.round_trip_voxels, args.adaptivity, args.repeats)
    shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
