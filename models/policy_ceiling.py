"""Which scenes of a flexibility band any of a set of tried primitives inserts, per ring angle.

Table II asks how often a policy succeeds. This asks, for the scenes of one flexibility band (by
default the floppiest fifth of f, on the same scenes as `dlo policy eval --by-flex` for the same
seed), how often at least one tried primitive succeeds, per ring angle. Two sets are tried:
- a hand-built family, the quasi-static recipe for a silk-like rope that cannot be pushed: grasp
  it 7-11 cm behind its head, turn the hand a quarter turn so the head hangs down, and stop
  straight above the entry face's centre (or 1-2 cm from there along the plane's normal t, so the
  rope slides down the hole's wall), 2 or 4 cm before the face. That point lies inside the action
  rectangle only while the face looks up enough (theta below about 1.2 rad, 0.38 pi); beyond, the
  members are clipped to the rectangle, collapse onto fewer distinct actions and say nothing;
- uniformly random actions in [-1, 1]^7, which cover every angle without a recipe;
- optionally the twin search (``search``, a ``models.twin_search.TwinSearch``) as Table II runs it:
  each scene seen as a robot would (``observe``), one decision, the chosen primitive judged on the
  true scene; a search configuration can so be compared with another on the scenes where it matters;
- optionally an oracle search (``oracle_iterations``): a cross-entropy search per scene on the
  true scene itself (perfect knowledge, no twin, no noise, a success need not be robust), started
  from the best of everything tried before on that scene (by reward). Like the rest, it is a lower
  bound of what open-loop primitives reach, not an upper one: a search that starts elsewhere can
  find more (seed 2's twin search inserts 49.5 % of the floppiest fifth, this oracle from seed 0's
  start 47.6 %).
A scene that nothing inserts is evidence, not proof, that no open-loop primitive will; the
fraction that something inserts shows what a policy could reach there.
"""

from __future__ import annotations

import itertools

import numpy as np

from models.policy_eval import ANGLE_RANGES_RAD, EVAL_BATCH_SCENES

GRASP_INDICES = (6, 7, 8, 9)
"""Particles behind the head (1.2 cm apart): 7.2-10.8 cm of rope hangs below the hand."""
LATERAL_OFFSETS_M = (0.0, 0.01, 0.02)
STOPS_M = (-0.04, -0.06)
"""End pose along the insertion direction from the ring centre: 2 and 4 cm before the entry face."""
HANG_ROTATION_RAD = np.pi / 2
"""The hand's rotation from the grasp from above that points the clamp up and the head down."""
ORACLE_START_SIGMA = 0.35
"""Std of the oracle search's first population around its start [action units]."""
ORACLE_ELITE_FRACTION = 0.25
ORACLE_MIN_SIGMA = 0.05


def hang_and_lower_actions(
    ring_angle_rad: np.ndarray, grasp_index: int, lateral_offset_m: float, stop_m: float
) -> np.ndarray:
    """Actions (E, 7) of one family member for rings with the given angles."""
    from sim.env import NUM_PARTICLES
    from sim.primitive import PrimitiveConfig, unit_from_range
    from sim.ring import Ring

    config, depth_m = PrimitiveConfig(), Ring().depth_m
    theta = np.asarray(ring_angle_rad, dtype=float)
    # the point straight above the entry face's centre, c - a h/2 + mu z, at s = stop: a_z = -cos theta
    a_z = -np.cos(theta)
    mu = (stop_m + 0.5 * depth_m) / np.where(np.abs(a_z) < 1e-6, -1e-6, a_z)
    t = mu * np.sin(theta) + lateral_offset_m
    action = np.zeros((len(theta), 7))
    action[:, 0] = unit_from_range(grasp_index, (1, NUM_PARTICLES - 2))
    action[:, 1] = unit_from_range(-0.20, config.p0_s_range_m)  # start well before the ring, on the same line
    action[:, 2] = unit_from_range(t, config.p0_t_range_m)
    action[:, 3] = unit_from_range(stop_m, config.pT_s_range_m)
    action[:, 4] = unit_from_range(t, config.pT_t_range_m)
    action[:, 5] = action[:, 6] = unit_from_range(HANG_ROTATION_RAD, config.rotation_range_rad)
    return action.astype(np.float32)


def family():
    """Every (grasp index, lateral offset [m], stop [m]) of the family."""
    return list(itertools.product(GRASP_INDICES, LATERAL_OFFSETS_M, STOPS_M))


