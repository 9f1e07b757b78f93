"""The franka backend driving franky-sim (a MuJoCo FR3 speaking libfranka's protocol) on
loopback, through the bridge's server and client, with the FR3 model franky-sim ships.

franky-sim runs in a child process (workbench/bridge/franky_sim_process.py), as the real arm is
a machine of its own: its 1 kHz Python loop then shares no GIL with the bridge, and the bridge
runs with the default heartbeat timeout."""

import dataclasses
import time

import numpy as np
import pytest

franky = pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from workbench.bridge.backends.franka import FrankaBackend, braking_distance  # noqa: E402
from workbench.bridge.bench import REFERENCE_PRIMITIVE  # noqa: E402
from workbench.bridge.client import BridgeClient, BridgeError  # noqa: E402
from workbench.bridge.franky_sim_process import FrankySimProcess  # noqa: E402
from workbench.bridge.kinematics import READY_Q  # noqa: E402
from workbench.bridge.local import LocalBridge, spawn_bridge  # noqa: E402
from workbench.bridge.protocol import DEFAULT_HEARTBEAT_TIMEOUT_S  # noqa: E402
from workbench.bridge.server import ServerConfig  # noqa: E402

pytestmark = [pytest.mark.robot, pytest.mark.slow]

REST_SPEED_RAD_S = 0.05
"""At rest: joint speed, measured on positions over 20 ms windows, below this from then on."""


@pytest.fixture(scope="module")
def franky_sim():
    with FrankySimProcess() as sim:
        yield sim


@pytest.fixture(scope="module")
def bridge(franky_sim):
    # franky-sim's hand has no rope to hold, so the grasp check is off as `dlo bridge --franky-sim`
    # has it; the tests of the check turn it on (a real arm's default)
    backend = FrankaBackend(franky_sim.hostname, robot_model="fr3", realtime=False, verify_grasp=False)
    config = ServerConfig(port=0, state_port=0, heartbeat_timeout_s=DEFAULT_HEARTBEAT_TIMEOUT_S)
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
    plan = client.plan(REFERENCE_PRIMITIVE, speed_scale=0.5)
    final = client.wait_motion(client.execute(plan.plan_id), timeout_s=60)
    assert final.motion["state"] == "succeeded", (final.motion, final.last_error)
    error = np.max(np.abs(final.q - plan.q_end))
    print(f"franky-sim primitive: reached the plan's end within {error:.1e} rad")
    assert error < 1e-2
    np.testing.assert_allclose(final.tcp_sim[:3], plan.tcp_sim[-1][:3], atol=5e-3)  # the TCP at the plan's end


@pytest.fixture
def grasp_checked(bridge):
    """The real arm's default for one test: every grasp checked against its rope's diameter."""
    bridge.backend.verify_grasp = True
    yield bridge
    bridge.backend.verify_grasp = False


def test_a_grasp_that_closes_on_nothing_is_a_fault_and_the_arm_does_not_lift(grasp_checked, client):
    """Review of session 18: franky's grasp accepted any opening, so a grasp on nothing lifted,
    inserted and ended "succeeded". franky-sim's hand holds nothing: with a 4 mm rope declared,
    the grasp must fail, before the lift."""
    client.wait_motion(client.home(speed_scale=0.3), timeout_s=30)
    primitive = dataclasses.replace(REFERENCE_PRIMITIVE, rope_diameter_m=0.004)
    plan = client.plan(primitive, speed_scale=0.5)
    final = client.wait_motion(client.execute(plan.plan_id), timeout_s=60)
    assert final.motion["state"] == "failed", final.motion
    assert "grasp missed the rope" in final.motion["error"]
    assert final.motion["step"] == "gripper grasp" and final.gripper_width_m < 0.0016, (
        final.motion
    )  # closed, not lifted
    assert final.mode == "fault"
    client.recover()


def test_a_primitive_without_its_ropes_diameter_is_refused_before_the_arm_moves(grasp_checked, client):
    q0 = client.status().q
    plan = client.plan(REFERENCE_PRIMITIVE, speed_scale=0.5)
    with pytest.raises(BridgeError) as info:
        client.execute(plan.plan_id)
    assert info.value.code == "fault" and "rope_diameter_m" in str(info.value)
    np.testing.assert_allclose(client.status().q, q0, atol=1e-3)
    assert client.status().mode == "idle"  # refused, not a fault of the arm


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


