"""Evaluating insertion policies and baselines: Table II, the ring-angle figure.

Methods (the paper's Table II columns):
- Ours w/ f: SAC trained with the true flexibility, evaluated with it;
- Ours w/o f: SAC trained and evaluated without f;
- VB w/ f, VB w/o f: the visual baselines (``models.visual_baselines``), no training;
- Random f: the Ours w/ f policy evaluated with a uniformly random f (the paper's definition);
- Ours w/ f + twin search (``SEARCH_METHOD``, beyond the paper, issue 16): the Ours w/ f policy's
  action as the start of ``models.twin_search``, which sees each scene only as a robot would (noisy
  particles, the GNN's f on a noisy estimation hang, a noisy ring pose) and chooses the primitive by
  rollouts in perturbed twins; the scene itself is the truth the chosen primitive is judged in. Not
  in ``METHODS`` (the paper's columns, what `dlo reproduce` tabulates): it costs about a second of
  rollouts per hard scene, so the CLI adds it on request.
Every method sees the same scenes for a given seed; the ring radius is the paper's 1 cm. Every
function takes the task layout (``sim.primitive.LAYOUTS``: "arm", the default, or "paper"); rows
carry it. ``METHOD_FLEXIBILITY`` says which flexibility input (``sim.env.Flexibility``) each
policy column shows its policies, ``trained_with`` which one they were trained with; ``policies``
dicts are keyed by (theta, the Flexibility a policy was trained with).
"""

from __future__ import annotations

import numpy as np

from models.insertion_policy import InsertionVecEnv
from sim.env import Flexibility

METHODS = ("Ours w/ f", "Ours w/o f", "VB w/ f", "VB w/o f", "Random f")
SEARCH_METHOD = "Ours w/ f + twin search"
ALL_METHODS = METHODS + (SEARCH_METHOD,)
METHOD_FLEXIBILITY = {"Ours w/ f": Flexibility.GIVEN, "Ours w/o f": Flexibility.NONE, "Random f": Flexibility.RANDOM}
"""The SAC policy columns of Table II by the flexibility input their policies are shown."""


def trained_with(method: str) -> Flexibility | None:
    """The flexibility input a method's policies were trained with; None for the visual baselines,
    which are not trained (the twin search starts from the Ours w/ f policy)."""
    if method == SEARCH_METHOD:
        return Flexibility.GIVEN
    shown = METHOD_FLEXIBILITY.get(method)
    return None if shown is None else shown.trained


ANGLE_RANGES_RAD = {"low": (0.0, np.pi / 4), "mid": (np.pi / 4, np.pi / 2), "high": (np.pi / 2, 0.75 * np.pi)}
"""The paper's angle figure: low, mid and high ring angles within rand theta."""
EVAL_BATCH_SCENES = 64
"""Scenes per batched rollout of an evaluation; with the seed it fixes which scenes are drawn (one
seeded stream, a batch at a time), so whatever must see the same scenes draws them in these batches."""


def evaluate(
    model,
    theta: str,
    flex,
    episodes: int,
    seed: int,
    ring_radius_m: float | None = 0.01,
    num_envs: int = EVAL_BATCH_SCENES,
    policy=None,
    angle_range_rad=None,
    layout: str = "arm",
    on_step=None,
    device: str | None = None,
) -> dict:
    """Success rate and the paper's average distance [cm] over ``episodes`` fresh scenes.

    ``model`` has SB3's ``predict``; ``policy(obs, env) -> actions`` overrides it (the visual
    baselines read the env's scenes, as a camera would see them); ``on_step(infos) -> infos`` sees
    (and may amend) each batch's outcomes; ``device``: the Warp device of the rollouts.
    """
    successes, distances, _ = _run_episodes(
        model, theta, flex, episodes, seed, ring_radius_m, num_envs, policy, angle_range_rad, layout, on_step, device
    )
    return {
        "success_rate": float(np.mean(successes)),
        "avg_distance_cm": float(np.mean(distances)),
        "episodes": episodes,
    }


def _run_episodes(
    model,
    theta,
    flex,
    episodes,
    seed,
    ring_radius_m,
    num_envs,
    policy,
    angle_range_rad,
    layout,
    on_step=None,
    device=None,
):
    """Success, distance [cm] and material of each of ``episodes`` fresh scenes."""
    venv = _eval_venv(theta, flex, episodes, seed, ring_radius_m, num_envs, angle_range_rad, layout, device)
    obs = venv.reset()
    successes, distances, materials = [], [], []
    while len(successes) < episodes:
        materials += list(venv.env.scenes["materials"])  # the scenes this step runs
        actions = policy(obs, venv.env) if policy is not None else model.predict(obs, deterministic=True)[0]
        obs, _, _, infos = venv.step(actions)
        if on_step is not None:
            infos = on_step(infos)
        successes += [bool(i["success"]) for i in infos]
        distances += [float(i["avg_distance_cm"]) for i in infos]
    return successes[:episodes], distances[:episodes], materials[:episodes]


