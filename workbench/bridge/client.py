"""A small typed client of the bridge, for the workbench and for scripts.

Every call is one request/reply. A call that gets no reply within ``timeout_s`` raises
``BridgeUnavailable`` and drops its socket, so the request cannot be delivered later to a
restarted bridge: a crashed bridge never swallows a command silently. An ``ok: false`` reply
raises ``BridgeError`` with the protocol's error code.

While a motion runs the bridge stops the arm unless it hears from the client at least every
``heartbeat_timeout_s`` (hello reports it): use :meth:`BridgeClient.wait_motion`, which polls
status often enough, or :meth:`BridgeClient.keepalive`.

Imports only protocol.py of the bridge (no Pinocchio), so any process can use it.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zmq

from .protocol import MAX_PLANNING_TIME_S, PROTOCOL_VERSION, PrimitiveMessage, RingMessage
from .security import connect_curve

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5755"


class BridgeError(Exception):
    """The bridge refused a request; ``code`` is the protocol's error code."""

    def __init__(self, code: str, message: str, reply: dict[str, Any] | None = None):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.reply = reply or {}

    @property
    def details(self) -> dict[str, Any]:
        """The refusal's structured details (``ProtocolError.details``), empty when it has none."""
        details = self.reply.get("error", {}).get("details")
        return details if isinstance(details, dict) else {}


class BridgeUnavailable(BridgeError):
    """No reply in time: the bridge is not running, crashed, or is unreachable."""

    def __init__(self, message: str):
        super().__init__("unavailable", message)


@dataclass(frozen=True)
class PlanPreview:
    plan_id: str
    duration_s: float
    """Total time including the gripper actions' dwell [s]."""
    q_start: np.ndarray
    q_end: np.ndarray
    steps: list[dict[str, Any]]
    t: np.ndarray
    """Preview sample times, shape (N,) [s]."""
    q: np.ndarray
    """Preview joint positions, shape (N, 7) [rad]."""
    tcp_sim: np.ndarray
    """Preview TCP poses (x, y, z [m], hand rotation [rad]) in the simulator frame, shape (N, 4)."""
    planning_time_s: float
    held_below_tcp_m: float = 0.0
    """How far below the TCP the hand holds the rope it grasped [m]: ``tcp_sim`` less that along
    the approach axis is the held rope (``workbench.bridge_messages.clamp_pose``)."""

    @classmethod
    def from_reply(cls, r: dict[str, Any]) -> PlanPreview:
        tr = r["trajectory"]
        return cls(
            plan_id=r["plan_id"],
            duration_s=r["duration_s"],
            q_start=np.array(r["q_start"]),
            q_end=np.array(r["q_end"]),
            steps=r["steps"],
            t=np.array(tr["t"]),
            q=np.array(tr["q"]),
            tcp_sim=np.array(tr["tcp_sim"]),
            planning_time_s=r["planning_time_s"],
            held_below_tcp_m=r["held_below_tcp_m"],
        )


@dataclass(frozen=True)
class BridgeState:
    seq: int
    mode: str
    """``idle``, ``moving``, ``estopped`` or ``fault``."""
    q: np.ndarray
    dq: np.ndarray
    tcp_sim: tuple[float, float, float, float]
    """The TCP (x, y, z [m], hand rotation [rad]) in the simulator frame."""
    gripper_width_m: float
    motion: dict[str, Any]
    last_error: dict[str, Any] | None
    raw: dict[str, Any]

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> BridgeState:
        return cls(
            seq=m["seq"],
            mode=m["mode"],
            q=np.array(m["q"]),
            dq=np.array(m["dq"]),
            tcp_sim=tuple(m["tcp_sim"]),
            gripper_width_m=m["gripper_width_m"],
            motion=m["motion"],
            last_error=m["last_error"],
            raw=m,
        )


PLANNING_COMMANDS = ("plan", "plan_joints", "home")
"""Requests the bridge answers only after planning a motion."""
PLAN_REPLY_TIMEOUT_S = MAX_PLANNING_TIME_S + 3.0
"""How long a planning request's reply is waited for [s]: the planner may use its whole computing
bound (``protocol.MAX_PLANNING_TIME_S``), then the preview is built and sent. With the client's
usual 2 s, a plan the bridge was about to answer on a loaded machine was reported as an unavailable
bridge (a trial of the Table III grid)."""


