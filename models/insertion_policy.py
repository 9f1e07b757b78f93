"""SAC on the insertion task: the SB3 vectorised env over one batched simulator, training, evaluation.

``InsertionVecEnv`` adapts ``sim.env.DLOInsertionEnv`` (E scenes, one batched rollout per step) to
SB3's ``VecEnv``: every episode is one decision, so every step ends all E episodes and the next
observations come from freshly randomised scenes. Flexibility observations (``sim.env.Flexibility``):
``GIVEN`` is the label of ``models.flex_data`` (eq. (2) on the settled n = 20 rope), looked up from
a table over EI / rho because the static shape depends on that ratio only; ``NONE`` is Ours w/o f;
``RANDOM`` shows a uniformly random f: the paper's Random f baseline is a policy trained with the
true f and evaluated this way. ``SETTINGS`` are the four trained settings (theta x with/without f).

The workbench loads the shipped policy with ``load_policy`` and builds its input with
``sim.env.observation``.

Imports sim and models, never workbench.
"""

from __future__ import annotations

import pathlib
import time

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sim.env import DLOInsertionEnv, Flexibility, TaskConfig, observation_dim, observation_has_flexibility
from sim.primitive import ACTION_DIM, layout_config

_F_TABLE: dict | None = None

SHIPPED_POLICY_DIR = pathlib.Path(__file__).resolve().parent.parent / "static" / "models" / "policies"
"""Small actor-only exports of the trained policies (`dlo policy export`), one per setting and seed."""
EXPORT_FORMAT = "dlo-sac-actor/1"
THETAS = ("rand", "fix")
"""The ring-angle settings: random in [0, 3 pi / 4], or fixed at pi / 2 (``sim.env.TaskConfig.theta``)."""
SETTINGS = tuple((theta, flex) for theta in THETAS for flex in (Flexibility.GIVEN, Flexibility.NONE))
"""The four trained settings (theta, flexibility input), in Table II's order; `dlo reproduce`
trains each and `dlo policy eval` loads each."""


class PolicyLoadError(ValueError):
    """A policy checkpoint is missing, corrupt or was trained for another observation."""


def shipped_policy_path(theta: str, flex, seed: int, folder=SHIPPED_POLICY_DIR, layout: str = "arm") -> pathlib.Path:
    """The exported policy of one task layout, setting (the flexibility input a policy was trained
    with, any spelling of ``Flexibility``) and seed in ``folder`` (default: the shipped one); the one
    naming `dlo policy export`, eval and reproduce share. The layout leads the name: an arm
    policy's actions mean other poses in the paper layout."""
    word = Flexibility.parse(flex).trained.flag_word
    return pathlib.Path(folder) / f"{layout}_theta-{theta}_flex-{word}_seed-{seed}.pt"


DEFAULT_POLICY_PATH = shipped_policy_path("rand", Flexibility.GIVEN, 1)
"""The shipped "Ours w/ f, rand theta" policy the workbench loads: of the three seeds, the one with
the best validation success (83 % of 128 validation scenes, `dlo reproduce`'s history.json), chosen
on the validation scenes, never on Table II's."""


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
    torch.save(
        {
            "format": EXPORT_FORMAT,
            "actor": state,
            "observation_dim": int(model.observation_space.shape[0]),
            "net_arch": list(model.policy.net_arch)
            if isinstance(model.policy.net_arch, list)
            else model.policy.net_arch,
            "meta": meta,
        },
        path,
    )
    return path


def _load_export(path: pathlib.Path):
    import torch
    from stable_baselines3.sac.policies import SACPolicy

    from sim.env import observation_space

    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != EXPORT_FORMAT:
        raise PolicyLoadError(f"{path} is not a policy written by `dlo policy export` (format {EXPORT_FORMAT})")
    try:
        with_f = observation_has_flexibility(int(blob["observation_dim"]))
    except ValueError as exc:
        raise PolicyLoadError(f"policy {path} expects {exc}") from None
    import gymnasium as gym

    policy = SACPolicy(
        observation_space(with_f),
        gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,)),
        lr_schedule=lambda _: 0.0,
        net_arch=blob["net_arch"],
    )
    policy.actor.load_state_dict({k: v.float() for k, v in blob["actor"].items()})
    policy.set_training_mode(False)
    policy.meta = blob.get("meta", {})
    return policy


