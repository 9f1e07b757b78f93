"""One trial: camera frame -> perception -> policy -> bridge plan -> executed arm motion -> rope -> verdict.

Stages, in order; each may refuse, and a refusal ends the trial as a failure named by its stage:
1. ``perception``: the rope held at the estimation grasp is settled (``sim.statics``) and rendered
   (``cell.render_estimation_frame``); ``workbench.perception.perceive`` extracts the particles, f
   (the shipped GNN) and the ring pose from that frame alone (a ``PerceptionError`` or no ring ->
   refused);
2. ``policy``: the policy's observation is built from what was perceived (ring pose, f) and the
   rope on the table as observed (``cell.observed_table_rope``), never from the truth; its action
   (or the twin search's, ``models.twin_search``, from the same knowledge) is decoded into the
   grasp particle and poses (``sim.primitive``);
3. ``plan``: the bridge plans the primitive (Pinocchio IK, limits, workspace and collisions, the
   perceived ring as the obstacle); a refusal carries the bridge's code (``no_ik``, ``collision``...);
4. ``execution``: the bridge executes it on its backend while the state stream (>= 50 Hz) is
   recorded; a motion that does not succeed (stopped, fault, heartbeat) is refused with its error;
5. ``rope``: the simulated rope follows the **executed** TCP trajectory from the moment the hand
   closed on it (held at the grasp's offset in the hand frame, interpolated to the simulator's
   frame rate, on the arm's own clock: each state's ``t_state``), then holds ``HOLD_S`` (a stream
   too sparse or a diverged rope -> refused); success
   is judged as Table II judges it (``sim.insertion.insertion_metrics``) against the true ring, and
   a miss is an ``insertion`` failure.
The same scene with the truth (particles, f label, ring) through the simulated primitive
(``ground_truth_outcome``) measures what perception and execution cost.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np

from sim.env import DLOInsertionEnv, TaskConfig, observation
from sim.insertion import ring_metrics
from sim.primitive import PrimitiveConfig, primitive_trajectory
from workbench.trial.cell import TrialScene, observed_table_rope, render_estimation_frame, ring_in_task

STAGES = ("perception", "policy", "plan", "execution", "rope", "insertion")
"""Where a trial can fail; ``insertion``: every stage did its part and the rope did not come out
of the ring's floor."""
HOLD_S = PrimitiveConfig().phase_durations_s[-1]
"""The task's hold phase: how long the rope is held still at the end before it is judged [s]."""
MIN_STATE_RATE_HZ = 50.0
ROPE_STEPS = ("lift", "transfer", "insert")
"""The plan's steps during which the hand holds the rope (PROTOCOL.md: open, approach, grasp, then these)."""


class TrialRefused(Exception):
    """A stage refused; ``stage`` is one of ``STAGES``."""

    def __init__(self, stage: str, reason: str):
        super().__init__(f"{stage}: {reason}")
        self.stage, self.reason = stage, reason


@dataclasses.dataclass
class TrialResult:
    scene: TrialScene
    success: bool
    avg_distance_cm: float | None
    """The paper's signed distance (None when a stage refused before the rope moved)."""
    failed_stage: str | None = None
    reason: str = ""
    perceived: dict = dataclasses.field(default_factory=dict)
    """f and ring pose perceived, beside the truth."""
    action: list | None = None
    executed_s: float | None = None
    state_rate_hz: float | None = None
    frame: np.ndarray | None = None
    """The rendered BGR frame with the perception's overlay (for the contact sheet)."""
    timings_s: dict = dataclasses.field(default_factory=dict)

    def as_dict(self) -> dict:
        return {
            "dlo": self.scene.dlo,
            "angle_deg": self.scene.angle_deg,
            "seed": self.scene.seed,
            "success": self.success,
            "avg_distance_cm": self.avg_distance_cm,
            "failed_stage": self.failed_stage,
            "reason": self.reason,
            "perceived": self.perceived,
            "action": self.action,
            "executed_s": self.executed_s,
            "state_rate_hz": self.state_rate_hz,
            "timings_s": {k: round(v, 3) for k, v in self.timings_s.items()},
        }


