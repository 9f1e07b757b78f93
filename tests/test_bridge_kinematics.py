"""Kinematics, frames and collision model of the bridge (no sockets, no backends)."""

import math
import threading

import numpy as np
import pinocchio as pin
import pytest

from workbench.bridge.collision import CollisionChecker, srdf_disabled_pairs
from workbench.bridge.frames import (
    Ring,
    as_transform,
    default_T_base_sim,
    sim_pose_of_tcp,
    tcp_in_sim,
)
from workbench.bridge.kinematics import READY_Q, Kinematics, robot_spec


@pytest.fixture(scope="module")
def panda():
    return Kinematics(robot_spec("panda"))


def test_model_files_come_from_the_installed_package(panda):
    spec = panda.spec
    assert spec.urdf.is_absolute() and spec.urdf.exists()
    assert "example-robot-data" in spec.urdf.as_posix()
    assert spec.tcp_frame == "panda_hand_tcp"
    assert panda.model.nq == 7
    np.testing.assert_allclose(panda.model.lowerPositionLimit, spec.limits.q_min)
    np.testing.assert_allclose(panda.model.upperPositionLimit, spec.limits.q_max)


def test_fr3_model_of_franky_sim_loads():
    kin = Kinematics(robot_spec("fr3"))
    assert kin.spec.tcp_frame == "fr3_hand_tcp"
    np.testing.assert_allclose(kin.model.lowerPositionLimit, kin.limits.q_min)
    np.testing.assert_allclose(kin.model.upperPositionLimit, kin.limits.q_max)


def test_ready_pose_points_down_with_x_forward(panda):
    oM = panda.fk(READY_Q)
    np.testing.assert_allclose(oM.rotation, np.diag([1.0, -1.0, -1.0]), atol=1e-9)
    assert 0.25 < oM.translation[0] < 0.35 and oM.translation[2] > 0.4


def test_ik_reaches_500_random_reachable_poses(panda):
    """Targets are FK of random in-limit configurations; IK starts from the ready pose."""
    rng = np.random.default_rng(12345)
    lo, hi = panda.limits.q_min + 0.05, panda.limits.q_max - 0.05
    worst_mm, worst_deg = 0.0, 0.0
    for _ in range(500):
        oMdes = panda.fk(rng.uniform(lo, hi))
        result = panda.ik(oMdes, READY_Q, restarts=50, rng=rng)
        oM = panda.fk(result.q)
        err_mm = 1000 * np.linalg.norm(oM.translation - oMdes.translation)
        err_deg = math.degrees(np.linalg.norm(pin.log3(oMdes.rotation.T @ oM.rotation)))
        assert panda.within_limits(result.q)
        worst_mm, worst_deg = max(worst_mm, err_mm), max(worst_deg, err_deg)
    print(f"IK 500 poses: worst {worst_mm:.2e} mm, {worst_deg:.2e} deg")
    assert worst_mm < 1.0 and worst_deg < 0.5


def test_ik_small_tcp_step_gives_small_joint_step(panda):
    """Seeded from the current q, a 1 cm TCP step stays on the same IK branch."""
    oMdes = panda.fk(READY_Q)
    oMdes.translation = oMdes.translation + np.array([0.01, -0.005, 0.005])
    result = panda.ik(oMdes, READY_Q)
    assert result.success
    assert np.max(np.abs(result.q - READY_Q)) < 0.05


def test_each_thread_gets_its_own_pinocchio_data(panda):
    """The server publishes FK of the arm on one thread while it plans on another; a shared
    Data would let one overwrite the other's frame placements between two calls."""
    seen = []
    thread = threading.Thread(target=lambda: seen.append(panda.data))
    thread.start()
    thread.join()
    assert panda.data is panda.data
    assert seen[0] is not panda.data


