"""Static equilibrium of ropes held by the clamp: what ``dlo sim hang`` and the flexibility data use.

The rope starts straight along the clamp's tangent and is simulated with the dynamic solver until
every particle is still; the static shape this reaches is the discrete rod's equilibrium, so it
does not depend on the substep count (tests check that). Extra drag only speeds the settling.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sim.materials import RopeMaterial, check_range
from sim.rope_sim import BatchedRopeSim, Timing, straight_rope

SETTLE_DAMPING_PER_S = 8.0
"""Velocity drag while settling [1/s]; statics do not depend on it."""


@dataclasses.dataclass(frozen=True)
class HangSpec:
    """A rope held by the clamp at one particle, tangent along +x tilted ``clamp_angle_rad`` down."""

    material: RopeMaterial
    num_particles: int = 40
    grasp_index: int = 10
    clamp_angle_rad: float = 0.0
    segment_length_m: float = 0.012
    clamp_height_m: float = 1.0
    """Clamp height above the table [m]; high enough that the rope does not touch it."""


def settle_hanging(specs: list[HangSpec], *, timing: Timing = Timing(), max_time_s: float = 60.0,
                   speed_tol_m_per_s: float = 1e-5, device: str | None = None,
                   progress=None) -> np.ndarray:
    """Settle every spec (one environment each, batched) and return positions (E, n, 3) [m].

    Raises RuntimeError if a rope is still moving after ``max_time_s`` of simulated time.
    """
    if not specs:
        raise ValueError("settle_hanging needs at least one HangSpec")
    n = specs[0].num_particles
    if any(s.num_particles != n for s in specs):
        raise ValueError("all HangSpecs of one batch must have the same num_particles")
    sim = BatchedRopeSim(len(specs), n, device=device, timing=timing)
    start = np.zeros((len(specs), n, 3))
    poses = np.zeros((len(specs), 4))
    for e, s in enumerate(specs):
        check_range("clamp_angle_rad", s.clamp_angle_rad, -np.pi / 2, np.pi / 2, "rad")
        check_range("grasp_index", s.grasp_index, 0, n - 1, "")
        settle_material = dataclasses.replace(s.material, damping_per_s=SETTLE_DAMPING_PER_S)
        sim.set_material(settle_material, s.segment_length_m, env_ids=e)
        sim.set_grasp(s.grasp_index, True, env_ids=e)
        tangent = np.array([np.cos(s.clamp_angle_rad), 0.0, -np.sin(s.clamp_angle_rad)])
        clamp = np.array([0.0, 0.0, s.clamp_height_m])
        start[e] = straight_rope(clamp - s.grasp_index * s.segment_length_m * tangent, tangent, n,
                                 s.segment_length_m)
        poses[e] = (*clamp, s.clamp_angle_rad)
    sim.set_positions(start)
    chunk_frames = 30
    trajectory = np.repeat(poses[:, None, :], chunk_frames + 1, axis=1)
    elapsed = 0.0
    calm_chunks = 0
    previous = sim.positions()
    while elapsed < max_time_s:
        result = sim.simulate(trajectory)
        elapsed += chunk_frames * timing.frame_dt_s
        # judge rest by the drift over a whole chunk: a single step's velocity is float32 noise
        # of about 1e-7 m / dt, which grows as the step shrinks
        drift = np.abs(result.positions_m - previous).max()
        previous = result.positions_m
        speed = drift / (chunk_frames * timing.frame_dt_s)
        if progress is not None:
            progress(elapsed, speed)
        calm_chunks = calm_chunks + 1 if speed < speed_tol_m_per_s else 0
        if calm_chunks >= 2:
            return result.positions_m
    raise RuntimeError(f"rope still moving at {speed:.2e} m/s after {max_time_s} s of simulated time; "
                       "raise max_time_s or loosen speed_tol_m_per_s")


def clamp_plane_points(positions_m: np.ndarray, spec: HangSpec) -> np.ndarray:
    """[x, z] of particles grasp_index..n-1 in the clamp's vertical plane, origin at the clamp."""
    p = np.asarray(positions_m)[spec.grasp_index:]
    rel = p - p[0]
    return np.stack([rel[:, 0], rel[:, 2]], axis=-1)