class BridgeClient:
    def __init__(
        self,
        endpoint: str = DEFAULT_ENDPOINT,
        token: str | None = None,
        timeout_s: float = 2.0,
    ):
        self.endpoint = endpoint
        self.token = token
        self.timeout_s = timeout_s
        self._ctx = zmq.Context.instance()
        self._sock: zmq.Socket | None = None
        self._lock = threading.Lock()
        self._ids = 0

    def _socket(self) -> zmq.Socket:
        if self._sock is None:
            s = self._ctx.socket(zmq.REQ)
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.IMMEDIATE, 1)  # never queue for a bridge that is not connected
            s.setsockopt(zmq.SNDTIMEO, int(self.timeout_s * 1000))
            s.setsockopt(zmq.RCVTIMEO, int(self.timeout_s * 1000))
            s.connect(self.endpoint)
            self._sock = s
        return self._sock

    def _drop_socket(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def close(self) -> None:
        with self._lock:
            self._drop_socket()

    def __enter__(self) -> BridgeClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def send_raw(self, payload: bytes, reply_timeout_s: float | None = None) -> dict[str, Any]:
        """Send bytes as they are and return the decoded reply (for tests of the protocol).
        ``reply_timeout_s``: wait this long for this reply (at least the client's ``timeout_s``)."""
        wait_s = max(self.timeout_s, reply_timeout_s or 0.0)
        with self._lock:
            sock = self._socket()
            sock.setsockopt(zmq.RCVTIMEO, int(wait_s * 1000))
            try:
                sock.send(payload)
                reply = sock.recv()
            except zmq.Again:
                self._drop_socket()
                raise BridgeUnavailable(
                    f"no reply from the bridge at {self.endpoint} within {wait_s} s; "
                    "is `dlo bridge` running? The request was not delivered or not answered."
                ) from None
        return json.loads(reply)

    def request(self, cmd: str, **fields: Any) -> dict[str, Any]:
        self._ids += 1
        message: dict[str, Any] = {"cmd": cmd, "v": PROTOCOL_VERSION, "id": str(self._ids)}
        if self.token is not None:
            message["token"] = self.token
        message.update({k: v for k, v in fields.items() if v is not None})
        wait_s = PLAN_REPLY_TIMEOUT_S if cmd in PLANNING_COMMANDS else None
        reply = self.send_raw(json.dumps(message, allow_nan=True).encode(), wait_s)
        if not reply.get("ok"):
            err = reply.get("error", {})
            raise BridgeError(err.get("code", "unknown"), err.get("message", ""), reply)
        return reply

    # --- commands -----------------------------------------------------------------------

    def hello(self) -> dict[str, Any]:
        return self.request("hello")

    def status(self) -> BridgeState:
        return BridgeState.from_message(self.request("status")["state"])

    def heartbeat(self) -> None:
        self.request("heartbeat")

    def plan(
        self,
        primitive: PrimitiveMessage | Mapping[str, Any],
        ring: RingMessage | Mapping[str, Any] | None = None,
        speed_scale: float | None = None,
        sample_dt: float | None = None,
    ) -> PlanPreview:
        """Plan a primitive (a typed message, or its JSON object as it is) around the ring."""
        if isinstance(primitive, PrimitiveMessage):
            primitive = primitive.to_message()
        if isinstance(ring, RingMessage):
            ring = ring.to_message()
        reply = self.request("plan", primitive=primitive, ring=ring, speed_scale=speed_scale, sample_dt=sample_dt)
        return PlanPreview.from_reply(reply)

    def plan_joints(self, q: Sequence[float], speed_scale: float | None = None) -> PlanPreview:
        reply = self.request("plan_joints", q=[float(x) for x in q], speed_scale=speed_scale)
        return PlanPreview.from_reply(reply)

    def execute(self, plan_id: str) -> int:
        return self.request("execute", plan_id=plan_id)["motion_id"]

    def home(self, speed_scale: float | None = None) -> int:
        return self.request("home", speed_scale=speed_scale)["motion_id"]

    def gripper(
        self,
        action: str,
        width_m: float | None = None,
        speed_mps: float | None = None,
        force_n: float | None = None,
    ) -> int:
        return self.request("gripper", action=action, width_m=width_m, speed_mps=speed_mps, force_n=force_n)[
            "motion_id"
        ]

    def stop(self) -> dict[str, Any]:
        return self.request("stop")

    def recover(self) -> dict[str, Any]:
        return self.request("recover")

    # --- helpers ------------------------------------------------------------------------

    def wait_motion(self, motion_id: int, timeout_s: float = 60.0, poll_s: float = 0.02) -> BridgeState:
        """Poll status (which keeps the heartbeat alive) until the motion ends."""
        deadline = time.monotonic() + timeout_s
        while True:
            state = self.status()
            motion = state.motion
            if motion["id"] == motion_id and motion["state"] != "running":
                return state
            if time.monotonic() > deadline:
                raise TimeoutError(f"motion {motion_id} still {motion['state']} after {timeout_s} s")
            time.sleep(poll_s)

    @contextlib.contextmanager
    def keepalive(self, period_s: float = 0.02) -> Iterator[None]:
        """Send heartbeats from a background thread while the block runs."""
        done = threading.Event()

        def beat() -> None:
            while not done.wait(period_s):
                with contextlib.suppress(BridgeError):
                    self.heartbeat()

        t = threading.Thread(target=beat, name="bridge-heartbeat", daemon=True)
        t.start()
        try:
            yield
        finally:
            done.set()
            t.join()


class StateSubscriber:
    """Receives the bridge's published state messages."""

    def __init__(self, endpoint: str, token: str | None = None):
        """``token``: the bridge's, when it has one (its state stream is then CURVE-encrypted
        with keys derived from it, security.py); without it nothing is received."""
        self._ctx = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.SUB)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.SUBSCRIBE, b"")
        if token:
            connect_curve(self._sock, token)
        self._sock.connect(endpoint)

    def recv(self, timeout_s: float = 1.0) -> BridgeState | None:
        if not self._sock.poll(int(timeout_s * 1000)):
            return None
        return BridgeState.from_message(json.loads(self._sock.recv()))

    def close(self) -> None:
        self._sock.close(linger=0)

    def __enter__(self) -> StateSubscriber:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
