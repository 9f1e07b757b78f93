"""The seam between the simulator and the arm, pinned (issue 14 item 1): for one scene (a rope
lying on the table, a ring at theta = 1.43 rad, one action decoded by ``sim.primitive``), the joint
path the bridge's planner makes of the primitive as a trial sends it and as the workbench sends it
(the same: one conversion, ``workbench.bridge_messages``), and the refusal of a scene whose ring is
in the arm's way. The plan was recorded before the seam was restructured: a change of convention
that moved the arm moves it. Then the conversions themselves."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from sim.primitive import PrimitiveConfig, decode_action
from sim.ring import Ring
from workbench.bridge.frames import sim_pose_of_tcp
from workbench.bridge.kinematics import READY_Q, Kinematics, robot_spec
from workbench.bridge.planner import Planner, PlannerConfig, Primitive, ring_from_message
from workbench.bridge.protocol import ErrorCode, ProtocolError

ROPE_M = np.array([[-0.012 * i, 0.0, 0.0021] for i in range(40)])
"""A rope as an episode starts (``sim.env.table_rope(0.0)``): straight on the table from its head at
x = 0 along -x, 40 particles 1.2 cm apart, 0.1 mm above the table's contact with its 2 mm radius."""
RING = Ring(centre_m=(0.2, 0.0, 0.28), angle_rad=1.43, inner_radius_m=0.015)
ACTION = (-0.83, 0.62, 0.33, -0.02, 0.31, -0.48, -0.39)
RING_IN_THE_WAY = Ring(centre_m=(0.2, 0.0, 0.28), angle_rad=0.69, inner_radius_m=0.015)
ACTION_INTO_THE_RING = (0.95, -0.27, 0.14, 0.14, -0.44, 0.47, 0.98)

TOL_RAD = 1e-4
"""Joint positions may differ by the IK's tolerance (1e-5 m, 1e-4 rad), not by a convention."""
TOL_S = 1e-3


@pytest.fixture(scope="module")
def planner():
    # no bound on the computing time: this machine may be loaded, the plan is what is pinned
    return Planner(Kinematics(robot_spec("panda")), PlannerConfig(max_planning_time_s=60.0))


def scene(ring: Ring, action) -> SimpleNamespace:
    """The decoded primitive in the shape of the workbench's suggestion."""
    d = decode_action(
        np.array([action]), np.array([ring.centre_m]), np.array([ring.angle_rad]), len(ROPE_M), PrimitiveConfig()
    )
    return SimpleNamespace(
        rope_m=ROPE_M,
        grasp_index=int(d["grasp_index"][0]),
        start_pose=d["start_pose"][0],
        end_pose=d["end_pose"][0],
        ring=ring,
    )


def workbench_messages(s):
    from workbench.app.robot import ring_obstacle, suggestion_primitive

    return suggestion_primitive(s), ring_obstacle(s.ring)


def trial_messages(s):
    """What ``workbench.trial.run.plan_and_execute`` plans."""
    from workbench.bridge_messages import ring_message
    from workbench.trial.run import bridge_primitive

    grasp = s.rope_m[s.grasp_index]
    return bridge_primitive(grasp, s.start_pose, s.end_pose, PrimitiveConfig().lift_height_m), ring_message(s.ring)


def plan(planner, primitive, ring):
    """Plan a primitive and ring (typed messages or their JSON objects) from the ready pose."""
    if not isinstance(primitive, Primitive):
        primitive = Primitive.from_message(primitive)
    return planner.plan_primitive(primitive, READY_Q, ring=ring_from_message(ring))


def tcp_sim(planner, q) -> np.ndarray:
    return np.array(sim_pose_of_tcp(planner.baseMsim.inverse() * planner.kin.fk(q)))


