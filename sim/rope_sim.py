"""The batched rope simulator: E environments, each a rope of n particles with its own ring.

Static parameters (material, ring, grasp) live in a ``RopeModel`` of per-environment arrays,
the time-varying state is ``positions`` / ``velocities``, and the control input is a gripper pose
trajectory sampled at frame boundaries: ``(x, y, z, pitch)`` per environment and frame, linearly
interpolated within a frame. One kernel launch advances a block of environments through a whole
trajectory; on CPU the environments are split over worker threads (a Warp CPU launch runs on one
core and releases the GIL); on CUDA the per-frame launches are captured once as a graph and
replayed.

Imports nothing from models/ or workbench/.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os

import numpy as np
import warp as wp

from sim import xpbd_kernels as K
from sim.materials import PARTICLE_COUNT_RANGE, SEGMENT_LENGTH_M, SEGMENT_LENGTH_RANGE_M, RopeMaterial, check_range
from sim.ring import Ring

GRAVITY_M_PER_S2 = (0.0, 0.0, -9.81)
TABLE_Z_M = 0.0
LANE_CHOICES = (1, 2, 4, 8, 16, 32)
"""CUDA threads that may share one rope: powers of two within one 32-thread warp."""
RESIDENT_THREADS_PER_SM = 256
"""Threads of the XPBD kernel one multiprocessor holds at once: ptxas gives it 255 registers per
thread (sm_90), so 8 warps of the 65,536 registers fit."""


FLOAT_FIELDS = (
    "rest_length",
    "inv_mass",
    "bend_compliance",
    "stretch_compliance",
    "radius",
    "damping",
    "friction",
    "wall_step",
    "ring_inner",
    "ring_outer",
    "ring_depth",
)
INT_FIELDS = ("ring_enabled", "grasp_index", "clamped")
VEC3_FIELDS = ("ring_centre", "ring_axis")
"""The per-environment arrays of ``xpbd_kernels.RopeModel``."""


@dataclasses.dataclass(frozen=True)
class Timing:
    """The one place that declares time: frames are what callers see, substeps what the solver takes."""

    frame_dt_s: float = 1.0 / 60.0
    """Control and display interval [s]."""
    substeps: int = 2
    """Solver steps per frame (1/120 s steps by default); a step whose stretch residual is too
    large is halved automatically, and the static shape depends on neither."""

    @property
    def substep_dt_s(self) -> float:
        return self.frame_dt_s / self.substeps


class SimulationDiverged(RuntimeError):
    """Raised when an environment's particles leave the finite, bounded world."""

    def __init__(self, env_ids: np.ndarray):
        self.env_ids = np.asarray(env_ids)
        super().__init__(
            f"simulation diverged in {len(self.env_ids)} environment(s) {self.env_ids[:8].tolist()}: "
            "positions became non-finite or left a 100 m box; reset those environments "
            "(parameters are probably too extreme for the step size: raise Timing.substeps)"
        )


@dataclasses.dataclass
class RolloutResult:
    """What a rollout returns; every array is a numpy copy."""

    positions_m: np.ndarray  # (E, n, 3) final positions
    record_m: np.ndarray | None  # (E, K, n, 3) positions after every record_every-th frame
    max_stretch_ratio: np.ndarray  # (E,) largest |segment| / l seen during the rollout
    diverged: np.ndarray  # (E,) bool


