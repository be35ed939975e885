"""What the thinking layer sees: sensor reads from the simulation, and the tool call being gated, as plain arrays.

The robot layer reads; the thinking layer (``ctm/``) encodes. Nothing here knows about PyTorch or MCP.

* RGB-D at 64×64 from the head camera turned toward the call's target (:func:`gaze_point`), a 35° view (MuJoCo
  offscreen, ``MUJOCO_GL=egl``), one lit pass, the robot's body hidden but for its arms and hands
  (:meth:`CameraRig.sensor_frame`).
* Proprioception: joint positions, velocities and commanded torques (as a fraction of each motor's rating) of the
  43 body joints, and the base's pose and velocity.
* Touch: the eight palm and fingertip touch sensors (log-compressed newtons) and whether each hand holds something.
* Balance: the pelvis IMU (angular velocity in the pelvis frame, gravity's direction in it) and the floor's normal
  force on each foot as a fraction of the robot's weight (:func:`balance`). On the planar body they read a level
  pelvis turning about z and feet that carry no weight. They are in the frame (and the robot state) for the
  floating body; the shipped gate's network does not take them yet.
* Audio: a microphone buffer. The simulation has no sound source, so it is silence unless a caller supplies one.
* The call: tool id and its arguments expressed in the robot's base frame (see :func:`call_features`; each motion
  tool encodes its own part). This input is our extension: the paper's CTM sees no tool call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ctm_mcp.schemas.vocabulary import GATED_TOOLS

from .catalog import LOCATIONS
from .kitchen import surface_frame
from .model import BASE_JOINTS, HANDS, TOUCH_LINKS
from .sim import Simulation
from .skills.look import CameraRig

if TYPE_CHECKING:
    from .tools import CallTarget, MotionCall

IMAGE_SIZE = 64
#: The gaze's vertical field of view: at the usual 0.6-1.2 m from the head a 35 degree view is 0.4-0.8 m across,
#: so a can is 6-10 pixels wide at 64 x 64 and a neighbour a few centimetres from it is pixels away, not merged.
GAZE_FOVY_DEG = 35.0
#: Where on a location's surface the gaze rests: this far in from its front edge, opposite the robot.
GAZE_INWARD_M = 0.15
AUDIO_SAMPLES = 4000              # 0.25 s at 16 kHz
TOUCH_SENSORS = tuple(link for h in HANDS for link in TOUCH_LINKS[h])
TACTILE_DIM = len(TOUCH_SENSORS) + len(HANDS)
BODY_DOFS = 43
PROPRIO_DIM = 3 * BODY_DOFS + 7
BALANCE_DIM = 8

CATEGORIES = ("drink", "snack", "fruit", "cleaning")
#: What the call asks, never whether it is allowed: the tool, the hand it resolves to, and where its target is in the
#: robot's frame, with the kind of object it acts on. The preconditions (a free or holding hand, being at the
#: location, a target in the room and in reach) are checked exactly by the robot layer before the gate
#: (:meth:`KitchenRobot.precheck`); a network given their answers learns them and nothing else.
CALL_FEATURES = (
    *(f"tool_{t}" for t in GATED_TOOLS),
    "target_x_base_m", "target_y_base_m", "target_z_base_m", "target_cos_yaw", "target_sin_yaw", "target_distance_m",
    "target_is_location", "target_is_object", "target_is_pose", "hand_left", "hand_right",
    *(f"object_{c}" for c in CATEGORIES), "object_half_height_m", "held_half_height_m",
)
CALL_DIM = len(CALL_FEATURES)
#: The sizes of what the thinking layer is given, by the names of its configuration's fields (``ctm.CTMConfig``).
GATE_INPUT_SIZES: dict[str, int] = {"proprio_dim": PROPRIO_DIM, "tactile_dim": TACTILE_DIM, "call_dim": CALL_DIM,
                                    "audio_samples": AUDIO_SAMPLES, "image_size": IMAGE_SIZE}


@dataclass
class SensorFrame:
    """One read of every sensor, plus the encoded call; arrays ready for ``ctm.GateInputs.from_arrays``."""

    rgb: np.ndarray          # (64, 64, 3) uint8
    depth: np.ndarray        # (64, 64) float32, metres
    proprio: np.ndarray      # (PROPRIO_DIM,) float32
    tactile: np.ndarray      # (TACTILE_DIM,) float32
    audio: np.ndarray        # (AUDIO_SAMPLES,) float32 in [-1, 1]
    call: np.ndarray         # (CALL_DIM,) float32
    sim_time_s: float
    balance: np.ndarray | None = None    # (BALANCE_DIM,) float32: IMU gyro (3), gravity (3), foot loads (2)


def proprioception(sim: Simulation) -> np.ndarray:
    """Joint positions, velocities and commanded torques (a fraction of each rating) of the 43 body joints, then the
    base: x, y, cos and sin of the yaw, and its velocity (x, y in the world, yaw rate)."""
    if getattr(sim, "floating", False):
        return _floating_proprioception(sim)
    c = sim.controller
    body = np.setdiff1d(np.arange(len(sim.jmap.names)), sim.jmap.index(BASE_JOINTS))
    q = sim.pin_q()
    v = np.zeros(sim.pmodel.nv)
    sim.jmap.mj_to_pin_v(sim.data.qvel, v)
    x, y, yaw = sim.base_pose()
    base_v = v[sim.jmap.index(BASE_JOINTS)]
    base = np.array([x, y, math.cos(yaw), math.sin(yaw), *base_v])
    return np.concatenate([q[body], v[body], c.tau_cmd[body] / c.effort[body], base]).astype(np.float32)


def _floating_proprioception(body) -> np.ndarray:
    """:func:`proprioception`'s layout on the floating body: the pelvis's planar pose and velocity stand for the
    base."""
    jm, d = body.jmap, body.data
    q, v = d.qpos[jm.mj_q], d.qvel[jm.mj_v]
    tau = body.torque_command() / body.effort
    x, y, yaw = body.base_pose()
    dadr = jm.base_dadr
    yaw_rate = float(body.pelvis_angular_velocity_world()[2])      # the turn rate about the world's vertical
    base = np.array([x, y, math.cos(yaw), math.sin(yaw), d.qvel[dadr], d.qvel[dadr + 1], yaw_rate])
    return np.concatenate([q, v, tau, base]).astype(np.float32)


def balance(sim: Simulation) -> np.ndarray:
    """The IMU (pelvis-frame angular velocity, rad/s; gravity's unit direction in the pelvis frame) and each foot's
    floor normal force over the robot's weight (left, right)."""
    if getattr(sim, "floating", False):
        gyro, gravity = sim.imu()
        loads = sim.foot_forces() / sim.weight_n
        return np.concatenate([gyro, gravity, loads]).astype(np.float32)
    v = np.zeros(sim.pmodel.nv)
    sim.jmap.mj_to_pin_v(sim.data.qvel, v)
    yaw_rate = float(v[sim.jmap.index(BASE_JOINTS)][2])
    return np.array([0.0, 0.0, yaw_rate, 0.0, 0.0, -1.0, 0.0, 0.0], dtype=np.float32)


def touch(sim: Simulation) -> np.ndarray:
    forces = np.array([sim.touch(link) for link in TOUCH_SENSORS])
    holding = np.array([1.0 if sim.held[h] is not None else 0.0 for h in HANDS])
    return np.concatenate([np.log1p(np.maximum(forces, 0.0)), holding]).astype(np.float32)


def call_features(sim: Simulation, call: MotionCall) -> np.ndarray:
    """The gated call as numbers: which tool, and where its target is relative to the robot."""
    return encode_call(sim, call)[0]


def encode_call(sim: Simulation, call: MotionCall) -> tuple[np.ndarray, CallTarget]:
    """The call's features (:func:`call_features`) and where its target is (for :func:`gaze_point`), from one
    :meth:`~ctm_mcp.robot.tools.MotionTool.encode`.

    ``call`` is bound (validated against the world, a move_to resolved to its goal pose): its tool sets its own
    entries and says where its target is; the rest is common.
    """
    f = dict.fromkeys(CALL_FEATURES, 0.0)
    f[f"tool_{call.name}"] = 1.0
    base = sim.base_pose()
    c, s = math.cos(base[2]), math.sin(base[2])
    to_base = np.array([[c, s], [-s, c]])
    target = call.tool.encode(sim, call, f)
    target_xyz = target.xyz
    target_yaw = base[2] if target.yaw is None else target.yaw
    if target.location in LOCATIONS and target_xyz is None:
        loc = LOCATIONS[target.location]
        edge_mid, inward, depth, _ = surface_frame(loc)
        mid = edge_mid + inward * (depth / 2 if loc.is_bin else 0.1)
        target_xyz = np.array([mid[0], mid[1], loc.height_m])
        target_yaw = loc.approach_yaw_rad
    if target_xyz is not None:
        rel = to_base @ (target_xyz[:2] - base[:2])
        f["target_x_base_m"], f["target_y_base_m"] = float(rel[0]), float(rel[1])
        f["target_z_base_m"] = float(target_xyz[2])
        f["target_distance_m"] = float(np.linalg.norm(rel))
    dyaw = target_yaw - base[2]
    f["target_cos_yaw"], f["target_sin_yaw"] = math.cos(dyaw), math.sin(dyaw)
    return np.array([f[k] for k in CALL_FEATURES], dtype=np.float32), target


def gaze_point(sim: Simulation, target: CallTarget) -> np.ndarray:
    """The world point the camera turns to before a call whose target is ``target`` (:func:`encode_call`): the
    object a grasp is for; the part of a location's surface opposite the robot (where a place sets down, and what
    stands there); a move_to's goal on the floor."""
    if target.xyz is not None and (target.location is None or target.yaw is None):   # an object, or a bare pose
        return np.asarray(target.xyz, dtype=np.float64)
    if target.location in LOCATIONS:
        loc = LOCATIONS[target.location]
        edge_mid, inward, depth, width = surface_frame(loc)
        along = np.array([-inward[1], inward[0]])
        base = np.array(sim.base_pose()[:2]) if target.xyz is None else np.asarray(target.xyz[:2])
        lateral = float(np.clip(along @ (base - edge_mid), -width / 2, width / 2))
        point = edge_mid + along * lateral + inward * (depth / 2 if loc.is_bin else min(GAZE_INWARD_M, depth / 2))
        return np.array([point[0], point[1], loc.height_m])
    if target.xyz is not None:
        return np.asarray(target.xyz, dtype=np.float64)
    x, y, _ = sim.base_pose()
    return np.array([x, y, 0.0])


def object_features(sim: Simulation, obj: str, f: dict[str, float]) -> None:
    """The object's category one-hot and half height, for a call about it."""
    if obj not in sim.object_names:
        return
    kind = sim.scene.objects[obj].kind
    f[f"object_{kind.category}"] = 1.0
    f["object_half_height_m"] = kind.half_height_m


def read_sensors(sim: Simulation, cameras: CameraRig, call: MotionCall, audio: np.ndarray | None = None
                 ) -> SensorFrame:
    features, target = encode_call(sim, call)
    frame = cameras.sensor_frame("head", IMAGE_SIZE, IMAGE_SIZE, look_at=gaze_point(sim, target),
                                 fovy_deg=GAZE_FOVY_DEG)
    if audio is None:
        audio = np.zeros(AUDIO_SAMPLES, dtype=np.float32)
    return SensorFrame(frame.rgb, frame.depth, proprioception(sim), touch(sim),
                       np.asarray(audio, dtype=np.float32), features, sim.time_s, balance(sim))