# ---- 1. perception -----------------------------------------------------------------------------
def perceive_scene(scene: TrialScene, held_rope_m: np.ndarray, keep_frame=None) -> tuple[dict, np.ndarray]:
    """f and the ring (task frame) from the rendered estimation frame; the frame with an overlay.
    ``keep_frame(image)`` receives the frame before it is perceived (a refused one is kept too)."""
    import cv2

    from workbench.perception.errors import PerceptionError
    from workbench.perception.pipeline import PerceptionConfig, perceive
    from workbench.trial.cell import segmentation

    image, background, camera = render_estimation_frame(scene, held_rope_m)
    if keep_frame is not None:
        keep_frame(image)
    try:
        result = perceive(image, camera, PerceptionConfig(segment=segmentation()), background_bgr=background)
    except PerceptionError as exc:
        raise TrialRefused("perception", f"{type(exc).__name__}: {exc}") from exc
    overlay = image.copy()
    cv2.polylines(overlay, [np.round(result.centre_line_px).astype(np.int32).reshape(-1, 1, 2)], False, (0, 255, 0), 2)
    if result.ring_pose is None:
        raise TrialRefused("perception", "no ring marker seen in the frame")
    ring = ring_in_task(result.ring_pose.centre_m, result.ring_pose.angle_rad, scene.ring)
    centre_px = camera.project(np.asarray(result.ring_pose.centre_m)[None])[0]
    tip_px = camera.project((np.asarray(result.ring_pose.centre_m) + 0.06 * ring.axis)[None])[0]
    cv2.arrowedLine(overlay, tuple(int(v) for v in centre_px), tuple(int(v) for v in tip_px), (0, 0, 255), 3)
    return {"flexibility_per_m": float(result.flexibility_per_m), "ring": ring}, overlay


# ---- 2. policy ---------------------------------------------------------------------------------
def decide(
    model,
    perceived: dict,
    table_rope_observed_m: np.ndarray,
    config: PrimitiveConfig,
    frame_dt_s: float,
    searcher=None,
    seed: int = 0,
):
    """The primitive chosen from what was perceived: the policy's action, or with ``searcher`` (a
    ``models.twin_search.TwinSearch``) the twin search's, which starts from it."""
    from models.insertion_policy import observes_flexibility

    ring = perceived["ring"]
    f = perceived["flexibility_per_m"] if observes_flexibility(model) else None
    if searcher is not None:
        from models.twin_search import Knowledge

        decision = searcher.decide(
            Knowledge(
                np.asarray(table_rope_observed_m),
                np.asarray(ring.centre_m, dtype=float),
                float(ring.angle_rad),
                float(ring.inner_radius_m),
                float(f),
            ),
            seed=seed,
        )
        if decision.action is None:
            raise TrialRefused("policy", "the twin search found no candidate the arm can plan")
        action = np.asarray(decision.action, dtype=float).reshape(1, -1)
    else:
        obs = observation(
            table_rope_observed_m[None],
            np.array([ring.centre_m]),
            np.array([ring.angle_rad]),
            np.array([ring.inner_radius_m]),
            None if f is None else np.array([f]),
        )
        action = np.asarray(model.predict(obs, deterministic=True)[0], dtype=float).reshape(1, -1)
    grasp, poses, decoded = primitive_trajectory(
        action, table_rope_observed_m[None], np.array([ring.centre_m]), np.array([ring.angle_rad]), frame_dt_s, config
    )
    return action[0], int(grasp[0]), decoded["start_pose"][0], decoded["end_pose"][0]


# ---- 3-4. plan and execute on the bridge ----------------------------------------------------------
def bridge_primitive(grasp_point_m, start_pose, end_pose, lift_height_m: float, rope_diameter_m: float | None = None):
    """The bridge's ``plan`` primitive for the simulated primitive's clamp poses: the one conversion
    (``workbench.bridge_messages.primitive_message``) the workbench's Plan uses too.

    The simulated clamp holds the particle itself; the hand cannot: its pads close above the
    table, above a rope lying on it, so the rope is held below the TCP in the hand frame. The
    message says where the rope goes and the bridge, which raises the grasp TCP until the pads
    clear the table, raises the start and end TCP poses by as much, turned with the hand: 8 mm is
    most of a 1 cm hole's radius (uncompensated, a medium nylon at 90 degrees that the simulated
    primitive inserts ended 8 mm low and missed)."""
    from workbench.bridge_messages import primitive_message

    return primitive_message(grasp_point_m, start_pose, end_pose, lift_height_m, rope_diameter_m)


