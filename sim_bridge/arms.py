"""Robot arms for the handover scene and where their base stands.

Three arms, chosen by name (``--robot``):

* ``light``: the project's own 6-joint arm of primitive geoms (``assets/arm.xml``); loads in
  milliseconds, so the tests use it.
* ``panda``: Franka Emika Panda (7 joints) from the ``example-robot-data`` package (URDF, STL
  collision meshes), fingers fixed half open; the tool point is ``panda_hand_tcp`` between the
  fingertips.
* ``ur5``: Universal Robots UR5 (6 joints) from the same package; a short tool (a 10 cm flange
  block) ends at the tool point.

One description is read twice: by pinocchio (``buildModelFromXML``/``buildModelFromMJCF``) for
kinematics and dynamics and by MuJoCo (``MjSpec``; it compiles URDF and reads the STL collision
meshes, not the .dae visuals) for physics, both with the same joint order. Nothing is fetched at
run time: the URDF and meshes are files of the installed package.

The base pose :class:`BasePose` ``(x, y, z, yaw)`` places the arm's root frame in the workspace
frame (metres; yaw in degrees about +z). Both models get it: MuJoCo as the root body's pose,
pinocchio by premultiplying the placements of the joints and frames hanging off the universe,
``oMi' = T_base oMi``, so forward kinematics agree (checked to 1e-9 in the tests).

:func:`place_base` (``--robot-base auto``) searches the table plane for a base position from
which every given point (the goal set and the hand paths the forecast covers) lies inside the
arm's reach shell ``r_min <= |p - c(base)| <= r_max`` (points under the floor ``z_min`` count
lifted onto it, where the controller clamps them), with the base at least
``clearance`` from every point horizontally (the robot does not stand on a bowl or in the hand's
way). Among admissible positions it takes the one with the largest smallest margin
``min_p min(r_max - d_p, d_p - r_min)``; the yaw turns the arm's home posture
towards the points' centroid. :class:`PlacementError` says how far the best candidate misses
when none is admissible.
"""
from __future__ import annotations

import importlib.metadata
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

TOOL_SITE = "gripper"  # MuJoCo site and pinocchio frame of the tool point, whatever the arm
ROBOT_PACKAGE = "example-robot-data"
ROBOT_PACKAGE_PREFIX = "package://example-robot-data/robots"


class PlacementError(ValueError):
    """No base pose reaches what it must; the message says what is out of reach and by how much."""


