"""The ``dlo`` command line: one entry point, one subcommand per capability.

Subcommands import their implementation lazily, so ``dlo --help`` is instant and a missing
optional part (the real-robot extra, say) only affects the command that needs it.
"""

from __future__ import annotations

import argparse
import json
import sys


def _print_json_or_table(obj: dict, as_json: bool, lines: list[str]) -> None:
    if as_json:
        print(json.dumps(obj, allow_nan=False))  # strict JSON
    else:
        print("\n".join(lines))


# ---- dlo sim hang ---------------------------------------------------------------------------
HANG_PARTICLES = (3, 80)
"""--particles of `dlo sim hang`: up to 80 every material of the valid ranges settles (default
segment length and substeps); 120 and more did not always, 400 hardly ever."""
HANG_SUBSTEPS = (1, 32)
"""--substeps of `dlo sim hang`: the settling runs at most 60 s of simulated time, so this bounds a run
(about half a minute for 80 particles at 32)."""


def _add_sim(sub) -> None:
    sim_p = sub.add_parser("sim", help="physics commands (the Warp XPBD rope)")
    sim_sub = sim_p.add_subparsers(dest="sim_command", required=True)
    hang = sim_sub.add_parser(
        "hang", help="settle a rope held by the clamp and print its static shape",
        description="Settle a rope held by the clamp at particle I (tangent along +x, tilted "
                    "--clamp-angle below horizontal) to static equilibrium. Prints the [x, z] "
                    "positions [m] of particles I..N-1 in the clamp's vertical plane, origin at "
                    "particle I, x along the clamp direction, z up.")
    hang.add_argument("--bend-stiffness", type=float, required=True, metavar="EI",
                      help="bending stiffness EI [N m^2], e.g. 1e-2 (steel wire) to 1e-7 (silk)")
    hang.add_argument("--linear-density", type=float, required=True, metavar="RHO",
                      help="mass per length [kg/m]")
    hang.add_argument("--segment-length", type=float, default=0.012, metavar="L",
                      help="segment rest length [m] (default 0.012, the paper's 1.2 cm)")
    hang.add_argument("--particles", type=int, default=40, metavar="N",
                      help=f"particle count, {HANG_PARTICLES[0]} to {HANG_PARTICLES[1]} (longer ropes do not "
                           "reliably settle; default 40)")
    hang.add_argument("--grasp-index", type=int, default=10, metavar="I", help="clamped particle (default 10)")
    hang.add_argument("--clamp-angle", type=float, default=0.0, metavar="RAD",
                      help="clamp tangent below the horizontal [rad] (default 0)")
    hang.add_argument("--stretch-compliance", type=float, default=0.0, metavar="M_PER_N",
                      help="segment stretch compliance l/EA [m/N] (default 0: inextensible); refused if the rope "
                           "would stretch more than 10 %% under its own weight")
    hang.add_argument("--substeps", type=int, default=8,
                      help=f"solver substeps per 1/60 s frame, {HANG_SUBSTEPS[0]} to {HANG_SUBSTEPS[1]} (default 8: "
                           "at 2, ropes with EI / rho below about 1e-6 m^3/s^2 never come to rest)")
    hang.add_argument("--device", default=None, help="Warp device (default cpu)")
    hang.add_argument("--json", action="store_true", help="print one JSON object")
    hang.set_defaults(func=_run_sim_hang)


def _run_sim_hang(args) -> int:
    from tqdm import tqdm

    from sim.materials import RopeMaterial, check_range
    from sim.rope_sim import SimulationDiverged, Timing
    from sim.statics import HangSpec, NotSettled, clamp_plane_points, settle_hanging

    check_range("particles", args.particles, *HANG_PARTICLES, "")
    check_range("substeps", args.substeps, *HANG_SUBSTEPS, "")
    spec = HangSpec(
        RopeMaterial(args.bend_stiffness, args.linear_density,
                     stretch_compliance_m_per_n=args.stretch_compliance),
        num_particles=args.particles, grasp_index=args.grasp_index,
        clamp_angle_rad=args.clamp_angle, segment_length_m=args.segment_length).validated()
    with tqdm(desc="settling", unit="sim s", disable=args.json, leave=False) as bar:
        def progress(elapsed_s, speed):
            bar.n = round(elapsed_s, 2)
            bar.set_postfix(max_speed=f"{speed:.1e} m/s")
            bar.refresh()

        try:
            positions = settle_hanging([spec], timing=Timing(substeps=args.substeps), device=args.device,
                                       progress=progress)[0]
        except (NotSettled, SimulationDiverged) as exc:
            what = (f"did not come to rest in {exc.max_time_s:g} s of simulated time (still moving at "
                    f"{exc.speed_m_per_s:.1e} m/s)" if isinstance(exc, NotSettled) else "diverged")
            other = 16 if args.substeps <= 8 else 8
            raise ValueError(f"this rope {what} at --substeps {args.substeps}: the solver cannot settle it; try "
                             f"--substeps {other}, fewer --particles or a shorter --segment-length") from None
    points = clamp_plane_points(positions, spec)
    obj = {"points": points.round(7).tolist(), "grasp_index": spec.grasp_index,
           "segment_length_m": spec.segment_length_m, "bend_stiffness_nm2": args.bend_stiffness,
           "linear_density_kg_per_m": args.linear_density}
    lines = [f"particle {spec.grasp_index + k:3d}: x = {p[0]: .4f} m, z = {p[1]: .4f} m"
             for k, p in enumerate(points)]
    _print_json_or_table(obj, args.json, lines)
    return 0


