"""The twin search (models/twin_search.py): plannable, deterministic, on time, and it finds what the
policy misses. Small search configurations keep each test to a few seconds of rollouts."""

import time

import numpy as np
import pytest

from models.insertion_policy import DEFAULT_POLICY_PATH, load_policy, true_flexibility
from models.twin_search import Knowledge, SearchCancelled, SearchConfig, TwinSearch, Uncertainty, make_twins, observe
from sim.env import DLOInsertionEnv, TaskConfig, table_rope
from sim.materials import RopeMaterial

SMALL = SearchConfig(
    screen_twins=2,
    explore_candidates=6,
    explore_twins=2,
    policy_samples=2,
    family_members=1,
    refine_candidates=4,
    refine_twins=2,
    elite=3,
    verify_candidates=2,
    verify_twins=2,
    deepen_rounds=0,
)
"""2 + 12 + 8 + 4 = 26 rollouts for a scene that goes past the screen (no deepening)."""


@pytest.fixture(scope="module")
def policy():
    return load_policy(DEFAULT_POLICY_PATH)


def knowledge(theta=0.3, ei=1e-5, rho=1e-2, head_x=0.0, centre=(0.20, 0.0, 0.30)) -> Knowledge:
    """A noise-free look at one scene (the GNN not involved: f is the label)."""
    f = float(true_flexibility([RopeMaterial(ei, rho, radius_m=0.002)])[0])
    return Knowledge(table_rope(head_x), np.array(centre, float), float(theta), 0.01, f)


def scene_of(know: Knowledge, material: RopeMaterial) -> dict:
    return {
        "ring_centre_m": know.ring_centre_m[None],
        "ring_angle_rad": [know.ring_angle_rad],
        "ring_radius_m": [know.ring_radius_m],
        "materials": [material],
        "head_x_m": [0.0],
    }


def test_twins_spread_the_ring_by_its_measurement_error_and_floppy_ropes_floppier():
    know = knowledge(ei=1e-7, rho=1e-3)  # silk-like: f near the table's floppy end
    twins = make_twins(know, 400, np.random.default_rng(0))
    centre = np.stack([t["ring_centre_m"] for t in twins])
    angle = np.array([t["ring_angle_rad"] for t in twins])
    u = Uncertainty()
    assert abs(centre[:, 0].std() - u.ring_position_sigma_m) < 0.0006 and np.all(centre[:, 1] == 0.0)
    assert abs(angle.std() - u.ring_angle_sigma_rad) < 0.006
    f = true_flexibility([t["materials"] for t in twins])
    assert np.median(f) >= 0.97 * know.flexibility_per_m  # never skewed stiffer than the estimate
    medium = knowledge(ei=5e-5, rho=1e-2)  # f about 14 1/m: the GNN within a few per cent
    fs = true_flexibility([t["materials"] for t in make_twins(medium, 200, np.random.default_rng(0))])
    assert np.all(np.abs(np.log(fs / medium.flexibility_per_m)) < 0.15)


def test_observe_sees_noisy_particles_and_the_gnn_not_the_label():
    env = DLOInsertionEnv(4, TaskConfig(flexibility="given"), flexibility_fn=true_flexibility)
    env.reset_batch(seed=3)
    knows = observe(env.scenes, np.random.default_rng(0))
    f = true_flexibility(env.scenes["materials"])
    for k, e in zip(knows, range(4)):
        noise = k.rope_m - table_rope(env.scenes["head_x_m"][e])
        assert 0.001 < noise.std() < 0.003
        assert k.flexibility_per_m != f[e] and abs(np.log(k.flexibility_per_m / f[e])) < 1.0
        assert 0 < np.linalg.norm(k.ring_centre_m - env.scenes["ring_centre_m"][e]) < 0.02


