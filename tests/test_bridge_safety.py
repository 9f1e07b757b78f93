"""Issue 13: nothing a client sends can block STOP, move the arm where it must not go, or
exhaust the bridge. Each test reproduces a request that defeated the bridge before."""

import dataclasses
import json
import resource
import subprocess
import sys
import threading
import time

import numpy as np
import pinocchio as pin
import pytest
import zmq

from workbench.bridge.backends.sim import SimBackend
from workbench.bridge.bench import (
    HEAVIEST_PRIMITIVE,
    HEAVIEST_SPEED_SCALE,
    REFERENCE_PRIMITIVE,
    STOP_MOTION_Q,
    heaviest_sample_dt,
    stop_latencies,
)
from workbench.bridge.client import BridgeClient, BridgeError, StateSubscriber
from workbench.bridge.frames import default_T_base_sim, tcp_in_sim
from workbench.bridge.kinematics import READY_Q, Kinematics, robot_spec
from workbench.bridge.local import LocalBridge, spawn_bridge
from workbench.bridge.planner import Planner, PlannerConfig
from workbench.bridge.protocol import (
    MAX_PLAN_DURATION_S,
    MAX_PREVIEW_SAMPLES,
    PROTOCOL_VERSION,
    GripperPose,
    ProtocolError,
)
from workbench.bridge.server import ServerConfig
from workbench.bridge.timing import TimedSegment


@pytest.fixture
def bridge():
    with LocalBridge() as b:
        yield b


@pytest.fixture
def client(bridge):
    with bridge.client(timeout_s=10.0) as c:
        yield c


def error_of(fn, *args, **kwargs) -> BridgeError:
    with pytest.raises(BridgeError) as info:
        fn(*args, **kwargs)
    return info.value


# --- 1. STOP never waits; plans are bounded -------------------------------------------------


def hold_plans_until_a_stop(server) -> None:
    """Each ``plan`` computes for real, then keeps the planner thread until the next STOP has been
    served: the plan is in flight throughout the STOP however fast this machine plans (the
    heaviest allowed plan took 0.1-0.2 s on a fast day, less than the trials' margins)."""
    answer = server._answer

    def held(request, *rest):
        stops = server._stops
        reply = answer(request, *rest)
        trial_plan = request.cmd == "plan" and request.args.get("sample_dt") is not None  # not the first
        deadline = time.monotonic() + 10.0
        while trial_plan and server._stops == stops and time.monotonic() < deadline:
            time.sleep(0.001)
        return reply

    server._answer = held


@pytest.mark.slow
def test_stop_during_the_heaviest_allowed_plan_is_answered_and_the_arm_rests_within_200_ms(bridge):
    hold_plans_until_a_stop(bridge.server)
    trials = stop_latencies(bridge, n=3)
    print(trials)
    assert all(t["overlapped_planning"] for t in trials)  # the plan was computing throughout
    assert max(t["stop_latency_ms"] for t in trials) < 200.0
    assert max(t["stop_reply_ms"] for t in trials) < 200.0


def _away_from_ready(client) -> np.ndarray:
    """Place the idle arm away from the ready pose, so that a home would move it."""
    q = READY_Q.copy()
    q[0] += 0.8
    q[3] += 0.3
    client.request("set_joints", q=q.tolist())
    return q


def _still_there(bridge, client, q: np.ndarray) -> None:
    """The arm did not move (its joints where they were placed, at rest) and nothing runs."""
    with client.keepalive():
        time.sleep(0.3)
    state = client.status()
    assert state.mode in ("idle", "estopped") and state.motion["state"] != "running", state.motion
    np.testing.assert_allclose(bridge.backend.arm_state().q, q, atol=1e-9)


