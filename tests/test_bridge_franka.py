"""The franka backend driving franky-sim (a MuJoCo FR3 speaking libfranka's protocol) on
loopback, through the bridge's server and client, with the FR3 model franky-sim ships.

franky-sim runs in a child process (workbench/bridge/franky_sim_process.py), as the real arm is
a machine of its own: its 1 kHz Python loop then shares no GIL with the bridge, and the bridge
runs with the default heartbeat timeout."""

import time

import numpy as np
import pytest

franky = pytest.importorskip("franky")
franky_sim = pytest.importorskip("franky_sim")

from workbench.bridge.backends.franka import FrankaBackend  # noqa: E402
from workbench.bridge.bench import REFERENCE_PRIMITIVE  # noqa: E402
from workbench.bridge.client import BridgeClient, BridgeError  # noqa: E402
from workbench.bridge.franky_sim_process import FrankySimProcess  # noqa: E402
from workbench.bridge.kinematics import READY_Q  # noqa: E402
from workbench.bridge.local import LocalBridge, spawn_bridge  # noqa: E402
from workbench.bridge.protocol import DEFAULT_HEARTBEAT_TIMEOUT_S  # noqa: E402
from workbench.bridge.server import ServerConfig  # noqa: E402

pytestmark = [pytest.mark.robot, pytest.mark.slow]

HEARTBEAT_TIMEOUT_S = DEFAULT_HEARTBEAT_TIMEOUT_S


@pytest.fixture(scope="module")
def franky_sim():
    with FrankySimProcess() as sim:
        yield sim


@pytest.fixture(scope="module")
def bridge(franky_sim):
    backend = FrankaBackend(franky_sim.hostname, robot_model="fr3", realtime=False)
    config = ServerConfig(port=0, state_port=0, heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S)
    with LocalBridge(backend=backend, robot_model="fr3", server_config=config) as b:
        yield b


@pytest.fixture
def client(bridge):
    with bridge.client(timeout_s=5.0) as c:
        if c.status().mode != "idle":
            c.recover()
        yield c


def test_hello_names_the_franka_backend_and_fr3(client):
    hello = client.hello()
    assert hello["backend"] == "franka" and hello["robot_model"] == "fr3"
    assert hello["tcp_frame"] == "fr3_hand_tcp"


def test_a_small_joint_motion_reaches_its_target(client):
    q0 = client.status().q
    target = q0 + np.array([0.1, -0.05, 0.05, 0.1, -0.1, 0.05, 0.1])
    plan = client.plan_joints(target, speed_scale=0.3)
    final = client.wait_motion(client.execute(plan.plan_id), timeout_s=30)
    assert final.motion["state"] == "succeeded"
    assert np.max(np.abs(final.q - target)) < 1e-2


def test_gripper_move_and_open(client):
    client.wait_motion(client.gripper("move", width_m=0.03), timeout_s=30)
    assert client.status().gripper_width_m == pytest.approx(0.03, abs=2e-3)
    client.wait_motion(client.gripper("open"), timeout_s=30)
    assert client.status().gripper_width_m > 0.07


def test_a_primitive_is_planned_executed_and_reaches_the_plans_end(client):
    client.wait_motion(client.home(speed_scale=0.3), timeout_s=30)
    np.testing.assert_allclose(client.status().q, READY_Q, atol=1e-2)
    plan = client.plan(**REFERENCE_PRIMITIVE, speed_scale=0.5)
    final = client.wait_motion(client.execute(plan.plan_id), timeout_s=60)
    assert final.motion["state"] == "succeeded", (final.motion, final.last_error)
    error = np.max(np.abs(final.q - plan.q_end))
    print(f"franky-sim primitive: reached the plan's end within {error:.1e} rad")
    assert error < 1e-2
    np.testing.assert_allclose(final.tcp_sim[:3], REFERENCE_PRIMITIVE["end"][:3], atol=5e-3)


def test_a_franky_fault_is_reported_and_recovered(franky_sim, client):
    plan = client.plan_joints(client.status().q + 0.3 * np.array([1, 0, 0, 0, 0, 0, 1.0]))
    motion = client.execute(plan.plan_id)
    with client.keepalive():
        time.sleep(0.3)
        # What a reflex looks like to franky: the robot aborts the running motion.
        franky_sim.stop_motion()
        state = client.wait_motion(motion, timeout_s=5)
    assert state.mode == "fault" and state.motion["state"] == "failed"
    assert "ControlException" in state.last_error["message"]
    with pytest.raises(BridgeError) as info:
        client.home()
    assert info.value.code == "fault"
    assert client.recover()["mode"] == "idle"
    final = client.wait_motion(client.home(speed_scale=0.3), timeout_s=30)
    assert final.motion["state"] == "succeeded"


