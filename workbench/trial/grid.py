"""The paper's grid of trials (DLOs x ring angles), Table III beside the paper's, and a contact sheet.

Trials run on ``cells`` simulated cells at once (a process and a bridge each, like ``cells``
robots side by side): the arm moves in real time, about 10 s per trial, and each cell's trials are
independent. A real arm (``backend="franka"``) is one cell. With a Ray cluster (``dlo trial --ray``,
``workbench.cluster``) every TRIALS_PER_TASK trials are one task, a cell of its own wherever Ray
starts it. Every trial's scene comes from the grid's seed, its DLO and angle and its number, so a
grid is the same whatever runs it in parallel.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import math
import pathlib

import numpy as np

from workbench.trial.cell import PAPER_ANGLES_DEG, PAPER_DLOS, TrialScene, dlo_material, sample_scene
from workbench.trial.run import STAGES, TrialResult, ground_truth_outcome, run_trial

PAPER_TABLE_III = {"rand": {66.0: (86, 2.21), 90.0: (86, 2.04), 110.0: (29, 1.71)}, "fix": {90.0: (57, 2.98)}}
"""Table III, Ours w/ f: (success %, avg. distance cm) per ring angle; 21 trials at rand theta
(seven DLOs at three angles), 14 at fix theta. Its rand-theta mean is 66.67 %."""
PAPER_RAND_SUCCESS = 100.0 * 14 / 21


@dataclasses.dataclass(frozen=True)
class BridgeCell:
    """How to start one cell's bridge (``workbench.bridge.local.spawn_bridge`` arguments)."""

    backend: str = "sim"
    robot_ip: str | None = None
    franky_sim: bool = False
    """The franka backend against franky-sim's simulated FR3 (the real arm's code path, no arm)."""
    extra_args: tuple = ()

    def args(self) -> list[str]:
        args = ["--backend", self.backend, "--bind", "127.0.0.1", "--port", "0", "--state-port", "0"]
        if self.backend == "sim" or self.franky_sim:
            args += ["--heartbeat-timeout", "0.5"]  # the workbench's choice for a simulated arm (robot.py)
        if self.robot_ip:
            args += ["--robot-ip", self.robot_ip]
        if self.franky_sim:
            args += ["--franky-sim"]
        return args + list(self.extra_args)


def grid_scenes(dlos, angles_deg, trials: int, seed: int) -> list[TrialScene]:
    return [
        sample_scene(dlo, angle, int(np.random.SeedSequence([seed, d, a, k]).generate_state(1)[0]))
        for d, dlo in enumerate(dlos)
        for a, angle in enumerate(angles_deg)
        for k in range(trials)
    ]


TRIALS_PER_TASK = 5
"""Trials per Ray task: each task starts its own bridge (about a second) and runs its trials in grid
order; a 210-trial grid is 42 tasks, enough to spread over a cluster's cores."""

_WORKER: dict = {}


def make_searcher(model):
    """The twin searcher of a policy, checking every candidate with the arm's planner, its twins
    moving as the bridge will move the arm (rest to rest, ``sim.primitive.executed_on_arm``): the
    rope follows the executed motion, so that is the motion to predict."""
    from models.twin_search import SearchConfig, TwinSearch
    from sim.primitive import executed_on_arm, layout_config
    from workbench.policy_reach import arm_plannable

    # Without deepening or the library: Table III's grid (66.7 % in 14.5 min, bar 15) was measured
    # so; their extra candidates for the floppy DLOs are not yet measured against that time bar.
    config = SearchConfig(deepen_rounds=0, library="none")
    return TwinSearch(model, config, plannable=arm_plannable("arm"), execution=executed_on_arm(layout_config("arm")))


def _start_cell(policy_path: str, bridge: BridgeCell, search: bool = False) -> None:
    """A cell's process: its own bridge (a child of this process), policy, simulator and GIL, so
    that one cell's rendering never delays another's heartbeats during a motion."""
    import atexit

    from models.insertion_policy import load_policy
    from sim.env import DLOInsertionEnv, Flexibility, TaskConfig
    from workbench.bridge.local import spawn_bridge

    b = spawn_bridge(bridge.args())
    atexit.register(b.stop)
    model = load_policy(policy_path)
    _WORKER.update(
        bridge=b,
        model=model,
        env=DLOInsertionEnv(1, TaskConfig(flexibility=Flexibility.NONE)),
        held={},
        searcher=make_searcher(model) if search else None,
    )


