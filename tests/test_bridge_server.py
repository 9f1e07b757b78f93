"""The bridge server over ZeroMQ on loopback: commands, safety rules, state, the CLI."""

import dataclasses
import json
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from workbench.bridge.bench import REFERENCE_PRIMITIVE
from workbench.bridge.bench import main as bench_main
from workbench.bridge.client import BridgeClient, BridgeError, BridgeUnavailable
from workbench.bridge.frames import held_point
from workbench.bridge.kinematics import READY_Q
from workbench.bridge.local import LocalBridge, spawn_bridge
from workbench.bridge.protocol import PROTOCOL_VERSION, GripperPose, RingMessage
from workbench.bridge.server import BridgeServer, ServerConfig

FAR_TARGET = (READY_Q + np.array([0.8, 0.3, 0.0, 0.3, 0.0, -0.3, 0.5])).tolist()


@pytest.fixture
def bridge():
    with LocalBridge() as b:
        yield b


@pytest.fixture
def client(bridge):
    with bridge.client() as c:
        yield c


def error_code(fn, *args, **kwargs) -> str:
    with pytest.raises(BridgeError) as info:
        fn(*args, **kwargs)
    return info.value.code


def test_hello_reports_protocol_backend_and_model(client):
    hello = client.hello()
    assert hello["protocol_version"] == PROTOCOL_VERSION == 2
    assert hello["backend"] == "sim" and hello["robot_model"] == "panda"
    assert hello["tcp_frame"] == "panda_hand_tcp"
    assert len(hello["joint_names"]) == 7 and len(hello["limits"]["j_max"]) == 7


def test_plan_moves_nothing_and_execute_runs_it(client):
    before = client.status()
    plan = client.plan(REFERENCE_PRIMITIVE, speed_scale=1.0)
    assert plan.t[-1] == pytest.approx(plan.duration_s)
    assert plan.held_below_tcp_m > 0.005  # grasped on the table: the rope hangs below the TCP
    end = REFERENCE_PRIMITIVE.end.as_tuple()  # where the rope goes
    np.testing.assert_allclose(held_point(plan.tcp_sim[-1], plan.held_below_tcp_m), end, atol=1e-4)
    after = client.status()
    np.testing.assert_array_equal(before.q, after.q)
    assert after.mode == "idle"
    final = client.wait_motion(client.execute(plan.plan_id))
    assert final.motion["state"] == "succeeded" and final.mode == "idle"
    np.testing.assert_allclose(final.tcp_sim, plan.tcp_sim[-1], atol=1e-4)
    assert final.gripper_width_m == pytest.approx(0.0)  # grasped (nothing to feel in sim)


def test_a_second_motion_while_one_runs_is_busy(client):
    plan = client.plan_joints(FAR_TARGET)
    motion = client.execute(plan.plan_id)
    other = client.plan_joints(READY_Q)  # planning is allowed, moving is not
    assert error_code(client.execute, other.plan_id) == "busy"
    assert error_code(client.home) == "busy"
    assert error_code(client.gripper, "open") == "busy"
    assert client.wait_motion(motion).motion["state"] == "succeeded"


def test_refusals_over_the_wire(client):
    assert error_code(client.execute, "p999") == "no_such_plan"
    bad = dataclasses.replace(REFERENCE_PRIMITIVE, start=GripperPose((2.0, 0.0, 0.15), 0.0))
    assert error_code(client.plan, bad) == "out_of_workspace"
    assert error_code(client.plan_joints, [0.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0]) == "out_of_limits"
    nan = dataclasses.replace(REFERENCE_PRIMITIVE, end=GripperPose((0.05, 0.0, float("nan")), 0.2))
    assert error_code(client.plan, nan) == "not_finite"
    ring = RingMessage((-0.02, 0.0, 0.15), math.pi / 2, 0.015, 0.04, 0.04)
    assert error_code(client.plan, REFERENCE_PRIMITIVE, ring=ring) == "collision"
    assert client.status().motion["id"] == 0


def test_a_plan_is_stale_once_the_arm_has_moved(client):
    first = client.plan(REFERENCE_PRIMITIVE)
    client.wait_motion(client.execute(client.plan_joints(FAR_TARGET, speed_scale=1.0).plan_id))
    assert error_code(client.execute, first.plan_id) == "stale_plan"


