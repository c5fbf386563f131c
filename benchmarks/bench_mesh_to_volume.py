"""Benchmark: mesh → level set on a bumpy tube (~372 k triangles), optionally against OpenVDB.

Run: ``.venv/bin/python benchmarks/bench_mesh_to_volume.py [--voxels 0.4 0.3 0.2] [--no-vdb]``.
Prints, per voxel size: wall time (median and min of ``--repeats`` runs after one warm-up
that also compiles) and CPU time (all threads), the active band voxels (|value| < band),
total voxels, peak traced memory (numpy allocations), the volume error of the level set
(smoothed Heaviside) against the mesh, and the same timings for OpenVDB 10's
``FloatGrid.createLevelSetFromPolygons`` on the same arrays (Debian's ``/usr/bin/python3``
with ``pyopenvdb``, in a subprocess; arrays passed as .npy files) with our time ÷ theirs.
The load average is printed because the machine may be shared: compare minima then.

A second table (skip it with ``--no-box``) compares the whole-mesh field cropped to a box
(``mesh_to_levelset`` then ``resize``, what the workflow did before) with the sub-box mode
(``mesh_to_levelset(..., box=...)``, what it does now) at ``--box-voxel`` (0.2 mm): the phantom
femur with the workflow's keep box (ROI cylinder (0, 0, 48)–(0, 0, 112), radius 27 mm, plus the
15 mm margin) and the packaged tibia (a long bone, ~335 mm) with a 60 mm box in its middle (its
section there, all of it). Times are wall seconds (median and min of ``--repeats`` after a
warm-up, the two interleaved), peaks are traced numpy memory of one run; "same" checks that
the two agree bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from bonescaffold.kernel import measure
from bonescaffold.kernel.levelset import DEFAULT_BAND_VOXELS, index_box, resize
from bonescaffold.kernel.mesh_to_volume import mesh_to_levelset
from bonescaffold.mesh.core import Mesh

R_OUT, R_IN, LENGTH = 15.0, 10.0, 100.0
N_THETA, N_Z, N_R = 480, 180, 14  # 4·480·180 + 4·480·14 = 372,480 triangles
VDB_PYTHON = "/usr/bin/python3"


def _bump(theta: np.ndarray, z: np.ndarray, seed: int) -> np.ndarray:
    """Smooth radial noise (mm): a few random waves around and along the tube."""
    rng = np.random.default_rng(seed)
    out = np.zeros(np.broadcast(theta, z).shape)
    for _ in range(12):
        m = rng.integers(1, 9)
        kz = rng.uniform(0.02, 0.25)
        phase = rng.uniform(0, 2 * np.pi)
        out += rng.uniform(0.05, 0.25) * np.sin(m * theta + kz * z + phase)
    return out


def bumpy_tube(seed: int = 0) -> Mesh:
    """Closed, outward-oriented tube: outer/inner walls with radial bumps and annular caps."""
    th = np.linspace(0.0, 2 * np.pi, N_THETA, endpoint=False)
    zs = np.linspace(-LENGTH / 2, LENGTH / 2, N_Z + 1)
    rs = np.linspace(0.0, 1.0, N_R + 1)
    T, Z = np.meshgrid(th, zs, indexing="ij")  # (N_THETA, N_Z + 1)
    r_out = R_OUT + _bump(T, Z, seed)
    r_in = R_IN + _bump(T, Z, seed + 1)
    # vertex rings: outer wall, inner wall, then cap interiors (between the walls)
    outer = np.stack([r_out * np.cos(T), r_out * np.sin(T), Z], axis=-1)
    inner = np.stack([r_in * np.cos(T), r_in * np.sin(T), Z], axis=-1)
    verts = [outer.reshape(-1, 3), inner.reshape(-1, 3)]
    n_wall = N_THETA * (N_Z + 1)

    def wall_id(w: int, it, iz):
        return w * n_wall + (it % N_THETA) * (N_Z + 1) + iz

    faces = []
    it, iz = np.meshgrid(np.arange(N_THETA), np.arange(N_Z), indexing="ij")
    it, iz = it.ravel(), iz.ravel()
    for w, sgn in ((0, 1), (1, -1)):
        a, b = wall_id(w, it, iz), wall_id(w, it + 1, iz)
        c, d = wall_id(w, it + 1, iz + 1), wall_id(w, it, iz + 1)
        q = np.stack([np.stack([a, b, c], 1), np.stack([a, c, d], 1)], 1).reshape(-1, 3)
        faces.append(q if sgn > 0 else q[:, ::-1])
    base = 2 * n_wall
    for iz_cap, up in ((0, False), (N_Z, True)):
        ro, ri = r_out[:, iz_cap], r_in[:, iz_cap]
        rad = ri[:, None] + (ro - ri)[:, None] * rs[None, 1:-1]  # (N_THETA, N_R - 1)
        ring = np.stack(
            [rad * np.cos(th)[:, None], rad * np.sin(th)[:, None], np.full_like(rad, zs[iz_cap])],
            axis=-1,
        )
        verts.append(ring.reshape(-1, 3))

        def cap_id(it_, ir_, base=base, iz_cap=iz_cap):
            it_ = it_ % N_THETA
            return np.where(
                ir_ == 0,
                wall_id(1, it_, iz_cap),
                np.where(ir_ == N_R, wall_id(0, it_, iz_cap), base + it_ * (N_R - 1) + ir_ - 1),
            )

        jt, jr = np.meshgrid(np.arange(N_THETA), np.arange(N_R), indexing="ij")
        jt, jr = jt.ravel(), jr.ravel()
        a, b = cap_id(jt, jr), cap_id(jt + 1, jr)
        c, d = cap_id(jt + 1, jr + 1), cap_id(jt, jr + 1)
        q = np.stack([np.stack([a, d, c], 1), np.stack([a, c, b], 1)], 1).reshape(-1, 3)
        faces.append(q if up else q[:, ::-1])
        base += N_THETA * (N_R - 1)
    return Mesh(np.concatenate(verts), np.concatenate(faces), "bumpy tube")


def _timed(fn, repeats: int) -> tuple[object, dict]:
    """Run ``fn`` ``repeats`` times: (last result, wall median/min and CPU median in s)."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return out, dict(t=statistics.median(wall), t_min=min(wall), cpu=statistics.median(cpu))


