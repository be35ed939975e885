"""The SayCan kitchen as MuJoCo geometry: floor, walls, the five locations' furniture and the objects on them.

Furniture is static (world) geometry; objects are free bodies with a single geom each. All of it is added to the
robot's ``MjSpec`` before compilation, so one compiled model holds robot and world.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from .catalog import LOCATIONS, Location, ObjectKind
from .model import FLOOR_CONTACT, FURNITURE_CONTACT, OBJECT_CONTACT

ROOM_HALF_EXTENT_M = (3.6, 2.6)       # the walls, around the origin
ROOM_CENTER_M = (0.6, 0.0)
TOP_THICKNESS_M = 0.04
BIN_WALL_M = 0.012
BIN_FLOOR_M = 0.03     # thick enough that a can dropped from the hand does not tunnel through in one step
# How far in front of a surface's edge the pelvis stands when the robot is "at" a location, and how close it steps
# in to work there (its knees and toes reach ~0.12 m ahead of the pelvis; its hand ~0.45 m).
STANDOFF_M = 0.45
WORK_STANDOFF_M = 0.17

_WOOD = (0.62, 0.45, 0.3, 1.0)
_COUNTER = (0.82, 0.82, 0.78, 1.0)
_CABINET = (0.45, 0.5, 0.55, 1.0)
_BIN = (0.25, 0.3, 0.3, 1.0)


@dataclass(frozen=True)
class Pose2D:
    """A planar pose of the robot base in the world frame."""

    x_m: float
    y_m: float
    yaw_rad: float

    def as_array(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.yaw_rad])


def heading(yaw_rad: float) -> np.ndarray:
    return np.array([math.cos(yaw_rad), math.sin(yaw_rad)])


@functools.lru_cache(maxsize=256)
def surface_frame(loc: Location) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The front-edge midpoint, the inward normal, and the surface's depth and width as seen from the robot.

    The robot approaches a location facing ``approach_yaw_rad``; the edge it stands at is the one that heading
    points into. Worked out once per location (a ``Location`` is frozen): the scene snapshot asks for it a dozen
    times at 20 Hz inside the control loop. The two arrays are read-only; derive new ones from them.
    """
    inward = heading(loc.approach_yaw_rad)
    hx, hy = loc.half_extents_m
    # Half-extent along the inward direction, and along the edge.
    depth_half = abs(inward[0]) * hx + abs(inward[1]) * hy
    width_half = abs(inward[1]) * hx + abs(inward[0]) * hy
    center = np.array(loc.center_xy_m)
    edge_mid = center - inward * depth_half
    edge_mid.flags.writeable = inward.flags.writeable = False
    return edge_mid, inward, 2 * depth_half, 2 * width_half


def standoff_pose(loc: Location, lateral_m: float = 0.0, distance_m: float = STANDOFF_M) -> Pose2D:
    """Where the base stands at a location: facing its surface, ``distance_m`` back from the edge, ``lateral_m`` to
    the left (as seen by the robot) of the edge's midpoint."""
    edge_mid, inward, _, _ = surface_frame(loc)
    along = np.array([-inward[1], inward[0]])   # left, seen from the robot
    xy = edge_mid - inward * distance_m + along * lateral_m
    return Pose2D(float(xy[0]), float(xy[1]), loc.approach_yaw_rad)


def _box(body: mujoco.MjsBody, name: str, center: tuple[float, float, float], half: tuple[float, float, float],
         rgba: tuple[float, float, float, float], contact: tuple[int, int] = FURNITURE_CONTACT,
         yaw: float = 0.0) -> None:
    quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    # Each box in a static body of its own (at the origin, so the geom's pose stays its world pose): MuJoCo's
    # broadphase prunes body pairs by their bounding boxes, and one world body holding every box has a box the size
    # of the room, so each robot link was tested against every box (bench_robot.py: mj_step 75 -> 59 µs).
    body = body.add_body(name=name)
    body.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(center), size=list(half), quat=list(quat),
        rgba=list(rgba), contype=contact[0], conaffinity=contact[1], friction=[0.8, 0.005, 0.0001],
    )


def add_room(spec: mujoco.MjSpec) -> None:
    """Floor, walls, lights."""
    world = spec.worldbody
    cx, cy = ROOM_CENTER_M
    hx, hy = ROOM_HALF_EXTENT_M
    world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=[cx, cy, 0], size=[hx, hy, 0.05],
        rgba=[0.78, 0.76, 0.72, 1], contype=FLOOR_CONTACT[0], conaffinity=FLOOR_CONTACT[1],
    )
    wall_h = 1.2
    for name, center, half in (
        ("wall_east", (cx + hx, cy, wall_h), (0.05, hy, wall_h)),
        ("wall_west", (cx - hx, cy, wall_h), (0.05, hy, wall_h)),
        ("wall_north", (cx, cy + hy, wall_h), (hx, 0.05, wall_h)),
        ("wall_south", (cx, cy - hy, wall_h), (hx, 0.05, wall_h)),
    ):
        _box(world, name, center, half, (0.92, 0.92, 0.9, 1.0))
    world.add_light(name="sun", pos=[cx, cy, 3.0], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7], castshadow=False)
    world.add_light(name="fill", pos=[cx - 2, cy - 2, 2.5], dir=[0.5, 0.5, -1], diffuse=[0.3, 0.3, 0.3],
                    castshadow=False)