def _hold_the_planner(server, cmd: str = "plan_joints") -> threading.Event:
    """The planner thread's ``cmd`` waits at the returned gate (set it to go on): a request
    queued behind it waits, whatever this machine's planning speed."""
    gate, answer = threading.Event(), server._answer

    def gated(request, *rest):
        if request.cmd == cmd:
            gate.wait(30.0)
        return answer(request, *rest)

    server._answer = gated
    return gate


def _until(condition) -> None:
    deadline = time.monotonic() + 20.0
    while not condition():
        assert time.monotonic() < deadline, "the bridge never reached the expected queue state"
        time.sleep(0.005)


def _home_behind_a_plan(bridge, client, stop_first: bool) -> str:
    """A plan held at the planner, a home sent behind it (after a STOP if ``stop_first``, else
    before one), then a recover while the plan is still held: the home's reply (or error code)."""
    server = bridge.server
    gate = _hold_the_planner(server)
    planner, homer = bridge.client(timeout_s=30.0), bridge.client(timeout_s=30.0)
    replies = {}

    def send(name, fn):
        try:
            replies[name] = fn()
        except BridgeError as exc:
            replies[name] = exc.code

    ahead = threading.Thread(target=send, args=("plan", lambda: planner.plan_joints(READY_Q)))
    home = threading.Thread(target=send, args=("home", homer.home))
    ahead.start()
    _until(lambda: server._in_flight >= 1)  # the plan is at the gate
    if stop_first:
        client.stop()
    home.start()
    _until(lambda: server._planning.qsize() >= 1 or "home" in replies)  # queued behind it, or refused
    if not stop_first:
        client.stop()
    assert client.recover()["mode"] == "idle"  # answered while the planner is still held
    gate.set()
    ahead.join()
    home.join()
    planner.close()
    homer.close()
    return replies["home"]


def test_a_home_sent_while_e_stopped_is_refused_and_a_recover_does_not_revive_it(bridge, client):
    """Review of session 18: a home that arrived during the e-stop waited in the planner's queue
    and moved the arm after the recover. It is refused on arrival now."""
    q = _away_from_ready(client)
    assert _home_behind_a_plan(bridge, client, stop_first=True) == "estopped"
    _still_there(bridge, client, q)


def test_a_home_queued_before_a_stop_does_not_move_the_arm_after_the_recover(bridge, client):
    """A home waiting behind a plan when STOP comes is refused at its start, even though a recover
    cleared the e-stop in between."""
    q = _away_from_ready(client)
    assert _home_behind_a_plan(bridge, client, stop_first=False) == "estopped"
    _still_there(bridge, client, q)


class _SlowRecovery(SimBackend):
    """The sim arm with a recovery as slow as franky's ``recover_from_errors`` can be."""

    def _recover(self):
        time.sleep(1.5)
        super()._recover()


def test_stop_is_answered_during_a_slow_recovery_and_stays_latched():
    """Review of session 18: recover ran on the request thread, so a STOP during a real arm's
    recovery waited for it (the page's STOP gives up after 1 s). The recovery has its own thread."""
    kin = Kinematics(robot_spec("panda"))
    with LocalBridge(backend=_SlowRecovery(kin.limits)) as bridge:
        with bridge.client(timeout_s=10.0) as client:
            client.stop()
            replies = {}
            recovery = threading.Thread(
                target=lambda: replies.setdefault("recover", bridge.client(timeout_s=10.0).recover())
            )
            recovery.start()
            time.sleep(0.2)  # the recovery is under way
            t0 = time.monotonic()
            with bridge.client(timeout_s=1.0) as page:  # the page's STOP: a fresh client, 1 s
                assert page.stop()["estopped"] is True
            assert time.monotonic() - t0 < 0.2
            recovery.join()
            assert replies["recover"]["mode"] == "estopped"  # the STOP during it stays latched
            assert error_of(client.home).code == "estopped"