def success_by_flexibility(
    model,
    theta: str,
    flex,
    episodes: int,
    seed: int,
    bins: int = 5,
    ring_radius_m: float | None = 0.01,
    layout: str = "arm",
    policy=None,
    on_step=None,
) -> list[dict]:
    """Success rate per quantile bin of the scenes' true flexibility f [1/m]: where a policy fails
    (the same scenes as ``evaluate`` with the same seed)."""
    from models.insertion_policy import true_flexibility

    successes, _, materials = _run_episodes(
        model, theta, flex, episodes, seed, ring_radius_m, EVAL_BATCH_SCENES, policy, None, layout, on_step
    )
    return flexibility_bins(true_flexibility(materials), successes, bins)


def flexibility_bins(f_per_m, successes, bins: int = 5) -> list[dict]:
    """Success rate per quantile bin of the scenes' true f [1/m] (empty bins left out)."""
    f, successes = np.asarray(f_per_m, dtype=float), np.asarray(successes)
    edges = np.quantile(f, np.linspace(0.0, 1.0, bins + 1))
    which = np.clip(np.searchsorted(edges, f, side="right") - 1, 0, bins - 1)
    return [
        {
            "f_min_per_m": float(edges[b]),
            "f_max_per_m": float(edges[b + 1]),
            "success_rate": float(successes[which == b].mean()),
            "episodes": int((which == b).sum()),
        }
        for b in range(bins)
        if np.any(which == b)
    ]


def twin_search_evaluator(model, seed: int, layout: str = "arm", plannable=None, config=None, log_path=None):
    """(policy, on_step) for ``evaluate`` / ``success_by_flexibility``: the Ours w/ f policy ``model``
    searched in twins (``models.twin_search.EvalSearcher``); ``plannable(knowledge, action)`` is the
    arm's planner (the CLI passes the bridge's), ``log_path`` a JSONL file of every scene's decision."""
    from models.twin_search import EvalSearcher, SearchConfig, TwinSearch

    search = TwinSearch(model, config or SearchConfig(), layout=layout, plannable=plannable)
    searcher = EvalSearcher(search, seed, log_path=log_path)
    return searcher, searcher.on_step


def _eval_venv(
    theta, flex, episodes, seed, ring_radius_m, num_envs, angle_range_rad, layout, device=None
) -> InsertionVecEnv:
    """The venv whose seeded stream draws an evaluation's scenes, a batch at a time."""
    options = {}
    if ring_radius_m is not None:
        options["ring_radius_m"] = ring_radius_m
    if angle_range_rad is not None:
        options["ring_angle_range_rad"] = tuple(angle_range_rad)
    return InsertionVecEnv(
        min(num_envs, episodes), theta, flex, seed=seed, reset_options=options or None, layout=layout, device=device
    )


def twin_search_batch(
    model,
    theta: str,
    episodes: int,
    seed: int,
    batch: int,
    layout: str = "arm",
    plannable=None,
    config=None,
    ring_radius_m: float | None = 0.01,
    num_envs: int = EVAL_BATCH_SCENES,
) -> dict:
    """Batch ``batch`` of the twin-search row's evaluation on its own, as ``evaluate`` with
    ``twin_search_evaluator`` runs it within the whole (the same scenes, observations, decisions and
    outcomes): each scene's success, avg. distance [cm], true f [1/m] and log record."""
    from models.insertion_policy import true_flexibility

    venv = _eval_venv(theta, Flexibility.GIVEN, episodes, seed, ring_radius_m, num_envs, None, layout)
    venv.reset()
    obs = venv.skip(batch)
    searcher, on_step = twin_search_evaluator(model, seed, layout, plannable, config)
    searcher.batch = int(batch)
    f = true_flexibility(venv.env.scenes["materials"])
    _, _, _, infos = venv.step(searcher(obs, venv.env))
    infos = on_step(infos)
    keep = max(0, min(venv.num_envs, episodes - int(batch) * venv.num_envs))
    return {
        "success": [bool(i["success"]) for i in infos[:keep]],
        "avg_distance_cm": [float(i["avg_distance_cm"]) for i in infos[:keep]],
        "f_true_per_m": [float(x) for x in f[:keep]],
        "log": searcher.last_records[:keep],
    }


def search_log_name(layout: str, theta: str, policy_index: int) -> str:
    """The file name of the twin-search row's log of one policy (``evaluate_method``'s ``log_dir``)."""
    return f"{layout}_theta-{theta}_policy-{policy_index}.jsonl"


def cell_row(method: str, theta: str, runs: list[dict], episodes: int, ring_radius_m, layout: str) -> dict:
    """A Table II cell from one ``evaluate`` result per training seed: their mean and std."""
    sr = np.array([r["success_rate"] for r in runs])
    dist = np.array([r["avg_distance_cm"] for r in runs])
    return {
        "method": method,
        "theta": theta,
        "success_rate": float(sr.mean()),
        "success_rate_std": float(sr.std()),
        "avg_distance_cm": float(dist.mean()),
        "avg_distance_cm_std": float(dist.std()),
        "seeds": len(runs),
        "episodes": episodes,
        "ring_radius_m": ring_radius_m,
        "layout": layout,
    }


