"""Time parameterisation of a joint path within velocity, acceleration and jerk limits.

A segment's joint waypoints (IK solutions along a Cartesian line, or two joint targets) are
joined into a C2 path q(s), s in [0, 1], by a natural cubic spline over chord length, and
traversed with the quintic time scaling s = sigma(t / T), sigma(tau) = 10 tau^3 - 15 tau^4 +
6 tau^5, which starts and ends at rest (zero velocity and acceleration). With T = 1:

    v1 = q' sigma',   a1 = q'' sigma'^2 + q' sigma'',   j1 = q''' sigma'^3 + 3 q'' sigma' sigma''
         + q' sigma'''

and for duration T the velocity, acceleration and jerk are exactly v1/T, a1/T^2 and j1/T^3.
So the shortest T meeting every limit is the largest of max|v1|/v_max, sqrt(max|a1|/a_max) and
cbrt(max|j1|/j_max) over the joints, evaluated on a grid, divided by a safety factor; the
sampled result is then verified by finite differences and stretched if the grid missed a peak.

Ruckig's free version cannot do intermediate waypoints offline and toppra violates the jerk
limit at the start (RECIPES.md), which is why this is done by hand.

Pure numpy/scipy; must not import the rest of the bridge except the limits' type.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from .kinematics import JointLimits

GRID_POINTS = 1001
"""Points of the tau grid on which the limits are evaluated."""

SAFETY = 0.95
"""Fraction of each limit the sampled maxima may reach (margin for the grid's resolution)."""


class TooLong(ValueError):
    """The segment would last longer than the duration it was allowed."""

    def __init__(self, duration_s: float, max_duration_s: float):
        super().__init__(f"{duration_s:.1f} s is longer than the allowed {max_duration_s:.1f} s")
        self.duration_s = duration_s
        self.max_duration_s = max_duration_s


@dataclass(frozen=True)
class TimedSegment:
    """A rest-to-rest joint trajectory sampled every ``dt`` seconds."""

    name: str
    dt: float
    """Sample period [s]."""
    q: np.ndarray
    """Joint positions, shape (N, 7) [rad]; N >= 1, first and last rows are the endpoints."""
    dq: np.ndarray
    """Joint velocities, shape (N, 7) [rad/s]."""

    @property
    def duration_s(self) -> float:
        return (len(self.q) - 1) * self.dt


def _sigma_derivatives(tau: np.ndarray) -> tuple[np.ndarray, ...]:
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    s1 = 30 * tau**2 * (1 - tau) ** 2
    s2 = 60 * tau * (1 - tau) * (1 - 2 * tau)
    s3 = 60 - 360 * tau + 360 * tau**2
    return s, s1, s2, s3


def _path(waypoints: np.ndarray) -> tuple[CubicSpline, float]:
    steps = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    keep = np.concatenate([[True], steps > 1e-12])
    waypoints, steps = waypoints[keep], steps[steps > 1e-12]
    length = float(steps.sum())
    if len(waypoints) < 2:
        return CubicSpline([0.0, 1.0], np.vstack([waypoints[0], waypoints[0]])), 0.0
    u = np.concatenate([[0.0], np.cumsum(steps)]) / length
    return CubicSpline(u, waypoints, bc_type="natural"), length


def time_segment(
    name: str,
    waypoints: np.ndarray,
    limits: JointLimits,
    dt: float = 0.001,
    max_duration_s: float = math.inf,
) -> TimedSegment:
    """The shortest quintic-scaled traversal of the waypoints (shape (M, 7)) within limits.

    Raises :class:`TooLong` before sampling anything when it would last over ``max_duration_s``
    (a very slow plan would otherwise take its samples' memory and time first)."""
    waypoints = np.asarray(waypoints, dtype=float)
    path, length = _path(waypoints)
    if length == 0.0:
        return TimedSegment(name, dt, waypoints[:1].copy(), np.zeros((1, waypoints.shape[1])))

    tau = np.linspace(0.0, 1.0, GRID_POINTS)
    s, s1, s2, s3 = (x[:, None] for x in _sigma_derivatives(tau))
    p1, p2, p3 = path(s[:, 0], 1), path(s[:, 0], 2), path(s[:, 0], 3)
    v1 = p1 * s1
    a1 = p2 * s1**2 + p1 * s2
    j1 = p3 * s1**3 + 3 * p2 * s1 * s2 + p1 * s3
    duration = max(
        float(np.max(np.abs(v1).max(axis=0) / (SAFETY * limits.v_max))),
        math.sqrt(float(np.max(np.abs(a1).max(axis=0) / (SAFETY * limits.a_max)))),
        math.cbrt(float(np.max(np.abs(j1).max(axis=0) / (SAFETY * limits.j_max)))),
    )
    while True:
        if duration > max_duration_s:
            raise TooLong(duration, max_duration_s)
        # Round up to whole samples: a longer duration only lowers every derivative.
        n = max(2, math.ceil(duration / dt - 1e-9))
        duration = n * dt
        tau = np.arange(n + 1) / n
        s, s1, _, _ = _sigma_derivatives(tau)
        q = path(s)
        dq = path(s, 1) * (s1 / duration)[:, None]
        q[0], q[-1] = waypoints[0], waypoints[-1]
        # The grid can miss a narrow peak: verify the samples themselves and stretch if needed.
        excess = _limit_excess(q, dt, limits)
        if excess <= 1.0:
            return TimedSegment(name, dt, q, dq)
        duration *= 1.02 * excess


def _limit_excess(q: np.ndarray, dt: float, limits: JointLimits) -> float:
    """Factor by which the duration must grow for the samples to meet every limit (<= 1: ok)."""
    if len(q) < 4:
        return 0.0
    v, a, j = finite_difference_derivatives(q, dt)
    return max(
        float(np.max(np.abs(v).max(axis=0) / limits.v_max)),
        math.sqrt(float(np.max(np.abs(a).max(axis=0) / limits.a_max))),
        math.cbrt(float(np.max(np.abs(j).max(axis=0) / limits.j_max))),
    )


def finite_difference_derivatives(q: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    """Velocity, acceleration and jerk of a sampled trajectory by finite differences."""
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    return v, a, j