def load_policy(path=DEFAULT_POLICY_PATH, expect_flexibility: bool | None = None, expect_layout: str | None = None):
    """Load a policy (an exported ``.pt`` actor or a full SB3 SAC ``.zip``) for CPU inference.

    Returns an object with SB3's ``predict(obs, deterministic=True)`` and ``observation_space``;
    raises PolicyLoadError saying what to do when the file is missing, corrupt or mismatched.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise PolicyLoadError(
            f"policy checkpoint {path} does not exist: train one with `dlo policy train` "
            f"(or `dlo reproduce`) and write it with `dlo policy export`"
        )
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
    if dim not in (observation_dim(False), observation_dim(True)) or model.action_space.shape != (ACTION_DIM,):
        raise PolicyLoadError(
            f"policy {path} expects observations of size {dim} and actions "
            f"{model.action_space.shape}; this task has {observation_dim(False)} (+1 with f) and "
            f"({ACTION_DIM},)"
        )
    with_f = observation_has_flexibility(dim)
    if expect_flexibility is not None and with_f != expect_flexibility:
        raise PolicyLoadError(
            f"policy {path} was trained {'with' if with_f else 'without'} the "
            f"flexibility input, but {'with' if expect_flexibility else 'without'} was asked for"
        )
    if path.suffix == ".zip":  # a training checkpoint: its run's history.json names the layout
        try:
            import json

            model.meta = {"layout": json.loads((path.parent / "history.json").read_text())["config"]["layout"]}
        except (OSError, KeyError, ValueError, TypeError):
            model.meta = {}
    model.source_name = path.name  # which file: the twin search finds the policy's own library by it
    if expect_layout is not None and policy_layout(model) != expect_layout:
        raise PolicyLoadError(
            f"policy {path} was trained in the {policy_layout(model)!r} task layout, not "
            f"{expect_layout!r}: its actions would mean other poses; give a policy of the "
            f"{expect_layout} layout (or --layout {policy_layout(model)}, where the command takes it)"
        )
    return model


def observes_flexibility(model) -> bool:
    """Whether a loaded policy takes f as its last input."""
    return model.observation_space.shape[0] == observation_dim(True)


def true_flexibility(materials) -> np.ndarray:
    """Label f [1/m] of each material, interpolated in log(EI / rho) on one batched table."""
    global _F_TABLE
    from models.flex_data import flexibility_table

    if _F_TABLE is None:
        _F_TABLE = flexibility_table()
    grid = np.log(np.asarray(_F_TABLE["ratio_grid"]))
    ratio = np.log([m.bend_stiffness_nm2 / m.linear_density_kg_per_m for m in materials])
    return np.interp(ratio, grid, np.asarray(_F_TABLE["f_grid"]))


def make_task(theta: str, flex) -> tuple[TaskConfig, object]:
    """Task config and flexibility provider for theta in {fix, rand} and a ``Flexibility`` (any
    spelling): GIVEN observes the true label."""
    flex = Flexibility.parse(flex)
    return TaskConfig(theta=theta, flexibility=flex), (true_flexibility if flex is Flexibility.GIVEN else None)


class InsertionVecEnv(VecEnv):
    """SB3 VecEnv whose E sub-environments are the scenes of one batched simulator."""

    def __init__(
        self,
        num_envs: int,
        theta: str = "rand",
        flex=Flexibility.GIVEN,
        seed: int = 0,
        reset_options: dict | None = None,
        layout: str = "arm",
        device: str | None = None,
    ):
        """``device``: the Warp device that simulates the scenes (default the CPU)."""
        task, provider = make_task(theta, flex)
        self.env = DLOInsertionEnv(
            num_envs, task=task, primitive=layout_config(layout), flexibility_fn=provider, device=device
        )
        super().__init__(num_envs, self.env.observation_space, self.env.action_space)
        self.step_seconds = 0.0
        """Wall time spent in ``step_wait`` (the batched rollout and the next batch's scenes) [s]."""
        self._seed = seed
        self._reset_options = reset_options
        self._actions = None
        self._obs = None

    def reset(self):
        self._obs = self.env.reset_batch(seed=self._seed, options=self._reset_options)
        self._seed = None  # later resets continue the same random stream
        return self._obs

    def skip(self, batches: int):
        """Draw ``batches`` batches of scenes without running them (the stream is the one ``step``
        continues: a rollout draws nothing from it); the observation of the batch now held."""
        for _ in range(int(batches)):
            self._obs = self.env.reset_batch(options=self._reset_options)
        return self._obs

    def step_async(self, actions):
        self._actions = np.asarray(actions)

    def step_wait(self):
        t0 = time.perf_counter()
        rewards, infos = self.env.step_batch(self._actions)
        for info, obs in zip(infos, self._obs):
            info["terminal_observation"] = obs
            info["TimeLimit.truncated"] = False
        self._obs = self.env.reset_batch(options=self._reset_options)
        self.step_seconds += time.perf_counter() - t0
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
