"""The Unitree G1 with hands, compiled twice from one URDF: by MuJoCo (through ``MjSpec``) and by Pinocchio.

MuJoCo simulates; Pinocchio computes the dynamics the controller needs. Both load the same file, so the only thing
that has to be written down is how their joint orderings correspond (:class:`JointMap`); a test checks that the two
agree on the world positions of the hands, head and feet.

The pelvis rides a planar base (``base_x``, ``base_y``, ``base_yaw``: two actuated slides and a hinge) at standing
height: this is a humanoid upper body on a mobile base, not a walking robot. Nothing in the dynamics code assumes
the base is fixed; a floating base would only change the root joint here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np
import pinocchio as pin

from ctm_mcp.schemas.vocabulary import HANDS

from .assets import G1Files, find_g1_files

BASE_JOINTS = ("base_x", "base_y", "base_yaw")
#: The two bodies: ``planar`` rides an actuated planar base at standing height; ``floating`` has a free joint at the
#: pelvis, no base actuators, and stands on its feet.
BASES = ("planar", "floating")
FLOATING_JOINT = "floating_base"

LEG_JOINTS = tuple(
    f"{side}_{j}_joint"
    for side in HANDS
    for j in ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
)
WAIST_JOINTS = ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")
ARM_JOINTS = {
    side: tuple(
        f"{side}_{j}_joint"
        for j in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
    )
    for side in HANDS
}
FINGER_JOINTS = {
    side: tuple(
        f"{side}_hand_{j}_joint"
        for j in ("thumb_0", "thumb_1", "thumb_2", "index_0", "index_1", "middle_0", "middle_1")
    )
    for side in HANDS
}
PALM_BODY = {side: f"{side}_hand_palm_link" for side in HANDS}
TOUCH_LINKS = {
    side: tuple(f"{side}_hand_{link}_link" for link in ("palm", "thumb_2", "index_1", "middle_1")) for side in HANDS
}
HEAD_BODY = "head_link"
CAMERA_BODY = "d435_link"
FOOT_BODIES = ("left_ankle_roll_link", "right_ankle_roll_link")

# A slightly crouched stance (knees 0.3 rad) that the leg controller holds while the base moves.
STANDING_POSTURE_RAD = {
    "left_hip_pitch_joint": -0.1, "right_hip_pitch_joint": -0.1,
    "left_knee_joint": 0.3, "right_knee_joint": 0.3,
    "left_ankle_pitch_joint": -0.2, "right_ankle_pitch_joint": -0.2,
}
# Arms at rest: upper arm down and slightly out, forearm pointing down and forward, hand open (the URDF's zero is
# the open hand); the hands then stay behind a surface's edge at the working distance and below its top.
REST_ARM_RAD = {
    "left": {"left_shoulder_roll_joint": 0.2, "left_elbow_joint": 1.4},
    "right": {"right_shoulder_roll_joint": -0.2, "right_elbow_joint": 1.4},
}

# Collision bits. Robot geoms touch objects and furniture but not each other or the floor (the base carries the
# weight; the feet hover a millimetre above the floor), objects touch everything.
OBJECT_BIT, ROBOT_BIT, FURNITURE_BIT, FLOOR_BIT = 1, 2, 4, 8
ROBOT_CONTACT = (ROBOT_BIT, OBJECT_BIT | FURNITURE_BIT)
OBJECT_CONTACT = (OBJECT_BIT, OBJECT_BIT | ROBOT_BIT | FURNITURE_BIT | FLOOR_BIT)
FURNITURE_CONTACT = (FURNITURE_BIT, OBJECT_BIT | ROBOT_BIT)
FLOOR_CONTACT = (FLOOR_BIT, OBJECT_BIT)

TIMESTEP_S = 0.002
# Joint armature stands in for the motors' reflected inertia; without it the 1e-6 kg m^2 finger links make the
# hand's PD loop stiff enough to diverge (seen within 20 ms under Euler).
FINGER_ARMATURE = 0.002
BODY_ARMATURE = 0.05
BASE_FORCE_LIMIT_N = 600.0
BASE_TORQUE_LIMIT_NM = 250.0
HAND_FRICTION = 1.2


@dataclass(frozen=True)
class JointMap:
    """How MuJoCo's and Pinocchio's generalised coordinates correspond, by joint name.

    All arrays are index arrays: ``pin_q[i]`` is the Pinocchio configuration index of MuJoCo qpos entry
    ``mj_q[i]``; likewise for velocities. The robot's coordinates only; object free joints are not mapped.
    """

    names: tuple[str, ...]       # Pinocchio velocity order, base joints first
    mj_q: np.ndarray
    mj_v: np.ndarray
    pin_q: np.ndarray
    pin_v: np.ndarray
    mj_actuator: np.ndarray      # actuator index driving each name's dof, in the same order

    def mj_to_pin_q(self, qpos: np.ndarray, out: np.ndarray) -> np.ndarray:
        out[self.pin_q] = qpos[self.mj_q]
        return out

    def mj_to_pin_v(self, qvel: np.ndarray, out: np.ndarray) -> np.ndarray:
        out[self.pin_v] = qvel[self.mj_v]
        return out

    def index(self, names: tuple[str, ...] | list[str]) -> np.ndarray:
        """Positions of the given joints in the Pinocchio velocity order."""
        lookup = {n: i for i, n in enumerate(self.names)}
        return np.array([lookup[n] for n in names], dtype=int)


@dataclass(frozen=True)
class FloatingJointMap:
    """MuJoCo's and Pinocchio's coordinates of the floating G1.

    The pelvis pose is MuJoCo's free joint (position, quaternion w first; linear velocity in the world frame,
    angular velocity in the pelvis frame) and Pinocchio's free flyer (position, quaternion w last; both velocities
    in the pelvis frame). The actuated joints map by name, as in :class:`JointMap`; ``names`` lists them in
    Pinocchio's velocity order, which starts after the flyer's six dofs.
    """

    names: tuple[str, ...]
    mj_q: np.ndarray
    mj_v: np.ndarray
    pin_q: np.ndarray
    pin_v: np.ndarray
    mj_actuator: np.ndarray
    base_qadr: int
    base_dadr: int

    def mj_to_pin_q(self, qpos: np.ndarray, out: np.ndarray) -> np.ndarray:
        a = self.base_qadr
        out[0:3] = qpos[a:a + 3]
        out[3:6] = qpos[a + 4:a + 7]
        out[6] = qpos[a + 3]
        out[self.pin_q] = qpos[self.mj_q]
        return out

    def mj_to_pin_v(self, qpos: np.ndarray, qvel: np.ndarray, out: np.ndarray) -> np.ndarray:
        a, d = self.base_qadr, self.base_dadr
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, qpos[a + 3:a + 7])
        mujoco.mju_mulMatTVec3(out[0:3], rot, qvel[d:d + 3])   # Rᵀ v: the world velocity in the pelvis frame
        out[3:6] = qvel[d + 3:d + 6]
        out[self.pin_v] = qvel[self.mj_v]
        return out

    def index(self, names: tuple[str, ...] | list[str]) -> np.ndarray:
        """Positions of the given joints in the Pinocchio velocity order (the flyer's six dofs come first)."""
        lookup = {n: i for i, n in enumerate(self.names)}
        return np.array([6 + lookup[n] for n in names], dtype=int)


def build_floating_joint_map(model: mujoco.MjModel, pmodel: pin.Model) -> FloatingJointMap:
    """Match the floating G1's MuJoCo joints to Pinocchio's by name; the free flyer to the free joint."""
    actuator_of = {model.actuator(a).name: a for a in range(model.nu)}
    names, mj_q, mj_v, pin_q, pin_v, act = [], [], [], [], [], []
    for jid in range(2, pmodel.njoints):             # 0 is the universe, 1 the free flyer
        name = pmodel.names[jid]
        joint = model.joint(name)
        names.append(name)
        mj_q.append(joint.qposadr[0])
        mj_v.append(joint.dofadr[0])
        pin_q.append(pmodel.joints[jid].idx_q)
        pin_v.append(pmodel.joints[jid].idx_v)
        act.append(actuator_of[name])
    base = model.joint(FLOATING_JOINT)
    as_int = lambda xs: np.asarray(xs, dtype=int)  # noqa: E731
    return FloatingJointMap(tuple(names), as_int(mj_q), as_int(mj_v), as_int(pin_q), as_int(pin_v), as_int(act),
                            int(base.qposadr[0]), int(base.dofadr[0]))


def _urdf_text(files: G1Files) -> str:
    text = files.urdf.read_text()
    text = re.sub(r"package://[^\"]*/meshes/", "", text)
    compiler = (
        '<mujoco><compiler meshdir="." discardvisual="false" fusestatic="false" balanceinertia="true"/></mujoco>'
    )
    return re.sub(r"(<robot [^>]*>)", r"\1" + compiler, text, count=1)


@cache
def _mesh_assets(files: G1Files) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in files.mesh_dir.glob("*.STL")}