def _held_rope(dlo: str, cache: dict) -> np.ndarray:
    from workbench.perception.render import settle_ropes

    if dlo not in cache:
        cache[dlo] = settle_ropes([dlo_material(dlo)])[0]
    return cache[dlo]


def _cell_trial(scene: TrialScene) -> TrialResult:
    w = _WORKER
    return run_trial(
        scene,
        w["model"],
        (w["bridge"].endpoint, w["bridge"].state_endpoint),
        w["env"],
        _held_rope(scene.dlo, w["held"]),
        searcher=w["searcher"],
    )


def trials_task(policy: bytes, policy_suffix: str, bridge: BridgeCell, search: bool, scenes) -> list[TrialResult]:
    """A Ray task's body: one cell of its own (bridge, policy, simulator) for ``scenes``, in order.
    The policy comes as bytes (a node has none of the driver's files); the bridge stops however the
    task ends (a cancelled task is interrupted here, its bridge stops its arm)."""
    import os
    import tempfile

    from models.insertion_policy import load_policy

    try:  # a cell is real time: undo the worker's niceness where allowed (README, "Cluster")
        os.nice(-os.nice(0))
    except PermissionError:
        pass
    with tempfile.TemporaryDirectory(prefix="dlo-trial-") as tmp:
        path = pathlib.Path(tmp) / f"policy{policy_suffix}"
        path.write_bytes(policy)
        model = load_policy(path)
    return run_cell(model, bridge, scenes, search)


def run_cell(model, bridge: BridgeCell, scenes, search: bool, judge=None, finished=None) -> list[TrialResult]:
    """``scenes`` in order on one cell of this process: its own bridge (stopped however this ends),
    simulator and searcher; ``finished(result)`` after each trial."""
    from sim.env import DLOInsertionEnv, Flexibility, TaskConfig
    from workbench.bridge.local import spawn_bridge

    b = spawn_bridge(bridge.args())
    try:
        env, held = DLOInsertionEnv(1, TaskConfig(flexibility=Flexibility.NONE)), {}
        searcher = make_searcher(model) if search else None
        endpoints, results = (b.endpoint, b.state_endpoint), []
        for scene in scenes:
            results.append(
                run_trial(scene, model, endpoints, env, _held_rope(scene.dlo, held), judge=judge, searcher=searcher)
            )
            if finished is not None:
                finished(results[-1])
        return results
    finally:
        b.stop()


def _ray_tasks(policy_path, bridge: BridgeCell, search: bool, scenes) -> list:
    from workbench.cluster import Task

    path = pathlib.Path(policy_path)
    data = path.read_bytes()
    tasks = []
    for i in range(0, len(scenes), TRIALS_PER_TASK):
        chunk = scenes[i : i + TRIALS_PER_TASK]
        name = f"trials {i + 1}-{i + len(chunk)} ({chunk[0].dlo} {chunk[0].angle_deg:g} deg)"
        tasks.append(Task(name, trials_task, (data, path.suffix, bridge, search, chunk)))
    return tasks