def test_the_search_is_deterministic_for_a_seed(policy):
    search = TwinSearch(policy, SMALL)
    know = knowledge(theta=2.0, ei=2e-7, rho=1e-3)
    a = search.decide(know, seed=5)
    b = search.decide(know, seed=5)
    np.testing.assert_array_equal(a.action, b.action)
    np.testing.assert_array_equal(a.candidate_success, b.candidate_success)
    # a batch of scenes decides each as it would alone
    c = search.decide_batch([knowledge(theta=0.5), know], [9, 5])[1]
    np.testing.assert_array_equal(a.action, c.action)
    assert search.preflight(know, a.action, twins=2, seed=1) == search.preflight(know, a.action, twins=2, seed=1)


def test_the_search_respects_its_time_budget_and_can_be_cancelled(policy):
    big = SearchConfig(explore_candidates=64, explore_twins=8, refine_candidates=64, refine_twins=8)
    search = TwinSearch(policy, big)
    know = knowledge(theta=2.2, ei=1e-7, rho=1e-3)  # floppy, high angle: the policy's action fails
    t0 = time.perf_counter()
    d = search.decide(know, seed=1, time_budget_s=0.8)
    elapsed = time.perf_counter() - t0
    screen = d.seconds if d.stages == ["screen"] else None
    assert d.stages[0] == "screen" and "refine" not in d.stages, d.stages
    assert elapsed < 0.8 + (screen or 0.0) + 0.5, (elapsed, d.stages)
    calls = []
    with pytest.raises(SearchCancelled):
        search.decide(
            know,
            seed=1,
            progress=lambda done, total, stage: calls.append((done, total, stage)),
            cancelled=lambda: len(calls) >= 1,
        )
    assert calls and calls[0][2] == "screen"


def test_deepening_runs_only_where_nothing_verified_inserts_and_never_predicts_worse(policy):
    import dataclasses

    deep = dataclasses.replace(SMALL, deepen_rounds=2, deepen_candidates=4, deepen_below=0.99)
    floppy = knowledge(theta=2.2, ei=1e-7, rho=1e-3)  # floppy, high angle: the policy's action fails
    stiff = knowledge(theta=0.3, ei=1e-4, rho=1e-2)  # the policy inserts every screen twin
    plain = TwinSearch(policy, SMALL).decide_batch([floppy, stiff], [4, 4])
    deeper = TwinSearch(policy, deep).decide_batch([floppy, stiff], [4, 4])
    assert deeper[1].stages == ["screen"] and deeper[1].rollouts == SMALL.screen_twins
    assert plain[0].predicted_success < 0.99, "this scene should need more than the first search"
    rounds = deeper[0].stages.count("deepen")
    assert deeper[0].stages[:4] == ["screen", "explore", "refine", "verify"] and rounds >= 1
    per_round = deep.rollouts_per_deepen_round()
    assert plain[0].rollouts < deeper[0].rollouts <= plain[0].rollouts + rounds * per_round
    # the same seed draws the same twins and first stages: more verified candidates can only help
    assert deeper[0].predicted_success >= plain[0].predicted_success
    np.testing.assert_array_equal(deeper[0].candidates[: len(plain[0].candidates)], plain[0].candidates)


class Shifted:
    """The shipped policy with its mean action moved by ``offset`` (pre-squash): a policy that
    misses by a known amount."""

    def __init__(self, policy, offset):
        import torch

        self.observation_space, self.action_space = policy.observation_space, policy.action_space
        inner, off = policy.actor, torch.as_tensor(offset, dtype=torch.float32)

        class Actor:
            def get_action_dist_params(self, obs):
                mean, log_std, kw = inner.get_action_dist_params(obs)
                return mean + off, log_std, kw

        self.actor = Actor()


@pytest.mark.slow
def test_where_the_policy_misses_a_robust_region_nearby_is_found(policy):
    material = RopeMaterial(1e-4, 1e-2, radius_m=0.002)  # stiff: the shipped policy inserts it robustly
    know = knowledge(theta=0.4, ei=1e-4, rho=1e-2)
    offset = np.zeros(7)
    offset[4] = 0.5  # pT 2-3 cm to the side of the hole: the shifted policy's action misses
    search = TwinSearch(Shifted(policy, offset), SearchConfig(local_sigma=0.25))
    d = search.decide(know, seed=0)
    truth = DLOInsertionEnv(2, TaskConfig(flexibility="none"))
    truth.set_scenes(
        {k: np.concatenate([v, v]) if k != "materials" else v * 2 for k, v in scene_of(know, material).items()}
    )
    _, infos = truth.step_batch(np.stack([d.policy_action, d.action]))
    assert not infos[0]["success"], "the shifted policy should miss"
    assert d.source == "search" and infos[1]["success"], d
    assert d.predicted_success >= 0.75 and d.twins >= 8


