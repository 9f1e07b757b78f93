"""`dlo trial`: the paper's real-robot experiment (Table III), end to end on the simulated cell.

Implementation in ``workbench.trial``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from workbench.cli._shared import command

HELP = (
    "the paper's real-robot experiment (Table III) end to end on the simulated cell: camera frame -> "
    "perception -> policy -> bridge -> arm -> rope"
)


def register(sub) -> None:
    command(sub, "trial", add_arguments, run, HELP)


def _list(text: str, cast, what: str):
    try:
        values = [cast(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: {text!r} is not a comma-separated list") from None
    if not values:
        raise argparse.ArgumentTypeError(f"{what}: give at least one")
    return values


def add_arguments(p: argparse.ArgumentParser) -> None:
    from workbench.cluster import add_ray_arguments
    from workbench.trial.cell import EVALUATION_SEED
    from workbench.trial.grid import TRIALS_PER_TASK

    p.add_argument(
        "--dlos",
        default="paper",
        help="'paper' (Table III's seven: wire rope, rubber rope, thick, medium, thin and soaked thin "
        "nylon, silk) or a comma-separated list of sim.materials presets",
    )
    p.add_argument("--angles", default="66,90,110", help="ring angles, the paper's theta [deg] (default Table III's)")
    p.add_argument("--trials", type=int, default=10, help="trials per DLO and angle")
    p.add_argument(
        "--seed",
        type=int,
        default=EVALUATION_SEED,
        help="seed of the scenes, frames and observation noise (default 1; seed 0's frames tuned the "
        "cell's segmentation)",
    )
    p.add_argument(
        "--policy", default=None, help="exported policy (default: the shipped Ours w/ f, rand theta, the workbench's)"
    )
    p.add_argument(
        "--search",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="choose each primitive by the twin search (models.twin_search) from what was perceived, its "
        "twins moving as the arm moves; --no-search: the policy alone (default: search when the policy "
        "takes f, which the search needs)",
    )
    p.add_argument(
        "--cells", type=int, default=8, help="simulated cells (bridges) running trials at once; a real arm is one cell"
    )
    p.add_argument(
        "--backend",
        choices=["sim", "franka"],
        default="sim",
        help="sim: the simulated Panda (default); franka: a real arm through franky (--robot-ip)",
    )
    p.add_argument("--robot-ip", default=None, help="the Franka's address (with --backend franka)")
    p.add_argument(
        "--franky-sim",
        action="store_true",
        help="with --backend franka: against franky-sim's simulated FR3 instead of a real arm",
    )
    p.add_argument(
        "--outcome",
        choices=["sim", "operator"],
        default=None,
        help="who judges a trial: the simulated rope following the executed motion (default for "
        "the sim backend and franky-sim) or the operator at the keyboard (default for a real arm)",
    )
    p.add_argument("--out", default="runs/trial", help="folder for table_iii.md, trials.json and contact_sheet.png")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_ray_arguments(p, f"every {TRIALS_PER_TASK} trials (a simulated cell each; --cells is then unused)")


def run(args) -> int:
    from tqdm import tqdm

    from models.insertion_policy import DEFAULT_POLICY_PATH, PolicyLoadError, load_policy, observes_flexibility
    from sim.materials import PRESETS
    from workbench.trial.cell import PAPER_DLOS
    from workbench.trial.grid import BridgeCell, contact_sheet, run_grid, summary, table_markdown

    def fail(message: str) -> int:
        print(f"dlo trial: error: {message}", file=sys.stderr)
        return 2

    try:
        dlos = list(PAPER_DLOS) if args.dlos == "paper" else _list(args.dlos, str, "--dlos")
        angles = _list(args.angles, float, "--angles")
    except argparse.ArgumentTypeError as exc:
        return fail(str(exc))
    unknown = [d for d in dlos if d not in PRESETS]
    if unknown:
        return fail(f"--dlos: unknown {unknown}; choose 'paper' or from {sorted(PRESETS)}")
    bad = [a for a in angles if not 0.0 <= a <= 135.0]
    if bad:
        return fail(f"--angles: {bad} outside the task's [0, 135] degrees")
    if args.trials < 1 or args.cells < 1:
        return fail("--trials and --cells must be at least 1")
    if args.backend == "franka" and not (args.robot_ip or args.franky_sim):
        return fail(
            "--backend franka needs --robot-ip (the arm's address) or --franky-sim; the default sim "
            "backend needs neither"
        )
    real_arm = args.backend == "franka" and not args.franky_sim
    outcome = args.outcome or ("operator" if real_arm else "sim")
    if args.ray is not None and (args.backend != "sim" or outcome != "sim"):
        return fail(
            "--ray runs simulated cells only (the sim backend, the simulator's verdict): a real arm is one cell"
        )
    try:
        model = load_policy(args.policy or DEFAULT_POLICY_PATH, expect_layout="arm")
    except PolicyLoadError as exc:
        return fail(str(exc))
    search = observes_flexibility(model) if args.search is None else args.search
    if search and not observes_flexibility(model):
        return fail("--search starts from a policy trained with f (Ours w/ f); this one takes no f: use --no-search")
    from workbench.cluster import TaskFailed, connect_from_args

    cluster = connect_from_args(args, "trial")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    total = len(dlos) * len(angles) * args.trials
    t0 = time.perf_counter()
    with tqdm(total=total, desc="trials", disable=args.json) as bar:

        def progress(done, _total, result):
            bar.set_postfix_str(
                f"{result.scene.dlo} {result.scene.angle_deg:.0f}°: "
                f"{'inserted' if result.success else result.failed_stage}"
            )
            bar.update(1)

        from workbench.trial.run import operator_judge

        try:
            grid = run_grid(
                model,
                args.policy or DEFAULT_POLICY_PATH,
                dlos,
                angles,
                args.trials,
                args.seed,
                args.cells,
                BridgeCell(args.backend, args.robot_ip, args.franky_sim),
                progress=progress,
                judge=operator_judge if outcome == "operator" else None,
                search=search,
                cluster=cluster,
            )
        except TaskFailed as exc:
            print(
                f"dlo trial: error: {exc} (nothing written: a grid with missing trials is not Table III)",
                file=sys.stderr,
            )
            return 1
    wall = time.perf_counter() - t0
    theta = getattr(model, "meta", {}).get("theta", "rand")
    (out / "table_iii.md").write_text(table_markdown(grid["rows"], theta))
    (out / "trials.json").write_text(json.dumps({"rows": grid["rows"], "trials": grid["trials"]}, indent=1))
    contact_sheet(grid["results"], out / "contact_sheet.png")
    result = {
        "rows": grid["rows"],
        "summary": summary(grid["rows"]),
        "wall_s": round(wall, 1),
        "cells": grid["cells"],
        "ray_tasks": grid["ray_tasks"],
        "policy": str(args.policy or DEFAULT_POLICY_PATH),
        "backend": args.backend,
        "outcome": outcome,
        "chooser": "policy + twin search" if search else "policy",
        "table_markdown": str(out / "table_iii.md"),
        "contact_sheet": str(out / "contact_sheet.png"),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print((out / "table_iii.md").read_text())
        s = result["summary"]
        where = f"{grid['cells']} cell(s)" if cluster is None else f"Ray ({grid['ray_tasks']} tasks)"
        print(
            f"{total} trials in {wall / 60:.1f} min on {where}: success {s['success_pct']:.1f} % "
            f"(ground truth {s['ground_truth_success_pct']:.1f} %, paper's real robot {s['paper_rand_success_pct']:.2f} %); "
            f"most failures at: {s['most_failed_stage']}; written to {out}/"
        )
    return 0