def _ours(mesh: Mesh, h: float, repeats: int) -> dict:
    mesh_to_levelset(mesh, h)  # warm-up (JIT compile or cache load)
    ls, r = _timed(lambda: mesh_to_levelset(mesh, h), repeats)
    tracemalloc.start()
    mesh_to_levelset(mesh, h)
    r["peak"] = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    r["vol"] = measure.volume(ls)
    r["active"] = int((np.abs(ls.values) < ls.band).sum())
    r["total"] = ls.values.size
    return r


def _box_cases(h: float) -> list[tuple[str, Mesh, tuple[np.ndarray, tuple[int, int, int]]]]:
    """(name, mesh, keep box) of the sub-box comparison at voxel ``h``."""
    from bonescaffold.cases.defect import load_tibia
    from bonescaffold.cases.phantom import malunited_femur
    from bonescaffold.design.frame import Cylinder
    from bonescaffold.workflow.stages import BONE_MARGIN_MM

    pad = DEFAULT_BAND_VOXELS * h + h
    femur = malunited_femur(seed=0).mesh()
    lo, hi = Cylinder(p0=(0, 0, 48), p1=(0, 0, 112), radius=27.0).bounds()
    femur_box = index_box(lo - BONE_MARGIN_MM, hi + BONE_MARGIN_MM, h, pad_mm=pad)
    tibia = load_tibia()
    v = tibia.vertices
    zm = 0.5 * (v[:, 2].min() + v[:, 2].max())
    sec = v[np.abs(v[:, 2] - zm) <= 30.0]
    lo = np.r_[sec[:, :2].min(axis=0), zm - 30.0]
    hi = np.r_[sec[:, :2].max(axis=0), zm + 30.0]
    return [
        ("phantom femur, workflow keep box", femur, femur_box),
        ("tibia, 60 mm box in the middle", tibia, index_box(lo, hi, h, pad_mm=pad)),
    ]


