"""The simulator against physics: the heavy elastica, step-size independence, inextensibility,
the ring's solid, and what happens to bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from elastica_reference import elastica_points

from sim.benchmark import ROPE_START_M, make_standard_batch
from sim.materials import PRESETS, RopeMaterial
from sim.ring import Ring
from sim.rope_sim import BatchedRopeSim, SimulationDiverged, Timing, straight_rope
from sim.statics import HangSpec, clamp_plane_points, settle_hanging

RHO_KG_PER_M = 0.01
G_M_PER_S2 = 9.81
LOADS = (0.1, 10.0, 1e3, 1e4)
"""Dimensionless loads rho g L^3 / EI from nearly straight to a boundary layer at the clamp."""


def _hang_errors(segment_length_m: float, free_segments: int, grasp_index: int, clamp_angle_rad=0.0, substeps: int = 2):
    """Max point error / L of the settled rope against the elastica, one entry per load."""
    length = segment_length_m * free_segments
    specs = [
        HangSpec(
            RopeMaterial(RHO_KG_PER_M * G_M_PER_S2 * length**3 / q, RHO_KG_PER_M),
            num_particles=grasp_index + free_segments + 1,
            grasp_index=grasp_index,
            clamp_angle_rad=clamp_angle_rad,
            segment_length_m=segment_length_m,
        )
        for q in LOADS
    ]
    positions = settle_hanging(specs, timing=Timing(substeps=substeps))
    errors, shapes = [], []
    for q, spec, p in zip(LOADS, specs, positions):
        points = clamp_plane_points(p, spec)
        ref = elastica_points(q, length, np.arange(free_segments + 1) * segment_length_m, clamp_angle_rad)
        errors.append(np.linalg.norm(points - ref, axis=1).max() / length)
        shapes.append(points)
    return np.array(errors), shapes, length


@pytest.fixture(scope="module")
def coarse():
    return _hang_errors(0.012, 29, 10)


def test_static_shape_matches_heavy_elastica(coarse):
    errors, _, _ = coarse
    assert np.all(errors <= 0.04), f"max point error / L per load {dict(zip(LOADS, errors.round(4)))}"


def test_static_shape_converges_when_segments_halve(coarse):
    errors, _, _ = coarse
    fine, _, _ = _hang_errors(0.006, 58, 20)
    assert np.all(fine <= 0.04)
    # where the discretisation error is measurable it must shrink clearly: convergence, not a tuned constant
    measurable = errors > 1e-3
    assert measurable.sum() >= 2
    assert np.all(fine[measurable] < 0.7 * errors[measurable]), (errors, fine)


def test_static_shape_matches_elastica_with_tilted_clamp():
    errors, _, _ = _hang_errors(0.012, 29, 10, clamp_angle_rad=0.6)
    assert np.all(errors <= 0.04), errors


def test_static_shape_does_not_depend_on_substeps(coarse):
    _, shapes_1, length = coarse
    _, shapes_4, _ = _hang_errors(0.012, 29, 10, substeps=8)
    for q, a, b in zip(LOADS, shapes_1, shapes_4):
        change = np.linalg.norm(a - b, axis=1).max() / length
        assert change < 0.005, f"load {q}: shape changed by {change:.4%} of L with 4x substeps"


@pytest.fixture(scope="module")
def insertion_rollout():
    sim, trajectory = make_standard_batch(len(PRESETS), threads=2)
    sim.set_positions(straight_rope(ROPE_START_M, (1.0, 0.0, 0.0), 40, 0.012))
    return sim.simulate(trajectory, record_every=1), list(PRESETS.values())


def test_inextensible_ropes_keep_their_length_during_the_primitive(insertion_rollout):
    result, materials = insertion_rollout
    lengths = np.linalg.norm(np.diff(result.record_m, axis=2), axis=-1) / 0.012
    for e, material in enumerate(materials):
        if material.stretch_compliance_m_per_n == 0.0:
            worst = np.abs(lengths[e] - 1.0).max()
            assert worst < 0.01, f"preset {e}: a segment deviated {worst:.2%} from its rest length"


def test_no_particle_ends_inside_the_ring_solid(insertion_rollout):
    result, materials = insertion_rollout
    ring = Ring(centre_m=(0.15, 0.0, 0.15), angle_rad=0.0, inner_radius_m=0.015)
    for e, material in enumerate(materials):
        clearance = ring.signed_distance(result.record_m[e]) - material.radius_m
        assert clearance.min() > -2e-4, f"preset {e} penetrated the ring by {-clearance.min() * 1e3:.2f} mm"
    assert not result.diverged.any()


def test_stiff_wire_goes_through_the_ring_in_the_standard_primitive(insertion_rollout):
    result, _ = insertion_rollout
    ring = Ring(centre_m=(0.15, 0.0, 0.15), angle_rad=0.0, inner_radius_m=0.015)
    u, rho = ring.local_coordinates(result.positions_m[0, -1])
    assert u > ring.depth_m / 2, "the wire's tip should have passed the ring's floor"


def test_fast_particle_is_not_pushed_through_the_far_side_of_the_wall():
    """A short free rope thrown from inside the hole at the 3 cm wall lands past the wall's middle
    within one substep; it must come back out on the hole's side, not the outside."""
    ring = Ring(centre_m=(0.0, 0.0, 0.5), angle_rad=np.pi / 2, inner_radius_m=0.01, outer_radius_m=0.04)
    sim = BatchedRopeSim(1, 3, threads=1)
    sim.set_material(RopeMaterial(1e-7, 1e-3, radius_m=0.001, damping_per_s=0.0), segment_length_m=0.004)
    sim.set_ring(ring)
    sim.set_grasp(0, clamped=False)
    sim.set_positions(straight_rope((-0.004, 0.0, 0.502), (1.0, 0.0, 0.0), 3, 0.004))
    v = np.zeros((1, 3, 3), dtype=np.float32)
    v[0, :, 2] = 2.95  # 2.5 cm per 1/120 s substep: from rho = 2 mm to past the wall's middle
    sim.set_velocities(v)
    result = sim.simulate(np.zeros((11, 4)), record_every=1)
    _, rho = ring.local_coordinates(result.record_m[0])
    assert rho.max() < ring.inner_radius_m, "a particle crossed the wall"
    assert rho[0].max() > ring.inner_radius_m - 0.002, "the particles should have reached the wall"


