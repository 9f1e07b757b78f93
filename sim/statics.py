"""Static equilibrium of ropes held by the clamp: what ``dlo sim hang`` and the flexibility data use.

The rope starts straight along the clamp's tangent and is simulated with the dynamic solver until
every particle is still; the static shape this reaches is the discrete rod's equilibrium, so it
does not depend on the substep count (tests check that). Extra drag only speeds the settling.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sim.materials import PARTICLE_COUNT_RANGE, SEGMENT_LENGTH_M, SEGMENT_LENGTH_RANGE_M, RopeMaterial, check_range
from sim.rope_sim import GRAVITY_M_PER_S2, BatchedRopeSim, Timing, straight_rope

SETTLE_DAMPING_PER_S = 8.0
"""Velocity drag while settling [1/s]; statics do not depend on it."""
MAX_STATIC_STRAIN = 0.1
"""Largest stretch of the clamp's segment under the hanging rope's weight (compliance x weight /
segment length) that ``settle_hanging`` accepts: a rope, not a spring (the rubber preset: 0.1 %).
At strains of about 3 and more the solver did not settle."""
TABLE_CLEARANCE_M = 0.1
"""Gap kept between the table and the lowest the rope can reach [m]."""


class NotSettled(RuntimeError):
    """A rope still moved when ``settle_hanging`` ran out of simulated time."""

    def __init__(self, speed_m_per_s: float, max_time_s: float):
        self.speed_m_per_s, self.max_time_s = float(speed_m_per_s), float(max_time_s)
        super().__init__(
            f"rope still moving at {speed_m_per_s:.2e} m/s after {max_time_s} s of simulated time; "
            "raise max_time_s or loosen speed_tol_m_per_s"
        )


@dataclasses.dataclass(frozen=True)
class HangSpec:
    """A rope held by the clamp at one particle, tangent along +x tilted ``clamp_angle_rad`` down."""

    material: RopeMaterial
    num_particles: int = 40
    grasp_index: int = 10
    clamp_angle_rad: float = 0.0
    segment_length_m: float = SEGMENT_LENGTH_M
    clamp_height_m: float = 1.0
    """Clamp height above the table [m]; ``settle_hanging`` raises it for a rope long enough to reach
    the table (a rope lying on the table slides on for minutes and is not hanging)."""

    def reach_m(self) -> float:
        """Rest length of the longer side of the rope from the clamp [m]."""
        return max(self.grasp_index, self.num_particles - 1 - self.grasp_index) * self.segment_length_m

    def validated(self) -> HangSpec:
        """Return self after checking every field (before any simulation starts); raise ValueError
        naming the bad one. A rope that would stretch more than MAX_STATIC_STRAIN under its own
        weight is refused, naming stretch_compliance_m_per_n."""
        check_range("num_particles", self.num_particles, *PARTICLE_COUNT_RANGE, "")
        check_range("grasp_index", self.grasp_index, 0, self.num_particles - 1, "")
        check_range("clamp_angle_rad", self.clamp_angle_rad, -np.pi / 2, np.pi / 2, "rad")
        check_range("segment_length_m", self.segment_length_m, *SEGMENT_LENGTH_RANGE_M, "m")
        m = self.material.validated()
        weight_n = m.linear_density_kg_per_m * -GRAVITY_M_PER_S2[2] * self.reach_m()
        strain = m.stretch_compliance_m_per_n * weight_n / self.segment_length_m
        if strain > MAX_STATIC_STRAIN:
            limit = MAX_STATIC_STRAIN * self.segment_length_m / weight_n
            raise ValueError(
                f"stretch_compliance_m_per_n = {m.stretch_compliance_m_per_n:g} m/N would stretch this rope by "
                f"{100 * strain:.3g} % under its own weight; at most {100 * MAX_STATIC_STRAIN:g} % is a rope: give "
                f"at most {limit:.3g} m/N (or a lower linear density)"
            )
        return self


def settle_hanging(
    specs: list[HangSpec],
    *,
    timing: Timing = Timing(),
    max_time_s: float = 60.0,
    speed_tol_m_per_s: float = 1e-5,
    device: str | None = None,
    progress=None,
) -> np.ndarray:
    """Settle every spec (one environment each, batched) and return positions (E, n, 3) [m].

    Raises ValueError naming a bad field of a spec (``HangSpec.validated``) before simulating, and
    NotSettled if a rope is still moving after ``max_time_s`` of simulated time.
    """
    if not specs:
        raise ValueError("settle_hanging needs at least one HangSpec")
    n = specs[0].num_particles
    if any(s.num_particles != n for s in specs):
        raise ValueError("all HangSpecs of one batch must have the same num_particles")
    for s in specs:
        s.validated()
    sim = BatchedRopeSim(len(specs), n, device=device, timing=timing)
    start = np.zeros((len(specs), n, 3))
    poses = np.zeros((len(specs), 4))
    for e, s in enumerate(specs):
        settle_material = dataclasses.replace(s.material, damping_per_s=SETTLE_DAMPING_PER_S)
        sim.set_material(settle_material, s.segment_length_m, env_ids=e)
        sim.set_grasp(s.grasp_index, True, env_ids=e)
        tangent = np.array([np.cos(s.clamp_angle_rad), 0.0, -np.sin(s.clamp_angle_rad)])
        height = max(s.clamp_height_m, (1 + MAX_STATIC_STRAIN) * s.reach_m() + TABLE_CLEARANCE_M)
        clamp = np.array([0.0, 0.0, height])
        start[e] = straight_rope(clamp - s.grasp_index * s.segment_length_m * tangent, tangent, n, s.segment_length_m)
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
    raise NotSettled(speed, max_time_s)


def clamp_plane_points(positions_m: np.ndarray, spec: HangSpec) -> np.ndarray:
    """[x, z] of particles grasp_index..n-1 in the clamp's vertical plane, origin at the clamp."""
    p = np.asarray(positions_m)[spec.grasp_index :]
    rel = p - p[0]
    return np.stack([rel[:, 0], rel[:, 2]], axis=-1)