def run_grid(
    model,
    policy_path,
    dlos=PAPER_DLOS,
    angles_deg=PAPER_ANGLES_DEG,
    trials: int = 10,
    seed: int = 0,
    cells: int = 6,
    bridge: BridgeCell = BridgeCell(),
    progress=None,
    judge=None,
    search: bool = False,
    cluster=None,
) -> dict:
    """Every trial of the grid and its ground-truth twin; ``progress(done, total, result)`` after
    each. Several simulated cells run in processes of their own (``_start_cell``); one cell (a real
    arm, whose ``judge`` is the operator at this keyboard) runs here; with ``cluster``
    (``workbench.cluster.Cluster``, simulated cells only) the trials are Ray tasks (``trials_task``)
    and ``cells`` is unused. ``search``: the twin search chooses each primitive (``make_searcher``)."""
    import multiprocessing

    from models.insertion_policy import true_flexibility
    from sim.primitive import executed_on_arm, layout_config

    if cluster is not None and (bridge.backend != "sim" or judge is not None):
        raise ValueError(
            "trials on Ray run on simulated cells only: a real arm is one cell, at its operator's keyboard"
        )
    scenes = grid_scenes(dlos, angles_deg, trials, seed)
    truth = ground_truth_outcome(model, scenes, true_flexibility)
    truth_arm = ground_truth_outcome(model, scenes, true_flexibility, primitive=executed_on_arm(layout_config("arm")))
    for t, a in zip(truth, truth_arm):
        t["arm_motion_success"] = bool(a["success"])
    cells = 1 if bridge.backend != "sim" else max(1, min(int(cells), len(scenes)))
    results: list[TrialResult] = []

    def finished(result: TrialResult) -> None:
        results.append(result)
        if progress is not None:
            progress(len(results), len(scenes), result)

    if cluster is not None:
        tasks = _ray_tasks(policy_path, bridge, search, scenes)
        cluster.run(tasks, "trial tasks", quiet=True, on_result=lambda _k, chunk: [finished(r) for r in chunk])
        cells = None
    elif cells == 1:
        run_cell(model, bridge, scenes, search, judge=judge, finished=finished)
    else:
        with concurrent.futures.ProcessPoolExecutor(
            cells,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_start_cell,
            initargs=(str(policy_path), bridge, search),
        ) as pool:
            futures = {pool.submit(_cell_trial, scene): k for k, scene in enumerate(scenes)}
            try:
                for f in concurrent.futures.as_completed(futures):
                    finished(f.result())
            except BaseException:
                for f in futures:
                    f.cancel()
                raise
    by_scene = {(r.scene.dlo, r.scene.angle_deg, r.scene.seed): r for r in results}
    paired = [(by_scene[(s.dlo, s.angle_deg, s.seed)], t) for s, t in zip(scenes, truth)]
    return {
        "rows": table_rows(paired, dlos, angles_deg),
        "trials": [
            r.as_dict()
            | {"ground_truth_success": bool(t["success"]), "ground_truth_arm_motion_success": t["arm_motion_success"]}
            for r, t in paired
        ],
        "results": [r for r, _ in paired],
        "cells": cells,
        "ray_tasks": len(tasks) if cluster is not None else None,
    }


def table_rows(finished, dlos, angles_deg) -> list[dict]:
    """One row per DLO and angle: successes, average distance, failures by stage, ground truth."""
    rows = []
    for dlo in dlos:
        for angle in angles_deg:
            cell = [(r, t) for r, t in finished if r.scene.dlo == dlo and r.scene.angle_deg == angle]
            if not cell:
                continue
            dist = [r.avg_distance_cm for r, _ in cell if r.avg_distance_cm is not None]
            stages = collections.Counter(r.failed_stage for r, _ in cell if r.failed_stage)
            rows.append(
                {
                    "dlo": dlo,
                    "angle_deg": angle,
                    "trials": len(cell),
                    "successes": sum(r.success for r, _ in cell),
                    "avg_distance_cm": float(np.mean(dist)) if dist else None,
                    "failures_by_stage": {s: stages[s] for s in STAGES if stages[s]},
                    "ground_truth_successes": sum(bool(t["success"]) for _, t in cell),
                    "ground_truth_arm_motion_successes": sum(bool(t.get("arm_motion_success")) for _, t in cell),
                }
            )
    return rows


def summary(rows: list[dict]) -> dict:
    """Success overall and per angle, the ground truth's, the loss between them, the stage that failed most."""

    def rate(key, sel):
        n = sum(r["trials"] for r in sel)
        return 100.0 * sum(r[key] for r in sel) / n if n else float("nan")

    stages = collections.Counter()
    for r in rows:
        stages.update(r["failures_by_stage"])
    by_angle = {}
    for angle in sorted({r["angle_deg"] for r in rows}):
        sel = [r for r in rows if r["angle_deg"] == angle]
        dist = [r["avg_distance_cm"] * r["trials"] for r in sel if r["avg_distance_cm"] is not None]
        by_angle[angle] = {
            "success_pct": rate("successes", sel),
            "ground_truth_success_pct": rate("ground_truth_successes", sel),
            "ground_truth_arm_motion_success_pct": rate("ground_truth_arm_motion_successes", sel),
            "avg_distance_cm": sum(dist) / sum(r["trials"] for r in sel if r["avg_distance_cm"] is not None)
            if dist
            else None,
        }
    success, truth = rate("successes", rows), rate("ground_truth_successes", rows)
    truth_arm = rate("ground_truth_arm_motion_successes", rows)
    return {
        "success_pct": success,
        "ground_truth_success_pct": truth,
        "perception_to_execution_loss_pct": truth - success,
        "ground_truth_arm_motion_success_pct": truth_arm,
        # the part of the loss the arm's motion alone explains: perfect perception, the same
        # actions moved rest to rest as the bridge moves them (sim.primitive.executed_on_arm)
        "arm_motion_loss_pct": truth - truth_arm,
        "perception_and_rest_loss_pct": truth_arm - success,
        "by_angle": by_angle,
        "most_failed_stage": stages.most_common(1)[0][0] if stages else None,
        "failures_by_stage": dict(stages),
        "paper_rand_success_pct": PAPER_RAND_SUCCESS,
    }


