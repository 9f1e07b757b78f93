"""`dlo policy train|export|eval|angles|ceiling|library|reach`: SAC on the insertion task and Table II.

Implementations live in models.policy_train / models.policy_eval / models.insertion_policy /
models.policy_ceiling and workbench.policy_reach.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from workbench.cli._shared import at_least, command, group
from workbench.cluster import add_ray_arguments, connect_from_args


def register(sub) -> None:
    policy_sub = group(sub, "policy", "SAC insertion policies: train and evaluate")
    command(
        policy_sub,
        "train",
        add_arguments_train,
        run_train,
        "train SAC on the insertion task (progress bar, TensorBoard, curve)",
    )
    command(
        policy_sub,
        "export",
        add_arguments_export,
        run_export,
        "write the small actor-only file of a trained SAC (what ships and what eval loads)",
    )
    command(
        policy_sub,
        "eval",
        add_arguments_eval,
        run_eval,
        "Table II: success rate and average distance of the policies and baselines",
    )
    command(
        policy_sub,
        "angles",
        add_arguments_angles,
        run_angles,
        "the ring-angle figure: rand-theta methods on low, mid and high angles",
    )
    command(
        policy_sub,
        "ceiling",
        add_arguments_ceiling,
        run_ceiling,
        "how many scenes of a flexibility band any hand-built primitive inserts, per ring angle",
    )
    command(
        policy_sub,
        "library",
        add_arguments_library,
        run_library,
        "the twin search's library: primitives that inserted development scenes, from twin-search logs",
    )
    command(
        policy_sub,
        "reach",
        add_arguments_reach,
        run_reach,
        "how many of a policy's primitives the bridge's planner accepts on the arm, refusals by kind",
    )


LAYOUT_HELP = (
    "task layout: arm (default; every primitive one a Franka can make: grasped from above, a quarter "
    "turn of the hand, stopping 2 cm before the ring) or paper (SoftGym's picker as the paper uses "
    "it: up to the ring's entry face, no arm)"
)


def _layout_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--layout", choices=["arm", "paper"], default="arm", help=LAYOUT_HELP)


TRAIN_FLAGS = (
    ("--seed", "seed", None),
    ("--episodes", "episodes", "training episodes (one primitive each)"),
    ("--envs", "num_envs", "scenes simulated per batched step"),
    (
        "--updates-per-episode",
        "updates_per_episode",
        "SAC gradient steps per collected episode (1 = SB3's default ratio per transition)",
    ),
    ("--eval-every", "eval_every_episodes", "episodes between evaluations"),
    ("--eval-episodes", "eval_episodes", None),
    ("--out", "out_dir", "output folder (model, TensorBoard logs, curve)"),
    ("--device", "device", "cpu or cuda:N: simulates the scenes (Warp) and holds SB3's networks (torch) there"),
)
"""`dlo policy train`'s flags for ``models.policy_train.TrainConfig`` fields: (flag, field, help); each
default and type is the field's, so the flags carry no numbers of their own."""


def _flag_dest(flag: str) -> str:
    return flag[2:].replace("-", "_")


