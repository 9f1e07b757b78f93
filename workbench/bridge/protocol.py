"""The bridge's wire protocol: message schemas, validation and error codes.

Every request is one JSON object carrying a ``cmd``; every reply is one JSON object with ``ok``
and, when ``ok`` is false, an ``error`` object ``{"code": ..., "message": ...}``. PROTOCOL.md
beside this file documents each message; this module is the executable form of that document,
and the two must change together (a test compares them).

Validation is strict: unknown commands, unknown fields, missing fields, wrong types, NaN or
infinite numbers and requests larger than ``MAX_REQUEST_BYTES`` are all refused before anything
else happens, so a refused request never changes the bridge's state.

The typed messages of a plan (``GripperPose``, ``PrimitiveMessage``, ``RingMessage``) are built
here by the same schemas that check the wire: ``from_message`` validates a JSON object into one,
``to_message`` gives the JSON object back. A program that speaks the simulator's types (the
workbench, the trial) builds them in one place outside the bridge (``workbench.bridge_messages``).

This module must not import the kinematics, the backends or zmq: it is pure data handling, and
the client imports it too.
"""

from __future__ import annotations

import ipaddress
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

PROTOCOL_VERSION = 2
"""Bumped on any incompatible change of a message; ``hello`` reports it (PROTOCOL.md "Changes")."""
ROPE_DIAMETER_MIN_M, ROPE_DIAMETER_MAX_M = 2e-4, 0.02
"""A primitive's ``rope_diameter_m`` bounds [m]: the simulator's rope radii (0.1-10 mm), doubled."""

VERSION_CHANGES = {
    1: "protocol 2 takes the ring's angle as the paper's theta (ring.angle_rad = pi/2 - protocol 1's "
    "axis_angle_rad; insertion direction (sin theta, 0, -cos theta)) and a gripper pose as "
    '{"position_m": [x, y, z], "hand_rotation_rad": r} (r = protocol 1\'s pitch), and a primitive\'s '
    "start and end are where the held rope goes (the bridge adds the hold, held_below_tcp_m); update "
    "the client (PROTOCOL.md, Changes)",
}
"""What changed since each older version, and the fix: a client that speaks it is told."""

MAX_REQUEST_BYTES = 64 * 1024
"""Largest request accepted [bytes]; a plan request is about 1 KiB."""

MAX_STRING_CHARS = 256
"""Longest string field accepted (tokens, ids, names) [characters]."""

SOCKET_MAX_MESSAGE_BYTES = 2 * MAX_REQUEST_BYTES
"""ZeroMQ's ZMQ_MAXMSGSIZE on the command socket: a larger frame is dropped at the socket, with
the connection that sent it, before it is read whole (a frame between MAX_REQUEST_BYTES and this
still gets a ``too_large`` reply)."""

MAX_NUMBER_DIGITS = 300
"""Longest integer literal accepted [digits]: anything longer does not fit a double."""

# Bounds of one plan, and of the plans kept: what the slowest, largest plan a client may ask for
# costs the bridge (PROTOCOL.md "Bounds").
MAX_PLAN_DURATION_S = 60.0
"""Longest motion a plan may last (all segments together) [s]; at the 1 kHz of the backends a
plan holds at most 60,000 samples per joint."""
MAX_PREVIEW_SAMPLES = 10_000
"""Most trajectory samples a ``plan`` reply may carry (duration / ``sample_dt``)."""
MAX_PLANNING_TIME_S = 2.0
"""Longest a plan may take to compute [s]; a plan that would take longer is refused."""
MAX_STORED_PLANS = 16
"""Plans kept for ``execute``; older ones are forgotten."""
MAX_STORED_SAMPLES = 240_000
"""Joint samples of all kept plans together (about 27 MB of positions and velocities); the oldest
plans are forgotten first."""
MAX_PENDING_PLANS = 4
"""Planning requests that may wait while one is computed; more are refused (``planner_busy``)."""