@dataclasses.dataclass
class Recording:
    """The state stream during one motion."""

    t_s: list = dataclasses.field(default_factory=list)
    tcp_sim: list = dataclasses.field(default_factory=list)
    step: list = dataclasses.field(default_factory=list)
    motion_id: list = dataclasses.field(default_factory=list)

    def add(self, state) -> None:
        # when the arm was there (PROTOCOL.md), not when the bridge published it; `t` from a bridge
        # that predates `t_state`
        self.t_s.append(float(state.raw.get("t_state", state.raw["t"])))
        self.tcp_sim.append(tuple(state.tcp_sim))
        self.step.append(str(state.motion.get("step") or ""))
        self.motion_id.append(int(state.motion.get("id", -1)))


def home_arm(endpoint: str, timeout_s: float = 30.0) -> None:
    """Bring the cell's arm to its ready pose before a trial (the last one left it at its ring);
    a stop or fault latched on the bridge is recovered first. Refused -> ``execution``."""
    from workbench.bridge.client import BridgeClient, BridgeError

    with BridgeClient(endpoint) as client:
        try:
            if client.status().mode in ("estopped", "fault"):
                client.recover()
            final = client.wait_motion(client.home(), timeout_s=timeout_s)
        except (BridgeError, TimeoutError) as exc:
            raise TrialRefused("execution", f"could not bring the arm home: {exc}") from exc
    if final.motion["state"] != "succeeded":
        raise TrialRefused("execution", f"homing {final.motion['state']}: {final.motion.get('error')}")


def plan_and_execute(
    endpoint: str,
    state_endpoint: str,
    grasp_point_m,
    start_pose,
    end_pose,
    lift_height_m: float,
    ring,
    timeout_s: float = 60.0,
    rope_diameter_m: float | None = None,
) -> tuple[Recording, float]:
    """Plan (refusal -> ``plan``), execute while recording the state stream, wait for the end
    (anything but success -> ``execution``). Returns the recording of this motion and its duration.
    ``ring``: the obstacle, a ``RingMessage`` (``workbench.bridge_messages.ring_message``) or its JSON.
    ``rope_diameter_m``: the rope's, by which a real arm checks its grasp (the franka backend
    refuses a primitive without it)."""
    from workbench.bridge.client import BridgeClient, BridgeError, StateSubscriber

    with BridgeClient(endpoint) as client, StateSubscriber(state_endpoint) as sub:
        try:
            primitive = bridge_primitive(grasp_point_m, start_pose, end_pose, lift_height_m, rope_diameter_m)
            preview = client.plan(primitive, ring=ring)
        except BridgeError as exc:
            raise TrialRefused("plan", f"{exc.code}: {exc}") from exc
        recording, stop = Recording(), threading.Event()

        def record():
            while not stop.is_set():
                state = sub.recv(timeout_s=0.2)
                if state is not None:
                    recording.add(state)

        recorder = threading.Thread(target=record, name="trial-recorder", daemon=True)
        recorder.start()
        try:
            time.sleep(0.05)  # the subscription is live before the motion starts
            try:
                motion_id = client.execute(preview.plan_id)
                final = client.wait_motion(motion_id, timeout_s=timeout_s)
            except (BridgeError, TimeoutError) as exc:
                with_code = getattr(exc, "code", type(exc).__name__)
                raise TrialRefused("execution", f"{with_code}: {exc}") from exc
            time.sleep(0.05)  # the last state messages of the motion
        finally:
            stop.set()
            recorder.join()
        if final.motion["state"] != "succeeded":
            raise TrialRefused(
                "execution", f"motion {final.motion['state']}: {final.motion.get('error') or final.last_error}"
            )
    keep = [k for k, m in enumerate(recording.motion_id) if m == motion_id]
    rec = Recording(*([getattr(recording, f)[k] for k in keep] for f in ("t_s", "tcp_sim", "step", "motion_id")))
    return rec, preview.duration_s


