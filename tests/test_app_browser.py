"""The viewer page in headless Chromium, with its sim-backend bridge: the scene renders the rope, the
ring and the arm, keyboard moves of the ring-angle and stiffness sliders reach the simulator, and the
Robot folder's Plan / Arm / Run on robot and STOP buttons drive the bridge."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
from browser import colour_count, free_port, headless_page, screenshot_pixels, slider, wait_for_scene, wait_until

from workbench.app import WorkbenchViewer
from workbench.app.robot import BridgeOptions
from workbench.app.scene import RING_COLOR, ROPE_COLOR

pytestmark = pytest.mark.browser

SCREENSHOT_PATH = "/tmp/viewer.png"
ROBOT_SCREENSHOT_PATH = "/tmp/robot_viewer.png"


@pytest.fixture(scope="module")
def viewer():
    v = WorkbenchViewer(port=free_port(), robot=BridgeOptions(speed_scale=1.0)).start()
    yield v
    v.stop()


@pytest.fixture(scope="module")
def page(viewer):
    """One page for the module: SwiftShader's shader compile after connecting costs seconds."""
    with headless_page() as page:
        page.goto(viewer.url)
        page.get_by_text("Ring", exact=True).wait_for(timeout=30_000)
        yield page


def test_page_renders_the_rope_and_the_ring(page, viewer):
    scene = wait_for_scene(page)
    page.wait_for_timeout(1500)  # let the first frames after the shader compile land
    screenshot_pixels(page, path=SCREENSHOT_PATH)  # the whole page, kept as the test's artifact
    scene = screenshot_pixels(page, scene_only=True)
    grey = scene.astype(float).mean(axis=-1)
    assert grey.std() > 10, "the canvas is (nearly) uniform"
    rope, ring = colour_count(scene, ROPE_COLOR), colour_count(scene, RING_COLOR)
    assert rope > 400, f"only {rope} rope-coloured pixels in the scene"
    assert ring > 500, f"only {ring} ring-coloured pixels in the scene"
    assert viewer.loop.running and viewer.state.frame > 60


def test_keyboard_on_the_ring_angle_slider_turns_the_simulated_and_drawn_ring(page, viewer):
    thumb = slider(page, 0, 135)
    before_deg = math.degrees(viewer.state.ring.angle_rad)
    key = "ArrowRight" if before_deg < 130 else "ArrowLeft"
    thumb.focus()
    for _ in range(3):
        thumb.press(key)
    expected = before_deg + (3 if key == "ArrowRight" else -3)
    assert wait_until(lambda: abs(math.degrees(viewer.state.ring.angle_rad) - expected) < 1e-6), (
        f"ring angle stayed {math.degrees(viewer.state.ring.angle_rad):.1f} deg, expected {expected:.1f}"
    )
    axis = viewer.controller.sim.parameters()["ring_axis"][0]
    assert np.allclose(axis, viewer.state.ring.axis, atol=1e-6)  # the simulator collides with it
    assert wait_until(
        lambda: np.allclose(viewer.scene._ring.vertices, viewer.state.ring.mesh().vertices, atol=1e-6)
    )  # and the scene draws the same ring


def test_keyboard_on_the_stiffness_slider_changes_the_simulated_material(page, viewer):
    thumb = slider(page, -7, -2)
    before_ei = viewer.state.material.bend_stiffness_nm2
    before_compliance = float(viewer.controller.sim.parameters()["bend_compliance"][0])
    key = "ArrowLeft" if math.log10(before_ei) > -6.5 else "ArrowRight"
    thumb.focus()
    for _ in range(4):
        thumb.press(key)
    assert wait_until(lambda: abs(math.log10(viewer.state.material.bend_stiffness_nm2 / before_ei)) > 0.1), (
        "the simulated bending stiffness did not change"
    )
    after_compliance = float(viewer.controller.sim.parameters()["bend_compliance"][0])
    assert math.isclose(after_compliance, 0.012 / viewer.state.material.bend_stiffness_nm2, rel_tol=1e-5)
    assert after_compliance != before_compliance
    assert viewer.state.resets == 0