def test_batched_environments_match_single_runs():
    trajectory = np.tile([0.0, 0.0, 0.5, 0.3], (31, 1))
    materials = [PRESETS["silk"], PRESETS["wire_rope"], PRESETS["rubber_rope"]]
    start = straight_rope((-0.12, 0.0, 0.5), (1.0, 0.0, 0.0), 20, 0.012)
    batch = BatchedRopeSim(3, 20, threads=2)
    for e, m in enumerate(materials):
        batch.set_material(m, env_ids=e)
    batch.set_grasp(10, True)
    batch.set_positions(start)
    together = batch.simulate(trajectory).positions_m
    for e, m in enumerate(materials):
        single = BatchedRopeSim(1, 20, threads=1)
        single.set_material(m)
        single.set_grasp(10, True)
        single.set_positions(start)
        np.testing.assert_allclose(single.simulate(trajectory).positions_m[0], together[e], atol=1e-6)
    assert np.ptp(together[:, -1, 2]) > 0.05, "materials must hang differently"


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: RopeMaterial(-1e-4, 0.01).validated(), "bend_stiffness_nm2 = -0.0001 N m\\^2 is outside"),
        (lambda: RopeMaterial(1e-4, float("nan")).validated(), "linear_density_kg_per_m"),
        (lambda: Ring(inner_radius_m=0.05).validated(), "ring inner_radius_m"),
        (lambda: Ring(inner_radius_m=0.02, outer_radius_m=0.021).validated(), "ring outer_radius_m"),
        (lambda: Ring(inner_radius_m=0.005).validated(rope_radius_m=0.004), "ring inner_radius_m"),
        (lambda: BatchedRopeSim(1, 2), "num_particles"),
    ],
)
def test_invalid_parameters_name_themselves_and_their_range(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_invalid_simulator_inputs_are_refused():
    sim = BatchedRopeSim(2, 10, threads=1)
    with pytest.raises(ValueError, match="grasp_index"):
        sim.set_grasp(10)
    with pytest.raises(ValueError, match="gripper_poses must have shape"):
        sim.simulate(np.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        sim.simulate(np.full((5, 4), np.nan))
    with pytest.raises(ValueError, match="positions must be finite"):
        sim.set_positions(np.full((10, 3), np.inf))


def test_divergence_is_detected_and_reported():
    sim = BatchedRopeSim(2, 10, threads=1)
    sim.set_grasp(0, True)
    sim.set_positions(straight_rope((0.0, 0.0, 0.5), (1.0, 0.0, 0.0), 10, 0.012))
    poses = np.tile([0.0, 0.0, 0.5, 0.0], (2, 11, 1))
    poses[1, 5:, 0] = 1e4  # env 1's gripper jumps 10 km: the rope cannot follow
    with pytest.raises(SimulationDiverged, match=r"\[1\]"):
        sim.simulate(poses)
    report = sim.simulate(np.tile([0.0, 0.0, 0.5, 0.0], (2, 3, 1)), on_divergence="report")
    assert report.diverged.tolist() == [False, True]


def test_ring_mesh_is_the_collision_geometry():
    ring = Ring(centre_m=(0.1, 0.0, 0.2), angle_rad=0.7, inner_radius_m=0.012)
    mesh = ring.mesh(sections=256)
    assert mesh.is_watertight
    assert np.abs(ring.signed_distance(mesh.vertices)).max() < 1e-9
    expected_volume = np.pi * (ring.outer_radius_m**2 - ring.inner_radius_m**2) * ring.depth_m
    assert mesh.volume == pytest.approx(expected_volume, rel=1e-3)


def test_switching_a_hanging_silk_thread_to_steel_wire_does_not_diverge():
    """The wire starts 90 degrees from its equilibrium at the clamp: a huge, sudden restoring
    moment that the trust region must take over several substeps instead of one explosive one."""
    sim = BatchedRopeSim(1, 40, threads=1)
    sim.set_material(PRESETS["silk"])
    sim.set_grasp(10, True)
    sim.set_positions(straight_rope((-0.12, 0.0, 0.45), (1.0, 0.0, 0.0), 40, 0.012))
    hold = np.tile([0.0, 0.0, 0.45, 0.0], (121, 1))
    sim.simulate(hold)
    sim.set_material(PRESETS["wire_rope"])
    result = sim.simulate(hold)  # raises SimulationDiverged on failure
    tip = result.positions_m[0, -1]
    assert tip[2] > 0.40, "the wire should have sprung back up towards the horizontal clamp"
    assert np.abs(sim.velocities()).max() < 0.05


def test_a_wire_switched_from_a_settled_hanging_thread_springs_back_and_settles():
    """The worst case of the switch above, without the chaos of a swinging thread: both ends hang
    straight down at rest when the wire replaces the thread. Each Newton step then wants the whole
    90-degree spring-back, the trust region shortens it, and the shortened (linearised) rotation
    stretches the rope; before the stretch repair at the last split level the wire kept that
    stretch and rattled at metres per second indefinitely."""
    sim = BatchedRopeSim(1, 40, threads=1)
    sim.set_material(dataclasses.replace(PRESETS["silk"], damping_per_s=20.0))
    sim.set_grasp(10, True)
    sim.set_positions(straight_rope((-0.12, 0.0, 0.45), (1.0, 0.0, 0.0), 40, 0.012))
    hold = np.tile([0.0, 0.0, 0.45, 0.0], (241, 1))
    sim.simulate(hold)
    assert np.abs(sim.velocities()).max() < 1e-3, "the thread should hang at rest before the switch"
    sim.set_material(PRESETS["wire_rope"])
    result = sim.simulate(hold[:121])
    assert result.positions_m[0, -1, 2] > 0.43, "the wire should have sprung back up towards the horizontal clamp"
    assert np.abs(sim.velocities()).max() < 0.01
    assert result.max_stretch_ratio[0] < 1.05, "the spring-back may stretch the wire briefly, never far"


def test_insertion_workload_benchmark_reports_solver_work():
    """``dlo bench sim --workload insertion`` runs the task's seeded scenes and random actions."""
    from sim.benchmark import bench_rollouts

    result = bench_rollouts(2, threads=1, repeats=1, workload="insertion").as_dict()
    assert result["workload"] == "insertion" and result["envs"] == 2 and result["diverged"] == 0
    assert result["diverged_env_ids"] == []
    for key in ("rollouts_per_s", "sim_seconds_per_s", "solves_per_substep", "splits_per_substep", "us_per_solve"):
        assert result[key] > 0 or key == "splits_per_substep", key
    assert 1.0 <= result["solves_per_substep"] < 10.0
    with pytest.raises(ValueError, match="workload"):
        bench_rollouts(1, workload="nope")
