"""What one frame of the studio's scene costs in headless Chromium, by drawing setting.

Without a GPU, WebGL runs in software (SwiftShader) on the same cores as the engine, and a
frame that takes in a new mesh is most of an edit's "sent → painted" time. For the demo recipe
at 0.3 mm this opens the page once per setting, then sends body a's drawn mesh again three
times and records a Chromium trace meanwhile. It prints the median length of the page's
frame commits (the renderer waits there for the GPU process to draw and read back the frame)
and the median time from sending the mesh to the frame after it:

- the environment map on (viser's default, image-based lighting), as the studio drew before,
  or off with the studio's sky/ground fill light;
- the triangles drawn per mesh (the View tab's *detail drawn*);
- the device pixel ratio (viser's ``?fixedDpr=`` URL parameter; 1 is what the page uses).

    .venv/bin/python benchmarks/bench_app_frames.py [--voxel 0.3]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from bench_app import ARGS, MARK_FRAMES, _free_port, _painted_after, _wait

#: (label, environment map on, triangles per drawn mesh, device pixel ratio or None)
SETTINGS = (
    ("environment map, 50 k per mesh", True, 50_000, None),
    ("fill light, 50 k per mesh", False, 50_000, None),
    ("fill light, 15 k per mesh", False, 15_000, None),
    ("fill light, 25 k per mesh (default)", False, 25_000, None),
    ("fill light, 150 k per mesh", False, 150_000, None),
    ("fill light, 25 k per mesh, pixel ratio 0.5", False, 25_000, 0.5),
)
CATEGORIES = ["devtools.timeline", "disabled-by-default-devtools.timeline", "blink", "gpu"]


def _commits_ms(trace: Path) -> list[float]:
    """Durations (ms) of the renderer's frame commits longer than 20 ms in a Chromium trace."""
    events = json.loads(trace.read_text())["traceEvents"]
    return [
        e["dur"] / 1000.0
        for e in events
        if e.get("ph") == "X" and e.get("name") == "Commit" and e.get("dur", 0) > 20_000
    ]


def _lights(app, environment: bool) -> None:
    from bonescaffold.app.server import FILL_LIGHT

    scene = app.server.scene
    if environment:
        scene.configure_environment_map()
        scene.add_light_hemisphere("/fill", visible=False)
    else:
        scene.configure_environment_map(hdri=None)
        scene.add_light_hemisphere("/fill", **FILL_LIGHT)


def _resend(app, name: str) -> None:
    """Send the drawn mesh of node ``name`` again, as an edit of that body would."""
    import numpy as np

    view = app._drawn_meshes[name][2]
    node = app._nodes[name]
    app._nodes[name] = app.server.scene.add_mesh_simple(
        f"/{name}",
        view.vertices.astype(np.float32),
        view.faces.astype(np.uint32),
        color=(200, 120, 90),
        visible=node.visible,
    )  # fmt: skip (the studio holds the node's new handle: the old one is removed)


def _one_setting(app, browser, work: Path, label, environment, budget, dpr) -> tuple:
    """(label, median commit ms, frames traced, median sent → painted ms) of one setting."""
    _lights(app, environment)
    with app._draw_lock:
        app.studio.set_display_triangles(budget)
        app._redraw_views_now()
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.add_init_script(MARK_FRAMES)
    page.goto(app.url + ("" if dpr is None else f"?fixedDpr={dpr}"))
    _wait(lambda: _painted_after(page, 0, "/porous/a") is not None, 120, "the page")
    time.sleep(6)  # the first frames (shaders, textures) are not what is timed
    trace = work / "trace.json"
    browser.start_tracing(page=page, path=str(trace), categories=CATEGORIES)
    painted = []
    for _ in range(3):
        t = time.time() * 1000.0
        with app._draw_lock:
            _resend(app, "solid/a")
        _wait(lambda t=t: _painted_after(page, t - 1, "/solid/a") is not None, 60, "the paint")
        painted.append(_painted_after(page, t - 1, "/solid/a") - t)
        time.sleep(1.5)
    browser.stop_tracing()
    page.close()
    commits = _commits_ms(trace)
    commit = statistics.median(commits) if commits else float("nan")
    return label, commit, len(commits), statistics.median(painted)


def main() -> None:
    from playwright.sync_api import sync_playwright

    from bonescaffold.app.server import StudioApp
    from bonescaffold.app.studio import Studio
    from bonescaffold.workflow.demo import phantom_recipe
    from bonescaffold.workflow.recipe import recipe_to_toml

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--voxel", type=float, default=0.3)
    args = ap.parse_args()
    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "demo.toml").write_text(recipe_to_toml(phantom_recipe(voxel=args.voxel)))
        app = StudioApp(Studio.open(work, "demo.toml"), port=_free_port())
        try:
            _wait(lambda: app.studio.last is not None and app.worker.idle(0.01), 600, "design")
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=chromium, args=ARGS)
                for setting in SETTINGS:
                    rows.append(_one_setting(app, browser, work, *setting))
                browser.close()
        finally:
            app.stop()
    print(f"\nThe studio's frame in software WebGL (demo recipe, {args.voxel:g} mm, 1400 × 900)\n")
    print("| setting | frame commit, median (ms) | frames traced | sent → painted, median (ms) |")
    print("|---|---|---|---|")
    for label, commit, n, paint in rows:
        print(f"| {label} | {commit:.0f} | {n} | {paint:.0f} |")


if __name__ == "__main__":
    main()
