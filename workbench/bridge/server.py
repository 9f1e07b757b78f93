"""The bridge process's server: ZeroMQ REP for commands, PUB for state, and the safety rules.

Safety is enforced here whatever the client asks (issue 5): every request is validated
(protocol.py) and a refused one changes nothing; only one motion runs at a time (``busy``);
``stop`` halts at once and latches ``estopped`` until ``recover``; a backend fault latches
``fault`` until ``recover``; and while a motion runs, a client that sends nothing for
``heartbeat_timeout_s`` gets the arm stopped (``heartbeat_lost``). Off loopback, every request
must carry the token.

Nothing a client sends can make ``stop`` wait (issue 13): the command socket is a ROUTER, so
the request thread answers every quick command (``stop``, ``status``, ``heartbeat``, ...) at
once, while planning (``plan``, ``plan_joints``, ``home``) runs on a planner thread whose
replies come back to the request thread over an inproc socket. Every plan is bounded in
duration, samples and computing time, and the plans kept in count and samples (protocol.py).
A client whose request is being planned is waiting for its reply, not silent: its heartbeat
clock restarts when the reply is sent.

Threads: the caller's thread serves requests; one planner thread; one thread publishes state
at ``state_rate_hz``; one watchdog thread checks the heartbeat every 2 ms. The backend runs
motions on its own thread.
"""

from __future__ import annotations

import hmac
import logging
import queue
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin
import zmq

from .backends.base import Backend, BackendFault
from .frames import sim_pose_of_tcp
from .kinematics import Kinematics
from .planner import (
    GripperAction,
    Plan,
    Planner,
    check_preview_size,
    preview,
    ring_from_message,
)
from .protocol import (
    DEFAULT_HEARTBEAT_TIMEOUT_S,
    DEFAULT_PORT,
    DEFAULT_STATE_PORT,
    DEFAULT_STATE_RATE_HZ,
    MAX_PENDING_PLANS,
    MAX_STORED_PLANS,
    MAX_STORED_SAMPLES,
    PROTOCOL_VERSION,
    SOCKET_MAX_MESSAGE_BYTES,
    TOKEN_ENV,
    ErrorCode,
    ProtocolError,
    Request,
    encode,
    is_loopback,
    parse_request,
    reply_error,
    reply_ok,
)
from .security import serve_curve

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServerConfig:
    bind: str = "127.0.0.1"
    """Address to bind both sockets to; anything but loopback requires ``token``."""
    port: int = DEFAULT_PORT
    """Command (REP) port; 0 picks a free one."""
    state_port: int = DEFAULT_STATE_PORT
    """State (PUB) port; 0 picks a free one."""
    token: str | None = None
    heartbeat_timeout_s: float = DEFAULT_HEARTBEAT_TIMEOUT_S
    """A running motion is stopped when no request arrived for this long [s]."""
    state_rate_hz: float = DEFAULT_STATE_RATE_HZ
    preview_dt_s: float = 0.02
    """Default sample period of the trajectory in a ``plan`` reply [s]."""
    max_plans: int = MAX_STORED_PLANS
    """Plans kept for ``execute``; older ones are forgotten."""
    max_stored_samples: int = MAX_STORED_SAMPLES
    """Joint samples of all kept plans together; the oldest plans are forgotten first."""
    max_pending_plans: int = MAX_PENDING_PLANS
    """Planning requests that may wait for the planner thread; more are ``planner_busy``."""


