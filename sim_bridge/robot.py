"""The simulated robot: a MuJoCo arm driven by pinocchio IK (pink's QP or damped least squares).

The arm (:mod:`intentd.sim_bridge.arms`: ``light``, the project's own, or the Franka Panda and
UR5 of ``example-robot-data``) is loaded twice: by MuJoCo for physics and by pinocchio for
kinematics and dynamics; both keep the same joint order, and the tool point ``gripper`` is a
MuJoCo site and a pinocchio frame. :meth:`Robot.load` adds the handover scene around the
arm with ``mujoco.MjSpec`` (a table top at z = 0, a free block, the person's hand as a mocap body and
two weld equalities: hand-holds-block and gripper-holds-block) so the pinocchio model stays the bare
arm.

Frame: the workspace frame of the datasets (metres, user at the origin, +y across the table, +z up,
table top at z = 0); the arm base stands where :class:`~intentd.sim_bridge.arms.BasePose` puts it
(default (0, 1.05, 0), among the targets, see ``arm.xml``).

Control, one tick of ``dt`` (default 10 ms, physics at the model's 2 ms: 5 substeps):

1. The target is clamped to the reachable set (:class:`Workspace`: a shell around the shoulder,
   ``r_min <= |p - c| <= r_max``, and a floor ``z >= z_min`` above the table); clamping is reported.
2. A Cartesian set-point ``s`` moves towards the target with a trapezoidal speed profile
   (speed ``v <= v_max``, acceleration ``<= a_max``, and ``v <= sqrt(2 a_max d)`` so it stops at the
   target without overshoot).
3. IK, warm-started from the previous joint command. ``RobotLimits.ik_solver = "pink"``: one
   differential-IK QP of pink per tick (``pink.solve_ik``: a position-only frame task on the tool
   point, a posture task towards the home posture with weight ``ik_posture_cost``, joint position
   and velocity limits as inequality constraints; the velocity is integrated over ``dt``).
   ``"dls"``: damped least squares (Wampler 1986; Buss 2004)::

       e  = s - p(q)                              (position error of the gripper site)
       J  = d p / d q                             (3 x nq, pinocchio computeFrameJacobian,
                                                   LOCAL_WORLD_ALIGNED, linear rows)
       dq = J^T (J J^T + lambda^2 I)^-1 e + (I - J^+ J) k_null (q_home - q),  J^+ = J^T (J J^T)^-1
       q  = clip(q + dq, q_min, q_max)            (joint limits by projection)

   The null-space term keeps the redundant degrees of freedom near a home posture. The
   3 x 3 inverses are closed-form (:func:`inverse_3x3`): ``np.linalg.solve`` costs ~9 us a call
   here, more than the pinocchio Jacobian.
4. The joint command goes to MuJoCo position servos (``kp (q_cmd - q) - kv qdot``) with two
   feed-forward terms in ``qfrc_applied`` at every physics substep:
   gravity compensation ``g(q)`` (pinocchio ``computeGeneralizedGravity``; it equals MuJoCo's
   ``qfrc_bias`` at zero velocity, checked in the tests) plus the held payload
   ``-J^T m_block g_vec``, and the servo's velocity term ``kv qdot_cmd`` so a moving command is
   tracked without the lag ``kv qdot / kp``.

The pure helpers (:func:`trapezoid_time`, :class:`Workspace`) are vectorised over points.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from intentd.sim_bridge.arms import TOOL_SITE, ArmDescription, BasePose, build_arm, light_xml_path

ARM_XML = "arm.xml"
GRIPPER_SITE = TOOL_SITE
GRIPPER_BODY = "gripper_body"  # the light arm's tool body
BLOCK_BODY = "block"
HAND_BODY = "human_hand"
WELD_GRIPPER = "gripper_holds_block"
WELD_HAND = "hand_holds_block"
GRAVITY = np.array([0.0, 0.0, -9.81])

# The light arm's ready posture (gripper near (0, 0.8, 0.35), folded over the base).
HOME_Q = np.array([0.0, -0.2, 2.15, 0.0, 1.55, 0.0])

_GEOM_TYPES = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): "plane",
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
    int(mujoco.mjtGeom.mjGEOM_MESH): "mesh",
}


def arm_xml_path() -> Path:
    """Path of the shipped light arm model (package data)."""
    return light_xml_path()


def inverse_3x3(m: np.ndarray) -> np.ndarray:
    """Inverse of a 3 x 3 matrix by its adjugate, ``adj(M) / det(M)`` (no LAPACK call overhead)."""
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    co = (e * i - f * h, f * g - d * i, d * h - e * g)
    det = a * co[0] + b * co[1] + c * co[2]
    if det == 0.0:
        raise np.linalg.LinAlgError("singular 3 x 3 matrix")
    return np.array(
        [[co[0], c * h - b * i, b * f - c * e], [co[1], a * i - c * g, c * d - a * f], [co[2], b * g - a * h, a * e - b * d]]
    ) / det


def trapezoid_time(distance: np.ndarray | float, v_max: float, a_max: float) -> np.ndarray:
    """Time to travel ``distance`` from rest to rest with speed <= v_max and acceleration <= a_max.

    Trapezoidal profile: ``T = 2 sqrt(d / a)`` when ``d < v^2 / a`` (the peak speed is never
    reached), else ``T = d / v + v / a``. Vectorised over ``distance``.
    """
    d = np.abs(np.asarray(distance, dtype=float))
    short = d < v_max * v_max / a_max
    return np.where(short, 2.0 * np.sqrt(d / a_max), d / v_max + v_max / a_max)


@dataclass(frozen=True)
class Workspace:
    """The reachable set used for clamping: a spherical shell around the shoulder above a floor.

    ``r_max`` stays below the arm's full stretch (0.99 m) so targets on the boundary are reached
    without a singular, fully extended arm.
    """

    centre: np.ndarray  # (3,) shoulder position in the workspace frame
    r_min: float = 0.20
    r_max: float = 0.90
    z_min: float = 0.03

    def clamp(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest admissible points (approximately: shell first, then floor) and a clamped mask.

        ``points`` is (3,) or (N, 3); returns arrays of the same shape and a bool (or (N,) bool).
        """
        p = np.asarray(points, dtype=float)
        flat = np.atleast_2d(p)
        rel = flat - self.centre
        r = np.linalg.norm(rel, axis=1, keepdims=True)
        safe_r = np.where(r > 1e-12, r, 1.0)
        direction = np.where(r > 1e-12, rel / safe_r, np.array([0.0, -1.0, 0.0]))
        out = self.centre + direction * np.clip(r, self.r_min, self.r_max)
        out[:, 2] = np.maximum(out[:, 2], self.z_min)
        # The floor can push a point back out of the shell: pull it in horizontally.
        rel2 = out - self.centre
        r2 = np.linalg.norm(rel2, axis=1)
        over = r2 > self.r_max
        if np.any(over):
            dz = rel2[over, 2]
            horiz = rel2[over, :2]
            h_norm = np.linalg.norm(horiz, axis=1, keepdims=True)
            h_allowed = np.sqrt(np.maximum(self.r_max**2 - dz**2, 0.0))[:, None]
            out[over, :2] = self.centre[:2] + horiz / np.where(h_norm > 0, h_norm, 1.0) * h_allowed
        clamped = np.linalg.norm(out - flat, axis=1) > 1e-9
        out[~clamped] = flat[~clamped]  # admissible points come back bit-for-bit
        if p.ndim == 1:
            return out[0], bool(clamped[0])
        return out, clamped

    def contains(self, points: np.ndarray) -> np.ndarray:
        """True where a point is admissible (clamping would not move it)."""
        _, clamped = self.clamp(points)
        return ~np.asarray(clamped)


