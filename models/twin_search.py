"""Choose the primitive by searching simulated twins of the scene (issue 16).

The paper's pipeline is open loop: one look, one primitive from the policy. Here the robot's one
look builds *twins* (``sim.env.DLOInsertionEnv`` scenes) perturbed by what the look does not tell,
tries candidate primitives in them in batched rollouts and executes the one with the best robust
score. Imports sim and models, never workbench: the bridge's planner comes in as a callable
(``plannable``), so the search never returns a primitive the arm refuses without importing it.

What the robot knows (``Knowledge``), and what the evaluation gives it (``observe``):
- the rope's particles on the table with N(0, ``particle_sigma_m`` = 2 mm) per coordinate (the
  held-out noise of Table I; perception measured 0.34 mm RMS, max 0.74 mm: 2 mm is the harsher);
- f from the shipped GNN (``models.flex_estimators``) on the *noisy* grasp side p_10..p_40 of the
  rope held at the estimation grasp (n = 40, particle 9, ``models.flex_data.grasp_side_points``),
  the same 2 mm noise on every point but the grasp (the gripper's position is known): never the label;
- the ring's centre with N(0, 3 mm) per in-plane coordinate and its angle with N(0, 2 degrees):
  the brief's floors, larger than perception's (ring position max 1.22 mm, angle max 0.05 degrees);
  the ring's inner radius is a manufactured size and is known;
- not the material: EI and rho are unknown, only f's estimate is.

The twins (``make_twins``) draw what is unknown around what is known:
- ring centre x, z ~ N(measured, 3 mm), angle ~ N(measured, 2 degrees) (the measurement's error);
- material: log f ~ log f_hat + U(0, gap(f_hat)) + N(0, sigma(f_hat)), inverted to EI / rho through
  the label table ``true_flexibility`` uses (``models.flex_data.ratios_for_flexibility``), with
  rho log-uniform over the task's densities (a held rope's shape and motion depend on EI / rho;
  rho is drawn so that nothing is assumed). sigma is the GNN's error on noisy simulated hangs as
  measured by ``gnn_error_by_flex`` (``GNN_LOG_SIGMA``); gap is the issue's independent check on
  continuum-elastica ropes, where the GNN read the floppiest materials 15-19 % low: the true f may
  be up to 1 / 0.81 of the estimate, so twins of ropes estimated at f >= 55 1/m (the floppiest
  fifth) spread up to 23 % floppier, tapering (log-linear) to no gap at f = 10 1/m, where the check
  found the GNN within a few per cent (which sigma covers).
- the rope's start: the head's position fitted to the noisy particles (error about 0.3 mm).
The twins move as the chosen primitive will be executed (``TwinSearch(execution=...)``): the
layout's PD primitive for Table II, the arm's rest-to-rest motion (``sim.primitive.executed_on_arm``)
for a trial on the arm, where the PD's verdict was wrong for 12 of 30 thin-nylon scenes.

The search (``TwinSearch.decide`` / ``decide_batch``, ``SearchConfig``):
1. screen: the policy's action (on the noisy observation) on ``screen_twins`` twins; if it inserts
   all of them it is returned (most stiff and medium ropes stop here);
2. explore: the policy's own Gaussian (the SAC actor's mean and std, sampled with the search's
   seeded generator), Gaussian steps around its action, and for floppy ropes in the arm layout
   members of ``models.policy_ceiling``'s hang-and-lower family, each on ``explore_twins`` of the
   screen's twins (common twins: candidates are compared on the same draws);
3. refine: one CEM step, a diagonal Gaussian fitted to the elite of everything tried so far;
4. verify: the policy's action and the best others by a neighbourhood-smoothed score (a
   candidate's success blended with the kernel-weighted success of the candidates around it, so an
   isolated lucky action does not rank), each of them one that ``plannable`` (the bridge's planner)
   accepts, asked in ranking order, are re-run on ``verify_twins`` *fresh* twins; the winner is the
   best there (success rate first, mean distance second). Its fresh-twin success is the predicted
   success, with a Wilson interval.
Nothing ``plannable`` refuses is ever returned: without a plannable candidate the decision has no
action (``source`` "none"). A time budget skips stages that would not
fit; ``progress(done, total, stage)`` is called and ``cancelled()`` checked between rollout batches.
Deterministic for a seed (every draw comes from ``numpy.random.default_rng([seed, ...])``; a
binding time budget makes the result depend on the machine's speed, as it must).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import time
from collections.abc import Callable

import numpy as np

from sim.env import NUM_PARTICLES, SEGMENT_LENGTH_M, DLOInsertionEnv, Flexibility, TaskConfig, observation
from sim.materials import SAMPLED_DENSITY_RANGE_KG_PER_M, RopeMaterial
from sim.primitive import ACTION_DIM, PrimitiveConfig, layout_config

ROPE_RADIUS_M = 0.002


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """What the robot's look gets wrong, one standard deviation each."""

    particle_sigma_m: float = 0.002
    """Noise per coordinate of every observed particle [m] (Table I's held-out 2 mm)."""
    ring_position_sigma_m: float = 0.003
    """Noise of the ring centre's x and z [m] (the brief's floor; perception: max 1.22 mm)."""
    ring_angle_sigma_rad: float = math.radians(2.0)
    """Noise of the ring angle [rad] (the brief's floor; perception: max 0.05 degrees)."""
    elastica_gap: float = math.log(1.0 / 0.81)
    """How much floppier than the GNN reads the floppiest ropes may be, in log f (the issue's check:
    15-19 % low on continuum-elastica ropes)."""
    gap_f_range_per_m: tuple[float, float] = (10.0, 55.0)
    """No gap at or below the first f, the whole gap from the second (the floppiest fifth) [1/m]."""


GNN_LOG_SIGMA = ((0.2, 0.8), (1.4, 0.15), (10.0, 0.02), (55.0, 0.02), (1e9, 0.04))
"""(upper f bound [1/m], std of log f) of the shipped GNN on noisy simulated estimation hangs:
``gnn_error_by_flex(256, seed=0, noise_m=0.002)`` per quintile of f gave relative errors (bias, std)
of (-0.81, 0.38) below 0.19 1/m, (-0.13, 0.08) to 1.44, (0.00, 0.014) to 9.8, (0.00, 0.016) to
55.7 and (+0.01, 0.036) to 190 1/m. The stiffest fifth's error is large in proportion and nothing
in absolute terms (0.07 1/m): those ropes are all rigid for the task; sigmas are rounded up."""


