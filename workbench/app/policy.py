"""The insertion policy's advice for the viewer's scene, GUI-free: Suggest and Preflight.

``PolicyAdvisor`` loads a SAC checkpoint with ``models.insertion_policy.load_policy`` (default: the
shipped policy of the task layout, ``default_policy_path``). A missing or corrupt file, or a policy
of the other layout, leaves ``error`` set ("policy missing: <reason>") and the Policy panel
disabled; nothing else depends on it. The layout (``arm``, the default, or ``paper``: SoftGym's
picker) decides what an action means: ``sim.primitive.layout_config(layout)`` decodes it and the
Preflight's env rolls it out.

* ``suggest``: the policy's observation (``sim.env.observation``) of the viewer's ring and the rope
  lying straight on the table as the env poses it (``table_rope``), with the GNN's flexibility
  estimate when the policy observes f; the deterministic action is decoded with
  ``sim.primitive.primitive_trajectory`` into the grasp particle, start/end poses and the whole
  gripper trajectory (which the viewer's Preview plays in the live simulation).
* ``preflight``: the same action on ``scenes`` perturbed copies of the scene (ring pose noise and a
  perturbed bending stiffness, the flexibility estimate's uncertainty), in one batched rollout of
  ``sim.env.DLOInsertionEnv`` (``set_scenes`` + ``step_batch``): the predicted success rate, and
  each scene's outcome.
* ``search``: the twin search (``models.twin_search``, issue 16): candidates around and beyond the
  policy's action rolled out in perturbed twins of the scene, only ones the bridge's planner accepts
  (``workbench.policy_reach.arm_plannable``; none in the paper layout, which is not an arm); the
  chosen action decoded as a Suggestion, with the search's ``Decision`` (predicted success and its
  Wilson interval, every candidate's success rate).
* ``sweep``: success against ring angle for one rope: the policy's suggestion at each angle,
  preflighted (the README's ring-angle figure, for the page's rope and policy).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import threading
import time

import numpy as np

from sim.env import DLOInsertionEnv, Flexibility, TaskConfig, observation
from sim.env import table_rope as env_table_rope
from sim.materials import BEND_STIFFNESS_RANGE_NM2, RopeMaterial
from sim.primitive import layout_config, primitive_trajectory
from sim.ring import ANGLE_RANGE_RAD, Ring
from sim.rope_sim import Timing

MISSING_PREFIX = "policy missing: "


DEFAULT_POLICY = dict(theta="rand", flex=Flexibility.GIVEN, seed=1)
"""The shipped setting the page loads in each layout ("Ours w/ f, rand theta", seed 1: the arm
layout's best validation seed, ``models.insertion_policy.DEFAULT_POLICY_PATH``)."""


def default_policy_path(layout: str = "arm"):
    """The shipped policy the page loads in ``layout`` (its name carries the layout)."""
    from models.insertion_policy import shipped_policy_path

    return shipped_policy_path(**DEFAULT_POLICY, layout=layout)


def table_rope(head_x_m: float = TaskConfig().rope_head_x_m) -> np.ndarray:
    """The rope the policy sees: ``sim.env.table_rope`` at the task's nominal head position."""
    return env_table_rope(head_x_m)


@dataclasses.dataclass(frozen=True)
class Suggestion:
    """The policy's primitive for one scene."""

    action: np.ndarray
    """(7,) in [-1, 1]."""
    grasp_index: int
    start_pose: np.ndarray
    """(4,) x, y, z [m], pitch [rad] before the ring."""
    end_pose: np.ndarray
    """(4,) the pose it ends at."""
    trajectory: np.ndarray
    """(F + 1, 4) gripper poses at frame boundaries (grasp on the table, lift, start, end, hold)."""
    rope_m: np.ndarray
    """(n, 3) the rope on the table the policy observed."""
    ring: Ring
    material: RopeMaterial
    flexibility_per_m: float | None
    """The f the policy saw (None for a policy without the f input)."""


@dataclasses.dataclass(frozen=True)
class PreflightConfig:
    """Perturbations of a preflight (one batched rollout)."""

    scenes: int = 64
    ring_centre_noise_m: float = 0.01
    """Standard deviation of the ring centre's x and z (a camera-measured ring pose)."""
    ring_angle_noise_rad: float = math.radians(3.0)
    stiffness_log10_noise: float = 0.15
    """Standard deviation of log10 EI: the flexibility estimate's uncertainty as a material one."""
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class PreflightResult:
    success_rate: float
    mean_distance_cm: float
    """Mean of the paper's average distance over the scenes [cm]."""
    scenes: int
    diverged: int
    wall_s: float
    """Wall time of the batched rollout (scene setup included) [s]."""
    nominal_success: bool
    """Scene 0 is the unperturbed one."""
    per_scene: dict = dataclasses.field(default_factory=dict, compare=False)
    """Each scene's outcome, lists of length ``scenes``: ``success``, ``distance_cm``, and the scene
    (``ring_angle_rad``, ``ring_centre_m``, ``bend_stiffness_nm2``); what a saved run keeps."""


@dataclasses.dataclass(frozen=True)
class SweepPoint:
    """One ring angle of a sweep: the policy's suggestion there, preflighted."""

    angle_rad: float
    success_rate: float
    mean_distance_cm: float
    scenes: int


class PolicyAdvisor:
    """The loaded policy (or the reason there is none), ``suggest`` and ``preflight``."""

    def __init__(
        self, path=None, preflight: PreflightConfig = PreflightConfig(), timing: Timing = Timing(), layout: str = "arm"
    ):
        self.layout = layout
        self.primitive = layout_config(layout)
        self.path = path
        self.preflight_config = preflight
        self.timing = timing
        self.model = None
        self.error: str | None = None
        try:
            from models.insertion_policy import load_policy, observes_flexibility

            self.path = default_policy_path(layout) if path is None else path
            if path is None and layout != "arm" and not pathlib.Path(self.path).is_file():
                raise FileNotFoundError(
                    f"no {layout}-layout policy is shipped yet ({pathlib.Path(self.path).name}): train them with "
                    f"`dlo reproduce --layout {layout}`, or pass --policy with a {layout}-layout policy"
                )
            self.model = load_policy(self.path, expect_layout=layout)
            self.observes_flexibility = observes_flexibility(self.model)
        except Exception as exc:  # missing file, corrupt zip, wrong observation or layout, missing SB3
            self.error = MISSING_PREFIX + str(exc)
            self.observes_flexibility = False
        self._envs: dict[int, DLOInsertionEnv] = {}
        """One batched env per scene count (the Preflight's and the Sweep's differ)."""
        self._lock = threading.Lock()  # one preflight at a time (an env is not shareable)
        self._twin_search = None
        self.search_config = None
        """The twin search's ``models.twin_search.SearchConfig`` (None: its defaults); read at the first search."""

    @property
    def available(self) -> bool:
        return self.model is not None

    def observe(self, ring: Ring, rope_m: np.ndarray, flexibility_per_m: float | None) -> np.ndarray:
        """The policy input (1, obs_dim) for one scene."""
        f = None
        if self.observes_flexibility:
            if flexibility_per_m is None or not math.isfinite(flexibility_per_m):
                raise ValueError("this policy observes the flexibility f, but no estimate is available")
            f = np.array([flexibility_per_m])
        return observation(
            rope_m[None], np.array(ring.centre_m)[None], np.array([ring.angle_rad]), np.array([ring.inner_radius_m]), f
        )

    def suggest(self, ring: Ring, material: RopeMaterial, flexibility_per_m: float | None) -> Suggestion:
        """The deterministic action for the scene, decoded into the primitive."""
        if self.model is None:
            raise RuntimeError(self.error)
        rope = table_rope()
        obs = self.observe(ring, rope, flexibility_per_m)
        action = np.asarray(self.model.predict(obs, deterministic=True)[0], dtype=float).reshape(1, -1)
        return self.decoded(action[0], ring, material, flexibility_per_m)

    def decoded(self, action, ring: Ring, material: RopeMaterial, flexibility_per_m: float | None) -> Suggestion:
        """An action (7,) for the scene decoded in this layout into the primitive (a Suggestion)."""
        rope = table_rope()
        action = np.asarray(action, dtype=float).reshape(1, -1)
        grasp, poses, decoded = primitive_trajectory(
            action,
            rope[None],
            np.array(ring.centre_m)[None],
            np.array([ring.angle_rad]),
            self.timing.frame_dt_s,
            self.primitive,
            ring_depth_m=ring.depth_m,
            ring_outer_radius_m=ring.outer_radius_m,
        )
        return Suggestion(
            action[0],
            int(grasp[0]),
            decoded["start_pose"][0],
            decoded["end_pose"][0],
            poses[0],
            rope,
            ring,
            material,
            flexibility_per_m if self.observes_flexibility else None,
        )

    def search(
        self,
        ring: Ring,
        material: RopeMaterial,
        flexibility_per_m: float,
        progress=None,
        cancelled=None,
        time_budget_s: float | None = None,
        seed: int = 0,
    ):
        """(Suggestion or None, Decision): the twin search's primitive for the scene (None when no
        candidate was plannable). ``progress(done, total, stage)`` and ``cancelled()`` are called
        between rollout batches; a cancel raises ``models.twin_search.SearchCancelled``."""
        if self.model is None:
            raise RuntimeError(self.error)
        if flexibility_per_m is None or not math.isfinite(flexibility_per_m):
            raise ValueError("the twin search needs an estimate of f (it starts from a policy trained with f)")
        searcher = self._searcher()
        know = _knowledge(ring, flexibility_per_m)
        decision = searcher.decide(know, seed=seed, time_budget_s=time_budget_s, progress=progress, cancelled=cancelled)
        if decision.action is None:
            return None, decision
        return self.decoded(decision.action, ring, material, flexibility_per_m), decision

    def twin_preflight(self, suggestion: Suggestion, twins: int, seed: int = 0) -> dict:
        """The suggestion's action over ``twins`` fresh twins of the scene as the twin search draws
        them (``TwinSearch.preflight``: success rate, Wilson interval, mean distance [cm])."""
        if suggestion.flexibility_per_m is None:
            raise ValueError("the twin search's twins need the f the policy observed")
        return self._searcher().preflight(
            _knowledge(suggestion.ring, suggestion.flexibility_per_m), suggestion.action, twins=twins, seed=seed
        )

    def _searcher(self):
        """The twin searcher of this policy and layout (built once: its planner and envs are reused)."""
        with self._lock:
            if self._twin_search is None:
                from models.twin_search import SearchConfig, TwinSearch
                from workbench.policy_reach import arm_plannable

                self._twin_search = TwinSearch(
                    self.model,
                    self.search_config or SearchConfig(),
                    layout=self.layout,
                    plannable=arm_plannable(self.layout),
                )
            return self._twin_search

    def perturbed_scenes(self, suggestion: Suggestion, config: PreflightConfig) -> dict:
        """``config.scenes`` scenes around the suggestion's (scene 0 unperturbed), for ``set_scenes``."""
        rng = np.random.default_rng(config.seed)
        E = config.scenes
        centre = np.tile(np.asarray(suggestion.ring.centre_m, dtype=float), (E, 1))
        angle = np.full(E, suggestion.ring.angle_rad)
        log_ei = np.full(E, math.log10(suggestion.material.bend_stiffness_nm2))
        centre[1:, [0, 2]] += rng.normal(0.0, config.ring_centre_noise_m, (E - 1, 2))
        angle[1:] = np.clip(angle[1:] + rng.normal(0.0, config.ring_angle_noise_rad, E - 1), *ANGLE_RANGE_RAD)
        log_ei[1:] += rng.normal(0.0, config.stiffness_log10_noise, E - 1)
        log_ei = np.clip(log_ei, *np.log10(BEND_STIFFNESS_RANGE_NM2))
        materials = [dataclasses.replace(suggestion.material, bend_stiffness_nm2=float(10.0**v)) for v in log_ei]
        return {
            "ring_centre_m": centre,
            "ring_angle_rad": angle,
            "ring_radius_m": np.full(E, suggestion.ring.inner_radius_m),
            "materials": materials,
            "head_x_m": np.full(E, suggestion.rope_m[0, 0]),
        }

    def preflight(self, suggestion: Suggestion, config: PreflightConfig | None = None) -> PreflightResult:
        """The suggestion's action on perturbed scenes, batched; blocks for the rollout (~1-2 s)."""
        config = config or self.preflight_config
        if config.scenes < 1:
            raise ValueError(f"preflight scenes = {config.scenes}: need at least 1")
        with self._lock:
            t0 = time.perf_counter()
            env = self._envs.get(config.scenes)
            if env is None:
                # no flexibility input: every scene gets the same action, so the env need not observe f
                env = self._envs[config.scenes] = DLOInsertionEnv(
                    config.scenes,
                    task=TaskConfig(flexibility=Flexibility.NONE),
                    primitive=self.primitive,
                    timing=self.timing,
                )
            scenes = self.perturbed_scenes(suggestion, config)
            env.set_scenes(scenes)
            _, infos = env.step_batch(np.tile(suggestion.action, (config.scenes, 1)))
            wall = time.perf_counter() - t0
        success = np.array([bool(i["success"]) for i in infos])
        distance = np.array([float(i["avg_distance_cm"]) for i in infos])
        per_scene = {
            "success": success.tolist(),
            "distance_cm": distance.round(3).tolist(),
            "ring_angle_rad": np.round(scenes["ring_angle_rad"], 5).tolist(),
            "ring_centre_m": np.round(scenes["ring_centre_m"], 5).tolist(),
            "bend_stiffness_nm2": [m.bend_stiffness_nm2 for m in scenes["materials"]],
        }
        return PreflightResult(
            float(success.mean()),
            float(distance.mean()),
            config.scenes,
            int(sum(bool(i["diverged"]) for i in infos)),
            wall,
            bool(success[0]),
            per_scene,
        )

    def sweep(
        self,
        ring: Ring,
        material: RopeMaterial,
        flexibility_per_m: float | None,
        angles_rad,
        scenes: int,
        on_point=None,
        should_stop=lambda: False,
    ) -> list[SweepPoint]:
        """Success against ring angle for this rope and policy: at each angle the policy's own
        suggestion (``suggest``), preflighted on ``scenes`` perturbed scenes (``preflight``).
        ``on_point(i, point)`` after each angle; ``should_stop()`` ends it early."""
        points = []
        config = dataclasses.replace(self.preflight_config, scenes=int(scenes))
        for i, angle in enumerate(angles_rad):
            if should_stop():
                break
            suggestion = self.suggest(dataclasses.replace(ring, angle_rad=float(angle)), material, flexibility_per_m)
            r = self.preflight(suggestion, config)
            point = SweepPoint(float(angle), r.success_rate, r.mean_distance_cm, r.scenes)
            points.append(point)
            if on_point is not None:
                on_point(i, point)
        return points


def _knowledge(ring: Ring, flexibility_per_m: float):
    """What the twin search knows of the page's scene: the rope the policy sees, the ring, f."""
    from models.twin_search import Knowledge

    return Knowledge(
        table_rope(),
        np.array(ring.centre_m, dtype=float),
        float(ring.angle_rad),
        float(ring.inner_radius_m),
        float(flexibility_per_m),
    )
