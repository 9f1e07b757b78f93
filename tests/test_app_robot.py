"""The Robot panel against a real sim-backend bridge process (loopback, free ports): Plan draws the
planned TCP path, Run needs the Arm tick, a run moves the arm and the rope's gripper follows its TCP,
STOP halts it, and a killed bridge shows as disconnected until Restart brings it back.

Buttons are pressed server-side (``button.value = True`` runs the click callbacks, as a browser
click does); the page itself is tested in test_app_browser.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from browser import free_port, wait_until
from test_app_models import untrained_policy

import workbench.app.robot as robot_module
from sim.primitive import GRASP_PITCH_RAD
from workbench.app import WorkbenchViewer, cli
from workbench.app.robot import DEMO_SOURCE, POLICY_SOURCE, BridgeOptions, RobotLink, suggestion_primitive, task_pose
from workbench.bridge.frames import held_point
from workbench.bridge_messages import clamp_pose

FAST = BridgeOptions(speed_scale=1.0)
"""Plans at Franka's full limits: the demo primitive then takes about 4 s instead of 10."""
REACHABLE_GRASP_X_M = -0.04
REACHABLE_START = (0.0, 0.0, 0.3, 0.2)
REACHABLE_END = (0.05, 0.0, 0.25, 0.3)
"""Bridge poses (x, y, z, hand rotation: 0 = from above) of a primitive the bridge plans from the ready pose
with the default ring; the suggestion carries them as task poses (clamp pitch + GRASP_PITCH_RAD). The untrained policy's
own (grasp near the rope's middle, 0.29 m in front of the base; start pitched -87 deg) gets "no IK
solution" from the bridge, which is what a refusal looks like, not what this test is about."""


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    policy = untrained_policy(tmp_path_factory.mktemp("policy") / "untrained_sac.zip")
    v = WorkbenchViewer(port=free_port(), robot=FAST, policy_path=policy).start()
    assert wait_until(lambda: v.robot.connected, timeout_s=10), v.robot.status_line()
    yield v
    v.stop()


def press(button) -> None:
    button.value = True


def wait_idle(link: RobotLink, timeout_s: float = 30.0) -> None:
    assert wait_until(
        lambda: not link.motion_active and link.state is not None and link.state.mode != "moving", timeout_s=timeout_s
    ), link.motion_line()


def test_cli_flags_default_to_the_simulated_robot_and_a_started_bridge():
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args([])
    assert (args.robot, args.robot_ip, args.no_bridge) == ("sim", None, False)
    args = parser.parse_args(["--robot", "franka", "--robot-ip", "172.16.0.2", "--no-bridge"])
    assert (args.robot, args.robot_ip, args.no_bridge) == ("franka", "172.16.0.2", True)
    assert BridgeOptions("franka", "172.16.0.2").bridge_args()[:2] == ["--backend", "franka"]
    assert "172.16.0.2" in BridgeOptions("franka", "172.16.0.2").bridge_args()
    assert "127.0.0.1" in BridgeOptions().bridge_args()  # loopback only


def test_status_shows_the_connected_sim_bridge_and_the_arm_at_its_joints(viewer):
    viewer.robot_panel.refresh()
    status = viewer.robot_panel.status.content
    assert "**connected**" in status and "backend sim" in status and "robot panda" in status, status
    assert "mode idle" in status
    # idle, the simulated arm is drawn holding the rope at the clamp (test_app_runs), not at the
    # ready joints beside a floating clamp; moving, at the joints the bridge reports (below)
    assert wait_until(lambda: viewer.arm.configuration is not None and viewer.holding)
    assert viewer.robot_panel.stop.visible and viewer.robot_panel.run.visible


