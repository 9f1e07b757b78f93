"""The insertion task as a gymnasium environment: one open-loop primitive per episode.

``DLOInsertionEnv`` owns a batched simulator of ``num_envs`` scenes; ``reset`` randomises them as
the paper does (ring position within a 10 cm square, rope start within 10 cm, ring radius
1-2.5 cm, ring angle fixed at pi/2 or in [0, 3 pi/4], materials spanning the presets) and ``step``
runs every scene's primitive in one batched rollout. With ``num_envs = 1`` it is a plain
``gymnasium.Env`` (registered as ``DLOInsertion-v0``); a vectorised adapter for SB3 builds on
``step_batch``.

Observation (float32, ``observation()``, ``observation_dim`` numbers): the rope's [x, z] per
particle (2 n) [m], the ring's [x, z] [m], angle [rad] and inner radius [cm], and optionally the
flexibility f in units of F_REF_PER_M (so that every feature is of order one for a network), as
``TaskConfig.flexibility`` (a ``Flexibility``) says: none, a random f (uniform over the presets'
range: the Random f baseline evaluates a policy trained with f on this) or the f given by the
caller's ``flexibility_fn(materials)`` (e.g. the ground-truth label or an estimator), so that sim/
needs no learning code. ``set_scenes`` poses explicit scenes (the workbench's preview and
preflight) instead of random ones.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from sim.insertion import insertion_metrics
from sim.materials import PRESET_STIFFNESS_RATIO_RANGE, SAMPLED_DENSITY_RANGE_KG_PER_M, SEGMENT_LENGTH_M, RopeMaterial
from sim.primitive import ACTION_DIM, PrimitiveConfig, primitive_trajectory
from sim.ring import Ring
from sim.rope_sim import BatchedRopeSim, Timing, straight_rope

NUM_PARTICLES = 40
ROPE_RADIUS_M = 0.002
F_RANGE_PER_M = (0.0, 200.0)
"""Flexibility range the Random f baseline draws from, uniformly: the presets' eq. (2) labels run
from 0.05 (wire rope) to 192 1/m (silk) (``models.flex_data``; a test checks that they lie inside)."""
THETA_RANGE_RAD = (0.0, 0.75 * np.pi)
"""Ring angles of rand theta; reset option ``ring_angle_range_rad`` narrows it (the angle figure)."""
F_REF_PER_M = 30.0
"""The observation carries f / F_REF_PER_M."""
RADIUS_REF_M = 0.01
"""The observation carries the ring's inner radius / RADIUS_REF_M (in cm)."""
RING_FEATURES = 4
"""The ring's part of the observation: centre [x, z], angle, inner radius."""


class Flexibility(str, enum.Enum):
    """What the observation's flexibility input holds; with the training input, the paper's
    Table II columns: a policy trained and evaluated with ``GIVEN`` is Ours w/ f, with ``NONE`` Ours
    w/o f, and one trained with ``GIVEN`` shown ``RANDOM`` is Random f.

    The one vocabulary of the env, training, evaluation, reproduce, the trial and the page.
    ``parse`` reads every spelling in use: the values, and ``true`` / ``false`` of the command line
    (``--flex``) and the shipped policies' names. Written out, a setting keeps the words files
    already carry: ``flag_word`` in ``--flex`` and the names ``*_flex-true_*.pt`` /
    ``*_flex-false_*.pt``, ``record_word`` in training runs' folder names, history.json and export
    metadata (``true`` / ``none``).
    """

    GIVEN = "given"
    """The caller's f, ``flexibility_fn(materials)``: the label in training, an estimate on the arm."""
    NONE = "none"
    """No flexibility input."""
    RANDOM = "random"
    """A uniformly random f over ``F_RANGE_PER_M``."""

    def __str__(self) -> str:
        return self.value

    @classmethod
    def parse(cls, word) -> Flexibility:
        """The setting a word of any spelling in use names; ValueError naming the choices."""
        if isinstance(word, cls):
            return word
        member = _FLEXIBILITY_WORDS.get(word) if isinstance(word, str) else None
        if member is None:
            raise ValueError(f"flexibility = {word!r}: choose {', '.join(repr(w) for w in _FLEXIBILITY_WORDS)}")
        return member

    @property
    def observed(self) -> bool:
        """Whether the observation carries f (its last number)."""
        return self is not Flexibility.NONE

    @property
    def trained(self) -> Flexibility:
        """The input a policy shown this was trained with (Random f shows random f to a policy
        trained with f; training never sees random f)."""
        return Flexibility.GIVEN if self is Flexibility.RANDOM else self

    @property
    def flag_word(self) -> str:
        """``true`` / ``false`` / ``random``: ``--flex`` and the shipped policies' file names."""
        return {Flexibility.GIVEN: "true", Flexibility.NONE: "false", Flexibility.RANDOM: "random"}[self]

    @property
    def record_word(self) -> str:
        """``true`` / ``none`` / ``random``: training runs' folder names, history.json and export metadata."""
        return {Flexibility.GIVEN: "true", Flexibility.NONE: "none", Flexibility.RANDOM: "random"}[self]


