"""The hand-written block Cholesky of ``sim.xpbd_kernels.solve_constraints`` against numpy's dense
solve of the same system, for a bent rope with contacts, clamped in the middle and unclamped; and
the contract of the kernel's scratch (``StepScratch``): only the warm start carries between substeps."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from sim import xpbd_kernels as K
from sim.benchmark import ROPE_START_M, make_standard_batch
from sim.materials import SEGMENT_LENGTH_M
from sim.rope_sim import alloc_scratch, straight_rope

N = 12
DT2 = (1.0 / 120.0) ** 2
W_INTERIOR = 1.0 / (0.01 * 0.012)
REST_LENGTH_M = 0.012


@wp.kernel
def _solve_once(
    x: wp.array2d(dtype=wp.vec3),
    scratch: K.StepScratch,
    n: int,
    g: int,
    clamped: int,
    stretch_alpha: float,
    bend_alpha: float,
    w_interior: float,
    rest_length: float,
    dt2: float,
):
    sub = K.Substep()  # what build_jacobian and solve_constraints read of it
    sub.e = wp.tid()
    sub.lane = 0  # one thread per rope
    sub.lanes = 1
    sub.n = n
    sub.g = g
    sub.clamped = clamped
    sub.stretch_alpha = stretch_alpha
    sub.bend_alpha = bend_alpha
    sub.w_interior = w_interior
    sub.pivot_floor = 1.0e-6 * w_interior
    sub.rest_length = rest_length
    sub.dt2 = dt2
    sub.clamp_tangent = wp.vec3(1.0, 0.0, 0.0)
    K.build_jacobian(x, scratch, sub)
    K.solve_constraints(scratch, sub)


def _run(g: int, clamped: int):
    rng = np.random.default_rng(3 + g + clamped)
    angles = np.cumsum(rng.normal(0.0, 0.4, N - 1))  # a bent rope in the x-z plane, with a little y
    steps = np.stack([np.cos(angles), 0.1 * rng.normal(size=N - 1), np.sin(angles)], axis=1)
    steps *= REST_LENGTH_M * rng.uniform(0.97, 1.03, (N - 1, 1)) / np.linalg.norm(steps, axis=1, keepdims=True)
    x = np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    n1 = np.zeros((N, 3))
    n2 = np.zeros((N, 3))
    n1[[2, 7]] = (0.0, 0.0, 1.0)  # two particles on a floor, one of them also against a wall
    n2[7] = (1.0, 0.0, 0.0)
    mu = rng.normal(0.0, 50.0, (N - 1, 3))
    nb = N - 1
    scratch = alloc_scratch(1, N, "cpu")
    for name, value in (("normal_1", n1), ("normal_2", n2), ("mu", mu)):
        getattr(scratch, name).assign(np.asarray(value, np.float32)[None])
    stretch_alpha, bend_alpha = 1e-6 / DT2, 0.012 / 1e-4 / DT2
    wp.launch(
        _solve_once,
        dim=1,
        device="cpu",
        inputs=[
            wp.array(np.asarray(x, np.float32)[None], dtype=wp.vec3),
            scratch,
            N,
            g,
            clamped,
            stretch_alpha,
            bend_alpha,
            W_INTERIOR,
            REST_LENGTH_M,
            DT2,
        ],
    )
    out = {name: getattr(scratch, name).numpy()[0].astype(np.float64) for name in K.StepScratch.vars}
    # the same system, dense: rows (block, row), columns (particle, xyz)
    jac = out["jac"].reshape(nb, 3, 3, 3)  # [block, slot, row, xyz]
    J = np.zeros((3 * nb, 3 * N))
    for i in range(nb):
        base = i - 1 if (clamped == 0 or i >= g) else i
        for slot in range(3):
            p = base + slot
            if 0 <= p < N:
                J[3 * i : 3 * i + 3, 3 * p : 3 * p + 3] += jac[i, slot]
    W = np.zeros((3 * N, 3 * N))
    for p in range(N):
        w = 0.0 if (clamped and p == g) else (2.0 if p in (0, N - 1) else 1.0) * W_INTERIOR
        W[3 * p : 3 * p + 3, 3 * p : 3 * p + 3] = w * (np.eye(3) - np.outer(n1[p], n1[p]) - np.outer(n2[p], n2[p]))
    A = J @ W @ J.T + np.diag(out["compliance"].ravel())
    A[np.diag_indices_from(A)] = np.maximum(np.diag(A), 1e-6 * W_INTERIOR)
    b = out["minus_c"].ravel() - out["compliance"].ravel() * mu.ravel().astype(np.float32) * DT2
    dlam = np.linalg.solve(A, b)
    return out, J, dlam, mu


@pytest.mark.parametrize("g, clamped", [(5, 1), (0, 0)])
def test_block_cholesky_solves_the_same_system_as_a_dense_solve(g, clamped):
    out, J, dlam, mu = _run(g, clamped)
    got = out["dlambda"].ravel()
    scale = np.abs(dlam).max()
    assert scale > 0.0
    np.testing.assert_allclose(got, dlam, atol=2e-4 * scale)
    np.testing.assert_allclose(out["lam"].ravel(), mu.ravel() * DT2 + got, atol=1e-6 * np.abs(out["lam"]).max())
    np.testing.assert_allclose(out["correction"].ravel(), J.T @ got, atol=2e-4 * np.abs(J.T @ dlam).max())


def test_only_the_warm_start_multipliers_carry_from_one_substep_to_the_next():
    """Every StepScratch field but mu is written before it is read within a substep: scratch
    poisoned with NaN between two rollouts changes nothing (bit for bit), while forgetting mu
    does change the rollout. The standard primitive's lift and carry: contacts, splits, release
    of table contacts."""
    sims = []
    for _ in range(3):
        sim, trajectory = make_standard_batch(7, threads=1)
        sim.set_positions(straight_rope(ROPE_START_M, (1.0, 0.0, 0.0), 40, SEGMENT_LENGTH_M))
        sim.simulate(trajectory[:61])
        sims.append(sim)
    plain, poisoned, forgetful = sims
    scratch = poisoned._scratch  # the kernel's working arrays (private to the simulator)
    for name in K.StepScratch.vars:
        if name != "mu":
            getattr(scratch, name).fill_(np.nan)
    forgetful._scratch.mu.zero_()
    after = [sim.simulate(trajectory[60:121]).positions_m for sim in sims]
    assert np.all(np.isfinite(after[1]))
    np.testing.assert_array_equal(after[1], after[0])
    assert np.abs(after[2] - after[0]).max() > 1e-6, "the warm start should matter"


# Two scenes of the insertion benchmark (seed 0, environments 891 and 4708 of 8,192) in which a
# Cholesky pivot came out as float32 rounding (zero or negative) while the rope pressed into the
# ring: multipliers of 1e15, then NaN, and the environment diverged (on the CPU and on an H100).
_BROKE_FLOAT32 = {
    "ring_centre_m": [[0.1585338950769327, 0.0, 0.2765639473457342], [0.22238165890730807, 0.0, 0.3384266497338907]],
    "ring_angle_rad": [0.6056212266334449, 2.0935406541074975],
    "ring_radius_m": [0.01718719120078468, 0.02425213796880912],
    "head_x_m": [-0.03694502102163875, 0.0314897241823658],
    "bend_stiffness_nm2": [0.0032601854027222584, 0.005329036247310096],
    "linear_density_kg_per_m": [0.002043231942173016, 0.007283999188232526],
    "actions": [
        [0.46002303289697544, -0.9713341242125155, 0.11301559552988749, 0.9319989047802744]
        + [0.2983273647611502, -0.4412528495118826, 0.9963969423765855],
        [-0.15451323019488372, 0.8804301811565141, 0.1341514171809528, 0.5216274893584183]
        + [-0.9586711761122932, -0.05734510534650061, 0.6454746606120942],
    ],
}


def test_a_pivot_at_float32_rounding_does_not_diverge_the_rope():
    """A pivot below its row's own diagonal times ``SCHUR_PIVOT_FLOOR`` is a dependent row, and a
    step whose iterate is still non-finite is split like any other failed step: both scenes end
    finite, with every segment within the solver's stretch tolerance."""
    from sim.env import ROPE_RADIUS_M, DLOInsertionEnv
    from sim.materials import RopeMaterial

    s = _BROKE_FLOAT32
    env = DLOInsertionEnv(2, device="cpu")
    materials = [
        RopeMaterial(ei, rho, radius_m=ROPE_RADIUS_M)
        for ei, rho in zip(s["bend_stiffness_nm2"], s["linear_density_kg_per_m"])
    ]
    env.set_scenes(
        {**{k: s[k] for k in ("ring_centre_m", "ring_angle_rad", "ring_radius_m", "head_x_m")}, "materials": materials}
    )
    _, infos = env.step_batch(np.asarray(s["actions"]))
    assert [i["diverged"] for i in infos] == [False, False]
    x = env.sim.positions()
    assert np.all(np.isfinite(x))
    segments = np.linalg.norm(np.diff(x, axis=1), axis=2)
    assert segments.max() < 1.02 * SEGMENT_LENGTH_M


