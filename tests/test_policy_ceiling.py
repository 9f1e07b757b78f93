"""The hand-built primitive family of `dlo policy ceiling`: valid actions, and it does what it is for."""

from __future__ import annotations

import numpy as np
import pytest

from models.policy_ceiling import ceiling, family, hang_and_lower_actions


def test_family_ends_straight_above_the_entry_face_where_that_is_inside_the_action_box():
    from sim.env import NUM_PARTICLES
    from sim.primitive import decode_action
    from sim.ring import Ring, insertion_direction

    theta = np.linspace(0.0, 1.1, 6)
    centre = np.tile([0.2, 0.0, 0.3], (len(theta), 1))
    face = centre - 0.5 * Ring().depth_m * insertion_direction(theta)
    for grasp, offset, stop in family():
        if offset:
            continue
        end = decode_action(hang_and_lower_actions(theta, grasp, offset, stop), centre, theta, NUM_PARTICLES)
        np.testing.assert_allclose(end["end_pose"][:, 0], face[:, 0], atol=1e-6)  # same x: straight above
        assert np.all(end["end_pose"][:, 2] > face[:, 2])
        assert np.all(end["grasp_index"] == grasp)


def test_silk_like_ropes_hung_over_a_hole_that_faces_up_go_in():
    """The quasi-static recipe works where gravity helps: the floppiest fifth, theta < 0.3 rad."""
    result = ceiling("rand", scenes=30, seed=3, band=(0.8, 1.0), random_actions=0, angle_range_rad=(0.0, 0.3))
    everything = next(r for r in result["rows"] if r["angle_range"] == "all")
    assert everything["scenes"] == 6
    assert everything["any_family_success_rate"] >= 5 / 6
    assert result["f_range_per_m"][0] > 50.0  # the band really is the floppy end (f in 1/m)
    assert result["band_rate_needed_for_85_6"] == pytest.approx((0.856 - 0.8) / 0.2)


def test_a_band_outside_the_quantiles_is_refused_with_the_fix():
    with pytest.raises(ValueError, match="0 <= low < high <= 1"):
        ceiling(band=(0.8, 1.2))


def test_ceiling_command_prints_one_json_object_per_angle_range(capsys):
    import json

    from workbench.cli import main as dlo

    assert dlo(["policy", "ceiling", "--scenes", "20", "--random-actions", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["family_size"] == len(family()) and result["random_actions"] == 2
    rows = {r["angle_range"]: r for r in result["rows"]}
    assert rows["all"]["scenes"] == 4  # the floppiest fifth of 20
    for r in rows.values():
        assert 0.0 <= r["any_family_success_rate"] <= r["any_tried_success_rate"] <= 1.0
        assert 1 <= r["distinct_family_members"] <= len(family())


def test_the_band_is_cut_from_the_same_scenes_as_policy_eval_by_flex():
    """The README compares the two on one seed; the scene streams must agree (two batches here)."""
    from models.policy_ceiling import band_scenes
    from models.policy_eval import success_by_flexibility

    class StandStill:
        def predict(self, obs, deterministic=True):
            return np.zeros((len(obs), 7), dtype=np.float32), None

    bins = success_by_flexibility(StandStill(), "rand", "true", episodes=80, seed=7, bins=5)
    cut = band_scenes("rand", 80, 7, (0.8, 1.0), 0.01)
    assert cut["f_range_per_m"] == pytest.approx([bins[-1]["f_min_per_m"], bins[-1]["f_max_per_m"]])
    assert len(cut["scenes"]["materials"]) == bins[-1]["episodes"]


def test_the_oracle_search_climbs_from_its_start_to_a_region_that_succeeds():
    """``_oracle_search`` on a reward landscape with one small successful box per scene, far from
    the start: the cross-entropy iterations get there; with no iterations nothing is found."""
    from models.policy_ceiling import _oracle_search

    target = np.array([[0.6, -0.5, 0.4, 0.7, -0.3, 0.2, 0.5], [-0.7, 0.6, -0.2, -0.5, 0.4, -0.6, 0.1]])

    def run(actions, rewards_out=None):
        gap = np.abs(actions - target).max(axis=1)
        if rewards_out is not None:
            rewards_out[:] = -np.linalg.norm(actions - target, axis=1)
        return gap < 0.08

    start = np.zeros((2, 7), dtype=np.float32)
    found = _oracle_search(run, start, iterations=16, population=32, rng=np.random.default_rng(0))
    assert found.tolist() == [True, True]
    assert _oracle_search(run, start, iterations=0, population=32, rng=np.random.default_rng(0)).tolist() == [
        False,
        False,
    ]


def test_the_ceiling_with_an_oracle_reports_it_beside_everything_else():
    result = ceiling("rand", scenes=20, seed=3, random_actions=1, oracle_iterations=1, oracle_population=4)
    assert result["oracle_rollouts_per_scene"] == 4
    for r in result["rows"]:
        assert 0.0 <= r["oracle_success_rate"] <= r["anything_success_rate"] <= 1.0
        assert r["any_tried_success_rate"] <= r["anything_success_rate"]
    with pytest.raises(ValueError, match="population of at least 4"):
        ceiling(scenes=20, oracle_iterations=2, oracle_population=2)


def test_the_ceiling_runs_the_twin_search_with_a_config_of_the_command_line(capsys):
    import json

    from models.insertion_policy import DEFAULT_POLICY_PATH
    from workbench.cli import main as dlo

    small = ["screen_twins=2", "explore_candidates=4", "explore_twins=1", "policy_samples=1", "family_members=1"]
    small += ["refine_candidates=2", "refine_twins=1", "verify_candidates=2", "verify_twins=2", "deepen_rounds=1"]
    small += ["library=none"]  # the bound below is the search's own candidates
    args = ["policy", "ceiling", "--scenes", "20", "--limit", "2", "--random-actions", "0", "--json"]
    args += ["--model", str(DEFAULT_POLICY_PATH), "--twin-search"]
    assert dlo(args + [a for s in small for a in ("--search-set", s)]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["search_config"]["screen_twins"] == 2 and result["search_config"]["deepen_rounds"] == 1
    row = {r["angle_range"]: r for r in result["rows"]}["all"]
    assert row["scenes"] == 2
    from workbench.cli.policy import search_config_from

    config = search_config_from(small)
    most = config.rollouts_per_decision()[1] + config.rollouts_per_deepen_round()  # 12 + 26
    assert config.screen_twins <= row["twin_search_rollouts_mean"] <= most
    assert 0.0 <= row["twin_search_success_rate"] <= 1.0 and 0.0 <= row["twin_search_predicted_success"] <= 1.0


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--twin-search"], "give --model PATH"),
        (["--model", "x.pt", "--search-set", "deepen=3"], "FIELD one of screen_twins"),
        (["--model", "x.pt", "--search-set", "deepen_rounds=three"], "deepen_rounds takes a int"),
    ],
)
def test_the_ceiling_command_names_a_bad_twin_search_option(extra, message, capsys):
    from workbench.cli import main as dlo

    assert dlo(["policy", "ceiling", "--json", *extra]) == 2
    assert message in capsys.readouterr().err
