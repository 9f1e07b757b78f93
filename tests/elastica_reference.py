"""The heavy elastica, solved independently of the simulator: the physicist's reference.

A rod of length L clamped at s = 0 with its tangent tilted theta0 below the horizontal hangs under
its own weight. With theta(s) the downward tangent angle,

    EI theta''(s) = -rho g (L - s) cos theta(s),   theta(0) = theta0,   theta'(L) = 0,

and x(s) = int cos theta, z(s) = -int sin theta. In units of L and with q = rho g L^3 / EI the
equation is theta'' = -q (1 - s) cos theta; large q is a boundary layer at the clamp, so the
solution is continued from a small load upwards.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import cumulative_trapezoid, solve_bvp


def heavy_elastica(load: float, theta0_rad: float = 0.0, nodes: int = 4001):
    """Return (s, x, z) in units of the rod length for dimensionless load q = rho g L^3 / EI."""
    s = np.linspace(0.0, 1.0, nodes)
    # cluster nodes at the clamp where the boundary layer of width ~ q^(-1/2) lives
    s = 1.0 - (1.0 - s) ** 1.0 if load < 100 else np.sinh(6.0 * s) / np.sinh(6.0)
    guess = np.vstack([np.full_like(s, theta0_rad), np.zeros_like(s)])
    for q in np.geomspace(min(load, 0.1), load, num=max(2, int(np.log10(max(load, 0.1) / 0.1) * 4) + 1)):

        def rhs(t, y, q=q):
            return np.vstack([y[1], -q * (1.0 - t) * np.cos(y[0])])

        def bc(ya, yb):
            return np.array([ya[0] - theta0_rad, yb[1]])

        sol = solve_bvp(rhs, bc, s, guess, tol=1e-8, max_nodes=200000)
        if not sol.success:
            raise RuntimeError(f"heavy elastica did not converge at q = {q:g}: {sol.message}")
        guess = sol.sol(s)
    fine = np.linspace(0.0, 1.0, 20001)
    theta = sol.sol(fine)[0]
    x = cumulative_trapezoid(np.cos(theta), fine, initial=0.0)
    z = -cumulative_trapezoid(np.sin(theta), fine, initial=0.0)
    return fine, x, z


def elastica_points(load: float, length_m: float, arc_lengths_m: np.ndarray, theta0_rad: float = 0.0):
    """[x, z] [m] of the reference at the given arc lengths from the clamp."""
    s, x, z = heavy_elastica(load, theta0_rad)
    t = np.asarray(arc_lengths_m) / length_m
    return np.stack([np.interp(t, s, x), np.interp(t, s, z)], axis=-1) * length_m
