"""The bridge process's server: ZeroMQ REP for commands, PUB for state, and the safety rules.

Safety is enforced here whatever the client asks (issue 5): every request is validated
(protocol.py) and a refused one changes nothing; only one motion runs at a time (``busy``);
``stop`` halts at once and latches ``estopped`` until ``recover``; a backend fault latches
``fault`` until ``recover``; and while a motion runs, a client that sends nothing for
``heartbeat_timeout_s`` gets the arm stopped (``heartbeat_lost``). Off loopback, every request
must carry the token.

Threads: the caller's thread serves requests; one thread publishes state at
``state_rate_hz``; one watchdog thread checks the heartbeat every 2 ms. The backend runs
motions on its own thread.
"""

from __future__ import annotations

import hmac
import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin
import zmq

from .backends.base import Backend, BackendFault
from .frames import as_transform, sim_pose_of_tcp
from .kinematics import Kinematics
from .planner import GripperAction, Plan, Planner, Primitive, preview, ring_from_message
from .protocol import (
    DEFAULT_HEARTBEAT_TIMEOUT_S,
    DEFAULT_PORT,
    DEFAULT_STATE_PORT,
    DEFAULT_STATE_RATE_HZ,
    PROTOCOL_VERSION,
    TOKEN_ENV,
    ErrorCode,
    ProtocolError,
    encode,
    is_loopback,
    parse_request,
    reply_error,
    reply_ok,
)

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
    max_plans: int = 16
    """Plans kept for ``execute``; older ones are forgotten."""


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
                f"binding to {config.bind} (beyond loopback) needs a token: pass --token or set "
                f"{TOKEN_ENV}"
            )
        self.backend = backend
        self.kin = kinematics
        self.planner = planner
        self.config = config
        self._plans: OrderedDict[str, Plan] = OrderedDict()
        self._lock = threading.RLock()
        self._estopped = False
        self._last_error: dict[str, Any] | None = None
        self._last_request = time.monotonic()
        self._baseMsim = as_transform(None)
        self._shutdown = threading.Event()
        self._seq = 0
        self._failure_reported = 0
        self.ctx = zmq.Context()
        self.rep = self.ctx.socket(zmq.REP)
        self.pub = self.ctx.socket(zmq.PUB)
        for s in (self.rep, self.pub):
            s.setsockopt(zmq.LINGER, 0)
        host = f"[{config.bind}]" if ":" in config.bind else config.bind
        if ":" in config.bind:
            for s in (self.rep, self.pub):
                s.setsockopt(zmq.IPV6, 1)
        self.port = self._bind(self.rep, host, config.port)
        self.state_port = self._bind(self.pub, host, config.state_port)
        self.endpoint = f"tcp://{host}:{self.port}"
        self.state_endpoint = f"tcp://{host}:{self.state_port}"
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
        for target, name in ((self._publish_loop, "bridge-pub"), (self._watchdog, "bridge-dog")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        poller = zmq.Poller()
        poller.register(self.rep, zmq.POLLIN)
        try:
            while not self._shutdown.is_set():
                if not poller.poll(20):
                    continue
                frames = self.rep.recv_multipart()
                if len(frames) == 1:
                    reply = self.handle(frames[0])
                else:
                    reply = reply_error(ProtocolError(
                        ErrorCode.MALFORMED,
                        f"a request is one frame; this one had {len(frames)}",
                    ))
                self.rep.send(encode(reply))
        finally:
            self._shutdown.set()
            self.backend.close()
            for t in self._threads:
                t.join(timeout=1.0)
            self.rep.close()
            self.pub.close()
            self.ctx.term()

    def start_background(self) -> threading.Thread:
        """Serve on a daemon thread (tests, benchmarks); stop with :meth:`shutdown`."""
        t = threading.Thread(target=self.serve_forever, name="bridge-rep", daemon=True)
        t.start()
        return t

    def shutdown(self) -> None:
        self._shutdown.set()

    # --- requests -----------------------------------------------------------------------

    def handle(self, raw: bytes) -> dict[str, Any]:
        """Reply to one raw request; never raises."""
        request_id = None
        try:
            request = parse_request(raw)
            request_id = request.id
            self._authorize(request.token)
            with self._lock:
                self._last_request = time.monotonic()
                fields = getattr(self, f"_cmd_{request.cmd}")(request.args)
                # A slow request (planning) must not count as the client's silence.
                self._last_request = time.monotonic()
                return reply_ok(request_id, **fields)
        except ProtocolError as exc:
            return reply_error(exc, request_id)
        except Exception as exc:  # a bug must not kill the bridge; the client still hears
            log.exception("internal error handling a request")
            return reply_error(
                ProtocolError(ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}"), request_id
            )

    def _authorize(self, token: str | None) -> None:
        expected = self.config.token
        if expected is None:
            return
        if token is None or not hmac.compare_digest(token.encode(), expected.encode()):
            raise ProtocolError(
                ErrorCode.UNAUTHORIZED, "this bridge requires its token in every request"
            )

    def _require_can_move(self) -> None:
        if self._estopped:
            raise ProtocolError(ErrorCode.ESTOPPED, "the bridge is e-stopped; send recover first")
        if self.backend.fault is not None:
            raise ProtocolError(
                ErrorCode.FAULT, f"backend fault: {self.backend.fault}; send recover first"
            )
        if self.backend.busy:
            status = self.backend.status()
            raise ProtocolError(
                ErrorCode.BUSY, f"motion {status.id} is running ({status.step_name}); wait or stop"
            )

    def _start(self, plan: Plan) -> dict[str, Any]:
        self._require_can_move()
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
        self._baseMsim = plan.baseMsim
        self._last_request = time.monotonic()
        return {"motion_id": motion_id, "plan_id": plan.id, "duration_s": plan.duration_s}

    def _store(self, plan: Plan) -> None:
        self._plans[plan.id] = plan
        while len(self._plans) > self.config.max_plans:
            self._plans.popitem(last=False)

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
        primitive = Primitive.from_message(args["primitive"])
        ring = ring_from_message(args.get("ring"))
        t0 = time.perf_counter()
        plan = self.planner.plan_primitive(
            primitive, self.backend.arm_state().q, ring, args.get("speed_scale")
        )
        plan.planning_time_s = time.perf_counter() - t0
        self._store(plan)
        return self._preview(plan, args)

    def _cmd_plan_joints(self, args) -> dict[str, Any]:
        t0 = time.perf_counter()
        plan = self.planner.plan_joints(
            np.array(args["q"]),
            self.backend.arm_state().q,
            args.get("speed_scale"),
            baseMsim=self._baseMsim,
        )
        plan.planning_time_s = time.perf_counter() - t0
        self._store(plan)
        return self._preview(plan, args)

    def _preview(self, plan: Plan, args) -> dict[str, Any]:
        out = preview(
            plan,
            self.kin,
            args.get("sample_dt", self.config.preview_dt_s),
            self.planner.config.gripper_dwell_s,
        )
        out["planning_time_s"] = plan.planning_time_s
        return out

    def _cmd_execute(self, args) -> dict[str, Any]:
        plan = self._plans.get(args["plan_id"])
        if plan is None:
            raise ProtocolError(
                ErrorCode.NO_SUCH_PLAN, f"no plan {args['plan_id']!r}; plan it (again) first"
            )
        return self._start(plan)

    def _cmd_home(self, args) -> dict[str, Any]:
        self._require_can_move()
        plan = self.planner.plan_joints(
            self.kin.spec.ready_q,
            self.backend.arm_state().q,
            args.get("speed_scale"),
            baseMsim=self._baseMsim,
        )
        self._store(plan)
        return self._start(plan)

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
        self._require_can_move()
        try:
            motion_id = self.backend.execute([step], None)
        except BackendFault as exc:
            raise ProtocolError(ErrorCode.FAULT, str(exc)) from None
        return {"motion_id": motion_id}

    def _cmd_stop(self, args) -> dict[str, Any]:
        was_moving = self.backend.busy
        self.backend.stop()
        self._estopped = True
        return {"was_moving": was_moving, "estopped": True}

    def _cmd_recover(self, args) -> dict[str, Any]:
        if self.backend.busy:
            raise ProtocolError(ErrorCode.BUSY, "the arm is still stopping; recover again shortly")
        try:
            self.backend.recover()
        except BackendFault as exc:
            raise ProtocolError(ErrorCode.FAULT, f"recovery failed: {exc}") from None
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
        baseMsim = self._baseMsim
        status = self.backend.status()
        if status.state == "failed" and status.id != self._failure_reported:
            self._failure_reported = status.id
            self._last_error = {"code": ErrorCode.FAULT.value, "message": status.error}
        quat = _quaternion_xyzw(oMtcp.rotation)
        return {
            "v": PROTOCOL_VERSION,
            "type": "state",
            "seq": self._seq,
            "t": time.time(),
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
            silence = time.monotonic() - self._last_request
            if self.backend.busy and motion != stopped_motion and silence > timeout:
                self.backend.stop()
                stopped_motion = motion
                self._last_error = {
                    "code": ErrorCode.HEARTBEAT_LOST.value,
                    "message": f"no request for {silence * 1000:.0f} ms during a motion; "
                    "the arm was stopped",
                }
                log.warning("heartbeat lost after %.0f ms; motion stopped", silence * 1000)
            time.sleep(0.002)


def _quaternion_xyzw(R: np.ndarray) -> list[float]:
    q = pin.Quaternion(R)
    return [q.x, q.y, q.z, q.w]
