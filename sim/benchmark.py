"""``dlo bench sim``: rollouts per second of the standard 3 s primitive or of the real task.

Workload ``standard``: ``sim.trajectory.standard_insertion``, a 40-particle rope lying on the table
is grasped at particle 10, lifted, carried above a vertical ring and lowered through it, with the
seven material presets spread over the environments.

Workload ``insertion``: the learning task itself, ``sim.env.DLOInsertionEnv`` scenes (seeded
random rings and materials) with seeded uniform random actions through ``sim.primitive``: 4 s
rollouts that push ropes into and against the rings, the contact-rich case.

Compilation is excluded (one warm-up rollout); the figure is the best of ``repeats`` timed
rollouts. ``solves_per_substep`` and ``splits_per_substep`` count the solver's work per nominal
substep and do not depend on machine load; wall-clock figures do.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import warp as wp

from sim.materials import PRESETS, SEGMENT_LENGTH_M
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
    """Exact solves per nominal substep, averaged over envs (active-set passes, Newton iterations
    and splits included)."""
    splits_per_substep: float
    workload: str = "standard"
    us_per_solve: float = 0.0
    """Wall time per exact solve and thread [us]: seconds * threads / solves (load-sensitive)."""
    block_dim: int | None = None
    """CUDA threads per block the launch used (None on the CPU)."""
    resident_envs: int | None = None
    """Ropes in flight per launch when fewer than the environments (None: every environment)."""
    lanes: int = 1
    """CUDA threads per rope."""
    max_registers: int | None = None
    """Registers per CUDA thread at most (None: the compiler's choice)."""
    reference_deviation_m: float | None = None
    """With several lanes or a register cap: the largest distance of a final particle from the
    same rollout run with one lane per rope and the default kernel on the same device [m] (None
    when this is that configuration)."""
    reference_identical_envs: int | None = None
    """With several lanes or a register cap: environments whose final positions are bit for bit
    those of the reference."""
    diverged_env_ids: list[int] = dataclasses.field(default_factory=list)
    """The first 16 diverged environments: with the workload's seed they reproduce on any device."""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def make_standard_batch(
    envs: int,
    device: str | None = None,
    threads: int | None = None,
    timing: Timing = Timing(),
    lanes: int | None = None,
) -> tuple[BatchedRopeSim, np.ndarray]:
    """A simulator holding the standard scene in every environment, and its gripper trajectory."""
    sim = BatchedRopeSim(envs, 40, device=device, threads=threads, timing=timing, lanes=lanes)
    names = list(PRESETS)
    for e in range(envs):
        sim.set_material(PRESETS[names[e % len(names)]], env_ids=e)
    sim.set_ring(Ring(centre_m=(0.15, 0.0, 0.15), angle_rad=0.0, inner_radius_m=0.015))
    sim.set_grasp(10, True)
    return sim, standard_insertion(ring_centre_m=(0.15, 0.0, 0.15), rope_start_x_m=ROPE_START_M[0])


WORKLOADS = ("standard", "insertion")
INSERTION_SEED = 0


def make_insertion_batch(
    envs: int,
    device: str | None = None,
    threads: int | None = None,
    seed: int = INSERTION_SEED,
    lanes: int | None = None,
) -> tuple[BatchedRopeSim, np.ndarray, np.ndarray]:
    """The task's simulator with seeded random scenes and grasps, its start state and trajectories."""
    from sim.env import DLOInsertionEnv  # the task's scene sampling, imported only for this workload
    from sim.primitive import ACTION_DIM, primitive_trajectory

    env = DLOInsertionEnv(envs, device=device, lanes=lanes)
    env.reset_batch(seed=seed)
    sim = env.sim
    if threads is not None and not sim.device.is_cuda:
        sim.set_threads(threads)
    scenes = env.scenes
    actions = np.random.default_rng(seed).uniform(-1.0, 1.0, (envs, ACTION_DIM))
    grasp, poses, _ = primitive_trajectory(
        actions, env._start, scenes["ring_centre_m"], scenes["ring_angle_rad"], env.timing.frame_dt_s, env.primitive
    )
    for g in np.unique(grasp):
        sim.set_grasp(int(g), True, env_ids=np.flatnonzero(grasp == g))
    return sim, env._start.copy(), poses


def make_workload(workload: str, envs: int, device, threads, lanes: int | None):
    """The benchmark's simulator, start positions and gripper trajectories for ``workload``."""
    if workload == "standard":
        sim, trajectory = make_standard_batch(envs, device=device, threads=threads, lanes=lanes)
        return sim, straight_rope(ROPE_START_M, (1.0, 0.0, 0.0), 40, SEGMENT_LENGTH_M), trajectory
    if workload == "insertion":
        return make_insertion_batch(envs, device=device, threads=threads, lanes=lanes)
    raise ValueError(f"workload = {workload!r}: choose one of {WORKLOADS}")


def bench_rollouts(
    envs: int,
    device: str | None = None,
    threads: int | None = None,
    repeats: int = 3,
    workload: str = "standard",
    block_dim: int | None = None,
    resident_envs: int | None = None,
    lanes: int | None = None,
    max_registers: int | None = None,
) -> BenchResult:
    """``block_dim``: CUDA threads per block (None: ``spread_block_dim``; ignored on the CPU);
    ``resident_envs``: ropes in flight per launch, each advancing several environments in turn
    (None: every environment); ``lanes``: CUDA threads per rope (None: ``auto_lanes`` on CUDA);
    ``max_registers``: registers per CUDA thread at most (None: the compiler's choice)."""
    sim, start, trajectory = make_workload(workload, envs, device, threads, lanes)
    if block_dim is not None and sim.device.is_cuda:
        sim.block_dim = int(block_dim)
    if resident_envs is not None:
        sim.resident_envs = int(resident_envs)
    if max_registers is not None:
        sim.max_registers = int(max_registers)
    frames = trajectory.shape[-2] - 1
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
    deviation, identical = None, None
    if sim.lanes > 1 or sim.max_registers is not None:  # neither may change the rollouts
        reference, _, _ = make_workload(workload, envs, device, threads, 1)
        reference.set_positions(start)
        expected = reference.simulate(trajectory, on_divergence="report").positions_m
        gap = np.linalg.norm(result.positions_m - expected, axis=-1).max(axis=-1)
        deviation = float(np.nanmax(gap)) if np.isfinite(gap).any() else float("nan")
        identical = int(np.all(result.positions_m == expected, axis=(1, 2)).sum())
    sim_seconds = frames * sim.timing.frame_dt_s
    substeps = frames * sim.timing.substeps * envs
    solves = float(sim.solves.numpy().sum())
    return BenchResult(
        device=str(sim.device),
        envs=envs,
        threads=sim.threads,
        rollouts_per_s=envs / best,
        sim_seconds_per_s=envs * sim_seconds / best,
        seconds_per_rollout_batch=best,
        max_stretch_ratio=float(result.max_stretch_ratio.max()),
        diverged=int(result.diverged.sum()),
        solves_per_substep=float(sim.solves.numpy().sum() / substeps),
        splits_per_substep=float(sim.splits.numpy().sum() / substeps),
        workload=workload,
        us_per_solve=best * sim.threads / max(solves, 1.0) * 1e6,
        block_dim=sim.launch_block_dim(sim.launch_threads(envs)),
        resident_envs=sim.resident_envs,
        lanes=sim.lanes,
        max_registers=sim.max_registers,
        reference_deviation_m=deviation,
        reference_identical_envs=identical,
        diverged_env_ids=np.flatnonzero(result.diverged)[:16].tolist(),
    )
