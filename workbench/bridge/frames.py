"""The frames contract between the simulator and the robot (ARCHITECTURE.md, PROTOCOL.md "Frames").

Simulator frame: SI units, z up, table surface at z = 0, insertion plane = world x-z plane
(plane normal +y). A gripper pose is (x, y, z, hand rotation r): a point of the hand and the
hand's rotation by r about world +y from the grasp from above. At r = 0 the approach axis (TCP z)
is world -z and TCP x, along which the held rope runs, is world +x; in general TCP x is
R_y(r) (1, 0, 0) = (cos r, 0, -sin r), so a positive rotation tilts the rope's +x end down. The
fingers close along TCP y = world -y, across the insertion plane. (The simulator's clamp pitch p,
whose held tangent is the same line turned the other way, is r + pi: ``sim.primitive``.)

``T_base_sim`` maps simulator coordinates to robot base coordinates:
p_base = T_base_sim @ p_sim. By default the insertion plane is the base's y-z plane 0.5 m in
front of the robot: sim +x -> base +y, sim +y -> base -x, sim +z -> base +z, and the simulator
origin sits at base (0.5, 0.1, 0) (the robot is mounted on the table top, z = 0). The robot
base thus stands at sim (x, y) = (-0.1, +0.5), beside the insertion plane and facing it, halfway
between the rope (lying along sim -x from its head at x 0.00 +- 0.05, so x -0.52 .. 0.05) and
the ring (x 0.20 +- 0.05, 0.25-0.35 m above the table). The task spans about 0.8 m along sim x;
laid along base y it stays within the Panda's reach.

A hand that grasps a rope lying on the table holds it below its TCP (its pads close above the
table top): ``tcp_holding`` and ``held_point`` turn the held rope's pose into the TCP's and back.

The ring is an annulus of the simulator frame, in the simulator's convention (``sim.ring``):
centre, the paper's ring angle theta, whose insertion direction (the ring's axis) is
(sin theta, 0, -cos theta), inner radius, outer radius and depth.

Pure numpy and pinocchio's SE3; must not import anything else of the bridge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

DEFAULT_SIM_ORIGIN_IN_BASE_M = (0.5, 0.1, 0.0)
DEFAULT_SIM_ROTATION_IN_BASE = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""Columns: the simulator's x, y, z axes in the base frame (a rotation by +90 deg about z)."""

# TCP orientation at hand rotation 0: x = world +x, y = world -y, z = world -z.
_R_PITCH0 = np.diag([1.0, -1.0, -1.0])


def default_T_base_sim() -> np.ndarray:
    """The default simulator-to-base transform, shape (4, 4)."""
    T = np.eye(4)
    T[:3, :3] = DEFAULT_SIM_ROTATION_IN_BASE
    T[:3, 3] = DEFAULT_SIM_ORIGIN_IN_BASE_M
    return T


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def as_transform(T: np.ndarray | None) -> pin.SE3:
    """A validated rigid transform from a (4, 4) array (None -> the default)."""
    T = default_T_base_sim() if T is None else np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("T_base_sim must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ValueError("T_base_sim's last row must be [0, 0, 0, 1]")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("T_base_sim's rotation block must be a proper rotation (R^T R = I)")
    return pin.SE3(R, T[:3, 3])


def tcp_in_sim(pose: tuple[float, float, float, float]) -> pin.SE3:
    """The TCP placement in the simulator frame for a TCP pose (x, y, z [m], hand rotation [rad])."""
    x, y, z, hand_rotation = pose
    return pin.SE3(rot_y(hand_rotation) @ _R_PITCH0, np.array([x, y, z], dtype=float))


def tcp_holding(pose, held_below_tcp_m: float) -> tuple[float, float, float, float]:
    """The TCP pose (x, y, z, hand rotation) of a hand that holds the rope point ``pose`` (the same
    four numbers) ``held_below_tcp_m`` below its TCP on the approach axis, R_y(r) (0, 0, -1)."""
    x, y, z, rotation = (float(v) for v in pose)
    dx, _, dz = rot_y(rotation) @ np.array([0.0, 0.0, float(held_below_tcp_m)])
    return (x + dx, y, z + dz, rotation)


def held_point(tcp_pose, held_below_tcp_m: float) -> tuple[float, float, float, float]:
    """Inverse of :func:`tcp_holding`: the rope point a TCP at ``tcp_pose`` holds."""
    return tcp_holding(tcp_pose, -float(held_below_tcp_m))


def sim_pose_of_tcp(simMtcp: pin.SE3) -> tuple[float, float, float, float]:
    """Inverse of :func:`tcp_in_sim`: (x, y, z, hand rotation), projecting out any roll or yaw."""
    M = simMtcp.rotation @ _R_PITCH0.T  # = R_y(hand rotation) when the pose obeys the contract
    hand_rotation = math.atan2(M[0, 2], M[0, 0])
    x, y, z = simMtcp.translation
    return float(x), float(y), float(z), float(hand_rotation)


@dataclass(frozen=True)
class Ring:
    """The insertion ring in the simulator frame (the fields of ``sim.ring.Ring``; no defaults: the
    ring is the one the request names)."""

    centre_m: np.ndarray
    """Centre, shape (3,) [m]."""
    angle_rad: float
    """The paper's ring angle theta [rad] (module docstring)."""
    inner_radius_m: float
    outer_radius_m: float
    depth_m: float

    def __post_init__(self):
        if not 0.0 < self.inner_radius_m < self.outer_radius_m:
            raise ValueError(
                f"ring inner radius {self.inner_radius_m} m must be in (0, outer radius {self.outer_radius_m} m)"
            )

    @property
    def axis(self) -> np.ndarray:
        """The insertion direction (sin theta, 0, -cos theta), shape (3,)."""
        return np.array([math.sin(self.angle_rad), 0.0, -math.cos(self.angle_rad)])

    def placement_in_sim(self) -> pin.SE3:
        """A frame at the ring centre whose z axis is the ring axis (coal cylinders lie on z)."""
        z = self.axis
        y = np.array([0.0, 1.0, 0.0])
        x = np.cross(y, z)
        return pin.SE3(np.column_stack([x, y, z]), np.asarray(self.centre_m, dtype=float))
