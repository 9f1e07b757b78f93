"""The state stream's ``t_state`` (PROTOCOL.md, State messages): the time at which the reported
joints were the arm's, so that a consumer that replays the executed motion (``dlo trial``'s rope,
``workbench.trial.run.clamp_trajectory``) follows the arm's timeline, not the publisher's. Under
load the publisher reads the arm late; before ``t_state`` a trial's outcome changed with the
machine's load (session 14: a medium nylon at 90 degrees inserted on one run and missed on another)."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from workbench.bridge.backends.sim import SimBackend
from workbench.bridge.kinematics import PANDA_LIMITS, READY_Q
from workbench.bridge.timing import TimedSegment
from workbench.trial.run import Recording, clamp_trajectory


def _ramp(name, q0, q1, n, dt):
    q = np.linspace(q0, q1, n)
    return TimedSegment(name, dt, q, np.gradient(q, dt, axis=0))


def test_the_sim_arms_samples_lie_on_the_plans_timeline_across_segments_and_stalls():
    """Each sample's (t_s, q) is a point of the plan: q is the sample ``round((t_s - t0) / dt)`` of
    the two segments laid end to end, with no gap at their junction, however late the reader."""
    dt, n = 0.004, 60
    q0 = np.asarray(READY_Q, dtype=float)
    q1, q2 = q0 + 0.05, q0 + 0.10
    a, b = _ramp("lift", q0, q1, n, dt), _ramp("transfer", q1, q2, n, dt)
    timeline = np.concatenate([a.q, b.q[1:]])
    backend = SimBackend(PANDA_LIMITS)
    samples, rng = [], np.random.default_rng(0)
    backend.execute([a, b])
    while backend.busy:
        s = backend.arm_state()
        samples.append((s.t_s, s.q))
        time.sleep(float(rng.choice([0.0005, 0.003, 0.02])))  # a reader that stalls now and then
    place = [int(np.argmin(np.linalg.norm(timeline - q, axis=1))) for _, q in samples]
    # at the ends the arm rests, and a resting arm is stamped when it is read
    moving = [s for s, i in zip(samples, place) if 0 < i < len(timeline) - 1]
    k = np.array([i for i in place if 0 < i < len(timeline) - 1])
    assert len(moving) > 20
    assert np.allclose([np.abs(timeline[i] - q).max() for i, (_, q) in zip(k, moving)], 0.0, atol=1e-12)
    t = np.array([t for t, _ in moving])
    t0 = t[0] - k[0] * dt
    # 1e-5 s: rounding at 1.7e9 s is 0.24 us; a gap at the junction is at least a tick (1 ms)
    assert np.abs((t - t0) - k * dt).max() < 1e-5, "a sample's time is not its place on the plan"
    assert k.max() > n and k.min() < n - 1  # both segments were sampled
    assert t.max() <= time.time()


def test_the_rope_replays_the_arm_times_not_the_publishers():
    """A recording whose publish times lag by up to 30 ms (a loaded machine), with repeated samples
    (the publisher read the arm twice between its ticks) and samples older than the one before
    them, gives the clamp trajectory of the exact samples."""
    dt = 0.01

    def pose(t):
        return np.array([0.1 * t, 0.0, 0.05 + 0.02 * t + 0.01 * np.sin(3 * t), 0.3 * t])

    rng = np.random.default_rng(1)
    exact, published = Recording(), Recording()
    for k, t in enumerate(np.arange(0.0, 2.0, dt)):
        motion = {"step": "lift" if t < 1.0 else "insert", "id": 3}
        exact.add(SimpleNamespace(raw={"t": 1e9 + t}, tcp_sim=pose(t), motion=motion))
        late = [t] * (2 if k % 7 == 0 else 1) + ([t - 1.5 * dt, t - 0.5 * dt] if k % 13 == 6 else [])
        for t_arm in late:
            raw = {"t": 1e9 + t + rng.uniform(0.0, 0.03), "t_state": 1e9 + t_arm}
            published.add(SimpleNamespace(raw=raw, tcp_sim=pose(t_arm), motion=motion))
    particle = pose(0.0)[:3] - np.array([0.0, 0.0, 0.008])
    want, rate = clamp_trajectory(exact, particle, 1 / 60)
    got, rate_got = clamp_trajectory(published, particle, 1 / 60)
    assert got.shape == want.shape and np.allclose(got, want, atol=1e-12)
    assert abs(rate_got - rate) < 1e-6  # a repeated sample is not a sample


def test_an_arm_at_rest_is_stamped_when_it_is_read():
    """After a motion (and before any) the state is the arm's now, not the last sample's time."""
    dt = 0.004
    q0 = np.asarray(READY_Q, dtype=float)
    backend = SimBackend(PANDA_LIMITS)
    assert abs(backend.arm_state().t_s - time.time()) < 0.05
    backend.execute([_ramp("lift", q0, q0 + 0.02, 20, dt)])
    backend.wait(5.0)
    time.sleep(0.3)
    assert abs(backend.arm_state().t_s - time.time()) < 0.05
