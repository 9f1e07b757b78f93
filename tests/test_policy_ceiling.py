"""The hand-built primitive family of `dlo policy ceiling`: valid actions, and it does what it is for."""

from __future__ import annotations

import numpy as np
import pytest

from models.policy_ceiling import ceiling, family, hang_and_lower_actions


def test_family_actions_lie_in_the_action_box_for_every_ring_angle():
    theta = np.linspace(0.0, 0.75 * np.pi, 7)
    for grasp, offset, stop in family():
        a = hang_and_lower_actions(theta, grasp, offset, stop)
        assert a.shape == (7, 7) and np.all(np.abs(a) <= 1.0)


def test_silk_like_ropes_hung_over_a_hole_that_faces_up_go_in():
    """The quasi-static recipe works where gravity helps: the floppiest fifth, theta < 0.3 rad."""
    result = ceiling("rand", scenes=30, seed=3, band=(0.8, 1.0), angle_range_rad=(0.0, 0.3))
    everything = next(r for r in result["rows"] if r["angle_range"] == "all")
    assert everything["scenes"] == 6
    assert everything["any_family_success_rate"] >= 5 / 6
    assert result["f_range_per_m"][0] > 50.0  # the band really is the floppy end (f in 1/m)
    assert result["band_rate_needed_for_85_6"] == pytest.approx((0.856 - 0.8) / 0.2)


def test_a_band_outside_the_quantiles_is_refused_with_the_fix():
    with pytest.raises(ValueError, match="0 <= low < high <= 1"):
        ceiling(band=(0.8, 1.2))
