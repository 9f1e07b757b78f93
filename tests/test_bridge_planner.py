"""Planning: primitives become checked trajectories within Franka's limits, or are refused."""

import dataclasses
import math

import numpy as np
import pytest

from workbench.bridge.frames import Ring, as_transform, held_point, sim_pose_of_tcp
from workbench.bridge.kinematics import READY_Q, Kinematics, robot_spec
from workbench.bridge.planner import GripperAction, Planner, PlannerConfig, Primitive, preview
from workbench.bridge.protocol import ErrorCode, GripperPose, ProtocolError
from workbench.bridge.timing import finite_difference_derivatives, time_segment


@pytest.fixture(scope="module")
def kin():
    return Kinematics(robot_spec("panda"))


@pytest.fixture(scope="module")
def planner(kin):
    return Planner(kin)


def primitive(grasp_m, lift_height_m, start, end) -> Primitive:
    """A primitive of TCP poses given as (x, y, z, hand rotation)."""
    return Primitive(tuple(grasp_m), lift_height_m, GripperPose(start[:3], start[3]), GripperPose(end[:3], end[3]))


def random_primitive(rng) -> Primitive:
    """A primitive in the region the insertion task uses (the ring 0.4-0.7 m from the base)."""
    start = (rng.uniform(-0.08, 0.08), 0.0, rng.uniform(0.08, 0.25), rng.uniform(-0.3, 0.4))
    end = (
        start[0] + rng.uniform(0.05, 0.2),
        0.0,
        start[2] + rng.uniform(-0.05, 0.05),
        start[3] + rng.uniform(-0.2, 0.2),
    )
    grasp = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), 0.005])
    return primitive(grasp, rng.uniform(0.08, 0.2), start, end)