# ---- dlo bench sim ----------------------------------------------------------------------------
def _add_bench(sub) -> None:
    bench = sub.add_parser("bench", help="benchmarks (speed targets are measured here)")
    bench_sub = bench.add_subparsers(dest="bench_command", required=True)
    b = bench_sub.add_parser(
        "sim", help="rollouts per second of the standard 3 s insertion primitive",
        description="Time the standard 3 s insertion rollout (40-particle rope, the seven presets "
                    "spread over the environments) at several batch sizes.")
    b.add_argument("--envs", default="1,64,1024", help="comma-separated batch sizes (default 1,64,1024)")
    b.add_argument("--device", action="append", default=None,
                   help="Warp device, repeatable (default: cpu, plus cuda:0 when present)")
    b.add_argument("--threads", type=int, default=None, help="CPU worker threads (default: all cores)")
    b.add_argument("--repeats", type=int, default=3, help="timed rollouts per configuration (best is kept)")
    b.add_argument("--workload", choices=("standard", "insertion"), default="standard",
                   help="standard: the 3 s reference primitive; insertion: DLOInsertionEnv scenes with "
                        "seeded random actions (the contact-rich learning task)")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_run_bench_sim)
    br = bench_sub.add_parser(
        "bridge", help="Franka bridge: planning latency and status round trip over loopback",
        description="Start a sim-backend bridge on loopback and time plan requests and status round trips.")
    br.add_argument("--plans", type=int, default=30, help="plan requests to time (default 30)")
    br.add_argument("--status", type=int, default=500, help="status round trips to time (default 500)")
    br.add_argument("--json", action="store_true", help="print one JSON object")
    br.set_defaults(func=_run_bench_bridge)
    bs = bench_sub.add_parser(
        "search", help="twin search: seconds per decision (observation to chosen primitive)",
        description="Decide scenes one at a time with models.twin_search (the shipped rand-theta policy with f, "
                    "noisy observations, the arm's planner on the chosen primitive) and report candidates, "
                    "twins, rollouts and seconds per decision.")
    bs.add_argument("--scenes", type=int, default=16, help="decisions to time (default 16)")
    bs.add_argument("--seed", type=int, default=4242, help="seed of the scenes (not Table II's)")
    bs.add_argument("--theta", choices=["fix", "rand"], default="rand")
    bs.add_argument("--model", default=None, help="policy trained with f (default: the workbench's shipped one)")
    bs.add_argument("--device", default=None, help="Warp device of the twins' rollouts (default cpu; cuda:0)")
    bs.add_argument("--budget-s", type=float, default=None, help="time budget per decision [s] (default none)")
    bs.add_argument("--no-plan-check", action="store_true", help="skip the bridge's planner (times the search only)")
    bs.add_argument("--json", action="store_true", help="print one JSON object")
    bs.set_defaults(func=_run_bench_search)
    _add_delegated(bench_sub, "workbench", "workbench.app.bench",
                   "viewer: slider-to-rope and flexibility-readout latency, 64-scene Preflight time and the "
                   "scene update rate, measured in a running workbench")


def _run_bench_bridge(args) -> int:
    from workbench.bridge import bench

    argv = ["--plans", str(args.plans), "--status", str(args.status)] + (["--json"] if args.json else [])
    return int(bench.main(argv) or 0)


def _run_bench_search(args) -> int:
    import warp as wp

    from models.twin_search import bench
    from workbench.policy_cli import arm_plannable

    wp.config.quiet = True
    result = bench(args.scenes, args.seed, args.theta, args.model, device=args.device,
                   plannable=None if args.no_plan_check else arm_plannable("arm"), time_budget_s=args.budget_s)
    lines = [f"{result['decisions']} decisions on {result['device']}: median {result['seconds_median']:.2f} s, "
             f"max {result['seconds_max']:.2f} s ({100 * result['searched_fraction']:.0f} % went past the screen, "
             f"their median {result['seconds_median_searched'] or 0:.2f} s); rollouts median "
             f"{result['rollouts_median']:.0f}, max {result['rollouts_max']} ({result['rollouts_per_s']:.0f}/s); "
             f"load average {result['load_average_1_5_15'][0][0]:.2f}"]
    _print_json_or_table(result, args.json, lines)
    return 0