def band_scenes(theta: str, scenes: int, seed: int, band, ring_radius_m: float, angle_range_rad=None) -> dict:
    """The scenes of a flexibility band among ``scenes`` drawn as `dlo policy eval` draws them
    (batches of EVAL_BATCH_SCENES from one seeded stream), and the band's f range [1/m]."""
    from models.insertion_policy import true_flexibility
    from sim.env import DLOInsertionEnv, Flexibility, TaskConfig

    low, high = float(band[0]), float(band[1])
    if not 0.0 <= low < high <= 1.0:
        raise ValueError(f"band = {band}: give quantiles 0 <= low < high <= 1 of f, e.g. 0.8,1.0 (floppiest fifth)")
    if scenes < 1:
        raise ValueError(f"scenes = {scenes}: sample at least one scene")
    options = {"ring_radius_m": ring_radius_m}
    if angle_range_rad is not None:
        options["ring_angle_range_rad"] = tuple(angle_range_rad)
    probe = DLOInsertionEnv(
        min(EVAL_BATCH_SCENES, scenes),
        TaskConfig(theta=theta, flexibility=Flexibility.GIVEN),
        flexibility_fn=true_flexibility,
    )
    drawn: dict = {}
    while not drawn or len(drawn["materials"]) < scenes:
        probe.reset_batch(seed=seed if not drawn else None, options=options)
        for key, value in probe.scenes.items():
            drawn.setdefault(key, []).extend(list(value))
    drawn = {k: (v[:scenes] if k == "materials" else np.asarray(v[:scenes])) for k, v in drawn.items()}
    f_low, f_high = np.quantile(drawn["flexibility"], [low, high])
    keep = np.flatnonzero((drawn["flexibility"] >= f_low) & (drawn["flexibility"] <= f_high))
    picked = {k: ([v[i] for i in keep] if k == "materials" else v[keep]) for k, v in drawn.items()}
    return {"scenes": picked, "f_range_per_m": [float(f_low), float(f_high)], "band_width": high - low}


def ceiling(
    theta: str = "rand",
    scenes: int = 512,
    seed: int = 12345,
    band=(0.8, 1.0),
    ring_radius_m: float = 0.01,
    model=None,
    random_actions: int = 64,
    angle_range_rad=None,
    progress=None,
    oracle_iterations: int = 0,
    oracle_population: int = 32,
    search=None,
    limit: int | None = None,
    search_progress=None,
) -> dict:
    """Per angle range: scenes of the band, the fraction a family member inserts, the fraction one
    of ``random_actions`` uniform actions inserts, (with ``model``, a policy trained with f) the
    fraction the policy inserts, (with ``search``) the fraction the twin search's choice inserts and
    its mean predicted success, and (with ``oracle_iterations``) the fraction the oracle search
    inserts and the fraction anything tried inserts. ``limit``: only the band's first scenes."""
    from models.insertion_policy import true_flexibility
    from sim.env import DLOInsertionEnv, Flexibility, TaskConfig

    cut = band_scenes(theta, scenes, seed, band, ring_radius_m, angle_range_rad)
    picked = cut["scenes"]
    if limit is not None:
        if limit < 1:
            raise ValueError(f"limit = {limit}: keep at least one scene of the band")
        picked = {k: v[: int(limit)] for k, v in picked.items()}
    E = len(picked["materials"])
    env = DLOInsertionEnv(E, TaskConfig(theta=theta, flexibility=Flexibility.GIVEN), flexibility_fn=true_flexibility)
    members = [hang_and_lower_actions(picked["ring_angle_rad"], *m) for m in family()]
    rng = np.random.default_rng(seed)
    randoms = [rng.uniform(-1.0, 1.0, (E, 7)).astype(np.float32) for _ in range(int(random_actions))]
    oracle_iterations, oracle_population = int(oracle_iterations), int(oracle_population)
    if oracle_iterations < 0 or (oracle_iterations > 0 and oracle_population < 4):
        raise ValueError(
            f"oracle_iterations = {oracle_iterations}, oracle_population = {oracle_population}: "
            "give iterations >= 0 and a population of at least 4"
        )
    total = len(members) + len(randoms) + (model is not None) + oracle_iterations * oracle_population
    done = 0
    best_reward = np.full(E, -np.inf)
    best_action = np.zeros((E, 7), dtype=np.float32)

    def run(actions, rewards_out=None) -> np.ndarray:
        nonlocal done
        env.set_scenes(picked)
        rewards, infos = env.step_batch(actions)
        if rewards_out is not None:
            rewards_out[:] = rewards
        done += 1
        if progress is not None:
            progress(done, total)
        better = rewards > best_reward
        best_reward[better] = rewards[better]
        best_action[better] = actions[better]
        return np.array([i["success"] for i in infos])

    family_success = np.zeros(E, dtype=bool)
    for actions in members:
        family_success |= run(actions)
    random_success = np.zeros(E, dtype=bool)
    for actions in randoms:
        random_success |= run(actions)
    distinct = np.array([len(np.unique(np.round(np.stack([m[e] for m in members]), 4), axis=0)) for e in range(E)])
    policy_success = None
    if model is not None:
        policy_success = run(model.predict(env.set_scenes(picked), deterministic=True)[0])
    searched = None
    if search is not None:
        searched = _twin_search_outcomes(search, picked, seed, env, search_progress)
    oracle_success = None
    if oracle_iterations > 0:
        oracle_success = _oracle_search(run, best_action.copy(), oracle_iterations, oracle_population, rng)
    angle = picked["ring_angle_rad"]
    rows = []
    for name, (a0, a1) in [*ANGLE_RANGES_RAD.items(), ("all", (-np.inf, np.inf))]:
        m = (angle >= a0) & (angle < a1)
        if not m.any():
            continue
        row = {
            "angle_range": name,
            "scenes": int(m.sum()),
            "distinct_family_members": float(distinct[m].mean()),
            "any_family_success_rate": float(family_success[m].mean()),
            "any_random_success_rate": float(random_success[m].mean()),
            "any_tried_success_rate": float((family_success | random_success)[m].mean()),
        }
        if policy_success is not None:
            row["policy_success_rate"] = float(policy_success[m].mean())
            row["policy_or_tried_success_rate"] = float((policy_success | family_success | random_success)[m].mean())
        if searched is not None:
            row["twin_search_success_rate"] = float(searched["success"][m].mean())
            row["twin_search_predicted_success"] = float(searched["predicted"][m].mean())
            row["twin_search_rollouts_mean"] = float(searched["rollouts"][m].mean())
        if oracle_success is not None:
            anything = oracle_success | family_success | random_success
            if policy_success is not None:
                anything = anything | policy_success
            row["oracle_success_rate"] = float(oracle_success[m].mean())
            row["anything_success_rate"] = float(anything[m].mean())
        rows.append(row)
    width = cut["band_width"]
    return {
        "theta": theta,
        "band_quantiles": [float(band[0]), float(band[1])],
        "f_range_per_m": cut["f_range_per_m"],
        "family_size": len(members),
        "random_actions": len(randoms),
        "oracle_rollouts_per_scene": oracle_iterations * oracle_population,
        "rows": rows,
        "band_rate_needed_for_85_6": float(max(0.0, (0.856 - (1.0 - width)) / width)),
    }


