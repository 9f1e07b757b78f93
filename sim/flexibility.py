"""Flexibility f of a held rope: the paper's equations (1) (projection) and (2) (discrete curvature).

Imports numpy only: no torch, no models/, no workbench/.

Conventions (the paper leaves them open; everything in sim/ and models/ uses these):

* Indices are 0-based in code. The paper's 1-based particle ``p_k`` is ``points[k - 1]``; its
  grasp index ``i_p`` (1-based) is ``grasp_index = i_p - 1``. Equation (2) reads particles
  ``i_p, i_p + 1, i_p + 3``; here that is ``grasp_index, grasp_index + 1, grasp_index + 3``, i.e.
  the curvature is taken on the side of the grasp with the larger indices.
* Gripper plane (equation (1)): the vertical plane with unit normal ``normal`` (the clamp's
  plane, +y for ``sim.statics``). ``x_proj = (n x u) . p`` and ``y_proj = u . p``, where ``u`` is
  the in-plane vertical axis. The paper prints ``u = z_hat = [0, 0, -1]``; with the leading minus of
  equation (2) that would make every rope sagging under gravity negative, contradicting the paper's
  own remark that negative f marks a very stiff DLO (its SoftGym world is y-up). We therefore take
  ``u = [0, 0, +1]`` (world z up): with ``normal = +y`` this gives ``x_proj = world x`` and
  ``y_proj = world z``, the same [x, z] frame as ``sim.statics.clamp_plane_points``.
* Sign: a rope that bends downward away from the grasp (sags) has f > 0; a rope that bends upward
  has f < 0; a straight rope has f = 0, whichever way it points. The sign of f does not depend on
  whether the rope runs towards +x or -x (both the slope difference and ``x_{i+1} - x_i`` flip).
* Magnitude: equation (2) divides a slope change that spans 1.5 segments (midpoints of the chords
  (i, i+1) and (i+1, i+3)) by one segment's run ``x_{i+1} - x_i``, so on a circular arc of radius
  R sampled finely it gives |f| -> 1.5 / R, not 1 / R. We keep equation (2) verbatim (the labels
  must be the paper's f); f is still proportional to curvature at the grasp.
* Units: points in metres, f in 1/m. A vertical chord (``x_a == x_b``) makes f non-finite; callers
  that need a finite value must check ``np.isfinite``.
"""

from __future__ import annotations

import numpy as np

UP = np.array([0.0, 0.0, 1.0])
"""In-plane vertical axis u of equation (1) (world z up; see the module docstring for the sign)."""
CLAMP_PLANE_NORMAL = np.array([0.0, 1.0, 0.0])
"""Normal of the gripper plane used by ``sim.statics`` (the world x-z plane)."""


def project_to_gripper_plane(
    points_m: np.ndarray, normal=CLAMP_PLANE_NORMAL, origin_m: np.ndarray | None = None
) -> np.ndarray:
    """Equation (1): world points (..., n, 3) [m] -> gripper-plane [x_proj, y_proj] (..., n, 2) [m].

    ``normal`` must be horizontal (the paper's ``[x_n, y_n, 0]``); it is normalised here.
    ``origin_m`` (..., 3) is subtracted first when given (e.g. the grasped particle).
    """
    p = np.asarray(points_m, dtype=float)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., n, 3), got {p.shape}")
    n = np.asarray(normal, dtype=float)
    if n.shape != (3,) or abs(n[2]) > 1e-9 or np.linalg.norm(n) == 0:
        raise ValueError(f"gripper-plane normal must be a non-zero horizontal 3-vector, got {normal!r}")
    n = n / np.linalg.norm(n)
    if origin_m is not None:
        p = p - np.asarray(origin_m, dtype=float)[..., None, :]
    rows = np.stack([np.cross(n, UP), UP])  # rows 1 and 3 of eq. (1)'s rotation
    return p @ rows.T


def _slope(x: np.ndarray, y: np.ndarray, a: int, b: int) -> np.ndarray:
    """(Delta y / Delta x)(a, b) of equation (2)."""
    return (y[..., a] - y[..., b]) / (x[..., a] - x[..., b])


def flexibility(points_2d_m: np.ndarray, grasp_index: int) -> np.ndarray:
    """Equation (2) on gripper-plane points (..., m, 2) [m] at 0-based ``grasp_index``; f [1/m].

    Needs particles ``grasp_index .. grasp_index + 3``. Returns an array of shape (...).
    """
    q = np.asarray(points_2d_m, dtype=float)
    if q.ndim < 2 or q.shape[-1] != 2:
        raise ValueError(f"points must have shape (..., m, 2), got {q.shape}")
    i = int(grasp_index)
    if i < 0 or i + 3 >= q.shape[-2]:
        raise ValueError(
            f"equation (2) at grasp index {i} needs particles {i}..{i + 3}, but only {q.shape[-2]} were given"
        )
    x, y = q[..., 0], q[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        s_near = _slope(x, y, i + 1, i)
        s_far = _slope(x, y, i + 3, i + 1)
        return -(s_far - s_near) / ((x[..., i + 1] - x[..., i]) * (1.0 + s_near**2) ** 1.5)


def rope_flexibility(positions_m: np.ndarray, grasp_index: int, normal=CLAMP_PLANE_NORMAL) -> np.ndarray:
    """f [1/m] of world-frame ropes (..., n, 3) [m] held at 0-based ``grasp_index`` (eqs. (1), (2))."""
    return flexibility(project_to_gripper_plane(positions_m, normal), grasp_index)