def add_arguments_train(p: argparse.ArgumentParser) -> None:
    from models.policy_train import TrainConfig
    from sim.env import Flexibility

    defaults = TrainConfig()
    _layout_argument(p)
    p.add_argument(
        "--theta", choices=["fix", "rand"], default=defaults.theta, help="ring angle pi/2 or random in [0, 3pi/4]"
    )
    p.add_argument(
        "--flex",
        choices=[f.flag_word for f in (Flexibility.GIVEN, Flexibility.NONE)],
        default=defaults.flex.flag_word,
        help="observe the flexibility f",
    )
    for flag, field, help_text in TRAIN_FLAGS:
        value = getattr(defaults, field)
        p.add_argument(flag, type=None if isinstance(value, str) else type(value), default=value, help=help_text)
    p.add_argument(
        "--export",
        metavar="PATH",
        nargs="?",
        const="",
        help="also write the small actor-only file the workbench and `dlo policy eval` load to PATH",
    )
    p.add_argument(
        "--ship",
        action="store_true",
        help="export to static/models/policies/LAYOUT_theta-*_flex-*_seed-*.pt instead, replacing the shipped "
        "policy the workbench and `dlo policy eval` load (as `dlo reproduce --ship`)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _export_target(out: str | None, ship: bool, shipped: str, out_flag: str) -> pathlib.Path:
    """Where an export goes: ``out``, or the shipped file with ``ship``; never static/ by default."""
    if out and ship:
        raise ValueError(f"give {out_flag} PATH or --ship, not both")
    if not out and not ship:
        raise ValueError(
            f"give {out_flag} PATH.pt to write the exported policy there, or --ship to replace the shipped {shipped}"
        )
    return pathlib.Path(out) if out else pathlib.Path(shipped)


def run_train(args) -> int:
    from tqdm import tqdm

    from models.insertion_policy import export_policy, load_policy, shipped_policy_path
    from models.policy_train import TrainConfig, train

    config = TrainConfig(
        layout=args.layout,
        theta=args.theta,
        flex=args.flex,
        **{field: getattr(args, _flag_dest(flag)) for flag, field, _ in TRAIN_FLAGS},
    )
    export = None
    if args.export is not None or args.ship:  # checked before hours of training, not after
        export = _export_target(
            args.export,
            args.ship,
            str(shipped_policy_path(config.theta, config.flex, config.seed, layout=config.layout)),
            "--export",
        )
    with tqdm(total=args.episodes, desc="SAC episodes", disable=args.json) as bar:
        result = train(config, progress=lambda k: bar.update(k - bar.n))
    model = result.pop("model")
    if export is not None:  # the best validation checkpoint (models.policy_train.best_checkpoint)
        if "best_episodes" in result:  # the run evaluated: ship its best checkpoint, not the last
            model = load_policy(pathlib.Path(result["out_dir"]) / "best.zip")
        result["exported"] = str(
            export_policy(
                model,
                export,
                {
                    "layout": config.layout,
                    "theta": config.theta,
                    "flex": config.flex.record_word,
                    "seed": config.seed,
                    "episodes": config.episodes,
                    "episodes_selected": result.get("best_episodes"),
                },
            )
        )
    if args.json:
        print(json.dumps(result))
    else:
        for h in result["history"]:
            print(
                f"{h['episodes_trained']:7d} episodes: success {100 * h['success_rate']:5.1f} %, "
                f"avg. distance {h['avg_distance_cm']:6.2f} cm"
            )
        t = result["time_s"]
        print(
            f"{result['wall_s']:.1f} s on {config.device}: simulation {t['simulation']:.1f} s, validation "
            f"{t['evaluation']:.1f} s, gradient steps and the rest {t['gradient_steps_and_rest']:.1f} s"
        )
        print(f"model, logs and training_curve.png in {result['out_dir']}")
    return 0


def add_arguments_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="a final.zip / checkpoint_*.zip written by `dlo policy train`")
    p.add_argument("--out", help="output .pt")
    p.add_argument(
        "--ship",
        action="store_true",
        help="write to static/models/policies/LAYOUT_theta-*_flex-*_seed-*.pt for the run's setting and seed "
        "instead, replacing the shipped policy (as `dlo reproduce --ship`)",
    )
    p.add_argument(
        "--best",
        action="store_true",
        help="export the run's best validation checkpoint instead (what `policy train --export` writes)",
    )


def run_export(args) -> int:
    from models.insertion_policy import export_policy, load_policy, shipped_policy_path
    from models.policy_train import best_checkpoint

    path, selected = pathlib.Path(args.model), {}
    if path.suffix == ".pt":
        raise ValueError(
            f"{path} is already an exported policy (.pt); export takes an SB3 run's final.zip or "
            "checkpoint_N.zip, or the run's folder with --best"
        )
    if args.best:
        path, entry = best_checkpoint(path if path.is_dir() else path.parent)
        selected = {"episodes_selected": entry["episodes_trained"]}
    model = load_policy(path)
    try:
        config = json.loads((path.parent / "history.json").read_text())["config"]
    except (OSError, KeyError, ValueError, RecursionError) as exc:
        if not args.out:
            raise ValueError(
                f"{path.parent}/history.json names the run's setting; without it give --out ({exc})"
            ) from exc
        config = {}
    layout = config.get("layout", "arm")  # runs from before the paper layout are arm runs
    shipped = (
        "static/models/policies/LAYOUT_theta-*_flex-*_seed-*.pt"
        if not config
        else str(shipped_policy_path(config["theta"], config["flex"], config["seed"], layout=layout))
    )
    out = _export_target(args.out, args.ship, shipped, "--out")
    meta = {"layout": layout, **{k: config[k] for k in ("theta", "flex", "seed", "episodes") if k in config}}
    print(export_policy(model, out, {**meta, **selected}))
    return 0


def _eval_arguments(p: argparse.ArgumentParser) -> None:
    _layout_argument(p)
    p.add_argument(
        "--policies",
        default=None,
        metavar="DIR",
        help="folder of exported policies (default: the shipped static/models/policies)",
    )
    p.add_argument("--seeds", default="0,1,2", help="training seeds to average (comma-separated)")
    p.add_argument("--episodes", type=at_least(1), default=512, help="evaluation episodes per policy")
    p.add_argument("--seed", type=int, default=12345, help="seed of the evaluation scenes")
    p.add_argument("--json", action="store_true")


