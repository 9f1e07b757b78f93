"""Collision checks with coal: self-collision, the table and the ring.

Self-collision pairs are all pairs of the arm's collision geometries minus those the Panda SRDF
disables (for the FR3 the same pairs with ``fr3_`` link names) and minus pairs rigidly attached
to the same joint (the locked fingers and the hand). The environment, given in the simulator's
frame and placed in the base frame through ``T_base_sim``:

- the table: a slab whose top face is the plane z = 0 of the simulator frame, placed by the
  cell's ``T_base_sim`` (the planner's configuration, never a request's). The base links
  (link0, link1) stand on it and are not checked against it; every other link is, the fingers
  included (the planner grasps with the TCP high enough for the pads to clear it:
  ``finger_depth_below_tcp_m``).
- the ring: conservatively a solid cylinder of the ring's outer radius and depth on its axis
  (the gripper never goes through the hole; the rope does), checked against every link but the
  base.

Must not import the planner, the server or the backends.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from .frames import Ring
from .kinematics import Kinematics

TABLE_HALF_EXTENT_M = 2.0
TABLE_THICKNESS_M = 0.2

_NOT_AGAINST_TABLE = ("link0", "link1")
_NOT_AGAINST_RING = ("link0",)


def srdf_disabled_pairs(srdf_path, link_prefix: str) -> set[frozenset[str]]:
    """Link-name pairs the SRDF disables, with ``panda_`` replaced by ``link_prefix``."""
    root = ET.parse(str(srdf_path)).getroot()
    pairs = set()
    for elem in root.iter("disable_collisions"):
        a, b = (elem.attrib[k].replace("panda_", link_prefix, 1) for k in ("link1", "link2"))
        pairs.add(frozenset((a, b)))
    return pairs


def _depth_below_tcp(kin: Kinematics, geom: pin.GeometryModel, n_robot: int) -> float:
    """Largest TCP-z coordinate (the approach axis) of the geometry rigidly attached to the
    TCP's joint: how far below the TCP the finger pads reach when grasping from above [m]."""
    tcp = kin.model.frames[kin.tcp_id]
    tcpMjoint = tcp.placement.inverse()
    depth = -np.inf
    for g in geom.geometryObjects[:n_robot]:
        if g.parentJoint != tcp.parentJoint:
            continue
        shape = g.geometry
        if isinstance(shape, coal.Box):
            h = np.asarray(shape.halfSide)
            points = np.array([[a * h[0], b * h[1], c * h[2]] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)])
        else:
            points = np.array([shape.vertex(i) for i in range(shape.num_vertices)])
        M = tcpMjoint * g.placement
        depth = max(depth, float(np.max((points @ M.rotation.T + M.translation)[:, 2])))
    return depth


@dataclass(frozen=True)
class Contact:
    first: str
    second: str

    def __str__(self) -> str:
        return f"{self.first} / {self.second}"


class CollisionChecker:
    """Collision queries for one environment (a ``T_base_sim`` and an optional ring)."""

    def __init__(self, kin: Kinematics, baseMsim: pin.SE3, ring: Ring | None = None):
        self.kin = kin
        self.baseMsim = baseMsim
        self.ring = ring
        self.model = kin.model
        self.data = kin.model.createData()
        geom = pin.GeometryModel(kin.collision_model)
        link_of = [kin.model.frames[g.parentFrame].name for g in geom.geometryObjects]
        prefix = kin.spec.link_prefix
        disabled = srdf_disabled_pairs(kin.spec.srdf, prefix)
        n_robot = geom.ngeoms

        for i in range(n_robot):
            for j in range(i + 1, n_robot):
                gi, gj = geom.geometryObjects[i], geom.geometryObjects[j]
                if gi.parentJoint == gj.parentJoint:
                    continue
                if frozenset((link_of[i], link_of[j])) in disabled:
                    continue
                geom.addCollisionPair(pin.CollisionPair(i, j))

        table_top_in_sim = pin.SE3(np.eye(3), np.array([0.0, 0.0, -TABLE_THICKNESS_M / 2]))
        table = pin.GeometryObject(
            "table",
            0,
            0,
            baseMsim * table_top_in_sim,
            coal.Box(2 * TABLE_HALF_EXTENT_M, 2 * TABLE_HALF_EXTENT_M, TABLE_THICKNESS_M),
        )
        table_id = geom.addGeometryObject(table)
        for i in range(n_robot):
            if not any(link_of[i] == prefix + s for s in _NOT_AGAINST_TABLE):
                geom.addCollisionPair(pin.CollisionPair(i, table_id))

        if ring is not None:
            ring_obj = pin.GeometryObject(
                "ring",
                0,
                0,
                baseMsim * ring.placement_in_sim(),
                coal.Cylinder(ring.outer_radius_m, ring.depth_m),
            )
            ring_id = geom.addGeometryObject(ring_obj)
            for i in range(n_robot):
                if not any(link_of[i] == prefix + s for s in _NOT_AGAINST_RING):
                    geom.addCollisionPair(pin.CollisionPair(i, ring_id))

        self.finger_depth_below_tcp_m = _depth_below_tcp(kin, geom, n_robot)
        """How far the hand's geometry reaches beyond the TCP along its approach axis [m]."""
        self.geom = geom
        self.geom_data = geom.createData()
        self._names = [link_of[i] if i < n_robot else geom.geometryObjects[i].name for i in range(geom.ngeoms)]

    @property
    def n_pairs(self) -> int:
        return len(self.geom.collisionPairs)

    def in_collision(self, q: np.ndarray) -> bool:
        return bool(pin.computeCollisions(self.model, self.data, self.geom, self.geom_data, np.asarray(q, float), True))

    def contacts(self, q: np.ndarray) -> list[Contact]:
        """Every colliding pair at configuration ``q`` (empty when free)."""
        pin.computeCollisions(self.model, self.data, self.geom, self.geom_data, np.asarray(q, float), False)
        found = []
        for k, result in enumerate(self.geom_data.collisionResults):
            if result.isCollision():
                pair = self.geom.collisionPairs[k]
                found.append(Contact(self._names[pair.first], self._names[pair.second]))
        return found

    def first_collision(self, qs: np.ndarray) -> tuple[int, list[Contact]] | None:
        """Index and contacts of the first colliding row of ``qs`` (shape (N, 7)), or None."""
        for i, q in enumerate(qs):
            if self.in_collision(q):
                return i, self.contacts(q)
        return None