def gnn_log_sigma(f_hat_per_m: np.ndarray) -> np.ndarray:
    f = np.asarray(f_hat_per_m, dtype=float)
    bounds = np.array([b for b, _ in GNN_LOG_SIGMA])
    sig = np.array([s for _, s in GNN_LOG_SIGMA])
    return sig[np.clip(np.searchsorted(bounds, f), 0, len(sig) - 1)]


def gnn_error_by_flex(samples: int = 256, seed: int = 0, noise_m: float = 0.002, bins: int = 5) -> list[dict]:
    """The shipped GNN's relative error per quantile bin of f on noisy simulated estimation hangs
    (random task materials; 2 mm noise on p_11..p_40): where ``GNN_LOG_SIGMA`` comes from."""
    from models.flex_data import grasp_side_points
    from models.flex_estimators import load_estimator
    from models.insertion_policy import true_flexibility

    rng = np.random.default_rng(seed)
    materials = _random_materials(rng, samples)
    hang = grasp_side_points(materials)
    hang[:, 1:] += rng.normal(0.0, noise_m, hang[:, 1:].shape)
    f, f_hat = true_flexibility(materials), load_estimator("gnn").predict(hang)
    rel = f_hat / f - 1.0
    edges = np.quantile(f, np.linspace(0, 1, bins + 1))
    which = np.clip(np.searchsorted(edges, f, side="right") - 1, 0, bins - 1)
    return [
        {
            "f_min_per_m": float(edges[b]),
            "f_max_per_m": float(edges[b + 1]),
            "relative_bias": float(rel[which == b].mean()),
            "relative_std": float(rel[which == b].std()),
            "abs_error_per_m": float(np.abs(f_hat - f)[which == b].mean()),
        }
        for b in range(bins)
    ]


def _random_materials(rng, count):
    from sim.materials import PRESET_STIFFNESS_RATIO_RANGE

    log_ratio = rng.uniform(*np.log(PRESET_STIFFNESS_RATIO_RANGE), count)
    log_rho = rng.uniform(*np.log(SAMPLED_DENSITY_RANGE_KG_PER_M), count)
    return [
        RopeMaterial(float(np.exp(a + b)), float(np.exp(b)), radius_m=ROPE_RADIUS_M) for a, b in zip(log_ratio, log_rho)
    ]


@dataclasses.dataclass(frozen=True)
class Knowledge:
    """What the robot knows before it moves, in the simulator's frame."""

    rope_m: np.ndarray
    """(n, 3) observed particles of the rope on the table [m] (noisy)."""
    ring_centre_m: np.ndarray
    """(3,) measured ring centre [m]."""
    ring_angle_rad: float
    """Measured ring angle theta [rad]."""
    ring_radius_m: float
    """Inner radius of the ring [m] (known)."""
    flexibility_per_m: float
    """f estimated by the GNN on the noisy estimation hang [1/m]."""


def observe(
    scenes: dict, rng: np.random.Generator, uncertainty: Uncertainty = Uncertainty(), estimator=None
) -> list[Knowledge]:
    """What a robot would know of each true scene (``DLOInsertionEnv.scenes``): noisy particles, the
    GNN's f on a noisy estimation hang of the true material, a noisy ring pose."""
    from models.flex_data import grasp_side_points
    from models.flex_estimators import load_estimator
    from sim.env import table_rope

    u = uncertainty
    materials = list(scenes["materials"])
    E = len(materials)
    hang = grasp_side_points(materials)
    hang[:, 1:] += rng.normal(0.0, u.particle_sigma_m, hang[:, 1:].shape)
    f_hat = (estimator or load_estimator("gnn")).predict(hang)
    out = []
    for e in range(E):
        rope = table_rope(scenes["head_x_m"][e]) + rng.normal(0.0, u.particle_sigma_m, (NUM_PARTICLES, 3))
        centre = np.array(scenes["ring_centre_m"][e], dtype=float)
        centre[[0, 2]] += rng.normal(0.0, u.ring_position_sigma_m, 2)
        angle = float(scenes["ring_angle_rad"][e]) + rng.normal(0.0, u.ring_angle_sigma_rad)
        out.append(Knowledge(rope, centre, angle, float(scenes["ring_radius_m"][e]), float(f_hat[e])))
    return out


def head_x_estimate(rope_m: np.ndarray) -> float:
    """Least-squares head x of a straight table rope (``sim.env.table_rope``) from noisy particles."""
    return float(np.mean(np.asarray(rope_m)[:, 0] + SEGMENT_LENGTH_M * np.arange(len(rope_m))))


def material_gap(f_hat_per_m, uncertainty: Uncertainty = Uncertainty()) -> np.ndarray:
    """Largest log-f by which the rope may be floppier than the GNN reads (the elastica check)."""
    lo, hi = np.log(uncertainty.gap_f_range_per_m)
    w = np.clip((np.log(np.maximum(f_hat_per_m, 1e-9)) - lo) / (hi - lo), 0.0, 1.0)
    return uncertainty.elastica_gap * w


def make_twins(
    know: Knowledge, count: int, rng: np.random.Generator, uncertainty: Uncertainty = Uncertainty()
) -> list[dict]:
    """``count`` twin scenes (one dict each, ``set_scenes`` fields) of what the robot knows."""
    from models.flex_data import ratios_for_flexibility

    u = uncertainty
    table = _label_table()
    log_f = (
        math.log(max(know.flexibility_per_m, 1e-6))
        + rng.uniform(0.0, 1.0, count) * material_gap(know.flexibility_per_m, u)
        + rng.normal(0.0, 1.0, count) * gnn_log_sigma(know.flexibility_per_m)
    )
    ratio = ratios_for_flexibility(np.exp(log_f), table)
    rho = np.exp(rng.uniform(*np.log(SAMPLED_DENSITY_RANGE_KG_PER_M), count))
    centre = np.repeat(np.asarray(know.ring_centre_m, dtype=float)[None], count, axis=0)
    centre[:, [0, 2]] += rng.normal(0.0, u.ring_position_sigma_m, (count, 2))
    angle = know.ring_angle_rad + rng.normal(0.0, u.ring_angle_sigma_rad, count)
    head = head_x_estimate(know.rope_m)
    return [
        {
            "ring_centre_m": centre[k],
            "ring_angle_rad": float(angle[k]),
            "ring_radius_m": know.ring_radius_m,
            "materials": RopeMaterial(float(ratio[k] * rho[k]), float(rho[k]), radius_m=ROPE_RADIUS_M),
            "head_x_m": head,
        }
        for k in range(count)
    ]