@pytest.fixture(scope="module")
def arm_plannable():
    from workbench.policy_reach import arm_plannable as make

    return make("arm")


@pytest.fixture(scope="module")
def arm_geometry_plannable():
    """The planner without its 2 s bound on planning time: on a loaded machine the bound refuses
    what the search's own check accepted a moment earlier; the geometry's answer does not change."""
    from workbench.bridge.planner import PlannerConfig
    from workbench.policy_reach import arm_plannable as make

    return make("arm", PlannerConfig(max_planning_time_s=120.0))


def test_the_search_never_returns_a_primitive_the_bridge_refuses(policy, arm_plannable, arm_geometry_plannable):
    env = DLOInsertionEnv(4, TaskConfig(flexibility="given"), flexibility_fn=true_flexibility)
    env.reset_batch(seed=21, options={"ring_radius_m": 0.01})
    knows = observe(env.scenes, np.random.default_rng(2))
    asked = []

    def plannable(know, action):
        ok = arm_plannable(know, action)
        asked.append(ok)
        return ok

    search = TwinSearch(policy, SMALL, plannable=plannable)
    decisions = search.decide_batch(knows, list(range(4)))
    for k, d in zip(knows, decisions):
        if d.action is not None:
            assert arm_geometry_plannable(k, d.action), d  # the real planner, asked again
    assert sum(d.action is not None for d in decisions) >= 3 and asked


def test_a_refused_best_candidate_gives_way_to_the_next_plannable(policy):
    know = knowledge(theta=2.0, ei=2e-7, rho=1e-3)
    free = TwinSearch(policy, SMALL).decide(know, seed=3)

    def key(a):
        return tuple(np.round(np.asarray(a, np.float32), 5))

    refused = {key(free.action)}
    checked = TwinSearch(policy, SMALL, plannable=lambda k, a: key(a) not in refused)
    d = checked.decide(know, seed=3)
    assert d.action is not None and key(d.action) not in refused and d.plan_refusals >= 1
    nothing = TwinSearch(policy, SMALL, plannable=lambda k, a: False).decide(know, seed=3)
    assert nothing.action is None and nothing.source == "none"


def test_the_policy_actions_plan_check_runs_beside_the_screen_and_changes_no_choice(policy):
    """A single decision asks ``plannable`` about the policy's action in a worker thread while the
    screen's rollouts run (on a GPU they leave the CPU idle); the decision, its plan checks and the
    questions the planner sees are those of asking afterwards, and no two questions overlap."""
    import threading

    know = knowledge(theta=2.0, ei=2e-7, rho=1e-3)
    calls, running, overlapped = [], [0], [False]

    def plannable(k, action):
        running[0] += 1
        overlapped[0] |= running[0] > 1
        calls.append((threading.current_thread().name, tuple(np.round(action, 6))))
        time.sleep(0.05)
        running[0] -= 1
        return bool(action[0] < 0.9)

    ahead = TwinSearch(policy, SMALL, plannable=plannable).decide(know, seed=3)
    threads = [name for name, _ in calls]
    asked_ahead = list(calls)
    calls.clear()
    search = TwinSearch(policy, SMALL, plannable=plannable)
    search._ask_ahead = lambda sc, c: None  # the same search, every question asked in turn
    in_turn = search.decide(know, seed=3)
    assert threads[0].startswith("plan-ahead") and not overlapped[0]
    assert sorted(a for _, a in asked_ahead) == sorted(a for _, a in calls)
    assert np.array_equal(ahead.action, in_turn.action) and ahead.plan_checks == in_turn.plan_checks
