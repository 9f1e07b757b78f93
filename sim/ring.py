"""The target ring: a thick hollow cylinder, its pose, signed distance and mesh.

Conventions (used everywhere, the policy and the bridge included):
- The ring's axis lies in the insertion plane (world x-z, normal +y). ``angle_rad`` is the paper's
  ring angle theta: the *insertion direction* ``a = (sin theta, 0, -cos theta)`` turns from
  straight down (theta = 0, the hole faces up and gravity helps) through horizontal along +x
  (pi/2, the paper's "challenging" fixed angle) to 45 degrees upwards (3 pi/4, the hardest).
- The rope enters through the ceiling face at ``centre - a depth/2`` and leaves through the floor
  face at ``centre + a depth/2``.
- The solid is ``inner_radius <= rho <= outer_radius, |u| <= depth / 2`` with u the coordinate
  along a and rho the distance from the axis. The same numbers build the drawn mesh, so what is
  drawn is what is simulated.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sim.materials import check_range

INNER_RADIUS_RANGE_M = (0.005, 0.035)
OUTER_RADIUS_RANGE_M = (0.01, 0.1)
DEPTH_RANGE_M = (0.005, 0.2)
ANGLE_RANGE_RAD = (-np.pi, np.pi)


def insertion_direction(angle_rad) -> np.ndarray:
    """Unit insertion direction a (..., 3) of ring angles theta (see the module docstring)."""
    angle = np.asarray(angle_rad, dtype=float)
    return np.stack([np.sin(angle), np.zeros_like(angle), -np.cos(angle)], axis=-1)


def angle_of_direction(direction) -> float:
    """The ring angle theta whose insertion direction is ``direction`` (its x-z part), in (-pi, pi]."""
    d = np.asarray(direction, dtype=float)
    return float(np.arctan2(d[0], -d[2]))


@dataclasses.dataclass(frozen=True)
class Ring:
    """Geometry and pose of one ring, SI units. Defaults follow the paper (R = 4 cm, h = 4 cm)."""

    centre_m: tuple[float, float, float] = (0.25, 0.0, 0.15)
    """Ring centre in the world frame [m]."""
    angle_rad: float = np.pi / 2
    """Ring angle theta [rad]: 0 inserts straight down, pi/2 horizontally (module docstring)."""
    inner_radius_m: float = 0.015
    """Hole radius r [m]; the paper samples 1-2.5 cm."""
    outer_radius_m: float = 0.04
    """Outer radius R [m]."""
    depth_m: float = 0.04
    """Length of the hole along its axis h [m]."""

    def validated(self, rope_radius_m: float = 0.0) -> Ring:
        """Check every field; the hole must leave room for a rope of the given radius."""
        for i, c in enumerate(self.centre_m):
            check_range(f"ring centre_m[{i}]", c, -5.0, 5.0, "m")
        check_range("ring angle_rad", self.angle_rad, *ANGLE_RANGE_RAD, "rad")
        low = max(INNER_RADIUS_RANGE_M[0], 1.5 * rope_radius_m)
        check_range("ring inner_radius_m", self.inner_radius_m, low, INNER_RADIUS_RANGE_M[1], "m")
        check_range(
            "ring outer_radius_m",
            self.outer_radius_m,
            max(OUTER_RADIUS_RANGE_M[0], self.inner_radius_m + 0.004),
            OUTER_RADIUS_RANGE_M[1],
            "m",
        )
        check_range("ring depth_m", self.depth_m, *DEPTH_RANGE_M, "m")
        return self

    @property
    def axis(self) -> np.ndarray:
        """Unit insertion direction a, shape (3,)."""
        return insertion_direction(self.angle_rad)

    @property
    def wall_thickness_m(self) -> float:
        """Thinnest solid dimension; bounds how far a particle may move per substep."""
        return min(self.outer_radius_m - self.inner_radius_m, self.depth_m)

    def local_coordinates(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, rho) of points (..., 3): signed distance along the axis and from the axis [m]."""
        d = np.asarray(points_m, dtype=float) - np.asarray(self.centre_m)
        u = d @ self.axis
        rho = np.linalg.norm(d - u[..., None] * self.axis, axis=-1)
        return u, rho

    def signed_distance(self, points_m: np.ndarray) -> np.ndarray:
        """Signed distance [m] from points (..., 3) to the ring solid; negative inside the wall."""
        u, rho = self.local_coordinates(points_m)
        half_wall = 0.5 * (self.outer_radius_m - self.inner_radius_m)
        mid = 0.5 * (self.outer_radius_m + self.inner_radius_m)
        dx = np.abs(rho - mid) - half_wall
        dy = np.abs(u) - 0.5 * self.depth_m
        outside = np.hypot(np.maximum(dx, 0.0), np.maximum(dy, 0.0))
        return outside + np.minimum(np.maximum(dx, dy), 0.0)

    def world_from_ring(self) -> np.ndarray:
        """4x4 transform whose z axis is the ring axis a and whose origin is the centre."""
        z = self.axis
        x = np.array([0.0, 1.0, 0.0])
        y = np.cross(z, x)
        transform = np.eye(4)
        transform[:3, 0], transform[:3, 1], transform[:3, 2] = x, y, z
        transform[:3, 3] = self.centre_m
        return transform

    def mesh(self, sections: int = 64):
        """trimesh.Trimesh of the solid, built from the same parameters the simulator collides with."""
        import trimesh

        return trimesh.creation.annulus(
            r_min=self.inner_radius_m,
            r_max=self.outer_radius_m,
            height=self.depth_m,
            transform=self.world_from_ring(),
            sections=sections,
        )