def test_fewer_threads_than_environments_give_the_same_rollouts_bit_for_bit():
    """``resident_envs``: a thread that advances several environments one after another (`dlo
    bench sim --resident`) starts each from its own state, so every rope ends
    exactly where it does with one thread per environment, its statistics too."""
    from sim.benchmark import make_insertion_batch

    outcomes = []
    for resident in (None, 3):
        sim, start, poses = make_insertion_batch(7, device="cpu", threads=1)
        sim.resident_envs = resident
        sim.set_positions(start)
        result = sim.simulate(poses[:, :61], on_divergence="report")
        outcomes.append((result.positions_m, result.max_stretch_ratio, sim.solves.numpy(), sim.splits.numpy()))
    for a, b in zip(*outcomes):
        np.testing.assert_array_equal(a, b)
    assert outcomes[0][2].min() > 0  # every environment was advanced, not only the first per thread


def test_small_cuda_launches_are_spread_over_every_multiprocessor():
    """``spread_block_dim``: a batch smaller than the multiprocessors gets one rope per block, 1,024
    ropes on 132 multiprocessors blocks of 8 (the H100 measurement), and a large batch Warp's 256."""
    from sim.rope_sim import spread_block_dim

    assert [spread_block_dim(t, 132) for t in (1, 16, 132, 133, 1024, 8192, 16896, 16897, 65536)] == [
        1,
        1,
        1,
        2,
        8,
        64,
        128,
        256,
        256,
    ]
    assert spread_block_dim(1024, 0) == 256  # a device that reports no multiprocessors keeps the default