def test_the_bridges_idle_arm_is_the_arm_drawn_holding_the_rope(viewer):
    """Issue 17 item 7: the simulated bridge is placed (``set_joints``) where the page draws the arm
    holding the rope, so a plan starts from the drawn arm and the first Run does not jump."""
    link = viewer.robot
    assert wait_until(
        lambda: (
            viewer.holding
            and link.placements >= 1
            and link.state is not None
            and np.allclose(link.state.q, viewer.arm.configuration[:7], atol=1e-6)
        ),
        timeout_s=10,
    ), (link.state.q if link.state else None, viewer.arm.configuration, link.notice)
    s = viewer.controller.snapshot()
    assert np.allclose(task_pose(link.state.tcp_sim)[:3], s.gripper_pose[:3], atol=1e-3)
    plan = link.make_plan(robot_module.demo_primitive(s.positions_m[s.grasp_index], s.gripper_pose))
    assert plan is not None, link.notice
    assert np.allclose(plan.q[0], viewer.arm.configuration[:7], atol=1e-6)


def test_plan_returns_a_trajectory_and_draws_its_tcp_path(viewer):
    link, panel = viewer.robot, viewer.robot_panel
    press(panel.plan_button)
    plan = link.plan
    assert plan is not None, link.notice
    assert plan.q.shape[1] == 7 and len(plan.t) > 20
    assert [s.get("name", s.get("action")) for s in plan.steps][-1] == "insert"
    end = viewer.state.gripper_pose
    assert np.allclose(plan.tcp_sim[-1, :3], end[:3] - [0, 0, 0.10], atol=2e-3)  # lowered by 10 cm
    assert math.isclose(plan.tcp_sim[-1, 3], -math.pi / 2, abs_tol=1e-3)  # the hand turned by -90 degrees
    assert wait_until(
        lambda: viewer.arm.plan_points is not None and len(viewer.arm.plan_points) == len(plan.tcp_sim) - 1
    )
    assert np.allclose(viewer.arm.plan_points[-1, 1], plan.tcp_sim[-1, :3], atol=1e-5)
    assert plan.plan_id in panel.plan_info.content


def test_run_without_arming_is_refused_with_a_notice(viewer):
    link, panel = viewer.robot, viewer.robot_panel
    press(panel.plan_button)
    q0 = link.state.q.copy()
    link.set_armed(False)
    count = link.notice_count
    press(panel.run)
    assert link.notice_count == count + 1 and "Arm" in link.notice
    assert "Arm" in viewer.panels.notice.content  # shown in the Status folder too
    time.sleep(0.3)
    assert not link.motion_active and link.state.mode == "idle"
    assert np.allclose(link.state.q, q0)


@pytest.mark.slow  # the whole primitive at full speed: about 4 s
def test_armed_run_moves_the_arm_and_the_gripper_follows_its_tcp_to_the_end_pose(viewer):
    link, panel = viewer.robot, viewer.robot_panel
    press(panel.plan_button)
    plan = link.plan
    q0 = link.state.q.copy()
    link.set_armed(True)  # a caller without a browser (the page: each browser its own tick)
    press(panel.run)
    assert link.motion_active, link.notice
    assert not link.armed  # one confirmation, one motion
    assert wait_until(lambda: np.abs(link.state.q - q0).max() > 0.05, timeout_s=5)
    # Mid-motion (after the first catch-up) the simulated gripper is where the arm's TCP is.
    assert wait_until(lambda: link.state.motion["progress"] > 0.3, timeout_s=10)
    gaps = []
    for _ in range(10):
        gaps.append(np.linalg.norm(viewer.state.gripper_pose[:3] - np.array(link.state.tcp_sim[:3])))
        time.sleep(0.05)
    assert viewer.state.following
    assert np.median(gaps) < 0.03, gaps  # within a few frames of TCP travel
    wait_idle(link)
    assert link.state.motion["state"] == "succeeded", (link.result, link.state.last_error)
    assert "finished" in link.result
    assert np.allclose(link.state.q, plan.q_end, atol=1e-3)
    end = task_pose(plan.tcp_sim[-1])  # the bridge's TCP pose as the clamp's (pitch + GRASP_PITCH_RAD)
    assert wait_until(lambda: np.allclose(viewer.state.gripper_pose, end, atol=2e-3), timeout_s=2), (
        viewer.state.gripper_pose,
        end,
    )
    held = viewer.state.positions_m[viewer.state.grasp_index]
    assert np.allclose(held, plan.tcp_sim[-1, :3], atol=2e-3)  # the rope's clamp came along
    assert wait_until(lambda: not viewer.state.following, timeout_s=1)


