"""The studio's latency as the surgeon sees it, in headless Chromium (Playwright).

For the demo recipe (the phantom, two bodies, porous) at each voxel size:

- **first page**: from the server being up (the browser already open, as the engineer's
  would be) to the first frame painted after the bone's mesh (375 k triangles, drawn within
  the display budget) arrived in the browser, while the first design computes;
- **edits**: from letting go of a control (its value typed into its number box, as
  the page sees it)
  to the first frame painted
  after the edited body's final mesh arrived; beside it the engine's own time to that mesh
  and the time until the whole design (porous bodies, evaluation) is on screen, so that the
  transport and drawing cost is visible.

The page marks every mesh message on arrival (``Date.now()``, as viser's WebSocket worker
hands it over) and the end of the second animation frame after it, when three.js has drawn
it. Times
are medians over ``--reps`` edits, each with a different value.

    .venv/bin/python benchmarks/bench_app.py [--voxels 0.3 0.2] [--reps 3] [--detail 25000 0]
        [--paint-s 0.3 0]

``--detail``: the display budgets compared (triangles per drawn mesh, 0: full detail).
``--paint-s``: the paint windows compared (seconds the engine leaves the browser after sending
the edited bodies, before the rest of the design; 0: none). The machine check of
``machine.py`` is printed from before and after the runs.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import tempfile
import time
from pathlib import Path

#: marks each message's arrival and, for a mesh-sized one, when the frame after it was drawn
MARK_FRAMES = """
(() => {
  // viser receives its WebSocket in a worker, which posts the decoded messages to the page
  const Native = window.Worker;
  window.__frames = [];
  window.Worker = function(...args) {
    const w = new Native(...args);
    w.addEventListener('message', (e) => {
      for (const m of (e.data && e.data.messages) || []) {
        if (!m || !m.type || !String(m.type).includes('Mesh')) continue;
        const rec = [Date.now(), String(m.name || ''), null];
        window.__frames.push(rec);
        requestAnimationFrame(() => requestAnimationFrame(() => { rec[2] = Date.now(); }));
      }
    });
    return w;
  };
  window.Worker.prototype = Native.prototype;
  // the moment a value is let go of: typed into a control's number box (or Enter there)
  window.__released = [];
  window.addEventListener('input', () => window.__released.push(Date.now()), true);
  window.addEventListener('keydown', (e) => {
    if (e.key === 'Enter') window.__released.push(Date.now());
  }, true);
})();
"""
ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout: float, what: str) -> None:
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout:
            raise SystemExit(f"bench_app: timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.01)


def _painted_after(page, t_ms: float, node: str) -> float | None:
    """When (epoch ms) the frame was drawn that first showed a mesh for scene node ``node``
    (``/bone``, ``/solid/a``, …) received at or after ``t_ms``."""
    for arrived, name, painted in page.evaluate("window.__frames"):
        if arrived >= t_ms and name == node and painted is not None:
            return painted
    return None


def _number_box(page, aria_max: str, nth: int = 0):
    thumb = page.locator(f'[role=slider][aria-valuemax="{aria_max}"]').nth(nth)
    return thumb.locator(
        "xpath=ancestor::div[.//input[not(@type='hidden')]][1]//input[not(@type='hidden')]"
    ).first


def _one_edit(app, page, aria: str, nth: int, key: str, step: float):
    """One edit entered in a control's number box, in seconds: until on screen (``seen``),
    from the edit's arrival at the server to the body's mesh sent (``server``: the draft, the
    rest, the design), from sent to painted (``paint``), the engine's own time to the mesh
    (``engine``) and to the whole design (``whole``)."""
    from bonescaffold.workflow.recipe_keys import get_key

    box = _number_box(page, aria, nth)
    value = round(get_key(app.studio.recipe, key) + step, 2)  # a multiple of the control's step
    n_events = len(app.events)
    n_released = page.evaluate("window.__released.length")
    box.fill(f"{value:.2f}", force=True)
    box.press("Enter")
    t0 = page.evaluate(f"window.__released[{n_released}]")

    def done() -> bool:
        last = app.studio.last
        return last is not None and not last.draft and abs(get_key(last.recipe, key) - value) < 1e-9

    _wait(lambda: done() and app.worker.idle(0.01), 600, key)
    t_send = next(t * 1000.0 for t, what in app.events[n_events:] if what == "solids final")
    _wait(lambda: _painted_after(page, t_send - 2, "/solid/a") is not None, 30, "the paint")
    painted = _painted_after(page, t_send - 2, "/solid/a")
    t_edit = next(t * 1000.0 for t, what in app.events[n_events:] if what == f"edit {key}")
    last = app.studio.last
    return {
        "seen": (painted - t0) / 1000.0,
        "server": (t_send - t_edit) / 1000.0,
        "paint": (painted - t_send) / 1000.0,
        "engine": last.solids_seconds,
        "whole": last.seconds,
    }


def bench_voxel(voxel: float, reps: int, chromium: str, detail: int, paint_s: float) -> list[tuple]:
    from playwright.sync_api import sync_playwright

    from bonescaffold.app.server import StudioApp
    from bonescaffold.app.studio import Studio
    from bonescaffold.workflow.demo import phantom_recipe
    from bonescaffold.workflow.recipe import recipe_to_toml

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "demo.toml").write_text(recipe_to_toml(phantom_recipe(voxel=voxel)))
        # the browser is open before the server starts, as the engineer's would be
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.add_init_script(MARK_FRAMES)
            studio = Studio.open(work, "demo.toml", display_triangles=detail)
            app = StudioApp(studio, port=_free_port(), paint_s=paint_s)
            t_up = time.time() * 1000.0
            try:
                page.goto(app.url)
                _wait(lambda: _painted_after(page, 0, "/bone") is not None, 120, "the bone")
                first = _painted_after(page, 0, "/bone") - t_up
                rows.append(
                    (voxel, detail, paint_s, "first page (bone drawn)", {"seen": first / 1000.0})
                )
                _wait(
                    lambda: app.studio.last is not None and app.worker.idle(0.01), 600, "the design"
                )
                edits = {
                    "approach angle (body a)": ("360", 0, "approach.0.angle_deg", 10.0),
                    "flange width (flange 0)": ("30", 1, "flange.0.width", -0.5),
                }
                for name, (aria, nth, key, step) in edits.items():
                    runs = [_one_edit(app, page, aria, nth, key, step) for _ in range(reps)]
                    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
                    rows.append((voxel, detail, paint_s, name, med))
            finally:
                app.stop()
                browser.close()
    return rows


def main() -> None:
    import shutil

    from machine import cpu_check, describe

    from bonescaffold.app.display import DISPLAY_TRIANGLES
    from bonescaffold.app.server import PAINT_S

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--voxels", type=float, nargs="+", default=[0.3, 0.2])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument(
        "--detail", type=int, nargs="+", default=[DISPLAY_TRIANGLES, 0],
        help="the studio's display budgets, triangles per drawn mesh (0: full detail)",
    )  # fmt: skip
    ap.add_argument(
        "--paint-s", type=float, nargs="+", default=[PAINT_S],
        help="the paint windows compared, seconds (0: the engine goes on at once)",
    )  # fmt: skip
    args = ap.parse_args()
    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    before = cpu_check()
    rows = []
    for v in args.voxels:
        for detail in args.detail:
            for paint_s in args.paint_s:
                rows += bench_voxel(v, args.reps, chromium, detail, paint_s)
    after = cpu_check()
    print("before: " + describe(before))
    print("after:  " + describe(after))
    print(
        "| voxel (mm) | drawn per mesh | paint window (s) | what | on screen (s) "
        "| at the server: edit → mesh sent (s) "
        "| sent → painted (s) | engine to the mesh (s) | whole design (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for v, detail, paint_s, what, m in rows:
        cells = [
            f"{m[k]:.2f}" if k in m else "" for k in ("seen", "server", "paint", "engine", "whole")
        ]
        drawn = f"≤ {detail // 1000} k triangles" if detail else "full detail"
        print(f"| {v:g} | {drawn} | {paint_s:g} | {what} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