def test_nothing_starts_a_motion_while_the_arm_recovers():
    kin = Kinematics(robot_spec("panda"))
    with LocalBridge(backend=_SlowRecovery(kin.limits)) as bridge:
        with bridge.client(timeout_s=10.0) as client:
            q = _away_from_ready(client)
            recovery = threading.Thread(target=lambda: bridge.client(timeout_s=10.0).recover())
            recovery.start()
            time.sleep(0.2)
            err = error_of(client.home)
            assert err.code == "busy" and "recovery" in str(err)
            recovery.join()
            _still_there(bridge, client, q)


def test_a_plan_longer_than_the_duration_bound_is_refused_before_it_is_sampled(client):
    """The issue's request: a 7,259 s plan took 16 s and 0.85 GB to compute."""
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.monotonic()
    err = error_of(
        client.request, "plan_joints", q=[0.8, -0.5, 0, -2.2, 0, 1.7, 0.785], speed_scale=1e-4, sample_dt=0.1
    )
    assert err.code == "plan_too_long" and f"{MAX_PLAN_DURATION_S:.0f} s" in err.message
    assert time.monotonic() - t0 < 1.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before < 50_000  # KiB


def test_a_preview_beyond_the_sample_bound_is_refused_and_nothing_is_kept(bridge, client):
    err = error_of(client.plan, REFERENCE_PRIMITIVE, speed_scale=0.05, sample_dt=0.001)
    assert err.code == "too_many_samples" and str(MAX_PREVIEW_SAMPLES) in err.message
    assert bridge.server._plans == {}


def test_planning_requests_beyond_the_queue_are_refused_as_planner_busy():
    """One plan computing, one waiting, one too many. The computing plan is held at a gate (the
    server's own queue decides the rest), so the outcome does not depend on how fast this machine
    plans: before, the three requests were sent 50 ms apart and raced the planner."""
    config = ServerConfig(port=0, state_port=0, max_pending_plans=1)
    with LocalBridge(server_config=config) as bridge:
        server = bridge.server
        gate = _hold_the_planner(server, "plan")  # the planner thread's call: the plan it took waits at the gate
        clients = [bridge.client(timeout_s=30.0) for _ in range(3)]
        heavy = {"primitive": HEAVIEST_PRIMITIVE.to_message(), "speed_scale": HEAVIEST_SPEED_SCALE, "sample_dt": 0.1}
        replies = [None] * 3

        def send(i):
            try:
                replies[i] = clients[i].request("plan", **heavy)["ok"]
            except BridgeError as exc:
                replies[i] = exc.code

        threads = [threading.Thread(target=send, args=(i,)) for i in range(3)]
        threads[0].start()
        _until(lambda: server._in_flight == 1 and server._planning.qsize() == 0)  # taken by the planner
        threads[1].start()
        _until(lambda: server._planning.qsize() == 1)  # waiting
        threads[2].start()
        threads[2].join(timeout=20.0)
        assert replies[2] == "planner_busy"  # refused at once, while the others still wait
        gate.set()
        for t in threads[:2]:
            t.join()
        assert replies[:2] == [True, True]
        for c in clients:
            c.close()


def test_the_oldest_plans_are_forgotten_beyond_the_stored_sample_bound():
    config = ServerConfig(port=0, state_port=0, max_stored_samples=6_000)
    with LocalBridge(server_config=config) as bridge, bridge.client() as client:
        first, second, third = (client.plan_joints(STOP_MOTION_Q) for _ in range(3))
        kept = bridge.server._plans  # about 2,900 samples each: two fit
        assert first.plan_id not in kept and {second.plan_id, third.plan_id} <= set(kept)
        assert sum(len(s.q) for p in kept.values() for s in p.segments) <= 6_000
        assert error_of(client.execute, first.plan_id).code == "no_such_plan"


# --- 2. The whole path stays in the workspace ------------------------------------------------