@dataclass(frozen=True)
class BasePose:
    """Where the arm's root frame stands: position (m) and yaw (degrees about +z)."""

    x: float
    y: float
    z: float = 0.0
    yaw_deg: float = 0.0

    def transform(self) -> pin.SE3:
        yaw = math.radians(self.yaw_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        return pin.SE3(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([self.x, self.y, self.z]))

    def quat_wxyz(self) -> list[float]:
        half = math.radians(self.yaw_deg) / 2.0
        return [math.cos(half), 0.0, 0.0, math.sin(half)]

    def text(self) -> str:
        return f"{self.x:.3f},{self.y:.3f},{self.z:.3f},{self.yaw_deg:.1f}"


def parse_base(text: str) -> BasePose | str:
    """``"x,y,z,yaw"`` (yaw in degrees) as a :class:`BasePose`, or ``"auto"``; ValueError otherwise."""
    if text.strip().lower() == "auto":
        return "auto"
    parts = text.split(",")
    if len(parts) != 4:
        raise ValueError(f"--robot-base wants x,y,z,yaw (metres, degrees) or auto, got {text!r}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"--robot-base wants four numbers x,y,z,yaw, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"--robot-base values must be finite, got {text!r}")
    return BasePose(*values)


@dataclass(frozen=True)
class ArmDescription:
    """What the controller needs to know of one arm besides its model files."""

    name: str
    home_q: np.ndarray  # (nq,) ready posture: the IK posture target and the reset pose
    shoulder_frame: str  # pinocchio frame at the centre of the reach shell
    base_body: str  # MuJoCo body whose subtree is the arm (drawn, mirrored)
    tool_body: str  # MuJoCo body that carries the tool site (the block is welded to it)
    r_min: float
    r_max: float  # below full stretch, so boundary targets are reached without a singular arm
    default_base: BasePose
    kp: np.ndarray  # (nq,) position servo gains, N m/rad
    kv: np.ndarray  # (nq,) servo damping, N m s/rad
    force: np.ndarray  # (nq,) torque limits, N m
    qdot_max: np.ndarray  # (nq,) joint speed limits, rad/s
    tool_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # tool site in tool_body
    z_min: float = 0.03
    meshes: dict = field(default_factory=dict)  # MuJoCo body name -> STL file (for the recorder)


def _package_robots() -> Path:
    try:
        dist = importlib.metadata.distribution(ROBOT_PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        raise FileNotFoundError(f"the {ROBOT_PACKAGE} package is not installed (pip install {ROBOT_PACKAGE})") from None
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
    if not root.is_dir():
        raise FileNotFoundError(f"{ROBOT_PACKAGE} is installed but has no robots folder at {root}")
    return root


_PANDA = dict(
    urdf="panda_description/urdf/panda.urdf", fixed=("panda_finger_joint1", "panda_finger_joint2"),
    finger_open=0.03,
    desc=dict(
        name="panda",
        home_q=np.array([0.0, -0.5, 0.0, -2.2, 0.0, 1.7, 0.785]),
        shoulder_frame="panda_link2", base_body="panda_link0", tool_body="panda_hand", tool_offset=(0.0, 0.0, 0.1034),
        r_min=0.25, r_max=0.78, default_base=BasePose(0.0, 1.05, 0.0, -90.0),
        kp=np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0]),
        kv=np.array([50.0, 50.0, 50.0, 50.0, 20.0, 12.0, 4.0]),
        force=np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]),
        qdot_max=np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]),
    ),
)
_UR5 = dict(
    urdf="ur_description/urdf/ur5_robot.urdf", fixed=(), finger_open=0.0,
    desc=dict(
        name="ur5",
        home_q=np.array([0.0, -1.4, 1.9, -2.07, -1.5708, 0.0]),
        shoulder_frame="upper_arm_link", base_body="base_link", tool_body="wrist_3_link", tool_offset=(0.0, 0.18, 0.0),
        r_min=0.25, r_max=0.85, default_base=BasePose(0.0, 1.05, 0.0, -87.0),
        kp=np.array([1500.0, 1500.0, 1000.0, 200.0, 200.0, 100.0]),
        kv=np.array([80.0, 80.0, 60.0, 10.0, 10.0, 5.0]),
        force=np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0]),
        qdot_max=np.array([2.0, 2.0, 2.5, 3.0, 3.0, 3.0]),
    ),
)
_LIGHT = ArmDescription(
    name="light", home_q=np.array([0.0, -0.2, 2.15, 0.0, 1.55, 0.0]), shoulder_frame="upper_arm", base_body="base",
    tool_body="gripper_body", r_min=0.20, r_max=0.90, default_base=BasePose(0.0, 1.05, 0.0, 0.0),
    kp=np.array([800.0, 800.0, 500.0, 60.0, 60.0, 30.0]), kv=np.array([40.0, 40.0, 25.0, 3.0, 3.0, 1.5]),
    force=np.array([150.0, 150.0, 100.0, 20.0, 20.0, 10.0]), qdot_max=np.full(6, 2.5),
)
ARMS = ("panda", "ur5", "light")


def light_xml_path() -> Path:
    """Path of the project's own light arm (package data)."""
    return Path(str(resources.files("intentd.sim_bridge") / "assets" / "arm.xml"))


def _urdf_text(entry: dict) -> tuple[str, dict]:
    """The package URDF with absolute mesh paths, fixed fingers and MuJoCo compiler options."""
    root = _package_robots()
    tree = ET.fromstring((root / entry["urdf"]).read_text())
    for j in tree.iter("joint"):
        if j.get("name") in entry["fixed"]:
            j.set("type", "fixed")
            origin = j.find("origin")
            axis = np.array([float(v) for v in j.find("axis").get("xyz").split()])
            xyz = np.array([float(v) for v in origin.get("xyz").split()]) + entry["finger_open"] * axis
            origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
            for tag in ("limit", "mimic", "axis", "dynamics", "safety_controller"):
                for e in j.findall(tag):
                    j.remove(e)
    meshes = {}
    for link in tree.iter("link"):
        for m in link.iter("mesh"):
            m.set("filename", m.get("filename").replace(ROBOT_PACKAGE_PREFIX, str(root)))
        collision = link.find("collision/geometry/mesh")
        if collision is not None and collision.get("filename", "").lower().endswith(".stl"):
            meshes[link.get("name")] = collision.get("filename")
    # MuJoCo's URDF options: collision geoms only (STL; the .dae visuals cannot be read), keep every
    # link as a body (the tool body is a fixed link), and tolerate the packages' tiny inertias.
    mj = ET.SubElement(tree, "mujoco")
    ET.SubElement(mj, "compiler", discardvisual="true", fusestatic="false", strippath="false", balanceinertia="true")
    return ET.tostring(tree, encoding="unicode"), meshes


