"""Table II's twin-search row as Ray tasks of one evaluation batch each (issue 19, item 3).

A twin-search evaluation costs 30-60 min of a 2-core machine per policy at 512 episodes, nearly all
of it in the search, and its batches are independent: a batch's scenes are the evaluation's seeded
stream's draw for that batch, and the search seeds a batch's looks and decisions by its index
(``models.policy_eval.twin_search_batch``). So `dlo policy eval --method twin-search --ray` runs each
(policy, batch) as a task (``batch_task``) and gathers the same outcomes, by-flex bins and log
lines as the local run, for the same seeds; `--workers N` runs the same tasks as N processes of this
machine (``workbench.local_pool``). The search library travels as bytes with each task, as the
policy does, so every task proposes from the driver's library. Each task asks the bridge's planner
(``workbench.policy_reach.arm_plannable``), as the local CLI does.
"""

from __future__ import annotations

import json
import math
import pathlib

from models.policy_eval import EVAL_BATCH_SCENES


def batch_task(
    policy: bytes,
    name: str,
    theta: str,
    episodes: int,
    seed: int,
    batch: int,
    layout: str,
    ring_radius_m,
    config,
    num_envs,
    library: bytes | None = None,
) -> dict:
    """A Ray task's body: ``twin_search_batch`` for the policy whose file's bytes (and name) came
    along, with the search library's bytes if it has one (a node has none of the driver's files)."""
    import dataclasses
    import tempfile

    from models.insertion_policy import load_policy
    from models.policy_eval import twin_search_batch
    from models.twin_search import SearchConfig
    from workbench.policy_reach import arm_plannable

    config = config or SearchConfig()
    with tempfile.TemporaryDirectory(prefix="dlo-search-") as tmp:
        path = pathlib.Path(tmp) / name
        path.write_bytes(policy)
        model = load_policy(path, expect_flexibility=True)
        config = dataclasses.replace(config, library="none")
        if library is not None:
            (pathlib.Path(tmp) / "library.npz").write_bytes(library)
            config = dataclasses.replace(config, library=str(pathlib.Path(tmp) / "library.npz"))
        return twin_search_batch(
            model, theta, episodes, seed, batch, layout, arm_plannable(layout), config, ring_radius_m, num_envs
        )


def run_search_eval(
    cluster,
    policy_paths,
    theta: str,
    episodes: int,
    seed: int,
    layout: str = "arm",
    ring_radius_m: float | None = 0.01,
    log_paths=None,
    config=None,
    num_envs: int = EVAL_BATCH_SCENES,
    quiet: bool = False,
) -> list[dict]:
    """Per policy, its ``episodes`` scenes' "success", "avg_distance_cm" and "f_true_per_m" in the
    local run's order, from one task per batch on ``cluster`` (``workbench.cluster.Cluster``, or
    ``workbench.local_pool.LocalPool`` for `--workers`).
    ``log_paths[k]``: policy k's twin-search log, appended as its batches arrive (a later failure or
    Ctrl-C keeps them) and rewritten in batch order at the end, as the local run writes it."""
    from models.search_library import travelling
    from models.twin_search import SearchConfig
    from workbench.cluster import Task

    per_task = min(num_envs, episodes)
    batches = math.ceil(episodes / per_task)
    paths = [pathlib.Path(p) for p in policy_paths]
    logs = [None] * len(paths) if log_paths is None else [pathlib.Path(p) for p in log_paths]
    for log in logs:
        if log is not None:
            log.parent.mkdir(parents=True, exist_ok=True)
            log.write_text("")
    tasks, index = [], []
    for k, path in enumerate(paths):
        data = path.read_bytes()
        library = travelling((config or SearchConfig()).library, layout, path.name)  # the driver's, read once
        for b in range(batches):
            args = (data, path.name, theta, episodes, seed, b, layout, ring_radius_m, config, num_envs, library)
            tasks.append(Task(f"policy {k} ({path.name}) batch {b + 1}/{batches}", batch_task, args))
            index.append(k)

    def write(t: int, result: dict) -> None:
        if logs[index[t]] is not None and result["log"]:
            with open(logs[index[t]], "a") as fh:
                fh.write("\n".join(json.dumps(line) for line in result["log"]) + "\n")

    results = cluster.run(tasks, f"twin search {theta} θ", quiet, on_result=write)
    out = []
    for k in range(len(paths)):
        mine = [r for r, i in zip(results, index) if i == k]  # the tasks' order: batch order
        gathered = {key: [x for r in mine for x in r[key]] for key in ("success", "avg_distance_cm", "f_true_per_m")}
        if logs[k] is not None:
            logs[k].write_text("".join(json.dumps(line) + "\n" for r in mine for line in r["log"]))
        out.append(gathered)
    return out
