"""`dlo reproduce [--quick]`: the paper's whole pipeline into one folder with a markdown report.

Stages (each one `dlo` command, so the report shows exactly what a person would type):
1. flexibility data, the three trained estimators and Table I (`dlo flex collect|train|eval`);
2. SAC for the four settings (rand/fix theta x with/without f), three seeds each, two runs at a
   time on the two cores (`dlo policy train --export`, which ships each run's best validation
   checkpoint);
3. Table II over all methods (`dlo policy eval`) and the ring-angle figure (`dlo policy angles`);
4. REPORT.md: both tables, the figures, the training curves and the wall time of every stage.
`--quick` is the same pipeline on a tiny budget (CI runs it; its numbers mean nothing).
`--ship` copies the estimators and exported policies to static/models/ (what the workbench loads).
`--layout paper` trains, evaluates and ships the paper layout's policies (``sim.primitive.LAYOUTS``;
names carry the layout, so they sit beside the arm's); `--layout arm` is the default.
`--ray [ADDRESS]` trains the SAC runs as Ray tasks (``workbench.cluster``; their files come back into
the same folder) and passes the cluster to Table II's `dlo policy eval --ray`; the other stages run here.

A budget's SAC part names ``models.policy_train.TrainConfig`` fields; the training commands are
written from that TrainConfig with `dlo policy train`'s own flags (``workbench.cli.policy.TRAIN_FLAGS``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

from workbench.cli._shared import at_least, command
from workbench.cluster import add_ray_arguments, connect_from_args

HELP = (
    "the paper's whole pipeline (Table I, SAC x 4 settings x 3 seeds, Table II, figures) into one folder "
    "with a report; --quick for a minutes-long check"
)

FULL = {
    "flex_samples": 2000,
    "flex_epochs": 150,
    "eval_bank": 400,
    "seeds": [0, 1, 2],
    "sac": {"episodes": 12288, "num_envs": 64, "eval_every_episodes": 1024, "eval_episodes": 128},
    "table_episodes": 512,
    "angle_episodes": 192,
}
"""The budget the shipped policies were trained with: each SAC run 12,288 episodes of 64 scenes a
step, validated every 1,024 episodes on 128 scenes (`dlo policy train` alone defaults to fewer
episodes, ``TrainConfig``'s)."""
QUICK = {
    "flex_samples": 96,
    "flex_epochs": 3,
    "eval_bank": 48,
    "seeds": [0],
    "sac": {"episodes": 64, "num_envs": 16, "eval_every_episodes": 64, "eval_episodes": 16},
    "table_episodes": 16,
    "angle_episodes": 16,
}
"""A pipeline check of minutes: its numbers mean nothing."""
REPORTED_SAC = {
    "episodes": "episodes",
    "num_envs": "envs",
    "eval_every_episodes": "eval_every",
    "eval_episodes": "train_eval_episodes",
    "device": "sac_device",
}
"""The report's names of the SAC budget's TrainConfig fields."""


def register(sub) -> None:
    command(sub, "reproduce", add_arguments, run, HELP)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="tiny budget (minutes): checks the pipeline, not the science")
    p.add_argument(
        "--layout",
        choices=["arm", "paper"],
        default="arm",
        help="task layout: arm (what a Franka can do, the default) or paper (SoftGym's picker)",
    )
    p.add_argument("--out", default=None, help="output folder (default runs/reproduce or runs/reproduce-quick)")
    p.add_argument("--episodes", type=at_least(1), default=None, help="override the SAC training episodes per run")
    p.add_argument(
        "--device",
        default=None,
        help="cpu or cuda:N for the SAC runs: each simulates its scenes and holds its networks there "
        "(`dlo policy train --device`; default cpu)",
    )
    p.add_argument(
        "--parallel",
        type=at_least(1),
        default=2,
        help="SAC runs trained at the same time (default 2; with --ray the cluster's free cores decide)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the stages whose outputs already exist in --out (an interrupted run goes on)",
    )
    p.add_argument(
        "--ship",
        action="store_true",
        help="copy the exported policies to static/models/policies/ (what the workbench and "
        "`dlo policy eval` load); the shipped estimators stay (`dlo flex train --ship`)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    add_ray_arguments(p, "the SAC runs and Table II's cells")


class Stage:
    """Runs `dlo` subcommands, records their wall time and JSON output, fails loudly."""

    def __init__(self, out: pathlib.Path, quiet: bool, cluster=None):
        self.out, self.quiet, self.times, self.cluster = out, quiet, {}, cluster
        self.log = (out / "commands.log").open("a")

    def _command(self, args: list[str]) -> list[str]:
        line = "dlo " + " ".join(args)
        self.log.write(line + "\n")
        self.log.flush()
        if not self.quiet:
            print(f"$ {line}", file=sys.stderr, flush=True)
        return [sys.executable, "-m", "workbench.cli", *args]

    def run(self, name: str, args: list[str]) -> dict:
        return self.run_many(name, [args], 1)[0]

    def run_many(self, name: str, commands: list[list[str]], parallel: int) -> list[dict]:
        """Run commands, ``parallel`` at a time; each child gets one BLAS thread (the networks
        are small, the cores belong to the simulator). A progress bar on stderr counts the finished
        commands, with --json too (stdout keeps only the JSON)."""
        from tqdm import tqdm

        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        t0 = time.perf_counter()
        pending = list(enumerate(commands))
        running, results = [], [None] * len(commands)
        bar = tqdm(total=len(commands), desc=name, unit="run" if len(commands) > 1 else "stage", file=sys.stderr)
        while pending or running:
            while pending and len(running) < parallel:
                k, args = pending.pop(0)
                running.append(
                    (
                        k,
                        args,
                        subprocess.Popen(
                            self._command(args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
                        ),
                    )
                )
            k, args, proc = running.pop(0)
            stdout, stderr = proc.communicate()
            if proc.returncode != 0:
                raise RuntimeError(
                    f"stage {name}: `dlo {' '.join(args)}` failed ({proc.returncode}):\n{stderr[-2000:]}"
                )
            results[k] = json.loads(stdout.strip().splitlines()[-1])
            bar.update(1)
        bar.close()
        self.times[name] = round(time.perf_counter() - t0, 1)
        if not self.quiet:
            print(f"[{name}] {self.times[name]} s", file=sys.stderr, flush=True)
        return results

    def run_units(self, name: str, units: list[tuple[str, list[str]]], parallel: int) -> list[dict]:
        """Independent (task name, args) commands that read nothing under ``out``: Ray tasks on the
        cluster (their files written back under ``out``), else ``run_many``."""
        if self.cluster is None:
            return self.run_many(name, [args for _, args in units], parallel)
        t0 = time.perf_counter()
        for _, args in units:
            self._command(args)
        results = self.cluster.run_commands(units, self.out, name)  # per-task progress on stderr
        self.times[name] = round(time.perf_counter() - t0, 1)
        if not self.quiet:
            print(f"[{name}] {self.times[name]} s on Ray", file=sys.stderr, flush=True)
        return results

    def ray_flags(self) -> list[str]:
        """What a child `dlo policy eval` needs to join this stage's cluster (none without one)."""
        if self.cluster is None:
            return []
        return ["--ray", self.cluster.address, "--ray-gpus", str(self.cluster.resources.num_gpus)]


def _reported(budget: dict, sac) -> dict:
    """The budget as REPORT.md prints it: the SAC part under its report names (``REPORTED_SAC``)."""
    return {
        **{k: budget[k] for k in ("flex_samples", "flex_epochs", "eval_bank", "seeds")},
        **{name: getattr(sac, field) for field, name in REPORTED_SAC.items()},
        **{k: budget[k] for k in ("table_episodes", "angle_episodes")},
    }


def _train_command(config, sets, export: pathlib.Path) -> list[str]:
    """`dlo policy train` of one run: its setting, then the flags of the TrainConfig fields in
    ``sets`` (the seed, the output folder and the budget's), in the CLI's order."""
    from workbench.cli.policy import TRAIN_FLAGS

    fields = [x for flag, field, _ in TRAIN_FLAGS if field in sets for x in (flag, str(getattr(config, field)))]
    return [
        "policy",
        "train",
        "--layout",
        config.layout,
        "--theta",
        config.theta,
        "--flex",
        config.flex.flag_word,
        *fields,
        "--export",
        str(export),
        "--json",
    ]


def run(args) -> int:
    from models.policy_train import TrainConfig, check_device

    budget = QUICK if args.quick else FULL
    sac_budget = {
        **budget["sac"],
        **({"episodes": args.episodes} if args.episodes else {}),
        **({"device": args.device} if args.device else {}),
    }
    sac = TrainConfig(**sac_budget)
    check_device(sac.device)  # a missing GPU fails now, not in every training run
    default_out = "runs/reproduce-quick" if args.quick else "runs/reproduce"
    out = pathlib.Path(args.out or (default_out if args.layout == "arm" else f"{default_out}-{args.layout}"))
    cluster = connect_from_args(args, "reproduce")  # before any stage: a missing Ray fails at once
    out.mkdir(parents=True, exist_ok=True)
    stage = Stage(out, args.json, cluster)
    t0 = time.perf_counter()
    table1 = _flexibility_stages(stage, budget, out / "flex", args.resume)
    _training_stage(stage, budget, sac, sac_budget, out, args)
    table2, angles = _evaluation_stages(stage, budget, out, args.layout)
    total = round(time.perf_counter() - t0, 1)
    _write_report(out, _reported(budget, sac), args.quick, table1, table2, angles, stage.times, total, args.layout)
    if args.ship:
        _ship(out)
    summary = {
        "out_dir": str(out),
        "report": str(out / "REPORT.md"),
        "wall_s": total,
        "stages_s": stage.times,
        "table_ii": table2["rows"],
        "table_i": table1["rows"],
        "quick": args.quick,
        "layout": args.layout,
    }
    print(json.dumps(summary) if args.json else f"done in {total / 60:.1f} min: {out / 'REPORT.md'}")
    return 0


def _flexibility_stages(stage, budget: dict, flex: pathlib.Path, resume: bool) -> dict:
    """Flexibility data, the three estimators and Table I (whose rows it returns)."""
    if not (resume and (flex / "flex_dataset.npz").exists()):
        stage.run(
            "flex data",
            [
                "flex",
                "collect",
                "--samples",
                str(budget["flex_samples"]),
                "--out",
                str(flex / "flex_dataset.npz"),
                "--json",
            ],
        )
    if not (resume and (flex / "flex_gnn.pt").exists()):
        stage.run(
            "flex estimators",
            [
                "flex",
                "train",
                "--model",
                "all",
                "--dataset",
                str(flex / "flex_dataset.npz"),
                "--epochs",
                str(budget["flex_epochs"]),
                "--out-dir",
                str(flex),
                "--json",
            ],
        )
    table1 = stage.run(
        "Table I",
        [
            "flex",
            "eval",
            "--make-set",
            "--bank-size",
            str(budget["eval_bank"]),
            "--eval-set",
            str(flex / "flex_eval_set.npz"),
            "--checkpoint-dir",
            str(flex),
            "--out-dir",
            str(flex),
            "--json",
        ],
    )
    return table1


def _training_stage(stage, budget: dict, sac, sac_budget: dict, out: pathlib.Path, args) -> None:
    """SAC for the four settings x the seeds, ``args.parallel`` at a time (--resume skips exported runs)."""
    from models.insertion_policy import SETTINGS, shipped_policy_path

    policies = out / "policies"
    runs = [
        dataclasses.replace(sac, layout=args.layout, theta=t, flex=f, seed=s, out_dir=str(out / "policy"))
        for t, f in SETTINGS
        for s in budget["seeds"]
    ]
    runs = [
        r
        for r in runs
        if not (args.resume and shipped_policy_path(r.theta, r.flex, r.seed, policies, layout=r.layout).exists())
    ]
    sets = {"seed", "out_dir", *sac_budget}
    stage.run_units(
        "SAC training",
        [
            (
                f"train theta-{r.theta} flex-{r.flex.value} seed {r.seed}",
                _train_command(r, sets, shipped_policy_path(r.theta, r.flex, r.seed, policies, layout=r.layout)),
            )
            for r in runs
        ],
        max(1, args.parallel),
    )


def _evaluation_stages(stage, budget: dict, out: pathlib.Path, layout_name: str) -> tuple[dict, dict]:
    """Table II and the angle figure of the exported policies."""
    policies = out / "policies"
    seeds = ",".join(str(s) for s in budget["seeds"])
    table2 = stage.run(
        "Table II",
        [
            "policy",
            "eval",
            "--layout",
            layout_name,
            "--policies",
            str(policies),
            "--seeds",
            seeds,
            "--episodes",
            str(budget["table_episodes"]),
            "--table",
            str(out / "table_ii.md"),
            *stage.ray_flags(),
            "--json",
        ],
    )
    angles = stage.run(
        "angle figure",
        [
            "policy",
            "angles",
            "--layout",
            layout_name,
            "--policies",
            str(policies),
            "--seeds",
            seeds,
            "--episodes",
            str(budget["angle_episodes"]),
            "--out",
            str(out / "policy_angles.png"),
            "--json",
        ],
    )
    return table2, angles


def _ship(out: pathlib.Path) -> None:
    from models.insertion_policy import SHIPPED_POLICY_DIR

    SHIPPED_POLICY_DIR.mkdir(parents=True, exist_ok=True)
    for path in sorted((out / "policies").glob("*.pt")):
        shutil.copyfile(path, SHIPPED_POLICY_DIR / path.name)


def _write_report(out, budget, quick, table1, table2, angles, times, total, layout="arm") -> None:
    from models.policy_eval import table_markdown

    curves = sorted(p.relative_to(out) for p in (out / "policy").glob("*/training_curve.png"))
    lines = [
        f"# Reproduction report{' (quick: pipeline check, numbers mean nothing)' if quick else ''}",
        "",
        f"Command: `dlo reproduce{' --quick' if quick else ''} --layout {layout} --out {out}`; total wall time "
        f"{total / 60:.1f} min. Budget: `{json.dumps(budget)}`.",
        "",
        "## Table I: flexibility estimation (d_pp, mm)",
        "",
        pathlib.Path(table1["table"]).read_text(),
        "![Table I](flex/table1.png)",
        "",
        f"## Table II: insertion (1 cm ring, {layout} layout)",
        "",
        table_markdown(table2["rows"]),
        "## Success by ring angle (rand θ)",
        "",
        "![angles](policy_angles.png)",
        "",
        "## Training curves",
        "",
    ]
    lines += [f"![{c.parent.name}]({c})" for c in curves]
    lines += ["", "## Wall time per stage", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in times.items()]
    (out / "REPORT.md").write_text("\n".join(lines) + "\n")