def add_arguments_eval(p: argparse.ArgumentParser) -> None:
    from sim.env import Flexibility

    _eval_arguments(p)
    p.add_argument(
        "--model",
        action="append",
        metavar="PATH",
        help="evaluate only these checkpoint(s) (.zip or .pt; repeat for seeds) with --theta/--flex",
    )
    p.add_argument("--baseline", choices=["vb-wo-f", "vb-w-f"], help="evaluate only one visual baseline")
    p.add_argument("--theta", choices=["fix", "rand"], default=None, help="only this theta setting")
    p.add_argument(
        "--flex",
        choices=[f.flag_word for f in Flexibility],
        default=Flexibility.GIVEN.flag_word,
        help="with --model: flexibility shown to the policy (random = the Random f baseline)",
    )
    p.add_argument("--ring-radius", type=float, default=0.01, help="ring inner radius [m] (paper: 1 cm)")
    p.add_argument(
        "--by-flex",
        type=at_least(1),
        metavar="BINS",
        default=0,
        help="with one --model: success per quantile bin of the scenes' true f (where it fails)",
    )
    p.add_argument(
        "--table",
        default=None,
        help="where the full Table II markdown goes (default runs/table_ii.md; runs/table_ii_paper.md "
        "with --layout paper)",
    )
    p.add_argument(
        "--method",
        choices=["twin-search"],
        default=None,
        help="only the row 'Ours w/ f + twin search' (models.twin_search), for the --model(s) given or "
        "the shipped w/ f policies; with --by-flex BINS per fifth of f. About a second of rollouts "
        "per hard scene on an idle 2-core machine",
    )
    p.add_argument(
        "--search",
        action="store_true",
        help="add the row 'Ours w/ f + twin search' to the full table (not by default: it costs about "
        "30-60 min of a 2-core machine per policy at 512 episodes)",
    )
    p.add_argument(
        "--search-log",
        default="runs/twin_search",
        metavar="DIR",
        help="where the twin search writes one JSON line per scene as the batches come",
    )
    p.add_argument(
        "--from-log",
        metavar="JSONL",
        action="append",
        default=None,
        help="with --method twin-search: summarise a twin-search log (of a run still going or done) "
        "instead of running: success so far, per bin of --by-flex (default 5) of the full "
        "--episodes scenes' f; given twice or more (logs of one evaluation, e.g. the three seeds' "
        "policies): each one's and the union's inserted scenes (what a search from any of them found)",
    )
    add_ray_arguments(
        p,
        "the full table's cells (a method at a theta, its seeds in one task), or with --method twin-search "
        "one task per policy and batch of 64 scenes",
    )
    p.add_argument(
        "--library",
        default="shipped",
        metavar="PATH",
        help="with the twin search: primitives that inserted development scenes, proposed beside the "
        "policy's (models.search_library): shipped (default: the policy's own "
        "static/models/search_library/<policy file stem>.npz, else <layout>.npz, where one ships), none, "
        "or a file from `dlo policy library`",
    )
    p.add_argument(
        "--workers",
        type=at_least(1),
        default=None,
        metavar="N",
        help="with --method twin-search: run its tasks (one per policy and batch of 64 scenes) as N "
        "processes of this machine, no Ray needed (one core each); the same outcomes and log as one process",
    )


def shipped_paths(folder, seeds: list[int], settings=None, layout: str = "arm") -> dict:
    """{(theta, flexibility trained with): [file per seed]} of one task layout's exported policies in
    ``folder`` (default: the shipped one), for ``settings`` (default: all four,
    ``models.insertion_policy.SETTINGS``); missing ones are skipped."""
    from models.insertion_policy import SETTINGS, SHIPPED_POLICY_DIR, shipped_policy_path

    paths = {}
    for theta, flex in settings or SETTINGS:
        for seed in seeds:
            path = shipped_policy_path(theta, flex, seed, folder or SHIPPED_POLICY_DIR, layout=layout)
            if path.is_file():
                paths.setdefault((theta, flex), []).append(path)
    return paths


def load_shipped(folder, seeds: list[int], settings=None, layout: str = "arm") -> dict:
    """``shipped_paths``'s policies, loaded: {(theta, flexibility trained with): [policy per seed]}."""
    return load_paths(shipped_paths(folder, seeds, settings, layout), layout)


def load_paths(paths: dict, layout: str) -> dict:
    """{key: [file, ...]} -> {key: [policy, ...]}, each checked to be of ``layout``."""
    from models.insertion_policy import load_policy

    return {key: [load_policy(path, expect_layout=layout) for path in files] for key, files in paths.items()}