def test_stop_halts_a_running_motion_and_latches_until_recover(viewer):
    link, panel = viewer.robot, viewer.robot_panel
    press(panel.plan_button)
    assert link.plan is not None, link.notice
    link.set_armed(True)  # a caller without a browser (the page: each browser its own tick)
    press(panel.run)
    assert wait_until(lambda: link.state.mode == "moving", timeout_s=3)
    time.sleep(0.5)
    press(panel.stop)
    assert wait_until(lambda: link.state.mode == "estopped" and not link.motion_active, timeout_s=3)
    assert link.state.motion["state"] == "stopped" and "stopped" in link.result
    q = link.state.q.copy()
    time.sleep(0.3)
    assert np.allclose(link.state.q, q, atol=1e-6)  # it stays stopped
    assert np.abs(link.state.dq).max() < 1e-6
    press(panel.recover)
    assert wait_until(lambda: link.state.mode == "idle", timeout_s=2)
    # The stopped motion is history now, not the bridge's state: the page says so.
    assert "recovered" in link.notice and link.result.endswith("recovered since"), (link.notice, link.result)


def test_a_killed_bridge_shows_disconnected_and_restart_brings_it_back(viewer):
    link, panel = viewer.robot, viewer.robot_panel
    old = link.process
    old.process.kill()
    assert wait_until(lambda: not link.connected, timeout_s=2)
    assert wait_until(lambda: "**disconnected**" in panel.status.content, timeout_s=2), panel.status.content
    count = link.notice_count
    press(panel.plan_button)
    assert link.notice_count > count and "disconnected" in link.notice
    press(panel.restart)
    assert wait_until(lambda: link.connected, timeout_s=15), link.status_line()
    assert link.process is not old and link.process.process.poll() is None
    assert wait_until(lambda: "**connected**" in panel.status.content, timeout_s=2)
    press(panel.plan_button)
    assert link.plan is not None, link.notice


@pytest.fixture
def suggested(viewer):
    """The Policy panel's suggestion for the current scene, moved to poses the arm reaches; cleared
    afterwards so that Plan goes back to the demo primitive."""
    policy = viewer.policy_panel
    assert wait_until(lambda: viewer.flexibility.latest is not None, timeout_s=15)
    s = policy.suggest()
    assert s is not None, viewer.state.notice
    grasp = int(np.argmin(np.abs(s.rope_m[:, 0] - REACHABLE_GRASP_X_M)))
    to_task = np.array([0.0, 0.0, 0.0, GRASP_PITCH_RAD])
    policy.suggestion = dataclasses.replace(
        s, grasp_index=grasp, start_pose=np.array(REACHABLE_START) + to_task, end_pose=np.array(REACHABLE_END) + to_task
    )
    yield policy.suggestion
    policy.suggestion = None


