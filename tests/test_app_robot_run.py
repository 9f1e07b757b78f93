"""Issue 17 item 8 for a robot run, in headless Chromium: Suggest, Plan, Arm and Run on the sim
bridge, as a person does; the run is recorded and saved under the runs folder with the plan it
executed, the arm's joints frame by frame (moving as the bridge reported) and the insertion's
verdict, which agrees with Table II's test on the last recorded rope; the Runs folder lists it."""

from __future__ import annotations

import re

import numpy as np
import pytest
from browser import free_port, wait_until, workbench_page

from sim.insertion import insertion_metrics
from workbench.app import WorkbenchViewer
from workbench.app.robot import POLICY_SOURCE, BridgeOptions
from workbench.app.runs import read_run

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.robot]


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    v = WorkbenchViewer(
        port=free_port(), robot=BridgeOptions(speed_scale=1.0), runs_dir=tmp_path_factory.mktemp("runs")
    )
    v.start()
    v.controller.set_preset("thick_nylon")  # a rope the shipped policy inserts
    v.controller.set_ring_angle_deg(45.0)
    yield v
    v.stop()


def test_a_robot_run_is_recorded_with_its_plan_the_arms_joints_and_the_insertions_verdict(viewer):
    with workbench_page(viewer, "Robot", {"width": 1280, "height": 1000}, robot_connected=True) as page:
        link = viewer.robot
        assert wait_until(lambda: viewer.flexibility.estimate_for(viewer.state.material) is not None, timeout_s=60)
        page.get_by_role("button", name="Suggest").click()
        assert wait_until(lambda: viewer.policy_panel.suggestion is not None, timeout_s=20), viewer.state.notice
        assert wait_until(lambda: not link.motion_active and link.state.mode == "idle", timeout_s=30)
        page.get_by_role("button", name="Plan").click()
        assert wait_until(lambda: link.plan is not None, timeout_s=30), link.notice
        assert link.plan_source == POLICY_SOURCE
        plan_id = link.plan.plan_id
        page.get_by_role("checkbox", name=re.compile(r"^Arm \(")).click(force=True)
        assert wait_until(lambda: link.armed, timeout_s=5)
        page.get_by_role("button", name="Run on robot").click()
        assert wait_until(lambda: link.motion_active, timeout_s=10), link.notice
        assert wait_until(lambda: len(viewer.saved_runs) == 1, timeout_s=120), (link.notice, viewer.state.notice)

    stem = viewer.saved_runs[0]
    for suffix in (".npz", ".viser", ".html"):
        assert (viewer.runs_dir / f"{stem}{suffix}").stat().st_size > 1000, suffix
    run = read_run(viewer.runs_dir / f"{stem}.npz")
    meta = run.meta
    assert meta["kind"] == "robot"
    assert meta["primitive"]["source"] == POLICY_SOURCE and meta["primitive"]["plan_id"] == plan_id
    assert meta["primitive"]["suggestion"]["grasp_index"] == viewer.policy_panel.suggestion.grasp_index
    assert "the arm completed its motion" in str(meta["motion"]), meta["motion"]  # the motion beside the verdict
    assert re.match(r"^(inserted|not inserted), average distance -?\d+\.\d cm", meta["verdict"]), meta["verdict"]
    # the arm moved as the bridge reported: joints recorded every frame and travelling
    assert run.frames > 60 and run.arm_q.shape == (run.frames, 7)
    assert np.ptp(run.arm_q, axis=0).max() > 0.2
    # the verdict is Table II's test on the rope as it was last recorded
    ring = run.ring_at(run.frames - 1)
    truth = insertion_metrics(
        run.rope_m[-1], ring.centre_m, ring.angle_rad, ring.inner_radius_m, ring.depth_m, max_stretch_ratio=1.5
    )
    assert bool(meta["metrics"]["success"]) == meta["verdict"].startswith("inserted")
    assert bool(truth["success"]) == bool(meta["metrics"]["success"])
    assert wait_until(lambda: stem in viewer.runs_panel.choice.options, timeout_s=10), viewer.runs_panel.choice.options