def _print_rows(rows: list[dict], as_json: bool, extra: dict | None = None) -> None:
    if as_json:
        print(json.dumps({"rows": rows, **(extra or {})}))
        return
    for r in rows:
        std = f" +- {100 * r['success_rate_std']:.1f}" if r["seeds"] > 1 else ""
        angle = f" [{r['angle_range']}]" if "angle_range" in r else ""
        print(
            f"{r['method']:10s} {r['theta']:4s}{angle}: success {100 * r['success_rate']:5.1f}{std} %, "
            f"avg. distance {r['avg_distance_cm']:6.2f} cm ({r['seeds']} seed(s), {r['episodes']} episodes)"
        )


def _print_by_flex(models, thetas, flex, args, search: bool = False, cluster=None, config=None) -> int:
    from models.policy_eval import flexibility_bins, success_by_flexibility, twin_search_evaluator

    rows = []
    for t in thetas:
        policy = on_step = None
        log = pathlib.Path(args.search_log) / f"{args.layout}_theta-{t}_by-flex.jsonl" if search else None
        if cluster is not None:  # the twin search, one task per batch (Ray or local processes)
            from workbench.search_eval import run_search_eval

            (run,) = run_search_eval(
                cluster, args.model, t, args.episodes, args.seed, args.layout, args.ring_radius, [log], config
            )
            bins = flexibility_bins(run["f_true_per_m"], run["success"], args.by_flex)
        else:
            if search:
                from workbench.policy_reach import arm_plannable

                policy, on_step = twin_search_evaluator(
                    models[0], args.seed, args.layout, arm_plannable(args.layout), config, log_path=log
                )
            bins = success_by_flexibility(
                models[0],
                t,
                flex,
                args.episodes,
                args.seed,
                args.by_flex,
                args.ring_radius,
                layout=args.layout,
                policy=policy,
                on_step=on_step,
            )
        rows += [
            {"theta": t, "layout": args.layout, **({"method": "Ours w/ f + twin search"} if search else {}), **r}
            for r in bins
        ]
    # the bins partition the evaluation's scenes: their weighted mean is the row's success rate
    overall = {
        t: sum(r["success_rate"] * r["episodes"] for r in rows if r["theta"] == t)
        / sum(r["episodes"] for r in rows if r["theta"] == t)
        for t in thetas
    }
    if args.json:
        print(json.dumps({"by_flexibility": rows, "success_rate": overall}))
    else:
        for r in rows:
            print(
                f"{r['theta']:4s} f {r['f_min_per_m']:7.2f} .. {r['f_max_per_m']:7.2f} 1/m: "
                f"success {100 * r['success_rate']:5.1f} % ({r['episodes']} episodes)"
            )
        for t, v in overall.items():
            print(f"{t:4s} all: success {100 * v:5.1f} %")
    return 0


def _run_search_row(args, thetas) -> int:
    from models.insertion_policy import PolicyLoadError, load_policy
    from models.policy_eval import SEARCH_METHOD, evaluate_method
    from models.search_library import LibraryError
    from sim.env import Flexibility
    from workbench.policy_reach import arm_plannable

    given = Flexibility.GIVEN
    try:
        if args.model:
            models = [load_policy(p, expect_flexibility=True, expect_layout=args.layout) for p in args.model]
            policies = {(t, given): models for t in thetas}
            paths = {t: list(args.model) for t in thetas}
        else:
            seeds = [int(s) for s in args.seeds.split(",")]
            found = shipped_paths(args.policies, seeds, [(t, given) for t in thetas], layout=args.layout)
            policies = load_paths(found, args.layout)
            paths = {t: found.get((t, given), []) for t in thetas}
        config = _search_config(args)
    except (PolicyLoadError, LibraryError) as exc:
        print(f"dlo policy eval: error: {exc}", file=sys.stderr)
        return 2
    cluster = _search_pool(args)
    if args.by_flex:
        if args.by_flex < 1 or not args.model or len(args.model) != 1:
            print(
                f"dlo policy eval: error: --by-flex BINS needs BINS >= 1 (got {args.by_flex}) and exactly one "
                "--model PATH",
                file=sys.stderr,
            )
            return 2
        return _print_by_flex(
            policies[(thetas[0], given)], thetas, given, args, search=True, cluster=cluster, config=config
        )
    if cluster is not None:
        rows = [_search_row_on(cluster, paths[t], t, args, config) for t in thetas if paths[t]]
    else:
        plannable = arm_plannable(args.layout)
        rows = [
            evaluate_method(
                SEARCH_METHOD,
                policies,
                t,
                args.episodes,
                args.seed,
                args.ring_radius,
                layout=args.layout,
                plannable=plannable,
                search_config=config,
                log_dir=args.search_log,
            )
            for t in thetas
            if (t, given) in policies
        ]
    _print_rows(rows, args.json)
    return 0


