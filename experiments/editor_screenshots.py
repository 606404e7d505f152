"""The editor's pictures in docs/editor.md: the hose example in headless Chromium.

Starts the editor (`flowjax.Editor`) on the hose example with a disc emitter at the
nozzle, plays it to frame 45, and photographs the page; then drags a control point of
the spline (as a gizmo drag would) and photographs it again. Needs Debian's `chromium`
and the `playwright` Python package (nothing is downloaded).

Run: `python experiments/editor_screenshots.py [--out docs/images]`.
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np

ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def main(argv=None) -> list[Path]:
    from playwright.sync_api import sync_playwright

    import flowjax
    from flowjax._app._edit import SceneModel, new_emitter

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/images")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        model = SceneModel.from_file(flowjax.example_scene("hose"))
        model.add_emitter(new_emitter("disc", rate=2000.0) | {"radius": 0.06, "lifetime": 3.0})
        scene = Path(tmp) / "hose.toml"
        model.save(scene)
        files = []
        with flowjax.Editor(scene, capacity=10_000) as editor, sync_playwright() as p:
            editor.seek(45)
            browser = p.chromium.launch_persistent_context(
                str(Path(tmp) / "profile"),
                executable_path="/usr/bin/chromium",
                headless=True,
                args=ARGS,
                viewport={"width": 1400, "height": 860},
            )
            page = browser.new_page()
            page.goto(editor.url)
            page.get_by_text("Connected").first.wait_for(timeout=120_000)
            page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
            page.wait_for_timeout(6000)
            files.append(out / "editor_hose.png")
            page.screenshot(path=str(files[-1]))
            cp = ("primitives", 0, "spline", "control_points", 6)
            start = np.asarray(editor.model.get(cp), float)
            editor.drag(cp, start, "start")
            for k in range(1, 6):
                editor.drag(cp, start + [0.0, -0.12 * k, 0.1 * k], "update")
            editor.drag(cp, start + [0.0, -0.6, 0.5], "end")
            editor.sync()
            page.wait_for_timeout(5000)
            files.append(out / "editor_drag.png")
            page.screenshot(path=str(files[-1]))
            browser.close()
    for f in files:
        print(f"wrote {f}")
    return files


if __name__ == "__main__":
    main()