def test_a_joint_motion_whose_path_leaves_the_box_is_refused_at_its_first_offending_time():
    """The issue's two configurations: both TCPs are inside the box, the motion between them
    swings the TCP to x = -0.761, y = 0.875 m."""
    inside = np.array([-2.599, -1.153, -2.574, -0.582, 1.559, 3.552, -0.36])
    kin = Kinematics(robot_spec("panda"))
    with LocalBridge(backend=SimBackend(kin.limits, q_initial=inside)) as bridge, bridge.client() as client:
        target = [2.251, 1.001, -1.574, -2.711, -1.955, 2.262, -1.109]
        lo, hi = (np.array(v) for v in (client.hello()["workspace_min_m"], client.hello()["workspace_max_m"]))
        for q in (inside, target):
            assert np.all((kin.fk(q).translation >= lo) & (kin.fk(q).translation <= hi))
        err = error_of(client.plan_joints, target)
        assert err.code == "out_of_workspace"
        assert "leaves the workspace box at t = " in err.message
        assert client.status().motion["id"] == 0 and bridge.server._plans == {}


# --- 3. The client does not move the world ---------------------------------------------------


def test_a_request_cannot_move_the_table(client):
    lowered = default_T_base_sim()
    lowered[2, 3] -= 0.5
    below_table = dataclasses.replace(
        REFERENCE_PRIMITIVE, end=GripperPose((0.05, 0.0, -0.48), 0.2), T_base_sim=tuple(map(tuple, lowered))
    )
    err = error_of(client.plan, below_table)
    assert err.code == "invalid_request" and "cell" in err.message
    repeated = dataclasses.replace(REFERENCE_PRIMITIVE, T_base_sim=tuple(map(tuple, default_T_base_sim())))
    client.plan(repeated)  # repeating it is fine


def test_a_grasp_below_the_table_top_is_refused(client):
    err = error_of(client.plan, dataclasses.replace(REFERENCE_PRIMITIVE, grasp_m=(0.0, 0.0, -0.02)))
    assert err.code == "collision" and "below the table top" in err.message


def test_the_fingers_are_checked_against_the_table(bridge, client):
    """Joint 7 turns the hand about its axis: with the TCP just above the table, only the
    finger pads reach into it."""
    planner = bridge.planner
    q = bridge.kin.ik(planner.baseMsim * tcp_in_sim((0.0, 0.0, 0.004, 0.0)), READY_Q).q
    checker = planner._checker(None)
    contacts = {frozenset((c.first, c.second)) for c in checker.contacts(q)}
    assert contacts and all("table" in pair for pair in contacts)
    assert all(any("finger" in name for name in pair) for pair in contacts)
    assert error_of(client.plan_joints, q.tolist()).code == "collision"


def test_a_grasp_on_the_table_descends_to_where_the_pads_clear_it(bridge, client):
    plan = client.plan(REFERENCE_PRIMITIVE)  # grasp point 5 mm above the table
    descend = next(s for s in plan.steps if s.get("name") == "descend")
    i = np.searchsorted(plan.t, descend["t_start_s"] + descend["duration_s"] - 1e-9)
    assert plan.tcp_sim[i][2] == pytest.approx(bridge.planner.grasp_tcp_min_z_m, abs=1e-4)
    assert 0.009 < bridge.planner.grasp_tcp_min_z_m < 0.012


# --- 4. Planning during a motion does not stop it --------------------------------------------