DEFAULT_PORT = 5755
"""Command (REQ/REP) port."""
DEFAULT_STATE_PORT = 5756
"""State (PUB/SUB) port."""
DEFAULT_HEARTBEAT_TIMEOUT_S = 0.1
"""A running motion is stopped when no request arrived for this long [s]."""
DEFAULT_STATE_RATE_HZ = 100.0

TOKEN_ENV = "DLO_BRIDGE_TOKEN"
"""Environment variable the CLI reads the token from when ``--token`` is not given."""


def is_loopback(address: str) -> bool:
    """Whether binding to ``address`` keeps the bridge on this machine (no token needed)."""
    if address == "localhost":
        return True
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


class ErrorCode(str, Enum):
    """Machine-readable error codes of the ``error.code`` field (see PROTOCOL.md)."""

    MALFORMED = "malformed"
    TOO_LARGE = "too_large"
    UNKNOWN_COMMAND = "unknown_command"
    INVALID_REQUEST = "invalid_request"
    NOT_FINITE = "not_finite"
    VERSION_MISMATCH = "version_mismatch"
    UNAUTHORIZED = "unauthorized"
    OUT_OF_WORKSPACE = "out_of_workspace"
    OUT_OF_LIMITS = "out_of_limits"
    UNREACHABLE = "unreachable"
    COLLISION = "collision"
    BUSY = "busy"
    NO_SUCH_PLAN = "no_such_plan"
    STALE_PLAN = "stale_plan"
    ESTOPPED = "estopped"
    FAULT = "fault"
    HEARTBEAT_LOST = "heartbeat_lost"
    PLAN_TOO_LONG = "plan_too_long"
    TOO_MANY_SAMPLES = "too_many_samples"
    PLANNING_TIMEOUT = "planning_timeout"
    PLANNER_BUSY = "planner_busy"
    INTERNAL = "internal"