@functools.lru_cache(maxsize=1)
def _label_table() -> dict:
    """The f(EI / rho) table of ``models.insertion_policy.true_flexibility`` (the same function and
    grid), to invert an f into a material."""
    from models.flex_data import flexibility_table

    return flexibility_table()


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """Sizes of the search's stages (rollouts per decision: screen_twins, then for a scene that
    goes on explore_candidates x explore_twins + refine_candidates x refine_twins +
    verify_candidates x verify_twins)."""

    screen_twins: int = 8
    """Twins the policy's action is tried on first; all inserted: it is returned."""
    explore_candidates: int = 32
    explore_twins: int = 4
    policy_samples: int = 8
    """Explore candidates drawn from the SAC actor's own Gaussian."""
    family_members: int = 6
    """Explore candidates from the hang-and-lower family (arm layout, f_hat >= family_min_f)."""
    family_min_f_per_m: float = 40.0
    local_sigma: float = 0.15
    """Std of the Gaussian steps around the policy's action, in action units ([-1, 1] per axis)."""
    uniform_fraction: float = 0.5
    """Of the explore candidates neither from the policy's Gaussian nor the family, the fraction
    drawn uniformly in [-1, 1]^7 (beyond the policy); the rest are steps around its action."""
    refine_candidates: int = 16
    refine_twins: int = 4
    elite: int = 6
    min_refine_sigma: float = 0.05
    verify_candidates: int = 4
    """The policy's action and the best verify_candidates - 1 others."""
    verify_twins: int = 12
    kernel_bandwidth: float = 0.2
    """Action-space distance [action units] over which a candidate's neighbours vouch for it."""
    smoothing_weight: float = 0.5
    """Weight of the neighbourhood in the verify ranking (the rest is the candidate's own rate)."""
    max_plan_checks: int = 12
    """Candidates asked of ``plannable`` per scene (the verify stage asks in ranking order until it
    has verify_candidates - 1 plannable ones; the bridge refuses about a third of uniform actions,
    README "The workbench page"); when none of them plans, nothing is returned."""
    deepen_rounds: int = 8
    """Further CEM rounds for a scene whose best verified candidate inserts fewer than
    ``deepen_below`` of the fresh twins (the floppy ropes: the twins predicted their outcome well,
    the search had simply found nothing that works); 0 turns deepening off. 8 rounds of 24 (1,304
    rollouts for a scene that runs them all) against session 11's 3 of 16 (548): on 48 scenes of
    the floppiest three tenths of f at rand theta (seed 2027, not Table II's; `dlo policy ceiling
    --twin-search --limit 48`, README) 30 against 27 inserted, none lost; on Table II's scenes
    85.5 against 83.2 % (rand theta, seed 0) and 86.5 against 84.0 % (fix theta, seed 1)."""
    deepen_below: float = 0.5
    deepen_candidates: int = 24
    """Candidates per deepen round (CEM around the elite of everything tried), on 4 twins each."""
    deepen_plan_checks: int = 6
    """More ``plannable`` questions allowed per deepen round (beyond max_plan_checks)."""
    library: str = "shipped"
    """Proposals from primitives that inserted development scenes (``models.search_library``):
    "shipped" (the policy's own shipped library, else the layout's, else none), "none", or a file."""
    library_members: int = 8
    """Explore candidates from the library: the primitives of its nearest scenes (0 turns it off)."""
    batch_envs: int = 256
    """Most rollouts per batched simulation (cancellation and progress are checked between them)."""

    def rollouts_per_decision(self, library_size: int = 0) -> tuple[int, int]:
        """(screen only, full search without deepening) rollouts of one scene, with a library of
        ``library_size`` entries (``TwinSearch.library_size``)."""
        rest = (
            self.explore_per_scene(library_size) * self.explore_twins
            + self.refine_candidates * self.refine_twins
            + self.verify_candidates * self.verify_twins
        )
        return self.screen_twins, self.screen_twins + rest

    def explore_per_scene(self, library_size: int = 0) -> int:
        """Explore candidates of a scene, a library's of ``library_size`` entries included."""
        return self.explore_candidates + min(max(self.library_members, 0), library_size)

    def rollouts_per_deepen_round(self) -> int:
        return self.deepen_candidates * self.explore_twins + (self.verify_candidates - 1) * self.verify_twins


class SearchCancelled(RuntimeError):
    """The caller's ``cancelled()`` said stop; nothing was chosen."""


@dataclasses.dataclass
class Decision:
    """The chosen primitive of one scene and the evidence for it."""

    action: np.ndarray | None
    """(7,) in [-1, 1], or None when no candidate was plannable."""
    predicted_success: float
    """Success rate of the action over its verification twins (screen twins if it stopped there)."""
    predicted_interval: tuple[float, float]
    """95 % Wilson interval of that rate."""
    twins: int
    """Twins that rate is over."""
    source: str
    """"policy" (the policy's action), "search" or "none" (nothing plannable)."""
    policy_action: np.ndarray
    candidates: np.ndarray
    """(C, 7) every candidate tried (the policy's first)."""
    candidate_success: np.ndarray
    """(C,) each one's success rate over the twins it saw."""
    candidate_twins: np.ndarray
    """(C,) how many twins each saw."""
    rollouts: int
    seconds: float
    stages: list = dataclasses.field(default_factory=list)
    origin: str = "policy"
    """The stage that proposed the chosen primitive (policy, explore, library, refine, deepen)."""
    plan_checks: int = 0
    plan_refusals: int = 0