@pytest.mark.slow
def test_a_slow_plan_during_a_motion_does_not_lose_the_heartbeat(bridge, client):
    """The bridge's rule: a client waiting for a plan is not silent; its silence starts when the
    reply is sent. The plan goes over a raw socket and status follows the reply's bytes at once,
    so the client's own decoding of the large reply (tens of ms, more than the 100 ms timeout
    on a loaded 2-core CI machine) is not counted as the bridge's doing."""
    duration_s = client.plan(HEAVIEST_PRIMITIVE, speed_scale=HEAVIEST_SPEED_SCALE).duration_s
    answer = bridge.server._answer

    def slow(request, *rest):  # at least four heartbeat timeouts, however fast this machine plans
        t0 = time.monotonic()
        reply = answer(request, *rest)
        if request.id == "slow":
            time.sleep(max(0.0, 4 * bridge.server.config.heartbeat_timeout_s - (time.monotonic() - t0)))
        return reply

    bridge.server._answer = slow
    motion = client.plan_joints(STOP_MOTION_Q, speed_scale=0.1)
    motion_id = client.execute(motion.plan_id)
    raw = zmq.Context.instance().socket(zmq.REQ)
    raw.setsockopt(zmq.LINGER, 0)
    raw.setsockopt(zmq.RCVTIMEO, 20_000)
    raw.connect(bridge.endpoint)
    try:
        # Its preview at just under the sample bound (about 10,000 samples) takes about 0.4 s on
        # an idle 2-core machine, four heartbeat timeouts; nothing else is sent meanwhile.
        plan_request = {
            "cmd": "plan",
            "v": PROTOCOL_VERSION,
            "id": "slow",
            "primitive": HEAVIEST_PRIMITIVE.to_message(),
            "speed_scale": HEAVIEST_SPEED_SCALE,
            "sample_dt": heaviest_sample_dt(duration_s),
        }
        t0 = time.monotonic()
        raw.send(json.dumps(plan_request).encode())
        plan_reply = raw.recv()
        waited_s = time.monotonic() - t0
        raw.send(json.dumps({"cmd": "status", "v": PROTOCOL_VERSION, "id": "after"}).encode())
        status_reply = json.loads(raw.recv())
    finally:
        raw.close()
    assert json.loads(plan_reply)["ok"]
    assert waited_s > 2 * bridge.server.config.heartbeat_timeout_s
    state = status_reply["state"]
    assert state["motion"]["id"] == motion_id and state["motion"]["state"] == "running"
    assert state["last_error"] is None
    client.stop()


# --- 6. No orphaned bridge -------------------------------------------------------------------


@pytest.mark.slow
def test_a_bridge_whose_parent_is_killed_stops_and_exits():
    parent = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import time; from workbench.bridge.local import spawn_bridge\n"
            "b = spawn_bridge(['--port', '0', '--state-port', '0'])\n"
            "print(b.process.pid, b.endpoint, flush=True); time.sleep(600)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    pid, endpoint = parent.stdout.readline().split()
    pid = int(pid)
    with BridgeClient(endpoint, timeout_s=2.0) as c:
        assert c.hello()["backend"] == "sim"
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and _running(pid):
        time.sleep(0.05)
    assert not _running(pid), "the bridge outlived its killed parent"


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


# --- 7-9. Protocol and resources -------------------------------------------------------------


@pytest.mark.slow
def test_oversized_frames_are_dropped_at_the_socket_and_others_are_served():
    bridge = spawn_bridge(["--port", "0", "--state-port", "0"])
    try:
        rss_before = _rss_peak_kib(bridge.process.pid)
        ctx = zmq.Context.instance()
        frame = b"x" * (100 * 1024 * 1024)
        senders = []
        for _ in range(10):
            s = ctx.socket(zmq.DEALER)
            s.setsockopt(zmq.LINGER, 0)
            s.connect(bridge.endpoint)
            s.send_multipart([b"", frame], copy=False)
            senders.append(s)
        with BridgeClient(bridge.endpoint, timeout_s=2.0) as c:
            t0 = time.monotonic()
            for _ in range(20):
                c.status()
            assert (time.monotonic() - t0) / 20 < 0.05
        time.sleep(1.0)
        grown_mib = (_rss_peak_kib(bridge.process.pid) - rss_before) / 1024
        print(f"bridge peak RSS grew by {grown_mib:.0f} MiB under 10 x 100 MB frames")
        assert grown_mib < 100
        for s in senders:
            s.close()
    finally:
        bridge.stop()


