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

Save PLY is then tried as a hostile page would: a name with ``..`` and an
absolute path are typed into the panel and saved, and must be refused with
their message on the page while every file under the save folder's parent
(a file where ``../x.ply`` would land, the absolute path's target) keeps its
checksum; a plain name must write the shown mesh inside the save folder and
change nothing else. A force typed into fy's number box far past the slider
(the page sends it unclamped) must be refused on the page and leave the
shape as it was.
"""

import contextlib
import io
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import sync_playwright
import trimesh
from scipy import ndimage

from ssd_jax.viewer.app import serve
from ssd_jax.viewer.session import load_session
from tests.test_viewer import checksums, train_viewer_runs

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
VIEWPORT = {"width": 1280, "height": 720}
STEP_PRESSES = 8  # single slider steps timed one by one
CHANGED_LEVEL = 40  # a pixel changed (or is not background) when a channel differs by more than this
TIMEOUT_MS = 180_000  # any one step of the page; a screenshot of software WebGL takes up to 30 s on busy cores


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    run = os.environ.get("SSD_JAX_VIEWER_RUN") or train_viewer_runs(tmp_path_factory.getbasetemp())[0]
    shown = serve(load_session(run), "127.0.0.1", 0, tmp_path_factory.mktemp("browser_saving") / "views")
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


@contextlib.contextmanager
def viewer_page(viewer):
    """A headless Chromium page showing ``viewer``, loaded, its software-WebGL notice dismissed."""
    assert CHROMIUM.exists(), f"{CHROMIUM} is missing: install the Debian package with apt-get install -y chromium"
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_FLAGS)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.set_default_timeout(TIMEOUT_MS)
            page.goto(f"http://127.0.0.1:{viewer.server.get_port()}")
            page.wait_for_selector("canvas", timeout=TIMEOUT_MS)
            wait_for_update(page, viewer.updates)
            notice = page.get_by_role("alert").filter(has_text="Software WebGL")  # swiftshader's notice
            notice.wait_for(timeout=TIMEOUT_MS)
            notice.get_by_role("button").click()
            notice.wait_for(state="detached", timeout=TIMEOUT_MS)
            yield page
        finally:
            browser.close()


def labelled_input(page, label: str):
    """The panel's input field labelled ``label``."""
    return page.locator(f"xpath=//*[normalize-space(text())='{label}']/following::input[1]")


def wait_until(condition, what: str, seconds: float = TIMEOUT_MS / 1e3) -> None:
    """Polls ``condition()`` until it holds; AssertionError naming ``what`` after ``seconds``."""
    end = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < end, f"{what} did not happen within {seconds:.0f} s"
        time.sleep(0.05)


def save_in_page(page, viewer, name: str, expected: str) -> str:
    """Types ``name`` as the PLY name, presses Save PLY; the page's status line once it shows ``expected``."""
    labelled_input(page, "PLY name").fill(name)
    wait_until(lambda: viewer.ply_name.value == name, f"the server receiving the PLY name {name!r}")
    page.get_by_role("button", name="Save PLY").click()
    status = page.get_by_text(expected)
    status.wait_for(timeout=TIMEOUT_MS)
    return status.inner_text()


def test_moving_the_force_slider_bends_the_blade_on_the_page(viewer, tmp_path):
    with viewer_page(viewer) as page:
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


def test_save_ply_in_the_page_writes_only_a_plain_name_in_the_save_folder(viewer, tmp_path):
    save_dir, root = viewer.save_dir, viewer.save_dir.parent
    (root / "x.ply").write_bytes(b"where ../x.ply would land")
    absolute = tmp_path / "absolute.ply"
    absolute.write_bytes(b"the user's own file")
    before, outside = checksums(root), checksums(tmp_path)
    with viewer_page(viewer) as page:
        refused = save_in_page(page, viewer, "../x.ply", "would leave the save folder")
        assert refused == ("Refused: '../x.ply' would leave the save folder ('..'); give a bare file name; "
                           "nothing was written.")
        refused = save_in_page(page, viewer, str(absolute), "is an absolute path")
        assert refused.startswith("Refused: '/") and refused.endswith(
            " is an absolute path; give a bare file name, saved in the save folder; nothing was written.")
        assert checksums(root) == before and checksums(tmp_path) == outside and not save_dir.exists()

        force, vertices = viewer.state.force.copy(), np.array(viewer.mesh.vertices)
        fy = page.locator("input.mantine-NumberInput-input").nth(1)  # the number box beside the fy slider
        fy.fill("1000000")
        fy.press("Enter")
        page.get_by_text("Refused: fy = 1e+06 N is outside its slider's range").wait_for(timeout=TIMEOUT_MS)
        np.testing.assert_array_equal(viewer.state.force, force)
        np.testing.assert_array_equal(viewer.mesh.vertices, vertices)
        page.wait_for_function("() => document.querySelectorAll('input.mantine-NumberInput-input')[1].value "
                               "!= '1000000'", timeout=TIMEOUT_MS)  # the server put the box back
        assert float(fy.input_value()) == pytest.approx(viewer.force_sliders[1].value, abs=1e-5)

        saved = save_in_page(page, viewer, "plain.ply", "Saved 'views/plain.ply'")
        assert saved == f"Saved 'views/plain.ply' ({len(viewer.vertices)} vertices)."
    mesh = trimesh.load(save_dir / "plain.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, viewer.mesh.vertices, atol=1e-6)
    after = checksums(root)
    assert after.pop("views/plain.ply") and after == before and checksums(tmp_path) == outside
