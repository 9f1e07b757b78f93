"""Training SAC (stable-baselines3) on the batched insertion task, with evaluation, logs and curve.

Every episode is one decision (an open-loop primitive), so SAC here learns a contextual bandit:
the discount never matters (every transition is terminal). SB3's defaults stand except three,
each argued at its field of ``TrainConfig``: the update-to-data ratio, the initial entropy
coefficient and a learning rate that decays to zero.

``TrainConfig`` is the one place of a run's settings and their defaults: `dlo policy train`
builds its flags from its fields, and `dlo reproduce` states its budgets as TrainConfigs. Importing
this module loads no SB3 or torch (``train`` does), so the command line can read the defaults.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil
import time

import numpy as np

from sim.env import Flexibility

VALIDATION_SEED = 10_000
"""Seed of the scenes of the periodic evaluations (the validation set); Table II and the angle
figure evaluate on other scenes (seed 12345 by default), so selecting a checkpoint on these does
not touch the reported figures."""


@dataclasses.dataclass
class TrainConfig:
    """One SAC run; the defaults are `dlo policy train`'s."""

    layout: str = "arm"
    """Task layout (``sim.primitive.LAYOUTS``): "arm" or "paper"."""
    theta: str = "rand"
    """Ring angle: "rand" or "fix" (``sim.env.TaskConfig.theta``)."""
    flex: Flexibility = Flexibility.GIVEN
    """The flexibility input: GIVEN (Ours w/ f) or NONE (Ours w/o f); any spelling
    ``Flexibility.parse`` reads. Random f evaluates a GIVEN policy, it is never trained."""
    seed: int = 0
    episodes: int = 8192
    """Training episodes, one primitive each (`dlo reproduce` trains its policies for 12,288)."""
    num_envs: int = 64
    """Scenes simulated per batched step."""
    eval_every_episodes: int = 2048
    """Episodes between evaluations on the validation scenes (each one a checkpoint)."""
    eval_episodes: int = 256
    """Validation scenes per evaluation."""
    out_dir: str = "runs/policy"
    updates_per_episode: float = 1.0
    """Gradient steps per collected episode. SB3's SAC default (train_freq 1, gradient_steps 1) is
    one update per transition for a single env; with E batched scenes per step that default
    would give 1/E, so gradient_steps = E keeps SAC's update-to-data ratio of one."""
    initial_entropy_coefficient: float = 0.05
    """SB3 tunes the entropy coefficient automatically from 1.0. That start suits rewards summed
    over long episodes; here one decision earns a reward of order one, an entropy bonus of 1.0
    outweighs it for thousands of updates and the deterministic policy gets worse while it
    decays (measured: 46 % -> 19 % success over 4096 episodes). Auto-tuning stays on."""

    learning_rate: float = 3e-4
    """SB3's SAC default, decayed linearly to zero over the run (``learning_rate_decay``)."""
    learning_rate_decay: bool = True
    """At a constant rate the deterministic policy of this bandit swings between consecutive
    batches of updates: one run's policy scored 81 % on the 512 Table II scenes before the last 64
    gradient steps and 39 % after them. A linear decay to zero (rl-zoo's ``lin_`` schedules) lets
    the last updates settle the policy instead of throwing it."""

    device: str = "cpu"
    """Where the run computes: the Warp device that simulates its scenes (training and validation)
    and the torch device of SB3's networks, "cpu" or "cuda:N". The algorithm and budget are the
    same on either; float rounding differs, so runs are comparable in distribution, not bit for
    bit."""

    def __post_init__(self):
        self.flex = Flexibility.parse(self.flex)
        counts = {
            "episodes (--episodes)": self.episodes,
            "num_envs (--envs)": self.num_envs,
            "eval_every_episodes (--eval-every)": self.eval_every_episodes,
            "eval_episodes (--eval-episodes)": self.eval_episodes,
        }
        for name, value in counts.items():  # before any work: a run of none trains nothing
            if int(value) != value or value < 1:
                raise ValueError(f"{name} = {value}: give a whole number of at least 1")
        if not self.updates_per_episode > 0:
            raise ValueError(f"updates_per_episode = {self.updates_per_episode}: give a positive number")

    def run_name(self) -> str:
        return f"sac_{self.layout}_theta-{self.theta}_flex-{self.flex.record_word}_seed-{self.seed}"

    def record(self) -> dict:
        """The settings as history.json keeps them (the flexibility as ``record_word``)."""
        return {**dataclasses.asdict(self), "flex": self.flex.record_word}


