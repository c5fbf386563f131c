"""The studio end to end in headless Chromium: load → the bone is drawn → move the approach
angle → the scaffold is replaced → place a flange by two clicks → export → the STL passes
``bonescaffold check`` with one shell. A screenshot of each step is kept as an artefact
(``$BONESCAFFOLD_ARTIFACTS/app``, default ``test-artifacts/app``)."""

from __future__ import annotations

import io
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bonescaffold.workflow.demo import phantom_recipe
from bonescaffold.workflow.recipe import recipe_to_toml

CHROMIUM = shutil.which("chromium") or (
    "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None
)
REQUIRED = os.environ.get("BONESCAFFOLD_REQUIRE_CROSSCHECKS") == "1"
ARTIFACTS = Path(os.environ.get("BONESCAFFOLD_ARTIFACTS", "test-artifacts")) / "app"
ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader"]

pytestmark = pytest.mark.skipif(
    CHROMIUM is None and not REQUIRED, reason="chromium is not installed (apt-get install chromium)"
)


def _wait(cond, timeout: float, what: str) -> None:
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.05)
    print(f"{what}: {time.time() - t0:.1f} s")


def _canvas(page) -> np.ndarray:
    box = page.locator("canvas").first.bounding_box()
    png = page.screenshot(clip=box)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _drawn_share(img: np.ndarray) -> float:
    """Share of canvas pixels that differ from the background (its corner colour)."""
    bg = img[2, 2]
    return float((np.abs(img - bg).sum(axis=2) > 30).mean())


@pytest.fixture(scope="module")
def studio_app(tmp_path_factory, free_port):
    from bonescaffold.app.server import StudioApp
    from bonescaffold.app.studio import Studio

    if CHROMIUM is None:
        pytest.fail(
            "chromium is not installed (BONESCAFFOLD_REQUIRE_CROSSCHECKS=1): apt install chromium"
        )
    work = tmp_path_factory.mktemp("studio")
    (work / "case.toml").write_text(recipe_to_toml(phantom_recipe(voxel=0.8, porous=False)))
    studio = Studio.open(work, "case.toml", draft_voxel=1.0)
    app = StudioApp(studio, port=free_port(), settle_s=0.3)
    yield app
    app.stop()


@pytest.fixture(scope="module")
def page(studio_app):
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        pg = browser.new_page(viewport={"width": 1400, "height": 900})
        pg.goto(studio_app.url)
        pg.wait_for_selector("canvas", timeout=30_000)
        yield pg
        browser.close()


def _screen_of(app, page, point) -> tuple[float, float]:
    """Where the world ``point`` (mm) appears in the page (pixels), from the browser's camera."""
    cam = next(iter(app.server.get_clients().values())).camera
    box = page.locator("canvas").first.bounding_box()
    pos, look = np.asarray(cam.position), np.asarray(cam.look_at)
    f = (look - pos) / np.linalg.norm(look - pos)
    right = np.cross(f, np.asarray(cam.up_direction))
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    rel = np.asarray(point) - pos
    t = np.tan(cam.fov / 2.0)
    ndc_x = (rel @ right) / ((rel @ f) * t * box["width"] / box["height"])
    ndc_y = (rel @ up) / ((rel @ f) * t)
    return box["x"] + (ndc_x + 1) / 2 * box["width"], box["y"] + (1 - ndc_y) / 2 * box["height"]


def _shot(page, name: str) -> None:
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"))


