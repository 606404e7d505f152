"""The editor end to end in headless Chromium (Debian's `chromium` package, driven by
playwright; nothing is downloaded): open the page, change a value through the GUI, see the
preview change in a screenshot, save, and find the change in the scene file.

Skipped when `/usr/bin/chromium` is missing, unless `FLOWJAX_REQUIRE_BROWSER=1` (as CI
sets it), which turns a missing browser into a failure.
"""

import io
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest

import flowjax
import flowjax._app._cli as cli

# Not in the default suite (a browser takes its own half minute to start): CI runs these
# with `-m browser`, and there a missing browser fails.
pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    # WebGL without a GPU: ANGLE on SwiftShader, the CPU renderer.
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]

SCENE = """\
schema_version = 1
name = "breeze"
[time]
dt = 0.05
n_steps = 20
[[primitives]]
name = "wind"
kind = "uniform"
velocity = [1.0, 0.0, 0.0]
fit = ["velocity"]
[[primitives]]
name = "spring"
kind = "source"
position = [1.0, 0.6, 0.0]
strength = 0.5
core_radius = 0.1
[[targets]]
kind = "reach"
name = "goal"
region = { kind = "box", lower = [1.8, -0.2, -0.2], upper = [2.2, 0.2, 0.2] }
seeds = [[0.0, 0.0, 0.0], [0.0, 0.05, 0.0]]
[[emitters]]
kind = "disc"
center = [0.0, 0.0, 0.0]
normal = [1.0, 0.0, 0.0]
radius = 0.1
rate = 100.0
lifetime = 1.0
"""


def _require(reason: str):
    if os.environ.get("FLOWJAX_REQUIRE_BROWSER") == "1":
        pytest.fail(f"FLOWJAX_REQUIRE_BROWSER=1 but {reason}")
    pytest.skip(reason)


@pytest.fixture
def browser_page(tmp_path):
    if not CHROMIUM.exists():
        _require(f"{CHROMIUM} is missing (apt-get install chromium chromium-driver)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _require("playwright is not installed (pip install playwright)")
    pytest.importorskip("viser")
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path / "chromium-profile"),  # a fresh profile for every test
            executable_path=str(CHROMIUM),
            headless=True,
            args=ARGS,
            viewport={"width": 1100, "height": 700},
        )
        try:
            yield context.new_page()
        finally:
            context.close()


@pytest.fixture
def editor(tmp_path):
    pytest.importorskip("viser")
    from flowjax._app._edit import Editor

    path = tmp_path / "breeze.toml"
    path.write_text(SCENE)
    e = Editor(path, capacity=256)
    try:
        yield e
    finally:
        e.stop()


def _canvas(page) -> np.ndarray:
    from PIL import Image

    png = page.locator("canvas").first.screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _wait(predicate, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value is not None and value is not False:
            return value
        time.sleep(0.25)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


def _row_inputs(page, label: str):
    # A viser control is a row: its label, then its inputs.
    row = page.locator(
        "div.mantine-Flex-root", has=page.locator("label", has_text=re.compile(f"^{label}$"))
    ).last
    return row.locator("input")


def test_the_page_shows_the_scene(editor, browser_page):
    # The smoke test: the page connects, renders WebGL, and lists the scene's primitives.
    page = browser_page
    page.goto(editor.url)
    page.get_by_text("Connected").first.wait_for(timeout=60_000)
    for name in ("wind (uniform)", "spring (source)", "Fit to targets", "Save"):
        page.get_by_text(name, exact=True).first.wait_for(timeout=60_000)
    page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
    img = _wait(lambda: (lambda a: a if a.std() > 5 else None)(_canvas(page)), 30, "a drawing")
    # Some pixels carry the traces' green and the particles' blue.
    assert np.any((img[..., 1] > img[..., 0] + 40) & (img[..., 1] > img[..., 2] + 20))


@pytest.mark.slow
def test_edit_in_the_browser_and_save(editor, browser_page, capsys):
    page = browser_page
    page.goto(editor.url)
    page.get_by_text("Connected").first.wait_for(timeout=60_000)
    velocity = _row_inputs(page, "velocity")
    velocity.first.wait_for(timeout=60_000)
    assert velocity.count() == 3
    # Toasts (such as the software-rendering notice) come and go: keep them out of the way.
    page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
    page.wait_for_timeout(3000)  # let the first frames render
    before = _canvas(page)

    # Turn the wind towards +y through the GUI.
    y = velocity.nth(1)
    y.click()
    y.fill("1")
    y.press("Enter")
    path = ("primitives", 0, "velocity")
    _wait(lambda: editor.model.get(path) == [1.0, 1.0, 0.0], 30, "the edit to reach the scene")
    assert editor.sync()

    def changed():
        img = _canvas(page)
        frac = np.mean(np.any(np.abs(img - before) > 40, axis=-1))
        return frac if frac > 0.002 else None

    frac = _wait(changed, 30, "the preview to change")
    assert frac > 0.002

    page.get_by_role("button", name="Save", exact=True).click()
    _wait(lambda: not editor.model.dirty, 30, "the save")
    text = Path(editor.save_path).read_text()
    assert re.search(r"velocity = \[1\.0, 1\.0, 0\.0\]", text), text
    saved = flowjax.load_scene(editor.save_path)
    np.testing.assert_array_equal(np.asarray(saved.field.fields[0].velocity), [1.0, 1.0, 0.0])
    assert cli.main(["check", str(editor.save_path)]) == 0
    assert "OK" in capsys.readouterr().out


@pytest.mark.slow
def test_fit_from_the_browser_and_undo(editor, browser_page):
    page = browser_page
    page.goto(editor.url)
    page.get_by_text("Connected").first.wait_for(timeout=60_000)
    page.get_by_role("button", name="Fit to targets", exact=True).click()
    _wait(lambda: editor.fit_outcome is not None, 120, "the fit to end")
    assert editor.sync()
    out = editor.fit_outcome
    assert out.result == "success", (out.result, out.message, editor.last_error)
    _wait(lambda: "fit success" in page.inner_text("body"), 30, "the page to show the result")
    # The particles now reach the box around x = 2 in the 1 s simulated.
    vx = editor.model.get(("primitives", 0, "velocity"))[0]
    assert 1.3 < vx < 2.7
    lower, upper = np.array([1.8, -0.2, -0.2]), np.array([2.2, 0.2, 0.2])
    end = editor.preview.inspect()[2][-1]
    assert np.all((end >= lower - 0.05) & (end <= upper + 0.05)), end
    page.get_by_role("button", name="Undo", exact=True).click()
    _wait(
        lambda: editor.model.get(("primitives", 0, "velocity")) == [1.0, 0.0, 0.0],
        30,
        "the undo",
    )
