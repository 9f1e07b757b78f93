"""Robot models and kinematics: forward kinematics and damped least-squares IK with Pinocchio.

Two models are known: ``panda`` (the Panda of the ``example-robot-data`` package, the default)
and ``fr3`` (the FR3 that ``franky-sim`` ships and simulates). Their files are located through
``importlib.metadata`` of the installed distribution, never by a hard-coded path. The finger
joints are locked (open) so that q is the 7 arm joints everywhere in the bridge.

IK is Pinocchio's documented CLIK loop (examples/inverse-kinematics.py) on the TCP frame in the
frame's LOCAL velocity, with joint limits enforced by clamping every iterate.

Must not import the planner, the server or the backends.
"""

from __future__ import annotations

import importlib.metadata
import math
import pathlib
import threading
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

N_JOINTS = 7


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of the 7 arm joints; arrays of shape (7,), float64."""

    q_min: np.ndarray
    """Lower position limit [rad]."""
    q_max: np.ndarray
    """Upper position limit [rad]."""
    v_max: np.ndarray
    """Velocity limit [rad/s]."""
    a_max: np.ndarray
    """Acceleration limit [rad/s^2]."""
    j_max: np.ndarray
    """Jerk limit [rad/s^3]."""

    def scaled(self, factor: float) -> JointLimits:
        """The same position limits with velocity, acceleration and jerk times ``factor``."""
        return JointLimits(self.q_min, self.q_max, self.v_max * factor, self.a_max * factor, self.j_max * factor)

    def to_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in ("q_min", "q_max", "v_max", "a_max", "j_max")}


# Franka's datasheet limits for the Panda (RECIPES.md "The robot").
PANDA_LIMITS = JointLimits(
    q_min=np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
    q_max=np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
    v_max=np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]),
    a_max=np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]),
    j_max=np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]),
)

# franky-sim's FR3: position and velocity limits from the URDF it ships; acceleration and jerk
# are the Panda's, which are what franky itself reports for the simulated arm.
FR3_LIMITS = JointLimits(
    q_min=np.array([-2.9007, -1.8361, -2.9007, -3.077, -2.8763, 0.4398, -3.0508]),
    q_max=np.array([2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508]),
    v_max=np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]),
    a_max=PANDA_LIMITS.a_max.copy(),
    j_max=PANDA_LIMITS.j_max.copy(),
)

READY_Q = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
"""Franka's ready pose [rad]; its TCP points straight down with x forward."""


@dataclass(frozen=True)
class RobotSpec:
    """Where a robot's files are and what the bridge needs to know about it."""

    name: str
    urdf: pathlib.Path
    package_dirs: tuple[pathlib.Path, ...]
    srdf: pathlib.Path
    """Panda SRDF whose disabled collision pairs apply (link names mapped by ``link_prefix``)."""
    link_prefix: str
    """``panda_`` or ``fr3_``: the prefix of the model's link and joint names."""
    tcp_frame: str
    limits: JointLimits
    ready_q: np.ndarray = field(default_factory=lambda: READY_Q.copy())

    @property
    def arm_joints(self) -> list[str]:
        return [f"{self.link_prefix}joint{i}" for i in range(1, N_JOINTS + 1)]

    @property
    def finger_joints(self) -> list[str]:
        return [f"{self.link_prefix}finger_joint1", f"{self.link_prefix}finger_joint2"]


def _installed_file(distribution: str, suffix: str) -> pathlib.Path:
    """Absolute path of the file of an installed distribution whose path ends with ``suffix``."""
    try:
        dist = importlib.metadata.distribution(distribution)
    except importlib.metadata.PackageNotFoundError:
        raise FileNotFoundError(
            f"the Python package {distribution!r} is not installed; install it with pip (pip install {distribution})"
        ) from None
    for f in dist.files or ():
        if str(f).replace("\\", "/").endswith(suffix):
            return pathlib.Path(dist.locate_file(f)).resolve()
    raise FileNotFoundError(f"{distribution!r} is installed but has no file ending in {suffix!r}")