def wilson(successes: float, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


class _Rollouts:
    """Runs (twin scene, action) pairs in batched simulations of a few cached sizes."""

    def __init__(self, primitive: PrimitiveConfig, device: str | None, batch_envs: int, lanes: int | None = None):
        self.primitive = primitive
        self.device, self.batch_envs, self.lanes = device, int(batch_envs), lanes
        self._envs: dict[int, DLOInsertionEnv] = {}

    def _env(self, size: int) -> DLOInsertionEnv:
        if size not in self._envs:
            if len(self._envs) >= 6:
                self._envs.pop(next(iter(self._envs)))
            self._envs[size] = DLOInsertionEnv(
                size,
                TaskConfig(flexibility=Flexibility.NONE),
                primitive=self.primitive,
                device=self.device,
                lanes=self.lanes,
            )
        return self._envs[size]

    def run(self, twins: list[dict], actions: np.ndarray, between: Callable[[int], None]):
        """Success (bool) and avg. distance [cm] of each pair; ``between(done)`` after each batch."""
        N = len(twins)
        success, distance = np.zeros(N, bool), np.zeros(N)
        for start in range(0, N, self.batch_envs):
            stop = min(N, start + self.batch_envs)
            size = stop - start
            padded = size if size == self.batch_envs else int(16 * math.ceil(size / 16))
            idx = list(range(start, stop)) + [stop - 1] * (padded - size)
            env = self._env(padded)
            env.set_scenes(
                {
                    "ring_centre_m": np.stack([twins[i]["ring_centre_m"] for i in idx]),
                    "ring_angle_rad": np.array([twins[i]["ring_angle_rad"] for i in idx]),
                    "ring_radius_m": np.array([twins[i]["ring_radius_m"] for i in idx]),
                    "materials": [twins[i]["materials"] for i in idx],
                    "head_x_m": np.array([twins[i]["head_x_m"] for i in idx]),
                }
            )
            _, infos = env.step_batch(np.asarray(actions)[idx])
            success[start:stop] = [bool(i["success"]) for i in infos[:size]]
            distance[start:stop] = [float(i["avg_distance_cm"]) for i in infos[:size]]
            between(stop)
        return success, distance


class _Scene:
    """One scene's search state: its twins and every candidate's outcomes per twin."""

    def __init__(self, know: Knowledge, seed: int, cfg: SearchConfig, uncertainty: Uncertainty):
        self.know, self.cfg = know, cfg
        self.rng = np.random.default_rng([int(seed), 16])
        pool = cfg.screen_twins + cfg.verify_twins
        self.twins = make_twins(know, pool, self.rng, uncertainty)
        self.actions: list[np.ndarray] = []
        self.origins: list[str] = []
        """Per candidate, the stage that proposed it (policy, explore, library, refine, deepen)."""
        self.results: list[dict[int, tuple[bool, float]]] = []  # per candidate: twin -> (success, distance)
        self.done = False
        self.stages: list[str] = []
        self.verified: list[int] = []
        self.plan_ok: dict[int, bool] = {}
        """Candidate -> whether ``plannable`` accepted it (each is asked once)."""
        self.plan_ahead: dict[int, bool] = {}
        """Candidate -> ``plannable``'s answer computed ahead (``TwinSearch._ask_ahead``), not yet
        asked for: it counts as a question only when ``_plans`` takes it."""
        self.plan_cap = cfg.max_plan_checks
        """Most ``plannable`` questions for this scene (each deepen round adds deepen_plan_checks)."""

    def add(self, action, origin: str) -> int:
        self.actions.append(np.clip(np.asarray(action, dtype=float), -1.0, 1.0))
        self.origins.append(origin)
        self.results.append({})
        return len(self.actions) - 1

    def rate(self, c: int, twins=None) -> tuple[float, float, int]:
        r = self.results[c] if twins is None else {k: v for k, v in self.results[c].items() if k in twins}
        if not r:
            return 0.0, -100.0, 0
        s = np.array([v[0] for v in r.values()], float)
        d = np.array([v[1] for v in r.values()], float)
        return float(s.mean()), float(d.mean()), len(r)

    def smoothed(self, c: int) -> float:
        """Own rate blended with the kernel-weighted rate of the candidates around it."""
        acts = np.stack(self.actions)
        rates = np.array([self.rate(k)[0] for k in range(len(acts))])
        counts = np.array([self.rate(k)[2] for k in range(len(acts))], float)
        w = np.exp(-0.5 * (np.linalg.norm(acts - acts[c], axis=1) / self.cfg.kernel_bandwidth) ** 2) * counts
        hood = float(np.sum(w * rates) / max(np.sum(w), 1e-12))
        return (1 - self.cfg.smoothing_weight) * rates[c] + self.cfg.smoothing_weight * hood


class TwinSearch:
    """The twin searcher of one policy (trained with f) in one task layout."""

    def __init__(
        self,
        policy,
        config: SearchConfig = SearchConfig(),
        uncertainty: Uncertainty = Uncertainty(),
        layout: str = "arm",
        plannable: Callable[[Knowledge, np.ndarray], bool] | None = None,
        device: str | None = None,
        execution: PrimitiveConfig | None = None,
        lanes: int | None = None,
    ):
        """``execution``: the primitive the twins roll out, by default the layout's (Table II's
        task, the PD primitive); ``sim.primitive.executed_on_arm(...)`` where the arm will execute
        the choice (``dlo trial --search``): a twin predicts only the motion it simulates.
        ``lanes``: CUDA threads per twin rope (``sim.rope_sim.BatchedRopeSim``; None: its default)."""
        from models.insertion_policy import observes_flexibility

        if not observes_flexibility(policy):
            raise ValueError("twin search starts from a policy trained with f (Ours w/ f); this one takes no f")
        self.policy, self.cfg, self.uncertainty, self.layout = policy, config, uncertainty, layout
        self.plannable = plannable
        self._ahead = None  # (scene, candidate, future) of the plan check running beside the screen
        self._ahead_pool: concurrent.futures.ThreadPoolExecutor | None = None
        execution = layout_config(layout) if execution is None else execution
        if execution.layout != layout:
            raise ValueError(f"execution is a {execution.layout!r}-layout primitive, the search's layout is {layout!r}")
        self._rollouts = _Rollouts(execution, device, config.batch_envs, lanes)
        from models import search_library

        name = getattr(policy, "source_name", None)  # load_policy's file name: "shipped" finds its own library
        self.library = search_library.resolve(config.library, layout, name) if config.library_members > 0 else None

    @property
    def library_size(self) -> int:
        """Entries of the library the search proposes from (0: none)."""
        return 0 if self.library is None else len(self.library)

    # ---- the policy's view ----------------------------------------------------------------------
    def policy_gaussian(self, knows: list[Knowledge]) -> tuple[np.ndarray, np.ndarray]:
        """Pre-squash mean and std (E, 7) of the SAC actor on the noisy observations, each scene on its own
        (so that a scene's decision does not depend on the batch it came in)."""
        import torch

        obs = observation(
            np.stack([k.rope_m for k in knows]),
            np.stack([k.ring_centre_m for k in knows]),
            np.array([k.ring_angle_rad for k in knows]),
            np.array([k.ring_radius_m for k in knows]),
            np.array([k.flexibility_per_m for k in knows]),
        )
        actor = self.policy.actor
        means, stds = [], []
        with torch.inference_mode():  # one scene at a time: a batch's matmul rounds differently
            for row in torch.as_tensor(obs):
                mean, log_std, _ = actor.get_action_dist_params(row[None])
                means.append(mean.numpy()[0].astype(float))
                stds.append(np.exp(log_std.numpy()[0].astype(float)))
        return np.stack(means), np.stack(stds)

    def preflight(self, know: Knowledge, action, twins: int = 64, seed: int = 0) -> dict:
        """Success rate, its Wilson interval and mean distance [cm] of one primitive over ``twins``
        fresh twins of what the robot knows (the Policy panel's Preflight on the search's twins)."""
        rng = np.random.default_rng([int(seed), 64])
        scenes = make_twins(know, int(twins), rng, self.uncertainty)
        s, d = self._rollouts.run(
            scenes, np.repeat(np.asarray(action, float)[None], len(scenes), axis=0), lambda done: None
        )
        return {
            "success_rate": float(s.mean()),
            "interval": wilson(s.sum(), len(s)),
            "avg_distance_cm": float(d.mean()),
            "twins": len(s),
        }

    # ---- the search -----------------------------------------------------------------------------
    def decide(
        self, know: Knowledge, seed: int = 0, time_budget_s: float | None = None, progress=None, cancelled=None
    ) -> Decision:
        """The primitive to execute for one scene (see the module docstring)."""
        return self.decide_batch([know], [seed], time_budget_s, progress, cancelled)[0]

    def decide_batch(
        self, knows: list[Knowledge], seeds, time_budget_s: float | None = None, progress=None, cancelled=None
    ) -> list[Decision]:
        """``decide`` for many scenes at once (their rollouts share batched simulations); scene k's
        result depends only on its knowledge and seeds[k], not on the others in the batch."""
        try:
            return self._decide_batch(knows, seeds, time_budget_s, progress, cancelled)
        finally:
            self._settle_ahead()

    def _decide_batch(self, knows, seeds, time_budget_s, progress, cancelled) -> list[Decision]:
        t0 = time.perf_counter()
        cfg = self.cfg
        scenes = [_Scene(k, s, cfg, self.uncertainty) for k, s in zip(knows, seeds)]
        mean, std = self.policy_gaussian(knows)
        for sc, m in zip(scenes, mean):
            sc.add(np.tanh(m), "policy")
        screen_n, full_n = cfg.rollouts_per_decision(self.library_size)
        total = [len(scenes) * screen_n]
        done = [0]
        rate = [None]  # measured seconds per rollout

        def between(k):
            if progress is not None:
                progress(done[0] + k, total[0], stage[0])
            if cancelled is not None and cancelled():
                raise SearchCancelled("twin search cancelled")

        stage = ["screen"]

        def run(jobs):
            """jobs: (scene, candidate, twin index); fills the scenes' results."""
            if not jobs:
                return
            t = time.perf_counter()
            s, d = self._rollouts.run(
                [sc.twins[k] for sc, _, k in jobs], np.stack([sc.actions[c] for sc, c, _ in jobs]), between
            )
            done[0] += len(jobs)
            rate[0] = (time.perf_counter() - t) / len(jobs)
            for (sc, c, k), si, di in zip(jobs, s, d):
                sc.results[c][k] = (bool(si), float(di))

        def fits(n_rollouts):
            if time_budget_s is None:
                return True
            return time.perf_counter() - t0 + n_rollouts * (rate[0] or 0.0) <= time_budget_s

        if cancelled is not None and cancelled():
            raise SearchCancelled("twin search cancelled")
        if len(scenes) == 1:  # one decision waits for its screen: check the policy's action meanwhile
            self._ask_ahead(scenes[0], 0)
        run([(sc, 0, k) for sc in scenes for k in range(cfg.screen_twins)])
        for sc in scenes:
            sc.stages = ["screen"]
            if sc.rate(0)[0] == 1.0 and self._plans(sc, 0):
                sc.done = True
        active = [sc for sc in scenes if not sc.done]
        total[0] += len(active) * (full_n - screen_n)

        # explore: the policy's own Gaussian, steps around its action, the hang-and-lower family
        explore_twins = list(range(min(cfg.explore_twins, cfg.screen_twins)))
        if active and fits(len(active) * cfg.explore_per_scene(self.library_size) * len(explore_twins)):
            stage[0] = "explore"
            jobs = []
            for sc, m, sd in zip(scenes, mean, std):
                if sc.done:
                    continue
                for a, origin in self._explore(sc, m, sd):
                    c = sc.add(a, origin)
                    jobs += [(sc, c, k) for k in explore_twins]
                sc.stages.append("explore")
            run(jobs)
        # refine: one CEM step from the elite of everything tried
        refine_twins = list(range(cfg.explore_twins, cfg.screen_twins)) or explore_twins
        if active and len(active[0].actions) > 1 and fits(len(active) * cfg.refine_candidates * len(refine_twins)):
            stage[0] = "refine"
            run(self._cem_jobs(active, cfg.refine_candidates, refine_twins, "refine"))
        # verify: the policy's action and the best by the smoothed score, on fresh twins
        fresh = list(range(cfg.screen_twins, cfg.screen_twins + cfg.verify_twins))
        if active and cfg.verify_twins and fits(len(active) * cfg.verify_candidates * len(fresh)):
            stage[0] = "verify"
            jobs = []
            for sc in active:
                others = self._to_verify(sc)
                sc.verified = ([0] if self._plans(sc, 0) else []) + others
                jobs += [(sc, c, k) for c in sc.verified for k in fresh]
                sc.stages.append("verify")
            run(jobs)
        # deepen: where nothing verified inserts deepen_below of the fresh twins, more CEM rounds
        for r in range(cfg.deepen_rounds if cfg.verify_twins else 0):
            deep = [sc for sc in active if "verify" in sc.stages and self._best_fresh(sc, fresh) < cfg.deepen_below]
            if not deep or not fits(len(deep) * cfg.rollouts_per_deepen_round()):
                break
            stage[0] = "deepen"
            total[0] += len(deep) * cfg.rollouts_per_deepen_round()
            twins = explore_twins if r % 2 else refine_twins  # alternate: the elite is not fitted to one draw
            run(self._cem_jobs(deep, cfg.deepen_candidates, twins, "deepen"))
            jobs = []
            for sc in deep:
                sc.plan_cap += cfg.deepen_plan_checks
                new = self._to_verify(sc)
                sc.verified += new
                jobs += [(sc, c, k) for c in new for k in fresh]
            run(jobs)
        seconds = time.perf_counter() - t0
        return [self._decide(sc, fresh, seconds) for sc in scenes]

    def _explore(self, sc: _Scene, mean_pre: np.ndarray, std_pre: np.ndarray) -> list[tuple[np.ndarray, str]]:
        """(action, origin) of the explore candidates: explore_candidates drawn with the scene's
        generator, then (no draws) the library's members for this scene."""
        cfg = self.cfg
        from_policy = np.tanh(mean_pre + std_pre * sc.rng.standard_normal((cfg.policy_samples, ACTION_DIM)))
        parts = [from_policy]
        n_family = 0
        if self.layout == "arm" and sc.know.flexibility_per_m >= cfg.family_min_f_per_m and cfg.family_members:
            from models.policy_ceiling import family, hang_and_lower_actions

            members = family()
            pick = sc.rng.choice(len(members), size=min(cfg.family_members, len(members)), replace=False)
            parts.append(
                np.concatenate(
                    [hang_and_lower_actions(np.array([sc.know.ring_angle_rad]), *members[i]) for i in pick]
                ).astype(float)
            )
            n_family = len(pick)
        rest = max(cfg.explore_candidates - cfg.policy_samples - n_family, 0)
        uniform = int(round(cfg.uniform_fraction * rest))
        parts.append(sc.actions[0] + cfg.local_sigma * sc.rng.standard_normal((rest - uniform, ACTION_DIM)))
        parts.append(sc.rng.uniform(-1.0, 1.0, (uniform, ACTION_DIM)))
        out = [(a, "explore") for a in np.concatenate(parts)[: cfg.explore_candidates]]
        if self.library is not None:
            from models.search_library import features

            k = sc.know
            here = features(k.ring_angle_rad, k.flexibility_per_m, k.ring_centre_m, head_x_estimate(k.rope_m))
            out += [(a, "library") for a in self.library.nearest(here, cfg.library_members)]
        return out

    def _cem(self, sc: _Scene, count: int) -> np.ndarray:
        """``count`` draws of a diagonal Gaussian fitted to the elite of everything tried."""
        cfg = self.cfg
        elite = np.stack([sc.actions[c] for c in self._ranked(sc)[: cfg.elite]])
        mu, sd = elite.mean(0), np.maximum(elite.std(0), cfg.min_refine_sigma)
        return mu + sd * sc.rng.standard_normal((count, ACTION_DIM))

    def _cem_jobs(self, scenes: list[_Scene], count: int, twins: list[int], stage: str) -> list:
        """``count`` CEM candidates for each scene (added to it), each on ``twins``: the jobs to run."""
        jobs = []
        for sc in scenes:
            for a in self._cem(sc, count):
                c = sc.add(a, stage)
                jobs += [(sc, c, k) for k in twins]
            sc.stages.append(stage)
        return jobs

    def _to_verify(self, sc: _Scene) -> list[int]:
        """Up to verify_candidates - 1 not yet verified candidates other than the policy's, best by
        the smoothed score first, that the planner accepts: only what the arm can do is worth it."""
        out = []
        for c in self._ranked(sc, smoothed=True):
            if len(out) >= self.cfg.verify_candidates - 1 or len(sc.plan_ok) >= sc.plan_cap:
                break
            if c != 0 and c not in sc.verified and self._plans(sc, c):
                out.append(c)
        return out

    def _best_fresh(self, sc: _Scene, fresh: list[int]) -> float:
        return max((sc.rate(c, fresh)[0] for c in sc.verified), default=0.0)

    def _ranked(self, sc: _Scene, smoothed: bool = False) -> list[int]:
        """Candidates best first: (success, distance) over their twins, or the smoothed score."""

        def key(c):
            s, d, _ = sc.rate(c)
            return (sc.smoothed(c) if smoothed else s, s, d)

        return sorted(range(len(sc.actions)), key=key, reverse=True)

    def _plans(self, sc: _Scene, c: int) -> bool:
        self._settle_ahead()  # plannable is never asked twice at once
        if c not in sc.plan_ok:
            if c in sc.plan_ahead:
                sc.plan_ok[c] = sc.plan_ahead.pop(c)
            else:
                sc.plan_ok[c] = True if self.plannable is None else bool(self.plannable(sc.know, sc.actions[c]))
        return sc.plan_ok[c]

    def _ask_ahead(self, sc: _Scene, c: int) -> None:
        """Start ``plannable`` on candidate c in a worker thread while the screen's rollouts run.
        Why: a single decision's median is its screen followed by this one plan check; on a GPU the
        rollouts leave the CPU idle, so the two overlap (the answer is the same, and it counts as a
        question only when ``_plans`` takes it, so the search's choices do not change)."""
        if self.plannable is None or c in sc.plan_ok:
            return
        if self._ahead_pool is None:
            self._ahead_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="plan-ahead")
        self._ahead = (sc, c, self._ahead_pool.submit(self.plannable, sc.know, sc.actions[c]))

    def _settle_ahead(self) -> None:
        """Wait for the plan check running ahead, if any, and keep its answer for its candidate (an
        error surfaces when that candidate is asked, as it would have without the head start)."""
        if self._ahead is None:
            return
        sc, c, future = self._ahead
        self._ahead = None
        try:
            sc.plan_ahead[c] = bool(future.result())
        except Exception:  # asked again, synchronously, by _plans: the error surfaces there
            pass

    def _decide(self, sc: _Scene, fresh: list[int], seconds: float) -> Decision:
        cfg = self.cfg
        if sc.done:
            order, twins = [0], list(range(cfg.screen_twins))
        elif "verify" in sc.stages:
            # the verified, best on the fresh twins first; then the rest by the smoothed score
            verified = sorted(sc.verified, key=lambda c: sc.rate(c, fresh)[:2], reverse=True)
            order = verified + [c for c in self._ranked(sc, smoothed=True) if c not in verified]
            twins = fresh
        else:  # the budget ran out before verification: the smoothed score over what was tried
            order, twins = self._ranked(sc, smoothed=True), None
        chosen = None
        for c in order:
            if c not in sc.plan_ok and len(sc.plan_ok) >= sc.plan_cap:
                break
            if self._plans(sc, c):
                chosen = c
                break
        rates = [sc.rate(c) for c in range(len(sc.actions))]
        common = dict(
            policy_action=sc.actions[0],
            candidates=np.stack(sc.actions),
            candidate_success=np.array([r[0] for r in rates]),
            candidate_twins=np.array([r[2] for r in rates]),
            rollouts=int(sum(len(r) for r in sc.results)),
            seconds=seconds,
            stages=list(sc.stages),
            plan_checks=len(sc.plan_ok) if self.plannable else 0,
            plan_refusals=sum(not ok for ok in sc.plan_ok.values()),
        )
        if chosen is None:
            return Decision(None, 0.0, (0.0, 1.0), 0, "none", origin="none", **common)
        s, _, n = sc.rate(chosen, twins if chosen in sc.verified or sc.done else None)
        return Decision(
            sc.actions[chosen].astype(np.float32),
            s,
            wilson(s * n, n),
            n,
            "policy" if chosen == 0 else "search",
            origin=sc.origins[chosen],
            **common,
        )