def test_heartbeat_loss_stops_the_real_arm_backend(bridge, client):
    """Measured on positions: franky-sim's joint velocities carry a small vibration."""
    q0 = client.status().q
    plan = client.plan_joints(q0 + np.array([0.6, 0, 0, 0, 0, 0, 0.6]), speed_scale=0.3)
    motion = client.execute(plan.plan_id)
    deadline = time.monotonic() + 0.5 * plan.duration_s
    while time.monotonic() < deadline:
        last_request = time.monotonic()
        client.heartbeat()
        time.sleep(0.02)
    speed = np.max(np.abs(bridge.backend.arm_state().dq))
    samples = []
    while time.monotonic() - last_request < 1.0:
        samples.append((time.monotonic(), bridge.backend.arm_state().q))
        time.sleep(0.001)
    t = np.array([s[0] for s in samples])
    q = np.array([s[1] for s in samples])
    # Joint speed over 20 ms windows; "at rest" once it stays below 0.05 rad/s.
    lag = np.searchsorted(t, t - 0.02)
    window_speed = np.max(np.abs(q - q[lag]), axis=1) / np.maximum(t - t[lag], 1e-3)
    moving = (window_speed > 0.05) & (t - t[lag] > 0.015)
    at_rest = t[np.flatnonzero(moving)[-1] + 1] if moving.any() else t[0]
    latency = at_rest - last_request
    print(f"franky-sim heartbeat loss: joint speeds below 0.05 rad/s {latency * 1000:.0f} ms "
          f"after the last request (joint speed {speed:.2f} rad/s before)")
    state = client.wait_motion(motion, timeout_s=5)
    assert state.motion["state"] == "stopped"
    assert state.last_error["code"] == "heartbeat_lost"
    # franky-sim's MuJoCo arm lags its command by ~0.07 rad at 0.7 rad/s and rings down
    # slowly: about 0.3 s from the stop to rest, measured, on top of the timeout.
    assert speed > 0.3 and latency < HEARTBEAT_TIMEOUT_S + 0.4


def test_estop_halts_the_arm_and_latches(bridge, client):
    q0 = client.status().q
    plan = client.plan_joints(q0 + np.array([-0.5, 0, 0, 0, 0, 0, -0.5]), speed_scale=0.3)
    motion = client.execute(plan.plan_id)
    with client.keepalive():
        time.sleep(0.4 * plan.duration_s)
        assert client.stop()["was_moving"] is True
        state = client.wait_motion(motion, timeout_s=5)
    assert state.motion["state"] == "stopped" and state.mode == "estopped"
    with pytest.raises(BridgeError) as info:
        client.execute(client.plan_joints(q0).plan_id)
    assert info.value.code == "estopped"
    assert client.recover()["mode"] == "idle"
    final = client.wait_motion(client.execute(client.plan_joints(q0).plan_id), timeout_s=30)
    assert final.motion["state"] == "succeeded"
    assert np.max(np.abs(final.q - q0)) < 1e-2


def test_cli_runs_the_franka_backend_against_an_embedded_franky_sim():
    process = spawn_bridge(["--backend", "franka", "--franky-sim", "--port", "0",
                            "--state-port", "0"])
    try:
        with BridgeClient(process.endpoint, timeout_s=5.0) as client:
            hello = client.hello()
            assert hello["backend"] == "franka" and hello["robot_model"] == "fr3"
            target = client.status().q + 0.1
            plan = client.plan_joints(target, speed_scale=0.5)
            final = client.wait_motion(client.execute(plan.plan_id), timeout_s=30)
            assert final.motion["state"] == "succeeded"
            assert np.max(np.abs(final.q - target)) < 1e-2
    finally:
        assert process.stop() == 0


def test_a_planner_failure_inside_a_segment_is_retried_along_the_plan(bridge, client):
    """franky's ruckig fails on an impossible waypoint velocity (its error -100; CI once saw a
    -111 synchronisation failure on franky-sim): the backend re-sends the rest of the segment
    from where the arm stopped, finally rest-to-rest, and the segment still ends at its target."""
    from dataclasses import replace

    from workbench.bridge.backends.franka import PLANNER_RETRIES
    from workbench.bridge.kinematics import Kinematics, robot_spec
    from workbench.bridge.timing import time_segment

    q0 = client.status().q
    target = q0 + np.array([0.3, -0.1, 0.1, 0.2, -0.1, 0.1, 0.3])
    segment = time_segment("joints", np.vstack([q0, target]), Kinematics(robot_spec("fr3")).limits.scaled(0.3))
    dq = segment.dq.copy()
    dq[len(dq) // 200 * 100] = 50.0  # a waypoint sample (every 0.1 s), far above any joint's limit
    backend = bridge.backend
    retries_before = backend.planner_retries
    with client.keepalive():
        backend.execute([replace(segment, dq=dq)])
        status = backend.wait(timeout=30)
    assert status.state == "succeeded", status
    assert backend.planner_retries - retries_before == PLANNER_RETRIES
    assert np.max(np.abs(backend.arm_state().q - target)) < 1e-2
