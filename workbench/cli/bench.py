"""``dlo bench sim|bridge|search|train|workbench``: where the speed targets are measured."""

from __future__ import annotations

import argparse
import sys

from workbench.cli._shared import (
    at_least,
    command,
    delegated,
    group,
    positive_float,
    positive_ints,
    print_json_or_table,
    warp_device_refusal,
)

LANE_WORDS = ("auto", "1", "2", "4", "8", "16", "32")
"""--lanes' values: auto, or ``sim.rope_sim.LANE_CHOICES`` (spelled here so that parsing the
command line does not import Warp)."""

SIM_HELP = "rollouts per second of the standard 3 s insertion primitive"
SIM_DESCRIPTION = (
    "Time the standard 3 s insertion rollout (40-particle rope, the seven presets spread over the "
    "environments) at several batch sizes."
)
BRIDGE_HELP = "Franka bridge: planning latency and status round trip over loopback"
BRIDGE_DESCRIPTION = "Start a sim-backend bridge on loopback and time plan requests and status round trips."
SEARCH_HELP = "twin search: seconds per decision (observation to chosen primitive)"
SEARCH_DESCRIPTION = (
    "Decide scenes one at a time with models.twin_search (the shipped rand-theta policy with f, "
    "noisy observations, the arm's planner on the chosen primitive) and report candidates, twins, "
    "rollouts and seconds per decision."
)
TRAIN_HELP = "SAC training: seconds per simulated batch and per gradient step, for K runs at once"
TRAIN_DESCRIPTION = (
    "Run K SAC training runs at once (each `dlo policy train`'s loop in its own process, as "
    "`dlo reproduce --parallel K` starts them), time a few iterations of each (one batched step of "
    "the scenes, then a gradient step per episode) and one validation, and project the "
    "reproduction's SAC stage from those rates (a projection, not a measured stage)."
)
WORKBENCH_HELP = (
    "viewer: slider-to-rope and flexibility-readout latency, 64-scene Preflight time and the scene "
    "update rate, measured in a running workbench"
)


def register(sub) -> None:
    bench_sub = group(sub, "bench", "benchmarks (speed targets are measured here)")
    command(bench_sub, "sim", add_arguments_sim, run_sim, SIM_HELP, SIM_DESCRIPTION)
    command(bench_sub, "bridge", add_arguments_bridge, run_bridge, BRIDGE_HELP, BRIDGE_DESCRIPTION)
    command(bench_sub, "search", add_arguments_search, run_search, SEARCH_HELP, SEARCH_DESCRIPTION)
    command(bench_sub, "train", add_arguments_train, run_train, TRAIN_HELP, TRAIN_DESCRIPTION)
    delegated(bench_sub, "workbench", "workbench.app.bench", WORKBENCH_HELP)


# ---- dlo bench sim ----------------------------------------------------------------------------
def add_arguments_sim(b) -> None:
    b.add_argument(
        "--envs", type=positive_ints, default=[1, 64, 1024], help="comma-separated batch sizes (default 1,64,1024)"
    )
    b.add_argument(
        "--device",
        action="append",
        default=None,
        help="Warp device, repeatable (default: cpu, plus cuda:0 when present)",
    )
    b.add_argument("--threads", type=at_least(1), default=None, help="CPU worker threads (default: all cores)")
    b.add_argument("--repeats", type=at_least(1), default=3, help="timed rollouts per configuration (best is kept)")
    b.add_argument(
        "--workload",
        choices=("standard", "insertion"),
        default="standard",
        help="standard: the 3 s reference primitive; insertion: DLOInsertionEnv scenes with "
        "seeded random actions (the contact-rich learning task)",
    )
    b.add_argument(
        "--block-dim",
        type=int,
        default=None,
        help="CUDA threads per block (default: the launch spread over every multiprocessor, "
        "sim.rope_sim.spread_block_dim); no effect on the CPU",
    )
    b.add_argument(
        "--resident",
        type=int,
        default=None,
        help="ropes in flight per launch, each advancing several environments in turn (default: "
        "every environment; for measurement: on an H100 fewer ropes in flight gave fewer rollouts/s)",
    )
    b.add_argument(
        "--lanes",
        type=_lanes,
        default=None,
        metavar="{" + ",".join(LANE_WORDS) + "}",
        help="CUDA threads per rope (default auto: sim.rope_sim.auto_lanes, as every CUDA simulation "
        "uses; the CPU always runs 1): a rope's particles and blocks are split among them, its "
        "Cholesky runs on one; with more than one, the same rollouts are also run with one lane "
        "and the largest difference is reported",
    )
    b.add_argument(
        "--max-registers",
        type=int,
        default=None,
        help="registers per CUDA thread at most (default: the compiler's, 255 on sm_90), spills to "
        "shared memory first; for measurement: the rollouts are also run with the default kernel "
        "and one lane, and the largest difference is reported",
    )
    b.add_argument("--json", action="store_true", help="print one JSON object")