class EvalSearcher:
    """The twin search as ``models.policy_eval``'s ``policy(obs, env) -> actions``: each batch of
    true scenes is observed as a robot would (``observe``, seeded by the evaluation's seed and the
    batch), decided by ``search``, and ``on_step`` marks as failed every scene where nothing the
    search tried was plannable (the robot would not move; the rollout ran the policy's action only
    to keep the batch whole). ``log_path``: one JSON line per scene as the batches come."""

    def __init__(self, search: TwinSearch, seed: int, uncertainty: Uncertainty = Uncertainty(), log_path=None):
        from models.flex_estimators import load_estimator

        self.search, self.seed, self.uncertainty = search, int(seed), uncertainty
        self.estimator = load_estimator("gnn")
        self.log_path = log_path
        self.batch = 0
        """The evaluation batch the next call decides (it seeds the batch's looks and searches)."""
        self._pending: list = []
        self.last_records: list[dict] = []
        """The log records of the last batch's scenes, as written to ``log_path`` (a JSON line each)."""
        if log_path is not None:
            import pathlib

            pathlib.Path(log_path).parent.mkdir(parents=True, exist_ok=True)
            pathlib.Path(log_path).write_text("")

    def __call__(self, obs, env) -> np.ndarray:
        from models.insertion_policy import true_flexibility

        rng = np.random.default_rng([self.seed, 1616, self.batch])
        knows = observe(env.scenes, rng, self.uncertainty, self.estimator)
        seeds = [self.seed * 1_000_003 + self.batch * 4096 + e for e in range(len(knows))]
        decisions = self.search.decide_batch(knows, seeds)
        f = true_flexibility(env.scenes["materials"])
        self._pending = [
            (d, k, float(fe), float(th)) for d, k, fe, th in zip(decisions, knows, f, env.scenes["ring_angle_rad"])
        ]
        self.batch += 1
        return np.stack([d.action if d.action is not None else d.policy_action for d in decisions]).astype(np.float32)

    def on_step(self, infos: list[dict]) -> list[dict]:
        import json

        out, records = [], []
        for info, (d, k, f, theta) in zip(infos, self._pending):
            if d.action is None:
                info = {**info, "success": False, "unplannable": True}
            out.append(info)
            records.append(
                {
                    "batch": self.batch - 1,
                    "f_true_per_m": f,
                    "f_estimate_per_m": k.flexibility_per_m,
                    "ring_angle_rad": theta,
                    "source": d.source,
                    "origin": d.origin,
                    "success": bool(info["success"]),
                    "avg_distance_cm": float(info["avg_distance_cm"]),
                    "predicted_success": d.predicted_success,
                    "twins": d.twins,
                    "rollouts": d.rollouts,
                    "candidates": len(d.candidates),
                    "stages": d.stages,
                    "plan_checks": d.plan_checks,
                    "plan_refusals": d.plan_refusals,
                    "batch_seconds": d.seconds,
                    "action": None if d.action is None else [float(x) for x in d.action],
                    "knowledge": {
                        "ring_angle_rad": float(k.ring_angle_rad),
                        "ring_centre_m": [float(x) for x in k.ring_centre_m],
                        "head_x_m": head_x_estimate(k.rope_m),
                    },
                }
            )
        self.last_records = records
        if self.log_path is not None:
            with open(self.log_path, "a") as fh:
                fh.write("\n".join(json.dumps(r) for r in records) + "\n")
        return out