def test_plan_sends_the_policy_suggestion_and_says_which_primitive_is_planned(viewer, suggested):
    link, panel, policy = viewer.robot, viewer.robot_panel, viewer.policy_panel
    policy.suggestion = None
    press(panel.plan_button)
    assert link.plan is not None and link.plan_source == DEMO_SOURCE, link.notice
    assert "**demo primitive**" in panel.plan_info.content and "press Suggest" in panel.plan_info.content

    policy.suggestion = suggested
    press(panel.plan_button)
    plan = link.plan
    assert plan is not None and link.plan_source == POLICY_SOURCE, link.notice
    assert "**policy suggestion**" in panel.plan_info.content and plan.plan_id in panel.plan_info.content
    sent = link.plan_primitive
    diameter = 2 * viewer.state.material.radius_m  # by which a real hand checks its grasp
    assert sent == suggestion_primitive(suggested, viewer.policy.primitive, diameter)  # decoded and sent in one layout
    assert sent["rope_diameter_m"] == pytest.approx(diameter)
    assert sent["grasp_m"] == pytest.approx(suggested.rope_m[suggested.grasp_index].tolist())
    for key, pose in (("start", REACHABLE_START), ("end", REACHABLE_END)):
        assert sent[key] == {"position_m": pytest.approx(list(pose[:3])), "hand_rotation_rad": pytest.approx(pose[3])}
    assert sent["lift_height_m"] == viewer.policy.primitive.lift_height_m == pytest.approx(0.30)  # the layout's lift
    # The bridge planned exactly these poses (simulator frame, through T_base_sim and back): the
    # descent ends above the grasp particle, where the finger pads clear the table (10.5 mm), and
    # the rope, held that much below the TCP, starts the insertion at the start pose and ends at the
    # end, as a trial's would (tests/test_bridge_seam.py).
    starts = {s["name"]: s["t_start_s"] for s in plan.steps if s["type"] == "segment"}
    at = lambda t: plan.tcp_sim[int(np.argmin(np.abs(plan.t - t)))]  # noqa: E731
    grasp_tcp = [sent["grasp_m"][0], sent["grasp_m"][1], max(sent["grasp_m"][2], 0.0105)]
    assert np.allclose(at(starts["lift"])[:3], grasp_tcp, atol=2e-3)
    assert plan.held_below_tcp_m == pytest.approx(0.0105 - sent["grasp_m"][2], abs=1e-3)
    assert np.allclose(held_point(at(starts["insert"]), plan.held_below_tcp_m), REACHABLE_START, atol=2e-3)
    assert np.allclose(held_point(plan.tcp_sim[-1], plan.held_below_tcp_m), REACHABLE_END, atol=2e-3)

    viewer.panels.ring_x.value = viewer.panels.ring_x.value + 1.0  # the suggestion no longer fits the scene:
    press(panel.plan_button)  # Plan asks the policy anew (its own poses may then be refused, with a notice)
    assert policy.suggestion is not suggested and policy.suggestion.ring == viewer.state.ring
    viewer.panels.ring_x.value = viewer.panels.ring_x.value - 1.0


@pytest.mark.slow  # the whole primitive at full speed: about 6 s
def test_running_the_planned_suggestion_moves_the_arm_and_the_rope_to_its_end_pose(viewer, suggested):
    link, panel = viewer.robot, viewer.robot_panel
    if link.state.mode != "idle":
        link.recover()
    press(panel.plan_button)
    assert link.plan_source == POLICY_SOURCE, link.notice
    link.set_armed(True)  # a caller without a browser (the page: each browser its own tick)
    press(panel.run)
    assert link.motion_active, link.notice
    wait_idle(link)
    assert link.state.motion["state"] == "succeeded", (link.result, link.state.last_error)
    # the page's clamp follows the rope the arm's hand holds, 8 mm below its TCP: to the suggestion's end
    assert link.plan.held_below_tcp_m > 0.005
    end = np.array(REACHABLE_END) + [0.0, 0.0, 0.0, GRASP_PITCH_RAD]  # the suggestion's end clamp pose
    assert wait_until(lambda: np.allclose(viewer.state.gripper_pose, end, atol=2e-3), timeout_s=2)
    held = viewer.state.positions_m[viewer.state.grasp_index]
    assert np.allclose(held, REACHABLE_END[:3], atol=2e-3)


def test_a_bridge_that_cannot_start_shows_why():
    link = RobotLink(BridgeOptions(robot="franka"))  # no --robot-ip: the bridge refuses to start
    try:
        assert not link.start()
        assert not link.connected
        assert "robot-ip" in link.status_line() and "**disconnected**" in link.status_line()
        assert "did not start" in link.notice
    finally:
        link.close()


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(c) for c in f.read().split()]


def test_ctrl_c_stops_the_workbench_and_its_bridge_process():
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "workbench.app", "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if "Ctrl-C stops" in line:
                break
        children = _children(proc.pid)
        assert len(children) == 1, "".join(lines)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    out = "".join(lines) + out
    assert proc.returncode == 0, out
    assert "robot bridge (sim) on tcp://127.0.0.1:" in out and "stopped" in out
    assert "Traceback" not in out, out
    assert wait_until(lambda: not os.path.exists(f"/proc/{children[0]}"), timeout_s=5), (
        f"the bridge process {children[0]} outlived the workbench"
    )