def robot_spec(name: str = "panda") -> RobotSpec:
    """The spec of a known robot model: ``panda`` or ``fr3``."""
    panda_srdf = "robots/panda_description/srdf/panda.srdf"
    if name == "panda":
        urdf = _installed_file("example-robot-data", "robots/panda_description/urdf/panda.urdf")
        # package://example-robot-data/... resolves against <prefix>/share.
        share = urdf.parents[4]
        return RobotSpec(
            name="panda",
            urdf=urdf,
            package_dirs=(share,),
            srdf=_installed_file("example-robot-data", panda_srdf),
            link_prefix="panda_",
            tcp_frame="panda_hand_tcp",
            limits=PANDA_LIMITS,
        )
    if name == "fr3":
        urdf = _installed_file("franky-sim", "franky_sim/assets/fr3.urdf")
        return RobotSpec(
            name="fr3",
            urdf=urdf,
            package_dirs=(urdf.parent,),
            srdf=_installed_file("example-robot-data", panda_srdf),
            link_prefix="fr3_",
            tcp_frame="fr3_hand_tcp",
            limits=FR3_LIMITS,
        )
    raise ValueError(f"unknown robot model {name!r}; known: panda, fr3")


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray
    """Joint configuration reached, shape (7,) [rad]."""
    success: bool
    position_error_m: float
    rotation_error_rad: float
    iterations: int