_FLEXIBILITY_WORDS = {
    "given": Flexibility.GIVEN,
    "true": Flexibility.GIVEN,
    "none": Flexibility.NONE,
    "false": Flexibility.NONE,
    "random": Flexibility.RANDOM,
}


def observation_dim(with_flexibility: bool) -> int:
    """The length of ``observation()``: [x, z] per particle, the ring's features, f if observed."""
    return 2 * NUM_PARTICLES + RING_FEATURES + int(bool(with_flexibility))


def observation_has_flexibility(dim: int) -> bool:
    """Whether an observation of length ``dim`` carries f; ValueError if it is not this task's."""
    if int(dim) not in (observation_dim(False), observation_dim(True)):
        raise ValueError(f"observations of size {dim}; this task has {observation_dim(False)} (+1 with f)")
    return int(dim) == observation_dim(True)


def observation(
    rope_m: np.ndarray,
    ring_centre_m: np.ndarray,
    ring_angle_rad: np.ndarray,
    ring_radius_m: np.ndarray,
    flexibility_per_m: np.ndarray | None = None,
) -> np.ndarray:
    """Observations (E, obs_dim) float32 of ropes (E, n, 3) on the table and their rings.

    The one definition of what a policy sees; the workbench builds its policy input with it.
    """
    rope = np.asarray(rope_m, dtype=float)
    E = rope.shape[0]
    centre = np.asarray(ring_centre_m, dtype=float).reshape(E, 3)
    ring = np.stack(
        [
            centre[:, 0],
            centre[:, 2],
            np.asarray(ring_angle_rad, dtype=float).reshape(E),
            np.asarray(ring_radius_m, dtype=float).reshape(E) / RADIUS_REF_M,
        ],
        axis=1,
    )
    parts = [rope[:, :, [0, 2]].reshape(E, -1), ring]
    if flexibility_per_m is not None:
        parts.append(np.asarray(flexibility_per_m, dtype=float).reshape(E, 1) / F_REF_PER_M)
    return np.concatenate(parts, axis=1).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Randomisation ranges, SI units."""

    ring_centre_m: tuple[float, float] = (0.20, 0.30)
    """Nominal ring centre [x, z]; randomised within +-ring_box_half_m. High enough that a Franka
    hand holding the rope before the ring keeps its wrist off the table at every ring angle."""
    ring_box_half_m: float = 0.05
    rope_head_x_m: float = 0.0
    """Nominal x of the rope's head on the table; the rope runs from it away from the ring (-x)."""
    rope_shift_half_m: float = 0.05
    ring_radius_range_m: tuple[float, float] = (0.01, 0.025)
    theta: str = "rand"
    """"fix" (pi/2) or "rand" (uniform in [0, 3 pi / 4])."""
    stiffness_ratio_range: tuple[float, float] = PRESET_STIFFNESS_RATIO_RANGE
    """EI / rho [m^3/s^2], log-uniform over the presets' range (silk to wire rope)."""
    linear_density_range_kg_per_m: tuple[float, float] = SAMPLED_DENSITY_RANGE_KG_PER_M
    flexibility: Flexibility = Flexibility.NONE
    """What the observation's flexibility input holds; any spelling ``Flexibility.parse`` reads."""

    def __post_init__(self):
        object.__setattr__(self, "flexibility", Flexibility.parse(self.flexibility))


def table_rope(head_x_m: float) -> np.ndarray:
    """The rope as each episode starts: straight on the table from its head (towards the ring,
    +x) along -x, (n, 3) [m]; grasped from above at ``sim.primitive.GRASP_PITCH_RAD``."""
    return straight_rope(
        (float(head_x_m), 0.0, ROPE_RADIUS_M + 1e-4), (-1.0, 0.0, 0.0), NUM_PARTICLES, SEGMENT_LENGTH_M
    )