def _search_pool(args):
    """Where the twin-search row's tasks run: Ray (--ray), N local processes (--workers) or, with
    neither, None (this process, batch after batch)."""
    if args.workers:
        from workbench.local_pool import LocalPool

        return LocalPool(args.workers)
    return connect_from_args(args, "policy eval")


def _search_config(args):
    """The twin search's SearchConfig of the CLI's options; LibraryError if --library is unusable
    (checked here, before any task starts)."""
    import dataclasses

    from models import search_library
    from models.twin_search import SearchConfig

    spec = args.library if args.library in ("shipped", "none") else str(pathlib.Path(args.library).resolve())
    for model in args.model or [None]:  # each policy's own shipped library, or the file given
        search_library.resolve(spec, args.layout, None if model is None else pathlib.Path(model).name)
    return dataclasses.replace(SearchConfig(), library=spec)


def _search_row_on(cluster, paths, theta: str, args, config=None) -> dict:
    """The twin-search row at one theta from one Ray task per (policy, batch), logged where the local
    run logs (``models.policy_eval.evaluate_method``)."""
    import numpy as np

    from models.policy_eval import SEARCH_METHOD, cell_row, search_log_name
    from workbench.search_eval import run_search_eval

    logs = [pathlib.Path(args.search_log) / search_log_name(args.layout, theta, k) for k in range(len(paths))]
    runs = run_search_eval(cluster, paths, theta, args.episodes, args.seed, args.layout, args.ring_radius, logs, config)
    runs = [{"success_rate": np.mean(r["success"]), "avg_distance_cm": np.mean(r["avg_distance_cm"])} for r in runs]
    return cell_row(SEARCH_METHOD, theta, runs, args.episodes, args.ring_radius, args.layout)


def _eval_option_refusal(args) -> str:
    """What is wrong with the combination of --ray / --workers and the rest ("" when nothing)."""
    if (
        args.ray is not None
        and args.method != "twin-search"
        and (args.search or args.model or args.baseline or args.by_flex)
    ):
        return (
            "--ray runs the full table of the paper's columns, or with --method twin-search the twin-search "
            "row (one task per batch); --search, --model, --baseline and --by-flex without --method "
            "twin-search run without it"
        )
    if args.from_log and args.method != "twin-search":
        return "--from-log summarises a twin-search log: give it with --method twin-search"
    if args.workers and (args.method != "twin-search" or args.ray is not None or args.workers < 1):
        return (
            "--workers N (N >= 1) runs the twin-search row's tasks as local processes: give it with "
            "--method twin-search and without --ray"
        )
    return ""


def run_eval(args) -> int:
    from models.insertion_policy import PolicyLoadError, load_policy
    from models.policy_eval import (
        METHOD_FLEXIBILITY,
        METHODS,
        SEARCH_METHOD,
        evaluate_method,
        table_markdown,
        trained_with,
    )
    from sim.env import Flexibility

    thetas = [args.theta] if args.theta else ["rand", "fix"]
    refusal = _eval_option_refusal(args)
    if refusal:
        print(f"dlo policy eval: error: {refusal}", file=sys.stderr)
        return 2
    if args.method == "twin-search" and args.from_log:
        from models.twin_search import log_by_flexibility, union_of_logs

        summary = log_by_flexibility if len(args.from_log) == 1 else union_of_logs
        logs = args.from_log[0] if len(args.from_log) == 1 else args.from_log
        print(json.dumps(summary(logs, thetas[0], args.episodes, args.seed, args.by_flex or 5, args.ring_radius)))
        return 0
    if args.method == "twin-search":
        return _run_search_row(args, thetas)
    if args.by_flex and (args.by_flex < 1 or not args.model or len(args.model) != 1):
        print(
            f"dlo policy eval: error: --by-flex BINS needs BINS >= 1 (got {args.by_flex}) and exactly one --model PATH",
            file=sys.stderr,
        )
        return 2
    if args.baseline:
        method = "VB w/ f" if args.baseline == "vb-w-f" else "VB w/o f"
        rows = [
            evaluate_method(method, {}, t, args.episodes, args.seed, args.ring_radius, layout=args.layout)
            for t in thetas
        ]
        _print_rows(rows, args.json)
        return 0
    if args.model:
        try:
            models = [load_policy(p, expect_layout=args.layout) for p in args.model]
        except PolicyLoadError as exc:
            print(f"dlo policy eval: error: {exc}", file=sys.stderr)
            return 2
        shown = Flexibility.parse(args.flex)
        method = next(m for m, f in METHOD_FLEXIBILITY.items() if f is shown)
        if args.by_flex:
            return _print_by_flex(models, thetas, shown, args)
        rows = [
            evaluate_method(
                method, {(t, shown.trained): models}, t, args.episodes, args.seed, args.ring_radius, layout=args.layout
            )
            for t in thetas
        ]
        _print_rows(rows, args.json)
        return 0
    from tqdm import tqdm

    cluster = connect_from_args(args, "policy eval")
    seeds = [int(s) for s in args.seeds.split(",")]
    try:
        policies = load_shipped(args.policies, seeds, layout=args.layout)
    except PolicyLoadError as exc:
        print(f"dlo policy eval: error: {exc}", file=sys.stderr)
        return 2
    if not policies:
        print(
            f"dlo policy eval: error: no exported {args.layout}-layout policies found; run `dlo reproduce "
            f"--layout {args.layout}` or `dlo policy train --layout {args.layout} --export`",
            file=sys.stderr,
        )
        return 2
    methods = METHODS + ((SEARCH_METHOD,) if args.search else ())
    jobs = [(m, t) for t in thetas for m in methods if trained_with(m) is None or (t, trained_with(m)) in policies]
    plannable = config = None
    if args.search:
        from models.search_library import LibraryError
        from workbench.policy_reach import arm_plannable

        try:
            config = _search_config(args)
        except LibraryError as exc:
            print(f"dlo policy eval: error: {exc}", file=sys.stderr)
            return 2
        plannable = arm_plannable(args.layout)
    if cluster is not None:
        rows = _eval_on_cluster(cluster, jobs, seeds, args)
    else:
        rows = [
            evaluate_method(
                method,
                policies,
                theta,
                args.episodes,
                args.seed,
                args.ring_radius,
                layout=args.layout,
                plannable=plannable,
                search_config=config,
                log_dir=args.search_log,
            )
            for method, theta in tqdm(jobs, desc="Table II", disable=args.json)
        ]
    table = pathlib.Path(
        args.table or ("runs/table_ii.md" if args.layout == "arm" else f"runs/table_ii_{args.layout}.md")
    )
    table.parent.mkdir(parents=True, exist_ok=True)
    table.write_text(table_markdown(rows))
    _print_rows(rows, args.json, {"table_markdown": str(table)})
    if not args.json:
        print(f"Table II written to {table}")
    return 0