def test_estop_halts_at_once_and_latches_until_recover(bridge, client):
    plan = client.plan_joints(FAR_TARGET)
    motion = client.execute(plan.plan_id)
    with client.keepalive():
        time.sleep(0.5 * plan.duration_s)  # near peak velocity
    speed = np.max(np.abs(bridge.backend.arm_state().dq))
    assert speed > 0.1
    t0 = time.monotonic()
    assert client.stop()["was_moving"] is True
    while np.max(np.abs(bridge.backend.arm_state().dq)) > 0.0:
        time.sleep(0.0005)
    stopped_after = time.monotonic() - t0
    print(f"e-stop: arm at rest {stopped_after * 1000:.0f} ms after the stop request (joint speed {speed:.2f} rad/s)")
    assert stopped_after < 0.2
    state = client.wait_motion(motion, timeout_s=2.0)
    assert state.motion["state"] == "stopped" and state.mode == "estopped"
    assert np.max(np.abs(state.dq)) == 0.0
    assert error_code(client.home) == "estopped"
    plan = client.plan_joints(READY_Q)  # planning (no motion) is still allowed
    assert error_code(client.execute, plan.plan_id) == "estopped"
    assert client.recover()["mode"] == "idle"
    assert client.wait_motion(client.execute(plan.plan_id)).motion["state"] == "succeeded"


def test_heartbeat_loss_stops_the_arm_within_200_ms(bridge, client):
    """The client goes silent mid-motion; measure from its last request to the arm at rest."""
    plan = client.plan_joints(FAR_TARGET)
    motion = client.execute(plan.plan_id)
    deadline = time.monotonic() + 0.6 * plan.duration_s  # near peak velocity
    while time.monotonic() < deadline:
        last_request = time.monotonic()
        client.heartbeat()
        time.sleep(0.02)
    moving_at_silence = np.max(np.abs(bridge.backend.arm_state().dq))
    assert moving_at_silence > 0.1
    while np.max(np.abs(bridge.backend.arm_state().dq)) > 0.0:
        assert time.monotonic() - last_request < 1.0
        time.sleep(0.0005)
    latency = time.monotonic() - last_request
    print(
        f"heartbeat loss: arm at rest {latency * 1000:.0f} ms after the last request "
        f"(peak joint speed {moving_at_silence:.2f} rad/s)"
    )
    assert latency < 0.2
    state = client.wait_motion(motion, timeout_s=1.0)
    assert state.motion["state"] == "stopped"
    assert state.last_error["code"] == "heartbeat_lost"
    assert state.mode == "idle"  # not latched: plan again and go on
    assert client.recover()["mode"] == "idle"
    assert client.status().last_error is None


def test_slow_requests_do_not_count_as_silence(client):
    """Planning takes tens of ms; back-to-back plan requests keep a motion alive."""
    plan = client.plan_joints(FAR_TARGET)
    motion = client.execute(plan.plan_id)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.8 * plan.duration_s:
        client.plan(REFERENCE_PRIMITIVE)
    state = client.wait_motion(motion)
    assert state.motion["state"] == "succeeded" and state.last_error is None


def test_state_is_published_at_100_hz(bridge):
    with bridge.subscriber() as sub:
        assert sub.recv(timeout_s=2.0) is not None
        t0, seqs = time.monotonic(), []
        while time.monotonic() - t0 < 1.0:
            s = sub.recv(timeout_s=0.5)
            seqs.append(s.seq)
        rate = len(seqs) / (time.monotonic() - t0)
        print(f"state publish rate {rate:.1f} Hz")
        assert rate >= 50 and all(b > a for a, b in zip(seqs, seqs[1:]))
        assert s.mode == "idle" and len(s.q) == 7 and len(s.tcp_sim) == 4


def test_gripper_commands_move_the_fingers(client):
    client.wait_motion(client.gripper("move", width_m=0.03, speed_mps=0.1))
    assert client.status().gripper_width_m == pytest.approx(0.03)
    client.wait_motion(client.gripper("open"))
    assert client.status().gripper_width_m == pytest.approx(0.08)
    assert error_code(client.gripper, "grasp") == "invalid_request"  # needs width_m


