"""Insertion primitives of the task, planned with the default ``T_base_sim``.

Recorded decoded poses (``sim.primitive.decode_action``, rounded to 0.1 mm / 1e-4 rad) with their
ring, so that this test needs no policy file: actions drawn uniformly in [-1, 1]^7 on
``DLOInsertionEnv(200, TaskConfig(theta=...)).reset_batch(seed=123)`` (the ring angle of commit
966e403, the paper's theta), and one of a SAC policy trained before that commit (rand theta, w/o f,
``reset_batch(seed=123)`` scene 0, decoded with the convention it was trained with). Rings are given
in the bridge's convention (axis (cos a, 0, -sin a), PROTOCOL.md). Each primitive goes to the
planner as the workbench builds it (``workbench.app.robot.suggestion_primitive``: grasp particle,
sim.primitive's 0.30 m lift, start and end poses) and is planned from the ready pose.

The old default (same axes, the simulator origin 0.45 m along base +x) refused every one of them
before the insertion: grasps 0.05-0.13 m in front of the base are outside the workspace box, and
the rest had no IK solution. What remains refused with the default placement is the arm itself:
a gripper pitched up near ring height puts the wrist (link6, 0.21 m behind the TCP) into the table
or the ring (any IK solution of such a start pose collides, so planning the transfer in joint space
would not help).
"""

from types import SimpleNamespace

import numpy as np
import pytest

from workbench.app.robot import suggestion_primitive
from workbench.bridge.frames import sim_pose_of_tcp
from workbench.bridge.kinematics import READY_Q, Kinematics, robot_spec
from workbench.bridge.planner import Planner, Primitive, ring_from_message
from workbench.bridge.protocol import ErrorCode, ProtocolError

# (grasp particle [m], start pose, end pose, ring (centre [m], bridge axis angle [rad], inner radius [m]),
#  source)
PLANS = [
    ((-0.3941, 0.0, 0.0021), (0.0924, 0.0, 0.4924, -2.3148), (0.08, 0.0, 0.2154, -0.6208),
     ((0.1554, 0.0, 0.193), 1.0311, 0.0244), "rand theta, uniform action, scene 1"),
    ((-0.1303, 0.0, 0.0021), (0.1777, 0.0, 0.2858, -2.0361), (0.1175, 0.0, 0.2652, -1.3725),
     ((0.2324, 0.0, 0.2065), 1.3562, 0.0101), "rand theta, uniform action, scene 12"),
    ((-0.1223, 0.0, 0.0021), (0.0756, 0.0, 0.303, -1.9934), (0.1286, 0.0, 0.261, -1.5429),
     ((0.1732, 0.0, 0.2408), 0.8527, 0.018), "rand theta, uniform action, scene 17"),
    ((-0.2428, 0.0, 0.0021), (0.0768, 0.0, 0.1923, 4.527), (0.1491, 0.0, 0.2387, 4.6862),
     ((0.2013, 0.0, 0.2162), 0.0, 0.0242), "fix theta, uniform action, scene 10"),
    ((0.004, 0.0, 0.0021), (0.0074, 0.0, 0.2924, 3.9578), (0.1646, 0.0, 0.1881, 4.1562),
     ((0.2365, 0.0, 0.2673), 0.0, 0.0161), "fix theta, uniform action, scene 31"),
    ((-0.3755, 0.0, 0.0021), (0.2475, 0.0, 0.4151, -1.7288), (0.2351, 0.0, 0.2611, -1.2848),
     ((0.2182, 0.0, 0.2259), 1.8316, 0.0141), "SAC policy before 966e403, rand theta w/o f, scene 0"),
]
"""Plan completely, the ring included."""

REFUSED = [
    ((-0.042, 0.0, 0.0021), (0.1279, 0.0, 0.3302, -2.7933), (0.0896, 0.0, 0.2412, -2.7144),
     ((0.2182, 0.0, 0.2477), 0.7147, 0.0104), "rand theta, uniform action, scene 0", "insert",
     "panda_link6 / table"),
    ((-0.0146, 0.0, 0.0021), (0.0672, 0.0, 0.2624, -3.8885), (0.1339, 0.0, 0.2839, -2.3341),
     ((0.172, 0.0, 0.2122), 0.6329, 0.0243), "rand theta, uniform action, scene 2", "transfer",
     "panda_link7 / ring"),
]
"""Reachable, but the gripper points up (pitch about -160 deg or more) near ring height: the wrist
meets the table or the ring. The refusal names the segment and the pair."""