def test_sim_pose_contract():
    """The hand rotation r turns about world +y; the held rope runs along TCP x = (cos r, 0, -sin r)."""
    for rotation in (-0.4, 0.0, 0.3):
        M = tcp_in_sim((0.1, 0.0, 0.2, rotation))
        tangent = M.rotation[:, 0]
        np.testing.assert_allclose(tangent, [math.cos(rotation), 0.0, -math.sin(rotation)], atol=1e-12)
        if rotation == 0.0:
            np.testing.assert_allclose(M.rotation[:, 2], [0, 0, -1], atol=1e-12)  # approach
        assert abs(M.rotation[1, 1]) == pytest.approx(1.0)  # fingers close across the plane
        np.testing.assert_allclose(sim_pose_of_tcp(M), (0.1, 0.0, 0.2, rotation), atol=1e-12)
    assert tcp_in_sim((0, 0, 0, 0.3)).rotation[2, 0] < 0  # a positive rotation tilts the rope's +x end down


def test_default_T_base_sim_lays_the_insertion_plane_in_front_of_the_base():
    T = default_T_base_sim()
    np.testing.assert_allclose(T @ [0, 0, 0, 1], [0.5, 0.1, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0])  # sim x -> base y
    np.testing.assert_allclose(T[:3, :3] @ [0, 1, 0], [-1, 0, 0])  # sim y -> base -x
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, 0, 1])
    # The insertion plane (sim y = 0) is the plane base x = 0.5; the base stands beside it.
    np.testing.assert_allclose(np.linalg.inv(T) @ [0, 0, 0, 1], [-0.1, 0.5, 0, 1], atol=1e-12)
    assert as_transform(None).isApprox(as_transform(T))
    with pytest.raises(ValueError):
        as_transform(np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection is not a pose


def test_ring_axis_is_the_papers_theta():
    """The ring's angle is the simulator's theta: insertion direction (sin theta, 0, -cos theta)."""
    ring = Ring(np.zeros(3), 0.3, 0.01, 0.04, 0.04)
    np.testing.assert_allclose(ring.axis, [math.sin(0.3), 0, -math.cos(0.3)], atol=1e-12)
    np.testing.assert_allclose(Ring(np.zeros(3), 0.0, 0.01, 0.04, 0.04).axis, [0, 0, -1], atol=1e-12)  # down
    np.testing.assert_allclose(ring.placement_in_sim().rotation[:, 2], ring.axis, atol=1e-12)
    with pytest.raises(ValueError, match="inner radius"):
        Ring(np.zeros(3), 0.0, 0.05, 0.04, 0.04)


def test_srdf_pairs_are_disabled_but_others_checked(panda):
    checker = CollisionChecker(panda, as_transform(None))
    disabled = srdf_disabled_pairs(panda.spec.srdf, "panda_")
    assert frozenset(("panda_link0", "panda_link1")) in disabled
    names = checker._names
    for pair in checker.geom.collisionPairs:
        assert frozenset((names[pair.first], names[pair.second])) not in disabled
    assert checker.contacts(READY_Q) == []


def test_self_collision_is_detected(panda):
    folded = np.array([0.0, 0.0, 0.0, -3.0, 0.0, 0.0, 0.0])
    assert panda.within_limits(folded)
    links = {name for c in CollisionChecker(panda, as_transform(None)).contacts(folded) for name in (c.first, c.second)}
    assert "panda_link7" in links or "panda_hand" in links


def test_table_and_ring_collisions_are_detected(panda):
    base = as_transform(None)
    reaching_down = np.array([0.0, 1.6, 0.0, -0.8, 0.0, 1.5, 0.0])
    assert panda.fk(reaching_down).translation[2] < 0.0
    contacts = CollisionChecker(panda, base).contacts(reaching_down)
    assert any("table" in (c.first, c.second) for c in contacts)

    tcp_sim = base.inverse() * panda.fk(READY_Q)
    ring = Ring(tcp_sim.translation, math.pi / 2, 0.015, 0.04, 0.04)
    contacts = CollisionChecker(panda, base, ring).contacts(READY_Q)
    assert any("ring" in (c.first, c.second) for c in contacts)
    assert (
        CollisionChecker(panda, base, Ring(np.array([0.3, 0.3, 0.1]), math.pi / 2, 0.015, 0.04, 0.04)).contacts(READY_Q)
        == []
    )
