"""The wire protocol: validation, error codes, its documentation, and a fuzz test."""

import json
import pathlib
import random
import re

import numpy as np
import pytest
import zmq

import workbench.bridge
from workbench.bridge.local import LocalBridge
from workbench.bridge.protocol import (
    COMMANDS,
    MAX_REQUEST_BYTES,
    PROTOCOL_VERSION,
    ErrorCode,
    GripperPose,
    PrimitiveMessage,
    ProtocolError,
    RingMessage,
    encode,
    parse_request,
)

PROTOCOL_MD = pathlib.Path(workbench.bridge.__file__).with_name("PROTOCOL.md")

VALID_PRIMITIVE = {
    "grasp_m": [0.0, 0.0, 0.005],
    "lift_height_m": 0.1,
    "start": {"position_m": [-0.05, 0.0, 0.15], "hand_rotation_rad": 0.1},
    "end": {"position_m": [0.05, 0.0, 0.15], "hand_rotation_rad": 0.1},
}
VALID_RING = {
    "centre_m": [0.2, 0.0, 0.15],
    "angle_rad": 1.2,
    "inner_radius_m": 0.015,
    "outer_radius_m": 0.04,
    "depth_m": 0.04,
}


def code_of(raw) -> str:
    if isinstance(raw, (dict, list)):
        raw = json.dumps(raw)
    if isinstance(raw, str):
        raw = raw.encode()
    with pytest.raises(ProtocolError) as info:
        parse_request(raw)
    return info.value.code.value


def test_valid_requests_parse():
    r = parse_request(
        json.dumps(
            {"cmd": "plan", "v": PROTOCOL_VERSION, "id": "7", "primitive": VALID_PRIMITIVE, "ring": VALID_RING}
        ).encode()
    )
    assert r.cmd == "plan" and r.id == "7"
    assert r.args["primitive"].start == GripperPose((-0.05, 0.0, 0.15), 0.1)
    assert r.args["ring"] == RingMessage((0.2, 0.0, 0.15), 1.2, 0.015, 0.04, 0.04)
    assert parse_request(b'{"cmd": "status"}').cmd == "status"


def test_typed_messages_round_trip_through_their_json():
    primitive = PrimitiveMessage.from_message(VALID_PRIMITIVE)
    assert primitive.grasp_m == (0.0, 0.0, 0.005) and primitive.end.hand_rotation_rad == 0.1
    assert primitive.to_message() == VALID_PRIMITIVE
    assert PrimitiveMessage.from_message(json.loads(json.dumps(primitive.to_message()))) == primitive
    ring = RingMessage.from_message(VALID_RING)
    assert ring.to_message() == VALID_RING
    np.testing.assert_allclose(ring.axis, [np.sin(1.2), 0.0, -np.cos(1.2)])  # the paper's theta
    with pytest.raises(ProtocolError, match="ring: missing field .outer_radius_m."):  # no default of its own
        RingMessage.from_message({k: v for k, v in VALID_RING.items() if k != "outer_radius_m"})


def test_a_primitive_may_carry_its_ropes_diameter_within_the_simulators_radii():
    with_diameter = {**VALID_PRIMITIVE, "rope_diameter_m": 0.004}
    primitive = PrimitiveMessage.from_message(with_diameter)
    assert primitive.rope_diameter_m == 0.004 and primitive.to_message() == with_diameter
    assert PrimitiveMessage.from_message(VALID_PRIMITIVE).rope_diameter_m is None  # optional
    for bad in (0.0, 1e-5, 0.05, float("nan"), "4 mm"):
        with pytest.raises(ProtocolError, match="rope_diameter_m"):
            PrimitiveMessage.from_message({**VALID_PRIMITIVE, "rope_diameter_m": bad})


