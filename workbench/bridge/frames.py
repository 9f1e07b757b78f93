"""The frames contract between the simulator and the robot (ARCHITECTURE.md, PROTOCOL.md "Frames").

Simulator frame: SI units, z up, table surface at z = 0, insertion plane = world x-z plane
(plane normal +y). A gripper pose is (x, y, z, pitch): the TCP position and a rotation by
``pitch`` about world +y. At pitch 0 the approach axis (TCP z) is world -z and the TCP x axis,
the direction of the held rope, is world +x; in general the rope's clamped tangent is
R_y(pitch) (1, 0, 0) = (cos pitch, 0, -sin pitch), so positive pitch tilts the rope below
horizontal. The fingers close along TCP y = world -y, across the insertion plane.

``T_base_sim`` maps simulator coordinates to robot base coordinates:
p_base = T_base_sim @ p_sim. By default the insertion plane is the base's y-z plane 0.5 m in
front of the robot: sim +x -> base +y, sim +y -> base -x, sim +z -> base +z, and the simulator
origin sits at base (0.5, 0.1, 0) (the robot is mounted on the table top, z = 0). The robot
base thus stands at sim (x, y) = (-0.1, +0.5), beside the insertion plane and facing it, halfway
between the rope (lying along sim -x from its head at x 0.00 +- 0.05, so x -0.52 .. 0.05) and
the ring (x 0.20 +- 0.05, 0.25-0.35 m above the table). The task spans about 0.8 m along sim x;
laid along base y it stays within the Panda's reach.

The ring is an annulus of the simulator frame: centre, axis direction
R_y(axis_angle) (1, 0, 0) in the x-z plane, inner radius, outer radius and depth.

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

RING_OUTER_RADIUS_M = 0.04
RING_DEPTH_M = 0.04

# TCP orientation at pitch 0: x = world +x, y = world -y, z = world -z.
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
    """The TCP placement in the simulator frame for a gripper pose (x, y, z, pitch)."""
    x, y, z, pitch = pose
    return pin.SE3(rot_y(pitch) @ _R_PITCH0, np.array([x, y, z], dtype=float))


def sim_pose_of_tcp(simMtcp: pin.SE3) -> tuple[float, float, float, float]:
    """Inverse of :func:`tcp_in_sim`: (x, y, z, pitch), projecting out any roll or yaw."""
    M = simMtcp.rotation @ _R_PITCH0.T  # = R_y(pitch) when the pose obeys the contract
    pitch = math.atan2(M[0, 2], M[0, 0])
    x, y, z = simMtcp.translation
    return float(x), float(y), float(z), float(pitch)


@dataclass(frozen=True)
class Ring:
    """The insertion ring in the simulator frame."""

    center: np.ndarray
    """Centre, shape (3,) [m]."""
    axis_angle_rad: float
    inner_radius_m: float
    outer_radius_m: float = RING_OUTER_RADIUS_M
    depth_m: float = RING_DEPTH_M

    def __post_init__(self):
        if not 0.0 < self.inner_radius_m < self.outer_radius_m:
            raise ValueError(
                f"ring inner radius {self.inner_radius_m} m must be in (0, outer radius "
                f"{self.outer_radius_m} m)"
            )

    @property
    def axis(self) -> np.ndarray:
        return rot_y(self.axis_angle_rad) @ np.array([1.0, 0.0, 0.0])

    def placement_in_sim(self) -> pin.SE3:
        """A frame at the ring centre whose z axis is the ring axis (coal cylinders lie on z)."""
        z = self.axis
        y = np.array([0.0, 1.0, 0.0])
        x = np.cross(y, z)
        return pin.SE3(np.column_stack([x, y, z]), np.asarray(self.center, dtype=float))