def _rest_time(t: np.ndarray, q: np.ndarray) -> float:
    """When the joints came to rest: joint speed over 20 ms windows, measured on positions
    (franky-sim's joint velocities carry a small vibration), below REST_SPEED_RAD_S from then
    on."""
    lag = np.searchsorted(t, t - 0.02)
    window_speed = np.max(np.abs(q - q[lag]), axis=1) / np.maximum(t - t[lag], 1e-3)
    moving = (window_speed > REST_SPEED_RAD_S) & (t - t[lag] > 0.015)
    if not moving.any():
        return float(t[0])
    last = np.flatnonzero(moving)[-1]
    return float(t[last + 1]) if last + 1 < len(t) else np.inf  # still moving at the end


def _lose_the_heartbeat(bridge, client, monkeypatch, sign: float) -> dict:
    """Moves joints 1 and 7 by 0.6 rad at 0.3 of FR3's limits (about 0.75 rad/s at the peak),
    heartbeating every 20 ms until franky's commanded speed reaches the plan's peak, and samples
    the arm (q) and franky's command (q_d) for 1 s of franky-sim's time after the last request.

    Each latency is the bridge's part, from the last request to the stop it sends, on the wall
    clock, plus the arm's part, from that stop to rest, on franky-sim's clock: franky-sim's
    1 kHz Python loop runs slower than wall time on a loaded machine (the figures print by how
    much), and its arm with it, which a real arm does not. The wall-clock figures print too."""
    backend, robot = bridge.backend, bridge.backend.robot
    halts = []
    halt = backend._halt
    monkeypatch.setattr(backend, "_halt", lambda: (halts.append(time.monotonic()), halt()))
    q0 = client.status().q
    plan = client.plan_joints(q0 + sign * np.array([0.6, 0, 0, 0, 0, 0, 0.6]), speed_scale=0.3)
    peak = np.max(np.abs(np.diff(plan.q, axis=0)) / np.diff(plan.t)[:, None])
    motion = client.execute(plan.plan_id)
    last_request = time.monotonic()
    client.heartbeat()
    samples = []  # wall time, franky-sim time, q, q_d, dq_d

    def sample() -> None:
        state = robot.state
        samples.append((time.monotonic(), state.time.to_sec(), state.q, state.q_d, state.dq_d))

    deadline = time.monotonic() + 3 * plan.duration_s  # franky-sim may run slow
    while time.monotonic() < deadline:
        sample()
        if np.max(np.abs(samples[-1][4])) >= 0.97 * peak:
            break
        if time.monotonic() - last_request >= 0.02:
            last_request = time.monotonic()
            client.heartbeat()
        time.sleep(0.001)
    before = len(samples)
    sim_at_last_request = np.interp(last_request, [s[0] for s in samples], [s[1] for s in samples])
    while samples[-1][1] < sim_at_last_request + 1.0 and time.monotonic() < last_request + 10:
        sample()
        time.sleep(0.001)
    state = client.wait_motion(motion, timeout_s=5)
    monkeypatch.undo()
    assert state.motion["state"] == "stopped"
    assert state.last_error["code"] == "heartbeat_lost"
    wall, sim = np.array([s[0] for s in samples]), np.array([s[1] for s in samples])
    q, q_d = np.array([s[2] for s in samples]), np.array([s[3] for s in samples])
    # The arm's speed as the heartbeat stopped, over the last 20 ms, on positions.
    i = int(np.searchsorted(sim, sim[before - 1] - 0.02))
    speed = np.max(np.abs(q[before - 1] - q[i])) / max(sim[before - 1] - sim[i], 1e-3)
    after = slice(before, None)
    stopped = halts[0] - last_request
    sim_at_stop = float(np.interp(halts[0], wall, sim))
    sim_rate = (sim[-1] - sim[before]) / (wall[-1] - wall[before])
    moved = np.array([0, 6])
    run = {
        "speed": speed,
        "commanded": float(np.max(np.abs(samples[before - 1][4]))),
        "stopped": stopped,
        "sim_rate": sim_rate,
        # how far the command went back after passing where it stopped
        "reversal": float(np.max(sign * (q_d[after][:, moved] - q_d[-1, moved]))),
    }
    for name, values in (("command", q_d), ("arm", q)):
        run[name] = stopped + _rest_time(sim[after], values[after]) - sim_at_stop
        run[name + "_wall"] = _rest_time(wall[after], values[after]) - last_request
    print(
        f"franky-sim heartbeat loss ({DEFAULT_HEARTBEAT_TIMEOUT_S:.2f} s timeout, arm at "
        f"{speed:.2f} rad/s): stop sent {stopped * 1000:.0f} ms after the last request; "
        f"then at rest: command {run['command'] * 1000:.0f} ms (going back "
        f"{max(run['reversal'], 0.0) * 1000 + 0.0:.1f} mrad), arm {run['arm'] * 1000:.0f} ms "
        f"(wall clock: {run['command_wall'] * 1000:.0f}, {run['arm_wall'] * 1000:.0f} ms; "
        f"franky-sim ran at {sim_rate:.2f} of wall time)"
    )
    return run