def bench(
    scenes: int = 16,
    seed: int = 4242,
    theta: str = "rand",
    policy_path=None,
    layout: str = "arm",
    device: str | None = None,
    plannable=None,
    config: SearchConfig = SearchConfig(),
    time_budget_s: float | None = None,
    lanes: int | None = None,
) -> dict:
    """Seconds per decision (observation to chosen primitive) over ``scenes`` scenes drawn as the
    evaluation draws them (1 cm ring; a seed that is not Table II's), one ``decide`` at a time after
    one warm-up: what `dlo bench search` prints."""
    import os

    from models.flex_estimators import load_estimator
    from models.insertion_policy import DEFAULT_POLICY_PATH, load_policy, true_flexibility

    policy = load_policy(policy_path or DEFAULT_POLICY_PATH, expect_flexibility=True, expect_layout=layout)
    env = DLOInsertionEnv(
        scenes,
        TaskConfig(theta=theta, flexibility=Flexibility.GIVEN),
        primitive=layout_config(layout),
        flexibility_fn=true_flexibility,
    )
    env.reset_batch(seed=seed, options={"ring_radius_m": 0.01})
    knows = observe(env.scenes, np.random.default_rng([seed, 1616]), estimator=load_estimator("gnn"))
    search = TwinSearch(policy, config, layout=layout, plannable=plannable, device=device, lanes=lanes)
    search.decide(knows[0], seed=scenes)  # warm-up (another seed): kernels loaded, environments of every size allocated
    load_before = os.getloadavg()
    decisions = [search.decide(k, seed=e, time_budget_s=time_budget_s) for e, k in enumerate(knows)]
    secs = np.array([d.seconds for d in decisions])
    rolls = np.array([d.rollouts for d in decisions])
    searched = np.array([len(d.stages) > 1 for d in decisions])
    screen_n, full_n = config.rollouts_per_decision(search.library_size)
    return {
        "benchmark": "search",
        "device": device or "cpu",
        "lanes": "auto" if lanes is None else lanes,
        "layout": layout,
        "theta": theta,
        "decisions": scenes,
        "seconds_median": float(np.median(secs)),
        "seconds_max": float(secs.max()),
        "seconds_median_searched": float(np.median(secs[searched])) if searched.any() else None,
        "searched_fraction": float(searched.mean()),
        "rollouts_median": float(np.median(rolls)),
        "rollouts_max": int(rolls.max()),
        "rollouts_per_s": float(rolls.sum() / secs.sum()),
        "candidates_max": int(max(len(d.candidates) for d in decisions)),
        "twins_screen": config.screen_twins,
        "twins_verify": config.verify_twins,
        "library_entries": search.library_size,
        "rollouts_per_decision": {"screen_only": screen_n, "full_search": full_n},
        "plan_checks_max": int(max(d.plan_checks for d in decisions)),
        "time_budget_s": time_budget_s,
        "load_average_1_5_15": [list(load_before), list(os.getloadavg())],
    }