def test_a_rope_gets_more_cuda_lanes_while_the_batch_leaves_threads_idle():
    """``auto_lanes``: on 132 multiprocessors (33,792 resident threads) a lone rope and 1,024 ropes
    get a warp each, 8,192 ropes 4 lanes (the H200's best), 32,768 keep one; a lane count that is
    not a power of two, or several lanes on the CPU, is refused with the fix in the message."""
    from sim.rope_sim import BatchedRopeSim, auto_lanes

    assert [auto_lanes(e, 132) for e in (1, 64, 1024, 1056, 4096, 8192, 16384, 16897, 32768)] == [
        32,
        32,
        32,
        32,
        8,
        4,
        2,
        1,
        1,
    ]
    assert auto_lanes(4, 0) == 32  # a device that reports no multiprocessors still gets a valid count
    from sim.rope_sim import LANE_CHOICES
    from workbench.cli.bench import LANE_WORDS

    assert LANE_WORDS[1:] == tuple(str(k) for k in LANE_CHOICES)  # `--lanes` offers what the simulator takes
    assert BatchedRopeSim(2, 12, device="cpu").lanes == 1
    with pytest.raises(ValueError, match="needs a CUDA device"):
        BatchedRopeSim(2, 12, device="cpu", lanes=4)
    with pytest.raises(ValueError, match="choose one of"):
        BatchedRopeSim(2, 12, device="cpu", lanes=3)


@pytest.mark.skipif(not wp.is_cuda_available(), reason="lanes > 1 run only on CUDA")
def test_several_cuda_lanes_give_the_rollouts_of_one_lane():
    """Where a GPU is present: 32 and 4 lanes per rope reproduce one lane's insertion rollouts bit for
    bit (the kernel's reductions are exact and its sums keep their order)."""
    from sim.benchmark import bench_rollouts

    for lanes in (32, 4):
        result = bench_rollouts(16, device="cuda:0", repeats=1, workload="insertion", lanes=lanes)
        assert result.lanes == lanes
        assert result.reference_identical_envs == 16, result.reference_deviation_m