def _place_pinocchio(model: pin.Model, T: pin.SE3, keep: tuple[str, ...] = ()) -> None:
    """Premultiply everything attached to the universe by ``T`` (moves the whole arm), except the
    frames named in ``keep`` (a mount that stays put)."""
    for j in range(1, model.njoints):
        if model.parents[j] == 0:
            model.jointPlacements[j] = T * model.jointPlacements[j]
    for f in range(model.nframes):
        frame = model.frames[f]
        if frame.parentJoint == 0 and f > 0 and frame.name not in keep:
            frame.placement = T * frame.placement
            model.frames[f] = frame


def build_arm(name: str = "light", base: BasePose | None = None) -> tuple[mujoco.MjSpec, pin.Model, ArmDescription]:
    """The MuJoCo spec (no scene yet), the pinocchio model and the description of arm ``name``.

    Both models carry the tool site/frame ``gripper`` and stand at ``base`` (default: the arm's
    ``default_base``). Raises ValueError for an unknown name, FileNotFoundError without the package.
    """
    if name == "light":
        desc = _LIGHT
        path = light_xml_path()
        pin_model = pin.buildModelFromMJCF(str(path))
        spec = mujoco.MjSpec.from_file(str(path))
        base = base or desc.default_base
        file_base = desc.default_base  # arm.xml stands at the default base
        _place_pinocchio(pin_model, base.transform() * file_base.transform().inverse(), keep=("table_mount",))
        body = spec.body(desc.base_body)
        body.pos = [base.x, base.y, base.z]
        body.quat = base.quat_wxyz()
        return spec, pin_model, desc
    entries = {"panda": _PANDA, "ur5": _UR5}
    if name not in entries:
        raise ValueError(f"unknown robot {name!r}: choose one of {', '.join(ARMS)}")
    entry = entries[name]
    urdf, meshes = _urdf_text(entry)
    desc = ArmDescription(**entry["desc"], meshes=meshes)
    base = base or desc.default_base
    pin_model = pin.buildModelFromXML(urdf)
    spec = mujoco.MjSpec.from_string(urdf)
    root = spec.body(desc.base_body)
    root.pos = [base.x, base.y, base.z]
    root.quat = base.quat_wxyz()
    _place_pinocchio(pin_model, base.transform())
    # The tool point: a MuJoCo site and a pinocchio frame at the same place on the tool body.
    tool_body = spec.body(desc.tool_body)
    tool_body.add_site(name=TOOL_SITE, pos=list(desc.tool_offset), size=[0.01, 0, 0], rgba=[1, 0, 0, 1])
    if name == "ur5":  # a plain tool block from the flange to the tool point, so something is seen holding the block
        half = desc.tool_offset[1] / 2.0
        tool_body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, half, 0.02], pos=[0.0, half, 0.0],
                           rgba=[0.3, 0.3, 0.33, 1.0], contype=0, conaffinity=0, mass=0.0)
    parent = pin_model.getFrameId(desc.tool_body)
    f = pin_model.frames[parent]
    pin_model.addFrame(pin.Frame(TOOL_SITE, f.parentJoint, parent, f.placement * pin.SE3(np.eye(3), np.array(desc.tool_offset)),
                                 pin.FrameType.OP_FRAME))
    # Servos, joint damping and armature (the URDFs carry none MuJoCo uses), no arm contacts.
    names = [pin_model.names[i] for i in range(1, pin_model.njoints)]
    for i, joint in enumerate(names):
        j = spec.joint(joint)
        j.damping = [2.0, 0.0, 0.0]
        j.armature = 0.1
        spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                          gainprm=[desc.kp[i]] + [0.0] * 9, biasprm=[0.0, -desc.kp[i], -desc.kv[i]] + [0.0] * 7,
                          gaintype=mujoco.mjtGain.mjGAIN_FIXED, biastype=mujoco.mjtBias.mjBIAS_AFFINE,
                          forcelimited=True, forcerange=[-desc.force[i], desc.force[i]])
    for g in spec.geoms:
        g.contype = 0
        g.conaffinity = 0
    # discardvisual drops geoms that cannot collide at compile time: the parser has left the .dae
    # visuals out already, and the collision meshes just made non-colliding must stay (drawn, massless).
    spec.compiler.discardvisual = False
    spec.option.timestep = 0.002
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    return spec, pin_model, desc


# ---------------------------------------------------------------------- reachability
def shoulder_offset(name: str) -> np.ndarray:
    """The shoulder (reach-shell centre) in the base frame, from the arm at its default base."""
    _, model, desc = build_arm(name)
    data = model.createData()
    pin.framesForwardKinematics(model, data, desc.home_q)
    world = data.oMf[model.getFrameId(desc.shoulder_frame)].translation
    home_tool = data.oMf[model.getFrameId(TOOL_SITE)].translation
    T = desc.default_base.transform().inverse()
    return np.concatenate([T.act(world), T.act(home_tool)])