def log_by_flexibility(
    log_path, theta: str = "rand", episodes: int = 512, seed: int = 12345, bins: int = 5, ring_radius_m: float = 0.01
) -> dict:
    """Success per fifth (``bins``) of f of the scenes an ``EvalSearcher`` log holds so far, the bins
    being the quantiles of the full evaluation's ``episodes`` scenes (what `dlo policy eval --by-flex`
    cuts), so that a run still going reports the same bins it will end with."""
    rows = _log_rows(log_path)
    f = np.array([r["f_true_per_m"] for r in rows])
    s = np.array([r["success"] for r in rows], dtype=bool)
    edges, which = _flexibility_bins(f, theta, episodes, seed, bins, ring_radius_m)
    return {
        "log": str(log_path),
        "scenes_done": len(rows),
        "of": episodes,
        "success_rate": float(s.mean()) if len(s) else None,
        "sources": {k: sum(r["source"] == k for r in rows) for k in ("policy", "search", "none")},
        "predicted_success_mean": float(np.mean([r["predicted_success"] for r in rows])) if rows else None,
        "by_flexibility": [
            {
                "f_min_per_m": float(edges[b]),
                "f_max_per_m": float(edges[b + 1]),
                "success_rate": float(s[which == b].mean()) if np.any(which == b) else None,
                "episodes": int((which == b).sum()),
            }
            for b in range(bins)
        ],
    }