def run_sim(args) -> int:
    import warp as wp
    from tqdm import tqdm

    from sim.benchmark import bench_rollouts

    wp.config.quiet = True
    wp.init()
    devices = args.device or (["cpu"] + (["cuda:0"] if wp.is_cuda_available() else []))
    envs = args.envs
    results = []
    for device in tqdm([(d, e) for d in devices for e in envs], desc="bench sim", disable=args.json):
        results.append(
            bench_rollouts(
                device[1],
                device=device[0],
                threads=args.threads,
                repeats=args.repeats,
                workload=args.workload,
                block_dim=args.block_dim,
                resident_envs=args.resident,
                lanes=args.lanes if wp.get_device(device[0]).is_cuda else 1,
                max_registers=args.max_registers,
            ).as_dict()
        )
    lines = [
        f"{'device':8s} {'envs':>6s} {'rollouts/s':>11s} {'sim s/s':>9s} {'max stretch':>11s} "
        f"{'solves/sub':>10s} {'splits/sub':>10s} {'us/solve':>8s} {'diverged':>8s} {'lanes':>5s} "
        f"{'vs ref. [m]':>13s}"
    ]
    lines += [
        f"{r['device']:8s} {r['envs']:6d} {r['rollouts_per_s']:11.1f} {r['sim_seconds_per_s']:9.1f} "
        f"{r['max_stretch_ratio']:11.4f} {r['solves_per_substep']:10.2f} {r['splits_per_substep']:10.3f} "
        f"{r['us_per_solve']:8.1f} {r['diverged']:8d} {r['lanes']:5d} "
        f"{'-' if r['reference_deviation_m'] is None else format(r['reference_deviation_m'], '.2e'):>13s}"
        for r in results
    ]
    rollout = {"standard": "standard_insertion 3 s", "insertion": "DLOInsertionEnv random actions 4 s"}
    print_json_or_table(
        {"benchmark": "sim", "workload": args.workload, "rollout": rollout[args.workload], "results": results},
        args.json,
        lines,
    )
    return 0


# ---- dlo bench bridge -------------------------------------------------------------------------
def add_arguments_bridge(br) -> None:
    br.add_argument("--plans", type=at_least(1), default=30, help="plan requests to time (default 30)")
    br.add_argument("--status", type=at_least(1), default=500, help="status round trips to time (default 500)")
    br.add_argument("--json", action="store_true", help="print one JSON object")


def run_bridge(args) -> int:
    from workbench.bridge import bench

    argv = ["--plans", str(args.plans), "--status", str(args.status)] + (["--json"] if args.json else [])
    return int(bench.main(argv) or 0)


def _lanes(text: str) -> int | None:
    """--lanes: auto (None) or a power of two up to 32."""
    if text not in LANE_WORDS:
        raise argparse.ArgumentTypeError(f"{text!r}: choose one of {', '.join(LANE_WORDS)}")
    return None if text == "auto" else int(text)


# ---- dlo bench search -------------------------------------------------------------------------
def add_arguments_search(bs) -> None:
    bs.add_argument("--scenes", type=at_least(1), default=16, help="decisions to time (default 16)")
    bs.add_argument("--seed", type=int, default=4242, help="seed of the scenes (not Table II's)")
    bs.add_argument("--theta", choices=["fix", "rand"], default="rand")
    bs.add_argument("--model", default=None, help="policy trained with f (default: the workbench's shipped one)")
    bs.add_argument("--device", default=None, help="Warp device of the twins' rollouts (default cpu; cuda:0)")
    bs.add_argument(
        "--lanes",
        type=_lanes,
        default=None,
        metavar="{" + ",".join(LANE_WORDS) + "}",
        help="CUDA threads per twin rope (default auto; more than 1 needs a CUDA --device)",
    )
    bs.add_argument("--budget-s", type=positive_float, default=None, help="time budget per decision [s] (default none)")
    bs.add_argument("--no-plan-check", action="store_true", help="skip the bridge's planner (times the search only)")
    bs.add_argument("--json", action="store_true", help="print one JSON object")


def run_search(args) -> int:
    import warp as wp

    from models.twin_search import bench

    wp.config.quiet = True
    refusal = warp_device_refusal(args.device)
    if refusal:
        print(f"dlo bench search: error: {refusal}", file=sys.stderr)
        return 2
    if (args.lanes or 1) > 1 and not wp.get_device(args.device or "cpu").is_cuda:
        print(f"dlo bench search: error: --lanes {args.lanes} needs a CUDA --device (e.g. cuda:0)", file=sys.stderr)
        return 2
    plannable = None
    if not args.no_plan_check:  # Pinocchio only when the arm's planner is asked for
        from workbench.policy_reach import arm_plannable

        plannable = arm_plannable("arm")
    from models.search_library import LibraryError

    try:
        result = bench(
            args.scenes,
            args.seed,
            args.theta,
            args.model,
            device=args.device,
            plannable=plannable,
            time_budget_s=args.budget_s,
            lanes=args.lanes,
        )
    except LibraryError as exc:  # the shipped search library is unusable: say so, no traceback
        print(f"dlo bench search: error: {exc}", file=sys.stderr)
        return 2
    lines = [
        f"{result['decisions']} decisions on {result['device']}: median {result['seconds_median']:.2f} s, "
        f"max {result['seconds_max']:.2f} s ({100 * result['searched_fraction']:.0f} % went past the screen, "
        f"their median {result['seconds_median_searched'] or 0:.2f} s); rollouts median "
        f"{result['rollouts_median']:.0f}, max {result['rollouts_max']} ({result['rollouts_per_s']:.0f}/s); "
        f"load average {result['load_average_1_5_15'][0][0]:.2f}"
    ]
    print_json_or_table(result, args.json, lines)
    return 0