@dataclass(frozen=True)
class GeomInfo:
    """One visual primitive of the robot, for the recorder (sizes are MuJoCo's half-sizes/radii)."""

    name: str
    type: str  # box | capsule | cylinder | sphere | ellipsoid | plane | mesh
    size: np.ndarray  # (3,) MuJoCo geom_size
    rgba: np.ndarray  # (4,) in [0, 1]
    body: str
    pos: np.ndarray  # (3,) in the body frame
    quat: np.ndarray  # (4,) w, x, y, z in the body frame
    mesh_file: str | None = None  # STL of a mesh geom, drawn in the body frame (URDF collision origin identity)


@dataclass
class StepReport:
    """What one control tick did."""

    requested: np.ndarray  # the target passed in
    target: np.ndarray  # after clamping to the workspace
    clamped: bool
    setpoint: np.ndarray  # the speed-limited Cartesian set-point solved by IK
    ik_iterations: int
    ik_error: float  # |setpoint - p(q_cmd)| after IK, metres
    position: np.ndarray  # gripper site after the physics substeps


@dataclass
class IKResult:
    q: np.ndarray
    iterations: int
    error: float
    converged: bool


@dataclass
class RobotLimits:
    """Cartesian motion limits of the set-point and IK settings."""

    v_max: float = 0.8  # m/s
    a_max: float = 3.0  # m/s^2
    settle_time: float = 0.08  # s, servo lag allowance in time_to_reach
    qdot_max: np.ndarray | None = None  # rad/s per joint (default: the arm's)
    ik_solver: str = "pink"  # pink (QP with limits) | dls (damped least squares)
    ik_posture_cost: float = 1e-2  # pink: posture task weight against the position task's 1
    ik_damping: float = 0.02
    ik_null_gain: float = 0.05
    ik_tol: float = 1e-4  # m
    ik_max_iter: int = 30
    ik_tick_iter: int = 4  # iterations per control tick when warm-started


