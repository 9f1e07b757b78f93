"""The simulator's primitive, ring and clamp poses as the bridge's protocol messages, and the bridge's
TCP poses back as clamp poses: the one place where the simulator's types meet the arm's (issue 14).

The simulator (``sim.primitive``) moves a clamp: (x, y, z [m], clamp pitch p [rad]), whose held
tangent is (cos p, 0, -sin p), grasping the rope on the table from above at ``GRASP_PITCH_RAD`` = pi.
The bridge (``workbench/bridge/PROTOCOL.md``) moves a hand: a point and the hand's rotation r about
world +y from its grasp from above. A parallel gripper holds the same line either way, so
r = p - pi, wrapped into [-pi, pi] (``sim.primitive.hand_rotation_rad``), and the hand stays above
the rope. The ring is the simulator's in both: the paper's theta, every field carried. The lift
height is the one of the ``PrimitiveConfig`` the action was decoded with: what the simulated
primitive lifted is what the arm lifts. The clamp holds the particle itself, the hand holds the rope
below its TCP (its pads close above the table): a primitive's poses say where the rope goes, the
bridge raises the TCP by the hold, and ``clamp_pose`` with the plan's ``held_below_tcp_m`` maps the
TCP stream back to the rope.

Imports ``sim.primitive``, ``sim.ring`` and the bridge's ``protocol`` (pure data, no Pinocchio).
The bridge imports nothing of the simulator (tests/test_layers.py), so the conversion lives on the
caller's side, here, and every caller uses it: the Robot panel (``workbench.app.robot``), the
trial (``workbench.trial.run``) and the planner checks of policy primitives
(``workbench.policy_reach``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sim.primitive import GRASP_PITCH_RAD, PrimitiveConfig, hand_rotation_rad
from sim.ring import Ring
from workbench.bridge.protocol import GripperPose, PrimitiveMessage, RingMessage


def gripper_pose(clamp_pose) -> GripperPose:
    """A clamp pose (x, y, z [m], clamp pitch [rad]) as the bridge's gripper pose: the same point
    and the hand's rotation from the grasp from above."""
    x, y, z, pitch = (float(v) for v in clamp_pose)
    return GripperPose((x, y, z), hand_rotation_rad(pitch))


def clamp_pose(pose: GripperPose | Sequence[float], held_below_tcp_m: float = 0.0) -> np.ndarray:
    """Inverse of ``gripper_pose``: a bridge gripper pose (a ``GripperPose`` or the state's
    ``tcp_sim``, x, y, z, hand rotation) as a clamp pose, shape (4,); with ``held_below_tcp_m`` (a
    plan's), the pose of the rope a TCP at ``pose`` holds that far below it on its approach axis."""
    x, y, z, rotation = pose.as_tuple() if isinstance(pose, GripperPose) else (float(v) for v in pose)
    h = float(held_below_tcp_m)
    return np.array([x - h * math.sin(rotation), y, z - h * math.cos(rotation), rotation + GRASP_PITCH_RAD])


def primitive_message(
    grasp_point_m, start_pose, end_pose, lift_height_m: float, rope_diameter_m: float | None = None
) -> PrimitiveMessage:
    """The simulated primitive as the bridge's: grasp the particle at ``grasp_point_m`` (on the
    table), lift it by ``lift_height_m`` (the ``PrimitiveConfig``'s that decoded the action), carry
    it to the clamp pose ``start_pose`` and insert it to ``end_pose``. The clamp holds the particle
    itself, so its poses are where the held rope goes, which is what the message says: the bridge
    raises the TCP by how far below it the hand holds the rope (PROTOCOL.md ``plan``).
    ``rope_diameter_m`` (the material's: twice ``RopeMaterial.radius_m``) lets a real arm check its
    grasp; the franka backend refuses a primitive without it."""
    return PrimitiveMessage(
        grasp_m=tuple(float(v) for v in grasp_point_m),
        lift_height_m=float(lift_height_m),
        start=gripper_pose(start_pose),
        end=gripper_pose(end_pose),
        rope_diameter_m=rope_diameter_m,
    )


def rope_diameter_m(material) -> float:
    """The diameter a ``sim.materials.RopeMaterial``'s rope has [m] (its contact radius, doubled)."""
    return 2.0 * float(material.radius_m)


def suggestion_message(suggestion, config: PrimitiveConfig, rope_diameter_m: float | None = None) -> PrimitiveMessage:
    """``primitive_message`` of a policy suggestion (``workbench.app.policy.Suggestion``, or anything
    with its ``rope_m``, ``grasp_index``, ``start_pose`` and ``end_pose``) decoded with ``config``:
    its lift is that config's."""
    return primitive_message(
        suggestion.rope_m[suggestion.grasp_index],
        suggestion.start_pose,
        suggestion.end_pose,
        config.lift_height_m,
        rope_diameter_m,
    )


def ring_message(ring: Ring) -> RingMessage:
    """The bridge's ring obstacle for a ``sim.ring.Ring``: the same fields, the same theta."""
    return RingMessage(
        centre_m=tuple(float(v) for v in ring.centre_m),
        angle_rad=float(ring.angle_rad),
        inner_radius_m=float(ring.inner_radius_m),
        outer_radius_m=float(ring.outer_radius_m),
        depth_m=float(ring.depth_m),
    )
