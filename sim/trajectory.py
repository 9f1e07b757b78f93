"""Gripper pose trajectories sampled at frame boundaries, the simulator's control input.

A pose is ``(x, y, z, pitch_rad)`` in the world frame; pitch rotates about +y and tilts the held
rope's tangent ``(cos pitch, 0, -sin pitch)`` below the horizontal.
"""

from __future__ import annotations

import numpy as np

from sim.materials import SEGMENT_LENGTH_M


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling 10 s^3 - 15 s^4 + 6 s^5 on [0, 1]: starts and ends at rest."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def waypoint_trajectory(waypoints: np.ndarray, durations_s, frame_dt_s: float) -> np.ndarray:
    """Poses at frame boundaries through waypoints (K, 4), each leg min-jerk over its duration.

    Returns (F + 1, 4) with F = round(sum(durations) / frame_dt).
    """
    waypoints = np.asarray(waypoints, dtype=float)
    durations = np.asarray(durations_s, dtype=float)
    if waypoints.ndim != 2 or waypoints.shape[1] != 4 or len(durations) != len(waypoints) - 1:
        raise ValueError("waypoints must be (K, 4) and durations_s must have K - 1 entries")
    if np.any(durations <= 0) or not np.all(np.isfinite(waypoints)):
        raise ValueError("durations must be positive and waypoints finite")
    frames = int(round(durations.sum() / frame_dt_s))
    t = np.arange(frames + 1) * frame_dt_s
    ends = np.cumsum(durations)
    starts = ends - durations
    poses = np.repeat(waypoints[:1], frames + 1, axis=0)
    for k in range(len(durations)):
        s = min_jerk((t - starts[k]) / durations[k])
        active = t >= starts[k]
        poses[active] = waypoints[k] + s[active, None] * (waypoints[k + 1] - waypoints[k])
    return poses


def standard_insertion(
    ring_centre_m=(0.15, 0.0, 0.15),
    rope_start_x_m: float = -0.40,
    grasp_index: int = 10,
    segment_length_m: float = SEGMENT_LENGTH_M,
    frame_dt_s: float = 1.0 / 60.0,
) -> np.ndarray:
    """The benchmark's 3 s primitive for a ring whose hole faces up (angle 0) and a 40-particle rope.

    Grasp particle ``grasp_index`` of the rope lying on the table along +x, lift 0.8 s, carry it
    above the ring while turning the clamp to point down 0.9 s, lower it through the hole 0.9 s,
    hold 0.4 s. Returns (181, 4) poses at 60 Hz.
    """
    cx, cy, cz = ring_centre_m
    grasp = (rope_start_x_m + grasp_index * segment_length_m, 0.0, 0.003, 0.0)
    lifted = (grasp[0], 0.0, 0.55, 0.0)
    above = (cx, cy, cz + 0.40, np.pi / 2)
    through = (cx, cy, cz + 0.27, np.pi / 2)
    return waypoint_trajectory([grasp, lifted, above, through, through], [0.8, 0.9, 0.9, 0.4], frame_dt_s)