@pytest.mark.parametrize(
    "field, old, fix",
    [
        (
            "ring",
            {"center": [0.2, 0.0, 0.15], "axis_angle_rad": 0.3, "inner_radius_m": 0.015},
            "angle_rad = pi/2 - axis_angle_rad",
        ),
        ("ring", {**{k: v for k, v in VALID_RING.items() if k != "centre_m"}, "center": [0.2, 0.0, 0.15]}, "centre_m"),
        ("primitive", {**VALID_PRIMITIVE, "start": [-0.05, 0.0, 0.15, 0.1]}, "hand_rotation_rad"),
        (
            "primitive",
            {**{k: v for k, v in VALID_PRIMITIVE.items() if k != "grasp_m"}, "grasp": [0.0, 0.0, 0.005]},
            "grasp_m",
        ),
    ],
)
def test_a_protocol_1_message_is_refused_with_the_fix(field, old, fix):
    body = {"cmd": "plan", "primitive": VALID_PRIMITIVE, field: old}
    with pytest.raises(ProtocolError) as info:
        parse_request(json.dumps(body).encode())
    assert info.value.code == ErrorCode.INVALID_REQUEST
    assert "protocol 1" in info.value.message and fix in info.value.message, info.value.message


def test_a_protocol_1_client_is_told_what_changed():
    with pytest.raises(ProtocolError) as info:
        parse_request(json.dumps({"cmd": "status", "v": 1}).encode())
    assert info.value.code == ErrorCode.VERSION_MISMATCH
    assert "theta" in info.value.message and "hand_rotation_rad" in info.value.message


@pytest.mark.parametrize(
    "raw, code",
    [
        (b"\xff\xfe", "malformed"),
        ("{not json", "malformed"),
        ("[1, 2]", "malformed"),
        ("[" * 5000 + "]" * 5000, "malformed"),
        ({"cmd": 5}, "invalid_request"),
        ({}, "invalid_request"),
        ({"cmd": "dance"}, "unknown_command"),
        ({"cmd": "status", "extra": 1}, "invalid_request"),
        ({"cmd": "status", "v": PROTOCOL_VERSION + 1}, "version_mismatch"),
        ({"cmd": "execute"}, "invalid_request"),
        ({"cmd": "execute", "plan_id": 3}, "invalid_request"),
        ({"cmd": "plan_joints", "q": [0.0] * 6}, "invalid_request"),
        ({"cmd": "plan_joints", "q": [0.0] * 6 + [True]}, "invalid_request"),
        ('{"cmd": "plan_joints", "q": [0, 0, 0, NaN, 0, 0, 0]}', "not_finite"),
        ('{"cmd": "plan_joints", "q": [0, 0, 0, 1e999, 0, 0, 0]}', "not_finite"),
        ('{"cmd": "plan_joints", "q": [0, 0, 0, -Infinity, 0, 0, 0]}', "not_finite"),
        ({"cmd": "plan", "primitive": {**VALID_PRIMITIVE, "lift_height_m": -1}}, "invalid_request"),
        ({"cmd": "plan", "primitive": {**VALID_PRIMITIVE, "T_base_sim": [[1, 0, 0]]}}, "invalid_request"),
        ({"cmd": "plan", "primitive": VALID_PRIMITIVE, "speed_scale": 0.0}, "invalid_request"),
        ({"cmd": "gripper", "action": "explode"}, "invalid_request"),
        ({"cmd": "status", "token": "x" * 1000}, "invalid_request"),
    ],
)
def test_invalid_requests_get_their_codes(raw, code):
    assert code_of(raw) == code


def test_oversized_requests_are_refused():
    raw = json.dumps({"cmd": "status", "id": "x" * MAX_REQUEST_BYTES}).encode()
    assert code_of(raw) == "too_large"


def test_replies_never_carry_nan():
    with pytest.raises(ValueError):
        encode({"x": float("nan")})


def test_protocol_md_documents_every_command_and_error_code():
    text = PROTOCOL_MD.read_text()
    documented = set(re.findall(r"^### `(\w+)`", text, re.M))
    assert documented == set(COMMANDS)
    codes = set(re.findall(r"^\| `(\w+)` \|", text, re.M))
    assert {c.value for c in ErrorCode} <= codes
    assert f"(version {PROTOCOL_VERSION})" in text
    for field in (
        "grasp_m",
        "lift_height_m",
        "start",
        "end",
        "position_m",
        "hand_rotation_rad",
        "T_base_sim",
        "centre_m",
        "angle_rad",
        "inner_radius_m",
        "outer_radius_m",
        "depth_m",
        "speed_scale",
        "sample_dt",
        "plan_id",
        "width_m",
    ):
        assert f"`{field}`" in text or f".{field}`" in text, field


def vector_of(primitive: dict, key: str) -> list:
    """The numbers of a primitive's field: the grasp point, or a pose's position."""
    return primitive[key] if key == "grasp_m" else primitive[key]["position_m"]