def _eval_on_cluster(cluster, jobs: list[tuple[str, str]], seeds: list[int], args) -> list[dict]:
    """Table II's (method, theta) cells as Ray tasks, rows in ``jobs``' order; each task gets the
    bytes of the policy files it evaluates (a node has none of the driver's files)."""
    from models.insertion_policy import SHIPPED_POLICY_DIR, shipped_policy_path
    from models.policy_eval import trained_with
    from workbench.cluster import Task

    folder = args.policies or SHIPPED_POLICY_DIR

    def files(method: str, theta: str) -> dict:
        flex = trained_with(method)
        paths = [] if flex is None else [shipped_policy_path(theta, flex, s, folder, layout=args.layout) for s in seeds]
        return {p.name: p.read_bytes() for p in paths if p.is_file()}

    options = (seeds, args.episodes, args.seed, args.ring_radius, args.layout)
    tasks = [Task(f"{m} theta-{t}", evaluate_cell, (m, t, files(m, t), *options)) for m, t in jobs]
    return cluster.run(tasks, "Table II", quiet=args.json)


def evaluate_cell(
    method: str, theta: str, files: dict, seeds, episodes: int, seed: int, ring_radius_m: float, layout: str
) -> dict:
    """One Table II cell on a Ray worker, from its policies' bytes: the row the local loop computes
    (``load_shipped`` reads them in the same seed order)."""
    import tempfile

    from models.policy_eval import evaluate_method, trained_with

    with tempfile.TemporaryDirectory(prefix="dlo-eval-") as tmp:
        for name, data in files.items():
            (pathlib.Path(tmp) / name).write_bytes(data)
        flex = trained_with(method)
        policies = {} if flex is None else load_shipped(tmp, seeds, [(theta, flex)], layout=layout)
    return evaluate_method(method, policies, theta, episodes, seed, ring_radius_m, layout=layout)


def add_arguments_angles(p: argparse.ArgumentParser) -> None:
    _eval_arguments(p)
    p.set_defaults(episodes=256)
    p.add_argument("--out", default="runs/policy_angles.png", help="figure path (a .json with the rows goes beside it)")


def run_angles(args) -> int:
    from models.policy_eval import angle_rows, plot_angles
    from sim.env import Flexibility

    seeds = [int(s) for s in args.seeds.split(",")]
    policies = load_shipped(
        args.policies, seeds, [("rand", Flexibility.GIVEN), ("rand", Flexibility.NONE)], layout=args.layout
    )
    if len(policies) < 2:
        print(
            "dlo policy angles: error: needs the exported rand-theta policies with and without f; run "
            "`dlo reproduce` or `dlo policy train --theta rand --export`",
            file=sys.stderr,
        )
        return 2
    rows = angle_rows(policies, args.episodes, args.seed, layout=args.layout)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_angles(rows, out)
    out.with_suffix(".json").write_text(json.dumps({"rows": rows}, indent=1))
    _print_rows(rows, args.json, {"figure": str(out)})
    return 0