def _euler_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.array([roll, pitch, yaw]), "xyz")
    return quat


@cache
def _robot_geometry(files: G1Files) -> tuple[dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], float]:
    """Box sites that enclose each touch link's collision geom, and the standing pelvis height.

    Computed once from a bare compile of the URDF: a touch sensor counts contacts inside its site's volume, so the
    site must enclose the link's collision mesh, whose extent only the compiler knows.
    """
    spec = mujoco.MjSpec.from_string(_urdf_text(files), assets=_mesh_assets(files))
    model = spec.compile()
    data = mujoco.MjData(model)
    sites: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for link in (name for side in HANDS for name in TOUCH_LINKS[side]):
        body = model.body(link).id
        geom = next(g for g in range(model.ngeom) if model.geom_bodyid[g] == body and model.geom_contype[g])
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[geom])
        center = model.geom_pos[geom] + rot.reshape(3, 3) @ model.geom_aabb[geom, :3]
        sites[link] = (center, model.geom_quat[geom].copy(), model.geom_aabb[geom, 3:] + 0.004)
    for name, value in STANDING_POSTURE_RAD.items():
        data.qpos[model.joint(name).qposadr[0]] = value
    mujoco.mj_kinematics(model, data)
    foot_bottom = min(
        data.geom_xpos[g][2] - model.geom_rbound[g]
        for g in range(model.ngeom)
        if model.geom_contype[g] and model.body(model.geom_bodyid[g]).name in FOOT_BODIES
    )
    return sites, float(-foot_bottom + 0.001)