def straight_rope(start_m, direction, num_particles: int, segment_length_m: float) -> np.ndarray:
    """Particles on a straight line from ``start_m`` along ``direction``, shape (n, 3)."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    return np.asarray(start_m, dtype=float) + np.arange(num_particles)[:, None] * segment_length_m * d


def spread_block_dim(threads: int, multiprocessors: int) -> int:
    """CUDA block size that spreads a launch's threads over every multiprocessor: the power of two
    at least threads / multiprocessors, within 1..256 (Warp's default). Why: a small batch in one
    block of 256 shares one multiprocessor; spread out, a 4 s insertion rollout batch took 21-31 %
    less time on an H100 (16 ropes 0.64 -> 0.51 s, 64 ropes 1.31 -> 0.91 s, 1,024 ropes 3.59 ->
    2.85 s; README, GPU); at 8,192 it is 64 (32, 64 and 256 measured alike there) and from
    16,897 threads on 132 multiprocessors 256, as before."""
    per = -(-int(threads) // max(1, int(multiprocessors)))
    return int(min(256, 1 << max(0, per - 1).bit_length()))


def auto_lanes(ropes: int, multiprocessors: int) -> int:
    """CUDA threads per rope for a batch of ``ropes``: the most (a power of two up to 32) with which
    the batch still fits the threads the GPU holds at once (``RESIDENT_THREADS_PER_SM`` per
    multiprocessor). Why: a rope's serial chain (the block Cholesky) is its latency, so idle
    thread slots are better spent on a rope's parallel stages; once the slots are full, more lanes
    only queue ropes. Measured on an H200 (README, GPU): a 4 s insertion rollout of 1 / 64 / 1,024
    ropes 0.31 / 0.97 / 3.05 s with one lane, 0.11 / 0.34 / 1.05 s with 32; 8,192 standard ropes
    17,505 -> 25,002 rollouts/s with 4; 32,768 keep 1 (43,298; 2 lanes gave 21,923)."""
    capacity = max(1, int(multiprocessors)) * RESIDENT_THREADS_PER_SM
    lanes = 1
    while lanes < LANE_CHOICES[-1] and int(ropes) * lanes * 2 <= capacity:
        lanes *= 2
    return lanes


def _alloc(shape, dtype, device, env_minor: bool = True):
    """Zeroed array whose environment axis (first) is fastest in memory on CUDA (coalesced when
    each thread is one rope), unless ``env_minor`` is False (a rope's lanes then read its
    particles side by side)."""
    if env_minor and wp.get_device(device).is_cuda and len(shape) > 1:
        raw = wp.zeros(tuple(shape[1:]) + (shape[0],), dtype=dtype, device=device)
        return raw.transpose((len(shape) - 1,) + tuple(range(len(shape) - 1)))
    return wp.zeros(shape, dtype=dtype, device=device)


_PARTICLE_SCRATCH = (
    "x_start",
    "v_start",
    "normal_1",
    "normal_2",
    "contact_depth",
    "correction",
    "warm_force",
    "x_kept",
)
_SLOT_SCRATCH = ("jac",)
"""Fields of ``xpbd_kernels.StepScratch`` with a row per particle, and per block and particle slot;
the others have one per segment (constraint block)."""


def alloc_scratch(num_envs: int, num_particles: int, device, env_minor: bool = True) -> K.StepScratch:
    """Zeroed working arrays of the kernel's substep for E environments of n particles (shapes and
    units in ``xpbd_kernels.StepScratch``; ``env_minor`` as in ``_alloc``)."""
    scratch = K.StepScratch()
    segments = num_particles - 1
    for name, var in K.StepScratch.vars.items():
        rows = num_particles if name in _PARTICLE_SCRATCH else 3 * segments if name in _SLOT_SCRATCH else segments
        setattr(scratch, name, _alloc((num_envs, rows), var.type.dtype, device, env_minor))
    return scratch


def _read(array) -> np.ndarray:
    """Host copy of a Warp array, also of the strided (env-minor) views used on CUDA."""
    if array.is_contiguous:
        return array.numpy().copy()
    dense = wp.empty(array.shape, dtype=array.dtype, device=array.device)
    wp.copy(dense, array)
    return dense.numpy()


def _write(array, values: np.ndarray) -> None:
    """Upload host values into a Warp array, also into a strided view."""
    if array.is_contiguous:
        array.assign(values)
    else:
        wp.copy(array, wp.array(np.ascontiguousarray(values), dtype=array.dtype, device=array.device))


class BatchedRopeSim:
    """E ropes advanced together by the direct-solve XPBD kernel of ``sim.xpbd_kernels``."""

    def __init__(
        self,
        num_envs: int,
        num_particles: int = 40,
        *,
        device: str | None = None,
        timing: Timing = Timing(),
        threads: int | None = None,
        lanes: int | None = None,
    ):
        """``lanes``: CUDA threads that share one rope (a power of two up to 32; None: ``auto_lanes``
        on CUDA, 1 on the CPU): its particles and constraint blocks are split among them, the block
        Cholesky and the Gauss-Seidel sweeps run on one of them. The results are the same with any
        number of lanes (bit for bit, measured); more lanes cut a small batch's latency, one lane
        per rope keeps the most ropes in flight. The CPU runs one lane per rope."""
        if num_envs < 1:
            raise ValueError(f"num_envs = {num_envs} must be at least 1")
        check_range("num_particles", num_particles, *PARTICLE_COUNT_RANGE, "")
        if timing.substeps < 1 or not 1e-4 <= timing.frame_dt_s <= 0.1:
            raise ValueError(f"timing {timing} is invalid: substeps >= 1 and frame_dt_s in [1e-4, 0.1] s")
        wp.init()
        self.device = wp.get_device(device or "cpu")
        if lanes is None:
            lanes = auto_lanes(num_envs, self.device.sm_count) if self.device.is_cuda else 1
        if lanes not in LANE_CHOICES:
            raise ValueError(f"lanes = {lanes}: choose one of {LANE_CHOICES} (threads per rope, a power of two)")
        if lanes > 1 and not self.device.is_cuda:
            raise ValueError(
                f"lanes = {lanes} needs a CUDA device ({self.device} runs one lane per rope): pass lanes=1 "
                "or device='cuda:0'"
            )
        self.lanes = int(lanes)
        self.num_envs = int(num_envs)
        self.num_particles = int(num_particles)
        self.timing = timing
        E, n = self.num_envs, self.num_particles
        dev = self.device
        self.model = K.RopeModel()
        for names, dtype in ((FLOAT_FIELDS, float), (INT_FIELDS, int), (VEC3_FIELDS, wp.vec3)):
            for name in names:
                setattr(self.model, name, wp.zeros(E, dtype=dtype, device=dev))
        self.model.gravity = wp.vec3(*GRAVITY_M_PER_S2)
        self.model.table_z = TABLE_Z_M
        self._host = {  # host mirrors of the model's arrays, uploaded on change
            name: getattr(self.model, name).numpy().copy() for name in FLOAT_FIELDS + INT_FIELDS + VEC3_FIELDS
        }
        self._scratch = alloc_scratch(E, n, dev, self._env_minor)
        self.x = _alloc((E, n), wp.vec3, dev, self._env_minor)
        self.v = _alloc((E, n), wp.vec3, dev, self._env_minor)
        self.max_stretch = wp.zeros(E, dtype=float, device=dev)
        self.diverged = wp.zeros(E, dtype=int, device=dev)
        self.splits = wp.zeros(E, dtype=int, device=dev)  # health statistics, cumulative
        self.solves = wp.zeros(E, dtype=int, device=dev)
        self._empty_record = wp.zeros((E, 0, n), dtype=wp.vec3, device=dev)
        self._rollout_buffers: dict = {}
        self._threads = max(1, min(threads or os.cpu_count() or 1, E)) if not dev.is_cuda else 1
        self._pool = concurrent.futures.ThreadPoolExecutor(self._threads) if self._threads > 1 else None
        self.block_dim: int | None = None
        """CUDA threads per block of the launch, None for ``spread_block_dim`` (a benchmark knob,
        `dlo bench sim --block-dim`)."""
        self.max_registers: int | None = None
        """Registers per CUDA thread at most (``xpbd_kernels.simulate_frames_capped``), None for the
        compiler's choice (a benchmark knob, `dlo bench sim --max-registers`)."""
        self.resident_envs: int | None = None
        """Ropes in flight in a launch (each ``lanes`` threads), None for every environment; fewer
        ropes each advance several environments one after another, with the same results (a
        benchmark knob, `dlo bench sim --resident`). Measured on an H100, it only loses: 4,679-11,510
        standard rollouts/s at 8,192 environments against 14,599 with every rope in flight (README,
        GPU)."""
        self._ring_wall = np.full(E, np.inf)
        self.set_material(RopeMaterial(1e-4, 1e-2))
        self.set_ring(None)

    @property
    def _env_minor(self) -> bool:
        """Arrays with the environment axis fastest (``_alloc``): one thread per rope reads them
        coalesced; a rope's lanes read its particles side by side instead."""
        return self.lanes == 1

    @property
    def threads(self) -> int:
        """CPU worker threads that launch blocks of environments (1 on CUDA)."""
        return self._threads

    def set_threads(self, threads: int | None) -> None:
        """Change the number of CPU worker threads (None: all cores); no effect on CUDA."""
        if self.device.is_cuda:
            return
        if self._pool is not None:
            self._pool.shutdown()
        self._threads = max(1, min(threads or os.cpu_count() or 1, self.num_envs))
        self._pool = concurrent.futures.ThreadPoolExecutor(self._threads) if self._threads > 1 else None

    def parameters(self) -> dict[str, np.ndarray]:
        """Copies of the per-environment parameters the kernel reads (inv_mass, bend_compliance,
        ring_axis, grasp_index, ...), for inspection and tests."""
        return {name: value.copy() for name, value in self._host.items()}

    # ---- parameters -------------------------------------------------------------------------
    def _env_ids(self, env_ids) -> np.ndarray:
        ids = np.arange(self.num_envs) if env_ids is None else np.atleast_1d(np.asarray(env_ids, dtype=int))
        if ids.size and (ids.min() < 0 or ids.max() >= self.num_envs):
            raise ValueError(f"env ids must be in [0, {self.num_envs - 1}], got {ids.tolist()[:8]}")
        return ids

    def set_material(
        self, material: RopeMaterial, segment_length_m: float = SEGMENT_LENGTH_M, env_ids=None, upload: bool = True
    ):
        """Set rope parameters for the given environments (all by default).

        ``upload=False`` defers the copy to the device until ``upload()`` (many envs at once)."""
        material.validated()
        check_range("segment_length_m", segment_length_m, *SEGMENT_LENGTH_RANGE_M, "m")
        ids = self._env_ids(env_ids)
        h = self._host
        length_m = float(segment_length_m)
        h["rest_length"][ids] = length_m
        h["inv_mass"][ids] = 1.0 / (material.linear_density_kg_per_m * length_m)
        h["bend_compliance"][ids] = length_m / material.bend_stiffness_nm2
        h["stretch_compliance"][ids] = material.stretch_compliance_m_per_n
        h["radius"][ids] = material.radius_m
        h["damping"][ids] = material.damping_per_s
        h["friction"][ids] = material.friction
        if upload:
            self.upload()

    def set_ring(self, ring: Ring | None, env_ids=None, upload: bool = True):
        """Place a ring in the given environments, or remove it (None)."""
        ids = self._env_ids(env_ids)
        h = self._host
        if ring is None:
            h["ring_enabled"][ids] = 0
            self._ring_wall[ids] = np.inf
        else:
            ring.validated(rope_radius_m=float(h["radius"][ids].max()))
            h["ring_enabled"][ids] = 1
            h["ring_centre"][ids] = ring.centre_m
            h["ring_axis"][ids] = ring.axis
            h["ring_inner"][ids] = ring.inner_radius_m
            h["ring_outer"][ids] = ring.outer_radius_m
            h["ring_depth"][ids] = ring.depth_m
            self._ring_wall[ids] = ring.wall_thickness_m
        if upload:
            self.upload()

    def set_grasp(self, grasp_index: int, clamped: bool = True, env_ids=None):
        """Make the gripper hold particle ``grasp_index`` (or release the rope)."""
        check_range("grasp_index", grasp_index, 0, self.num_particles - 1, "")
        ids = self._env_ids(env_ids)
        self._host["grasp_index"][ids] = int(grasp_index)
        self._host["clamped"][ids] = int(bool(clamped))
        self.upload()
        self._reset_warm_start()

    def _reset_warm_start(self):
        """Forget the warm-start multipliers (their rows change meaning with the grasp); they are the
        only scratch a substep carries to the next."""
        self._scratch.mu.zero_()

    def upload(self):
        """Copy the host-side parameters to the device."""
        h = self._host
        h["wall_step"][:] = np.minimum(1.0, 0.9 * self._ring_wall)  # travel bound per substep [m]
        for name, value in h.items():
            getattr(self.model, name).assign(value)

    # ---- state ------------------------------------------------------------------------------
    def set_positions(self, positions_m: np.ndarray, env_ids=None):
        """Set particle positions (E, n, 3) or (n, 3) for all given envs; zero their velocities."""
        ids = self._env_ids(env_ids)
        p = np.asarray(positions_m, dtype=np.float32)
        if p.shape[-2:] != (self.num_particles, 3) or not np.all(np.isfinite(p)):
            raise ValueError(f"positions must be finite with shape (..., {self.num_particles}, 3), got {p.shape}")
        x = _read(self.x)
        v = _read(self.v)
        x[ids] = p
        v[ids] = 0.0
        _write(self.x, x)
        _write(self.v, v)
        div = self.diverged.numpy()
        div[ids] = 0
        self.diverged.assign(div)
        self._reset_warm_start()

    def positions(self) -> np.ndarray:
        return _read(self.x)

    def velocities(self) -> np.ndarray:
        return _read(self.v)

    def set_velocities(self, velocities_m_per_s: np.ndarray) -> None:
        """Set particle velocities (E, n, 3) [m/s]."""
        v = np.asarray(velocities_m_per_s, dtype=np.float32)
        if v.shape != (self.num_envs, self.num_particles, 3) or not np.all(np.isfinite(v)):
            raise ValueError(f"velocities must be finite with shape ({self.num_envs}, {self.num_particles}, 3)")
        _write(self.v, v)

    # ---- time -------------------------------------------------------------------------------
    def simulate(
        self, gripper_poses: np.ndarray, *, record_every: int = 0, on_divergence: str = "raise"
    ) -> RolloutResult:
        """Advance every environment through a gripper trajectory.

        gripper_poses: (E, F + 1, 4) or (F + 1, 4) poses (x, y, z, pitch_rad) at frame boundaries.
        record_every: keep the positions after every k-th frame (0 keeps only the final state).
        on_divergence: "raise" raises SimulationDiverged, "report" returns the mask.
        """
        poses = np.asarray(gripper_poses, dtype=np.float32)
        if poses.ndim == 2:
            poses = np.broadcast_to(poses, (self.num_envs,) + poses.shape)
        if poses.ndim != 3 or poses.shape[0] != self.num_envs or poses.shape[2] != 4 or poses.shape[1] < 2:
            raise ValueError(f"gripper_poses must have shape ({self.num_envs}, F + 1, 4), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("gripper_poses contains NaN or infinite values")
        frames = poses.shape[1] - 1
        record_slots = frames // record_every if record_every > 0 else 0
        self.max_stretch.zero_()
        key = (frames, record_every)
        if key not in self._rollout_buffers:
            gripper = _alloc((self.num_envs, frames + 1), wp.vec4, self.device, self._env_minor)
            record = (
                _alloc((self.num_envs, record_slots, self.num_particles), wp.vec3, self.device, self._env_minor)
                if record_slots
                else self._empty_record
            )
            # control, record and (on CUDA) the captured graph, for one trajectory length at a time
            self._rollout_buffers = {key: [gripper, record, None]}
        entry = self._rollout_buffers[key]
        gripper, record = entry[0], entry[1]
        _write(gripper, poses)
        if self.device.is_cuda:
            if entry[2] is None:
                with wp.ScopedCapture(device=self.device) as capture:
                    for f in range(frames):
                        self._launch(gripper, record, record_every, f, 1, 0, self.num_envs)
                entry[2] = capture.graph
            wp.capture_launch(entry[2])
        else:
            self._launch_threads(gripper, record, record_every, frames)
        result = RolloutResult(
            positions_m=_read(self.x),
            record_m=_read(record) if record_slots else None,
            max_stretch_ratio=self.max_stretch.numpy().copy(),
            diverged=self.diverged.numpy().astype(bool),
        )
        if on_divergence == "raise" and result.diverged.any():
            raise SimulationDiverged(np.flatnonzero(result.diverged))
        return result

    def _launch_threads(self, gripper, record, record_every, frames):
        E = self.num_envs
        bounds = np.linspace(0, E, self._threads + 1).astype(int)
        jobs = [(int(a), int(b - a)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
        if self._pool is None or len(jobs) == 1:
            for offset, count in jobs:
                self._launch(gripper, record, record_every, 0, frames, offset, count)
        else:
            futures = [self._pool.submit(self._launch, gripper, record, record_every, 0, frames, o, c) for o, c in jobs]
            for fut in futures:
                fut.result()

    def launch_ropes(self, env_count: int) -> int:
        """Ropes in flight in a launch over ``env_count`` environments (``resident_envs`` caps them)."""
        if self.resident_envs is None:
            return env_count
        return max(1, min(env_count, int(self.resident_envs)))

    def launch_threads(self, env_count: int) -> int:
        """Threads of a launch over ``env_count`` environments: ``lanes`` per rope in flight."""
        return self.launch_ropes(env_count) * self.lanes

    def launch_block_dim(self, threads: int) -> int | None:
        """CUDA block size of a launch of ``threads`` (None on the CPU, where Warp has no blocks): a
        multiple of ``lanes``, so that a rope's lanes share a block and a warp."""
        if not self.device.is_cuda:
            return None
        if self.block_dim is not None:
            if self.block_dim % self.lanes:
                raise ValueError(f"block_dim = {self.block_dim} must be a multiple of lanes = {self.lanes}")
            return self.block_dim
        return max(self.lanes, spread_block_dim(threads, self.device.sm_count))

    def _launch(self, gripper, record, record_every, frame_begin, frame_count, env_offset, env_count):
        ropes = self.launch_ropes(env_count)
        threads = ropes * self.lanes
        kernel = K.simulate_frames if self.max_registers is None else K.simulate_frames_capped(self.max_registers)
        wp.launch(
            kernel,
            dim=threads,
            inputs=[
                self.model,
                self._scratch,
                gripper,
                frame_begin,
                frame_count,
                self.timing.substeps,
                self.timing.substep_dt_s,
                self.num_particles,
                self.lanes,
                env_offset,
                ropes,  # each rope's threads advance env_count / ropes environments, one after another
                env_offset + env_count,
                self.x,
                self.v,
                record,
                record_every,
                self.max_stretch,
                self.diverged,
                self.splits,
                self.solves,
            ],
            device=self.device,
            block_dim=self.launch_block_dim(threads),
        )
