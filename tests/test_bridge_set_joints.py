"""``set_joints`` / ``--initial-q``: the simulated arm placed where the workbench draws it, with the
bridge's checks (sim only, joint limits, collisions, idle)."""

import numpy as np
import pytest

from workbench.bridge.backends.sim import SimBackend
from workbench.bridge.client import BridgeClient, BridgeError
from workbench.bridge.kinematics import READY_Q
from workbench.bridge.local import LocalBridge, spawn_bridge

HOLDING_Q = (READY_Q + np.array([0.3, 0.2, -0.1, 0.25, 0.1, 0.1, -0.2])).tolist()
"""An idle configuration near the ready pose, within limits and free of collisions."""


def code_of(client, **fields) -> str:
    with pytest.raises(BridgeError) as info:
        client.request("set_joints", **fields)
    return info.value.code


def test_set_joints_places_the_idle_sim_arm_and_the_next_plan_starts_there():
    with LocalBridge() as bridge, bridge.client() as client:
        reply = client.request("set_joints", q=HOLDING_Q, gripper_width_m=0.004)
        np.testing.assert_allclose(reply["q"], HOLDING_Q)
        state = client.status()
        np.testing.assert_allclose(state.q, HOLDING_Q)
        assert state.mode == "idle" and state.gripper_width_m == pytest.approx(0.004)
        plan = client.plan_joints(READY_Q.tolist())
        np.testing.assert_allclose(plan.q[0], HOLDING_Q, atol=1e-9)


def test_set_joints_refuses_limits_nan_collisions_and_changes_nothing():
    with LocalBridge() as bridge, bridge.client() as client:
        before = client.status().q
        beyond = list(HOLDING_Q)
        beyond[3] = 0.2  # joint 4's upper limit is -0.0698 rad
        assert code_of(client, q=beyond) == "out_of_limits"
        assert code_of(client, q=[float("nan")] * 7) == "not_finite"
        folded = [0.0, 1.7, 0.0, -0.1, 0.0, 0.0, 0.0]  # shoulder forward, elbow straight: into the table
        assert code_of(client, q=folded) == "collision"
        assert code_of(client, q=HOLDING_Q[:6]) == "invalid_request"
        np.testing.assert_array_equal(client.status().q, before)


def test_set_joints_is_refused_while_moving_and_while_estopped():
    with LocalBridge() as bridge, bridge.client() as client:
        far = (READY_Q + np.array([0.8, 0.3, 0.0, 0.3, 0.0, -0.3, 0.5])).tolist()
        motion = client.execute(client.plan_joints(far).plan_id)
        assert code_of(client, q=HOLDING_Q) == "busy"
        client.wait_motion(motion)
        client.stop()
        assert code_of(client, q=HOLDING_Q) == "estopped"
        client.recover()
        client.request("set_joints", q=HOLDING_Q)


class _NamedFranka(SimBackend):
    """A backend that calls itself franka (the real arm's name) without an arm."""

    name = "franka"


def test_set_joints_is_refused_on_the_franka_backend():
    bridge = LocalBridge()
    bridge.server.backend = _NamedFranka(bridge.kin.limits)
    with bridge, bridge.client() as client:
        assert code_of(client, q=HOLDING_Q) == "invalid_request"
        np.testing.assert_allclose(client.status().q, READY_Q)


def test_bridge_cli_initial_q_starts_there_and_refuses_a_bad_one():
    bridge = spawn_bridge(["--port", "0", "--state-port", "0", "--initial-q", *map(repr, HOLDING_Q)])
    try:
        with BridgeClient(bridge.endpoint) as client:
            np.testing.assert_allclose(client.status().q, HOLDING_Q)
    finally:
        bridge.stop()
    bad = list(HOLDING_Q)
    bad[0] = 3.5
    with pytest.raises(RuntimeError, match="initial-q refused .*out_of_limits"):
        spawn_bridge(["--port", "0", "--state-port", "0", "--initial-q", *map(repr, bad)])
