"""A kitchen scene from a text spec and a seed: where each object starts, and the compiled MuJoCo model of it all."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from .catalog import LOCATIONS, OBJECT_KINDS, Location, ObjectKind
from .kitchen import add_kitchen, add_object, surface_frame
from .model import robot_spec
from .scene_spec import ObjectPlacement, SceneSpec, SceneSpecError, parse_scene_spec

DEFAULT_SCENE = "coke on table, pepsi on table, sponge on far counter, apple on close counter"

# Depth bands, measured inward from the edge the robot stands at. "front" is what the arm reaches from the working
# pose; "back" lies beyond the arm's reach (the G1's hand reaches about 0.45 m from the pelvis).
_BANDS = {"front": (0.07, 0.13), "back": (-0.13, -0.06), "center": (0.45, 0.55)}
_EDGE_MARGIN_M = 0.12        # lateral margin to the surface's ends
_MIN_GAP_M = 0.09            # free space between two objects' footprints, room for the fingers
_DROP_CLEARANCE_M = 0.0005   # objects start this far above their surface, and settle


@dataclass(frozen=True)
class ObjectStart:
    """Where one object instance starts."""

    name: str
    kind: ObjectKind
    location: str
    position: np.ndarray        # world, metres (the geom centre)
    yaw_rad: float


@dataclass
class Scene:
    """A parsed spec, the seed, and the start pose of every object; ``build`` compiles it with the robot."""

    spec: SceneSpec
    text: str
    seed: int
    objects: dict[str, ObjectStart] = field(default_factory=dict)

    @classmethod
    def from_text(cls, text: str | None, seed: int = 0) -> "Scene":
        text = DEFAULT_SCENE if text is None else text
        spec = parse_scene_spec(text)
        rng = np.random.default_rng(seed)
        scene = cls(spec=spec, text=text, seed=int(seed))
        occupied: dict[str, list[tuple[np.ndarray, float]]] = {}
        held_starts: list[ObjectStart] = []
        for held in spec.holding:
            # A held object starts on the surface where the robot stands, right at the hand's grasp position;
            # the robot picks it up for real when the scene is reset. Its spot is reserved before the other
            # objects are placed, with the same free space around it, so the closing hand touches nothing else.
            loc = LOCATIONS[spec.robot_at]
            if loc.is_bin:
                raise SceneSpecError(f"the robot cannot start at {loc.name!r} holding {held.kind!r}: "
                                     "start it at a surface, e.g. 'robot at table'")
            kind = OBJECT_KINDS[held.kind]
            pos, yaw = _grasp_spot(loc, kind, held.hand)
            held_starts.append(ObjectStart(held.name, kind, loc.name, pos, yaw))
            occupied.setdefault(loc.name, []).append((pos[:2], kind.footprint_radius_m))
        for placement in spec.objects:
            start = _sample_start(placement, rng, occupied.setdefault(placement.location, []))
            scene.objects[start.name] = start
        for start in held_starts:
            scene.objects[start.name] = start
        return scene

    def build(self, base: str = "planar") -> mujoco.MjModel:
        spec = robot_spec(base=base)
        add_kitchen(spec)
        for start in self.objects.values():
            add_object(spec, start.name, start.kind, start.position, start.yaw_rad)
        return spec.compile()


def _resting_height(loc: Location, kind: ObjectKind) -> float:
    return loc.height_m + kind.half_height_m + _DROP_CLEARANCE_M


def _box_yaw(loc: Location) -> float:
    # A box's thin x axis points along the reach direction (see ObjectKind).
    return loc.approach_yaw_rad


def _sample_start(placement: ObjectPlacement, rng: np.random.Generator,
                  occupied: list[tuple[np.ndarray, float]]) -> ObjectStart:
    loc = LOCATIONS[placement.location]
    kind = OBJECT_KINDS[placement.kind]
    edge_mid, inward, depth, width = surface_frame(loc)
    along = np.array([-inward[1], inward[0]])
    r = kind.footprint_radius_m
    for _ in range(400):
        if loc.is_bin:
            d = rng.uniform(0.3, 0.7) * depth
            lateral = rng.uniform(-0.2, 0.2) * width
            z = 0.05 + kind.half_height_m
        else:
            region = placement.region
            lo, hi = _BANDS["center" if region == "center" else "back" if region == "back" else "front"]
            d = rng.uniform(lo, hi)
            if d < 0:
                d += depth
            half = width / 2 - _EDGE_MARGIN_M
            span = {"left": (half / 3, half), "right": (-half, -half / 3)}.get(region, (-half, half))
            lateral = rng.uniform(*span)
            z = _resting_height(loc, kind)
        xy = edge_mid + inward * d + along * lateral
        if all(np.linalg.norm(xy - other) >= r + r_other + _MIN_GAP_M for other, r_other in occupied):
            occupied.append((xy, r))
            yaw = _box_yaw(loc) + rng.uniform(-0.1, 0.1) if kind.shape == "box" else rng.uniform(-math.pi, math.pi)
            return ObjectStart(placement.name, kind, loc.name, np.array([xy[0], xy[1], z]), float(yaw))
    raise SceneSpecError(f"{placement.kind!r} does not fit on {loc.name!r} ({placement.region}) beside the "
                         f"{len(occupied)} object(s) already there; put it somewhere else")


# Where an object sits relative to the palm frame (x forward along the fingers, y toward the thumb) when the G1
# hand closes on it: in front of the thumb, beside the index and middle fingers. The fingers reach 0.018 m to the
# thumb side of the palm's plane; an object's near side keeps 7 mm clear of them while the hand advances.
GRASP_OFFSET_M = np.array([0.075, 0.055, 0.0])
FINGER_CLEARANCE_M = 0.025


def grasp_offset(kind: ObjectKind) -> np.ndarray:
    """The right hand's palm-frame position of ``kind`` at the grasp (the left hand mirrors y)."""
    half_width = kind.size_m[1] if kind.shape == "box" else kind.size_m[0]
    return np.array([GRASP_OFFSET_M[0], max(GRASP_OFFSET_M[1], half_width + FINGER_CLEARANCE_M), 0.0])
# Where the pelvis stands relative to an object it grasps (robot frame; the right hand's value, left mirrors y).
NOMINAL_OBJECT_IN_BASE_M = np.array([0.315, -0.095])


def _grasp_spot(loc: Location, kind: ObjectKind, hand: str) -> tuple[np.ndarray, float]:
    """The surface point in front of the robot's hand at the location's stand-off pose (for held-at-start objects)."""
    edge_mid, inward, _, _ = surface_frame(loc)
    along = np.array([-inward[1], inward[0]])
    side = 1.0 if hand == "left" else -1.0
    xy = edge_mid + inward * 0.11 + along * side * abs(NOMINAL_OBJECT_IN_BASE_M[1])
    yaw = _box_yaw(loc) if kind.shape == "box" else 0.0
    return np.array([xy[0], xy[1], _resting_height(loc, kind)]), float(yaw)