def _run_bench_sim(args) -> int:
    import warp as wp
    from tqdm import tqdm

    from sim.benchmark import bench_rollouts

    wp.config.quiet = True
    wp.init()
    devices = args.device or (["cpu"] + (["cuda:0"] if wp.is_cuda_available() else []))
    envs = [int(v) for v in args.envs.split(",") if v.strip()]
    results = []
    for device in tqdm([(d, e) for d in devices for e in envs], desc="bench sim", disable=args.json):
        results.append(bench_rollouts(device[1], device=device[0], threads=args.threads,
                                      repeats=args.repeats, workload=args.workload).as_dict())
    lines = [f"{'device':8s} {'envs':>6s} {'rollouts/s':>11s} {'sim s/s':>9s} {'max stretch':>11s} "
             f"{'solves/sub':>10s} {'splits/sub':>10s} {'us/solve':>8s}"]
    lines += [f"{r['device']:8s} {r['envs']:6d} {r['rollouts_per_s']:11.1f} {r['sim_seconds_per_s']:9.1f} "
              f"{r['max_stretch_ratio']:11.4f} {r['solves_per_substep']:10.2f} {r['splits_per_substep']:10.3f} "
              f"{r['us_per_solve']:8.1f}" for r in results]
    rollout = {"standard": "standard_insertion 3 s", "insertion": "DLOInsertionEnv random actions 4 s"}
    _print_json_or_table({"benchmark": "sim", "workload": args.workload, "rollout": rollout[args.workload],
                          "results": results}, args.json, lines)
    return 0


# ---- dlo bridge / dlo workbench -----------------------------------------------------------------
def _add_delegated(sub, name: str, module: str, help_text: str) -> None:
    """A subcommand whose arguments and behaviour live in ``module`` (add_arguments / run)."""
    p = sub.add_parser(name, help=help_text, description=help_text)
    try:
        impl = __import__(module, fromlist=["add_arguments", "run"])
    except ImportError as exc:  # keep the rest of the CLI usable
        def missing(_args, exc=exc):
            print(f"dlo {name}: unavailable ({exc}); reinstall with: pip install -e .", file=sys.stderr)
            return 2
        p.set_defaults(func=missing)
        return
    impl.add_arguments(p)
    p.set_defaults(func=impl.run)


# ---- dlo flex / dlo policy --------------------------------------------------------------------
FLEX_COMMANDS = {
    "collect": "simulate the flexibility dataset (labels from settled ropes, augmented inputs)",
    "train": "train the GNN, MLP or GNN without augmentation; checkpoint plus training curve",
    "eval": "Table I: d_pp of every estimator on the held-out real-like set, table and figure",
    "estimate": "estimate the flexibility of one observed rope from a JSON file of points",
    "bench": "estimator inference latency",
}
POLICY_COMMANDS = {
    "train": "train SAC on the insertion task (progress bar, TensorBoard, curve)",
    "export": "write the small actor-only file of a trained SAC (what ships and what eval loads)",
    "eval": "Table II: success rate and average distance of the policies and baselines",
    "angles": "the ring-angle figure: rand-theta methods on low, mid and high angles",
    "ceiling": "how many scenes of a flexibility band any hand-built primitive inserts, per ring angle",
    "reach": "how many of a policy's primitives the bridge's planner accepts on the arm, refusals by kind",
}


def _add_group(sub, name: str, help_text: str, module: str, commands: dict) -> None:
    """``dlo NAME CMD`` for each CMD, implemented by ``module.add_arguments_CMD`` / ``run_CMD``."""
    impl = __import__(module, fromlist=["run"])
    group = sub.add_parser(name, help=help_text)
    group_sub = group.add_subparsers(dest=f"{name}_command", required=True)
    for command, command_help in commands.items():
        p = group_sub.add_parser(command, help=command_help, description=command_help)
        getattr(impl, f"add_arguments_{command}")(p)
        p.set_defaults(func=getattr(impl, f"run_{command}"))


# ---- dlo perceive ------------------------------------------------------------------------------
def _add_perceive(sub) -> None:
    _add_delegated(sub, "perceive", "workbench.perception_cli",
                   "camera frames -> rope particles, flexibility and ring pose (also: render, eval)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dlo", description="DLO insertion workbench: simulation, learning, robot bridge and UI.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_delegated(sub, "workbench", "workbench.app.cli",
                   "run the interactive viser workbench (browse to http://127.0.0.1:8080)")
    _add_sim(sub)
    _add_group(sub, "flex", "flexibility: data, estimators and Table I", "workbench.flex_cli", FLEX_COMMANDS)
    _add_group(sub, "policy", "SAC insertion policies: train and evaluate", "workbench.policy_cli",
               POLICY_COMMANDS)
    _add_delegated(sub, "reproduce", "workbench.reproduce",
                   "the paper's whole pipeline (Table I, SAC x 4 settings x 3 seeds, Table II, figures) "
                   "into one folder with a report; --quick for a minutes-long check")
    _add_perceive(sub)
    _add_bench(sub)
    _add_delegated(sub, "bridge", "workbench.bridge.cli",
                   "run the Franka bridge process (sim backend by default, or a real arm via franky)")
    _add_delegated(sub, "trial", "workbench.trial_cli",
                   "the paper's real-robot experiment (Table III) end to end on the simulated cell: camera "
                   "frame -> perception -> policy -> bridge -> arm -> rope")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:  # invalid parameters or paths: the message names them
        print(f"dlo {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