def table_markdown(rows: list[dict], theta: str = "rand") -> str:
    """Table III as the paper lays it out (success and distance per angle), ours beside the paper's,
    then one line per DLO."""
    s = summary(rows)
    angles = sorted(s["by_angle"])
    paper = PAPER_TABLE_III.get(theta, {})
    head = "| | " + " | ".join(f"≈{a:.0f}° success (%) | avg. dis. (cm)" for a in angles) + " | all angles |"
    lines = [head, "|---|" + "---|---|" * len(angles) + "---|"]

    def cells(values):
        return " | ".join(f"{v[0]} | {v[1]}" for v in values)

    ours = [
        (
            f"{s['by_angle'][a]['success_pct']:.0f}",
            "" if s["by_angle"][a]["avg_distance_cm"] is None else f"{s['by_angle'][a]['avg_distance_cm']:.2f}",
        )
        for a in angles
    ]
    truth = [(f"{s['by_angle'][a]['ground_truth_success_pct']:.0f}", "") for a in angles]
    lines.append(f"| this trial grid ({theta} θ policy) | {cells(ours)} | {s['success_pct']:.1f} |")
    lines.append(
        f"| same scenes, ground truth, simulated primitive | {cells(truth)} | {s['ground_truth_success_pct']:.1f} |"
    )
    arm = [(f"{s['by_angle'][a]['ground_truth_arm_motion_success_pct']:.0f}", "") for a in angles]
    lines.append(
        f"| same scenes, ground truth, the arm's rest-to-rest motion | {cells(arm)} | "
        f"{s['ground_truth_arm_motion_success_pct']:.1f} |"
    )
    pp = [(str(paper[a][0]), str(paper[a][1])) if a in paper else ("", "") for a in angles]
    lines.append(
        f"| paper, real robot (Table III, {theta} θ) | {cells(pp)} | {PAPER_RAND_SUCCESS:.2f} |"
        if theta == "rand"
        else f"| paper (Table III, {theta} θ) | {cells(pp)} | |"
    )
    lines += [
        "",
        "| DLO | angle (°) | trials | successes | avg. dis. (cm) | ground truth successes | "
        "ground truth, arm's motion | failures by stage |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        d = "" if r["avg_distance_cm"] is None else f"{r['avg_distance_cm']:.2f}"
        f = ", ".join(f"{k} {v}" for k, v in r["failures_by_stage"].items())
        lines.append(
            f"| {r['dlo'].replace('_', ' ')} | {r['angle_deg']:.0f} | {r['trials']} | {r['successes']} | {d} | "
            f"{r['ground_truth_successes']} | {r['ground_truth_arm_motion_successes']} | {f} |"
        )
    return "\n".join(lines) + "\n"


def contact_sheet(results: list[TrialResult], path, columns: int | None = None, tile_px=(320, 180)) -> None:
    """The first perceived frame of every DLO and angle (with the perception's overlay), labelled."""
    import cv2

    firsts = {}
    for r in results:
        firsts.setdefault((r.scene.dlo, r.scene.angle_deg), r)
    keys = sorted(firsts, key=lambda k: (PAPER_DLOS.index(k[0]) if k[0] in PAPER_DLOS else 99, k[1]))
    angles = sorted({k[1] for k in keys})
    columns = columns or len(angles)
    w, h = tile_px
    rows = math.ceil(len(keys) / columns)
    sheet = np.full((rows * (h + 22), columns * w, 3), 255, np.uint8)
    for i, key in enumerate(keys):
        r = firsts[key]
        tile = (
            np.full((h, w, 3), 200, np.uint8)
            if r.frame is None
            else cv2.resize(r.frame, (w, h), interpolation=cv2.INTER_AREA)
        )
        y, x = (i // columns) * (h + 22), (i % columns) * w
        sheet[y : y + h, x : x + w] = tile
        verdict = "inserted" if r.success else (r.failed_stage or "failed")
        cv2.putText(
            sheet,
            f"{key[0].replace('_', ' ')} {key[1]:.0f} deg: {verdict}",
            (x + 4, y + h + 16),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    cv2.imwrite(str(path), sheet)