def train(config: TrainConfig, progress=None) -> dict:
    """Train SAC and return the evaluation history; writes final.zip, checkpoints, TensorBoard
    logs, history.json and training_curve.png under ``out_dir/run_name``."""
    from stable_baselines3.common.callbacks import BaseCallback

    from models.insertion_policy import InsertionVecEnv
    from models.policy_eval import evaluate

    if config.flex is not config.flex.trained:
        raise ValueError(
            f"flex = {config.flex.record_word!r}: train with 'true' or 'none' (Random f evaluates a 'true' policy)"
        )
    check_device(config.device)
    out = pathlib.Path(config.out_dir) / config.run_name()
    out.mkdir(parents=True, exist_ok=True)
    venv = InsertionVecEnv(
        config.num_envs, config.theta, config.flex, seed=config.seed, layout=config.layout, device=config.device
    )
    model = make_sac(config, venv, tensorboard_dir=out / "tb")
    history = []

    class EvalCallback(BaseCallback):
        """Periodic evaluation at the paper's 1 cm ring radius, logged to TensorBoard."""

        def __init__(self):
            super().__init__()
            self.next_eval = config.eval_every_episodes
            self.evaluation_s = 0.0  # wall time of the validations [s]

        def _on_step(self) -> bool:
            episodes = self.num_timesteps
            if progress is not None:
                progress(episodes)
            infos = self.locals.get("infos") or []
            if infos:  # every reward term of eq. (3), the success rate and distance of the batch
                for name in sorted({k for i in infos for k in i["reward_terms"]}):
                    self.logger.record(
                        f"reward/{name}", float(np.mean([i["reward_terms"].get(name, 0.0) for i in infos]))
                    )
                self.logger.record("train/success_rate", float(np.mean([i["success"] for i in infos])))
                self.logger.record("train/avg_distance_cm", float(np.mean([i["avg_distance_cm"] for i in infos])))
            if episodes >= self.next_eval:
                self.next_eval += config.eval_every_episodes
                t_eval = time.time()
                r = evaluate(
                    self.model,
                    config.theta,
                    config.flex,
                    config.eval_episodes,
                    seed=VALIDATION_SEED,
                    layout=config.layout,
                    device=config.device,
                )
                self.evaluation_s += time.time() - t_eval
                r["episodes_trained"] = episodes
                history.append(r)
                self.logger.record("eval/success_rate", r["success_rate"])
                self.logger.record("eval/avg_distance_cm", r["avg_distance_cm"])
                self.model.save(out / f"checkpoint_{episodes}")
            return True

    (out / "best.zip").unlink(missing_ok=True)  # an earlier run's in a reused folder must not ship
    t0 = time.time()
    callback = EvalCallback()
    model.learn(total_timesteps=config.episodes, callback=callback, tb_log_name="sac")
    model.save(out / "final")
    wall_s = time.time() - t0
    time_s = {  # where the run's wall time went
        "simulation": venv.step_seconds,
        "evaluation": callback.evaluation_s,
        "gradient_steps_and_rest": max(0.0, wall_s - venv.step_seconds - callback.evaluation_s),
    }
    (out / "history.json").write_text(
        json.dumps({"config": config.record(), "history": history, "wall_s": wall_s, "time_s": time_s}, indent=1)
    )
    plot_curve(
        history,
        out / "training_curve.png",
        f"{config.layout} layout, theta {config.theta}, flex {config.flex.record_word}",
    )
    result = {"out_dir": str(out), "history": history, "wall_s": wall_s, "time_s": time_s, "model": model}
    if history:  # the checkpoint best_checkpoint(out) would read back from history.json
        best = best_entry(history)
        shutil.copyfile(out / f"checkpoint_{best['episodes_trained']}.zip", out / "best.zip")
        result["best_episodes"] = best["episodes_trained"]
    return result