def _flexibility_bins(f, theta: str, episodes: int, seed: int, bins: int, ring_radius_m: float):
    """(edges, bin of each of ``f``): the quantile bins of the full evaluation's ``episodes`` scenes'
    true f (what `dlo policy eval --by-flex` cuts), so that a log still growing keeps its bins."""
    from models.policy_ceiling import band_scenes

    f_all = band_scenes(theta, episodes, seed, (0.0, 1.0), ring_radius_m)["scenes"]["flexibility"]
    edges = np.quantile(f_all, np.linspace(0.0, 1.0, bins + 1))
    return edges, np.clip(np.searchsorted(edges, f, side="right") - 1, 0, bins - 1)


def _log_rows(log_path) -> list[dict]:
    """A twin-search log's lines in batch order: a run of batch tasks (Ray, `--workers`) appends
    whole batches as they finish; within a batch, lines are in scene order."""
    import json

    rows = [json.loads(line) for line in open(log_path) if line.strip()]
    return sorted(rows, key=lambda r: r.get("batch", 0))  # stable: scene order within a batch


def union_of_logs(
    log_paths, theta: str = "rand", episodes: int = 512, seed: int = 12345, bins: int = 5, ring_radius_m: float = 0.01
) -> dict:
    """Several policies' twin-search logs of one evaluation (the same scenes): per log and per bin of
    f, how many of the scenes that every log holds it inserted, and how many *any* of them inserted.
    The union says what a search from some policy found for a scene, from the same look: where it is
    far above one policy's row, that policy's search is the limit, not the scenes."""
    if len(log_paths) < 2:
        raise ValueError("a union needs two or more twin-search logs of the same evaluation")
    logs = [_log_rows(p) for p in log_paths]
    keyed = []
    for rows in logs:
        seen, keys = {}, {}
        for r in rows:
            b = r.get("batch", 0)
            keys[(b, seen.get(b, 0))] = r
            seen[b] = seen.get(b, 0) + 1
        keyed.append(keys)
    common = sorted(set.intersection(*(set(k) for k in keyed)))
    for key in common:
        fs = [k[key]["f_true_per_m"] for k in keyed]
        if max(fs) - min(fs) > 1e-9 * max(1.0, abs(fs[0])):
            raise ValueError(
                f"scene {key[1]} of batch {key[0]} has true f {fs} in the logs: they are not of the same evaluation "
                "(give the logs of one --theta, --episodes and --seed)"
            )
    f = np.array([keyed[0][k]["f_true_per_m"] for k in common])
    s = np.array([[k[key]["success"] for key in common] for k in keyed], dtype=bool)  # (logs, scenes)
    edges, which = _flexibility_bins(f, theta, episodes, seed, bins, ring_radius_m)
    union = s.any(axis=0)
    return {
        "logs": [str(p) for p in log_paths],
        "scenes_common": len(common),
        "of": episodes,
        "inserted": [int(x) for x in s.sum(axis=1)],
        "inserted_by_any": int(union.sum()),
        "by_flexibility": [
            {
                "f_min_per_m": float(edges[b]),
                "f_max_per_m": float(edges[b + 1]),
                "episodes": int((which == b).sum()),
                "inserted": [int(x) for x in s[:, which == b].sum(axis=1)],
                "inserted_by_any": int(union[which == b].sum()),
            }
            for b in range(bins)
        ],
    }