def test_design_session_in_the_browser(studio_app, page):
    app = studio_app
    # 1. load: the first design is computed and the bone is drawn
    # (a new install compiles its kernels on the first design)
    _wait(lambda: app.studio.last is not None and app.studio.last.complete, 900, "the first design")
    _wait(lambda: _drawn_share(_canvas(page)) > 0.03, 30, "the bone in the canvas")
    before = _canvas(page)
    _shot(page, "1-loaded")
    assert _drawn_share(before) > 0.03

    # 2. move body a's approach angle: type into the number box beside its slider (arrow
    # keys would also turn the camera)
    old_node = app._nodes["solid/a"]
    angle0 = app.studio.recipe.approach[0].angle_deg
    thumb = page.locator('[role=slider][aria-valuemax="360"]').first
    box = thumb.locator(
        "xpath=ancestor::div[.//input[not(@type='hidden')]][1]//input[not(@type='hidden')]"
    ).first
    box.fill(f"{angle0 + 12:g}")
    box.press("Enter")
    _wait(lambda: app.studio.recipe.approach[0].angle_deg == angle0 + 12, 20, "the angle edit")
    _wait(
        lambda: (
            app.studio.last.recipe.approach[0].angle_deg == angle0 + 12
            and not app.studio.last.draft
            and app.worker.idle(0.01)
        ),
        300,
        "the design at the new angle",
    )
    assert app._nodes["solid/a"] is not old_node  # the body's mesh was replaced
    assert app.studio.history.labels()[-1][0].startswith("approach.0.angle_deg")
    time.sleep(1.0)
    after = _canvas(page)
    _shot(page, "2-angle-moved")
    assert np.abs(after - before).sum(axis=2).astype(bool).mean() > 0.001

    # 3. place a flange by two clicks on the bone: from where body a's flange 0 starts
    # (over the cavity, so the plate is fused to the scaffold) to the middle of the shaft as
    # seen from the camera, towards where that flange ends
    n_flanges = len(app.studio.recipe.flange)
    ref = np.asarray(app.studio.recipe.flange[0].line)
    r = app.studio.recipe.roi
    axis = np.asarray(r.p1) - np.asarray(r.p0)
    s1 = (ref[1] - np.asarray(r.p0)) @ axis / (axis @ axis)
    # (away from the ROI's end points, whose drag handles take the clicks there)
    aims = [ref[0], np.asarray(r.p0) + float(np.clip(0.5 * (0.5 + s1), 0.3, 0.7)) * axis]
    page.get_by_role("button", name="Flange line").click()
    _wait(lambda: app.studio.placement.tool == "flange", 10, "the flange tool")
    page.mouse.click(*_screen_of(app, page, aims[0]))
    _wait(lambda: len(app.studio.placement.pending) == 1, 10, "the flange's first end")
    page.mouse.click(*_screen_of(app, page, aims[1]))
    _wait(lambda: len(app.studio.recipe.flange) == n_flanges + 1, 10, "the new flange")
    line = np.asarray(app.studio.recipe.flange[-1].line)
    assert app.studio.recipe.flange[-1].body == "a"
    # each picked point is the bone's first crossing of the ray from the camera through the
    # point aimed at (within the pixel the click was rounded to)
    cam = np.asarray(next(iter(app.server.get_clients().values())).camera.position)
    for hit, aim in zip(line, aims, strict=True):
        ray = (aim - cam) / np.linalg.norm(aim - cam)
        off = (hit - cam) - ((hit - cam) @ ray) * ray
        assert np.linalg.norm(off) < 1.5
        expected = app.studio.picker.pick(cam, ray).point
        assert np.linalg.norm(hit - expected) < 2.0
    _wait(lambda: app.worker.idle(0.01), 600, "the design with the flange")
    assert app.studio.refusal is None, app.studio.refusal
    assert app.studio.last.recipe == app.studio.recipe
    time.sleep(1.0)
    _shot(page, "3-flange-placed")

    # 4. export into the working folder, then check the STL as a printing lab would
    page.get_by_role("tab", name="Results").click()
    page.get_by_role("button", name="Write outputs").click()
    _wait(lambda: any(e[1] == "exported" for e in app.events), 600, "the outputs")
    out = app.studio.workdir / "studio_out"
    _shot(page, "4-exported")
    from bonescaffold.cli import main

    for b in app.studio.recipe.bodies:
        stl = out / f"solid_{b}.stl"
        assert stl.exists()
        assert main(["-q", "check", str(stl), "--max-shells", "1"]) == 0
    assert (out / "insertion.json").exists() and (out / "report.html").exists()
