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

import pathlib

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sim.env import DLOInsertionEnv, TaskConfig
from sim.primitive import layout_config

_F_TABLE: dict | None = None

SHIPPED_POLICY_DIR = pathlib.Path(__file__).resolve().parent.parent / "static" / "models" / "policies"
"""Small actor-only exports of the trained policies (`dlo policy export`), one per setting and seed."""
DEFAULT_POLICY_PATH = SHIPPED_POLICY_DIR / "arm_theta-rand_flex-true_seed-1.pt"
"""The shipped "Ours w/ f, rand theta" policy the workbench loads: of the three seeds, the one with
the best validation success (83 % of 128 validation scenes, `dlo reproduce`'s history.json), chosen
on the validation scenes, never on Table II's."""
EXPORT_FORMAT = "dlo-sac-actor/1"


class PolicyLoadError(ValueError):
    """A policy checkpoint is missing, corrupt or was trained for another observation."""


def shipped_policy_path(theta: str, flex: str, seed: int, folder=SHIPPED_POLICY_DIR,
                        layout: str = "arm") -> pathlib.Path:
    """The exported policy of one task layout, setting (flex 'true', or 'none' / 'false') and seed in
    ``folder`` (default: the shipped one); the one naming `dlo policy export`, eval and reproduce
    share. The layout leads the name: an arm policy's actions mean other poses in the paper layout."""
    return pathlib.Path(folder) / f"{layout}_theta-{theta}_flex-{'true' if flex == 'true' else 'false'}_seed-{seed}.pt"


def policy_layout(model) -> str:
    """The task layout a loaded policy was trained in: its export's metadata, else the arm's (every
    policy exported before the paper layout existed was an arm policy)."""
    return str(getattr(model, "meta", {}).get("layout", "arm"))


def export_policy(model, path, meta: dict) -> pathlib.Path:
    """Write the actor of a trained SAC (float16 weights, a few hundred kB) with its metadata.

    The critics, optimiser states and replay buffer are training state; acting needs the actor only.
    """
    import torch

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().to(torch.float16) for k, v in model.policy.actor.state_dict().items()}
    torch.save({"format": EXPORT_FORMAT, "actor": state, "observation_dim": int(model.observation_space.shape[0]),
                "net_arch": list(model.policy.net_arch) if isinstance(model.policy.net_arch, list) else model.policy.net_arch,
                "meta": meta}, path)
    return path


def _load_export(path: pathlib.Path):
    import torch
    from stable_baselines3.sac.policies import SACPolicy

    from sim.env import NUM_PARTICLES, observation_space

    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != EXPORT_FORMAT:
        raise PolicyLoadError(f"{path} is not a policy written by `dlo policy export` (format {EXPORT_FORMAT})")
    obs_dim = int(blob["observation_dim"])
    if obs_dim not in (2 * NUM_PARTICLES + 4, 2 * NUM_PARTICLES + 5):
        raise PolicyLoadError(f"policy {path} expects observations of size {obs_dim}; this task has "
                              f"{2 * NUM_PARTICLES + 4} (+1 with f)")
    import gymnasium as gym

    policy = SACPolicy(observation_space(obs_dim == 2 * NUM_PARTICLES + 5), gym.spaces.Box(-1.0, 1.0, (7,)),
                       lr_schedule=lambda _: 0.0, net_arch=blob["net_arch"])
    policy.actor.load_state_dict({k: v.float() for k, v in blob["actor"].items()})
    policy.set_training_mode(False)
    policy.meta = blob.get("meta", {})
    return policy


def load_policy(path=DEFAULT_POLICY_PATH, expect_flexibility: bool | None = None, expect_layout: str | None = None):
    """Load a policy (an exported ``.pt`` actor or a full SB3 SAC ``.zip``) for CPU inference.

    Returns an object with SB3's ``predict(obs, deterministic=True)`` and ``observation_space``;
    raises PolicyLoadError saying what to do when the file is missing, corrupt or mismatched.
    """
    from sim.env import NUM_PARTICLES

    path = pathlib.Path(path)
    if not path.is_file():
        raise PolicyLoadError(f"policy checkpoint {path} does not exist: train one with `dlo policy train` "
                              f"(or `dlo reproduce`) and write it with `dlo policy export`")
    try:
        if path.suffix == ".zip":
            from stable_baselines3 import SAC

            model = SAC.load(path, device="cpu")
        else:
            model = _load_export(path)
    except PolicyLoadError:
        raise
    except Exception as exc:  # a truncated file, a foreign pickle: say which file
        raise PolicyLoadError(f"cannot load policy {path}: {type(exc).__name__}: {exc}") from exc
    dim = model.observation_space.shape[0]
    base = 2 * NUM_PARTICLES + 4
    if dim not in (base, base + 1) or model.action_space.shape != (7,):
        raise PolicyLoadError(f"policy {path} expects observations of size {dim} and actions "
                              f"{model.action_space.shape}; this task has {base} (+1 with f) and (7,)")
    if expect_flexibility is not None and (dim == base + 1) != expect_flexibility:
        raise PolicyLoadError(f"policy {path} was trained {'with' if dim == base + 1 else 'without'} the "
                              f"flexibility input, but {'with' if expect_flexibility else 'without'} was asked for")
    if path.suffix == ".zip":  # a training checkpoint: its run's history.json names the layout
        try:
            import json

            model.meta = {"layout": json.loads((path.parent / "history.json").read_text())["config"]["layout"]}
        except (OSError, KeyError, ValueError, TypeError):
            model.meta = {}
    if expect_layout is not None and policy_layout(model) != expect_layout:
        raise PolicyLoadError(f"policy {path} was trained in the {policy_layout(model)!r} task layout, not "
                              f"{expect_layout!r}: its actions would mean other poses; pass --layout "
                              f"{policy_layout(model)} or a {expect_layout} policy")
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
                 reset_options: dict | None = None, layout: str = "arm"):
        task, provider = make_task(theta, flex)
        self.env = DLOInsertionEnv(num_envs, task=task, primitive=layout_config(layout), flexibility_fn=provider)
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
