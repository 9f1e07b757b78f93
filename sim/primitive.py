"""The paper's motion primitive: a 7-D action in [-1, 1] -> a gripper trajectory, open loop.

Action ``(i_p, p0_s, p0_t, pT_s, pT_t, q0, qT)``:
- ``i_p`` picks the grasped particle among 1 .. n - 2 (the rope's *head*, the paper's particle 1,
  is our particle 0 and goes into the ring first; a small i_p grasps near the head);
- ``p0`` and ``pT`` are points in two rectangles of the ring's local frame in the insertion plane
  (the paper's action-space figure): p0 before the ring's entry face, pT around and beyond it,
  coordinates ``s`` along the insertion direction a and ``t`` along the in-plane normal of a;
- ``q0`` and ``qT`` are the hand's rotations about the plane normal from the grasp pose.

The rope lies on the table with its head towards the ring (``sim.env.table_rope``) and is grasped
from above, clamp pitch ``GRASP_PITCH_RAD``. The action ranges keep every primitive within what a
Franka arm can do: the hand turns at most a quarter turn either way from the grasp, so the wrist
stays above the fingers (with the head away from the ring the task would need a half turn, which
puts the wrist under them); the gripper stops 2 cm before the ring's entry face, room for the
fingers; and it never goes below ``min_gripper_height_m`` above the table.

That is the ``"arm"`` task layout, the product's default. The ``"paper"`` layout (``LAYOUTS``) is
SoftGym's picker as the paper uses it: a clamp on one particle that is not an arm (no reach, no hand
links), may come up to the ring's entry face but never past it (poses within the ring's outer radius of
its axis are projected onto u <= -depth / 2: a picker inside the hole would carry the head through whatever the rope's
flexibility, which would make f irrelevant), turns about the plane normal as the arm's hand does
and stays 2 cm above the table. The README's Table II section says what the paper states and what
was chosen where it is silent.

The trajectory (grasp the rope on the table, lift, go to (p0, q0), then to (pT, qT), hold) comes
from a critically damped PD controller with velocity limits tracking the waypoints, sampled at the
simulator's frame rate; every episode has the same length so episodes batch. That is what the task
is trained on. A Franka moves otherwise: its bridge executes each phase as a straight line that
starts and ends at rest, at most a quarter of its joint limits fast (``profile="rest_to_rest"``,
``executed_on_arm``); a twin that must predict what the arm will do uses that profile.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from sim.ring import Ring, insertion_direction

ACTION_DIM = 7

GRASP_PITCH_RAD = np.pi
"""Clamp pitch of the grasp from above: tangent (cos p, 0, -sin p) = -x, along the rope lying on
the table from its head (towards +x, the ring) to its tail. What the bridge is sent is the hand's
rotation from this pose (``hand_rotation_rad``; the protocol's ``hand_rotation_rad``)."""


def hand_rotation_rad(pitch_rad: float) -> float:
    """The hand's rotation about +y from the grasp from above for a clamp pitch, in [-pi, pi]: the
    actions q0 and qT, the workbench's pitch slider and the bridge message's hand rotation."""
    return math.remainder(float(pitch_rad) - GRASP_PITCH_RAD, 2 * math.pi)


@dataclasses.dataclass(frozen=True)
class PrimitiveConfig:
    """Ranges of the action rectangles [m, rad] and the controller's limits; the defaults are the
    arm layout's (``LAYOUTS`` holds both layouts)."""

    layout: str = "arm"
    """The task layout's name: "arm" (what a Franka can do) or "paper" (SoftGym's picker)."""
    p0_s_range_m: tuple[float, float] = (-0.30, -0.08)
    """p0 along the insertion direction from the ring centre (negative: before the entry face)."""
    p0_t_range_m: tuple[float, float] = (-0.10, 0.10)
    pT_s_range_m: tuple[float, float] = (-0.12, -0.04)
    """pT along a: at most 2 cm before the entry face (at -depth/2), room for a Franka hand's
    fingers (about 1 cm either side of the rope) and a margin. The gripper cannot enter a
    1-2.5 cm hole, so the rope must be pushed or slid through; how far depends on its flexibility."""
    pT_t_range_m: tuple[float, float] = (-0.10, 0.10)
    rotation_range_rad: tuple[float, float] = (-np.pi / 2, np.pi / 2)
    """q0, qT: the hand's rotation about +y from the grasp pose (GRASP_PITCH_RAD). Within a quarter
    turn the wrist stays above the fingers; the pitch that points the head along the ring's axis,
    ``head_down_pitch``, lies inside for every ring angle in [0, 3 pi / 4]."""
    min_gripper_height_m: float = 0.06
    """Start and end poses are raised to at least this height above the table (a hand lower than
    this would put the fingers or the wrist into the table)."""
    lift_height_m: float = 0.30
    """Height above the table the grasped particle is lifted to before moving."""
    phase_durations_s: tuple[float, float, float, float] = (0.8, 1.2, 1.2, 0.8)
    """lift, go to p0, go to pT, hold."""
    max_speed_m_per_s: float = 0.5
    max_pitch_rate_rad_per_s: float = 2.0
    natural_frequency_rad_per_s: float = 12.0
    """PD gains kp = w^2, kd = 2 w (critically damped)."""
    profile: str = "pd"
    """How the phases are timed: "pd" (the tracker above, which blends the phases and moves as fast
    as its speed cap lets it; the task's) or "rest_to_rest" (each phase a straight line from its
    waypoint to the next traversed with the quintic time scaling 10 t^3 - 15 t^4 + 6 t^5 over the
    phase's whole duration, starting and ending at rest: the bridge's, workbench/bridge/timing.py)."""
    stop_at_entry_face: bool = False
    """Project every pose of the trajectory onto u <= -depth / 2 (the ring's entry face): the paper
    layout's picker may reach the face, never enter the hole. The arm layout's rectangles end 2 cm
    before it and its poses are the bridge's to check, so it keeps the PD's path as it is."""

    @property
    def episode_s(self) -> float:
        return float(sum(self.phase_durations_s))


LAYOUTS = {
    "arm": PrimitiveConfig(),
    "paper": PrimitiveConfig(
        layout="paper",
        p0_s_range_m=(-0.30, -0.10),
        p0_t_range_m=(-0.10, 0.10),
        pT_s_range_m=(-0.12, -0.02),
        pT_t_range_m=(-0.05, 0.05),
        min_gripper_height_m=0.02,
        stop_at_entry_face=True,
    ),
}
"""The two task layouts. paper: the action figure's two squares in the ring's frame, p0 a 20 cm
square 10-30 cm before the ring's centre and pT a 10 cm square whose near side is the entry face
(2 cm before the centre of the 4 cm deep ring); the picker stays 2 cm above the table. Rotations:
the paper gives no range; both layouts turn a quarter turn either way from the grasp, which holds
every pitch the task needs (``head_down_pitch`` for every ring angle). A half turn gives SAC four
times the rotation area to search for the same poses (measured at the reproduction's budget: one
of two seeds never inserted once in 12,288 episodes)."""


ARM_EXECUTED_PHASE_DURATIONS_S = (2.45, 1.55, 1.0, 0.8)
"""lift, transfer, insert as the bridge times them at its default speed scale 0.25: the medians of
the 30 thin-nylon plans of the Table III grid (seed 1; lift 2.42-2.47 s, transfer 0.52-3.11 s,
insert 0.87-1.66 s), and the task's hold. The outcome hardly depends on them within that range:
on those 30 scenes and 30 of rubber rope, these fixed durations and each plan's own gave the same
verdict as the planned joint trajectory in 30 / 30 and 27 / 30 (29 / 30 with each plan's own),
where the PD primitive's verdict agreed in 18 / 30 and 25 / 30 (README, Table III section)."""


def executed_on_arm(config: PrimitiveConfig) -> PrimitiveConfig:
    """``config``'s primitive as the Franka's bridge executes it: the same waypoints, rest to rest
    at the bridge's durations. For twins that must predict the arm's outcome (``dlo trial
    --search``), not for Table II, whose task is the PD primitive."""
    return dataclasses.replace(config, profile="rest_to_rest", phase_durations_s=ARM_EXECUTED_PHASE_DURATIONS_S)


def layout_config(layout: str) -> PrimitiveConfig:
    """The primitive of a task layout by name ("arm" or "paper")."""
    if layout not in LAYOUTS:
        raise ValueError(
            f"layout {layout!r}: choose one of {sorted(LAYOUTS)} (arm: what a Franka can do, "
            "the default; paper: SoftGym's picker as the paper uses it)"
        )
    return LAYOUTS[layout]


def _lerp(unit: np.ndarray, bounds) -> np.ndarray:
    low, high = bounds
    return low + 0.5 * (np.clip(unit, -1.0, 1.0) + 1.0) * (high - low)


def unit_from_range(value, bounds) -> np.ndarray:
    """Inverse of the action mapping: the action coordinate in [-1, 1] that gives ``value``."""
    low, high = bounds
    return np.clip(2.0 * (np.asarray(value, dtype=float) - low) / (high - low) - 1.0, -1.0, 1.0)


def ring_plane_frame(angle_rad: np.ndarray):
    """In-plane unit vectors (a, t) of rings with the given angles: a the insertion direction,
    t its normal rotated towards +z. Shapes (..., 3)."""
    a = insertion_direction(angle_rad)
    t = np.stack([-a[..., 2], np.zeros_like(a[..., 0]), a[..., 0]], axis=-1)  # a turned by +90 deg towards +z
    return a, t


def wrap_angle(angle_rad: np.ndarray) -> np.ndarray:
    """Angles in (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(angle_rad, dtype=float), 2.0 * np.pi)


def head_down_pitch(angle_rad: np.ndarray) -> np.ndarray:
    """Pitch whose clamp tangent points the rope's head (particle 0, behind the clamp) along a,
    as the rotation from the grasp the hand makes: in GRASP_PITCH_RAD + [-pi, pi).

    The clamp tangent is (cos pitch, 0, -sin pitch) and the head lies along minus it. For the
    paper's ring angles it is 3 pi / 2 - theta."""
    a = insertion_direction(angle_rad)
    return GRASP_PITCH_RAD + wrap_angle(np.arctan2(a[..., 2], -a[..., 0]) - GRASP_PITCH_RAD)


def decode_action(
    action: np.ndarray,
    ring_centre_m: np.ndarray,
    ring_angle_rad: np.ndarray,
    num_particles: int,
    config: PrimitiveConfig = PrimitiveConfig(),
) -> dict:
    """Map actions (E, 7) in [-1, 1] to grasp indices and start/end poses (E, 4) in the world."""
    act = np.asarray(action, dtype=float).reshape(-1, ACTION_DIM)
    if not np.all(np.isfinite(act)):
        raise ValueError("action contains NaN or infinite values")
    centre = np.asarray(ring_centre_m, dtype=float).reshape(-1, 3)
    angle = np.asarray(ring_angle_rad, dtype=float).reshape(-1)
    a, t = ring_plane_frame(angle)
    grasp = np.rint(_lerp(act[:, 0], (1, num_particles - 2))).astype(int)
    p0 = (
        centre + _lerp(act[:, 1], config.p0_s_range_m)[:, None] * a + _lerp(act[:, 2], config.p0_t_range_m)[:, None] * t
    )
    pT = (
        centre + _lerp(act[:, 3], config.pT_s_range_m)[:, None] * a + _lerp(act[:, 4], config.pT_t_range_m)[:, None] * t
    )
    q0 = GRASP_PITCH_RAD + _lerp(act[:, 5], config.rotation_range_rad)
    qT = GRASP_PITCH_RAD + _lerp(act[:, 6], config.rotation_range_rad)
    start = np.concatenate([p0, q0[:, None]], axis=1)
    end = np.concatenate([pT, qT[:, None]], axis=1)
    start[:, 1] = end[:, 1] = 0.0  # the insertion plane
    for pose in (start, end):
        pose[:, 2] = np.maximum(pose[:, 2], config.min_gripper_height_m)
    return {"grasp_index": grasp, "start_pose": start, "end_pose": end}


def pd_trajectory(waypoints: np.ndarray, frame_dt_s: float, config: PrimitiveConfig = PrimitiveConfig()) -> np.ndarray:
    """Track (E, K, 4) waypoints (the first is the initial pose), one phase per later waypoint.

    Returns poses (E, F + 1, 4) at frame boundaries. Velocities are clipped per frame to the
    controller's translation and pitch limits.
    """
    wps = np.asarray(waypoints, dtype=float)
    durations = config.phase_durations_s
    if wps.shape[1] != len(durations) + 1:
        raise ValueError(f"need {len(durations) + 1} waypoints (initial + one per phase), got {wps.shape[1]}")
    w = config.natural_frequency_rad_per_s
    kp, kd = w * w, 2.0 * w
    frames_per_phase = [int(round(d / frame_dt_s)) for d in durations]
    total = sum(frames_per_phase)
    poses = np.empty((wps.shape[0], total + 1, 4))
    x = wps[:, 0].copy()
    v = np.zeros_like(x)
    poses[:, 0] = x
    f = 0
    for phase, count in enumerate(frames_per_phase):
        target = wps[:, phase + 1]
        for _ in range(count):
            v = v + frame_dt_s * (kp * (target - x) - kd * v)
            speed = np.linalg.norm(v[:, :3], axis=1, keepdims=True)
            v[:, :3] *= np.minimum(1.0, config.max_speed_m_per_s / np.maximum(speed, 1e-12))
            v[:, 3] = np.clip(v[:, 3], -config.max_pitch_rate_rad_per_s, config.max_pitch_rate_rad_per_s)
            x = x + frame_dt_s * v
            f += 1
            poses[:, f] = x
    return poses


def rest_to_rest_trajectory(
    waypoints: np.ndarray, frame_dt_s: float, config: PrimitiveConfig = PrimitiveConfig()
) -> np.ndarray:
    """(E, K, 4) waypoints joined by straight segments, one phase each, every one traversed with
    the quintic time scaling over its whole duration (zero velocity and acceleration at both ends).
    Returns poses (E, F + 1, 4) at frame boundaries, the frames of ``pd_trajectory``."""
    wps = np.asarray(waypoints, dtype=float)
    durations = config.phase_durations_s
    if wps.shape[1] != len(durations) + 1:
        raise ValueError(f"need {len(durations) + 1} waypoints (initial + one per phase), got {wps.shape[1]}")
    parts = [wps[:, :1]]
    for phase, d in enumerate(durations):
        count = int(round(d / frame_dt_s))
        tau = np.arange(1, count + 1) / max(count, 1)
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        a, b = wps[:, phase], wps[:, phase + 1]
        parts.append(a[:, None] + s[None, :, None] * (b - a)[:, None])
    return np.concatenate(parts, axis=1)


PROFILES = {"pd": pd_trajectory, "rest_to_rest": rest_to_rest_trajectory}


def stop_at_entry_face(
    poses: np.ndarray,
    ring_centre_m: np.ndarray,
    ring_angle_rad: np.ndarray,
    ring_depth_m: float,
    ring_outer_radius_m: float,
) -> np.ndarray:
    """Poses (E, F, 4) with every position inside the ring's cylinder (distance from the axis
    below the outer radius) and past its entry face (u > -depth / 2) moved back onto the face
    along the axis: the picker may touch the face, never enter the hole or the wall."""
    out = np.array(poses, dtype=float)
    a = insertion_direction(np.asarray(ring_angle_rad, dtype=float).reshape(-1))[:, None, :]
    d = out[..., :3] - np.asarray(ring_centre_m, dtype=float).reshape(-1, 1, 3)
    u = np.sum(d * a, axis=-1, keepdims=True)
    rho = np.linalg.norm(d - u * a, axis=-1, keepdims=True)
    past = np.where(rho < ring_outer_radius_m, np.maximum(u + 0.5 * ring_depth_m, 0.0), 0.0)
    out[..., :3] -= past * a
    return out


def primitive_trajectory(
    action: np.ndarray,
    rope_positions_m: np.ndarray,
    ring_centre_m: np.ndarray,
    ring_angle_rad: np.ndarray,
    frame_dt_s: float,
    config: PrimitiveConfig = PrimitiveConfig(),
    ring_depth_m: float = Ring.depth_m,
    ring_outer_radius_m: float = Ring.outer_radius_m,
):
    """Grasp indices (E,) and gripper poses (E, F + 1, 4) for actions on ropes lying on the table."""
    rope = np.asarray(rope_positions_m, dtype=float)
    decoded = decode_action(action, ring_centre_m, ring_angle_rad, rope.shape[1], config)
    g = decoded["grasp_index"]
    grasp_point = rope[np.arange(len(g)), g]
    grasp_pose = np.concatenate([grasp_point, np.full((len(g), 1), GRASP_PITCH_RAD)], axis=1)
    lifted = grasp_pose.copy()
    lifted[:, 2] = grasp_point[:, 2] + config.lift_height_m
    start, end = decoded["start_pose"], decoded["end_pose"]
    waypoints = np.stack([grasp_pose, lifted, start, end, end], axis=1)
    if config.profile not in PROFILES:
        raise ValueError(f"profile {config.profile!r}: choose one of {sorted(PROFILES)}")
    poses = PROFILES[config.profile](waypoints, frame_dt_s, config)
    if config.stop_at_entry_face:
        poses = stop_at_entry_face(poses, ring_centre_m, ring_angle_rad, ring_depth_m, ring_outer_radius_m)
    return g, poses, decoded