class ProtocolError(Exception):
    """A request the bridge refuses; becomes an ``ok: false`` reply with ``code``.

    ``details`` (optional, JSON-ready) says where, for programs that count refusals: ``segment``
    (the plan step or target), and as they apply ``pairs`` (colliding link pairs), ``link`` (the
    link that left the workspace), ``joint`` (1-based), ``t_s`` (time into the segment) and
    ``reason`` (``no_ik``, ``branch_switch``); the message stays the words for people."""

    def __init__(self, code: ErrorCode, message: str, details: dict[str, Any] | None = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.details = details

    def to_error(self) -> dict[str, Any]:
        error: dict[str, Any] = {"code": self.code.value, "message": self.message}
        if self.details:
            error["details"] = self.details
        return error


# --- a small schema language ----------------------------------------------------------------
# Hand-written rather than JSON Schema: the bridge needs finite-number checks, exact vector
# lengths and error messages that name the offending field, and nothing else.


@dataclass(frozen=True)
class Number:
    """A finite JSON number (bool excluded), optionally bounded, returned as float."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False

    def check(self, value: Any, path: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: expected a number")
        x = float(value)
        if not math.isfinite(x):
            raise ProtocolError(ErrorCode.NOT_FINITE, f"{path}: {value!r} is not finite")
        if x < self.lo or x > self.hi or (self.lo_open and x == self.lo):
            lo_bracket = "(" if self.lo_open else "["
            raise ProtocolError(
                ErrorCode.INVALID_REQUEST,
                f"{path}: {x:g} is outside {lo_bracket}{self.lo:g}, {self.hi:g}]",
            )
        return x


@dataclass(frozen=True)
class Integer:
    lo: int = 0
    hi: int = 2**53

    def check(self, value: Any, path: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: expected an integer")
        if not self.lo <= value <= self.hi:
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: {value} is outside [{self.lo}, {self.hi}]")
        return value


@dataclass(frozen=True)
class String:
    choices: tuple[str, ...] = ()
    max_chars: int = MAX_STRING_CHARS

    def check(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: expected a string")
        _require_utf8(value, path)
        if len(value) > self.max_chars:
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: longer than {self.max_chars} characters")
        if self.choices and value not in self.choices:
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: {value!r} is not one of {list(self.choices)}")
        return value


@dataclass(frozen=True)
class Vector:
    """A JSON array of exactly ``n`` finite numbers, returned as a tuple of floats."""

    n: int
    item: Number = Number()

    def check(self, value: Any, path: str) -> tuple[float, ...]:
        if not isinstance(value, (list, tuple)):
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: expected an array of {self.n}")
        if len(value) != self.n:
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: expected {self.n} numbers, got {len(value)}")
        return tuple(self.item.check(v, f"{path}[{i}]") for i, v in enumerate(value))


@dataclass(frozen=True)
class Matrix:
    """A JSON array of ``rows`` arrays of ``cols`` finite numbers (row-major)."""

    rows: int
    cols: int

    def check(self, value: Any, path: str) -> tuple[tuple[float, ...], ...]:
        if not isinstance(value, (list, tuple)) or len(value) != self.rows:
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: expected {self.rows} rows of {self.cols}")
        row = Vector(self.cols)
        return tuple(row.check(r, f"{path}[{i}]") for i, r in enumerate(value))


@dataclass(frozen=True)
class Obj:
    """A JSON object with known fields; ``optional`` fields may be absent, no others present.

    ``make`` turns the checked fields into a typed message; ``retired`` names fields of an older
    protocol and what replaced them, ``not_an_object`` what an older protocol sent instead, so
    that an old client is told the fix rather than only that it is wrong."""

    required: Mapping[str, Any]
    optional: Mapping[str, Any] = None  # type: ignore[assignment]
    make: Callable[[dict[str, Any]], Any] | None = None
    retired: Mapping[str, str] = None  # type: ignore[assignment]
    not_an_object: str = ""

    def check(self, value: Any, path: str) -> Any:
        if not isinstance(value, dict):
            if self.not_an_object and isinstance(value, list):
                raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: {self.not_an_object}")
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: expected an object")
        optional = self.optional or {}
        unknown = sorted(set(value) - set(self.required) - set(optional))
        retired = [name for name in unknown if name in (self.retired or {})]
        if retired:
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}.{retired[0]}: {self.retired[retired[0]]}")
        if unknown:
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: unknown field(s) {unknown}")
        out: dict[str, Any] = {}
        for name, spec in self.required.items():
            if name not in value:
                raise ProtocolError(ErrorCode.INVALID_REQUEST, f"{path}: missing field {name!r}")
            out[name] = spec.check(value[name], f"{path}.{name}")
        for name, spec in optional.items():
            if name in value:
                out[name] = spec.check(value[name], f"{path}.{name}")
        return self.make(out) if self.make is not None else out


# --- the messages of a plan -----------------------------------------------------------------
# Simulator frame (PROTOCOL.md "Frames"): SI units, z up, the table top at z = 0, the insertion
# plane x-z. Typed, so that a convention is a name: ``hand_rotation_rad``, the ring's ``angle_rad``.

SIM_POSITION = Vector(3)
"""(x, y, z) in the simulator's frame [m]."""


def _floats(values, n: int) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if len(out) != n:
        raise ValueError(f"expected {n} numbers, got {len(out)}")
    return out


@dataclass(frozen=True)
class GripperPose:
    """A point of the hand in the simulator frame and the hand's rotation about world +y; each
    message says which point (a primitive's ``start`` and ``end``: the rope the hand holds; the
    state's ``tcp_sim``: the TCP)."""

    position_m: tuple[float, float, float]
    """(x, y, z) [m]."""
    hand_rotation_rad: float
    """The hand's rotation about world +y from the grasp from above [rad]: at 0 the approach axis
    (TCP z) points down (world -z) and TCP x, along which the held rope runs, is world +x; in
    general TCP x is (cos r, 0, -sin r), so a positive rotation tilts the rope's +x end down. The
    simulator's clamp pitch p holds the same line: r = p - pi (``sim.primitive.hand_rotation_rad``)."""

    def __post_init__(self):
        object.__setattr__(self, "position_m", _floats(self.position_m, 3))
        object.__setattr__(self, "hand_rotation_rad", float(self.hand_rotation_rad))

    def as_tuple(self) -> tuple[float, float, float, float]:
        """(x, y, z, hand rotation): the gripper pose of ``frames.tcp_in_sim``."""
        return (*self.position_m, self.hand_rotation_rad)

    def to_message(self) -> dict[str, Any]:
        return {"position_m": list(self.position_m), "hand_rotation_rad": self.hand_rotation_rad}

    @classmethod
    def from_message(cls, msg: Any, path: str = "pose") -> GripperPose:
        return POSE.check(msg, path)


@dataclass(frozen=True)
class PrimitiveMessage:
    """The primitive a ``plan`` carries: everything the arm needs to do what the simulated
    primitive does (PROTOCOL.md ``plan``)."""

    grasp_m: tuple[float, float, float]
    """The rope particle to pick, on the table [m]."""
    lift_height_m: float
    """How far above the grasp point the hand lifts the rope (and approaches it from) [m]."""
    start: GripperPose
    """Where the held rope is when the insertion starts (the bridge puts the TCP above it by how far
    below the TCP the hand holds the rope: ``held_below_tcp_m`` of the plan's reply)."""
    end: GripperPose
    """Where the held rope is when it ends."""
    T_base_sim: tuple[tuple[float, ...], ...] | None = None
    """The cell's simulator-to-base transform (4x4, row-major) if the request repeats it."""
    rope_diameter_m: float | None = None
    """The rope's diameter [m], if known. The real arm's hand checks its grasp against it (fingers
    that close further hold nothing: a missed grasp is a fault, not a success); the franka
    backend refuses to execute a primitive without it."""

    def __post_init__(self):
        object.__setattr__(self, "grasp_m", _floats(self.grasp_m, 3))
        object.__setattr__(self, "lift_height_m", float(self.lift_height_m))
        if self.T_base_sim is not None:
            object.__setattr__(self, "T_base_sim", tuple(_floats(row, 4) for row in self.T_base_sim))
        if self.rope_diameter_m is not None:
            object.__setattr__(self, "rope_diameter_m", float(self.rope_diameter_m))

    def to_message(self) -> dict[str, Any]:
        msg: dict[str, Any] = {
            "grasp_m": list(self.grasp_m),
            "lift_height_m": self.lift_height_m,
            "start": self.start.to_message(),
            "end": self.end.to_message(),
        }
        if self.T_base_sim is not None:
            msg["T_base_sim"] = [list(row) for row in self.T_base_sim]
        if self.rope_diameter_m is not None:
            msg["rope_diameter_m"] = self.rope_diameter_m
        return msg

    @classmethod
    def from_message(cls, msg: Any, path: str = "primitive") -> PrimitiveMessage:
        return PRIMITIVE.check(msg, path)


@dataclass(frozen=True)
class RingMessage:
    """The ring as an obstacle: the simulator's ``sim.ring.Ring``, field for field (every field is
    required: the arm must avoid the ring the policy saw, so the bridge has no defaults of its own)."""

    centre_m: tuple[float, float, float]
    """Centre in the simulator frame [m]."""
    angle_rad: float
    """The paper's ring angle theta [rad]: the insertion direction (the ring's axis) is
    (sin theta, 0, -cos theta); 0 inserts straight down, pi/2 along +x."""
    inner_radius_m: float
    outer_radius_m: float
    depth_m: float
    """Length of the hole along its axis [m]."""

    def __post_init__(self):
        object.__setattr__(self, "centre_m", _floats(self.centre_m, 3))
        for name in ("angle_rad", "inner_radius_m", "outer_radius_m", "depth_m"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def axis(self) -> tuple[float, float, float]:
        """The insertion direction, a unit vector in the x-z plane."""
        return (math.sin(self.angle_rad), 0.0, -math.cos(self.angle_rad))

    def to_message(self) -> dict[str, Any]:
        return {
            "centre_m": list(self.centre_m),
            "angle_rad": self.angle_rad,
            "inner_radius_m": self.inner_radius_m,
            "outer_radius_m": self.outer_radius_m,
            "depth_m": self.depth_m,
        }

    @classmethod
    def from_message(cls, msg: Any, path: str = "ring") -> RingMessage:
        return RING.check(msg, path)


POSE = Obj(
    required={"position_m": SIM_POSITION, "hand_rotation_rad": Number()},
    make=lambda f: GripperPose(**f),
    not_an_object='a gripper pose is {"position_m": [x, y, z], "hand_rotation_rad": r} since protocol 2; '
    "[x, y, z, pitch] was protocol 1's, whose pitch is hand_rotation_rad",
)
"""A gripper pose in the simulator's frame [m, rad] (``GripperPose``)."""

PRIMITIVE = Obj(
    required={
        "grasp_m": SIM_POSITION,
        "lift_height_m": Number(0.0, 0.5),
        "start": POSE,
        "end": POSE,
    },
    optional={"T_base_sim": Matrix(4, 4), "rope_diameter_m": Number(ROPE_DIAMETER_MIN_M, ROPE_DIAMETER_MAX_M)},
    make=lambda f: PrimitiveMessage(**f),
    retired={"grasp": "protocol 1's name of grasp_m (the same point) [m]"},
)

RING = Obj(
    required={
        "centre_m": SIM_POSITION,
        "angle_rad": Number(-math.pi, math.pi),
        "inner_radius_m": Number(0.0, 0.04, lo_open=True),
        "outer_radius_m": Number(0.0, 0.2, lo_open=True),
        "depth_m": Number(0.0, 0.2, lo_open=True),
    },
    make=lambda f: RingMessage(**f),
    retired={
        "axis_angle_rad": "protocol 1's ring angle a, axis (cos a, 0, -sin a); protocol 2 takes the "
        "paper's theta, insertion direction (sin theta, 0, -cos theta): send "
        "angle_rad = pi/2 - axis_angle_rad",
        "center": "protocol 1's name of centre_m (the same point) [m]",
    },
)

SPEED_SCALE = Number(0.0, 1.0, lo_open=True)

# Fields every request may carry besides its own.
ENVELOPE = {
    "v": Integer(0, 1000),
    "id": String(max_chars=64),
    "token": String(),
}

COMMANDS: dict[str, Obj] = {
    "hello": Obj({}),
    "status": Obj({}),
    "heartbeat": Obj({}),
    "plan": Obj(
        {"primitive": PRIMITIVE},
        {"ring": RING, "speed_scale": SPEED_SCALE, "sample_dt": Number(0.001, 0.1)},
    ),
    "plan_joints": Obj({"q": Vector(7)}, {"speed_scale": SPEED_SCALE, "sample_dt": Number(0.001, 0.1)}),
    "execute": Obj({"plan_id": String(max_chars=64)}),
    "stop": Obj({}),
    "recover": Obj({}),
    "gripper": Obj(
        {"action": String(("open", "move", "grasp"))},
        {
            "width_m": Number(0.0, 0.08),
            "speed_mps": Number(0.0, 0.1, lo_open=True),
            "force_n": Number(0.0, 70.0),
        },
    ),
    "home": Obj({}, {"speed_scale": SPEED_SCALE}),
    "set_joints": Obj({"q": Vector(7)}, {"gripper_width_m": Number(0.0, 0.08)}),
}
"""Command name -> schema of its fields (besides ``cmd`` and the envelope)."""


@dataclass(frozen=True)
class Request:
    cmd: str
    args: dict[str, Any]
    id: str | None
    token: str | None


def _require_utf8(text: str, path: str) -> None:
    # JSON's \\u escapes can spell a lone surrogate, which no UTF-8 text (and no token) holds.
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise ProtocolError(
            ErrorCode.MALFORMED, f"{path}: a string holds a lone surrogate (not Unicode text)"
        ) from None


def _parse_int(literal: str) -> int:
    # Python's ints are unbounded; a double is not: 10**400 would overflow in every check.
    if len(literal.lstrip("-")) > MAX_NUMBER_DIGITS:
        raise ProtocolError(
            ErrorCode.MALFORMED,
            f"an integer of {len(literal)} digits does not fit a number of this protocol",
        )
    return int(literal)


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    # json keeps the last of duplicate keys silently; {"cmd":"stop","cmd":"hello"} is ambiguous.
    out: dict[str, Any] = {}
    for key, value in pairs:
        _require_utf8(key, "a field name")
        if key in out:
            raise ProtocolError(ErrorCode.MALFORMED, f"duplicate field {key[:40]!r}")
        out[key] = value
    return out


def _refuse_constant(name: str) -> float:
    # json accepts NaN and Infinity literals by default; the protocol does not.
    raise ProtocolError(ErrorCode.NOT_FINITE, f"{name} is not a valid number in this protocol")


def parse_request(raw: bytes) -> Request:
    """Decode and validate one request; raises ProtocolError with the reason."""
    if len(raw) > MAX_REQUEST_BYTES:
        raise ProtocolError(ErrorCode.TOO_LARGE, f"request is {len(raw)} bytes; the limit is {MAX_REQUEST_BYTES}")
    try:
        message = json.loads(
            raw.decode("utf-8"),
            parse_constant=_refuse_constant,
            parse_int=_parse_int,
            object_pairs_hook=_unique_keys,
        )
    except ProtocolError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ProtocolError(ErrorCode.MALFORMED, f"not a UTF-8 JSON document: {exc}") from None
    if not isinstance(message, dict):
        raise ProtocolError(ErrorCode.MALFORMED, "a request must be a JSON object")
    cmd = message.get("cmd")
    if not isinstance(cmd, str):
        raise ProtocolError(ErrorCode.INVALID_REQUEST, "missing string field 'cmd'")
    schema = COMMANDS.get(cmd)
    if schema is None:
        raise ProtocolError(
            ErrorCode.UNKNOWN_COMMAND,
            f"unknown command {cmd[:40]!r}; known: {sorted(COMMANDS)}",
        )
    envelope = Obj({}, ENVELOPE).check({k: v for k, v in message.items() if k in ENVELOPE}, "request")
    if "v" in envelope and envelope["v"] != PROTOCOL_VERSION:
        change = VERSION_CHANGES.get(envelope["v"])
        raise ProtocolError(
            ErrorCode.VERSION_MISMATCH,
            f"client speaks protocol {envelope['v']}, this bridge speaks {PROTOCOL_VERSION}"
            + (f": {change}" if change else ""),
        )
    body = {k: v for k, v in message.items() if k != "cmd" and k not in ENVELOPE}
    args = schema.check(body, cmd)
    return Request(cmd=cmd, args=args, id=envelope.get("id"), token=envelope.get("token"))


def reply_ok(request_id: str | None = None, **fields: Any) -> dict[str, Any]:
    reply: dict[str, Any] = {"ok": True, "v": PROTOCOL_VERSION}
    if request_id is not None:
        reply["id"] = request_id
    reply.update(fields)
    return reply


def reply_error(error: ProtocolError, request_id: str | None = None) -> dict[str, Any]:
    reply: dict[str, Any] = {"ok": False, "v": PROTOCOL_VERSION, "error": error.to_error()}
    if request_id is not None:
        reply["id"] = request_id
    return reply


def encode(message: Mapping[str, Any]) -> bytes:
    """Serialise a reply or state message; refuses NaN so a peer never has to."""
    return json.dumps(message, allow_nan=False, separators=(",", ":")).encode("utf-8")
