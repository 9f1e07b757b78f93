"""The Franka arm in the scene, from its URDF, and the planned TCP path.

The arm is drawn with viser's ``ViserUrdf`` under ``/arm``, a frame placed at the robot base in the
simulator frame: the bridge maps p_base = T_base_sim @ p_sim, so the base sits at T_base_sim^-1.
The URDF is found from the installed ``example-robot-data`` distribution's file list (as
``workbench.bridge.kinematics`` does), never from a hard-coded path.
"""

from __future__ import annotations

import importlib.metadata
import pathlib

import numpy as np

PANDA_URDF_SUFFIX = "robots/panda_description/urdf/panda.urdf"
MESH_CELL_M = 0.01
"""The arm's visual meshes (135k triangles) are decimated by merging vertices on a grid of this
pitch: software WebGL (the headless tests) drew them at a few frames per second, which made every
browser action seconds slow. On a 1 cm grid the Panda keeps its shape with a sixth of them."""
DECIMATE_ABOVE_FACES = 600
PLAN_COLOR = (20, 170, 60)
PLAN_THICKNESS_M = 0.004


def panda_urdf() -> pathlib.Path:
    """The Panda URDF shipped by example-robot-data (FileNotFoundError saying what to install)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise FileNotFoundError(
            "the Python package 'example-robot-data' is not installed; pip install example-robot-data"
        ) from None
    for f in dist.files or ():
        if str(f).replace("\\", "/").endswith(PANDA_URDF_SUFFIX):
            return pathlib.Path(dist.locate_file(f)).resolve()
    raise FileNotFoundError(f"example-robot-data has no file ending in {PANDA_URDF_SUFFIX!r}")


def decimate(mesh, cell_m: float = MESH_CELL_M):
    """A copy of ``mesh`` with its vertices merged on a ``cell_m`` grid (vertex clustering), in
    the mesh's main colour: needs nothing beyond numpy and trimesh."""
    import trimesh

    v = np.asarray(mesh.vertices, dtype=float)
    keys = np.floor(v / cell_m).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    centres = np.zeros((len(counts), 3))
    np.add.at(centres, inverse, v)
    centres /= counts[:, None]
    faces = inverse[np.asarray(mesh.faces)]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    faces = faces[np.sort(first)]  # duplicates dropped, original winding kept
    material = getattr(mesh.visual, "material", None)
    colour = getattr(material, "main_color", None)
    if colour is None:
        colour = getattr(mesh.visual, "main_color", (200, 200, 200, 255))
    colour = np.asarray(colour, dtype=np.uint8)
    out = trimesh.Trimesh(centres, faces, process=False)
    out.visual = trimesh.visual.ColorVisuals(out, face_colors=np.tile(colour, (len(faces), 1)))
    return out


def load_arm_urdf(urdf: pathlib.Path, cell_m: float = MESH_CELL_M):
    """The URDF with its visual meshes, the large ones decimated (``decimate``)."""
    import functools

    import yourdfpy

    model = yourdfpy.URDF.load(
        urdf,
        build_scene_graph=True,
        load_meshes=True,
        filename_handler=functools.partial(yourdfpy.filename_handler_magic, dir=urdf.parent),
    )
    if cell_m > 0:
        for name, mesh in list(model.scene.geometry.items()):
            if len(mesh.faces) > DECIMATE_ABOVE_FACES:
                model.scene.geometry[name] = decimate(mesh, cell_m)
    return model