# ---- 5. the rope follows what the arm did ---------------------------------------------------------
def clamp_trajectory(
    recording: Recording, grasped_particle_m: np.ndarray, frame_dt_s: float, hold_s: float = HOLD_S
) -> tuple[np.ndarray, float]:
    """Task clamp poses (F + 1, 4) at the simulator's frame rate from the executed TCP stream, from
    the first sample of the lift (the hand has closed on the rope) to the end of the motion, then
    ``hold_s`` at the last pose; and the stream's rate [Hz] over that span.

    The rope is held where the hand closed on it: its offset from the TCP then (the pads close above
    the table, the rope lies on it) is fixed in the hand frame and turns with the hand's pitch."""
    from sim.primitive import GRASP_PITCH_RAD
    from workbench.bridge.frames import rot_y

    steps = np.asarray(recording.step)
    held = np.flatnonzero(np.isin(steps, ROPE_STEPS))
    if held.size < 2:
        raise TrialRefused(
            "rope", "the state stream has no samples of the hand holding the rope (lift/transfer/insert)"
        )
    first = held[0]
    t = np.asarray(recording.t_s)[first:] - recording.t_s[first]
    tcp = np.asarray(recording.tcp_sim, dtype=float)[first:]
    # a sample published twice is one sample; one older than an earlier one (a clock's step) is dropped
    fresh = np.concatenate([[True], t[1:] > np.maximum.accumulate(t)[:-1]])
    t, tcp = t[fresh], tcp[fresh]
    if t[-1] <= 0:
        raise TrialRefused("rope", "the recorded motion has no duration")
    rate = (len(t) - 1) / t[-1]
    if rate < MIN_STATE_RATE_HZ:
        raise TrialRefused(
            "rope", f"state stream at {rate:.0f} Hz, below the {MIN_STATE_RATE_HZ:.0f} Hz the rope needs"
        )
    frames = np.arange(0.0, t[-1], frame_dt_s)
    sampled = np.stack([np.interp(frames, t, tcp[:, k]) for k in range(4)], axis=1)
    offset_hand = rot_y(tcp[0, 3]).T @ (np.asarray(grasped_particle_m, dtype=float) - tcp[0, :3])
    positions = sampled[:, :3] + np.einsum("fij,j->fi", np.stack([rot_y(p) for p in sampled[:, 3]]), offset_hand)
    poses = np.concatenate([positions, (sampled[:, 3] + GRASP_PITCH_RAD)[:, None]], axis=1)
    hold = np.repeat(poses[-1:], int(round(hold_s / frame_dt_s)), axis=0)
    return np.concatenate([poses, hold]), float(rate)


def rope_outcome(env: DLOInsertionEnv, scene: TrialScene, grasp_index: int, clamp_poses: np.ndarray) -> dict:
    """The true rope of ``scene`` (on the table, as the task starts) driven by ``clamp_poses``, judged."""
    env.set_scenes(scene.env_scene())
    start = env._start
    env.sim.set_grasp(int(grasp_index), True)
    env.sim.set_positions(start)
    result = env.sim.simulate(np.asarray(clamp_poses)[None], on_divergence="report")
    if result.diverged[0]:
        raise TrialRefused("rope", "the simulated rope diverged")
    return ring_metrics(result.positions_m[0], scene.ring, result.max_stretch_ratio[0])


def ground_truth_outcome(
    model, scenes: list[TrialScene], flexibility_fn, layout: str = "arm", primitive: PrimitiveConfig | None = None
) -> list[dict]:
    """The same scenes seen perfectly (true table rope, ring and f label) through the simulated
    primitive, batched: the policy's Table II figure for exactly these DLOs and angles. With
    ``primitive = sim.primitive.executed_on_arm(...)``: the same actions moved as the arm moves
    them (rest to rest), which separates what the arm's motion costs from what perception costs."""
    from models.insertion_policy import observes_flexibility
    from sim.primitive import layout_config

    observes_f = observes_flexibility(model)
    env = DLOInsertionEnv(
        len(scenes),
        TaskConfig(flexibility="given" if observes_f else "none"),
        primitive=layout_config(layout) if primitive is None else primitive,
        flexibility_fn=flexibility_fn,
    )
    merged = {
        k: (
            sum((s.env_scene()[k] for s in scenes), [])
            if k == "materials"
            else np.concatenate([s.env_scene()[k] for s in scenes])
        )
        for k in scenes[0].env_scene()
    }
    if observes_f:
        merged["flexibility"] = np.asarray(flexibility_fn(merged["materials"]), dtype=float)
    obs = env.set_scenes(merged)
    _, infos = env.step_batch(model.predict(obs, deterministic=True)[0])
    return infos