def assert_within_limits(segment, limits, kin):
    q = segment.q
    assert np.all(q >= kin.limits.q_min) and np.all(q <= kin.limits.q_max), segment.name
    v, a, j = finite_difference_derivatives(q, segment.dt)
    assert np.all(np.abs(v) <= limits.v_max), f"{segment.name}: velocity"
    assert np.all(np.abs(a) <= limits.a_max), f"{segment.name}: acceleration"
    assert np.all(np.abs(j) <= limits.j_max), f"{segment.name}: jerk"
    # Rest to rest: the first and last sampled velocities are (nearly) zero.
    assert np.max(np.abs(v[0])) < 1e-3 and np.max(np.abs(v[-1])) < 1e-3, segment.name
    np.testing.assert_allclose(segment.dq[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(segment.dq[-1], 0.0, atol=1e-12)


def test_every_planned_primitive_respects_the_joint_limits(kin, planner):
    rng = np.random.default_rng(7)
    limits = kin.limits.scaled(planner.config.speed_scale)
    n_segments = 0
    for _ in range(20):
        prim = random_primitive(rng)
        plan = planner.plan_primitive(prim, READY_Q)
        for segment in plan.segments:
            assert_within_limits(segment, limits, kin)
            n_segments += 1
        # The plan ends at the requested end pose.
        reached = sim_pose_of_tcp(plan.baseMsim.inverse() * kin.fk(plan.q_end))
        np.testing.assert_allclose(held_point(reached, plan.held_below_tcp_m), prim.end.as_tuple(), atol=1e-4)
        # Segments join without jumps, and the gripper grasps after the descent.
        for a, b in zip(plan.segments, plan.segments[1:]):
            np.testing.assert_allclose(a.q[-1], b.q[0], atol=1e-12)
        names = [s.name if not isinstance(s, GripperAction) else s.action for s in plan.steps]
        assert names == ["open", "approach", "descend", "grasp", "lift", "transfer", "insert"]
    assert n_segments == 100


def test_full_speed_joint_plans_respect_the_unscaled_limits(kin, planner):
    rng = np.random.default_rng(3)
    done = 0
    for _ in range(45):  # the path, not only the target, must stay in the box: some are refused
        target = np.clip(READY_Q + rng.uniform(-0.7, 0.7, 7), kin.limits.q_min + 0.02, kin.limits.q_max - 0.02)
        try:
            plan = planner.plan_joints(target, READY_Q, speed_scale=1.0)
        except ProtocolError as exc:
            assert exc.code in (ErrorCode.COLLISION, ErrorCode.OUT_OF_WORKSPACE)
            continue
        assert_within_limits(plan.segments[0], kin.limits, kin)
        done += 1
    assert done >= 20


def test_timing_uses_the_limits_it_is_given(kin):
    """At least one of velocity, acceleration or jerk is near its limit: the time is short."""
    qs = np.vstack([READY_Q, READY_Q + 0.5])
    seg = time_segment("t", qs, kin.limits)
    v, a, j = finite_difference_derivatives(seg.q, seg.dt)
    ratio = max(
        np.max(np.abs(v) / kin.limits.v_max),
        np.max(np.abs(a) / kin.limits.a_max),
        np.max(np.abs(j) / kin.limits.j_max),
    )
    assert 0.85 < ratio <= 1.0


def test_plan_preview_is_plain_data(kin, planner):
    plan = planner.plan_primitive(random_primitive(np.random.default_rng(1)), READY_Q)
    out = preview(plan, kin, 0.02, 0.5)
    assert out["plan_id"] == plan.id
    assert len(out["trajectory"]["t"]) == len(out["trajectory"]["q"]) == len(out["trajectory"]["tcp_sim"])
    assert np.all(np.diff(out["trajectory"]["t"]) >= 0)
    assert out["duration_s"] == pytest.approx(plan.duration_s + 2 * 0.5)


def test_the_grasp_carries_the_opening_below_which_it_missed_the_rope(planner):
    """Review of session 18: the real arm accepted any finger opening as a held rope (the grasp
    target 0 m with franky's epsilons spanned the hand's whole range), so a grasp on nothing went on
    to lift and insert and ended "succeeded". The plan now says how far apart a held rope keeps
    the fingers, from the primitive's rope diameter."""
    base = random_primitive(np.random.default_rng(1))
    grasps = lambda prim: [
        s for s in planner.plan_primitive(prim, READY_Q).steps if isinstance(s, GripperAction) and s.action == "grasp"
    ]  # noqa: E731
    (thick,) = grasps(dataclasses.replace(base, rope_diameter_m=0.008))
    (thin,) = grasps(dataclasses.replace(base, rope_diameter_m=0.001))
    (unknown,) = grasps(base)
    assert thick.holds_at_least_m == pytest.approx(0.4 * 0.008)  # a squeezed rope keeps 40 % of its diameter
    assert thin.holds_at_least_m == pytest.approx(5e-4)  # never below what closed, empty fingers read
    assert unknown.holds_at_least_m is None  # nothing to check by: the franka backend refuses it
    assert thick.to_dict()["holds_at_least_m"] == thick.holds_at_least_m


def test_the_rope_held_below_the_tcp_goes_where_the_primitive_says(kin, planner):
    """The pads close above the table, so a rope lying on it hangs below the TCP: the start and end
    poses are the rope's, and the TCP is that far above them on the turned hand's approach axis."""
    on_table = primitive((0.0, 0.0, 0.003), 0.1, (-0.1, 0.0, 0.15, 0.4), (0.0, 0.0, 0.15, -0.3))
    plan = planner.plan_primitive(on_table, READY_Q)
    assert plan.held_below_tcp_m == pytest.approx(planner.grasp_tcp_min_z_m - 0.003)
    descend = next(s for s in plan.segments if s.name == "descend")
    tcp_at_grasp = sim_pose_of_tcp(plan.baseMsim.inverse() * kin.fk(descend.q[-1]))
    assert tcp_at_grasp[2] - 0.003 == pytest.approx(plan.held_below_tcp_m, abs=1e-4)  # what the hand holds
    for segment, rope in (("transfer", on_table.start), ("insert", on_table.end)):
        q = next(s for s in plan.segments if s.name == segment).q[-1]
        tcp = sim_pose_of_tcp(plan.baseMsim.inverse() * kin.fk(q))
        np.testing.assert_allclose(held_point(tcp, plan.held_below_tcp_m), rope.as_tuple(), atol=1e-4)
        rotation = rope.hand_rotation_rad
        np.testing.assert_allclose(
            np.subtract(tcp[:3], rope.position_m),
            plan.held_below_tcp_m * np.array([np.sin(rotation), 0.0, np.cos(rotation)]),
            atol=1e-4,
        )
    in_the_air = primitive((0.0, 0.0, 0.05), 0.1, (-0.1, 0.0, 0.15, 0.4), (0.0, 0.0, 0.15, -0.3))
    assert planner.plan_primitive(in_the_air, READY_Q).held_below_tcp_m == 0.0  # the TCP at the rope


def refusal(fn, *args, **kwargs) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        fn(*args, **kwargs)
    return info.value


def test_out_of_workspace_targets_are_refused(planner):
    prim = primitive(np.array([0.0, 0.0, 0.005]), 0.1, (0.6, 0.0, 0.1, 0.0), (0.7, 0.0, 0.1, 0.0))
    assert refusal(planner.plan_primitive, prim, READY_Q).code == ErrorCode.OUT_OF_WORKSPACE
    below = primitive(np.array([0.0, 0.0, 0.005]), 0.1, (0.0, 0.0, 0.1, 0.0), (0.1, 0.0, -0.1, 0.0))
    assert refusal(planner.plan_primitive, below, READY_Q).code == ErrorCode.OUT_OF_WORKSPACE
    under_table = primitive(np.array([0.0, 0.0, -0.1]), 0.1, (0.0, 0.0, 0.1, 0.0), (0.1, 0.0, 0.1, 0.0))
    err = refusal(planner.plan_primitive, under_table, READY_Q)
    assert err.code == ErrorCode.COLLISION and "below the table top" in err.message


def test_out_of_limit_joint_targets_are_refused(kin, planner):
    target = READY_Q.copy()
    target[3] = kin.limits.q_max[3] + 0.01
    assert refusal(planner.plan_joints, target, READY_Q).code == ErrorCode.OUT_OF_LIMITS
    outside = READY_Q.copy()
    outside[0] = 3.2
    assert refusal(planner.plan_joints, READY_Q, outside).code == ErrorCode.OUT_OF_LIMITS


def test_unreachable_targets_are_refused(kin):
    roomy = Planner(kin, PlannerConfig(workspace_min_m=(-2, -2, -2), workspace_max_m=(2, 2, 2)))
    far = primitive(np.array([0.0, 0.0, 0.005]), 0.1, (0.6, 0.0, 0.3, 0.0), (0.7, 0.0, 0.3, 0.0))
    assert refusal(roomy.plan_primitive, far, READY_Q).code == ErrorCode.UNREACHABLE


def test_colliding_plans_are_refused(planner):
    prim = primitive(np.array([0.0, 0.0, 0.005]), 0.15, (-0.1, 0.0, 0.15, 0.0), (0.05, 0.0, 0.15, 0.0))
    planner.plan_primitive(prim, READY_Q)  # free without a ring
    ring_on_path = Ring(np.array([-0.02, 0.0, 0.15]), math.pi / 2, 0.015, 0.04, 0.04)  # inserting along +x
    err = refusal(planner.plan_primitive, prim, READY_Q, ring_on_path)
    assert err.code == ErrorCode.COLLISION and "ring" in err.message


def test_self_colliding_joint_targets_are_refused(kin):
    roomy = Planner(kin, PlannerConfig(workspace_min_m=(-2, -2, -2), workspace_max_m=(2, 2, 2)))
    folded = np.array([0.0, 0.0, 0.0, -3.0, 0.0, 0.0, 0.0])
    err = refusal(roomy.plan_joints, folded, READY_Q)
    assert err.code == ErrorCode.COLLISION and "link" in err.message


def test_the_cells_T_base_sim_moves_the_whole_primitive_and_a_request_cannot(kin, planner):
    prim = primitive(np.array([0.0, 0.0, 0.005]), 0.1, (-0.1, 0.0, 0.15, 0.1), (0.0, 0.0, 0.15, 0.1))
    T = np.eye(4)
    T[:3, 3] = (0.5, 0.1, 0.0)
    cell = Planner(kin, PlannerConfig(T_base_sim=tuple(map(tuple, T))))
    plan = cell.plan_primitive(prim, READY_Q)
    oM = kin.fk(plan.q_end)  # the held rope, below the TCP on its approach axis (z), is at the end
    np.testing.assert_allclose(oM.translation + plan.held_below_tcp_m * oM.rotation[:, 2], [0.5, 0.1, 0.15], atol=1e-4)
    assert plan.baseMsim.isApprox(as_transform(T))
    repeated = dataclasses.replace(prim, T_base_sim=tuple(map(tuple, T)))
    assert cell.plan_primitive(repeated, READY_Q).baseMsim.isApprox(as_transform(T))
    err = refusal(planner.plan_primitive, repeated, READY_Q)  # not this planner's cell
    assert err.code == ErrorCode.INVALID_REQUEST and "cell" in err.message
