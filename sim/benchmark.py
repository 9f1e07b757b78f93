"""``dlo bench sim``: rollouts per second of the standard 3 s insertion primitive.

The rollout is ``sim.trajectory.standard_insertion``: a 40-particle rope lying on the table is
grasped at particle 10, lifted, carried above a vertical ring and lowered through it, with the
seven material presets spread over the environments. Compilation is excluded (one warm-up
rollout); the figure is the best of ``repeats`` timed rollouts.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import warp as wp

from sim.materials import PRESETS
from sim.ring import Ring
from sim.rope_sim import BatchedRopeSim, Timing, straight_rope
from sim.trajectory import standard_insertion

ROPE_START_M = (-0.40, 0.0, 0.0031)


@dataclasses.dataclass
class BenchResult:
    device: str
    envs: int
    threads: int
    rollouts_per_s: float
    sim_seconds_per_s: float
    seconds_per_rollout_batch: float
    max_stretch_ratio: float
    diverged: int
    solves_per_substep: float
    """Exact solves per nominal substep, averaged over envs (active-set passes and splits included)."""
    splits_per_substep: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def make_standard_batch(envs: int, device: str | None = None, threads: int | None = None,
                        timing: Timing = Timing()) -> tuple[BatchedRopeSim, np.ndarray]:
    """A simulator holding the standard scene in every environment, and its gripper trajectory."""
    sim = BatchedRopeSim(envs, 40, device=device, threads=threads, timing=timing)
    names = list(PRESETS)
    for e in range(envs):
        sim.set_material(PRESETS[names[e % len(names)]], env_ids=e)
    sim.set_ring(Ring(centre_m=(0.15, 0.0, 0.15), angle_rad=np.pi / 2, inner_radius_m=0.015))
    sim.set_grasp(10, True)
    return sim, standard_insertion(ring_centre_m=(0.15, 0.0, 0.15), rope_start_x_m=ROPE_START_M[0])


def bench_rollouts(envs: int, device: str | None = None, threads: int | None = None,
                   repeats: int = 3) -> BenchResult:
    sim, trajectory = make_standard_batch(envs, device=device, threads=threads)
    start = straight_rope(ROPE_START_M, (1.0, 0.0, 0.0), 40, 0.012)
    sim.set_positions(start)
    sim.simulate(trajectory, on_divergence="report")  # compile and warm up
    best = np.inf
    for _ in range(repeats):
        sim.set_positions(start)
        sim.solves.zero_()
        sim.splits.zero_()
        wp.synchronize_device(sim.device)
        t0 = time.perf_counter()
        result = sim.simulate(trajectory, on_divergence="report")
        wp.synchronize_device(sim.device)
        best = min(best, time.perf_counter() - t0)
    sim_seconds = (len(trajectory) - 1) * sim.timing.frame_dt_s
    substeps = (len(trajectory) - 1) * sim.timing.substeps * envs
    return BenchResult(
        device=str(sim.device), envs=envs, threads=sim.threads, rollouts_per_s=envs / best,
        sim_seconds_per_s=envs * sim_seconds / best, seconds_per_rollout_batch=best,
        max_stretch_ratio=float(result.max_stretch_ratio.max()), diverged=int(result.diverged.sum()),
        solves_per_substep=float(sim.solves.numpy().sum() / substeps),
        splits_per_substep=float(sim.splits.numpy().sum() / substeps),
    )