class Kinematics:
    """Arm model (fingers locked open) with FK and CLIK IK on the TCP frame."""

    FINGER_OPENING_M = 0.04
    """Each finger's locked position [m]: fully open, the conservative choice for collisions."""

    def __init__(self, spec: RobotSpec):
        self.spec = spec
        full_model, collision_model = pin.buildModelsFromUrdf(
            str(spec.urdf),
            package_dirs=[str(p) for p in spec.package_dirs],
            geometry_types=pin.GeometryType.COLLISION,
        )
        lock_ids = [full_model.getJointId(n) for n in spec.finger_joints]
        q_ref = pin.neutral(full_model)
        for jid in lock_ids:
            q_ref[full_model.joints[jid].idx_q] = self.FINGER_OPENING_M
        self.model, self.collision_model = pin.buildReducedModel(full_model, collision_model, lock_ids, q_ref)
        if self.model.nq != N_JOINTS:
            raise ValueError(f"{spec.name}: expected {N_JOINTS} arm joints, got {self.model.nq}")
        self._per_thread = threading.local()
        self.tcp_id = self.model.getFrameId(spec.tcp_frame)
        if self.tcp_id >= self.model.nframes:
            raise ValueError(f"{spec.name}: no frame {spec.tcp_frame!r} in {spec.urdf}")
        self.limits = spec.limits

    @property
    def data(self) -> pin.Data:
        """This thread's Pinocchio data: the server computes FK for the state messages on one
        thread while it plans on another, and a shared Data would mix the two."""
        data = getattr(self._per_thread, "data", None)
        if data is None:
            data = self._per_thread.data = self.model.createData()
        return data

    def fk(self, q: np.ndarray) -> pin.SE3:
        """TCP placement in the robot base frame, ``oMtcp``."""
        data = self.data
        pin.framesForwardKinematics(self.model, data, np.asarray(q, dtype=float))
        return data.oMf[self.tcp_id].copy()

    def frame_positions(self, qs: np.ndarray, frame_ids: list[int]) -> np.ndarray:
        """Positions of frames in the base frame for every row of ``qs`` (N, 7): (N, F, 3) [m].

        The same forward kinematics as Pinocchio's, vectorised over samples (the arm's joints are
        all revolute about their local z), so that a plan's 1 kHz samples can be checked."""
        qs = np.atleast_2d(np.asarray(qs, dtype=float))
        model = self.model
        if any(model.joints[j].shortname() != "JointModelRZ" for j in range(1, model.njoints)):
            out = np.empty((len(qs), len(frame_ids), 3))
            data = self.data
            for i, q in enumerate(qs):
                pin.framesForwardKinematics(model, data, q)
                out[i] = [data.oMf[f].translation for f in frame_ids]
            return out
        n = len(qs)
        cos, sin = np.cos(qs.T), np.sin(qs.T)
        # Rotations as (3, 3, N) and positions as (3, N): one einsum per product, over all samples.
        R = [np.broadcast_to(np.eye(3)[:, :, None], (3, 3, n))]
        p = [np.zeros((3, n))]
        for j in range(1, model.njoints):
            M = model.jointPlacements[j]
            Rp, pp = R[model.parents[j]], p[model.parents[j]]
            p.append(pp + np.einsum("ilN,l->iN", Rp, M.translation))
            A = np.einsum("ilN,lk->ikN", Rp, M.rotation)
            c, s_ = cos[j - 1], sin[j - 1]  # times Rz(q): only the first two columns turn
            Rj = np.empty((3, 3, n))
            Rj[:, 0] = c * A[:, 0] + s_ * A[:, 1]
            Rj[:, 1] = c * A[:, 1] - s_ * A[:, 0]
            Rj[:, 2] = A[:, 2]
            R.append(Rj)
        out = np.empty((n, len(frame_ids), 3))
        for k, f in enumerate(frame_ids):
            frame = model.frames[f]
            j = frame.parentJoint
            out[:, k] = (p[j] + np.einsum("ilN,l->iN", R[j], frame.placement.translation)).T
        return out

    def reach_bounds_m(self, frame_ids: list[int]) -> np.ndarray:
        """Per arm joint, an upper bound on the distance from its axis to any of the frames'
        origins (the chain's link lengths summed), shape (7,) [m]: turning joint j by dq moves
        such a point by at most reach[j] |dq|."""
        model = self.model
        reach = np.zeros(model.nq)
        for f in frame_ids:
            frame = model.frames[f]
            length, j = float(np.linalg.norm(frame.placement.translation)), frame.parentJoint
            while j > 0:
                reach[j - 1] = max(reach[j - 1], length)
                length += float(np.linalg.norm(model.jointPlacements[j].translation))
                j = model.parents[j]
        return reach

    def within_limits(self, q: np.ndarray, margin: float = 0.0) -> bool:
        q = np.asarray(q)
        return bool(np.all(q >= self.limits.q_min + margin) and np.all(q <= self.limits.q_max - margin))

    def ik(
        self,
        oMdes: pin.SE3,
        q_seed: np.ndarray,
        *,
        tol_position_m: float = 1e-5,
        tol_rotation_rad: float = 1e-4,
        max_iterations: int = 200,
        damping: float = 1e-6,
        limit_margin: float = 1e-3,
        restarts: int = 0,
        rng: np.random.Generator | None = None,
    ) -> IKResult:
        """Damped least-squares CLIK from ``q_seed`` to the TCP placement ``oMdes``.

        With ``restarts`` > 0 and a failed first attempt, retries from random in-limit seeds
        (drawn from ``rng``); the planner uses no restarts so that successive waypoints stay on
        one IK branch.
        """
        result = self._clik(oMdes, q_seed, tol_position_m, tol_rotation_rad, max_iterations, damping, limit_margin)
        if result.success or restarts <= 0:
            return result
        rng = rng if rng is not None else np.random.default_rng(0)
        lo, hi = self.limits.q_min + limit_margin, self.limits.q_max - limit_margin
        best = result
        for _ in range(restarts):
            attempt = self._clik(
                oMdes,
                rng.uniform(lo, hi),
                tol_position_m,
                tol_rotation_rad,
                max_iterations,
                damping,
                limit_margin,
            )
            if attempt.success:
                return attempt
            if attempt.position_error_m < best.position_error_m:
                best = attempt
        return best

    def _clik(
        self,
        oMdes: pin.SE3,
        q_seed: np.ndarray,
        tol_position_m: float,
        tol_rotation_rad: float,
        max_iterations: int,
        damping: float,
        limit_margin: float,
    ) -> IKResult:
        model, data = self.model, self.data
        lo, hi = self.limits.q_min + limit_margin, self.limits.q_max - limit_margin
        q = np.clip(np.asarray(q_seed, dtype=float), lo, hi)
        eye6 = np.eye(6)
        err = np.full(6, np.inf)
        for it in range(max_iterations + 1):
            # One pass computes the joint placements and Jacobians; the TCP's follow from them.
            pin.computeJointJacobians(model, data, q)
            oMtcp = pin.updateFramePlacement(model, data, self.tcp_id)
            dMf = oMdes.actInv(oMtcp)  # current TCP seen from the target
            err = pin.log6(dMf).vector
            e_lin, e_ang = err[:3], err[3:]
            if e_lin @ e_lin < tol_position_m**2 and e_ang @ e_ang < tol_rotation_rad**2:
                return IKResult(q, True, float(np.linalg.norm(dMf.translation)), float(np.linalg.norm(err[3:])), it)
            if it == max_iterations:
                break
            J = pin.Jlog6(dMf) @ pin.getFrameJacobian(model, data, self.tcp_id, pin.LOCAL)
            # Damped least squares, scaled up far from the target (Levenberg-style) so that
            # big first steps stay well-conditioned near singularities.
            lam = damping + 1e-3 * float(err @ err)
            dq = -J.T @ np.linalg.solve(J @ J.T + lam * eye6, err)
            step = math.sqrt(dq @ dq)
            if step > 0.5:
                dq *= 0.5 / step
            q = np.clip(pin.integrate(model, q, dq), lo, hi)
        pin.framesForwardKinematics(model, data, q)
        dMf = oMdes.actInv(data.oMf[self.tcp_id])
        return IKResult(
            q,
            False,
            float(np.linalg.norm(dMf.translation)),
            float(np.linalg.norm(pin.log3(dMf.rotation))),
            max_iterations,
        )
