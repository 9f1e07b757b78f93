"""The Flexibility, Policy and Camera folders in headless Chromium, and two browsers on one
workbench: a stiffness change on the page changes the flexibility readout; Suggest, Preview and
Preflight show their results; a second page sees the same scene and a control moved there reaches
the first; Load in the Camera folder perceives a shipped frame and draws its rope.

The policy is a real SB3 SAC checkpoint, untrained, written to a temporary folder (the shipped
policy may not exist yet); its advice is meaningless but exercises every path. Screenshots are kept
in /tmp as the tests' artifacts; /tmp/workbench_panels.png is the README's picture.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from browser import colour_count, free_port, headless_page, screenshot_pixels, slider, wait_for_scene, wait_until
from test_app_models import untrained_policy

from workbench.app import WorkbenchViewer
from workbench.app.robot import BridgeOptions
from workbench.app.scene import IMAGE_ROPE_COLOR, RING_COLOR, ROPE_COLOR

pytestmark = pytest.mark.browser

SUGGEST_SCREENSHOT_PATH = "/tmp/panels_suggest.png"
PREVIEW_SCREENSHOT_PATH = "/tmp/panels_preview.png"
PREFLIGHT_SCREENSHOT_PATH = "/tmp/panels_preflight.png"
TWO_PAGES_SCREENSHOT_PATH = "/tmp/panels_second_page.png"
README_SCREENSHOT_PATH = "/tmp/workbench_panels.png"
CAMERA_SCREENSHOT_PATH = "/tmp/panels_camera.png"
README_CAMERA_POSITION_M = (0.25, -0.9, 0.45)
README_CAMERA_LOOK_AT_M = (-0.08, 0.0, 0.2)


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    policy = untrained_policy(tmp_path_factory.mktemp("policy") / "untrained_sac.zip")
    v = WorkbenchViewer(port=free_port(), robot=BridgeOptions(speed_scale=1.0), policy_path=policy).start()
    yield v
    v.stop()


@pytest.fixture(scope="module")
def page(viewer):
    with headless_page() as page:
        page.goto(viewer.url)
        page.get_by_text("Flexibility", exact=True).wait_for(timeout=30_000)
        wait_for_scene(page)
        yield page


def readout(page) -> str:
    return page.get_by_text("GNN estimate f =", exact=False).first.inner_text()


def test_stiffness_slider_on_the_page_changes_the_flexibility_readout(page, viewer):
    panel = viewer.flex_panel
    assert wait_until(lambda: panel.shown is not None, timeout_s=10)
    page.get_by_text("GNN estimate f =", exact=False).first.wait_for(timeout=10_000)
    before_text, before_ei = readout(page), viewer.state.material.bend_stiffness_nm2
    thumb = slider(page, -7, -2)
    key = "ArrowRight" if math.log10(before_ei) < -3.5 else "ArrowLeft"
    thumb.focus()
    for _ in range(6):
        thumb.press(key)
    assert wait_until(lambda: abs(math.log10(viewer.state.material.bend_stiffness_nm2 / before_ei)) > 0.2)
    assert wait_until(lambda: panel.shown.material == viewer.state.material, timeout_s=10)
    assert wait_until(lambda: readout(page) != before_text, timeout_s=10), readout(page)
    assert f"{panel.shown.gnn_per_m:.2f}" in readout(page)


def test_suggest_and_preview_from_the_page_draw_and_play_the_primitive(page, viewer):
    panel, state = viewer.policy_panel, viewer.state
    page.get_by_role("button", name="Suggest").click()
    assert wait_until(lambda: panel.suggestion is not None, timeout_s=10), state.notice
    page.get_by_text("grasp particle", exact=False).first.wait_for(timeout=10_000)
    assert viewer.markers.marker is not None
    page.wait_for_timeout(1500)
    screenshot_pixels(page, path=SUGGEST_SCREENSHOT_PATH)
    page.get_by_role("button", name="Preview").click()
    assert wait_until(lambda: state.previewing, timeout_s=10)
    page.wait_for_timeout(2500)  # mid-primitive
    screenshot_pixels(page, path=PREVIEW_SCREENSHOT_PATH)
    assert wait_until(lambda: not state.previewing, timeout_s=30)
    page.get_by_text("preview: ", exact=False).first.wait_for(timeout=10_000)
    assert state.grasp_index == viewer.controller.config.grasp_index and state.resets == 0


def test_preflight_from_the_page_shows_the_predicted_success_rate(page, viewer):
    panel = viewer.policy_panel
    page.get_by_role("button", name="Preflight").click()
    page.get_by_text("predicted success", exact=False).first.wait_for(timeout=60_000)
    assert panel.preflight_result is not None and panel.preflight_result.scenes == 64
    screenshot_pixels(page, path=PREFLIGHT_SCREENSHOT_PATH)


def test_two_pages_see_the_same_scene_and_a_control_moved_in_one_shows_in_the_other(page, viewer):
    second = page.context.new_page()
    try:
        second.goto(viewer.url)
        second.get_by_text("Ring", exact=True).wait_for(timeout=30_000)
        wait_for_scene(second)
        second.wait_for_timeout(1500)
        assert len(viewer.server.get_clients()) >= 2
        for p in (page, second):
            pixels = screenshot_pixels(p, scene_only=True)
            assert colour_count(pixels, ROPE_COLOR) > 300 and colour_count(pixels, RING_COLOR) > 300
        screenshot_pixels(second, path=TWO_PAGES_SCREENSHOT_PATH)
        before = round(math.degrees(viewer.state.ring.angle_rad))
        key, step = ("ArrowRight", 1) if before < 130 else ("ArrowLeft", -1)
        thumb = slider(second, 0, 135)
        thumb.focus()
        for _ in range(4):
            thumb.press(key)
        expected = before + 4 * step
        assert wait_until(lambda: round(math.degrees(viewer.state.ring.angle_rad)) == expected)
        first_thumb = slider(page, 0, 135)
        assert wait_until(lambda: first_thumb.get_attribute("aria-valuenow") == str(expected), timeout_s=10), (
            first_thumb.get_attribute("aria-valuenow")
        )
        assert np.allclose(viewer.scene._ring.vertices, viewer.state.ring.mesh().vertices, atol=1e-6)
    finally:
        second.close()


def test_readme_screenshot_shows_the_flexibility_and_policy_folders(page, viewer):
    # The earlier tests moved the ring, which made their suggestion stale: suggest and preflight
    # for the scene on display.
    assert viewer.policy_panel.suggest() is not None and viewer.policy_panel.preflight() is not None
    for folder in ("Robot", "Status", "Ring", "Rope", "Gripper"):  # collapsed on this page only
        page.get_by_text(folder, exact=True).first.click()
    page.set_viewport_size({"width": 1280, "height": 1100})
    # the browser's "software WebGL" warning is about the test machine, not the workbench
    page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
    for client in viewer.server.get_clients().values():  # the arm, the rope, the ring and the suggestion
        client.camera.position = README_CAMERA_POSITION_M
        client.camera.look_at = README_CAMERA_LOOK_AT_M
    page.wait_for_timeout(2000)
    screenshot_pixels(page, path=README_SCREENSHOT_PATH)
    assert page.get_by_text("predicted success", exact=False).first.is_visible()
    assert page.get_by_text("GNN estimate f =", exact=False).first.is_visible()


def test_load_in_the_camera_folder_perceives_a_shipped_frame_and_draws_its_rope(page, viewer):
    before = colour_count(screenshot_pixels(page, scene_only=True), IMAGE_ROPE_COLOR)
    page.get_by_role("button", name="Load", exact=True).click()  # not "Load scene"
    page.get_by_text("image f =", exact=False).first.wait_for(timeout=30_000)
    reading = viewer.camera.latest
    assert reading.ok and reading.image.name == "frame_000.jpg", reading.error
    assert page.get_by_text(f"image f = {reading.flexibility_per_m:.2f} 1/m", exact=False).first.is_visible()
    page.get_by_text("ring: centre", exact=False).first.wait_for(timeout=10_000)
    page.wait_for_timeout(1500)
    screenshot_pixels(page, path=CAMERA_SCREENSHOT_PATH)
    after = colour_count(screenshot_pixels(page, scene_only=True), IMAGE_ROPE_COLOR)
    assert after > before + 200, f"the image's rope added only {after - before} cyan pixels to the scene"