def observation_space(with_flexibility: bool) -> gym.spaces.Box:
    """Bounds of ``observation()``: generous boxes, the task never reaches them."""
    low = [-2.0] * (2 * NUM_PARTICLES) + [-2.0, -2.0, -np.pi, 0.0]
    high = [2.0] * (2 * NUM_PARTICLES) + [2.0, 2.0, np.pi, 5.0]
    if with_flexibility:
        low.append(-100.0)
        high.append(100.0)
    return gym.spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)


class DLOInsertionEnv(gym.Env):
    """Batched DLO insertion; with num_envs = 1 a standard single-agent gymnasium env."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        task: TaskConfig = TaskConfig(),
        primitive: PrimitiveConfig = PrimitiveConfig(),
        timing: Timing = Timing(),
        flexibility_fn: Callable[[list[RopeMaterial]], np.ndarray] | None = None,
        device: str | None = None,
        lanes: int | None = None,
    ):
        """``lanes``: CUDA threads per rope (``BatchedRopeSim``'s lanes; None: its default)."""
        if task.theta not in ("fix", "rand"):
            raise ValueError(f"theta = {task.theta!r}: choose 'fix' or 'rand'")
        if task.flexibility is Flexibility.GIVEN and flexibility_fn is None:
            raise ValueError(
                "flexibility='given' needs flexibility_fn(materials) -> f, e.g. models.flex_data.label_flexibility"
            )
        self.num_envs = int(num_envs)
        self.task, self.primitive, self.timing = task, primitive, timing
        self.flexibility_fn = flexibility_fn
        self.sim = BatchedRopeSim(self.num_envs, NUM_PARTICLES, device=device, timing=timing, lanes=lanes)
        self.observation_space = observation_space(task.flexibility.observed)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._scenes: dict = {}

    # ---- scenes -------------------------------------------------------------------------------
    def _sample_scenes(self, rng: np.random.Generator, options: dict | None) -> dict:
        t, E, options = self.task, self.num_envs, options or {}
        centre = np.zeros((E, 3))
        centre[:, 0] = t.ring_centre_m[0] + rng.uniform(-t.ring_box_half_m, t.ring_box_half_m, E)
        centre[:, 2] = t.ring_centre_m[1] + rng.uniform(-t.ring_box_half_m, t.ring_box_half_m, E)
        angle = (
            np.full(E, np.pi / 2)
            if t.theta == "fix"
            else rng.uniform(*options.get("ring_angle_range_rad", THETA_RANGE_RAD), E)
        )
        radius = rng.uniform(*t.ring_radius_range_m, E)
        if "ring_radius_m" in options:
            radius[:] = float(options["ring_radius_m"])
        log_ratio = rng.uniform(*np.log(t.stiffness_ratio_range), E)
        log_rho = rng.uniform(*np.log(t.linear_density_range_kg_per_m), E)
        log_ei = log_ratio + log_rho
        head_x = t.rope_head_x_m + rng.uniform(-t.rope_shift_half_m, t.rope_shift_half_m, E)
        materials = [
            RopeMaterial(float(np.exp(a)), float(np.exp(b)), radius_m=ROPE_RADIUS_M) for a, b in zip(log_ei, log_rho)
        ]
        scenes = {
            "ring_centre_m": centre,
            "ring_angle_rad": angle,
            "ring_radius_m": radius,
            "materials": materials,
            "head_x_m": head_x,
        }
        if t.flexibility is Flexibility.RANDOM:
            scenes["flexibility"] = rng.uniform(*F_RANGE_PER_M, E)
        elif t.flexibility is Flexibility.GIVEN:
            scenes["flexibility"] = np.asarray(self.flexibility_fn(materials), dtype=float).reshape(E)
        return scenes

    def _apply_scenes(self, scenes: dict) -> np.ndarray:
        start = np.zeros((self.num_envs, NUM_PARTICLES, 3))
        for e, material in enumerate(scenes["materials"]):
            self.sim.set_material(material, SEGMENT_LENGTH_M, env_ids=e, upload=False)
            self.sim.set_ring(
                Ring(
                    centre_m=tuple(scenes["ring_centre_m"][e]),
                    angle_rad=float(scenes["ring_angle_rad"][e]),
                    inner_radius_m=float(scenes["ring_radius_m"][e]),
                ),
                env_ids=e,
                upload=False,
            )
            start[e] = table_rope(scenes["head_x_m"][e])
        self.sim.upload()
        return start

    def _observe(self) -> np.ndarray:
        s = self._scenes
        return observation(
            self._start,
            s["ring_centre_m"],
            s["ring_angle_rad"],
            s["ring_radius_m"],
            s.get("flexibility") if self.task.flexibility.observed else None,
        )

    @property
    def scenes(self) -> dict:
        """The current scenes (ring_centre_m (E, 3), ring_angle_rad, ring_radius_m, materials,
        head_x_m, flexibility if observed); empty between step and reset."""
        return self._scenes

    def set_scenes(self, scenes: dict) -> np.ndarray:
        """Pose explicit scenes (same keys as ``scenes``, arrays of length E) instead of random ones;
        returns the observations. ``flexibility`` is required when the task observes it."""
        E = self.num_envs
        need = ["ring_centre_m", "ring_angle_rad", "ring_radius_m", "materials", "head_x_m"]
        if self.task.flexibility.observed:
            need.append("flexibility")
        missing = [k for k in need if k not in scenes]
        if missing:
            raise ValueError(f"set_scenes: missing {missing}; give arrays of length {E} for {need}")
        s = {k: (list(scenes[k]) if k == "materials" else np.asarray(scenes[k], dtype=float)) for k in need}
        s["ring_centre_m"] = s["ring_centre_m"].reshape(E, 3)
        for k in need:
            if len(s[k]) != E:
                raise ValueError(f"set_scenes: {k} has {len(s[k])} entries, the env has {E} scenes")
        for m in s["materials"]:
            m.validated()
        for e in range(E):  # the same checks as the simulator's, before anything is uploaded
            Ring(
                centre_m=tuple(s["ring_centre_m"][e]),
                angle_rad=float(s["ring_angle_rad"][e]),
                inner_radius_m=float(s["ring_radius_m"][e]),
            ).validated(ROPE_RADIUS_M)
        self._scenes = s
        self._start = self._apply_scenes(s)
        return self._observe()

    # ---- gymnasium ----------------------------------------------------------------------------
    def reset_batch(self, *, seed: int | None = None, options: dict | None = None) -> np.ndarray:
        """Randomise every scene; observations (E, obs_dim)."""
        super().reset(seed=seed)
        self._scenes = self._sample_scenes(self.np_random, options)
        self._start = self._apply_scenes(self._scenes)
        return self._observe()

    def step_batch(self, actions: np.ndarray) -> tuple[np.ndarray, list[dict]]:
        """Run every scene's primitive in one batched rollout; rewards (E,) and infos."""
        if not self._scenes:
            raise RuntimeError("call reset() before step()")
        act = np.asarray(actions, dtype=float).reshape(self.num_envs, ACTION_DIM)
        s = self._scenes
        grasp, poses, decoded = primitive_trajectory(
            act, self._start, s["ring_centre_m"], s["ring_angle_rad"], self.timing.frame_dt_s, self.primitive
        )
        for g in np.unique(grasp):  # the grasp index is per-env data of the model
            self.sim.set_grasp(int(g), True, env_ids=np.flatnonzero(grasp == g))
        self.sim.set_positions(self._start)
        result = self.sim.simulate(poses, on_divergence="report")
        infos = []
        rewards = np.zeros(self.num_envs)
        for e in range(self.num_envs):
            if result.diverged[e]:
                info = {
                    "success": False,
                    "diverged": True,
                    "reward": -10.0,
                    "avg_distance_cm": -100.0,
                    "reward_terms": {"divergence": -10.0},
                }
            else:
                info = insertion_metrics(
                    result.positions_m[e],
                    s["ring_centre_m"][e],
                    s["ring_angle_rad"][e],
                    s["ring_radius_m"][e],
                    Ring.depth_m,  # the task's rings have the default depth
                    result.max_stretch_ratio[e],
                )
                info["diverged"] = False
            info["grasp_index"] = int(grasp[e])
            infos.append(info)
            rewards[e] = info["reward"]
        self._scenes = {}
        return rewards, infos

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self.num_envs != 1:
            raise RuntimeError("reset() is the single-env API; use reset_batch() with num_envs > 1")
        return self.reset_batch(seed=seed, options=options)[0], {}

    def step(self, action):
        if self.num_envs != 1:
            raise RuntimeError("step() is the single-env API; use step_batch() with num_envs > 1")
        if not self._scenes:
            raise RuntimeError("call reset() before step()")
        obs = self._observe()[0]
        rewards, infos = self.step_batch(np.asarray(action)[None])
        return obs, float(rewards[0]), True, False, infos[0]


gym.register(id="DLOInsertion-v0", entry_point="sim.env:DLOInsertionEnv")