def arm_checkbox(page):
    """The Robot folder's Arm tick (found by its label: the Camera folder has a checkbox too)."""
    box = page.get_by_role("checkbox", name=re.compile(r"^Arm \(this browser"))
    assert box.count() == 1, f"expected one Arm checkbox, found {box.count()}"
    return box


def test_the_arm_renders_and_the_robot_folder_offers_run_and_stop(page, viewer):
    wait_for_scene(page)
    for name in ("STOP robot", "Plan", "Run on robot", "Restart bridge"):
        assert page.get_by_role("button", name=name).count() == 1, name
    assert page.get_by_text("connected · backend sim", exact=False).count() >= 1
    with_arm = screenshot_pixels(page, scene_only=True)
    viewer.arm.base.visible = False
    try:
        page.wait_for_timeout(1000)
        without_arm = screenshot_pixels(page, scene_only=True)
    finally:
        viewer.arm.base.visible = True
    changed = int(np.sum(np.abs(with_arm.astype(int) - without_arm.astype(int)).max(axis=-1) > 40))
    assert changed > 5000, f"hiding the arm changed only {changed} pixels: it is not drawn"
    assert len(viewer.arm.urdf._meshes) >= 8  # link0-7 and the hand, from the URDF


@pytest.mark.slow  # a 4 s motion, and every page action is slow under software WebGL
def test_plan_arm_and_run_on_robot_from_the_page_moves_the_arm_to_completion(page, viewer):
    link = viewer.robot
    page.get_by_role("button", name="Plan").click()
    assert wait_until(lambda: link.plan is not None, timeout_s=5), link.notice
    plan_id = link.plan.plan_id
    q0 = link.state.q.copy()
    arm_checkbox(page).click(force=True)
    assert wait_until(lambda: link.armed, timeout_s=3)
    page.get_by_role("button", name="Run on robot").click()
    assert wait_until(lambda: link.motion_active, timeout_s=3), link.notice
    assert wait_until(lambda: np.abs(link.state.q - q0).max() > 0.05, timeout_s=5)
    assert wait_until(lambda: not link.motion_active, timeout_s=20)
    assert link.state.motion["plan_id"] == plan_id and link.state.motion["state"] == "succeeded", link.result
    page.wait_for_timeout(1500)
    screenshot_pixels(page, path=ROBOT_SCREENSHOT_PATH)  # the arm holding the rope at the end pose
    assert page.get_by_text("result: motion", exact=False).count() >= 1


@pytest.mark.slow
def test_stop_from_the_page_halts_a_running_motion(page, viewer):
    link = viewer.robot
    if link.state.mode == "estopped":
        link.recover()
    # a slow plan (15 % of the joint limits, ~25 s) so that the STOP click lands mid-motion even
    # when software rendering on a loaded 2-core machine makes page clicks take seconds
    normal = link.options
    link.options = dataclasses.replace(normal, speed_scale=0.15)
    try:
        page.get_by_role("button", name="Plan").click()
        assert wait_until(lambda: link.plan is not None and not link.armed, timeout_s=5), link.notice
        arm_checkbox(page).click(force=True)
        assert wait_until(lambda: link.armed, timeout_s=3)
        page.get_by_role("button", name="Run on robot").click()
        assert wait_until(lambda: link.state.mode == "moving", timeout_s=5), link.notice
        page.get_by_role("button", name="STOP robot").click()
        assert wait_until(lambda: link.state.mode == "estopped" and not link.motion_active, timeout_s=5)
        assert link.state.motion["state"] == "stopped"
    finally:
        link.options = normal
        link.recover()


def test_missing_chromium_fails_with_the_install_command(monkeypatch):
    import browser

    monkeypatch.setattr(browser, "CHROMIUM_PATH", "/nonexistent/chromium")
    with pytest.raises(pytest.fail.Exception, match=r"apt-get install -y chromium"):
        browser.require_chromium()