def test_braking_distance_is_the_shortest_jerk_limited_stop():
    a_max, j_max = np.full(4, 15.0), np.full(4, 7500.0)
    v = np.array([0.7, -0.7, 0.01, 0.0])
    d = braking_distance(v, np.zeros(4), a_max, j_max)
    # at 0.7 rad/s: jerk to -15 rad/s^2, hold, jerk back; at 0.01 rad/s the peak stays below it
    trapezoid = 0.7**2 / (2 * 15.0) + 0.7 * 15.0 / (2 * 7500.0)
    np.testing.assert_allclose(d, [trapezoid, -trapezoid, 0.01 * np.sqrt(0.01 / 7500.0), 0.0])
    # already braking at the limit: hold it, then jerk back to zero
    held = (0.7 - 15.0**2 / (2 * 7500.0)) / 15.0
    v_end, t3 = 15.0**2 / (2 * 7500.0), 15.0 / 7500.0
    expected = 0.7 * held - 15.0 * held**2 / 2 + v_end * t3 - 15.0 * t3**2 / 2 + 7500.0 * t3**3 / 6
    got = braking_distance(np.array([0.7]), np.array([-15.0]), a_max[:1], j_max[:1])
    np.testing.assert_allclose(got, [expected])
    # still accelerating: longer than from the same speed at constant velocity
    assert braking_distance(np.array([0.7]), np.array([5.0]), a_max[:1], j_max[:1]) > trapezoid


def test_heartbeat_loss_brings_the_commanded_motion_to_rest_within_200_ms(bridge, client, monkeypatch):
    """The bar on what the backend commands: franky's q_d (what a real Franka's joint
    controller tracks) at rest within 200 ms of the last request, with the default 0.1 s
    heartbeat timeout. franky's JointStopMotion returns to where the stop began: 0.1 s + about
    0.14 s here; braking on the spot takes about 0.05 s."""
    for sign in (1.0, -1.0):
        run = _lose_the_heartbeat(bridge, client, monkeypatch, sign)
        assert run["commanded"] > 0.6 and run["speed"] > 0.5
        assert run["stopped"] < DEFAULT_HEARTBEAT_TIMEOUT_S + 0.02
        assert run["command"] < 0.2
        assert run["reversal"] < 1e-3  # braked to a halt, not overshot and brought back


def test_heartbeat_loss_stops_the_real_arm_backend(bridge, client, monkeypatch):
    """franky-sim's simulated arm lags its command by kv/kp = 0.1 s of travel (0.07 rad at
    0.7 rad/s) and rings down from that lag with the same time constant: from any stop within
    FR3's acceleration limits it is at rest no sooner than about 0.12 to 0.14 s after the stop
    at that speed, about 0.3 s in practice (tests/franky_sim_stop_ceiling.py). So the 200 ms bar
    is out of its reach; this bounds what it does."""
    run = _lose_the_heartbeat(bridge, client, monkeypatch, 1.0)
    assert run["commanded"] > 0.6 and run["speed"] > 0.5
    assert run["arm"] < DEFAULT_HEARTBEAT_TIMEOUT_S + 0.45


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
    process = spawn_bridge(["--backend", "franka", "--franky-sim", "--port", "0", "--state-port", "0"])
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