def random_invalid_message(rng: random.Random) -> bytes:
    """A request that is wrong in at least one way (so none of them may change anything)."""
    kind = rng.randrange(10)
    if kind == 0:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
    if kind == 1:
        return json.dumps(rng.choice([1, "plan", None, [], [1, {"cmd": "stop"}], 2.5])).encode()
    if kind == 2:
        return json.dumps({"cmd": "".join(rng.choice("abcxyz_") for _ in range(8))}).encode()
    if kind == 3:
        return b'{"cmd": "stop", "pad": "' + b"x" * (MAX_REQUEST_BYTES + 10) + b'"}'
    if kind == 4:  # a motion command with an unknown field
        cmd = rng.choice(["stop", "recover", "home", "gripper", "execute"])
        return json.dumps({"cmd": cmd, "action": "open", "plan_id": "p1", f"x{rng.randrange(99)}": 1}).encode()
    if kind == 5:  # a primitive with one number replaced by garbage
        prim = json.loads(json.dumps(VALID_PRIMITIVE))
        vector = vector_of(prim, rng.choice(["grasp_m", "start", "end"]))
        vector[rng.randrange(len(vector))] = rng.choice(["NaN", "Infinity", "1e999", '"a"', "null", "true", "[]", "{}"])
        text = json.dumps({"cmd": "plan", "primitive": prim})
        return re.sub(r'"(NaN|Infinity|1e999|\\"a\\"|null|true|\[\]|\{\})"', r"\1", text).encode()
    if kind == 6:  # wrong vector lengths
        prim = json.loads(json.dumps(VALID_PRIMITIVE))
        vector = vector_of(prim, rng.choice(["grasp_m", "start", "end"]))
        vector[:] = [0.1] * rng.choice([0, 1, 2, 5, 9])
        return json.dumps({"cmd": "plan", "primitive": prim}).encode()
    if kind == 7:  # a missing required field
        prim = dict(VALID_PRIMITIVE)
        del prim[rng.choice(list(prim))]
        return json.dumps({"cmd": "plan", "primitive": prim}).encode()
    if kind == 8:  # truncated JSON
        text = json.dumps({"cmd": "plan", "primitive": VALID_PRIMITIVE})
        return text[: rng.randrange(1, len(text) - 1)].encode()
    q = [rng.uniform(-1, 1) for _ in range(7)]
    q[rng.randrange(7)] = rng.choice(["x", None, [1.0], {"a": 1}, True])
    return json.dumps({"cmd": "plan_joints", "q": q, "v": rng.choice([1, 0, 2, "1"])}).encode()


@pytest.mark.slow
def test_fuzz_1000_bad_messages_change_nothing_then_a_primitive_runs():
    rng = random.Random(2024)
    with LocalBridge() as bridge:
        client = bridge.client()
        q_before = client.status().q
        sock = zmq.Context.instance().socket(zmq.REQ)
        sock.setsockopt(zmq.RCVTIMEO, 2000)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(bridge.endpoint)
        codes = set()
        for _ in range(1200):
            sock.send(random_invalid_message(rng))
            reply = json.loads(sock.recv())
            assert reply["ok"] is False
            assert set(reply["error"]) == {"code", "message"}
            codes.add(reply["error"]["code"])
        for n in (2, 3):  # a request is one frame
            sock.send_multipart([b'{"cmd": "stop"}'] * n)
            reply = json.loads(sock.recv())
            assert reply["ok"] is False and reply["error"]["code"] == "malformed"
        sock.close()
        assert {
            "malformed",
            "too_large",
            "unknown_command",
            "invalid_request",
            "not_finite",
            "version_mismatch",
        } <= codes

        state = client.status()
        assert state.mode == "idle" and state.motion["id"] == 0 and state.last_error is None
        np.testing.assert_array_equal(state.q, q_before)
        assert bridge.server._plans == {}

        plan = client.plan(PrimitiveMessage.from_message(VALID_PRIMITIVE), speed_scale=1.0)
        motion = client.execute(plan.plan_id)
        final = client.wait_motion(motion, timeout_s=30)
        assert final.motion["state"] == "succeeded"
        np.testing.assert_allclose(final.q, plan.q_end, atol=1e-9)