def test_decimated_arm_meshes_keep_their_shape_and_colour_with_fewer_triangles():
    import trimesh

    from workbench.app.arm import decimate

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.05)  # 20480 faces
    sphere.visual = trimesh.visual.ColorVisuals(sphere, face_colors=(64, 64, 64, 255))
    small = decimate(sphere, cell_m=0.01)
    assert len(small.faces) < len(sphere.faces) / 5
    assert np.allclose(small.bounds, sphere.bounds, atol=0.01)
    assert np.all(small.visual.face_colors[:, :3] == 64)
    assert len(np.unique(np.sort(small.faces, axis=1), axis=0)) == len(small.faces)  # no duplicates


def test_no_bridge_starts_disconnected_and_the_page_can_start_it():
    v = WorkbenchViewer(port=free_port(), robot=FAST, start_bridge=False)
    try:
        assert v.robot.process is None and not v.robot.connected
        v.robot_panel.refresh()
        assert "**disconnected**" in v.robot_panel.status.content and "--no-bridge" in v.robot_panel.status.content
        press(v.robot_panel.restart)
        assert wait_until(lambda: v.robot.connected, timeout_s=15), v.robot.status_line()
        child = v.robot.process.process
    finally:
        v.stop()
    assert child.poll() is not None  # stopping the viewer stopped the bridge it started


@pytest.mark.slow  # a workbench with the shipped models; three suggestions planned, one run: about 40 s
def test_the_shipped_policys_suggestions_plan_on_the_arm_and_one_runs_to_its_end():
    """The product's loop with nothing replaced: the shipped policy suggests for the live scene
    at three ring angles (the default hole facing up, 45 degrees, fix theta's 90), the bridge
    plans each (Panda, ring as obstacle), and the last runs on the simulated arm to the end."""
    v = WorkbenchViewer(port=free_port(), robot=FAST).start()
    try:
        assert wait_until(lambda: v.robot.connected, timeout_s=10), v.robot.status_line()
        link, panel = v.robot, v.robot_panel
        for angle_deg in (0.0, 45.0, 90.0):
            v.panels.ring_angle.value = angle_deg
            assert wait_until(lambda: v.flexibility.latest is not None, timeout_s=15)
            assert v.policy_panel.suggest() is not None, v.state.notice
            press(panel.plan_button)
            assert link.plan is not None and link.plan_source == POLICY_SOURCE, (angle_deg, link.notice)
        link.set_armed(True)  # a caller without a browser (the page: each browser its own tick)
        press(panel.run)
        assert link.motion_active, link.notice
        wait_idle(link)
        assert link.state.motion["state"] == "succeeded", (link.result, link.state.last_error)
        end = clamp_pose(link.plan.tcp_sim[-1], link.plan.held_below_tcp_m)  # the rope the hand holds
        assert np.allclose(end, v.policy_panel.suggestion.end_pose, atol=2e-3)
    finally:
        v.stop()


def test_an_arm_tick_expires_and_belongs_to_the_browser_that_ticked_it(viewer, monkeypatch):
    link, panel = viewer.robot, viewer.robot_panel
    press(panel.plan_button)
    assert link.plan is not None, link.notice
    link.set_armed(True, client_id=7)
    assert link.armed and link.control_by == 7 and "control: browser #7" in link.status_line()
    assert not link.run(client_id=8, scene_key=panel.scene_key())  # another browser's Run
    assert "browser #7, not this one" in link.notice and not link.armed
    monkeypatch.setattr(robot_module, "ARM_EXPIRY_S", 0.0)
    link.set_armed(True, client_id=7)
    time.sleep(0.01)
    assert not link.run(client_id=7, scene_key=panel.scene_key())
    assert "older than" in link.notice and not link.armed and not link.motion_active


def test_a_real_arms_run_is_not_judged_on_the_pages_simulated_rope(viewer, monkeypatch):
    """Review of session 18: the page's rope follows only the sim backend's arm, yet after a real
    arm's motion the page reported "inserted" or "not inserted" from that untouched rope."""
    monkeypatch.setattr(viewer.robot, "hello", {**viewer.robot.hello, "backend": "franka"})
    viewer.controller.lock_scene("a robot motion is running")  # what a motion's start does
    viewer.controller.unlock_scene()
    viewer._judge()
    assert viewer.robot.verdict.startswith("not judged") and "real rope" in viewer.robot.verdict
    assert viewer.controller.judge_run() is None  # the run's judging ended all the same
