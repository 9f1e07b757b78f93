"""Insertion metrics and the reward of equation (3), from the rope's final state.

The rope's head (particle 0, the paper's p_1) goes in first. With u the coordinate along the
ring's insertion direction a (``sim.ring``) and rho the distance from its axis:
- ``rope_in``: the rope crosses the entry (ceiling) face u = -h/2 inside the hole (rho < r) on its
  way to the head, i.e. the head is past the ceiling and got there through the hole;
- ``rope_out``: likewise through the floor face u = +h/2: success (the paper's criterion);
- ``d_ceil`` / ``d_floor``: distances [m] from the head to the centres of the ceiling and floor
  faces. As in the paper's reward figure they are magnitudes; the paper's "average distance" is
  +d_floor on success and -d_floor otherwise.
- equation (3): r = 0.5 (rope_in + rope_out) + r_pen + r_dist with r_dist = -10 d_floor before
  insertion, 5 d_ceil halfway, 10 d_floor once through; r_pen = -2 if any segment reached 120 % of
  its rest length during the episode.
Distances in the reward are in metres, as in the paper.
"""

from __future__ import annotations

import numpy as np

from sim.ring import Ring, insertion_direction

STRETCH_PENALTY_RATIO = 1.2
STRETCH_PENALTY = -2.0


def _crosses_inside(u: np.ndarray, rho: np.ndarray, plane_u: float, radius: float) -> bool:
    """Walking from the head (index 0) towards the tail, the first crossing of u = plane_u from
    the head's side is inside the hole."""
    if u[0] <= plane_u:
        return False
    below = np.flatnonzero(u <= plane_u)
    if below.size == 0:
        return False  # the whole rope is past the plane: it cannot have come through the hole
    k = below[0]
    w = (u[k - 1] - plane_u) / (u[k - 1] - u[k])
    rho_cross = rho[k - 1] + w * (rho[k] - rho[k - 1])
    return bool(rho_cross < radius)


def insertion_metrics(
    positions_m: np.ndarray,
    ring_centre_m,
    ring_angle_rad: float,
    inner_radius_m: float,
    depth_m: float,
    max_stretch_ratio: float,
) -> dict:
    """Metrics and reward terms for one rope (n, 3) and its ring."""
    p = np.asarray(positions_m, dtype=float)
    c = np.asarray(ring_centre_m, dtype=float)
    a = insertion_direction(ring_angle_rad)
    d = p - c
    u = d @ a
    rho = np.linalg.norm(d - u[:, None] * a, axis=1)
    half = 0.5 * depth_m
    rope_in = _crosses_inside(u, rho, -half, inner_radius_m)
    rope_out = rope_in and _crosses_inside(u, rho, half, inner_radius_m)
    head = p[0]
    d_ceil = float(np.linalg.norm(head - (c - half * a)))
    d_floor = float(np.linalg.norm(head - (c + half * a)))
    if rope_out:
        r_dist = 10.0 * d_floor
    elif rope_in:
        r_dist = 5.0 * d_ceil
    else:
        r_dist = -10.0 * d_floor
    terms = {
        "stage": 0.5 * (float(rope_in) + float(rope_out)),
        "distance": r_dist,
        "stretch_penalty": STRETCH_PENALTY if max_stretch_ratio >= STRETCH_PENALTY_RATIO else 0.0,
    }
    return {
        "rope_in": rope_in,
        "rope_out": rope_out,
        "success": rope_out,
        "d_ceil_m": d_ceil,
        "d_floor_m": d_floor,
        "avg_distance_cm": 100.0 * (d_floor if rope_out else -d_floor),
        "max_stretch_ratio": float(max_stretch_ratio),
        "reward_terms": terms,
        "reward": float(sum(terms.values())),
    }


def ring_metrics(positions_m: np.ndarray, ring: Ring, max_stretch_ratio: float) -> dict:
    """``insertion_metrics`` of one rope (n, 3) against a ``sim.ring.Ring``."""
    return insertion_metrics(
        positions_m, np.asarray(ring.centre_m), ring.angle_rad, ring.inner_radius_m, ring.depth_m, max_stretch_ratio
    )