@dataclass(frozen=True)
class Reach:
    """How ``points`` sit in the reach shell of an arm at ``base``."""

    base: BasePose
    inside: np.ndarray  # (N,) bool
    beyond_m: np.ndarray  # (N,) how far each point is outside the shell or under the floor (0 inside)

    @property
    def all_inside(self) -> bool:
        return bool(np.all(self.inside))


def _above_floor(points: np.ndarray, desc: ArmDescription) -> np.ndarray:
    """Points (N, 3) lifted to the arm's floor: the controller meets a hand on the table just above it."""
    p = np.atleast_2d(np.asarray(points, float)).copy()
    p[:, 2] = np.maximum(p[:, 2], desc.z_min)
    return p


def reach_of(points: np.ndarray, base: BasePose, desc: ArmDescription, shoulder_in_base: np.ndarray) -> Reach:
    """Inside/outside and the miss distance of each point (N, 3) for an arm standing at ``base``."""
    p = _above_floor(points, desc)
    centre = base.transform().act(shoulder_in_base)
    d = np.linalg.norm(p - centre, axis=1)
    beyond = np.maximum.reduce([d - desc.r_max, desc.r_min - d, np.zeros(len(p))])
    return Reach(base=base, inside=beyond <= 1e-9, beyond_m=beyond)


def place_base(points: np.ndarray, name: str, *, z: float = 0.0, clearance: float = 0.12,
               step: float = 0.05) -> BasePose:
    """The base pose that keeps every point (N, 3) in reach with the largest margin (module doc).

    Raises PlacementError, naming how far the best candidate leaves points out, when none is admissible.
    """
    p = np.atleast_2d(np.asarray(points, float))
    if p.size == 0 or not np.all(np.isfinite(p)):
        raise PlacementError("no points to place the robot base for")
    _, _, desc = build_arm(name)
    p_all = _above_floor(p, desc)
    # One point per 2 cm cell for the search (hand paths are dense); the final check takes them all.
    p = np.unique(np.round(p_all / 0.02), axis=0, return_index=True)[1]
    p = p_all[np.sort(p)]
    offsets = shoulder_offset(name)
    shoulder, home_tool = offsets[:3], offsets[3:]
    lo, hi = p[:, :2].min(0) - desc.r_max, p[:, :2].max(0) + desc.r_max
    xs, ys = np.arange(lo[0], hi[0] + step, step), np.arange(lo[1], hi[1] + step, step)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    # The shoulder's horizontal offset turns with yaw, but its height does not; the shell test is
    # made for the shoulder above the candidate (the arms' shoulders sit on the base axis, |xy| ~ 0).
    centre = np.column_stack([grid, np.full(len(grid), z + shoulder[2])])
    d = np.linalg.norm(p[None, :, :] - centre[:, None, :], axis=2)  # (C, N)
    margin = np.minimum(desc.r_max - d, d - desc.r_min)
    worst = margin.min(axis=1)
    horizontal = np.linalg.norm(p[None, :, :2] - grid[:, None, :], axis=2).min(axis=1)
    admissible = (worst > 0) & (horizontal >= clearance)
    if not np.any(admissible):
        clear = horizontal >= clearance
        pool = np.flatnonzero(clear) if np.any(clear) else np.arange(len(grid))
        best = pool[int(np.argmax(worst[pool]))]
        out = int(np.sum(margin[best] <= 0))
        span = p.max(0) - p.min(0)
        raise PlacementError(
            f"no base placement for the {name} reaches all {len(p_all)} points: they span "
            f"{span[0]:.2f} x {span[1]:.2f} x {span[2]:.2f} m, the arm reaches {desc.r_min:.2f}-{desc.r_max:.2f} m "
            f"from its shoulder; the best base ({grid[best][0]:.2f}, {grid[best][1]:.2f}) still leaves {out} points "
            f"out, the farthest by {-worst[best]:.2f} m (use a longer arm, fewer goals or an explicit --robot-base)")
    home_bearing = math.atan2(home_tool[1] - shoulder[1], home_tool[0] - shoulder[0])
    candidates = np.flatnonzero(admissible)
    for best in candidates[np.argsort(-worst[candidates])][:50]:
        bx, by = grid[best]
        towards = p[:, :2].mean(0) - grid[best]
        yaw = math.degrees(math.atan2(towards[1], towards[0]) - home_bearing)
        pose = BasePose(float(round(bx, 4)), float(round(by, 4)), float(z), float(round((yaw + 180.0) % 360.0 - 180.0, 2)))
        if reach_of(p_all, pose, desc, shoulder).all_inside:  # with the shoulder's true (yawed) offset
            return pose
    raise PlacementError(f"no base placement for the {name} keeps all {len(p_all)} points in reach once the "
                         f"shoulder's offset from the base axis is counted (use an explicit --robot-base)")
