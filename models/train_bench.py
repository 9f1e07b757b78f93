"""``dlo bench train``: what a SAC training step costs on a device, for several runs at once.

The reproduction's SAC stage is twelve runs of the same loop (``models.policy_train.train``): one
batched step of the scenes (the simulation), then one gradient step per collected episode. Each
run here is that loop, SB3's own ``learn`` with the training's ``make_sac``, in a process of its
own as ``dlo reproduce --parallel K`` starts them (`dlo bench train` runs them through
``workbench.local_pool``, one BLAS thread each). After a warm-up (compilation, CUDA's start) the runs wait for one another, then each times
``steps`` iterations of the loop and one validation. Why: issue 19's ten-minute GPU reproduction
depends on how an update's cost and the simulation scale when runs share one GPU, which one run's
history.json cannot tell.

``projected_sac_stage_s`` multiplies these rates out to a whole stage (``runs_total`` runs of the
budget's episodes, ``runs`` at a time): a projection from measured rates, not a measured stage.
"""

from __future__ import annotations

import math
import pathlib
import statistics
import time

from models.policy_train import TrainConfig, make_sac

WARM_ITERATIONS = 2
"""Untimed loop iterations first: the kernels' compilation or cache load, CUDA's and cuBLAS's start."""
BARRIER_TIMEOUT_S = 600.0


def time_training_loop(
    record: dict, steps: int, net_device: str | None, barrier: str | None, runs: int, profile: bool = False
) -> dict:
    """One run's loop, timed: a worker process's task (module level, so that spawn can import it).
    ``record`` is a ``TrainConfig.record()``; ``barrier`` a folder where the ``runs`` runs meet.
    ``profile``: also one batch of updates under torch's profiler, its table of operators (where
    an update's milliseconds go: kernels, copies, synchronisations)."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from models.insertion_policy import InsertionVecEnv
    from models.policy_eval import evaluate

    config = TrainConfig(**record)
    venv = InsertionVecEnv(
        config.num_envs, config.theta, config.flex, seed=config.seed, layout=config.layout, device=config.device
    )
    model = make_sac(config, venv, net_device=net_device)
    model.learning_starts = 0  # updates from the first batch: the buffer's fill does not change their cost
    cuda = model.device.type == "cuda"
    update_s = [0.0]
    sb3_train = model.train

    def timed_train(gradient_steps: int, batch_size: int = 64) -> None:
        t = time.perf_counter()
        sb3_train(gradient_steps=gradient_steps, batch_size=batch_size)
        if cuda:  # the queued kernels are the update's cost too
            torch.cuda.synchronize(model.device)
        update_s[0] += time.perf_counter() - t

    model.train = timed_train
    marks = []  # (wall clock, perf counter, simulation s, update s) after each collected batch

    class Marks(BaseCallback):
        def _on_step(self) -> bool:
            if len(marks) == WARM_ITERATIONS - 1 and barrier is not None:
                _meet(pathlib.Path(barrier), config.seed, runs)
            marks.append((time.time(), time.perf_counter(), venv.step_seconds, update_s[0]))
            return True

    model.learn(total_timesteps=(WARM_ITERATIONS + steps) * config.num_envs, callback=Marks())
    (w0, p0, s0, u0), (w1, p1, s1, u1) = marks[WARM_ITERATIONS - 1], marks[WARM_ITERATIONS - 1 + steps]
    t = time.perf_counter()
    evaluate(model, config.theta, config.flex, config.eval_episodes, seed=1, layout=config.layout, device=config.device)
    validation_s = time.perf_counter() - t
    wall_s, updates = p1 - p0, steps * model.gradient_steps
    profile_table = _profiled_updates(model, sb3_train, cuda) if profile else None
    return {
        "seed": config.seed,
        "iteration_s": wall_s / steps,
        "sim_s_per_step": (s1 - s0) / steps,
        "ms_per_update": 1000.0 * (u1 - u0) / updates,
        "rest_s_per_step": (wall_s - (s1 - s0) - (u1 - u0)) / steps,
        "updates_per_s": updates / wall_s,
        "validation_s": validation_s,
        "interval": [w0, w1],
        "net_device": str(model.device),
        **({"profile": profile_table} if profile else {}),
    }


def _profiled_updates(model, sb3_train, cuda: bool) -> str:
    """One train() call of SB3 (gradient_steps updates) under torch.profiler: the operators' table."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        sb3_train(gradient_steps=model.gradient_steps, batch_size=model.batch_size)
        if cuda:
            torch.cuda.synchronize(model.device)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20)


def _meet(folder: pathlib.Path, seed: int, runs: int) -> None:
    """Wait until all ``runs`` runs have warmed up, so that their timed iterations overlap."""
    (folder / f"ready-{seed}").touch()
    deadline = time.monotonic() + BARRIER_TIMEOUT_S
    while len(list(folder.glob("ready-*"))) < runs and time.monotonic() < deadline:
        time.sleep(0.05)


def summarize(config: TrainConfig, per_run: list[dict], runs_total: int) -> dict:
    """One row: the runs' medians, their total update rate, how far their timed spans overlapped
    and the projected SAC stage."""
    med = {
        key: statistics.median(r[key] for r in per_run)
        for key in per_run[0]
        if key not in ("interval", "seed", "net_device", "profile")
    }
    starts, ends = [r["interval"][0] for r in per_run], [r["interval"][1] for r in per_run]
    spans = [e - s for s, e in zip(starts, ends)]
    k = len(per_run)
    iterations = config.episodes / config.num_envs
    validations = config.episodes // config.eval_every_episodes
    run_s = iterations * med["iteration_s"] + validations * med["validation_s"]
    return {
        "device": config.device,
        "net_device": per_run[0]["net_device"],
        "runs": k,
        "envs": config.num_envs,
        **{key: round(value, 4) for key, value in med.items()},
        "updates_per_s_total": round(sum(r["updates_per_s"] for r in per_run), 1),
        "overlap": round(max(0.0, min(ends) - max(starts)) / max(statistics.mean(spans), 1e-9), 3),
        "runs_total": runs_total,
        "episodes": config.episodes,
        "projected_run_s": round(run_s, 1),
        "projected_sac_stage_s": round(math.ceil(runs_total / k) * run_s, 1),
        "per_run": per_run,
    }
