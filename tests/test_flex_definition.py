"""Flexibility f, equations (1) and (2), on shapes whose answer is known."""

import numpy as np
import pytest

from sim.flexibility import flexibility, project_to_gripper_plane, rope_flexibility


def arc(radius_m, n=40, seg_m=0.012, start_angle_rad=0.0, bend=-1.0):
    """Points on a circle of radius R starting at the origin with tangent angle start_angle
    (above +x); bend=-1 turns clockwise (downward, a sag), +1 counter-clockwise (upward)."""
    theta = start_angle_rad + bend * np.arange(n) * seg_m / radius_m
    centre = np.array([-np.sin(start_angle_rad), np.cos(start_angle_rad)]) * radius_m * (-bend)
    pts = centre + radius_m * bend * np.stack([np.sin(theta), -np.cos(theta)], axis=-1)
    return pts - pts[0]


@pytest.mark.parametrize("radius_m", [0.2, 0.5, 2.0])
def test_circular_arc_gives_one_and_a_half_over_radius(radius_m):
    # eq. (2) divides a slope change spanning 1.5 segments by one segment: f -> 1.5 / R
    f = flexibility(arc(radius_m), grasp_index=0)
    assert f * radius_m == pytest.approx(1.5, rel=0.02)


def test_arc_value_shrinks_with_segment_length_towards_limit():
    errs = [abs(flexibility(arc(0.2, seg_m=s), 0) * 0.2 - 1.5) for s in (0.024, 0.012, 0.006)]
    assert errs[0] > errs[1] > errs[2]


def test_straight_rope_has_zero_flexibility_in_any_direction():
    for angle in (0.0, 0.3, -0.4, np.pi):
        t = np.array([np.cos(angle), np.sin(angle)])
        pts = np.arange(10)[:, None] * 0.012 * t
        assert abs(flexibility(pts, 2)) < 1e-9


def test_sagging_rope_is_positive_and_upward_bending_is_negative():
    assert flexibility(arc(0.3, bend=-1.0), 0) > 0
    assert flexibility(arc(0.3, bend=+1.0), 0) < 0


def test_sign_does_not_depend_on_which_way_the_rope_points():
    down = arc(0.3, bend=-1.0)
    mirrored = down * np.array([-1.0, 1.0])
    assert flexibility(mirrored, 0) == pytest.approx(flexibility(down, 0))


def test_grasp_index_selects_particles_i_i_plus_1_i_plus_3():
    pts = np.zeros((8, 2))
    pts[:, 0] = np.arange(8) * 0.01
    pts[6:, 1] = -0.05  # a kink far from grasp 0 must not matter there
    assert flexibility(pts, 0) == pytest.approx(0.0)
    assert flexibility(pts, 3) > 0


def test_projection_maps_clamp_plane_to_world_x_and_z():
    p = np.array([[[0.1, 0.7, -0.2], [0.3, -0.5, 0.4]]])
    q = project_to_gripper_plane(p)
    np.testing.assert_allclose(q[0], [[0.1, -0.2], [0.3, 0.4]])
    # a plane rotated about z: the in-plane horizontal is n x up
    q2 = project_to_gripper_plane(np.array([[0.0, 1.0, 0.5]]), normal=[-1.0, 0.0, 0.0])
    np.testing.assert_allclose(q2, [[1.0, 0.5]])


def test_world_rope_sagging_in_x_z_plane_is_positive():
    pts2 = arc(0.25)
    world = np.stack([pts2[:, 0], np.zeros(len(pts2)), 1.0 + pts2[:, 1]], axis=-1)
    assert rope_flexibility(world, 0) == pytest.approx(1.5 / 0.25, rel=0.02)


def test_bad_inputs_are_refused_with_the_reason():
    with pytest.raises(ValueError, match="needs particles"):
        flexibility(np.zeros((3, 2)), 0)
    with pytest.raises(ValueError, match=r"\(\.\.\., m, 2\)"):
        flexibility(np.zeros((5, 3)), 0)
    with pytest.raises(ValueError, match="horizontal"):
        project_to_gripper_plane(np.zeros((2, 3)), normal=[0, 0, 1])


def test_settled_silk_is_more_flexible_than_wire():
    from sim.materials import PRESETS
    from sim.statics import HangSpec, settle_hanging

    specs = [HangSpec(PRESETS[k], num_particles=20, grasp_index=9) for k in ("wire_rope", "thin_nylon")]
    f = rope_flexibility(settle_hanging(specs), 9)
    assert 0 < f[0] < f[1]