def make_sac(config: TrainConfig, venv, tensorboard_dir=None, net_device: str | None = None):
    """The run's SB3 SAC on ``venv``: what ``train`` fits, and what `dlo bench train` times.
    ``net_device`` puts the networks elsewhere than the scenes (default ``config.device``)."""
    from stable_baselines3 import SAC

    return SAC(
        "MlpPolicy",
        venv,
        seed=config.seed,
        verbose=0,
        tensorboard_log=None if tensorboard_dir is None else str(tensorboard_dir),
        gradient_steps=max(1, int(round(config.updates_per_episode * config.num_envs))),
        ent_coef=f"auto_{config.initial_entropy_coefficient}",
        learning_rate=_learning_rate_schedule(config),
        device=net_device or config.device,
    )


def check_device(device: str) -> None:
    """Refuse a device this machine cannot run before any work, with the fix in the message."""
    if device == "cpu":
        return
    if not device.startswith("cuda"):
        raise ValueError(f"device = {device!r}: choose 'cpu' or 'cuda:N'")
    import torch
    import warp as wp

    wp.config.quiet = True
    wp.init()
    if not (torch.cuda.is_available() and wp.is_cuda_available()):
        raise ValueError(
            f"device = {device!r}, but this machine has no CUDA GPU that both torch "
            f"({'sees one' if torch.cuda.is_available() else 'sees none'}) and Warp "
            f"({'sees one' if wp.is_cuda_available() else 'sees none'}) can use: train with --device cpu"
        )
    index = int(device.split(":")[1]) if ":" in device else 0
    if index >= torch.cuda.device_count():
        raise ValueError(f"device = {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")


def best_checkpoint(run_dir) -> tuple[pathlib.Path, dict]:
    """The checkpoint of a run with the highest validation success rate and its history entry:
    what ``dlo policy train --export`` ships. Why: a run's policy drifts between evaluations by more
    than the seeds differ (one rand-theta run: 79 % on the Table II scenes at 3,072 episodes, 70 %
    at the end), so the last one is not the one to ship."""
    run_dir = pathlib.Path(run_dir)
    try:
        history = json.loads((run_dir / "history.json").read_text())["history"]
        if not isinstance(history, list) or not all(isinstance(h, dict) and "success_rate" in h for h in history):
            raise ValueError("its history is not a list of evaluations")
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise ValueError(
            f"{run_dir}/history.json (written by `dlo policy train`) is missing or unreadable: {exc}"
        ) from exc
    if not history:
        raise ValueError(f"{run_dir}/history.json has no evaluations; train with --eval-every below --episodes")
    best = best_entry(history)
    path = run_dir / f"checkpoint_{best['episodes_trained']}.zip"
    if not path.is_file():
        raise ValueError(f"{path} (the best validation checkpoint) is missing; re-run `dlo policy train`")
    return path, best


def best_entry(history: list[dict]) -> dict:
    """The evaluation with the highest success rate; the later one on a tie (more training)."""
    return max(reversed(history), key=lambda h: h["success_rate"])


def _learning_rate_schedule(config: TrainConfig):
    """SB3 learning-rate schedule of the progress remaining (1 at the start, 0 at the end)."""
    rate = float(config.learning_rate)
    if not config.learning_rate_decay:
        return rate
    return lambda progress_remaining: rate * progress_remaining


def plot_curve(history: list[dict], path: pathlib.Path, title: str) -> None:
    """Success rate and average distance against training episodes (the paper's curve figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    x = [h["episodes_trained"] for h in history]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    best = best_entry(history)
    axes[0].plot(
        x,
        [100 * h["success_rate"] for h in history],
        marker="o",
        label=f"validation ({history[0].get('episodes', '?')} scenes, seed {VALIDATION_SEED})",
    )
    axes[0].plot(
        [best["episodes_trained"]], [100 * best["success_rate"]], "r*", markersize=14, label="best: what --export ships"
    )
    axes[0].legend(fontsize=7, loc="lower right")
    axes[0].set(xlabel="episodes", ylabel="success rate [%]", title=title)
    axes[1].plot(x, [h["avg_distance_cm"] for h in history], marker="o", color="tab:orange")
    axes[1].set(xlabel="episodes", ylabel="avg. distance [cm]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
