"""The viewer end to end in headless Chromium (the Debian package ``chromium``, driven by playwright).

The page loads, the scene appears, the fy slider is moved with the keyboard
(one step at a time, then to its end), and the screenshot must change where
the blade is drawn and nowhere else in the 3-D view. Playwright's own
browser download is never used: the system Chromium is required (``.ci/run``
installs it with apt-get), so this test does not skip.

The time per update is measured twice: on the server (the viewer's own
timing, shown in the page) and in the browser (from a key press to the page
showing that update). The final screenshot is kept in the test's tmp folder;
with ``SSD_JAX_VIEWER_SCREENSHOT=PATH`` also at PATH, and with
``SSD_JAX_VIEWER_RUN=DIR`` the test shows that SSD run instead of its smoke
run (docs/viewer.png: ``SSD_JAX_VIEWER_RUN=results/shape_recon/known/runs/ssd
SSD_JAX_VIEWER_SCREENSHOT=docs/viewer.png python -m pytest -s tests/test_viewer_browser.py``).
"""

import io
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import sync_playwright
from scipy import ndimage

from ssd_jax.viewer.app import serve
from ssd_jax.viewer.session import load_session
from tests.test_viewer import train_viewer_runs

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
VIEWPORT = {"width": 1280, "height": 720}
STEP_PRESSES = 8  # single slider steps timed one by one
CHANGED_LEVEL = 40  # a pixel changed (or is not background) when a channel differs by more than this
TIMEOUT_MS = 60_000


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    run = os.environ.get("SSD_JAX_VIEWER_RUN") or train_viewer_runs(tmp_path_factory.getbasetemp())[0]
    shown = serve(load_session(run), "127.0.0.1", 0)
    yield shown
    shown.stop()


def view_pixels(page) -> np.ndarray:
    """(H, W, 3) int16 RGB of the 3-D view (the canvas beside the docked panel)."""
    box = page.locator("canvas").first.bounding_box()
    image = Image.open(io.BytesIO(page.screenshot(clip=box))).convert("RGB")
    return np.asarray(image, np.int16)


def settled_view(page, tries: int = 40) -> np.ndarray:
    """The view once two screenshots 0.25 s apart agree (the renderer has caught up)."""
    previous = view_pixels(page)
    for _ in range(tries):
        page.wait_for_timeout(250)
        current = view_pixels(page)
        if np.array_equal(current, previous):
            return current
        previous = current
    raise AssertionError(f"the 3-D view kept changing for {tries * 0.25:.0f} s")


def foreground(pixels: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels unlike the background (the colour of the view's top-left corner)."""
    return np.abs(pixels - pixels[0, 0]).max(axis=-1) > CHANGED_LEVEL


def wait_for_update(page, number: int) -> None:
    """Waits until the page shows the server's update ``number``."""
    page.wait_for_function("n => new RegExp('update #' + n + '(?!\\\\d)').test(document.body.innerText)",
                           arg=number, timeout=TIMEOUT_MS)


def test_moving_the_force_slider_bends_the_blade_on_the_page(viewer, tmp_path):
    assert CHROMIUM.exists(), f"{CHROMIUM} is missing: install the Debian package with apt-get install -y chromium"
    url = f"http://127.0.0.1:{viewer.server.get_port()}"
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_FLAGS)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(url)
            page.wait_for_selector("canvas", timeout=TIMEOUT_MS)
            wait_for_update(page, viewer.updates)
            notice = page.get_by_role("alert").filter(has_text="Software WebGL")  # swiftshader's notice
            notice.wait_for(timeout=TIMEOUT_MS)
            notice.get_by_role("button").click()
            notice.wait_for(state="detached", timeout=TIMEOUT_MS)
            before = settled_view(page)
            assert foreground(before).mean() > 0.005, "no blade on the page"

            slider = page.get_by_role("slider").nth(1)  # fy
            fy = viewer.force_sliders[1]
            assert float(slider.get_attribute("aria-valuemax")) == pytest.approx(fy.max)
            upwards = fy.value < (fy.min + fy.max) / 2  # towards the farther end of the range
            step_key, end_key, end = ("ArrowRight", "End", fy.max) if upwards else ("ArrowLeft", "Home", fy.min)
            slider.focus()
            round_trips = []
            for _ in range(STEP_PRESSES):
                expected = viewer.updates + 1
                start = time.perf_counter()
                page.keyboard.press(step_key)
                wait_for_update(page, expected)
                round_trips.append(time.perf_counter() - start)
            page.keyboard.press(end_key)
            page.wait_for_function("v => document.activeElement.getAttribute('aria-valuenow') == v",
                                   arg=slider.get_attribute("aria-valuemax" if upwards else "aria-valuemin"),
                                   timeout=TIMEOUT_MS)
            assert viewer.wait_idle()
            assert viewer.state.force[1] == pytest.approx(end)
            wait_for_update(page, viewer.updates)
            after = settled_view(page)
            page.screenshot(path=tmp_path / "viewer.png")
        finally:
            browser.close()

    changed = np.abs(after - before).max(axis=-1) > CHANGED_LEVEL
    blade = ndimage.binary_dilation(foreground(before) | foreground(after), iterations=2)
    assert changed.mean() > 0.001, "the force slider did not change the view"
    assert (changed & blade).sum() >= 0.99 * changed.sum(), "the view changed away from the blade"
    server_ms = 1e3 * np.median(viewer.update_seconds)
    browser_ms = 1e3 * np.median(round_trips)
    print(f"time per update: server {server_ms:.1f} ms (median of {len(viewer.update_seconds)}), "
          f"browser round trip {browser_ms:.1f} ms (median of {len(round_trips)} key presses)")
    if os.environ.get("SSD_JAX_VIEWER_SCREENSHOT"):
        shutil.copyfile(tmp_path / "viewer.png", os.environ["SSD_JAX_VIEWER_SCREENSHOT"])