def _rss_peak_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM"))


@pytest.mark.parametrize(
    "raw",
    [
        b'{"cmd": "plan_joints", "q": [1' + b"0" * 400 + b", 0, 0, 0, 0, 0, 0]}",
        b'{"cmd": "status", "token": "\\ud800"}',
        b'{"cmd": "status", "id": "\\udfff"}',
        b'{"cmd": "stop", "cmd": "hello"}',
        b'{"cmd": "plan", "primitive": {"grasp_m": [0, 0, 0], "grasp_m": [1, 1, 1]}}',
    ],
)
def test_huge_integers_lone_surrogates_and_duplicate_keys_are_malformed(raw):
    config = ServerConfig(port=0, state_port=0, token="s3cret")
    with LocalBridge(server_config=config) as bridge, bridge.client() as client:
        reply = client.send_raw(raw)
        assert reply["ok"] is False and reply["error"]["code"] == "malformed", reply


def test_the_state_stream_needs_the_token_when_the_bridge_has_one():
    config = ServerConfig(port=0, state_port=0, token="s3cret")
    with LocalBridge(server_config=config) as bridge:
        with (
            StateSubscriber(bridge.state_endpoint) as anyone,
            StateSubscriber(bridge.state_endpoint, token="wrong") as guesser,
            StateSubscriber(bridge.state_endpoint, token="s3cret") as holder,
        ):
            assert holder.recv(timeout_s=3.0) is not None
            assert anyone.recv(timeout_s=0.5) is None
            assert guesser.recv(timeout_s=0.5) is None


# --- The fuzz of the issue -------------------------------------------------------------------


def _fuzz_message(rng: np.random.Generator, plan_ids: list[str]) -> bytes:
    kind = rng.integers(12)
    if kind == 0:
        return bytes(rng.integers(0, 256, rng.integers(1, 100)).astype(np.uint8))
    if kind == 1:
        return b'{"cmd": "plan_joints", "q": [1' + b"0" * int(rng.integers(300, 500)) + b"]}"
    if kind == 2:
        return json.dumps({"cmd": "status", "token": "\ud800"}).encode()  # ascii escape
    if kind == 3:
        return b'{"cmd": "heartbeat", "cmd": "home"}'
    if kind == 4:
        return json.dumps(
            {
                "cmd": rng.choice(["execute", "gripper", "home"]),
                "plan_id": rng.choice(plan_ids or ["p1"]),
                "action": "open",
            }
        ).encode()
    if kind == 5:  # a valid primitive plan, sometimes with a wrong cell or an awful speed
        msg = {"cmd": "plan", "primitive": REFERENCE_PRIMITIVE.to_message()}
        if rng.random() < 0.3:
            msg["speed_scale"] = float(rng.choice([1e-4, 1e-3]))
        if rng.random() < 0.3:
            T = default_T_base_sim()
            T[2, 3] = -0.5
            msg["primitive"]["T_base_sim"] = T.tolist()
        return json.dumps(msg).encode() if rng.random() < 0.1 else b'{"cmd": "hello"}'
    if kind == 6:
        return (
            json.dumps(
                {
                    "cmd": "plan_joints",
                    "q": (READY_Q + rng.normal(0, 0.3, 7)).tolist(),
                    "speed_scale": float(rng.choice([1.0, 1e-4])),
                }
            ).encode()
            if rng.random() < 0.1
            else b'{"cmd": "status"}'
        )
    if kind == 7:
        return json.dumps({"cmd": "status", "v": int(rng.integers(0, 3))}).encode()
    if kind == 8:
        return b'{"cmd": "plan", "primitive": {"grasp_m": [NaN, 0, 0]}}'
    if kind == 9:
        return b"[" * int(rng.integers(1, 20000))
    if kind == 10:
        return json.dumps({"cmd": "recover"}).encode()
    return json.dumps({"cmd": rng.choice(["hello", "status", "heartbeat"])}).encode()


