"""The twin search in Suggest (issue 16, "In the workbench") in headless Chromium, with the shipped
policy and the sim bridge: "policy + twin search" runs off the GUI thread with a progress bar and
Cancel while the sliders stay live, then shows the candidates' success rates, the chosen grasp and
poses and the predicted success with its interval; Preflight and Plan use the chosen primitive;
Cancel leaves the suggestion as it was; the policy alone stays as it was.

The screenshot of a twin-search Suggest is kept in /tmp (the README's comes from it)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from browser import free_port, screenshot_pixels, slider, wait_until, workbench_page

from models.twin_search import SearchConfig
from workbench.app import WorkbenchViewer
from workbench.app.policy_panel import POLICY_METHOD, SEARCH_METHOD
from workbench.app.robot import BridgeOptions, suggestion_primitive

pytestmark = [pytest.mark.browser, pytest.mark.slow]

SEARCH_SCREENSHOT_PATH = "/tmp/search_suggest.png"


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    v = WorkbenchViewer(
        port=free_port(), robot=BridgeOptions(speed_scale=1.0), runs_dir=tmp_path_factory.mktemp("runs")
    ).start()
    v.controller.set_preset("thin_nylon")  # a floppy rope at a high angle: where the search matters
    v.controller.set_ring_angle_deg(90.0)
    # four times the default exploration (about 20 s here instead of 6): long enough to move a
    # slider in the browser while it runs; session 11's deepening (3 rounds of 16), so that the
    # test's length does not follow the default's; no library: a library primitive that inserts
    # ends this scene's search in a few seconds, before a key press has moved the slider
    v.policy.search_config = SearchConfig(explore_candidates=128, deepen_rounds=3, deepen_candidates=16, library="none")
    yield v
    v.stop()


@pytest.fixture(scope="module")
def page(viewer):
    with workbench_page(viewer, "Policy", {"width": 1280, "height": 1000}) as page:
        assert wait_until(lambda: viewer.flexibility.estimate_for(viewer.state.material) is not None, timeout_s=60)
        yield page


def choose(page, viewer, method: str) -> None:
    """Pick ``method`` in the "Suggest with" dropdown, as a person does."""
    inputs = page.locator('input[aria-haspopup="listbox"]')
    box = next(
        (inputs.nth(k) for k in range(inputs.count()) if inputs.nth(k).input_value() in (POLICY_METHOD, SEARCH_METHOD)),
        None,
    )
    assert box is not None, "no 'Suggest with' dropdown on the page"
    box.click()
    page.get_by_role("option", name=method, exact=True).click()
    assert wait_until(lambda: viewer.policy_panel.method.value == method, timeout_s=5)


def hold_progress(panel, monkeypatch) -> tuple[threading.Event, list]:
    """Make the search's progress reports wait for the returned event (set it to let the search
    go on); the list records the reports that came, so a test can check that the hold held."""
    go_on, held = threading.Event(), []
    report = panel._search_progressed

    def held_report(done: int, total: int, stage: str) -> None:
        held.append(done)
        go_on.wait(timeout=120)
        report(done, total, stage)

    monkeypatch.setattr(panel, "_search_progressed", held_report)
    return go_on, held


def test_twin_search_suggests_shows_its_evidence_and_preflight_and_plan_use_it(page, viewer, monkeypatch):
    panel = viewer.policy_panel
    choose(page, viewer, SEARCH_METHOD)
    z0 = viewer.state.gripper_target[2]
    # the search's first progress report waits until the slider has moved, so that "the sliders stay
    # live while it searches" does not depend on how fast this machine searches (CI's 2 cores once
    # finished the search before the key press arrived)
    slider_moved, held = hold_progress(panel, monkeypatch)
    try:
        page.get_by_role("button", name="Suggest").click()
        assert wait_until(lambda: panel.searching, timeout_s=10), viewer.state.notice
        assert panel.search_progress.visible and panel.cancel_button.visible
        page.get_by_role("button", name="Cancel search").wait_for(timeout=10_000)
        thumb = slider(page, 5, 80)  # gripper height [cm]: the sliders stay live while it searches
        thumb.focus()
        thumb.press("ArrowLeft")  # one step, 0.5 cm (a key press takes seconds in a loaded software-rendered browser)
        assert wait_until(lambda: viewer.state.gripper_target[2] < z0 - 0.001, timeout_s=20)
        assert panel.searching, f"the search ended before the slider moved: {panel.search_info.content}"
    finally:
        slider_moved.set()
    assert wait_until(lambda: panel.search_progress.value > 0, timeout_s=60)
    assert held, "the search never reported progress through the held report"
    assert panel.wait_search(timeout_s=120)
    d = panel.decision
    assert d is not None and d.action is not None, panel.search_info.content
    s = panel.suggestion
    np.testing.assert_allclose(s.action, d.action, atol=1e-6)  # the chosen primitive is the suggestion
    assert viewer.markers.grasp_index == s.grasp_index
    page.get_by_text("predicted success", exact=False).first.wait_for(timeout=10_000)
    lo, hi = d.predicted_interval
    assert f"{100 * lo:.0f}-{100 * hi:.0f} %" in panel.search_info.content
    xs, ys = panel.search_plot.data
    assert panel.search_plot.visible and ys.max() >= 1 and ys.sum() / 2 == len(d.candidates)
    page.mouse.move(400, 950)  # no tooltip over the panel
    page.get_by_text("searched candidates", exact=False).first.scroll_into_view_if_needed()
    page.wait_for_timeout(700)
    screenshot_pixels(page, path=SEARCH_SCREENSHOT_PATH)
    page.get_by_role("button", name="Preflight", exact=True).click()
    assert wait_until(lambda: panel.twin_preflight_result is not None, timeout_s=90), panel.preflight_info.content
    assert "on the twin search's twins" in panel.preflight_info.content  # Preflight reuses the search's twins
    page.get_by_role("button", name="Plan").click()
    link = viewer.robot
    assert wait_until(lambda: link.plan is not None or "refused" in link.notice, timeout_s=20), link.notice
    assert link.plan is not None, link.notice  # the search only returns what the planner accepts
    assert link.plan_primitive == suggestion_primitive(s, rope_diameter_m=2 * viewer.state.material.radius_m)


def test_cancel_leaves_the_suggestion_and_the_policy_alone_is_unchanged(page, viewer, monkeypatch):
    panel = viewer.policy_panel
    choose(page, viewer, POLICY_METHOD)
    page.get_by_role("button", name="Suggest").click()
    assert wait_until(lambda: panel.decision is None and panel.suggestion is not None, timeout_s=10)
    s = panel.suggestion
    state = viewer.state
    f = viewer.flexibility.estimate_for(state.material).gnn_per_m
    np.testing.assert_allclose(s.action, viewer.policy.suggest(state.ring, state.material, f).action)
    choose(page, viewer, SEARCH_METHOD)
    cancel_clicked, _ = hold_progress(panel, monkeypatch)  # the search cannot end before Cancel
    try:
        page.get_by_role("button", name="Suggest").click()
        # on a loaded machine the search's thread can take a while to start: wait for it, and say why not
        assert wait_until(lambda: panel.searching, timeout_s=60), (viewer.state.notice, panel.search_info.content)
        page.get_by_role("button", name="Cancel search").click(timeout=60_000)
        assert wait_until(lambda: panel._cancel.is_set(), timeout_s=20)
    finally:
        cancel_clicked.set()
    assert panel.wait_search(timeout_s=60)
    assert "cancelled" in panel.search_info.content
    assert panel.suggestion is s and panel.decision is None
    page.get_by_text("twin search cancelled", exact=False).first.wait_for(timeout=10_000)
