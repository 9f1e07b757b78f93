"""Issue 17's trust items in headless Chromium, two tabs on one workbench with its sim bridge:
arming is per browser (one tab's tick neither shows in nor arms the other), a plan made for
another scene does not run, the scene does not change under a running motion, and the result of
a run is the insertion's verdict beside the motion's state."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from browser import free_port, headless_page, slider, wait_for_scene, wait_until

from workbench.app import WorkbenchViewer
from workbench.app.robot import BridgeOptions

pytestmark = [pytest.mark.browser, pytest.mark.slow]


@pytest.fixture(scope="module")
def viewer():
    v = WorkbenchViewer(port=free_port(), robot=BridgeOptions(speed_scale=1.0)).start()
    yield v
    v.stop()


@pytest.fixture(scope="module")
def pages(viewer):
    with headless_page() as first:
        second = first.context.new_page()
        for p in (first, second):
            p.goto(viewer.url)
            p.get_by_text("Robot", exact=True).wait_for(timeout=30_000)
        wait_for_scene(first)
        assert wait_until(lambda: viewer.robot.connected, timeout_s=15), viewer.robot.status_line()
        yield first, second
        second.close()


def arm_box(page):
    """This page's Arm tick (the Camera folder has a checkbox too)."""
    box = page.get_by_role("checkbox", name=re.compile(r"^Arm \("))
    assert box.count() == 1, f"expected this browser's one Arm checkbox, found {box.count()}"
    return box


def plan_from(page, viewer) -> str:
    """Press Plan in ``page`` once the arm is idle at its ready pose; the new plan's id."""
    link = viewer.robot
    ready(viewer)
    before = link.plan_version
    page.get_by_role("button", name="Plan").click()
    assert wait_until(lambda: link.plan_version > before and link.plan is not None and not link.armed, timeout_s=10), (
        link.notice
    )
    return link.plan.plan_id


def arm_in(page, viewer) -> None:
    arm_box(page).click(force=True)
    assert wait_until(lambda: viewer.robot.armed, timeout_s=5)


def ready(viewer) -> None:
    link = viewer.robot
    assert wait_until(lambda: not link.motion_active and link.state.mode != "moving", timeout_s=30)
    if link.state.mode != "idle":
        link.recover()
    if np.abs(link.state.q - np.array(link.hello["ready_q"])).max() > 1e-3:
        client = link._client()
        client.wait_motion(client.home(speed_scale=1.0))


def test_one_browsers_arm_tick_neither_shows_in_nor_arms_another(pages, viewer):
    first, second = pages
    link = viewer.robot
    plan_from(first, viewer)
    q0 = link.state.q.copy()
    arm_in(first, viewer)
    first.wait_for_timeout(500)
    assert arm_box(second).is_checked() is False  # the other tab's own tick stays clear
    first_id = link.armed_by
    assert first_id is not None
    shown = lambda: first.get_by_text(f"control: browser #{first_id}", exact=False).count() >= 1  # noqa: E731
    assert wait_until(shown, timeout_s=10)  # a loaded software-rendered page may take its time
    second.get_by_role("button", name="Run on robot").click()
    assert wait_until(lambda: "Run refused" in link.notice, timeout_s=5), link.notice
    assert "per browser" in link.notice
    assert not link.armed  # another browser acting clears the standing tick
    first.wait_for_timeout(500)
    assert not link.motion_active and np.allclose(link.state.q, q0)
    assert wait_until(lambda: arm_box(first).is_checked() is False, timeout_s=5)


def test_a_plan_made_for_another_scene_is_refused(pages, viewer):
    first, _ = pages
    link = viewer.robot
    plan_id = plan_from(first, viewer)
    before = round(math.degrees(viewer.state.ring.angle_rad))
    thumb = slider(first, 0, 135)
    thumb.focus()
    thumb.press("ArrowRight" if before < 130 else "ArrowLeft")
    assert wait_until(lambda: round(math.degrees(viewer.state.ring.angle_rad)) != before)
    q0 = link.state.q.copy()
    arm_in(first, viewer)
    first.get_by_role("button", name="Run on robot").click()
    assert wait_until(lambda: "scene changed since Plan" in link.notice, timeout_s=5), link.notice
    assert "ring changed" in link.notice
    first.wait_for_timeout(500)
    assert not link.motion_active and np.allclose(link.state.q, q0)
    assert link.state.motion["plan_id"] != plan_id


def test_the_scene_holds_during_a_motion_and_the_result_is_the_insertions_verdict(pages, viewer):
    first, _ = pages
    link = viewer.robot
    plan_from(first, viewer)  # the demo primitive: it does not insert
    arm_in(first, viewer)
    first.get_by_role("button", name="Run on robot").click()
    assert wait_until(lambda: link.motion_active, timeout_s=5), link.notice
    ring = viewer.state.ring
    thumb = slider(first, 0, 135)
    thumb.focus()
    thumb.press("ArrowRight" if math.degrees(ring.angle_rad) < 130 else "ArrowLeft")
    assert wait_until(lambda: "a robot motion is running" in viewer.state.notice, timeout_s=5), viewer.state.notice
    assert viewer.state.ring == ring  # refused: the scene is the one that was planned
    assert wait_until(lambda: not link.motion_active, timeout_s=30)
    assert link.state.motion["state"] == "succeeded"  # the arm finished its motion...
    assert wait_until(lambda: link.verdict != "", timeout_s=5)
    assert link.verdict.startswith("not inserted")  # ...which did not insert the rope
    assert wait_until(lambda: first.get_by_text("verdict: not inserted", exact=False).count() >= 1, timeout_s=5)
    assert "finished" in link.result and "succeeded" not in link.result


