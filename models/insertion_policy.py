"""SAC on the insertion task: the SB3 vectorised env over one batched simulator, training, evaluation.

``InsertionVecEnv`` adapts ``sim.env.DLOInsertionEnv`` (E scenes, one batched rollout per step) to
SB3's ``VecEnv``: every episode is one decision, so every step ends all E episodes and the next
observations come from freshly randomised scenes. Flexibility observations: ``"true"`` is the
label of ``models.flex_data`` (eq. (2) on the settled n = 20 rope), looked up from a table over
EI / rho because the static shape depends on that ratio only; ``"none"`` is Ours w/o f;
``"random"`` shows a uniformly random f: the paper's Random f baseline is a policy trained with
the true f and evaluated this way.

The workbench loads the shipped policy with ``load_policy`` and builds its input with
``sim.env.observation``.

Imports sim and models, never workbench.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sim.env import DLOInsertionEnv, TaskConfig

_F_TABLE: dict | None = None

DEFAULT_POLICY_PATH = pathlib.Path(__file__).resolve().parent.parent / "static" / "models" / "policy_theta-rand_flex-true.zip"
"""The shipped "Ours w/ f, rand theta" policy (written by `dlo reproduce`, copied by `dlo policy ship`)."""


class PolicyLoadError(ValueError):
    """A policy checkpoint is missing, corrupt or was trained for another observation."""


def load_policy(path=DEFAULT_POLICY_PATH, expect_flexibility: bool | None = None):
    """Load an SB3 SAC checkpoint on the CPU; raise PolicyLoadError saying what to do otherwise."""
    from stable_baselines3 import SAC

    from sim.env import NUM_PARTICLES

    path = pathlib.Path(path)
    if not path.is_file():
        raise PolicyLoadError(f"policy checkpoint {path} does not exist: train one with `dlo policy train` "
                              f"or restore the shipped file with `git checkout -- {path.name}`")
    try:
        model = SAC.load(path, device="cpu")
    except Exception as exc:  # a truncated zip, a foreign pickle: say which file
        raise PolicyLoadError(f"cannot load policy {path}: {type(exc).__name__}: {exc}") from exc
    dim = model.observation_space.shape[0]
    base = 2 * NUM_PARTICLES + 4
    if dim not in (base, base + 1) or model.action_space.shape != (7,):
        raise PolicyLoadError(f"policy {path} expects observations of size {dim} and actions "
                              f"{model.action_space.shape}; this task has {base} (+1 with f) and (7,)")
    if expect_flexibility is not None and (dim == base + 1) != expect_flexibility:
        raise PolicyLoadError(f"policy {path} was trained {'with' if dim == base + 1 else 'without'} the "
                              f"flexibility input, but {'with' if expect_flexibility else 'without'} was asked for")
    return model


def observes_flexibility(model) -> bool:
    """Whether a loaded policy takes f as its last input."""
    from sim.env import NUM_PARTICLES

    return model.observation_space.shape[0] == 2 * NUM_PARTICLES + 5


def true_flexibility(materials) -> np.ndarray:
    """Label f [1/m] of each material, interpolated in log(EI / rho) on one batched table."""
    global _F_TABLE
    from models.flex_data import flexibility_table

    if _F_TABLE is None:
        _F_TABLE = flexibility_table()
    grid = np.log(np.asarray(_F_TABLE["ratio_grid"]))
    ratio = np.log([m.bend_stiffness_nm2 / m.linear_density_kg_per_m for m in materials])
    return np.interp(ratio, grid, np.asarray(_F_TABLE["f_grid"]))


def make_task(theta: str, flex: str) -> tuple[TaskConfig, object]:
    """Task config and flexibility provider for theta in {fix, rand}, flex in {true, none, random}."""
    if flex not in ("true", "none", "random"):
        raise ValueError(f"flex = {flex!r}: choose 'true', 'none' or 'random'")
    mode = {"true": "given", "none": "none", "random": "random"}[flex]
    return TaskConfig(theta=theta, flexibility=mode), (true_flexibility if flex == "true" else None)


class InsertionVecEnv(VecEnv):
    """SB3 VecEnv whose E sub-environments are the scenes of one batched simulator."""

    def __init__(self, num_envs: int, theta: str = "rand", flex: str = "true", seed: int = 0,
                 reset_options: dict | None = None):
        task, provider = make_task(theta, flex)
        self.env = DLOInsertionEnv(num_envs, task=task, flexibility_fn=provider)
        super().__init__(num_envs, self.env.observation_space, self.env.action_space)
        self._seed = seed
        self._reset_options = reset_options
        self._actions = None
        self._obs = None

    def reset(self):
        self._obs = self.env.reset_batch(seed=self._seed, options=self._reset_options)
        self._seed = None  # later resets continue the same random stream
        return self._obs

    def step_async(self, actions):
        self._actions = np.asarray(actions)

    def step_wait(self):
        rewards, infos = self.env.step_batch(self._actions)
        for info, obs in zip(infos, self._obs):
            info["terminal_observation"] = obs
            info["TimeLimit.truncated"] = False
        self._obs = self.env.reset_batch(options=self._reset_options)
        return self._obs, rewards.astype(np.float32), np.ones(self.num_envs, dtype=bool), infos

    def close(self):
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.env, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        setattr(self.env, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [getattr(self.env, method_name)(*args, **kwargs)] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))


@dataclasses.dataclass
class TrainConfig:
    theta: str = "rand"
    flex: str = "true"
    seed: int = 0
    episodes: int = 20000
    num_envs: int = 32
    eval_every_episodes: int = 2000
    eval_episodes: int = 256
    out_dir: str = "runs/policy"


def evaluate(model, theta: str, flex: str, episodes: int, seed: int, ring_radius_m: float | None = 0.01,
             num_envs: int = 64, policy=None) -> dict:
    """Success rate and the paper's average distance [cm] over ``episodes`` fresh scenes.

    ``policy(obs, env) -> actions`` overrides the SB3 model (the visual baselines read the env's
    scenes, as a camera would see them).
    """
    options = {"ring_radius_m": ring_radius_m} if ring_radius_m is not None else None
    venv = InsertionVecEnv(num_envs, theta, flex, seed=seed, reset_options=options)
    obs = venv.reset()
    successes, distances = [], []
    while len(successes) < episodes:
        actions = policy(obs, venv.env) if policy is not None else model.predict(obs, deterministic=True)[0]
        obs, _, _, infos = venv.step(actions)
        successes += [bool(i["success"]) for i in infos]
        distances += [float(i["avg_distance_cm"]) for i in infos]
    return {"success_rate": float(np.mean(successes[:episodes])),
            "avg_distance_cm": float(np.mean(distances[:episodes])), "episodes": episodes}


def train(config: TrainConfig, progress=None) -> dict:
    """Train SAC (SB3 defaults) and return the evaluation history; writes model, logs and curve."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    out = pathlib.Path(config.out_dir) / f"sac_theta-{config.theta}_flex-{config.flex}_seed-{config.seed}"
    out.mkdir(parents=True, exist_ok=True)
    venv = InsertionVecEnv(config.num_envs, config.theta, config.flex, seed=config.seed)
    model = SAC("MlpPolicy", venv, seed=config.seed, verbose=0, tensorboard_log=str(out / "tb"))
    history = []

    class EvalCallback(BaseCallback):
        """Periodic evaluation at the paper's 1 cm ring radius, logged to TensorBoard."""

        def __init__(self):
            super().__init__()
            self.next_eval = config.eval_every_episodes

        def _on_step(self) -> bool:
            episodes = self.num_timesteps
            if progress is not None:
                progress(episodes)
            if episodes >= self.next_eval:
                self.next_eval += config.eval_every_episodes
                r = evaluate(self.model, config.theta, config.flex, config.eval_episodes, seed=10_000)
                r["episodes_trained"] = episodes
                history.append(r)
                self.logger.record("eval/success_rate", r["success_rate"])
                self.logger.record("eval/avg_distance_cm", r["avg_distance_cm"])
                self.model.save(out / f"checkpoint_{episodes}")
            return True

    t0 = time.time()
    model.learn(total_timesteps=config.episodes, callback=EvalCallback(), tb_log_name="sac")
    model.save(out / "final")
    (out / "history.json").write_text(json.dumps({"config": dataclasses.asdict(config), "history": history,
                                                 "wall_s": time.time() - t0}, indent=1))
    _plot_curve(history, out / "training_curve.png", f"theta {config.theta}, flex {config.flex}")
    return {"out_dir": str(out), "history": history, "wall_s": time.time() - t0}


def _plot_curve(history: list[dict], path: pathlib.Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    x = [h["episodes_trained"] for h in history]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    axes[0].plot(x, [100 * h["success_rate"] for h in history], marker="o")
    axes[0].set(xlabel="episodes", ylabel="success rate [%]", title=title)
    axes[1].plot(x, [h["avg_distance_cm"] for h in history], marker="o", color="tab:orange")
    axes[1].set(xlabel="episodes", ylabel="avg. distance [cm]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