def summary(p) -> dict:
    """Per segment: its duration and the joints halfway and at its end."""
    return {seg.name: (seg.duration_s, seg.q[len(seg.q) // 2], seg.q[-1]) for seg in p.segments}


def assert_pinned(p, pinned) -> None:
    got = summary(p)
    assert list(got) == list(pinned)
    for name, (duration, mid, end) in pinned.items():
        assert got[name][0] == pytest.approx(duration, abs=TOL_S), name
        np.testing.assert_allclose(got[name][1], mid, atol=TOL_RAD, err_msg=f"{name}: halfway")
        np.testing.assert_allclose(got[name][2], end, atol=TOL_RAD, err_msg=f"{name}: end")


PLAN = {
    "approach": (
        4.3810,
        (0.2170220, -0.4693867, -0.1302534, -2.3805012, -0.0624296, 1.9139194, 0.0816655),
        (0.3394169, -0.1075294, -0.2311474, -2.2606880, -0.0294952, 2.1557970, -0.6595497),
    ),
    "descend": (
        2.4430,
        (0.3341195, 0.1689007, -0.2255648, -2.3889728, 0.0677307, 2.5526130, -0.7300845),
        (0.2592753, 0.5242081, -0.1224967, -2.3357203, 0.2146397, 2.8503519, -0.8381630),
    ),
    "lift": (
        2.4390,
        (0.3413058, 0.1686458, -0.2326290, -2.3889009, 0.0696453, 2.5519651, -0.7314509),
        (0.3496576, -0.1077923, -0.2411784, -2.2606799, -0.0308255, 2.1557656, -0.6585476),
    ),
    "transfer": (
        2.7060,
        (0.3998236, -0.1142130, -0.2763121, -2.2517106, 0.4167429, 2.1493839, -0.8898212),
        (0.4456735, -0.0877814, -0.3038507, -2.2462145, 0.8612555, 2.0912405, -1.1200040),
    ),
    "insert": (
        0.5180,
        (0.4715578, -0.0794212, -0.2644931, -2.2368739, 0.7995571, 2.1492289, -1.0367759),
        (0.4952712, -0.0650203, -0.2287666, -2.2218287, 0.7322382, 2.1948704, -0.9496667),
    ),
}
"""(duration [s], joints halfway [rad], joints at the end [rad]) per segment: the trial's plan, recorded
at efcc8e7, where the trial planned twice (the second time with the start and end TCP poses raised by
how far below the TCP the first plan's hand held the rope). The workbench's plan of the same scene
was the first of those, 8 mm low; both are now this plan."""
REFUSAL = ("insert", [["panda_hand", "ring"]], 1.448)
"""(segment, colliding pairs, time into the segment [s]) of the refusal of the plan the arm would run.
At efcc8e7 the trial refused this scene already on its first, uncompensated plan
(("insert", [link7 and hand against the ring], 1.389)), and so did the workbench."""


def test_a_trial_plans_the_primitive_as_it_did(planner):
    assert_pinned(plan(planner, *trial_messages(scene(RING, ACTION))), PLAN)


def test_the_workbench_plans_the_suggestion_as_a_trial_does(planner):
    p = plan(planner, *workbench_messages(scene(RING, ACTION)))
    assert_pinned(p, PLAN)
    assert p.held_below_tcp_m == pytest.approx(0.0105 - ROPE_M[0, 2], abs=5e-4)  # the pads clear the table


def test_a_ring_in_the_way_is_refused_where_it_was(planner):
    with pytest.raises(ProtocolError) as err:
        plan(planner, *workbench_messages(scene(RING_IN_THE_WAY, ACTION_INTO_THE_RING)))
    assert err.value.code == ErrorCode.COLLISION
    d = err.value.details
    assert (d["segment"], d["pairs"]) == REFUSAL[:2]
    assert d["t_s"] == pytest.approx(REFUSAL[2], abs=TOL_S)


# --- the conversions themselves (workbench.bridge_messages) ----------------------------------------


@pytest.mark.parametrize("theta", [0.0, 0.7, np.pi / 2, 2.3, -3.0])
def test_the_bridge_collides_with_the_ring_the_simulator_simulates(theta):
    from workbench.bridge_messages import ring_message

    ring = Ring(centre_m=(0.2, 0.0, 0.28), angle_rad=theta, inner_radius_m=0.012, outer_radius_m=0.05, depth_m=0.03)
    geometry = ring_from_message(ring_message(ring).to_message())
    np.testing.assert_allclose(geometry.axis, ring.axis, atol=1e-15)  # one theta, one formula
    np.testing.assert_allclose(geometry.centre_m, ring.centre_m)
    assert (geometry.inner_radius_m, geometry.outer_radius_m, geometry.depth_m) == (0.012, 0.05, 0.03)


@pytest.mark.parametrize("pitch", [np.pi, np.pi / 2, 3 * np.pi / 2, np.pi + 0.3])
def test_a_clamp_pose_is_the_hand_holding_the_same_line(pitch):
    from workbench.bridge.frames import tcp_in_sim
    from workbench.bridge_messages import clamp_pose, gripper_pose

    clamp = np.array([0.1, 0.0, 0.2, pitch])
    pose = gripper_pose(clamp)
    assert pose.position_m == (0.1, 0.0, 0.2)
    assert pose.hand_rotation_rad == pytest.approx(pitch - np.pi)  # a quarter turn either way from above
    tangent = np.array([np.cos(pitch), 0.0, -np.sin(pitch)])  # sim.primitive's clamp tangent
    np.testing.assert_allclose(tcp_in_sim(pose.as_tuple()).rotation[:, 0], -tangent, atol=1e-12)  # the same line
    np.testing.assert_allclose(clamp_pose(pose), clamp, atol=1e-12)


def test_the_lift_is_the_one_of_the_config_that_decoded_the_action():
    import dataclasses

    from workbench.bridge_messages import suggestion_message

    s = scene(RING, ACTION)
    other = dataclasses.replace(PrimitiveConfig(), lift_height_m=0.2)
    assert suggestion_message(s, other).lift_height_m == 0.2
    assert suggestion_message(s, PrimitiveConfig()).lift_height_m == PrimitiveConfig().lift_height_m