@pytest.mark.slow
def test_fuzz_5000_mixed_messages_from_four_clients_during_a_motion(bridge):
    with bridge.client(timeout_s=10.0) as control:
        motion = control.plan_joints(STOP_MOTION_Q, speed_scale=0.02)
        assert motion.duration_s > 20.0
        motion_id = control.execute(motion.plan_id)
        rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        codes: dict[str, int] = {}
        answered = [0] * 4
        plan_ids: list[str] = []
        lock = threading.Lock()

        def fuzz(worker: int) -> None:
            rng = np.random.default_rng(worker)
            sock = zmq.Context.instance().socket(zmq.REQ)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.RCVTIMEO, 10_000)
            sock.connect(bridge.endpoint)
            for _ in range(1250):
                sock.send(_fuzz_message(rng, plan_ids))
                reply = json.loads(sock.recv())
                answered[worker] += 1
                with lock:
                    code = reply["error"]["code"] if not reply["ok"] else "ok"
                    codes[code] = codes.get(code, 0) + 1
                    if reply["ok"] and "plan_id" in reply:
                        plan_ids.append(reply["plan_id"])
            sock.close()

        workers = [threading.Thread(target=fuzz, args=(i,)) for i in range(4)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        state = control.status()
        grown_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before
        print(f"fuzz: {sum(answered)} answered, codes {codes}, peak RSS +{grown_kib / 1024:.0f} MiB")
        assert answered == [1250] * 4
        assert "internal" not in codes
        assert {"malformed", "ok", "busy", "plan_too_long", "invalid_request"} <= set(codes)
        assert state.motion["id"] == motion_id and state.motion["state"] == "running"
        assert state.last_error is None
        assert grown_kib < 100 * 1024
        control.stop()


def test_the_screened_workspace_check_finds_the_first_offending_sample_exactly():
    """The check screens every 16th sample and checks every sample near a face: it must report
    the same first offending sample as forward kinematics of every sample would."""
    kin = Kinematics(robot_spec("panda"))
    rng = np.random.default_rng(1)
    refused = 0
    for _ in range(60):
        lo, hi = rng.uniform(-0.9, 0.2, 3), rng.uniform(0.3, 1.0, 3)
        planner = Planner(kin, PlannerConfig(workspace_min_m=tuple(lo), workspace_max_m=tuple(hi)))
        a, b = rng.uniform(kin.limits.q_min, kin.limits.q_max, (2, 7))
        q = a + (b - a) * np.linspace(0.0, 1.0, int(rng.integers(2, 3000)))[:, None] ** 2
        p = kin.frame_positions(q, planner._box_frames)
        grown = np.array([0.1] * (len(planner._box_frames) - 1) + [0.0])[:, None]  # TCP last
        outside = np.flatnonzero(np.any((p < lo - grown) | (p > hi + grown), axis=(1, 2)))
        try:
            planner._check_path_in_workspace(TimedSegment("s", 0.001, q, np.zeros_like(q)))
            first = None
        except ProtocolError as exc:
            assert exc.code.value == "out_of_workspace"
            first = round(float(exc.message.split("t = ")[1].split()[0]) / 0.001)
            refused += 1
        assert first == (outside[0] if len(outside) else None)
    assert 10 < refused < 60  # both outcomes were exercised


def test_vectorised_forward_kinematics_is_pinocchios():
    kin = Kinematics(robot_spec("fr3"))
    frames = Planner(kin)._box_frames
    qs = np.random.default_rng(0).uniform(kin.limits.q_min, kin.limits.q_max, (50, 7))
    p = kin.frame_positions(qs, frames)
    data = kin.model.createData()
    for q, row in zip(qs, p):
        pin.framesForwardKinematics(kin.model, data, q)
        np.testing.assert_allclose(row, [data.oMf[f].translation for f in frames], atol=1e-12)