@pytest.fixture(scope="module")
def planner():
    return Planner(Kinematics(robot_spec("panda")))


def as_app_sends(case, T_base_sim=None):
    """The bridge's primitive (as the workbench builds its plan request) and the ring obstacle."""
    grasp, start, end, (centre, axis_angle, radius) = case[:4]
    suggestion = SimpleNamespace(rope_m=np.array([grasp]), grasp_index=0, start_pose=np.array(start),
                                 end_pose=np.array(end))
    msg = {**suggestion_primitive(suggestion), "T_base_sim": T_base_sim}
    ring = ring_from_message({"center": list(centre), "axis_angle_rad": axis_angle, "inner_radius_m": radius})
    return Primitive.from_message(msg), ring


def refusal(planner, primitive, ring) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        planner.plan_primitive(primitive, READY_Q, ring=ring)
    return info.value


@pytest.mark.parametrize("case", PLANS, ids=[c[4] for c in PLANS])
def test_policy_primitives_plan_with_the_default_placement(planner, case):
    primitive, ring = as_app_sends(case)
    plan = planner.plan_primitive(primitive, READY_Q, ring=ring)
    reached = sim_pose_of_tcp(plan.baseMsim.inverse() * planner.kin.fk(plan.q_end))
    np.testing.assert_allclose(reached[:3], primitive.end[:3], atol=1e-4)
    pitch_error = np.angle(np.exp(1j * (reached[3] - primitive.end[3])))  # decoded pitches are not wrapped
    assert abs(pitch_error) < 1e-4


@pytest.mark.parametrize("case", REFUSED, ids=[c[4] for c in REFUSED])
def test_a_wrist_below_a_gripper_pointing_up_is_refused_naming_segment_and_pair(planner, case):
    err = refusal(planner, *as_app_sends(case))
    segment, pair = case[5:]
    assert err.code == ErrorCode.COLLISION and err.message.startswith(f"{segment}: collision between {pair}"), \
        err.message
    assert "TCP at" in err.message and "(simulator frame)" in err.message  # where it happens


def test_the_old_default_placement_reached_none_of_them(planner):
    old = np.eye(4)
    old[0, 3] = 0.45  # same axes, the simulator origin 0.45 m along base +x
    for case in PLANS + REFUSED:
        err = refusal(planner, *as_app_sends(case, old.tolist()))
        assert err.code in (ErrorCode.OUT_OF_WORKSPACE, ErrorCode.UNREACHABLE), (case[4], err.message)


def test_policy_reach_counts_plans_and_groups_refusals(planner):
    from workbench.bridge.frames import default_T_base_sim
    from workbench.bridge.policy_reach import old_T_base_sim, plan_all, scene_primitives

    cases = []
    for case in PLANS + REFUSED:
        primitive, _ = as_app_sends(case)
        msg = {"grasp": primitive.grasp.tolist(), "lift_height_m": primitive.lift_height_m,
               "start": list(primitive.start), "end": list(primitive.end)}
        centre, axis_angle, radius = case[3]
        cases.append((msg, {"center": list(centre), "axis_angle_rad": axis_angle, "inner_radius_m": radius}))
    ok, reasons = plan_all(cases, default_T_base_sim(), planner=planner)
    assert ok == len(PLANS)
    assert reasons == {"collision: insert | panda_link6 / table": 1, "collision: transfer | panda_link7 / ring": 1}
    ok, reasons = plan_all(cases, old_T_base_sim(), planner=planner)
    assert ok == 0 and sum(reasons.values()) == len(cases)
    # Scenes of the task with uniform actions go through the same builders as the workbench's.
    drawn = scene_primitives(None, "rand", 2, 0, uniform=True)
    assert len(drawn) == 2 and set(drawn[0][0]) == {"grasp", "lift_height_m", "start", "end"}
    assert set(drawn[0][1]) >= {"center", "axis_angle_rad", "inner_radius_m"}
