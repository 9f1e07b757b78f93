"""What the viewer shows, as plain data: the default scene and the live state tests read.

SI units inside (metres, radians, N m^2, kg/m); the GUI converts at its edge (``params``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sim.materials import SEGMENT_LENGTH_M, RopeMaterial
from sim.primitive import GRASP_PITCH_RAD
from sim.ring import Ring

CUSTOM_PRESET = "custom"
"""Preset name shown once stiffness or density were edited away from a preset."""


@dataclasses.dataclass(frozen=True)
class ViewerConfig:
    """The default scene: the gripper holds particle 10 of a 40-particle rope beside the ring."""

    num_particles: int = 40
    grasp_index: int = 10
    segment_length_m: float = SEGMENT_LENGTH_M
    substeps: int = 8
    """Solver steps per 1/60 s frame. Statics do not depend on it, but a stiff rope caught in the
    ring after a preset jump (silk -> wire) diverged at 1-2 substeps and never at 8; 8 still costs
    under 0.5 ms per frame on one CPU core."""
    preset: str = "medium_nylon"
    """Initial material, a key of ``sim.materials.PRESETS``."""
    gripper_pose: tuple[float, float, float, float] = (0.0, 0.0, 0.45, GRASP_PITCH_RAD)
    """Initial gripper (x, y, z [m], clamp pitch [rad]): held level with the head towards the ring
    (+x), as the insertion task holds it after its grasp from above (``sim.primitive``)."""
    ring: Ring = Ring(centre_m=(0.20, 0.0, 0.30), angle_rad=0.0, inner_radius_m=0.015)
    """At the insertion task's nominal ring centre (``sim.env.TaskConfig``), where the policy was
    trained."""
    gripper_speed_m_per_s: float = 0.3
    """How fast the gripper follows a new height: a slider jump must not teleport the clamp."""
    gripper_turn_rate_rad_per_s: float = np.pi / 2
    follow_speed_m_per_s: float = 2.0
    """While the gripper follows the arm's TCP: fast enough to track any planned motion, yet the
    first catch-up (the arm starts elsewhere) takes a few frames instead of one jump."""
    follow_turn_rate_rad_per_s: float = 4 * np.pi
    settle_damping_per_s: float = 8.0
    """Drag used only while a fresh rope settles (at start and after a reset) [1/s]."""
    settle_s: float = 2.0
    """Simulated time of that settling [s]."""
    preview_linger_s: float = 1.5
    """How long a Preview holds its end pose before the rope hangs from the gripper again [s]."""


@dataclasses.dataclass
class ViewerState:
    """The live state; the controller's lock guards it, ``RopeController.snapshot`` copies it."""

    ring: Ring
    ring_version: int
    """Incremented on every accepted ring change, so the scene redraws the mesh only then."""
    material: RopeMaterial
    preset: str
    """A key of ``PRESETS`` or ``CUSTOM_PRESET``."""
    gripper_target: np.ndarray
    """(4,) pose the gripper moves towards: x, y, z [m], pitch [rad]."""
    gripper_pose: np.ndarray
    """(4,) pose of the gripper at the last frame."""
    positions_m: np.ndarray
    """(n, 3) particle positions after the last frame [m]."""
    grasp_index: int
    frame: int = 0
    resets: int = 0
    """How many times a diverged simulation was reset."""
    notice: str = ""
    """The last message for the user (a clamp, a refusal, a reset); empty when nothing happened."""
    notice_count: int = 0
    following: bool = False
    """True while the gripper follows the robot's TCP (sim backend, a motion running)."""
    previewing: bool = False
    """True while a policy Preview plays in the simulation (the gripper follows its trajectory)."""