#: The floating body's friction is ten times harder than ``set_physics_options``'s (MuJoCo's ratio of frictional to
#: normal constraint impedance, elliptic cones). Under its soft friction a held object creeps through the fingers
#: under any tangential load, however far inside its friction cone: the apple, every contact within half of it, crept
#: 1.5 mm/s down the hand and was out of it in 20 s, held still or carried (a can rides out a walk, the apple did
#: not). At 100 it creeps about 0.1 mm/s. Normal stiffness is unchanged, and a grip that exceeds its friction still
#: slips. (The noslip pass stops the creep altogether, but holds light objects in the opened hand: a sponge pinched
#: between the thumb's first two links was dragged off the surface.)
FLOATING_IMPRATIO = 100.0


def robot_spec(files: G1Files | None = None, base: str = "planar") -> mujoco.MjSpec:
    """The G1 as an ``MjSpec``: its base (see ``BASES``), motors, armature, touch sensors and the head camera.

    The kitchen and its objects are added to this spec's world by :mod:`.kitchen` before it is compiled. The
    floating body's geoms also collide with the floor: its feet stand on it, and any other link on it is a fall.
    """
    if base not in BASES:
        raise ValueError(f"unknown base {base!r}; one of {', '.join(BASES)}")
    files = files or find_g1_files()
    touch_sites, pelvis_height_m = _robot_geometry(files)
    robot = mujoco.MjSpec.from_string(_urdf_text(files), assets=_mesh_assets(files))
    set_physics_options(robot)

    pelvis = robot.body("pelvis")
    pelvis.pos = [0.0, 0.0, pelvis_height_m]
    if base == "floating":
        pelvis.add_freejoint(name=FLOATING_JOINT)
        robot.option.impratio = FLOATING_IMPRATIO
    else:
        for name, axis, kind in (
            ("base_x", (1, 0, 0), mujoco.mjtJoint.mjJNT_SLIDE),
            ("base_y", (0, 1, 0), mujoco.mjtJoint.mjJNT_SLIDE),
            ("base_yaw", (0, 0, 1), mujoco.mjtJoint.mjJNT_HINGE),
        ):
            pelvis.add_joint(name=name, type=kind, axis=list(axis), armature=1.0)

    limits = _urdf_effort_limits(files)
    for joint in robot.joints:
        if joint.name in BASE_JOINTS or joint.name == FLOATING_JOINT:
            continue
        is_finger = "_hand_" in joint.name
        joint.armature = FINGER_ARMATURE if is_finger else BODY_ARMATURE
        joint.damping = [0.01 if is_finger else 0.1, 0.0, 0.0]
    for geom in robot.geoms:
        if geom.contype == 0 and geom.conaffinity == 0:
            continue  # a visual mesh
        geom.contype, geom.conaffinity = ROBOT_CONTACT
        if base == "floating":
            geom.conaffinity |= FLOOR_BIT
        # The collision meshes duplicate the visual ones: keep them out of the rendered groups (0-2), which
        # halves the triangles the offscreen renderer draws.
        geom.group = 3
        if "_hand_" in geom.parent.name:
            geom.friction = [HAND_FRICTION, 0.01, 0.0005]
            geom.condim = 4

    for link, (pos, quat, half) in touch_sites.items():
        robot.body(link).add_site(
            name=f"{link}_touch", type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, quat=quat, size=half,
            rgba=[0, 0, 0, 0], group=4,
        )
        robot.add_sensor(
            name=f"{link}_touch", type=mujoco.mjtSensor.mjSENS_TOUCH, objtype=mujoco.mjtObj.mjOBJ_SITE,
            objname=f"{link}_touch",
        )

    # MuJoCo cameras look along their -z with +y up; the D435 frame has x forward, so turn x -> -z, z -> +y.
    camera = robot.body(CAMERA_BODY)
    camera.add_camera(name="head", quat=[0.5, 0.5, -0.5, -0.5], fovy=58.0, resolution=[640, 480])

    if base == "planar":
        for name in BASE_JOINTS:
            limit = BASE_TORQUE_LIMIT_NM if name == "base_yaw" else BASE_FORCE_LIMIT_N
            _add_motor(robot, name, limit)
    for name, limit in limits.items():
        _add_motor(robot, name, limit)
    return robot