def add_location(spec: mujoco.MjSpec, loc: Location) -> None:
    """The furniture of one location, as static geoms named ``<location>/<part>``."""
    world = spec.worldbody
    cx, cy = loc.center_xy_m
    hx, hy = loc.half_extents_m
    h = loc.height_m
    tag = loc.name.replace(" ", "_")
    if loc.is_bin:
        # An open bin: four walls and a floor; things dropped over the rim fall in.
        t = BIN_WALL_M
        _box(world, f"{tag}/floor", (cx, cy, BIN_FLOOR_M / 2), (hx, hy, BIN_FLOOR_M / 2), _BIN)
        _box(world, f"{tag}/wall_xp", (cx + hx - t / 2, cy, h / 2), (t / 2, hy, h / 2), _BIN)
        _box(world, f"{tag}/wall_xn", (cx - hx + t / 2, cy, h / 2), (t / 2, hy, h / 2), _BIN)
        _box(world, f"{tag}/wall_yp", (cx, cy + hy - t / 2, h / 2), (hx, t / 2, h / 2), _BIN)
        _box(world, f"{tag}/wall_yn", (cx, cy - hy + t / 2, h / 2), (hx, t / 2, h / 2), _BIN)
        return
    top_z = h - TOP_THICKNESS_M / 2
    if loc.name == "table":
        _box(world, f"{tag}/top", (cx, cy, top_z), (hx, hy, TOP_THICKNESS_M / 2), _WOOD)
        leg = 0.03
        for sx in (-1, 1):
            for sy in (-1, 1):
                _box(world, f"{tag}/leg_{'p' if sx > 0 else 'n'}{'p' if sy > 0 else 'n'}",
                     (cx + sx * (hx - 0.06), cy + sy * (hy - 0.06), (h - TOP_THICKNESS_M) / 2),
                     (leg, leg, (h - TOP_THICKNESS_M) / 2), _WOOD)
        return
    if loc.name == "user":
        # A hand-over tray on a pedestal, where the operator takes things from the robot.
        _box(world, f"{tag}/pedestal", (cx, cy, (h - TOP_THICKNESS_M) / 2), (0.08, 0.08, (h - TOP_THICKNESS_M) / 2),
             _CABINET)
        _box(world, f"{tag}/top", (cx, cy, top_z), (hx, hy, TOP_THICKNESS_M / 2), (0.3, 0.3, 0.35, 1.0))
        # The operator stands behind the tray: drawn, not collided with.
        _, inward, _, _ = surface_frame(loc)
        op = np.array(loc.center_xy_m) + inward * (max(hx, hy) + 0.35)
        world.add_geom(name="operator", type=mujoco.mjtGeom.mjGEOM_CAPSULE, pos=[op[0], op[1], 0.85],
                       size=[0.18, 0.6, 0], rgba=[0.35, 0.45, 0.7, 1.0], contype=0, conaffinity=0, group=2)
        return
    # A counter: a cabinet with a toe-kick recess and a top that overhangs it.
    edge_mid, inward, depth, width = surface_frame(loc)
    overhang, kick = 0.05, 0.08
    cab_center = np.array(loc.center_xy_m) + inward * overhang / 2
    cab_half = (hx - abs(inward[0]) * overhang / 2, hy - abs(inward[1]) * overhang / 2)
    cab_h = h - TOP_THICKNESS_M
    _box(world, f"{tag}/top", (cx, cy, top_z), (hx, hy, TOP_THICKNESS_M / 2), _COUNTER)
    plinth_center = np.array(loc.center_xy_m) + inward * (overhang + kick) / 2
    plinth_half = (hx - abs(inward[0]) * (overhang + kick) / 2, hy - abs(inward[1]) * (overhang + kick) / 2)
    _box(world, f"{tag}/plinth", (plinth_center[0], plinth_center[1], 0.05), (*plinth_half, 0.05), _CABINET)
    _box(world, f"{tag}/cabinet", (cab_center[0], cab_center[1], 0.1 + (cab_h - 0.1) / 2),
         (*cab_half, (cab_h - 0.1) / 2), _CABINET)


def add_kitchen(spec: mujoco.MjSpec) -> None:
    """Room and all five locations."""
    add_room(spec)
    for loc in LOCATIONS.values():
        add_location(spec, loc)


def add_object(spec: mujoco.MjSpec, name: str, kind: ObjectKind, pos: np.ndarray, yaw_rad: float) -> None:
    """A free body with one geom, named ``name`` (body, joint and geom share it)."""
    body = spec.worldbody.add_body(name=name, pos=list(pos),
                                   quat=[math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)])
    body.add_freejoint(name=name)
    geom_type = {
        "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
        "box": mujoco.mjtGeom.mjGEOM_BOX,
        "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    }[kind.shape]
    size = list(kind.size_m) + [0.0] * (3 - len(kind.size_m))
    # A real apple is not a sphere and does not roll away when set down: give the sphere rolling friction
    # (condim 6); the others get torsional friction (condim 4), which keeps a can from spinning in the grip.
    rolls = kind.shape == "sphere"
    body.add_geom(
        name=name, type=geom_type, size=size, mass=kind.mass_kg, rgba=list(kind.rgba),
        contype=OBJECT_CONTACT[0], conaffinity=OBJECT_CONTACT[1], condim=6 if rolls else 4,
        friction=[kind.friction, 0.01, 0.01 if rolls else 0.0005],
    )