class Robot:
    """The arm in its handover scene: physics in MuJoCo, kinematics and dynamics in pinocchio.

    Use :meth:`load`. ``step_to(target, dt)`` runs one control tick; ``grasp()``/``release()`` toggle
    the gripper weld; ``set_hand(xyz)`` moves the person's hand (mocap) that holds the block until the
    robot takes it.
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        pin_model: pin.Model,
        *,
        desc: ArmDescription | None = None,
        limits: RobotLimits | None = None,
        control_dt: float = 0.01,
        base: BasePose | None = None,
    ) -> None:
        if desc is None:
            desc = build_arm("light")[2]
        self.desc = desc
        self.base = base or desc.default_base
        self.home_q = np.asarray(desc.home_q, float).copy()
        self.model = mj_model
        self.data = mujoco.MjData(mj_model)
        self.pin_model = pin_model
        self.pin_data = pin_model.createData()
        self.limits = limits or RobotLimits()
        if self.limits.ik_solver not in ("pink", "dls"):
            raise ValueError(f"ik_solver must be pink or dls, got {self.limits.ik_solver!r}")
        self.qdot_max = np.asarray(desc.qdot_max if self.limits.qdot_max is None else self.limits.qdot_max, float)
        self.control_dt = float(control_dt)
        self.gravity_compensation = True  # off only to show what it does (tests)
        self.nq = pin_model.nq
        if self.home_q.shape != (self.nq,) or self.qdot_max.shape != (self.nq,):
            raise ValueError(f"the {desc.name} description has {len(self.home_q)} home joints, "
                             f"{len(self.qdot_max)} speed limits, the model nq={self.nq}")
        self._frame = pin_model.getFrameId(GRIPPER_SITE)
        if self._frame >= pin_model.nframes:
            raise ValueError(f"no frame {GRIPPER_SITE!r} in the pinocchio model")
        self._site = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, GRIPPER_SITE)
        self.arm_joint_names = [pin_model.names[i] for i in range(1, pin_model.njoints)]
        jids = [mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in self.arm_joint_names]
        if min(jids) < 0:
            raise ValueError("MuJoCo and pinocchio models disagree on joint names")
        self._qadr = np.array([mj_model.jnt_qposadr[j] for j in jids])
        self._dofadr = np.array([mj_model.jnt_dofadr[j] for j in jids])
        self._act = np.array(
            [mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in self.arm_joint_names]
        )
        self._kv = np.array([-mj_model.actuator_biasprm[a, 2] for a in self._act])
        self.q_min = pin_model.lowerPositionLimit.copy()
        self.q_max = pin_model.upperPositionLimit.copy()
        self._substeps = max(1, int(round(self.control_dt / mj_model.opt.timestep)))
        self.arm_body_ids = self._arm_bodies()
        self._block = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, BLOCK_BODY)
        self._hand = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, HAND_BODY)
        self._gripper_body = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, desc.tool_body)
        self._weld_gripper = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_EQUALITY, WELD_GRIPPER)
        self._weld_hand = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_EQUALITY, WELD_HAND)
        self.has_scene = min(self._block, self._hand, self._weld_gripper, self._weld_hand) >= 0
        block_geom = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, BLOCK_BODY)
        self.block_half_size = float(mj_model.geom_size[block_geom][2]) if block_geom >= 0 else 0.0
        shoulder = pin_model.getFrameId(desc.shoulder_frame)
        pin.framesForwardKinematics(pin_model, self.pin_data, self.home_q)
        self.workspace = Workspace(centre=self.pin_data.oMf[shoulder].translation.copy(), r_min=desc.r_min,
                                   r_max=desc.r_max, z_min=desc.z_min)
        self._pink = None  # pink's configuration and tasks, built on the first pink tick
        self.ik_tick_s: list[float] = []  # wall time of each tick's IK (bounded below), for reports
        self.reset()

    # ------------------------------------------------------------------ construction
    @classmethod
    def load(
        cls,
        path: str | Path | None = None,
        *,
        robot: str = "light",
        base: BasePose | None = None,
        scene: bool = True,
        block_half_size: float = 0.025,
        block_mass: float = 0.1,
        limits: RobotLimits | None = None,
        control_dt: float = 0.01,
    ) -> "Robot":
        """Load arm ``robot`` (light, panda, ur5) standing at ``base``, optionally in the handover scene.

        ``path``: an MJCF file of a 6-joint arm laid out like the light one (its names), instead.
        """
        if path is not None:
            path = Path(path)
            if not path.is_file():
                raise FileNotFoundError(f"robot model not found: {path}")
            pin_model = pin.buildModelFromMJCF(str(path))
            spec = mujoco.MjSpec.from_file(str(path))
            desc = build_arm("light")[2]
        else:
            spec, pin_model, desc = build_arm(robot, base)
        if scene:
            _add_handover_scene(spec, block_half_size, block_mass, desc.tool_body)
        mj_model = spec.compile()
        return cls(mj_model, pin_model, desc=desc, limits=limits, control_dt=control_dt, base=base)

    def _arm_bodies(self) -> list[int]:
        """MuJoCo body ids of the arm subtree (the base and its descendants)."""
        base = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, self.desc.base_body)
        ids = []
        for b in range(self.model.nbody):
            a = b
            while a > 0 and a != base:
                a = self.model.body_parentid[a]
            if a == base:
                ids.append(b)
        return ids

    def reset(self, q: np.ndarray | None = None, hand_xyz: np.ndarray | None = None) -> None:
        """Arm at rest in ``q`` (default HOME_Q); block in the hand when a scene is present."""
        mujoco.mj_resetData(self.model, self.data)
        q = self.home_q.copy() if q is None else np.clip(np.asarray(q, float), self.q_min, self.q_max)
        self.data.qpos[self._qadr] = q
        self.data.ctrl[self._act] = q
        self.q_cmd = q.copy()
        self.holding = False
        if self.has_scene:
            self.data.eq_active[self._weld_gripper] = 0
            hand = np.array([0.0, 0.25, 0.15]) if hand_xyz is None else np.asarray(hand_xyz, float)
            self.data.mocap_pos[self.model.body_mocapid[self._hand]] = hand
            jnt = self.model.body_jntadr[self._block]
            self.data.qpos[self.model.jnt_qposadr[jnt] : self.model.jnt_qposadr[jnt] + 7] = np.r_[hand, 1, 0, 0, 0]
            self._weld_to(self._weld_hand, self._hand, self._block)
        mujoco.mj_forward(self.model, self.data)
        self.setpoint = self.gripper_position()
        self._speed = 0.0
        if self._pink is not None:
            self._pink[0].update(q.copy())

    # ------------------------------------------------------------------ kinematics and dynamics
    def q(self) -> np.ndarray:
        return self.data.qpos[self._qadr].copy()

    def gripper_position(self) -> np.ndarray:
        """Gripper site position in the workspace frame (MuJoCo state after the last step)."""
        return self.data.site_xpos[self._site].copy()

    def forward_kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gripper site position (3,) and rotation (3, 3) for ``q`` (pinocchio)."""
        pin.framesForwardKinematics(self.pin_model, self.pin_data, q)
        oMf = self.pin_data.oMf[self._frame]
        return oMf.translation.copy(), oMf.rotation.copy()

    def gravity_torques(self, q: np.ndarray) -> np.ndarray:
        """g(q), the generalised gravity torques (pinocchio computeGeneralizedGravity)."""
        return pin.computeGeneralizedGravity(self.pin_model, self.pin_data, np.asarray(q, float)).copy()

    def position_jacobian(self, q: np.ndarray) -> np.ndarray:
        """3 x nq linear Jacobian of the gripper site, world-aligned (pinocchio computeFrameJacobian)."""
        J = pin.computeFrameJacobian(
            self.pin_model, self.pin_data, q, self._frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        return J[:3]

    def ik(self, target: np.ndarray, q0: np.ndarray | None = None, max_iter: int | None = None) -> IKResult:
        """Damped least-squares IK for the gripper position (the update rule in the module doc)."""
        lim = self.limits
        q = (self.q_cmd if q0 is None else np.asarray(q0, float)).copy()
        target = np.asarray(target, float)
        n = lim.ik_max_iter if max_iter is None else max_iter
        lam2 = lim.ik_damping**2
        eye3 = np.eye(3)
        err = np.inf
        model, data, frame = self.pin_model, self.pin_data, self._frame
        for it in range(n + 1):
            # One kinematics pass gives the Jacobian and (with updateFramePlacement) the site pose.
            J = pin.computeFrameJacobian(model, data, q, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
            e = target - pin.updateFramePlacement(model, data, frame).translation
            err = float(np.sqrt(e @ e))
            if err < lim.ik_tol or it == n:
                break
            JJt = J @ J.T
            dq = J.T @ (inverse_3x3(JJt + lam2 * eye3) @ e)
            # Null-space posture term (I - J^+ J) k (q_home - q) with J^+ = J^T (J J^T)^-1
            # (a tiny ridge keeps it defined at singularities).
            posture = lim.ik_null_gain * (self.home_q - q)
            dq += posture - J.T @ (inverse_3x3(JJt + 1e-9 * eye3) @ (J @ posture))
            q = np.minimum(np.maximum(q + dq, self.q_min), self.q_max)
        return IKResult(q=q, iterations=it, error=err, converged=err < lim.ik_tol)

    # ------------------------------------------------------------------ control
    def step_to(self, target_xyz: np.ndarray, dt: float | None = None) -> StepReport:
        """One control tick towards ``target_xyz``: clamp, speed-limit, IK, then physics substeps."""
        dt = self.control_dt if dt is None else float(dt)
        requested = np.asarray(target_xyz, dtype=float)
        if requested.shape != (3,) or not np.all(np.isfinite(requested)):
            raise ValueError(f"target must be 3 finite numbers, got {target_xyz!r}")
        target, clamped = self.workspace.clamp(requested)
        lim = self.limits
        offset = target - self.setpoint
        dist = float(np.linalg.norm(offset))
        # Trapezoidal profile: accelerate, cap at v_max, and brake so v <= sqrt(2 a d).
        self._speed = min(self._speed + lim.a_max * dt, lim.v_max, np.sqrt(2.0 * lim.a_max * dist))
        stride = min(dist, self._speed * dt)
        if dist > 1e-12:
            self.setpoint = self.setpoint + offset * (stride / dist)
        else:
            self._speed = 0.0
        q_prev = self.q_cmd
        t0 = time.perf_counter()
        if lim.ik_solver == "pink":
            sol = self._pink_tick(self.setpoint, q_prev, dt)
        else:
            sol = self.ik(self.setpoint, q_prev, max_iter=lim.ik_tick_iter)
        if len(self.ik_tick_s) < 100_000:
            self.ik_tick_s.append(time.perf_counter() - t0)
        # Joint speed limit on the command (pink has it as a constraint already; dls needs it here).
        dq = np.clip(sol.q - q_prev, -self.qdot_max * dt, self.qdot_max * dt)
        self.q_cmd = q_prev + dq
        qdot_cmd = dq / dt
        self.data.ctrl[self._act] = self.q_cmd
        n_sub = max(1, int(round(dt / self.model.opt.timestep)))
        for _ in range(n_sub):
            self._apply_feedforward(qdot_cmd)
            mujoco.mj_step(self.model, self.data)
        return StepReport(
            requested=requested,
            target=target,
            clamped=bool(clamped),
            setpoint=self.setpoint.copy(),
            ik_iterations=sol.iterations,
            ik_error=sol.error,
            position=self.gripper_position(),
        )

    def _pink_tick(self, target: np.ndarray, q0: np.ndarray, dt: float) -> IKResult:
        """One pink differential-IK step towards ``target`` from ``q0`` (module doc, step 3)."""
        import pink
        from pink.tasks import FrameTask, PostureTask

        if self._pink is None:
            config = pink.Configuration(self.pin_model, self.pin_model.createData(), q0.copy())
            position = FrameTask(GRIPPER_SITE, position_cost=1.0, orientation_cost=0.0)
            posture = PostureTask(cost=self.limits.ik_posture_cost)
            posture.set_target(self.home_q)
            # Pink's velocity limit reads the model's; the arm's own speed limits go there.
            config.model.velocityLimit = self.qdot_max.copy()
            self._pink = (config, position, posture)
        config, position, posture = self._pink
        config.update(q0.copy())
        position.set_target(pin.SE3(np.eye(3), np.asarray(target, float)))
        velocity = pink.solve_ik(config, [position, posture], dt, solver="quadprog", damping=1e-8,
                                 safety_break=False)
        q = np.clip(pin.integrate(self.pin_model, q0, velocity * dt), self.q_min, self.q_max)
        p = self.forward_kinematics(q)[0]
        err = float(np.linalg.norm(np.asarray(target) - p))
        return IKResult(q=q, iterations=1, error=err, converged=err < self.limits.ik_tol)

    def hold(self, dt: float | None = None) -> StepReport:
        """A control tick that keeps the current set-point."""
        return self.step_to(self.setpoint, dt)

    def _apply_feedforward(self, qdot_cmd: np.ndarray) -> None:
        q = self.data.qpos[self._qadr]
        tau = self.gravity_torques(q) if self.gravity_compensation else np.zeros(self.nq)
        if self.holding:
            # Payload: the block hangs on the gripper weld; tau = -J^T m g (a force at the site).
            mass = float(self.model.body_mass[self._block])
            tau -= self.position_jacobian(q).T @ (mass * GRAVITY)
        self.data.qfrc_applied[self._dofadr] = tau + self._kv * qdot_cmd

    def time_to_reach(self, xyz: np.ndarray, *, check_ik: bool = False) -> np.ndarray | float:
        """Estimated time (s) for the gripper to get to ``xyz`` ((3,) or (N, 3)), inf if unreachable.

        From the trapezoidal profile over the straight Cartesian path from the current set-point
        (``v_max``, ``a_max``) plus a settle allowance. A point outside the workspace is unreachable.
        With ``check_ik`` (single point) the IK path is checked too: the end configuration must
        converge within the joint limits, and the slowest joint (``max |dq| / qdot_max``) may set a
        longer time.
        """
        lim = self.limits
        pts = np.asarray(xyz, dtype=float)
        inside = self.workspace.contains(pts)
        dist = np.linalg.norm(pts - self.setpoint, axis=-1)
        t = trapezoid_time(dist, lim.v_max, lim.a_max) + lim.settle_time
        t = np.where(inside, t, np.inf)
        if pts.ndim == 1:
            t = float(t)
            if check_ik and np.isfinite(t):
                sol = self.ik(pts, self.q_cmd)
                if not sol.converged:
                    return np.inf
                joint_t = float(np.max(np.abs(sol.q - self.q_cmd) / self.qdot_max))
                t = max(t, joint_t + lim.settle_time)
            return t
        return t

    # ------------------------------------------------------------------ the object and the hand
    def _weld_to(self, eq_id: int, body1: int, body2: int) -> None:
        """Activate a weld that freezes body2's current pose relative to body1 (no jump)."""
        mujoco.mj_kinematics(self.model, self.data)
        p1, q1 = self.data.xpos[body1], self.data.xquat[body1]
        p2, q2 = self.data.xpos[body2], self.data.xquat[body2]
        q1_inv = np.zeros(4)
        mujoco.mju_negQuat(q1_inv, q1)
        rel_pos = np.zeros(3)
        mujoco.mju_rotVecQuat(rel_pos, p2 - p1, q1_inv)
        rel_quat = np.zeros(4)
        mujoco.mju_mulQuat(rel_quat, q1_inv, q2)
        data = self.model.eq_data[eq_id]
        data[0:3] = 0.0  # anchor at body2's origin
        data[3:6] = rel_pos  # relpose: body2 in body1's frame
        data[6:10] = rel_quat
        self.data.eq_active[eq_id] = 1

    def set_hand(self, xyz: np.ndarray) -> None:
        """Move the person's hand (a mocap body; it carries the block until the robot takes it)."""
        if not self.has_scene:
            raise RuntimeError("robot loaded without the handover scene")
        self.data.mocap_pos[self.model.body_mocapid[self._hand]] = np.asarray(xyz, float)

    def hand_position(self) -> np.ndarray:
        return self.data.mocap_pos[self.model.body_mocapid[self._hand]].copy()

    def block_position(self) -> np.ndarray:
        if not self.has_scene:
            raise RuntimeError("robot loaded without the handover scene")
        return self.data.xpos[self._block].copy()

    def respawn_block(self, hand_xyz: np.ndarray) -> None:
        """Put a fresh block in the person's hand (the next reach); the arm keeps its state."""
        if not self.has_scene:
            raise RuntimeError("robot loaded without the handover scene")
        self.release()
        hand = np.asarray(hand_xyz, dtype=float)
        self.set_hand(hand)
        jnt = self.model.body_jntadr[self._block]
        qadr, dadr = self.model.jnt_qposadr[jnt], self.model.jnt_dofadr[jnt]
        self.data.qpos[qadr : qadr + 7] = np.r_[hand, 1.0, 0.0, 0.0, 0.0]
        self.data.qvel[dadr : dadr + 6] = 0.0
        self._weld_to(self._weld_hand, self._hand, self._block)
        mujoco.mj_forward(self.model, self.data)

    def block_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The block's position (3,) and orientation (4,, w x y z) in the workspace frame."""
        if not self.has_scene:
            raise RuntimeError("robot loaded without the handover scene")
        return self.data.xpos[self._block].copy(), self.data.xquat[self._block].copy()

    def grasp(self) -> None:
        """Take the block: weld it to the gripper where it is, and the hand lets go."""
        if not self.has_scene:
            raise RuntimeError("robot loaded without the handover scene")
        self._weld_to(self._weld_gripper, self._gripper_body, self._block)
        self.data.eq_active[self._weld_hand] = 0
        self.holding = True

    def release(self) -> None:
        """Let go of the block (it falls under gravity onto whatever is below)."""
        if self.has_scene:
            self.data.eq_active[self._weld_gripper] = 0
        self.holding = False

    # ------------------------------------------------------------------ for the recorder
    def geoms(self) -> list[GeomInfo]:
        """The arm's primitive geoms: name, type, size, rgba, body and pose in the body frame."""
        out = []
        bodies = set(self.arm_body_ids)
        m = self.model
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            if b not in bodies or int(m.geom_type[g]) not in _GEOM_TYPES:
                continue
            out.append(
                GeomInfo(
                    name=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}",
                    type=_GEOM_TYPES[int(m.geom_type[g])],
                    size=m.geom_size[g].copy(),
                    rgba=m.geom_rgba[g].copy(),
                    body=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b),
                    pos=m.geom_pos[g].copy(),
                    quat=m.geom_quat[g].copy(),
                    mesh_file=self.desc.meshes.get(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b))
                    if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH) else None,
                )
            )
        return out

    def table_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The scene's table top: centre (3,) and half sizes (3,) in the workspace frame, or None."""
        g = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "table")
        if g < 0:
            return None
        return self.model.geom_pos[g].copy(), self.model.geom_size[g].copy()

    def body_names(self) -> list[str]:
        return [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, b) for b in self.arm_body_ids]

    def body_poses(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        """Arm bodies' names, world positions (B, 3) and quaternions (B, 4, w x y z)."""
        ids = self.arm_body_ids
        return self.body_names(), self.data.xpos[ids].copy(), self.data.xquat[ids].copy()


def _add_handover_scene(spec: mujoco.MjSpec, block_half_size: float, block_mass: float,
                        tool_body: str = GRIPPER_BODY) -> None:
    """Table, block, the person's hand (mocap) and the two welds, added around the arm."""
    world = spec.worldbody
    world.add_light(pos=[0.0, 0.6, 2.5], dir=[0.0, 0.0, -1.0], diffuse=[0.8, 0.8, 0.8])  # for MuJoCo renders
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.9, 0.9, 0.02],
        pos=[0.0, 0.6, -0.02],
        rgba=[0.55, 0.45, 0.35, 1.0],
        contype=1,
        conaffinity=1,
    )
    hand = world.add_body(name=HAND_BODY, mocap=True, pos=[0.0, 0.25, 0.15])
    hand.add_geom(
        type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.035, 0, 0], rgba=[0.95, 0.75, 0.6, 0.6], contype=0, conaffinity=0
    )
    h = block_half_size
    # The arm file sets inertiafromgeom="false", so the block's inertia is explicit too (solid cube).
    block = world.add_body(
        name=BLOCK_BODY,
        pos=[0.0, 0.25, 0.15],
        mass=block_mass,
        ipos=[0.0, 0.0, 0.0],
        inertia=[block_mass * (2 * h) ** 2 / 6.0] * 3,
        explicitinertial=True,
    )
    block.add_freejoint()
    block.add_geom(
        name="block",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[h, h, h],
        rgba=[0.9, 0.8, 0.1, 1.0],
        contype=1,
        conaffinity=1,
    )
    for name, body1 in ((WELD_GRIPPER, tool_body), (WELD_HAND, HAND_BODY)):
        spec.add_equality(
            name=name,
            type=mujoco.mjtEq.mjEQ_WELD,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            name1=body1,
            name2=BLOCK_BODY,
            active=False,
            data=[0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0],
        )