def test_stop_stays_in_view_at_every_scroll_position_and_escape_presses_it(pages, viewer):
    first, _ = pages
    link = viewer.robot
    ready(viewer)
    stop = first.get_by_role("button", name="STOP robot")
    for folder in ("Ring", "Policy", "Camera", "Robot"):
        first.get_by_text(folder, exact=True).first.scroll_into_view_if_needed()
        first.wait_for_timeout(200)
        box = stop.bounding_box()
        assert box is not None and 0 <= box["y"] and box["y"] + box["height"] <= first.viewport_size["height"]
        on_top = first.evaluate(
            "([x, y]) => document.elementFromPoint(x, y)?.closest('button')?.textContent",
            [box["x"] + box["width"] / 2, box["y"] + box["height"] / 2],
        )
        assert on_top is not None and on_top.strip() == "STOP robot", (folder, on_top)
    count = link.notice_count
    thumb = slider(first, 0, 135)
    thumb.focus()  # whatever has focus
    first.keyboard.press("Escape")
    assert wait_until(lambda: link.notice_count > count and "STOP sent" in link.notice, timeout_s=5), link.notice
    assert wait_until(lambda: link.state.mode == "estopped", timeout_s=5)
    link.recover()


def test_arrow_keys_on_a_focused_slider_move_the_slider_and_not_the_camera(pages, viewer):
    first, _ = pages
    first.bring_to_front()  # a page in the background renders no frames: its camera would not move
    first.wait_for_timeout(500)
    clients = list(viewer.server.get_clients().values())
    before = {c.client_id: c.camera.position.copy() for c in clients}
    angle = round(math.degrees(viewer.state.ring.angle_rad))
    key, step = ("ArrowRight", 1) if angle < 130 else ("ArrowLeft", -1)
    thumb = slider(first, 0, 135)
    thumb.focus()
    for _ in range(5):
        thumb.press(key)
        first.wait_for_timeout(100)
    assert wait_until(lambda: round(math.degrees(viewer.state.ring.angle_rad)) == angle + 5 * step)
    first.wait_for_timeout(1000)  # camera updates reach the server within 50 ms
    for c in clients:
        assert np.allclose(c.camera.position, before[c.client_id], atol=1e-6), (before[c.client_id], c.camera.position)


def test_a_suggestion_for_an_earlier_scene_is_marked_stale_and_its_markers_go(pages, viewer):
    first, _ = pages
    first.bring_to_front()
    panel = viewer.policy_panel
    assert wait_until(lambda: viewer.flexibility.latest is not None, timeout_s=30)
    assert panel.suggest() is not None, viewer.state.notice
    assert viewer.markers.marker is not None and not panel.stale
    before = round(math.degrees(viewer.state.ring.angle_rad))
    thumb = slider(first, 0, 135)
    thumb.focus()
    thumb.press("ArrowRight" if before < 130 else "ArrowLeft")
    assert wait_until(lambda: panel.stale, timeout_s=5)
    assert viewer.markers.marker is None and panel.preflight_result is None
    assert wait_until(lambda: first.get_by_text("stale", exact=False).count() >= 1, timeout_s=5)


def test_the_page_says_what_it_is_and_its_sliders_have_names(pages, viewer):
    first, _ = pages
    assert first.title() == "DLO insertion workbench"
    assert first.get_by_text("Escape = STOP", exact=False).count() >= 1
    for name in ("angle [deg]", "radius [cm]", "x [cm]", "z [cm]"):
        assert first.get_by_role("slider", name=name, exact=True).count() == 1, name


def test_reset_save_and_load_scene_get_out_of_a_scene_and_keep_it(pages, viewer, tmp_path):
    first, _ = pages
    first.bring_to_front()
    ready(viewer)
    controller, panels = viewer.controller, viewer.panels
    panels._apply(lambda: controller.set_preset("silk"))
    panels._apply(lambda: controller.set_ring_angle_deg(60.0))
    with first.expect_download(timeout=45_000) as download:  # 15 s ran out on a loaded 2-core machine
        first.get_by_role("button", name="Save scene").click()
    saved = tmp_path / "scene.json"
    download.value.save_as(saved)
    text = json.loads(saved.read_text())
    assert text["rope"]["preset"] == "silk" and text["ring"]["angle_deg"] == pytest.approx(60.0)
    first.get_by_role("button", name="Reset scene").click()
    default = controller.config
    assert wait_until(lambda: viewer.state.preset == default.preset and viewer.state.ring == default.ring)
    assert np.allclose(viewer.state.gripper_target, default.gripper_pose)
    with first.expect_file_chooser(timeout=15_000) as chooser:
        first.get_by_role("button", name="Load scene").click()
    chooser.value.set_files(str(saved))
    assert wait_until(lambda: viewer.state.preset == "silk", timeout_s=15), viewer.state.notice
    assert math.degrees(viewer.state.ring.angle_rad) == pytest.approx(60.0)
    bad = dict(text, ring=dict(text["ring"], angle_deg=200.0))
    before = viewer.state.ring
    assert not panels.load_scene(json.dumps(bad).encode())
    assert "angle_deg = 200 deg is outside [0, 135]" in viewer.state.notice and viewer.state.ring == before
    assert not panels.load_scene(b"\xff not json")
    panels._apply(controller.reset_scene)