def test_a_backend_fault_is_reported_and_recovered(bridge, client):
    motion = client.execute(client.plan_joints(FAR_TARGET).plan_id)
    with client.keepalive():
        time.sleep(0.2)
    bridge.backend.inject_fault("simulated reflex: cartesian_reflex")
    state = client.wait_motion(motion, timeout_s=2.0)
    assert state.mode == "fault" and state.motion["state"] == "failed"
    assert "reflex" in state.last_error["message"]
    assert error_code(client.home) == "fault"
    client.recover()
    assert client.status().mode == "idle"
    assert client.wait_motion(client.home()).motion["state"] == "succeeded"


def test_token_is_required_beyond_loopback():
    with pytest.raises(ValueError, match="token"):
        LocalBridge(server_config=ServerConfig(bind="0.0.0.0", port=0, state_port=0))
    config = ServerConfig(bind="0.0.0.0", port=0, state_port=0, token="s3cret")
    with LocalBridge(server_config=config) as bridge:
        assert error_code(bridge.client().hello) == "unauthorized"
        assert error_code(bridge.client(token="wrong").hello) == "unauthorized"
        assert bridge.client(token="s3cret").hello()["ok"] is True


def test_cli_refuses_to_bind_beyond_loopback_without_token():
    env = {k: v for k, v in os.environ.items() if k != "DLO_BRIDGE_TOKEN"}
    done = subprocess.run(
        [sys.executable, "-m", "workbench.bridge", "--bind", "0.0.0.0"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert done.returncode == 2 and "token" in done.stderr


@pytest.mark.slow
def test_a_crashed_bridge_loses_no_command_silently():
    bridge = spawn_bridge(["--port", "0", "--state-port", "0"])
    client = BridgeClient(bridge.endpoint, timeout_s=0.5)
    assert client.hello()["backend"] == "sim"
    bridge.process.kill()
    bridge.process.wait()
    with pytest.raises(BridgeUnavailable):
        client.home()
    port = bridge.endpoint.rsplit(":", 1)[1]
    restarted = spawn_bridge(["--port", port, "--state-port", "0"])
    try:
        time.sleep(0.3)
        state = client.status()  # the same client reconnects to the new bridge...
        assert state.motion["id"] == 0  # ...which never received the home command
    finally:
        assert restarted.stop() == 0


@pytest.mark.slow
def test_bench_json_reports_every_figure_and_judges_its_bars(capsys, monkeypatch):
    """The bench measures (its figures are `dlo bench bridge`'s to report, not a unit test's to
    time on a shared CI machine); here: it runs end to end, every e-stop trial overlapped the
    heaviest plan, and each bar's verdict agrees with its figure."""
    answer = BridgeServer._answer

    def held(self, request, *rest):  # a trial's plan stays in flight until its STOP is served
        stops = self._stops
        reply = answer(self, request, *rest)
        deadline = time.monotonic() + 10.0
        while request.cmd == "plan" and request.args.get("sample_dt") is not None and self._stops == stops:
            if time.monotonic() > deadline:
                break
            time.sleep(0.001)
        return reply

    monkeypatch.setattr(BridgeServer, "_answer", held)  # however fast this machine plans
    assert bench_main(["--json", "--plans", "5", "--status", "50", "--stops", "3"]) == 0
    result = json.loads(capsys.readouterr().out)
    print(result)
    assert result["n_plans"] == 5 and result["n_status"] == 50
    assert result["stop_trials"] == result["stop_trials_during_planning"] == 3
    assert 0.0 < result["status_rtt_median_ms"] <= result["status_rtt_p99_ms"]
    assert 0.0 < result["plan_median_ms"] <= result["plan_max_ms"]
    assert set(result["bars"]) == {"plan_median_ms", "status_rtt_median_ms", "stop_latency_max_ms"}
    assert result["bars"]["stop_latency_max_ms"]["figure_ms"] == result["stop_latency_ms"]["max"]
    for bar in result["bars"].values():
        assert bar["met"] == (bar["figure_ms"] < bar["bar_ms"])