def add_arguments_ceiling(p: argparse.ArgumentParser) -> None:
    p.add_argument("--theta", choices=["fix", "rand"], default="rand")
    p.add_argument("--scenes", type=at_least(1), default=512, help="scenes sampled before the band is cut out")
    p.add_argument("--seed", type=int, default=12345, help="seed of the scenes (Table II's by default)")
    p.add_argument(
        "--band", default="0.8,1.0", help="quantiles of the scenes' true f to keep (default: the floppiest fifth)"
    )
    p.add_argument("--model", metavar="PATH", help="also run this policy (trained with f) on the same scenes")
    p.add_argument(
        "--random-actions",
        type=at_least(0),
        default=64,
        help="uniformly random actions also tried on every scene (0: the hand-built family only)",
    )
    p.add_argument("--ring-radius", type=float, default=0.01, help="ring inner radius [m] (paper: 1 cm)")
    p.add_argument(
        "--oracle-iterations",
        type=int,
        default=0,
        help="also search each true scene (perfect knowledge) by this many cross-entropy iterations, "
        "from the best primitive tried on it, the policy's included (0: off; 4 with --oracle-population 32 "
        "is 128 rollouts per scene)",
    )
    p.add_argument("--oracle-population", type=int, default=32, help="oracle search candidates per iteration")
    p.add_argument(
        "--twin-search",
        action="store_true",
        help="also run the twin search (with --model) as Table II does: noisy looks, the arm's planner, "
        "the choice judged on the true scene (about 5-20 s per floppy scene here)",
    )
    p.add_argument(
        "--search-set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="with --twin-search: a models.twin_search.SearchConfig field other than its default, e.g. "
        "deepen_rounds=3 (repeat for several)",
    )
    p.add_argument("--limit", type=int, default=None, help="only the band's first LIMIT scenes")
    p.add_argument("--json", action="store_true")


def search_config_from(settings: list[str]):
    """A SearchConfig with FIELD=VALUE overrides (each parsed as its field's type); ValueError names
    a bad one and the fields there are."""
    import dataclasses

    from models.twin_search import SearchConfig

    fields = {f.name: f for f in dataclasses.fields(SearchConfig)}
    changes = {}
    for item in settings:
        name, sep, value = item.partition("=")
        if not sep or name not in fields:
            raise ValueError(f"--search-set {item!r}: give FIELD=VALUE with FIELD one of {', '.join(fields)}")
        kind = type(getattr(SearchConfig(), name))
        try:
            changes[name] = kind(value)
        except ValueError as exc:
            raise ValueError(f"--search-set {item!r}: {name} takes a {kind.__name__}") from exc
    return dataclasses.replace(SearchConfig(), **changes)