class BridgeServer:
    def __init__(
        self,
        backend: Backend,
        kinematics: Kinematics,
        planner: Planner,
        config: ServerConfig = ServerConfig(),
    ):
        if not is_loopback(config.bind) and not config.token:
            raise ValueError(
                f"binding to {config.bind} (beyond loopback) needs a token: pass --token or set {TOKEN_ENV}"
            )
        self.backend = backend
        self.kin = kinematics
        self.planner = planner
        self.config = config
        self._plans: OrderedDict[str, Plan] = OrderedDict()
        self._lock = threading.RLock()
        """Guards the bridge's state (plans, e-stop, errors); never held while planning."""
        self._estopped = False
        self._stops = 0
        """Stops served so far: a recovery clears the e-stop only if none came during it."""
        self._last_error: dict[str, Any] | None = None
        self._last_request = time.monotonic()
        self._in_flight = 0
        """Requests queued for or being planned: their clients are waiting, not silent."""
        self._shutdown = threading.Event()
        self._seq = 0
        self._failure_reported = 0
        self._planning: queue.Queue = queue.Queue(maxsize=config.max_pending_plans)
        self._recovering: queue.Queue = queue.Queue(maxsize=1)
        self._recovery_running = False
        """A recovery is under way: nothing may start a motion until it ends."""
        self.ctx = zmq.Context()
        self.rep = self.ctx.socket(zmq.ROUTER)
        self.pub = self.ctx.socket(zmq.PUB)
        for sock in (self.rep, self.pub):
            sock.setsockopt(zmq.LINGER, 0)
        # A frame over this is dropped with its connection before it is read whole.
        self.rep.setsockopt(zmq.MAXMSGSIZE, SOCKET_MAX_MESSAGE_BYTES)
        self.rep.setsockopt(zmq.RCVHWM, 64)
        if config.token:
            self._auth = serve_curve(self.ctx, self.pub, config.token)
        else:
            self._auth = None
        host = f"[{config.bind}]" if ":" in config.bind else config.bind
        if ":" in config.bind:
            for sock in (self.rep, self.pub):
                sock.setsockopt(zmq.IPV6, 1)
        self.port = self._bind(self.rep, host, config.port)
        self.state_port = self._bind(self.pub, host, config.state_port)
        self.endpoint = f"tcp://{host}:{self.port}"
        self.state_endpoint = f"tcp://{host}:{self.state_port}"
        self._replies_endpoint = f"inproc://bridge-replies-{id(self)}"
        self._replies = self.ctx.socket(zmq.PULL)
        self._replies.bind(self._replies_endpoint)
        self._threads: list[threading.Thread] = []

    @staticmethod
    def _bind(sock: zmq.Socket, host: str, port: int) -> int:
        if port == 0:
            return sock.bind_to_random_port(f"tcp://{host}")
        sock.bind(f"tcp://{host}:{port}")
        return port

    # --- lifecycle ----------------------------------------------------------------------

    def serve_forever(self) -> None:
        """Serve until :meth:`shutdown`; closes the sockets and the backend at the end."""
        for target, name in (
            (self._publish_loop, "bridge-pub"),
            (self._watchdog, "bridge-dog"),
            (self._planner_loop, "bridge-planner"),
            (self._recovery_loop, "bridge-recovery"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        poller = zmq.Poller()
        poller.register(self.rep, zmq.POLLIN)
        poller.register(self._replies, zmq.POLLIN)
        try:
            while not self._shutdown.is_set():
                ready = dict(poller.poll(20))
                if self._replies in ready:
                    while self._replies.poll(0):
                        self._send(*self._replies.recv_multipart())
                        self._last_request = time.monotonic()  # sent: now its client may be silent
                if self.rep in ready:
                    while self.rep.poll(0):
                        self._receive(self.rep.recv_multipart())
        finally:
            self._shutdown.set()
            self.backend.close()
            for t in self._threads:
                t.join(timeout=1.0)
            for sock in (self.rep, self.pub, self._replies):
                sock.close()
            if self._auth is not None:
                self._auth.stop()
            self.ctx.term()

    def _receive(self, frames: list[bytes]) -> None:
        """One request from a REQ peer: [peer, b"", body]. Planning goes to the planner thread;
        everything else is answered here and now."""
        if len(frames) < 3 or frames[1] != b"":
            return  # not a REQ peer's envelope: nobody to answer
        peer, body = frames[0], frames[2:]
        if len(body) != 1:
            self._send(
                peer,
                encode(
                    reply_error(ProtocolError(ErrorCode.MALFORMED, f"a request is one frame; this one had {len(body)}"))
                ),
            )
            return
        request, refusal = self._admit(body[0])
        if refusal is None and request.cmd in MOVING_COMMANDS and self._estopped:
            # refused now, not when its turn comes: by then a recover may have cleared the e-stop
            refusal = reply_error(
                ProtocolError(ErrorCode.ESTOPPED, f"the bridge is e-stopped; send recover, then {request.cmd} again"),
                request.id,
            )
        if refusal is not None:
            self._send(peer, encode(refusal))
        elif request.cmd in PLANNING_COMMANDS:
            busy = ProtocolError(
                ErrorCode.PLANNER_BUSY,
                f"{self.config.max_pending_plans} planning requests are already waiting; retry when one is answered",
            )
            self._enqueue(self._planning, peer, request, busy)
        elif request.cmd == "recover":
            busy = ProtocolError(ErrorCode.BUSY, "a recovery is already running; wait for its reply")
            self._enqueue(self._recovering, peer, request, busy)
        else:
            self._send(peer, encode(self._answer(request)))

    def _enqueue(self, jobs: queue.Queue, peer: bytes, request: Request, full: ProtocolError) -> None:
        """Hand a slow request to its worker thread with the stops served so far (a motion it
        would start is refused if a STOP comes after it arrived); ``full`` answers a full queue."""
        with self._lock:
            self._in_flight += 1
            stops = self._stops
        try:
            jobs.put_nowait((peer, request, stops))
        except queue.Full:
            with self._lock:
                self._in_flight -= 1
            self._send(peer, encode(reply_error(full, request.id)))

    def _send(self, peer: bytes, reply: bytes) -> None:
        try:
            self.rep.send_multipart([peer, b"", reply], zmq.NOBLOCK)
        except zmq.ZMQError:
            pass  # the peer is gone (ROUTER drops unroutable replies)

    def _planner_loop(self) -> None:
        self._serve_queue(self._planning)

    def _recovery_loop(self) -> None:
        """Recover on a thread of its own: franky's recovery blocks for as long as the arm needs,
        and STOP, answered on the request thread, must not wait for it."""
        self._serve_queue(self._recovering)

    def _serve_queue(self, jobs: queue.Queue) -> None:
        """Answer ``_enqueue``'s requests in turn; the replies go back through the request thread."""
        push = self.ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.connect(self._replies_endpoint)
        try:
            while not self._shutdown.is_set():
                try:
                    peer, request, stops = jobs.get(timeout=0.05)
                except queue.Empty:
                    continue
                try:
                    reply = encode(self._answer(request, stops))
                finally:
                    with self._lock:
                        # Its client waited for this reply; its silence starts now (set before
                        # the count drops: the watchdog reads both without the lock).
                        self._last_request = time.monotonic()
                        self._in_flight -= 1
                push.send_multipart([peer, reply])
        finally:
            push.close()

    def start_background(self) -> threading.Thread:
        """Serve on a daemon thread (tests, benchmarks); stop with :meth:`shutdown`."""
        t = threading.Thread(target=self.serve_forever, name="bridge-rep", daemon=True)
        t.start()
        return t

    def shutdown(self) -> None:
        self._shutdown.set()

    # --- requests -----------------------------------------------------------------------

    def _admit(self, raw: bytes) -> tuple[Request | None, dict[str, Any] | None]:
        """Parse and authorize; a valid, authorized request is the client's heartbeat."""
        request_id = None
        try:
            request = parse_request(raw)
            request_id = request.id
            self._authorize(request.token)
        except ProtocolError as exc:
            return None, reply_error(exc, request_id)
        except Exception as exc:  # a bug must not kill the bridge; the client still hears
            log.exception("internal error parsing a request")
            return None, reply_error(ProtocolError(ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}"), request_id)
        self._last_request = time.monotonic()
        return request, None

    def _answer(self, request: Request, stops: int | None = None) -> dict[str, Any]:
        """Answer ``request``; ``stops``: the stops served when it arrived (a queued request's),
        which a command that moves the arm holds its start against."""
        try:
            handler = getattr(self, f"_cmd_{request.cmd}")
            fields = handler(request.args, stops) if request.cmd in MOVING_COMMANDS else handler(request.args)
            return reply_ok(request.id, **fields)
        except ProtocolError as exc:
            return reply_error(exc, request.id)
        except Exception as exc:  # a bug must not kill the bridge; the client still hears
            log.exception("internal error handling a request")
            return reply_error(ProtocolError(ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}"), request.id)

    def _authorize(self, token: str | None) -> None:
        expected = self.config.token
        if expected is None:
            return
        if token is None or not hmac.compare_digest(token.encode(), expected.encode()):
            raise ProtocolError(ErrorCode.UNAUTHORIZED, "this bridge requires its token in every request")

    def _require_can_move(self, stops: int | None = None) -> None:
        """Refuse a motion's start (under the lock): e-stopped, faulted, busy, recovering, or a
        STOP served since the request that would start it arrived (``stops``, its count then)."""
        if self._estopped:
            raise ProtocolError(ErrorCode.ESTOPPED, "the bridge is e-stopped; send recover first")
        if stops is not None and self._stops != stops:
            raise ProtocolError(
                ErrorCode.ESTOPPED,
                "a STOP came after this request arrived, so it will not move the arm; send it again",
            )
        if self._recovery_running:
            raise ProtocolError(ErrorCode.BUSY, "a recovery is running; wait for its reply")
        if self.backend.fault is not None:
            raise ProtocolError(ErrorCode.FAULT, f"backend fault: {self.backend.fault}; send recover first")
        if self.backend.busy:
            status = self.backend.status()
            raise ProtocolError(ErrorCode.BUSY, f"motion {status.id} is running ({status.step_name}); wait or stop")

    def _start(self, plan: Plan, stops: int | None = None) -> dict[str, Any]:
        with self._lock:  # e-stop, fault and busy are decided with the motion's start
            self._require_can_move(stops)
            q = self.backend.arm_state().q
            deviation = float(np.max(np.abs(q - plan.q_start)))
            if deviation > self.planner.config.stale_tolerance_rad:
                raise ProtocolError(
                    ErrorCode.STALE_PLAN,
                    f"plan {plan.id} starts {deviation:.3f} rad from where the arm is; plan again",
                )
            try:
                motion_id = self.backend.execute(plan.steps, plan.id)
            except BackendFault as exc:
                raise ProtocolError(ErrorCode.FAULT, str(exc)) from None
            self._last_request = time.monotonic()
        return {"motion_id": motion_id, "plan_id": plan.id, "duration_s": plan.duration_s}

    def _store(self, plan: Plan) -> None:
        with self._lock:
            self._plans[plan.id] = plan
            while len(self._plans) > self.config.max_plans or (
                len(self._plans) > 1 and self._stored_samples() > self.config.max_stored_samples
            ):
                self._plans.popitem(last=False)

    def _stored_samples(self) -> int:
        return sum(len(s.q) for p in self._plans.values() for s in p.segments)

    def _cmd_hello(self, args) -> dict[str, Any]:
        return {
            "protocol_version": PROTOCOL_VERSION,
            "backend": self.backend.name,
            "robot_model": self.kin.spec.name,
            "tcp_frame": self.kin.spec.tcp_frame,
            "joint_names": self.kin.spec.arm_joints,
            "limits": self.kin.limits.to_dict(),
            "ready_q": self.kin.spec.ready_q.tolist(),
            "state_port": self.state_port,
            "state_rate_hz": self.config.state_rate_hz,
            "heartbeat_timeout_s": self.config.heartbeat_timeout_s,
            "speed_scale": self.planner.config.speed_scale,
            "workspace_min_m": list(self.planner.config.workspace_min_m),
            "workspace_max_m": list(self.planner.config.workspace_max_m),
        }

    def _cmd_status(self, args) -> dict[str, Any]:
        return {"state": self.state_message()}

    def _cmd_heartbeat(self, args) -> dict[str, Any]:
        return {}

    def _cmd_plan(self, args) -> dict[str, Any]:
        primitive = args["primitive"]  # a PrimitiveMessage: parse_request built it
        ring = ring_from_message(args.get("ring"))
        t0 = time.perf_counter()
        plan = self.planner.plan_primitive(primitive, self.backend.arm_state().q, ring, args.get("speed_scale"))
        plan.planning_time_s = time.perf_counter() - t0
        return self._store_and_preview(plan, args)

    def _cmd_plan_joints(self, args) -> dict[str, Any]:
        t0 = time.perf_counter()
        plan = self.planner.plan_joints(np.array(args["q"]), self.backend.arm_state().q, args.get("speed_scale"))
        plan.planning_time_s = time.perf_counter() - t0
        return self._store_and_preview(plan, args)

    def _store_and_preview(self, plan: Plan, args) -> dict[str, Any]:
        sample_dt = args.get("sample_dt", self.config.preview_dt_s)
        check_preview_size(plan, sample_dt)  # refused before anything is kept
        self._store(plan)
        out = preview(plan, self.kin, sample_dt, self.planner.config.gripper_dwell_s)
        out["planning_time_s"] = plan.planning_time_s
        return out

    def _cmd_execute(self, args) -> dict[str, Any]:
        plan = self._plans.get(args["plan_id"])
        if plan is None:
            raise ProtocolError(ErrorCode.NO_SUCH_PLAN, f"no plan {args['plan_id']!r}; plan it (again) first")
        return self._start(plan)

    def _cmd_home(self, args, stops: int | None = None) -> dict[str, Any]:
        with self._lock:
            self._require_can_move(stops)
        plan = self.planner.plan_joints(self.kin.spec.ready_q, self.backend.arm_state().q, args.get("speed_scale"))
        self._store(plan)
        return self._start(plan, stops)  # checks again: a stop may have come while this planned

    def _cmd_gripper(self, args) -> dict[str, Any]:
        cfg = self.planner.config
        action = args["action"]
        if action != "open" and "width_m" not in args:
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"gripper {action} needs width_m")
        step = GripperAction(
            action,
            args.get("width_m", 0.08),
            args.get("speed_mps", cfg.gripper_speed_mps),
            args.get("force_n", cfg.grasp_force_n),
        )
        with self._lock:
            self._require_can_move()
            try:
                motion_id = self.backend.execute([step], None)
            except BackendFault as exc:
                raise ProtocolError(ErrorCode.FAULT, str(exc)) from None
        return {"motion_id": motion_id}

    def _cmd_set_joints(self, args, stops: int | None = None) -> dict[str, Any]:
        return {"q": self.place_arm(np.array(args["q"], dtype=float), args.get("gripper_width_m"), stops)}

    def place_arm(self, q: np.ndarray, gripper_width_m: float | None = None, stops: int | None = None) -> list[float]:
        """Place the simulated idle arm at ``q`` (``set_joints``; ``dlo bridge --initial-q``): only
        the sim backend, only idle (not moving, e-stopped or faulted), within the joint limits and
        free of self- and table collisions. Nothing moves, so a plan made before starts elsewhere
        and ``execute`` refuses it (``stale_plan``). Raises ``ProtocolError``."""
        if self.backend.name != "sim":
            raise ProtocolError(
                ErrorCode.INVALID_REQUEST,
                f"set_joints is for the sim backend only; the {self.backend.name} backend's arm is "
                "where it is: move it with plan_joints and execute",
            )
        q = np.asarray(q, dtype=float)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ProtocolError(ErrorCode.NOT_FINITE, "set_joints needs 7 finite joint angles")
        lim = self.kin.limits
        outside = np.flatnonzero((q < lim.q_min) | (q > lim.q_max))
        if outside.size:
            j = int(outside[0])
            raise ProtocolError(
                ErrorCode.OUT_OF_LIMITS,
                f"joint {j + 1} at {q[j]:.4f} rad is outside [{lim.q_min[j]:.4f}, {lim.q_max[j]:.4f}]",
                {"segment": "set_joints", "joint": j + 1},
            )
        contacts = self.planner._checker(None).contacts(q)
        if contacts:
            pairs = [[c.first, c.second] for c in contacts]
            raise ProtocolError(
                ErrorCode.COLLISION,
                f"the configuration collides: {', '.join(f'{a} with {b}' for a, b in pairs)}",
                {"segment": "set_joints", "pairs": pairs},
            )
        with self._lock:
            self._require_can_move(stops)
            self.backend.set_joints(q, gripper_width_m)
        return q.tolist()

    def _cmd_stop(self, args) -> dict[str, Any]:
        # Under the lock, which no one holds for longer than starting a motion: a motion that a
        # planner-thread ``home`` starts at this instant is either refused (estopped) or stopped.
        with self._lock:
            was_moving = self.backend.busy
            self._estopped = True
            self._stops += 1
            self.backend.stop()
        return {"was_moving": was_moving, "estopped": True}

    def _cmd_recover(self, args) -> dict[str, Any]:
        """On the recovery thread (``_recovery_loop``): a STOP is answered meanwhile."""
        with self._lock:
            if self.backend.busy:
                raise ProtocolError(ErrorCode.BUSY, "the arm is still stopping; recover again shortly")
            stops = self._stops
            self._recovery_running = True  # no motion starts while the arm recovers
        try:
            self.backend.recover()  # may take a while on a real arm: not under the lock
        except BackendFault as exc:
            raise ProtocolError(ErrorCode.FAULT, f"recovery failed: {exc}") from None
        finally:
            with self._lock:
                self._recovery_running = False
        with self._lock:
            if self._stops == stops:  # a stop during the recovery stays latched
                self._estopped = False
                self._last_error = None
            return {"mode": self._mode()}

    # --- state --------------------------------------------------------------------------

    def _mode(self) -> str:
        if self.backend.fault is not None:
            return "fault"
        if self._estopped:
            return "estopped"
        return "moving" if self.backend.busy else "idle"

    def state_message(self) -> dict[str, Any]:
        arm = self.backend.arm_state()
        oMtcp = self.kin.fk(arm.q)
        baseMsim = self.planner.baseMsim
        status = self.backend.status()
        if status.state == "failed" and status.id != self._failure_reported:
            self._failure_reported = status.id
            self._last_error = {"code": ErrorCode.FAULT.value, "message": status.error}
        quat = _quaternion_xyzw(oMtcp.rotation)
        now = time.time()
        return {
            "v": PROTOCOL_VERSION,
            "type": "state",
            "seq": self._seq,
            "t": now,
            "t_state": now if arm.t_s is None else min(arm.t_s, now),
            "mode": self._mode(),
            "q": arm.q.tolist(),
            "dq": arm.dq.tolist(),
            "tcp_base": {"position": oMtcp.translation.tolist(), "quaternion_xyzw": quat},
            "tcp_sim": list(sim_pose_of_tcp(baseMsim.inverse() * oMtcp)),
            "gripper_width_m": arm.gripper_width_m,
            "motion": status.to_dict(),
            "last_error": self._last_error,
        }

    def _publish_loop(self) -> None:
        period = 1.0 / self.config.state_rate_hz
        next_t = time.monotonic()
        while not self._shutdown.is_set():
            self._seq += 1  # only published messages count, so a gap means a loss
            self.pub.send(encode(self.state_message()))
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()

    def _watchdog(self) -> None:
        timeout = self.config.heartbeat_timeout_s
        stopped_motion = 0
        while not self._shutdown.is_set():
            motion = self.backend.status().id
            silence = 0.0 if self._in_flight else time.monotonic() - self._last_request
            if self.backend.busy and motion != stopped_motion and silence > timeout:
                self.backend.stop()
                stopped_motion = motion
                self._last_error = {
                    "code": ErrorCode.HEARTBEAT_LOST.value,
                    "message": f"no request for {silence * 1000:.0f} ms during a motion; the arm was stopped",
                }
                log.warning("heartbeat lost after %.0f ms; motion stopped", silence * 1000)
            time.sleep(0.002)


PLANNING_COMMANDS = frozenset({"plan", "plan_joints", "home", "set_joints"})
"""Commands served by the planner thread; ``recover`` has a thread of its own and all others are
answered on the request thread. ``set_joints`` too: its collision check uses the planner's checker
(Pinocchio data that one thread at a time may use)."""
MOVING_COMMANDS = frozenset({"home", "set_joints"})
"""Queued commands that move (or place) the arm themselves: refused on arrival while e-stopped,
and at their start if a STOP came after they arrived (a recover in between does not revive them)."""


def _quaternion_xyzw(R: np.ndarray) -> list[float]:
    q = pin.Quaternion(R)
    return [q.x, q.y, q.z, q.w]