def _peak(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _box_table(h: float, repeats: int) -> None:
    print(f"\nsub-box vs whole mesh then crop, voxel {h} mm")
    print(
        f"{'case':34} {'mesh tris':>9} {'whole vox':>11} {'box vox':>11} | "
        f"{'crop s':>7} {'min s':>6} {'peak MiB':>8} | {'box s':>6} {'min s':>6} "
        f"{'peak MiB':>8} | {'speed-up':>8} {'mem ÷':>6} {'same':>4}"
    )
    for name, mesh, (offset, shape) in _box_cases(h):

        def crop(mesh=mesh, offset=offset, shape=shape):
            return resize(mesh_to_levelset(mesh, h), offset, shape)

        def box(mesh=mesh, offset=offset, shape=shape):
            return mesh_to_levelset(mesh, h, box=(offset, shape))

        box()  # warm-up (JIT compile or cache load)
        rc, rb = {}, {}
        for _ in range(repeats):  # interleaved: a change of the machine's load hits both
            ref, r = _timed(crop, 1)
            del ref
            for k, x in r.items():
                rc.setdefault(k, []).append(x)
            ours, r = _timed(box, 1)
            del ours
            for k, x in r.items():
                rb.setdefault(k, []).append(x)
        rc = dict(t=statistics.median(rc["t"]), t_min=min(rc["t_min"]))
        rb = dict(t=statistics.median(rb["t"]), t_min=min(rb["t_min"]))
        ref, ours = crop(), box()
        same = np.array_equal(ref.values.view(np.uint32), ours.values.view(np.uint32))
        del ref, ours
        pc, pb = _peak(crop), _peak(box)
        _, whole_shape = index_box(*mesh.bounds, h, pad_mm=DEFAULT_BAND_VOXELS * h + h)
        n_whole = int(np.prod(whole_shape))
        print(
            f"{name:34} {mesh.n_faces:9,} {n_whole:11,} {int(np.prod(shape)):11,} | "
            f"{rc['t']:7.3f} {rc['t_min']:6.3f} {pc / 2**20:8.0f} | {rb['t']:6.3f} "
            f"{rb['t_min']:6.3f} {pb / 2**20:8.0f} | {rc['t_min'] / rb['t_min']:8.1f} "
            f"{pc / pb:6.1f} {'yes' if same else 'NO':>4}",
            flush=True,
        )


_VDB_SCRIPT = r"""
import json, statistics, sys, time
import numpy as np, pyopenvdb as vdb
pts = np.load(sys.argv[1]).astype(np.float32)
tri = np.load(sys.argv[2]).astype(np.int32)
repeats = int(sys.argv[3])
out = {}
for h in map(float, sys.argv[4:]):
    xf = vdb.createLinearTransform(voxelSize=h)
    vdb.FloatGrid.createLevelSetFromPolygons(pts, triangles=tri, transform=xf, halfWidth=3)
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        g = vdb.FloatGrid.createLevelSetFromPolygons(pts, triangles=tri, transform=xf, halfWidth=3)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    out[str(h)] = dict(t=statistics.median(wall), t_min=min(wall), cpu=statistics.median(cpu),
                       active=g.activeVoxelCount())
print(json.dumps(out))
"""


def _openvdb(mesh: Mesh, voxels: list[float], repeats: int) -> dict | None:
    """OpenVDB's timings on the same arrays, or None when ``pyopenvdb`` is not installed."""
    try:
        subprocess.run([VDB_PYTHON, "-c", "import pyopenvdb"], check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    with tempfile.TemporaryDirectory() as tmp:
        p, f = Path(tmp, "points.npy"), Path(tmp, "faces.npy")
        np.save(p, mesh.vertices)
        np.save(f, mesh.faces)
        run = subprocess.run(
            [VDB_PYTHON, "-c", _VDB_SCRIPT, str(p), str(f), str(repeats), *map(str, voxels)],
            check=True,
            capture_output=True,
            text=True,
        )
    return json.loads(run.stdout)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.4, 0.3, 0.2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-vdb", action="store_true")
    ap.add_argument("--no-box", action="store_true", help="skip the sub-box comparison")
    ap.add_argument("--box-voxel", type=float, default=0.2)
    args = ap.parse_args(argv)
    mesh = bumpy_tube()
    print(f"{mesh.name}: {mesh.n_faces:,} triangles, mesh volume {mesh.volume:,.1f} mm³")
    print(f"{os.cpu_count()} CPUs, load average at start {os.getloadavg()[0]:.2f}")
    vdb = None if args.no_vdb else _openvdb(mesh, args.voxels, args.repeats)
    if vdb is None and not args.no_vdb:
        print("(pyopenvdb not available: no comparison)")
    head = (
        f"{'voxel':>6} {'time s':>7} {'min s':>6} {'cpu s':>6} {'band vox':>10} {'total vox':>11}"
    )
    head += f" {'peak MiB':>8} {'vol err':>8}"
    if vdb:
        head += f" | {'vdb s':>6} {'min s':>6} {'cpu s':>6} {'vdb band':>10} {'ours/vdb':>8}"
    print(head)
    for h in args.voxels:
        r = _ours(mesh, h, args.repeats)
        row = (
            f"{h:6.2f} {r['t']:7.3f} {r['t_min']:6.3f} {r['cpu']:6.3f} {r['active']:10,} "
            f"{r['total']:11,} {r['peak'] / 2**20:8.0f} {r['vol'] / mesh.volume - 1:8.2%}"
        )
        if vdb:
            v = vdb[str(h)]
            row += (
                f" | {v['t']:6.3f} {v['t_min']:6.3f} {v['cpu']:6.3f} {v['active']:10,} "
                f"{r['t'] / v['t']:8.2f}"
            )
        print(row, flush=True)
    if not args.no_box:
        _box_table(args.box_voxel, args.repeats)


if __name__ == "__main__":
    main()
