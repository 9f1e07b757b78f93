"""The README's sweep plot: the Sweep folder with the shipped policy on the default rope, 12 ring
angles x 32 preflighted scenes each.

Run ``.venv/bin/python tests/readme_sweep_screenshot.py [OUT.png]`` (default
static/images/workbench_sweep.png); it drives the system Chromium like the browser tests.
"""

import pathlib
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from browser import free_port, headless_page, wait_for_scene, wait_until  # noqa: E402

from workbench.app import WorkbenchViewer  # noqa: E402


def main(out: str) -> None:
    viewer = WorkbenchViewer(port=free_port(), runs_dir=tempfile.mkdtemp()).start()
    try:
        with headless_page() as page:
            page.goto(viewer.url)
            page.get_by_text("Sweep", exact=True).wait_for(timeout=30_000)
            wait_for_scene(page)
            if not wait_until(lambda: viewer.flexibility.latest is not None, timeout_s=30):
                raise SystemExit("no flexibility estimate")
            page.get_by_text("Sweep", exact=True).first.click()
            viewer.sweep_panel.angles.value, viewer.sweep_panel.scenes.value = 12, 32
            if not viewer.sweep_panel.start():
                raise SystemExit(f"the sweep did not start: {viewer.state.notice}")
            viewer.sweep_panel.wait(300)
            print(viewer.sweep_panel.info.content, [round(p.success_rate, 2) for p in viewer.sweep_panel.points])
            plot = page.locator(".uplot").filter(has_text="success against ring angle")
            plot.scroll_into_view_if_needed()
            time.sleep(1.5)
            plot.screenshot(path=out)
    finally:
        viewer.stop()


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "static/images/workbench_sweep.png")