def rotation_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a proper rotation matrix."""
    w = np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return float(w), float(x), float(y), float(z)


class ArmScene:
    """``/arm`` (the URDF at the base pose) and ``/robot/plan`` (the planned TCP path)."""

    def __init__(
        self, server, T_base_sim: np.ndarray, urdf: pathlib.Path | None = None, ready_q: np.ndarray | None = None
    ):
        from viser.extras import ViserUrdf  # yourdfpy + pycollada: only when an arm is drawn

        T_sim_base = np.linalg.inv(np.asarray(T_base_sim, dtype=float))
        scene = server.scene
        self.base = scene.add_frame(
            "/arm", show_axes=False, position=tuple(T_sim_base[:3, 3]), wxyz=rotation_wxyz(T_sim_base[:3, :3])
        )
        model = load_arm_urdf(urdf if urdf is not None else panda_urdf())
        self.urdf = ViserUrdf(server, model, root_node_name="/arm")
        self.joint_names = self.urdf.get_actuated_joint_names()
        self._cfg: np.ndarray | None = None
        self._plan = None
        self._plan_version = -1
        if ready_q is not None:
            self.set_joints(ready_q, 0.08)

    def set_joints(self, q, gripper_width_m: float) -> None:
        """Pose the arm: 7 joint angles [rad] and the finger opening [m] (each finger moves half)."""
        cfg = np.zeros(len(self.joint_names))
        cfg[:7] = np.asarray(q, dtype=float)[:7]
        if len(cfg) > 7:
            cfg[7:] = max(0.0, min(0.04, gripper_width_m / 2))
        if self._cfg is None or not np.allclose(cfg, self._cfg, atol=1e-5):
            self._cfg = cfg
            self.urdf.update_cfg(cfg)

    @property
    def configuration(self) -> np.ndarray | None:
        return None if self._cfg is None else self._cfg.copy()

    def show_plan(self, server, tcp_sim: np.ndarray | None, version: int) -> None:
        """Draw the planned TCP path (gripper poses, (N, 4)) as line segments; None removes it."""
        if version == self._plan_version:
            return
        self._plan_version = version
        if self._plan is not None:
            self._plan.remove()
            self._plan = None
        if tcp_sim is not None and len(tcp_sim) >= 2:
            p = np.asarray(tcp_sim, dtype=np.float32)[:, :3]
            segments = np.stack([p[:-1], p[1:]], axis=1)
            self._plan = server.scene.add_line_segments("/robot/plan", segments, PLAN_COLOR, thickness=PLAN_THICKNESS_M)

    @property
    def plan_points(self) -> np.ndarray | None:
        """The drawn path's segment end points, (N-1, 2, 3), or None when none is drawn."""
        return None if self._plan is None else np.asarray(self._plan.points)


class ArmHolder:
    """The arm's joints that put its TCP at the rope's clamp (``bridge.kinematics``' CLIK, seeded
    from the last solution so it stays on one branch), or None where no in-limit solution exists:
    the idle scene draws the hand holding the rope, a state the arm can be in, instead of a clamp
    floating beside the arm (issue 17 item 7)."""

    POSITION_TOL_M = 1e-3
    CACHE_DECIMALS = 4
    """Clamp poses equal to 0.1 mm / 0.1 mrad reuse the last solution."""

    def __init__(self, T_base_sim: np.ndarray, robot_model: str = "panda"):
        from workbench.bridge.frames import as_transform
        from workbench.bridge.kinematics import Kinematics, robot_spec

        self.kin = Kinematics(robot_spec(robot_model))
        self._base_from_sim = as_transform(np.asarray(T_base_sim, dtype=float))
        self._key = None
        self._q: np.ndarray | None = None

    def adopt(self, clamp_pose, q) -> np.ndarray:
        """Take ``q`` (the bridge's arm, which holds ``clamp_pose``) as the solution there, so the
        next solution starts from the arm the bridge has, on its branch."""
        self._key = tuple(np.round(np.asarray(clamp_pose, dtype=float), self.CACHE_DECIMALS))
        self._q = np.asarray(q, dtype=float)[:7].copy()
        return self._q.copy()

    def joints_for(self, clamp_pose, seed_q) -> np.ndarray | None:
        """(7,) joints [rad] whose TCP holds the clamp pose (x, y, z [m], clamp pitch [rad]), or None."""
        from workbench.bridge.frames import tcp_in_sim
        from workbench.bridge_messages import gripper_pose

        key = tuple(np.round(np.asarray(clamp_pose, dtype=float), self.CACHE_DECIMALS))
        if key == self._key:
            return None if self._q is None else self._q.copy()
        seed = self._q if self._q is not None else np.asarray(seed_q, dtype=float)[:7]
        target = self._base_from_sim * tcp_in_sim(gripper_pose(clamp_pose).as_tuple())
        result = self.kin.ik(target, seed, restarts=0 if self._q is not None else 4)
        ok = result.success or result.position_error_m < self.POSITION_TOL_M
        self._key = key
        self._q = result.q.copy() if ok and self.kin.within_limits(result.q) else None
        return None if self._q is None else self._q.copy()
