"""The workbench's side of the Franka bridge: the bridge process, its clients and what the page shows.

``RobotLink`` owns one bridge child process (``workbench.bridge.local.spawn_bridge``, loopback, free
ports), a command client, a state subscriber thread and the motion thread. It holds no GUI: the
Robot panel and the arm in the scene read its fields, and tests drive it directly.

Safety lives in the bridge; this class adds only the page's own rules (issue 17):
- a motion needs a plan and an explicit arm step by the browser that runs it: arming belongs to one
  browser session (``client_id``), is cleared when a motion starts, a new plan arrives, another
  browser acts or ``ARM_EXPIRY_S`` passes; the last browser to plan or arm has control, and the
  page says which;
- a plan is bound to the scene it was made for (``scene_key``): Run refuses a plan whose ring,
  rope or suggestion changed since Plan;
- the e-stop is always sent, whatever the page believes about the bridge.
With the sim backend the idle arm is placed (the bridge's ``set_joints``) where the page draws it
holding the rope (``place_arm``), so that the arm the bridge plans from is the arm on the page.
While a motion runs, the motion thread polls ``status`` through ``BridgeClient.wait_motion``, which
is the client's heartbeat. The motion's state says only whether the arm finished its motion; the
insertion's verdict (``verdict``) is the viewer's, from the simulated rope.

What is planned is built by ``workbench.bridge_messages`` (the simulator's primitive, ring and clamp
poses as the bridge's messages, and the bridge's TCP poses back); ``suggestion_primitive``,
``ring_obstacle``, ``bridge_pose`` and ``task_pose`` here are that module's conversions in the JSON
shapes the viewer and the policy checks (``workbench.policy_reach``) use.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable

import numpy as np

from sim.primitive import PrimitiveConfig, layout_config
from workbench.bridge.client import BridgeClient, BridgeError, BridgeState, PlanPreview, StateSubscriber
from workbench.bridge.frames import default_T_base_sim
from workbench.bridge.local import BridgeProcess, spawn_bridge
from workbench.bridge.protocol import GripperPose, PrimitiveMessage, RingMessage
from workbench.bridge_messages import clamp_pose, gripper_pose, ring_message, suggestion_message

STATE_STALE_S = 1.0
"""No state message for this long means the bridge is shown as disconnected."""
LIFT_HEIGHT_M = 0.1
END_DROP_M = 0.10
"""The demo primitive, planned while the Policy panel has no suggestion: end = start lowered by
10 cm, the hand turned a quarter turn from its grasp from above (``END_HAND_ROTATION_RAD``)."""
END_HAND_ROTATION_RAD = -math.pi / 2
"""Negative: the head goes down and the wrist away from the ring (towards -x)."""
POLICY_SOURCE = "policy suggestion"
DEMO_SOURCE = "demo primitive"
SIM_HEARTBEAT_TIMEOUT_S = 0.5
PAPER_LAYOUT_REFUSAL = "the paper layout's picker is not an arm; start with --layout arm"
"""What Plan, Run and Trial say in the paper layout (SoftGym's picker: no reach, no hand links)."""
ARM_EXPIRY_S = 30.0
"""An Arm tick older than this no longer lets Run move the arm [s]."""


@dataclasses.dataclass(frozen=True)
class BridgeOptions:
    """How the workbench starts its bridge (``--robot``, ``--robot-ip``)."""

    robot: str = "sim"
    """``sim`` (simulated Panda, the default) or ``franka`` (a real arm through franky)."""
    robot_ip: str | None = None
    speed_scale: float | None = None
    """Fraction of Franka's joint limits the plans use; None: the bridge's default."""
    heartbeat_timeout_s: float | None = None
    """None: 0.5 s for the sim backend, the bridge's own default (0.1 s) for a real arm. The simulated
    arm moves no hardware, and on a loaded 2-core machine (the headless-browser tests render in
    software) the workbench was seen silent for 90 ms: 0.1 s stopped simulated motions at random."""
    extra_args: tuple[str, ...] = ()

    def bridge_args(self) -> list[str]:
        args = ["--backend", self.robot, "--bind", "127.0.0.1", "--port", "0", "--state-port", "0"]
        if self.robot_ip:
            args += ["--robot-ip", self.robot_ip]
        heartbeat = self.heartbeat_timeout_s
        if heartbeat is None and self.robot == "sim":
            heartbeat = SIM_HEARTBEAT_TIMEOUT_S
        if heartbeat is not None:
            args += ["--heartbeat-timeout", repr(float(heartbeat))]
        return args + list(self.extra_args)


def layout_refusal(layout: str) -> str | None:
    """Why the arm may not run primitives of ``layout`` (None for the arm layout)."""
    return None if layout == "arm" else PAPER_LAYOUT_REFUSAL


def demo_primitive(held_position_m, gripper_pose_now, rope_diameter_m: float | None = None) -> PrimitiveMessage:
    """The primitive the Robot panel plans while there is no policy suggestion (module constants):
    pick the held particle where it is, start at the gripper's pose (a clamp pose), end lower with
    the hand turned."""
    start = gripper_pose(gripper_pose_now)
    x, y, z = start.position_m
    return PrimitiveMessage(
        grasp_m=tuple(float(v) for v in held_position_m),
        lift_height_m=LIFT_HEIGHT_M,
        start=start,
        end=GripperPose((x, y, z - END_DROP_M), END_HAND_ROTATION_RAD),
        rope_diameter_m=rope_diameter_m,
    )


def bridge_pose(task_pose) -> list[float]:
    """A clamp pose of the insertion task as the bridge's gripper pose [x, y, z, hand rotation]
    (``workbench.bridge_messages.gripper_pose``)."""
    return list(gripper_pose(task_pose).as_tuple())


def task_pose(bridge_tcp_pose) -> np.ndarray:
    """Inverse of ``bridge_pose``: the bridge's TCP pose (the state's ``tcp_sim``) as a clamp pose."""
    return clamp_pose(bridge_tcp_pose)


def suggestion_primitive(
    suggestion, config: PrimitiveConfig = layout_config("arm"), rope_diameter_m: float | None = None
) -> dict:
    """The ``plan`` message's primitive (JSON) for a policy suggestion decoded with ``config`` (the
    arm layout's unless said; ``workbench.bridge_messages.suggestion_message``)."""
    return suggestion_message(suggestion, config, rope_diameter_m).to_message()


def ring_obstacle(ring) -> dict:
    """The ``plan`` message's ring (JSON) for a ``sim.ring.Ring``."""
    return ring_message(ring).to_message()


def scene_changes(planned: dict | None, now: dict | None) -> str:
    """What differs between two ``scene_key`` dicts, in words ("" when nothing, or when a caller
    gave none)."""
    if planned is None or now is None:
        return ""
    return ", ".join(f"{k} changed" for k in planned if not _same(planned[k], now.get(k)))


def _same(a, b) -> bool:
    if a is b:
        return True
    try:
        return bool(a == b)
    except (ValueError, TypeError):  # objects holding arrays: only the same object is the same
        return False


class RobotLink:
    """One bridge process and the page's view of it; ``start()`` spawns it, ``close()`` stops it."""

    def __init__(
        self,
        options: BridgeOptions = BridgeOptions(),
        T_base_sim: np.ndarray | None = None,
        spawn: Callable[[list[str]], BridgeProcess] = spawn_bridge,
    ):
        self.options = options
        self.T_base_sim = default_T_base_sim() if T_base_sim is None else np.asarray(T_base_sim, float)
        self._spawn = spawn
        self._lock = threading.RLock()
        self._listeners: list[Callable[[str], None]] = []
        self._motion_listeners: list[Callable[[], None]] = []
        self._generation = 0
        self._start_threads: list[threading.Thread] = []
        self.process: BridgeProcess | None = None
        self._cmd: BridgeClient | None = None
        self.hello: dict | None = None
        self.state: BridgeState | None = None
        self.state_time = 0.0
        """``time.monotonic()`` of the last state received."""
        self.unreadable_states = 0
        """State messages the page could not read (not JSON, or not a state message), skipped."""
        self.starting = False
        self.start_error: str | None = None
        """Why the last start failed (the bridge's own output), None if it did not."""
        self.plan: PlanPreview | None = None
        self.plan_primitive: dict | None = None
        """The primitive of ``plan`` as sent (its JSON object, simulator frame, PROTOCOL.md)."""
        self.plan_source = ""
        """``POLICY_SOURCE`` or ``DEMO_SOURCE``: which primitive ``plan`` is."""
        self.plan_version = 0
        self.plan_scene: dict | None = None
        """The scene (``scene_key``) the plan was made for; Run refuses another."""
        self.armed = False
        """Whether an Arm tick stands (set by ``set_armed``, cleared by the link's rules)."""
        self.armed_by: int | None = None
        """The browser session (viser client id; None for a caller without one) that ticked it."""
        self._armed_at = 0.0
        self.control_by: int | None = None
        """The browser that planned or armed last: the one in control, shown on the page."""
        self.disarms = 0
        """Counts every time the link cleared ``armed`` itself (a run, a new plan, STOP, a restart,
        another browser acting, the expiry)."""
        self._motion_start_listeners: list[Callable[[], None]] = []
        self.verdict = ""
        """The last run's insertion verdict, set by the viewer from the simulated rope."""
        self.motion_active = False
        """True from ``run()`` until the motion thread saw the motion end."""
        self._held_below_tcp_m = 0.0
        """How far below the TCP the running plan's hand holds the rope (``follow_pose``) [m]."""
        self.result = "no motion yet"
        self._last_run_failed = False
        self.notice = ""
        self.notice_count = 0
        self.closed = False
        self._placement: tuple | None = None
        """The latest (q, gripper width) to place the idle simulated arm at, not yet sent."""
        self._placer: threading.Thread | None = None
        self._placement_refusal = ""
        self.placements = 0
        """``set_joints`` the bridge accepted (tests read it)."""
        self.trial_active = False
        """Whether the motion running (or the last one) is a trial's rather than a Run's."""
        self.stops = 0
        """STOPs pressed on this page (a trial checks it between its stages)."""

    # ---- notices -----------------------------------------------------------------------------
    def on_notice(self, listener: Callable[[str], None]) -> None:
        self._listeners.append(listener)

    def _notify(self, text: str) -> None:
        self.notice = text
        self.notice_count += 1
        for listener in self._listeners:
            listener(text)

    # ---- process -----------------------------------------------------------------------------
    def start(self) -> bool:
        """Spawn the bridge and connect; False (with a notice and ``start_error``) if it did not come up.

        The spawn runs on its own thread, joined here: a Ctrl-C that interrupts the wait cannot lose
        the child process, because ``close()`` waits for that thread and it stops what it started.
        """
        result: list[bool] = []
        thread = threading.Thread(target=lambda: result.append(self._start()), name="bridge-start", daemon=True)
        with self._lock:
            self._start_threads = [t for t in self._start_threads if t.is_alive()] + [thread]
        thread.start()
        thread.join()
        return bool(result and result[0])

    def _start(self) -> bool:
        with self._lock:
            self._generation += 1
            generation = self._generation
            self.starting = True
        try:
            process = self._spawn(self.options.bridge_args())
        except (RuntimeError, OSError) as err:
            with self._lock:
                self.starting = False
                self.start_error = str(err).strip() or repr(err)
            self._notify(f"the robot bridge did not start: {self.start_error.splitlines()[-1]}")
            return False
        try:
            cmd = BridgeClient(process.endpoint)
            hello = cmd.hello()
        except BridgeError as err:
            process.stop()
            with self._lock:
                self.starting = False
                self.start_error = f"the bridge did not answer hello: {err}"
            self._notify(self.start_error)
            return False
        with self._lock:
            if self.closed or generation != self._generation:  # closed or restarted meanwhile
                cmd.close()
                process.stop()
                return False
            self.process, self._cmd, self.hello = process, cmd, hello
            self.start_error = None
            self.state = None
            self.state_time = 0.0
            self.plan, self.plan_primitive, self.plan_source = None, None, ""  # plan ids belong to that process
            self.plan_version += 1
            self._disarm()
            self.starting = False
        threading.Thread(
            target=self._subscribe, args=(generation, process.state_endpoint), name="bridge-state", daemon=True
        ).start()
        return True

    def start_async(self) -> None:
        """``restart()`` without waiting for it (a spawn takes a second or two): for GUI callbacks."""
        if self.closed:
            return
        with self._lock:
            self.starting = True
        thread = threading.Thread(
            target=lambda: (self._stop_process(), self._start()), name="bridge-restart", daemon=True
        )
        with self._lock:
            self._start_threads = [t for t in self._start_threads if t.is_alive()] + [thread]
        thread.start()

    def restart(self) -> bool:
        self._stop_process()
        return self.start()

    def _stop_process(self) -> None:
        with self._lock:
            self._generation += 1
            process, cmd = self.process, self._cmd
            self.process, self._cmd = None, None
        if cmd is not None:
            cmd.close()
        if process is not None:
            process.stop()

    def close(self, timeout_s: float = 20.0) -> None:
        """Stop the bridge process (it brakes any motion itself when it is terminated), also one
        that is still starting."""
        self.closed = True
        self._stop_process()
        for thread in list(self._start_threads):
            thread.join(timeout_s)

    def _subscribe(self, generation: int, endpoint: str) -> None:
        """Take the bridge's state messages until the link restarts or closes. One the page cannot
        read is skipped, counted and said (the first time, with what was wrong): a malformed message
        must not end the page's view of the arm. Anything else ends this thread with its traceback,
        and the page then shows the bridge as disconnected (no state)."""
        with StateSubscriber(endpoint) as sub:
            while generation == self._generation:
                try:
                    state = sub.recv(timeout_s=0.2)
                except (ValueError, KeyError, TypeError) as err:  # not JSON, or not a state message
                    self.unreadable_states += 1
                    if self.unreadable_states == 1:
                        self._notify(
                            f"the bridge sent a state message the page cannot read "
                            f"({type(err).__name__}: {err}); such messages are skipped"
                        )
                    continue
                if state is not None and generation == self._generation:
                    self._take_state(state)

    def _take_state(self, state: BridgeState) -> None:
        with self._lock:
            if self.state is None or state.seq >= self.state.seq:
                self.state = state
                self.state_time = time.monotonic()

    # ---- what the page shows -----------------------------------------------------------------
    @property
    def alive(self) -> bool:
        p = self.process
        return p is not None and p.process.poll() is None

    @property
    def connected(self) -> bool:
        return self.alive and self.state is not None and time.monotonic() - self.state_time < STATE_STALE_S

    @property
    def backend(self) -> str | None:
        return self.hello["backend"] if self.hello else None

    @property
    def follow_pose(self) -> np.ndarray | None:
        """The clamp pose the simulated gripper should follow now: with the sim backend, while a motion
        runs, the rope the arm's hand holds: a Run's plan holds it ``held_below_tcp_m`` below the TCP,
        so the page's rope goes where the arm's would; during a trial the TCP itself, since the
        trial judges its own rope (``workbench.trial.run.clamp_trajectory``)."""
        s = self.state
        if self.backend != "sim" or s is None or not self.connected:
            return None
        if self.motion_active or s.mode == "moving":
            return clamp_pose(s.tcp_sim, self._held_below_tcp_m)
        return None

    def status_line(self) -> str:
        if self.starting:
            return "starting the bridge..."
        if self.process is None and self.start_error is None:
            return "**disconnected**: no bridge (started with --no-bridge); press Restart bridge"
        if not self.connected:
            why = (
                self.start_error.splitlines()[-1]
                if self.start_error
                else ("the bridge process exited" if not self.alive else "no state from the bridge")
            )
            return f"**disconnected**: {why}; press Restart bridge"
        h, s = self.hello, self.state
        err = s.last_error
        err_text = "none" if err is None else f"{err['code']}: {err['message']}"
        control = "" if self.control_by is None else f" · control: browser #{self.control_by}"
        return (
            f"**connected** · backend {h['backend']} · robot {h['robot_model']} · mode {s.mode} · "
            f"last error: {err_text}{control}"
        )

    def motion_line(self) -> tuple[str, float]:
        s = self.state
        if s is None or s.motion["id"] == 0:
            return "no motion", 0.0
        m = s.motion
        return (
            f"motion {m['id']} {m['state']}: step {m['step_index'] + 1}/{m['n_steps']} {m['step']}, "
            f"{100 * m['progress']:.0f} %"
        ), float(m["progress"])

    def joints_line(self) -> str:
        s = self.state
        if s is None:
            return "q: -"
        q = " ".join(f"{math.degrees(v):.1f}" for v in s.q)
        return f"q [deg]: {q} · gripper {1000 * s.gripper_width_m:.0f} mm"

    # ---- commands ----------------------------------------------------------------------------
    def _client(self) -> BridgeClient | None:
        with self._lock:
            return self._cmd

    def place_arm(self, q, gripper_width_m: float) -> None:
        """Place the idle simulated arm at ``q`` (the bridge's ``set_joints``) without waiting: the
        latest request wins, one at a time, on a thread of its own (never the render loop's). Only
        with the sim backend and no motion; a refusal is a notice once per reason."""
        if self.backend != "sim" or self.motion_active:
            return
        with self._lock:
            self._placement = (np.asarray(q, dtype=float).copy(), float(gripper_width_m))
            if self._placer is not None and self._placer.is_alive():
                return
            self._placer = threading.Thread(target=self._send_placements, name="bridge-place", daemon=True)
            self._placer.start()

    def _send_placements(self) -> None:
        while True:
            with self._lock:
                placement, self._placement = self._placement, None
                cmd = self._cmd
            if placement is None or cmd is None or self.motion_active:
                return
            q, width = placement
            try:
                reply = cmd.request("set_joints", q=[float(v) for v in q], gripper_width_m=min(max(width, 0.0), 0.08))
            except BridgeError as err:
                if str(err) != self._placement_refusal:
                    self._placement_refusal = str(err)
                    self._notify(f"the simulated arm could not be placed where it holds the rope: {err}")
                continue
            self._placement_refusal = ""
            self.placements += 1
            with self._lock:
                if self.state is not None and self.state.mode == "idle":
                    self.state = dataclasses.replace(self.state, q=np.asarray(reply["q"], dtype=float))

    def settle_placement(self, timeout_s: float = 5.0) -> None:
        """Wait until the last requested placement reached the bridge (a plan starts from it)."""
        placer = self._placer
        if placer is not None and placer is not threading.current_thread():
            placer.join(timeout_s)

    def make_plan(
        self,
        primitive: PrimitiveMessage,
        ring: RingMessage | None = None,
        source: str = DEMO_SOURCE,
        scene_key: dict | None = None,
        client_id: int | None = None,
    ) -> PlanPreview | None:
        """Ask the bridge to plan ``primitive`` around ``ring`` (``source`` says where it came from,
        for the page) for the scene ``scene_key`` describes; None, with a notice, if refused."""
        self._acting(client_id)
        cmd = self._client()
        if cmd is None or not self.alive:
            self._notify("cannot plan: the robot bridge is disconnected; press Restart bridge")
            return None
        self.settle_placement()  # the plan starts where the arm is drawn
        try:
            sent = dataclasses.replace(primitive, T_base_sim=tuple(map(tuple, self.T_base_sim)))
            plan = cmd.plan(sent, ring=ring, speed_scale=self.options.speed_scale)
        except BridgeError as err:
            self._notify(f"plan refused by the bridge: {err}")
            return None
        with self._lock:
            self.plan = plan
            self.plan_primitive, self.plan_source = primitive.to_message(), source
            self.plan_scene = scene_key
            self.plan_version += 1
            self._disarm()  # arming confirms one plan: a new one needs a new confirmation
        return plan

    def set_armed(self, armed: bool, client_id: int | None = None) -> None:
        """The Arm tick of browser ``client_id`` (None: a caller without a browser)."""
        with self._lock:
            if not armed:
                if self.armed_by == client_id or client_id is None:
                    self._disarm(count=False)
                return
            self._acting(client_id)
            self.armed, self.armed_by = True, client_id
            self.control_by = client_id
            self._armed_at = time.monotonic()

    def _acting(self, client_id: int | None) -> None:
        """Another browser than the armed one acts: the standing tick is no longer meant."""
        with self._lock:
            if self.armed and client_id != self.armed_by:
                self._notify(
                    f"Arm cleared: browser #{client_id} acted while browser #{self.armed_by} "
                    "was armed; arming is per browser"
                )
                self._disarm()
            if client_id is not None:
                self.control_by = client_id

    def _disarm(self, count: bool = True) -> None:
        if self.armed:
            self.armed, self.armed_by = False, None
            if count:
                self.disarms += 1

    def on_motion_start(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` just before a motion is sent to the bridge (under the link's lock)."""
        self._motion_start_listeners.append(listener)

    def _may_move(self, action: str, client_id: int | None) -> bool:
        """The page's rules for anything that moves the arm (under the lock): this browser's Arm
        tick, fresh, no motion running, the bridge connected; a notice says which failed."""
        if not self.armed:
            self._notify(f"{action} refused: tick Arm first to confirm that the arm may move")
            return False
        if self.armed_by != client_id:
            self._notify(
                f"{action} refused: Arm was ticked in browser #{self.armed_by}, not this one "
                f"(#{client_id}); arming is per browser: tick Arm here"
            )
            self._disarm()
            return False
        if time.monotonic() - self._armed_at > ARM_EXPIRY_S:
            self._notify(f"{action} refused: the Arm tick is older than {ARM_EXPIRY_S:.0f} s; tick it again")
            self._disarm()
            return False
        if self.motion_active:
            self._notify(f"{action} refused: a motion is already running")
            return False
        if self._client() is None or not self.connected:
            self._notify(f"{action} refused: the robot bridge is disconnected")
            return False
        return True

    def _begin_motion(self) -> None:
        """One confirmation, one motion: clear the tick, mark the motion, tell the listeners."""
        self._disarm()
        self.motion_active = True
        self.verdict = ""
        for listener in self._motion_start_listeners:
            listener()

    def run(self, client_id: int | None = None, scene_key: dict | None = None) -> bool:
        """Execute the current plan if browser ``client_id`` armed it and the scene is still the
        plan's (``scene_key``); returns whether a motion was started (a notice says why not)."""
        with self._lock:
            if not self._may_move("Run", client_id):
                return False
            if self.plan is None:
                self._notify("Run refused: press Plan first")
                return False
            changed = scene_changes(self.plan_scene, scene_key)
            if changed:
                self._notify(f"Run refused: the scene changed since Plan ({changed}); press Plan again")
                self._disarm()
                return False
            self.trial_active = False
            self._held_below_tcp_m = self.plan.held_below_tcp_m
            self._begin_motion()
            plan_id = self.plan.plan_id
            endpoint = self._cmd.endpoint
        self.result = f"running {plan_id}"
        threading.Thread(target=self._run_motion, args=(endpoint, plan_id), name="bridge-motion", daemon=True).start()
        return True

    def begin_trial(self, client_id: int | None = None) -> bool:
        """A trial (``workbench.app.trial``) is about to move the arm: the same rules as Run (this
        browser's Arm tick), a plan of its own; ``end_trial`` when it is over, however it ended."""
        with self._lock:
            if not self._may_move("Trial", client_id):
                return False
            self.trial_active = True
            self._held_below_tcp_m = 0.0
            self._begin_motion()
        self.result = "trial running"
        return True

    def end_trial(self, result: str) -> None:
        self.result = result
        self.motion_active = False
        for listener in self._motion_listeners:
            listener()

    def endpoints(self) -> tuple[str | None, str | None]:
        """The bridge's (command, state) endpoints, (None, None) without a bridge."""
        with self._lock:
            p = self.process
            return (p.endpoint, p.state_endpoint) if p is not None and self._cmd is not None else (None, None)

    def _run_motion(self, endpoint: str, plan_id: str) -> None:
        """Execute and wait on one client, whose status polls are the heartbeat from the first
        moment, with a second client's keepalive beside it: on a loaded 2-core machine (a headless
        browser rendering in software) one thread alone was seen silent for 90 ms."""
        try:
            with BridgeClient(endpoint) as client, BridgeClient(endpoint) as beat:
                motion_id = client.execute(plan_id)
                with beat.keepalive(period_s=0.02):
                    timeout = (self.plan.duration_s if self.plan else 60.0) + 30.0
                    final = client.wait_motion(motion_id, timeout_s=timeout)
            self._take_state(final)
            m = final.motion
            finished = "finished (the arm completed its motion)" if m["state"] == "succeeded" else m["state"]
            self.result = f"motion {motion_id} {finished}" + (f": {m['error']}" if m.get("error") else "")
            if final.last_error is not None and m["state"] != "succeeded":
                self.result += f" ({final.last_error['code']})"
            self._last_run_failed = m["state"] != "succeeded"
            if self._last_run_failed:
                self._notify(f"robot {self.result}")
        except (BridgeError, TimeoutError) as err:
            self.result = f"motion of {plan_id} failed: {err}"
            self._last_run_failed = True
            self._notify(f"Run failed: {err}")
        finally:
            self.motion_active = False
            for listener in self._motion_listeners:
                listener()

    def on_motion_end(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` (on the motion thread) after every motion ended, however it ended."""
        self._motion_listeners.append(listener)

    def estop(self) -> bool:
        """Send ``stop`` (always allowed by the bridge, from any browser); False, with a notice, if
        it could not be delivered."""
        with self._lock:
            self.stops += 1
            self._disarm()
            endpoint = self._cmd.endpoint if self._cmd is not None else None
        if endpoint is None:
            self._notify("STOP: no bridge connected, nothing to stop")
            return False
        try:
            with BridgeClient(endpoint, timeout_s=1.0) as client:  # never queued behind a slow plan
                reply = client.stop()
        except BridgeError as err:
            self._notify(f"STOP could not reach the bridge: {err}")
            return False
        self._notify(
            "STOP sent: the bridge is e-stopped"
            + (" (the arm was moving)" if reply["was_moving"] else "")
            + "; press Recover before the next motion"
        )
        return True

    def recover(self) -> bool:
        cmd = self._client()
        if cmd is None:
            self._notify("cannot recover: the robot bridge is disconnected")
            return False
        try:
            cmd.recover()
        except BridgeError as err:
            self._notify(f"recover refused: {err}")
            return False
        if self._last_run_failed:
            self._last_run_failed = False
            self.result += " · recovered since"  # the failure is history, not the bridge's state
        self._notify("recovered: the bridge is idle and accepts motions again")
        return True