def operator_judge(scene: TrialScene, ask=input) -> tuple[bool, float | None]:
    """A real arm's outcome, from the person beside it: inserted (the rope's head out of the ring's
    floor) or not, and how far past the floor it came [cm] if they measured it (blank: unknown)."""
    while True:
        answer = ask(f"{scene.dlo} at {scene.angle_deg:.0f} deg: did the rope come out of the ring's floor? [y/n] ")
        if answer.strip().lower() in ("y", "yes", "n", "no"):
            break
    inserted = answer.strip().lower().startswith("y")
    distance = ask("distance of the head past the floor face [cm] (blank: not measured) ").strip()
    try:
        d = abs(float(distance)) if distance else None
    except ValueError:
        d = None
    return inserted, (None if d is None else (d if inserted else -d))


def run_trial(
    scene: TrialScene,
    model,
    bridge: tuple[str, str],
    env: DLOInsertionEnv,
    held_rope_m: np.ndarray,
    config: PrimitiveConfig = PrimitiveConfig(),
    judge=None,
    searcher=None,
) -> TrialResult:
    """All stages of one trial on the bridge at ``bridge`` = (command endpoint, state endpoint).

    ``judge(scene) -> (inserted, distance_cm or None)`` decides the outcome instead of the simulated
    rope (a real arm: ``operator_judge``); the simulated rope's verdict is then kept as the twin's.
    ``searcher``: choose the primitive by the twin search (``decide``)."""
    from workbench.bridge_messages import ring_message, rope_diameter_m

    times, t0 = {}, time.perf_counter()
    result = TrialResult(scene, False, None)
    try:
        perceived, result.frame = perceive_scene(scene, held_rope_m, keep_frame=lambda f: setattr(result, "frame", f))
        ring = perceived["ring"]
        result.perceived = {
            "flexibility_per_m": perceived["flexibility_per_m"],
            "ring_centre_m": list(ring.centre_m),
            "ring_angle_deg": math.degrees(ring.angle_rad),
            "true_ring_centre_m": list(scene.ring.centre_m),
            "true_ring_angle_deg": scene.angle_deg,
        }
        times["perception"] = time.perf_counter() - t0
        env.set_scenes(scene.env_scene())
        table = observed_table_rope(env._start[0], scene.seed)
        try:
            action, grasp, start, end = decide(
                model, perceived, table, config, env.timing.frame_dt_s, searcher, scene.seed
            )
        except ValueError as exc:
            raise TrialRefused("policy", str(exc)) from exc
        result.action = [round(float(a), 4) for a in action]
        times["policy"] = time.perf_counter() - t0 - sum(times.values())
        home_arm(bridge[0])
        recording, result.executed_s = plan_and_execute(
            *bridge,
            table[grasp],
            start,
            end,
            config.lift_height_m,
            ring_message(ring),
            rope_diameter_m=rope_diameter_m(scene.material),
        )
        times["execution"] = time.perf_counter() - t0 - sum(times.values())
        clamp, result.state_rate_hz = clamp_trajectory(recording, env._start[0][grasp], env.timing.frame_dt_s)
        metrics = rope_outcome(env, scene, grasp, clamp)
        times["rope"] = time.perf_counter() - t0 - sum(times.values())
        result.success, result.avg_distance_cm = bool(metrics["success"]), float(metrics["avg_distance_cm"])
        if judge is not None:
            result.perceived["twin_success"] = result.success
            result.success, result.avg_distance_cm = judge(scene)
    except TrialRefused as exc:
        result.failed_stage, result.reason = exc.stage, exc.reason
    if not result.success and result.failed_stage is None:
        result.failed_stage, result.reason = "insertion", "the rope did not come out of the ring's floor"
    result.timings_s = times
    return result
