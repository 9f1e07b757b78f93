"""The README's screenshot: the workbench with the shipped policy after Suggest and Preflight.

Run ``.venv/bin/python tests/readme_screenshot.py [OUT.png]`` (default static/images/workbench.png);
it drives the system Chromium like the browser tests (tests/browser.py).
"""

import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from browser import free_port, headless_page, screenshot_pixels, wait_for_scene, wait_until  # noqa: E402

from workbench.app.robot import BridgeOptions  # noqa: E402
from workbench.app.viewer import WorkbenchViewer  # noqa: E402


def main(out: str) -> None:
    viewer = WorkbenchViewer(port=free_port(), robot=BridgeOptions(speed_scale=1.0)).start()
    try:
        with headless_page() as page:
            page.goto(viewer.url)
            page.get_by_text("Flexibility", exact=True).wait_for(timeout=30_000)
            wait_for_scene(page)
            page.get_by_role("button", name="Suggest").click()
            if not wait_until(lambda: viewer.policy_panel.suggestion is not None, timeout_s=20):
                raise SystemExit(f"no suggestion: {viewer.state.notice}")
            page.get_by_role("button", name="Preflight").click()
            page.get_by_text("predicted success", exact=False).first.wait_for(timeout=60_000)
            for folder in ("Robot", "Status", "Ring", "Rope", "Gripper"):  # collapsed for the picture
                page.get_by_text(folder, exact=True).first.click()
            page.set_viewport_size({"width": 1280, "height": 1100})
            # the browser's "software WebGL" warning is about the machine, not the workbench
            page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
            for client in viewer.server.get_clients().values():
                client.camera.position = (0.35, -1.0, 0.55)
                client.camera.look_at = (-0.05, 0.1, 0.2)
            page.wait_for_timeout(2500)
            screenshot_pixels(page, path=out)
    finally:
        viewer.stop()
    print(out)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else str(HERE.parent / "static" / "images" / "workbench.png"))