def evaluate_method(
    method: str,
    policies: dict,
    theta: str,
    episodes: int,
    seed: int,
    ring_radius_m: float = 0.01,
    angle_range_rad=None,
    layout: str = "arm",
    plannable=None,
    search_config=None,
    log_dir=None,
) -> dict:
    """One Table II cell: mean and std over the training seeds of ``policies[(theta, trained_with(method))]``.

    ``plannable``, ``search_config`` and ``log_dir`` (a folder for one JSONL log per seed) are the
    twin search's (``SEARCH_METHOD``)."""
    from models.visual_baselines import visual_baseline_actions

    if method not in ALL_METHODS:
        raise ValueError(f"method {method!r}: choose one of {ALL_METHODS}")
    policies = {(t, Flexibility.parse(f)): models for (t, f), models in policies.items()}
    kw = dict(ring_radius_m=ring_radius_m, angle_range_rad=angle_range_rad, layout=layout)
    if method == SEARCH_METHOD:
        import pathlib

        models = policies.get((theta, Flexibility.GIVEN), [])
        if not models:
            raise ValueError(f"{method} at theta {theta}: no policy trained with flex 'true' was given")
        runs = []
        for k, m in enumerate(models):
            log = None if log_dir is None else pathlib.Path(log_dir) / search_log_name(layout, theta, k)
            searcher, on_step = twin_search_evaluator(m, seed, layout, plannable, search_config, log)
            runs.append(evaluate(m, theta, Flexibility.GIVEN, episodes, seed, policy=searcher, on_step=on_step, **kw))
    elif method.startswith("VB"):
        with_f = method == "VB w/ f"
        runs = [
            evaluate(
                None,
                theta,
                Flexibility.GIVEN if with_f else Flexibility.NONE,
                episodes,
                seed,
                policy=lambda obs, env: visual_baseline_actions(env, with_f, env.primitive),
                **kw,
            )
        ]
    else:
        shown = METHOD_FLEXIBILITY[method]
        models = policies.get((theta, shown.trained), [])
        if not models:
            raise ValueError(
                f"{method} at theta {theta}: no policy trained with flex {shown.trained.record_word!r} was given"
            )
        runs = [evaluate(m, theta, shown, episodes, seed, **kw) for m in models]
    return cell_row(method, theta, runs, episodes, ring_radius_m, layout)


def table_markdown(rows: list[dict]) -> str:
    """Table II in the paper's layout: methods as columns, success rate and distance per theta."""

    def cell(row, key, scale, fmt):
        value = f"{scale * row[key]:{fmt}}"
        return value + (f" ± {scale * row[key + '_std']:{fmt}}" if row["seeds"] > 1 else "")

    methods = [m for m in ALL_METHODS if any(r["method"] == m for r in rows)]
    lines = ["| theta | metric | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for theta in ("rand", "fix"):
        by_method = {r["method"]: r for r in rows if r["theta"] == theta}
        if not by_method:
            continue
        for key, label, scale, fmt in (
            ("success_rate", "success rate (%)", 100.0, ".0f"),
            ("avg_distance_cm", "avg. distance (cm)", 1.0, ".2f"),
        ):
            cells = [cell(by_method[m], key, scale, fmt) if m in by_method else "" for m in methods]
            lines.append(f"| {theta} θ | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def angle_rows(policies: dict, episodes: int, seed: int, methods=METHODS, layout: str = "arm") -> list[dict]:
    """Rand-theta methods evaluated on the low, mid and high ring-angle ranges."""
    rows = []
    for name, bounds in ANGLE_RANGES_RAD.items():
        for method in methods:
            row = evaluate_method(method, policies, "rand", episodes, seed, angle_range_rad=bounds, layout=layout)
            rows.append({**row, "angle_range": name, "angle_range_rad": list(bounds)})
    return rows


def plot_angles(rows: list[dict], path) -> None:
    """Grouped bars of success rate per angle range and method (the paper's angle figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ranges = list(ANGLE_RANGES_RAD)
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    for k, method in enumerate(methods):
        cells = [next(r for r in rows if r["method"] == method and r["angle_range"] == a) for a in ranges]
        ax.bar(
            np.arange(len(ranges)) + (k - (len(methods) - 1) / 2) * width,
            [100 * c["success_rate"] for c in cells],
            width,
            yerr=[100 * c["success_rate_std"] for c in cells],
            label=method,
            capsize=2,
        )
    ax.set_xticks(
        np.arange(len(ranges)),
        [f"{a}\n[{ANGLE_RANGES_RAD[a][0] / np.pi:.2g}π, {ANGLE_RANGES_RAD[a][1] / np.pi:.2g}π]" for a in ranges],
    )
    layout = rows[0].get("layout", "arm") if rows else "arm"
    ax.set(
        ylabel="success rate [%]", ylim=(0, 100), title=f"rand θ policies by ring angle (1 cm ring, {layout} layout)"
    )
    ax.legend(fontsize=7, ncol=len(methods), loc="upper center", bbox_to_anchor=(0.5, -0.22))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