def _twin_search_outcomes(search, picked: dict, seed: int, env, progress=None) -> dict:
    """The twin search's decision on each scene as a robot would see it (observations seeded by
    ``seed``, scene i's search by 10,000 + i), judged on the true scene; a scene where nothing was
    plannable fails (the robot would not move)."""
    from models.flex_estimators import load_estimator
    from models.twin_search import observe

    knows = observe(picked, np.random.default_rng([int(seed), 1616]), search.uncertainty, load_estimator("gnn"))
    decisions = search.decide_batch(knows, [10_000 + i for i in range(len(knows))], progress=progress)
    actions = np.stack([d.action if d.action is not None else d.policy_action for d in decisions])
    env.set_scenes(picked)
    _, infos = env.step_batch(actions.astype(np.float32))
    return {
        "success": np.array([bool(i["success"]) and d.action is not None for i, d in zip(infos, decisions)]),
        "predicted": np.array([d.predicted_success for d in decisions]),
        "rollouts": np.array([d.rollouts for d in decisions], dtype=float),
    }


def _oracle_search(run, start: np.ndarray, iterations: int, population: int, rng: np.random.Generator) -> np.ndarray:
    """Cross-entropy search per scene on the true scenes: ``run(actions (E, 7), rewards_out) ->
    success (E,)`` rolls out one action per scene; ``start`` is each scene's best action so far.
    Each iteration draws ``population`` actions per scene around the scene's mean and refits mean
    and std to the best quarter by reward. Returns which scenes any of its rollouts inserted."""
    E = len(start)
    mean = start.astype(float)
    sigma = np.full((E, 7), ORACLE_START_SIGMA)
    success = np.zeros(E, dtype=bool)
    elite = max(2, int(round(ORACLE_ELITE_FRACTION * population)))
    for _ in range(iterations):
        actions = np.clip(mean[None] + sigma[None] * rng.standard_normal((population, E, 7)), -1.0, 1.0)
        actions[0] = mean  # the mean itself is always tried
        rewards = np.zeros((population, E))
        for k in range(population):
            success |= run(actions[k].astype(np.float32), rewards_out=rewards[k])
        order = np.argsort(-rewards, axis=0)[:elite]  # (elite, E)
        best = np.take_along_axis(actions, order[..., None], axis=0)
        mean = best.mean(axis=0)
        sigma = np.maximum(best.std(axis=0), ORACLE_MIN_SIGMA)
    return success