# ---- dlo bench train --------------------------------------------------------------------------
def add_arguments_train(bt) -> None:
    bt.add_argument(
        "--device", default="cpu", help="where the runs compute, as `dlo policy train --device` (cpu, cuda:N)"
    )
    bt.add_argument(
        "--net-device",
        default=None,
        help="put SB3's networks here instead (e.g. cpu with --device cuda:0: scenes on the GPU, "
        "networks on the cores); default: --device",
    )
    bt.add_argument(
        "--runs", type=positive_ints, default=[1, 2], help="comma-separated numbers of runs at once (default 1,2)"
    )
    bt.add_argument("--steps", type=at_least(1), default=4, help="timed loop iterations per run (default 4)")
    bt.add_argument(
        "--envs", type=at_least(1), default=None, help="scenes per batched step (default: the reproduction's 64)"
    )
    bt.add_argument("--layout", choices=["arm", "paper"], default="arm")
    bt.add_argument(
        "--runs-total", type=at_least(1), default=12, help="runs of the projected SAC stage (default 12: one layout)"
    )
    bt.add_argument(
        "--profile",
        action="store_true",
        help="also profile one batch of updates per run with torch.profiler (the operators' table; "
        "printed for the first run, every run's in the JSON)",
    )
    bt.add_argument("--json", action="store_true", help="print one JSON object")


def run_train(args) -> int:
    from models.policy_train import TrainConfig, check_device
    from workbench.cli.reproduce import FULL

    try:
        budget = {**FULL["sac"], **({"num_envs": args.envs} if args.envs else {})}
        config = TrainConfig(**budget, layout=args.layout, device=args.device)
        check_device(config.device)
        if args.net_device:
            check_device(args.net_device)
    except ValueError as exc:
        print(f"dlo bench train: error: {exc}", file=sys.stderr)
        return 2
    rows = bench_training(
        config, args.runs, args.steps, args.net_device, args.runs_total, args.profile, quiet=args.json
    )
    lines = [
        f"SAC loop, {config.layout} layout, {config.num_envs} scenes a step, scenes on {config.device}, "
        f"networks on {rows[0]['net_device']}; projection: {args.runs_total} runs of {config.episodes:,} episodes",
        "runs at once | s per batched step | ms per update | rest s/step | updates/s (all runs) | validation s "
        "| overlap | projected SAC stage",
    ]
    for r in rows:
        lines.append(
            f"{r['runs']:>12} | {r['sim_s_per_step']:>17.3f} | {r['ms_per_update']:>13.2f} | {r['rest_s_per_step']:>11.3f} "
            f"| {r['updates_per_s_total']:>20.1f} | {r['validation_s']:>12.2f} | {r['overlap']:>7.2f} "
            f"| {r['projected_sac_stage_s'] / 60:.1f} min"
        )
    if args.profile:
        lines += [
            f"\nrun 0 of {r['runs']} at once, one batch of {config.num_envs} updates:\n{r['per_run'][0]['profile']}"
            for r in rows
        ]
    print_json_or_table({"rows": rows, "steps": args.steps}, args.json, lines)
    return 0


def bench_training(
    config, runs: list[int], steps: int, net_device: str | None, runs_total: int, profile: bool, quiet: bool
):
    """For each K in ``runs``: K runs of ``config``'s loop at once (seeds 0..K-1) in processes of
    this machine, as `dlo reproduce --parallel K` runs them; one ``summarize`` row each."""
    import tempfile

    from models.policy_train import TrainConfig
    from models.train_bench import summarize, time_training_loop
    from workbench.cluster import Task
    from workbench.local_pool import LocalPool

    rows = []
    for k in runs:
        with tempfile.TemporaryDirectory(prefix="dlo-bench-train-") as barrier:
            tasks = [
                Task(
                    f"run {s}",
                    time_training_loop,
                    (TrainConfig(**{**config.record(), "seed": s}).record(), steps, net_device, barrier, k, profile),
                )
                for s in range(k)
            ]
            per_run = LocalPool(workers=k).run(tasks, desc=f"{k} run(s) at once", quiet=quiet)
        rows.append(summarize(config, per_run, runs_total))
    return rows
