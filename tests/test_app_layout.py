"""``dlo workbench --layout paper`` in headless Chromium (issue 15 section 1): without a shipped
paper-layout policy the Policy folder says so and the rest of the page works; with one, Suggest
decodes its action in the paper layout's rectangles; Plan and Run on the arm are refused in
words, because the paper layout's picker is not an arm."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
from browser import free_port, headless_page, wait_for_scene, wait_until
from test_app_models import untrained_policy

from workbench.app import WorkbenchViewer, cli
from workbench.app.robot import PAPER_LAYOUT_REFUSAL, BridgeOptions

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def paper_policy(folder) -> str:
    """An untrained SAC checkpoint whose run says it was trained in the paper layout."""
    path = untrained_policy(folder / "untrained_sac.zip")
    (folder / "history.json").write_text(json.dumps({"config": {"layout": "paper"}}))
    return path


def test_the_cli_takes_a_layout_and_defaults_to_the_arm():
    import argparse

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    assert parser.parse_args([]).layout == "arm"
    assert parser.parse_args(["--layout", "paper"]).layout == "paper"


def test_paper_layout_without_its_policy_says_how_to_make_one(monkeypatch, tmp_path):
    import workbench.app.policy as page_policy

    monkeypatch.setattr(page_policy, "default_policy_path", lambda layout="arm": tmp_path / f"{layout}_missing.pt")
    advisor = page_policy.PolicyAdvisor(layout="paper")
    assert not advisor.available
    assert "no paper-layout policy is shipped yet" in advisor.error and "--layout paper" in advisor.error


def test_paper_layout_loads_its_shipped_policy_and_refuses_the_arm_in_words():
    viewer = WorkbenchViewer(port=free_port(), robot=BridgeOptions(speed_scale=1.0), layout="paper").start()
    try:
        with headless_page() as page:
            page.goto(viewer.url)
            page.get_by_text("Robot", exact=True).wait_for(timeout=30_000)
            wait_for_scene(page)
            assert viewer.policy.available, viewer.policy.error
            assert pathlib.Path(viewer.policy.path).name.startswith("paper_theta-")
            assert not viewer.policy_panel.suggest_button.disabled
            page.get_by_role("button", name="Plan").click()
            assert wait_until(lambda: PAPER_LAYOUT_REFUSAL in viewer.robot.notice, timeout_s=10), viewer.robot.notice
            assert viewer.robot.plan is None
            page.get_by_text("the paper layout's picker is not an arm", exact=False).first.wait_for(timeout=10_000)
            page.get_by_role("button", name="Trial", exact=True).click()
            assert wait_until(lambda: "Trial refused: " + PAPER_LAYOUT_REFUSAL in viewer.robot.notice, timeout_s=10), (
                viewer.robot.notice
            )
            assert not viewer.trial.running
            # the rest works: a ring-angle slider still moves the simulated ring
            angle = viewer.state.ring.angle_rad
            viewer.panels.ring_angle.value = viewer.panels.ring_angle.value + 10
            assert wait_until(lambda: viewer.state.ring.angle_rad != angle, timeout_s=5)
    finally:
        viewer.stop()


def test_paper_layout_suggests_in_its_rectangles_and_an_arm_policy_is_refused(tmp_path):
    from sim.primitive import decode_action, layout_config
    from workbench.app.policy import PolicyAdvisor

    (tmp_path / "arm").mkdir()
    (tmp_path / "paper").mkdir()
    refused = PolicyAdvisor(untrained_policy(tmp_path / "arm" / "arm.zip"), layout="paper")
    assert not refused.available and "'arm' task layout" in refused.error
    viewer = WorkbenchViewer(
        port=free_port(),
        robot=BridgeOptions(speed_scale=1.0),
        layout="paper",
        policy_path=paper_policy(tmp_path / "paper"),
    ).start()
    try:
        with headless_page() as page:
            page.goto(viewer.url)
            page.get_by_text("Policy", exact=True).wait_for(timeout=30_000)
            wait_for_scene(page)
            assert wait_until(lambda: viewer.flexibility.latest is not None, timeout_s=60)
            page.get_by_role("button", name="Suggest").click()
            assert wait_until(lambda: viewer.policy_panel.suggestion is not None, timeout_s=20), viewer.state.notice
            s = viewer.policy_panel.suggestion
            ring = s.ring
            paper = decode_action(
                s.action[None], np.array(ring.centre_m), ring.angle_rad, len(s.rope_m), layout_config("paper")
            )
            np.testing.assert_allclose(s.start_pose, paper["start_pose"][0], atol=1e-9)
            assert "paper layout" in viewer.policy_panel.status.content
            page.get_by_role("button", name="Run on robot").click()
            assert wait_until(
                lambda: "Run on robot refused: " + PAPER_LAYOUT_REFUSAL in viewer.robot.notice, timeout_s=10
            ), viewer.robot.notice
            assert not viewer.robot.motion_active
    finally:
        viewer.stop()