def _impossible_segment(client):
    """A joint segment from where the arm is, with a waypoint velocity franky's ruckig cannot
    follow, and its target: franky's planner fails inside it."""
    from dataclasses import replace

    from workbench.bridge.backends.franka import WAYPOINT_PERIOD_S
    from workbench.bridge.kinematics import Kinematics, robot_spec
    from workbench.bridge.timing import time_segment

    q0 = client.status().q
    target = q0 + np.array([0.3, -0.1, 0.1, 0.2, -0.1, 0.1, 0.3])
    segment = time_segment("joints", np.vstack([q0, target]), Kinematics(robot_spec("fr3")).limits.scaled(0.3))
    dq = segment.dq.copy()
    # Far above any joint's limit, over one waypoint period (0.1 s) from a waypoint sample: the
    # first send has a waypoint there, and so has the re-send from wherever the arm stopped
    # before it (on a loaded machine franky-sim's arm may not have settled on a waypoint).
    first_bad, stride = len(dq) // 200 * 100, round(WAYPOINT_PERIOD_S / segment.dt)
    dq[first_bad : first_bad + stride] = 50.0
    return replace(segment, dq=dq), target


def test_a_planner_failure_inside_a_segment_is_retried_along_the_plan(bridge, client):
    """franky's ruckig fails on an impossible waypoint velocity (its error -100; CI once saw a
    -111 synchronisation failure on franky-sim): the backend re-sends the rest of the segment
    from where the arm stopped, finally rest-to-rest, and the segment still ends at its target."""
    from workbench.bridge.backends.franka import PLANNER_RETRIES

    segment, target = _impossible_segment(client)
    backend = bridge.backend
    retries_before = backend.planner_retries
    with client.keepalive():
        backend.execute([segment])
        status = backend.wait(timeout=30)
    assert status.state == "succeeded", status
    assert backend.planner_retries - retries_before == PLANNER_RETRIES
    assert np.max(np.abs(backend.arm_state().q - target)) < 1e-2


class _MoveCounter:
    """franky's Robot, with the motions ``move`` sent recorded (everything else passes through)."""

    def __init__(self, robot):
        self._robot, self.sent = robot, []

    def move(self, motion, *args, **kwargs):
        self.sent.append(motion)
        return self._robot.move(motion, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._robot, name)


def test_a_stop_during_a_planner_failures_recovery_sends_no_further_motion(bridge, client, monkeypatch):
    """Review of session 18: a STOP that landed while the backend recovered from a planner failure
    was followed by the re-send of the segment's rest. The same impossible segment as above, with
    the STOP pressed inside that recovery: nothing more is sent and the motion ends stopped."""
    backend = bridge.backend
    segment, _ = _impossible_segment(client)
    counter = _MoveCounter(backend.robot)
    monkeypatch.setattr(backend, "robot", counter)
    resume = backend._resume_index

    def stopped_while_recovering(*args):
        index = resume(*args)
        backend.stop()  # the operator's STOP, inside the recovery's window
        return index

    monkeypatch.setattr(backend, "_resume_index", stopped_while_recovering)
    braking, brake = [], backend._braking_motion
    monkeypatch.setattr(backend, "_braking_motion", lambda: braking.append(brake()) or braking[-1])
    with client.keepalive():
        backend.execute([segment])
        status = backend.wait(timeout=30)
    assert status.state == "stopped", status
    segment_sends = [m for m in counter.sent if not any(m is b for b in braking)]
    assert len(segment_sends) == 1 and braking  # the first send and the STOP's brake: no re-send


def test_an_arm_that_does_not_reach_a_segments_end_is_a_fault_not_a_success(bridge, client):
    """Review of session 18: the settle wait after a segment returned quietly when the arm never
    got to the segment's end (an arm held off its path below the reflexes' thresholds), and the
    motion ended "succeeded". The real backend's wait, on franky-sim's arm at rest."""
    from workbench.bridge.backends.base import BackendFault, MotionStopped
    from workbench.bridge.backends.franka import SETTLE_FAULT_RAD
    from workbench.bridge.kinematics import Kinematics, robot_spec
    from workbench.bridge.timing import time_segment

    backend = bridge.backend
    backend._stop_requested.clear()  # a stop of an earlier test's motion (the next execute clears it)
    q = client.status().q
    limits = Kinematics(robot_spec("fr3")).limits
    here = time_segment("joints", np.vstack([q - 0.05, q]), limits)  # ends where the arm rests
    backend._settle(here)
    elsewhere = time_segment("joints", np.vstack([q, q + 2 * SETTLE_FAULT_RAD]), limits)  # ends where it is not
    with pytest.raises(BackendFault, match="did not reach the end of segment"):
        backend._settle(elsewhere)
    backend._stop_requested.set()  # a STOP during the wait ends the motion as stopped
    try:
        with pytest.raises(MotionStopped):
            backend._settle(elsewhere)
    finally:
        backend._stop_requested.clear()