def run_ceiling(args) -> int:
    from tqdm import tqdm

    from models.insertion_policy import PolicyLoadError, load_policy
    from models.policy_ceiling import ceiling

    try:
        band = tuple(float(x) for x in args.band.split(","))
        if len(band) != 2:
            raise ValueError
    except ValueError:
        print(f"dlo policy ceiling: error: --band {args.band!r}: give two quantiles, e.g. 0.8,1.0", file=sys.stderr)
        return 2
    model = search = None
    if args.twin_search and not args.model:
        print("dlo policy ceiling: error: --twin-search starts from a policy: give --model PATH", file=sys.stderr)
        return 2
    try:
        config = search_config_from(args.search_set)
        if args.model:
            model = load_policy(args.model, expect_flexibility=True, expect_layout="arm")  # the arm's task
        if args.twin_search:
            from models import search_library

            search_library.resolve(config.library, "arm")  # an unusable library: refused here, no traceback
    except (ValueError, PolicyLoadError) as exc:  # LibraryError is a ValueError
        print(f"dlo policy ceiling: error: {exc}", file=sys.stderr)
        return 2
    if args.twin_search:
        from models.twin_search import TwinSearch
        from workbench.policy_reach import arm_plannable

        search = TwinSearch(model, config, plannable=arm_plannable("arm"))
    with (
        tqdm(total=1, desc="primitives", disable=args.json) as bar,
        tqdm(total=1, desc="twin search rollouts", disable=args.json or search is None) as search_bar,
    ):

        def progress(done, total):
            bar.total = total
            bar.update(done - bar.n)

        def search_progress(done, total, stage):
            search_bar.total = total
            search_bar.set_postfix_str(stage)
            search_bar.update(done - search_bar.n)

        try:
            result = ceiling(
                args.theta,
                args.scenes,
                args.seed,
                band,
                args.ring_radius,
                model,
                args.random_actions,
                progress=progress,
                oracle_iterations=args.oracle_iterations,
                oracle_population=args.oracle_population,
                search=search,
                limit=args.limit,
                search_progress=search_progress,
            )
        except ValueError as exc:
            print(f"dlo policy ceiling: error: {exc}", file=sys.stderr)
            return 2
    if search is not None:
        import dataclasses

        result["search_config"] = dataclasses.asdict(search.cfg)
    if args.json:
        print(json.dumps(result))
        return 0
    lo, hi = result["f_range_per_m"]
    print(
        f"theta {result['theta']}, f {lo:.1f} .. {hi:.1f} 1/m (quantiles {args.band}); tried per scene: "
        f"{result['family_size']} hand-built primitives and {result['random_actions']} random actions"
    )
    for r in result["rows"]:
        extra = (
            (
                f", policy {100 * r['policy_success_rate']:5.1f} %, any of these "
                f"{100 * r['policy_or_tried_success_rate']:5.1f} %"
            )
            if "policy_success_rate" in r
            else ""
        )
        if "twin_search_success_rate" in r:
            extra += (
                f", twin search {100 * r['twin_search_success_rate']:5.1f} % "
                f"(predicted {100 * r['twin_search_predicted_success']:4.1f} %)"
            )
        if "oracle_success_rate" in r:
            extra += (
                f", oracle search {100 * r['oracle_success_rate']:5.1f} %, anything "
                f"{100 * r['anything_success_rate']:5.1f} %"
            )
        print(
            f"  {r['angle_range']:4s} ({r['scenes']:3d} scenes): "
            f"hand-built {100 * r['any_family_success_rate']:5.1f} % ({r['distinct_family_members']:.0f} distinct), "
            f"random {100 * r['any_random_success_rate']:5.1f} %{extra}"
        )
    print(
        f"85.6 % overall needs {100 * result['band_rate_needed_for_85_6']:.0f} % in this band even if every "
        "other scene succeeded"
    )
    return 0


def add_arguments_reach(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", help="exported .pt actor or SB3 .zip (not with --uniform)")
    p.add_argument("--uniform", action="store_true", help="uniform random actions instead of a policy")
    p.add_argument("--theta", choices=("rand", "fix"), default="rand")
    p.add_argument("--scenes", type=at_least(1), default=100)
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--no-ring", action="store_true", help="plan without the ring obstacle")
    p.add_argument("--json", action="store_true")


def run_reach(args) -> int:
    from workbench.bridge.frames import default_T_base_sim
    from workbench.bridge.kinematics import Kinematics, robot_spec
    from workbench.bridge.planner import Planner
    from workbench.policy_reach import plan_all, scene_primitives

    if bool(args.uniform) == bool(args.policy):
        print("dlo policy reach: error: give --policy PATH or --uniform (one of them)", file=sys.stderr)
        return 2
    cases = scene_primitives(args.policy, args.theta, args.scenes, args.seed, args.uniform)
    ok, reasons = plan_all(cases, default_T_base_sim(), not args.no_ring, Planner(Kinematics(robot_spec("panda"))))
    result = {"planned": ok, "scenes": len(cases), "refusals": dict(reasons.most_common())}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{ok}/{len(cases)} planned")
        for reason, n in result["refusals"].items():
            print(f"  {n:4d}  {reason}")
    return 0


def add_arguments_library(p: argparse.ArgumentParser) -> None:
    _layout_argument(p)
    p.add_argument(
        "--from-log",
        metavar="JSONL",
        action="append",
        required=True,
        help="a twin-search log of development scenes (`dlo policy eval --method twin-search --seed 2027 "
        "--library none --search-log DIR`, never Table II's seed); repeat to pool several",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="PATH",
        help="where the library goes (default: static/models/search_library/<layout>.npz; a policy's own "
        "library is static/models/search_library/<policy file stem>.npz)",
    )
    p.add_argument("--json", action="store_true")


def run_library(args) -> int:
    from models.search_library import LibraryError, from_logs, shipped_library_path

    try:
        library, counts = from_logs(args.from_log, args.layout)
        out = library.save(args.out or shipped_library_path(args.layout))
    except (LibraryError, OSError, ValueError) as exc:  # a missing or foreign log, a bad line, an unwritable --out
        print(f"dlo policy library: error: {exc}", file=sys.stderr)
        return 2
    result = {"library": str(out), "entries": len(library), "layout": args.layout, **counts}
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"{len(library)} primitives that inserted ({counts['lines']} scenes in {len(args.from_log)} logs) "
            f"written to {out}"
        )
    return 0
