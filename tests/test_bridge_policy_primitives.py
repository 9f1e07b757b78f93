"""Insertion primitives of the task, planned on the Panda with the default ``T_base_sim``.

Scenes of ``DLOInsertionEnv(N, TaskConfig(theta=...)).reset_batch(seed)`` with actions drawn
uniformly in [-1, 1]^7, decoded by ``sim.primitive.decode_action`` and built into plan requests
exactly as the workbench builds them (``workbench.app.robot.suggestion_primitive`` and
``ring_obstacle``, through ``workbench.policy_reach.scene_primitives``), planned from the
ready pose with the ring as an obstacle.

Before the task's layout was made arm-feasible (the rope's head away from the ring, so the hand
turned half a turn and put the wrist under the fingers; the gripper stopping 5 mm before the ring)
the bridge refused every primitive of the shipped policy (50 of 50: hand-ring, wrist-table, no
IK). Now the hand turns at most a quarter turn from its grasp from above and stops 2 cm before the
entry face, and what is still refused is the arm meeting the ring (the planner's ring is a solid
cylinder of the outer radius), never the table or the arm's reach.
"""

import numpy as np
import pytest

from workbench.bridge.frames import default_T_base_sim, held_point, sim_pose_of_tcp
from workbench.bridge.kinematics import READY_Q, Kinematics, robot_spec
from workbench.bridge.planner import Planner, Primitive, ring_from_message
from workbench.bridge.protocol import ErrorCode, ProtocolError
from workbench.policy_reach import plan_all, scene_primitives

SCENES = 40
SEED = 123
MIN_PLANNED = 0.5
"""Fraction of uniform random primitives the arm must plan (measured here: 32 and 24 of 40 at rand
and fix theta, 69 of 100 at rand theta with `dlo policy reach --uniform
--scenes 100`; the same command with `--policy` gives a trained policy's figure)."""


@pytest.fixture(scope="module")
def planner():
    return Planner(Kinematics(robot_spec("panda")))


@pytest.fixture(scope="module", params=["rand", "fix"])
def cases(request):
    return request.param, scene_primitives(None, request.param, SCENES, SEED, uniform=True)


def test_most_uniform_primitives_plan_and_only_the_ring_is_in_the_way(planner, cases):
    theta, drawn = cases
    ok, reasons = plan_all(drawn, default_T_base_sim(), planner=planner)
    print(f"theta {theta}: {ok}/{len(drawn)} planned; refused: {dict(reasons)}")
    assert ok >= MIN_PLANNED * len(drawn), reasons
    for reason in reasons:
        assert reason.startswith("collision:") and reason.endswith("/ ring"), reason


def test_a_planned_primitive_ends_at_the_suggested_pose(planner, cases):
    _, drawn = cases
    for msg, ring in drawn:
        primitive = Primitive.from_message({**msg, "T_base_sim": default_T_base_sim().tolist()})
        try:
            plan = planner.plan_primitive(primitive, READY_Q, ring=ring_from_message(ring))
        except ProtocolError:
            continue
        reached = held_point(
            sim_pose_of_tcp(plan.baseMsim.inverse() * planner.kin.fk(plan.q_end)), plan.held_below_tcp_m
        )  # the rope held below the TCP
        np.testing.assert_allclose(reached[:3], primitive.end.position_m, atol=1e-4)
        assert abs(np.angle(np.exp(1j * (reached[3] - primitive.end.hand_rotation_rad)))) < 1e-4
        return
    pytest.fail("no primitive planned")


def test_a_refusal_names_the_segment_the_pair_and_where(planner, cases):
    _, drawn = cases
    for msg, ring in drawn:
        primitive = Primitive.from_message({**msg, "T_base_sim": default_T_base_sim().tolist()})
        try:
            planner.plan_primitive(primitive, READY_Q, ring=ring_from_message(ring))
        except ProtocolError as err:
            assert err.code == ErrorCode.COLLISION, err.message
            segment = err.message.split(":")[0]
            assert segment in ("approach", "descend", "lift", "transfer", "insert"), err.message
            assert "collision between " in err.message and "TCP at" in err.message, err.message
            assert "(simulator frame)" in err.message
            return
    pytest.skip("every primitive planned")


def test_scene_primitives_are_what_the_workbench_sends():
    drawn = scene_primitives(None, "rand", 2, 0, uniform=True)
    assert len(drawn) == 2 and set(drawn[0][0]) == {"grasp_m", "lift_height_m", "start", "end"}
    assert set(drawn[0][1]) == {"centre_m", "angle_rad", "inner_radius_m", "outer_radius_m", "depth_m"}
    # the hand's rotations from its grasp from above: within a quarter turn
    assert all(abs(msg[key]["hand_rotation_rad"]) <= np.pi / 2 + 1e-9 for msg, _ in drawn for key in ("start", "end"))


def test_policy_reach_prints_planned_and_refusals(capsys):
    import json

    from workbench.cli import main

    assert main(["policy", "reach", "--uniform", "--scenes", "3", "--seed", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["scenes"] == 3 and result["planned"] + sum(result["refusals"].values()) == 3


def test_refusals_carry_structured_details_that_policy_reach_counts():
    """A refusal says where in fields (segment, colliding pairs, link, joint), not only in words:
    `dlo policy reach` counts them without parsing the planner's English."""
    from workbench.policy_reach import refusal_reason

    cases = scene_primitives(None, "rand", 40, 3, uniform=True)
    planner = Planner(Kinematics(robot_spec("panda")))
    refusals = []
    for msg, ring in cases:
        try:
            planner.plan_primitive(
                Primitive.from_message({**msg, "T_base_sim": default_T_base_sim().tolist()}),
                READY_Q,
                ring=ring_from_message(ring),
            )
        except ProtocolError as err:
            refusals.append(err)
    assert refusals, "40 uniform actions all planned: nothing to check"
    for err in refusals:
        assert err.details and "segment" in err.details, err.message
        assert err.details["segment"] in err.message and err.to_error()["details"] == err.details
        if err.code == ErrorCode.COLLISION and err.details["segment"] != "grasp":
            assert all(f"{a} / {b}" in err.message for a, b in err.details["pairs"])
            assert " | " in refusal_reason(err)
