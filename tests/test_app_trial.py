"""The Trial action (issue 18, "In the workbench") in headless Chromium, on one workbench with its
sim bridge and the shipped policy: Trial needs this browser's Arm tick; a trial shows the rendered
frame with the perceived rope, f and the ring beside the truth, then the arm executing with the
page's rope following it, then the outcome, listed with its reason; STOP mid-trial stops the arm and
the trial ends as an execution failure.

The screenshot of a trial in the page is kept in /tmp (the README's comes from it)."""

from __future__ import annotations

import re
import time

import pytest
from browser import free_port, screenshot_pixels, wait_until, workbench_page

from workbench.app import WorkbenchViewer
from workbench.app.robot import BridgeOptions

pytestmark = [pytest.mark.browser, pytest.mark.slow]

TRIAL_SCREENSHOT_PATH = "/tmp/trial_page.png"
OUTCOME_SCREENSHOT_PATH = "/tmp/trial_outcome.png"
LOADED = BridgeOptions(speed_scale=1.0, heartbeat_timeout_s=2.0)
"""Full speed; a heartbeat timeout this 2-core machine under other jobs' load keeps (at 0.5 s a
loaded machine stopped the trial's motion as heartbeat_lost: a refusal, not what is tested)."""


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    v = WorkbenchViewer(port=free_port(), robot=LOADED, runs_dir=tmp_path_factory.mktemp("runs")).start()
    yield v
    v.stop()


@pytest.fixture(scope="module")
def page(viewer):
    with workbench_page(viewer, "Trial", {"width": 1280, "height": 1000}, robot_connected=True) as page:
        yield page


def arm(page, viewer) -> None:
    box = page.get_by_role("checkbox", name=re.compile(r"^Arm \("))
    box.click(force=True)
    assert wait_until(lambda: viewer.robot.armed, timeout_s=5)


def press_trial(page) -> None:
    page.get_by_role("button", name="Trial", exact=True).click()


def idle(viewer) -> None:
    link = viewer.robot
    assert wait_until(lambda: not viewer.trial.running and not link.motion_active, timeout_s=90)
    if link.state.mode != "idle":
        link.recover()


def test_the_idle_arm_drawn_is_the_bridges_and_a_run_from_the_page_starts_there(page, viewer):
    """Issue 17 item 7: the simulated bridge's idle arm is placed where the page draws it holding the
    rope, so Plan starts from the drawn arm and the drawn arm does not jump when Run starts."""
    import numpy as np

    idle(viewer)
    link = viewer.robot
    assert wait_until(
        lambda: (
            viewer.holding
            and link.placements >= 1
            and np.allclose(link.state.q, viewer.arm.configuration[:7], atol=1e-6)
        ),
        timeout_s=15,
    )
    drawn = viewer.arm.configuration[:7].copy()
    page.get_by_role("button", name="Plan", exact=True).click()
    assert wait_until(lambda: link.plan is not None, timeout_s=15), link.notice
    assert np.allclose(link.plan.q[0], drawn, atol=1e-6)
    arm(page, viewer)
    page.get_by_role("button", name="Run on robot").click()
    assert wait_until(lambda: link.motion_active, timeout_s=10), link.notice
    path, off, t_end = link.plan.q, [], time.monotonic() + 1.5
    while time.monotonic() < t_end:  # every arm drawn as the motion starts lies on the planned path
        q = viewer.arm.configuration[:7]
        off.append(float(np.abs(path - q).max(axis=1).min()))
        time.sleep(0.005)
    assert max(off) < 0.05, f"the drawn arm left the planned path by {max(off):.2f} rad when Run started"
    idle(viewer)


def test_trial_without_the_arm_tick_is_refused_in_words(page, viewer):
    idle(viewer)
    press_trial(page)
    assert wait_until(lambda: "Trial refused: tick Arm first" in viewer.robot.notice, timeout_s=10), viewer.robot.notice
    assert not viewer.trial.running


def test_a_trial_shows_the_frame_perception_the_arm_executing_and_the_outcome(page, viewer):
    idle(viewer)
    link, trial = viewer.robot, viewer.trial
    done = len(trial.trials)
    arm(page, viewer)
    press_trial(page)
    assert wait_until(lambda: trial.running, timeout_s=10), link.notice
    assert not link.armed  # one confirmation, one motion
    # the frame and the perceived rope first, f and the ring beside the truth
    page.get_by_text("perceived f", exact=False).first.wait_for(timeout=60_000)
    assert viewer.trial_panel.picture.visible and trial.view.frame_rgb is not None
    assert "truth: label" in viewer.trial_panel.perceived.content
    # then the arm executing, the page's rope following its TCP, the scene locked
    assert wait_until(lambda: link.state.mode == "moving" and trial.view.stage == "execution", timeout_s=60)
    assert wait_until(lambda: viewer.state.following, timeout_s=5)
    assert wait_until(lambda: 50 < viewer.trial_panel.progress.value < 90, timeout_s=30), (
        viewer.trial_panel.progress.value
    )  # the bar follows the bridge's motion
    screenshot_pixels(page, path=TRIAL_SCREENSHOT_PATH)
    # then the outcome, listed with its reason
    assert wait_until(lambda: len(trial.trials) == done + 1, timeout_s=90)
    last = trial.trials[0]
    assert last.success or last.failed_stage in ("insertion", "plan", "rope"), last.outcome()
    assert wait_until(lambda: f"| {last.number} |" in viewer.trial_panel.history.content, timeout_s=5)
    page.get_by_text("inserted" if last.success else last.failed_stage, exact=False).first.wait_for(timeout=10_000)
    assert link.verdict.startswith(f"trial {last.number}:")
    page.get_by_text("estimation frame", exact=False).first.scroll_into_view_if_needed()
    page.wait_for_timeout(500)
    screenshot_pixels(page, path=OUTCOME_SCREENSHOT_PATH)


def test_stop_mid_trial_stops_the_arm_and_the_trial_is_an_execution_failure(page, viewer):
    idle(viewer)
    link, trial = viewer.robot, viewer.trial
    arm(page, viewer)
    press_trial(page)
    assert wait_until(
        lambda: trial.running and trial.view.stage == "execution" and link.state.mode == "moving", timeout_s=60
    ), (trial.view and trial.view.outcome(), link.notice)
    page.get_by_role("button", name="STOP robot").click()
    assert wait_until(lambda: not trial.running, timeout_s=20)
    last = trial.trials[0]
    assert last.failed_stage == "execution" and "stopped" in last.reason, last.outcome()
    assert link.state.mode == "estopped"
    page.get_by_text("execution", exact=False).first.wait_for(timeout=10_000)
    link.recover()