def _add_motor(spec: mujoco.MjSpec, joint: str, effort_limit: float) -> None:
    # ctrl is the PWM duty in [-1, 1]; the gear turns a full duty into the joint's rated effort.
    spec.add_actuator(
        name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT, gear=[effort_limit, 0, 0, 0, 0, 0],
        ctrllimited=1, ctrlrange=[-1.0, 1.0],
    )


@cache
def _urdf_effort_limits(files: G1Files) -> dict[str, float]:
    """Each revolute joint's URDF ``<limit effort>``, in URDF order, as MuJoCo's URDF parser reads it (the joint's
    ``actfrcrange``); joints without one are left out."""
    spec = mujoco.MjSpec.from_string(_urdf_text(files))  # parsed, not compiled: no meshes needed
    return {j.name: float(j.actfrcrange[1]) for j in spec.joints
            if j.type == mujoco.mjtJoint.mjJNT_HINGE and j.actfrcrange[1] > 0}


def set_physics_options(spec: mujoco.MjSpec) -> None:
    """Integrator and contact settings under which a friction grasp with the G1 hand is stable."""
    spec.option.timestep = TIMESTEP_S
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    # Sparse constraint Jacobians: MuJoCo's automatic choice picks dense below 60 dofs, but with a grasp's contacts
    # the sparse path measured ~20 % faster per step here.
    spec.option.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
    # Objects at rest go to sleep: their contacts with the furniture are skipped until something touches them
    # (a quarter of a step's cost with a few objects on the table).
    spec.option.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)


def build_pinocchio(files: G1Files | None = None, base: str = "planar") -> pin.Model:
    """The same URDF in Pinocchio, with the planar base as a composite root joint (x, y, yaw), or a free flyer.

    The free flyer's configuration is the pelvis pose (x, y, z, then the quaternion x, y, z, w): the same pose as
    MuJoCo's free joint, whose quaternion is w first (:class:`FloatingJointMap` converts).
    """
    files = files or find_g1_files()
    if base == "floating":
        return pin.buildModelFromUrdf(str(files.urdf), pin.JointModelFreeFlyer())
    root = pin.JointModelComposite()
    root.addJoint(pin.JointModelPX())
    root.addJoint(pin.JointModelPY())
    root.addJoint(pin.JointModelRZ())
    pmodel = pin.buildModelFromUrdf(str(files.urdf), root)
    # MuJoCo holds the pelvis at standing height through the body's position; Pinocchio through the root placement.
    pmodel.jointPlacements[1] = pin.SE3(np.eye(3), np.array([0.0, 0.0, standing_pelvis_height_m(files)]))
    return pmodel


def standing_pelvis_height_m(files: G1Files | None = None) -> float:
    """Pelvis height at which the feet of the standing posture hover a millimetre above the floor."""
    return _robot_geometry(files or find_g1_files())[1]


def build_joint_map(model: mujoco.MjModel, pmodel: pin.Model) -> JointMap:
    """Match MuJoCo joints to Pinocchio joints by name; the base composite maps to the three base joints."""
    names: list[str] = []
    mj_q, mj_v, pin_q, pin_v, act = [], [], [], [], []
    actuator_of = {model.actuator(a).name: a for a in range(model.nu)}
    for jid in range(1, pmodel.njoints):
        pjoint = pmodel.joints[jid]
        pname = pmodel.names[jid]
        parts = BASE_JOINTS if pname == "root_joint" else (pname,)
        for k, name in enumerate(parts):
            mj_joint = model.joint(name)
            names.append(name)
            mj_q.append(mj_joint.qposadr[0])
            mj_v.append(mj_joint.dofadr[0])
            pin_q.append(pjoint.idx_q + k)
            pin_v.append(pjoint.idx_v + k)
            act.append(actuator_of[name])
    as_int = lambda xs: np.asarray(xs, dtype=int)  # noqa: E731
    return JointMap(tuple(names), as_int(mj_q), as_int(mj_v), as_int(pin_q), as_int(pin_v), as_int(act))


def apply_armature(pmodel: pin.Model, model: mujoco.MjModel, jmap: JointMap) -> None:
    """Give Pinocchio the same joint armature MuJoCo simulates, so M(q) agrees between the two."""
    pmodel.armature[jmap.pin_v] = model.dof_armature[jmap.mj_v]
