"""Worlds where feasible calls sometimes fail for reasons the sensors can see or feel, and the calls tried in them.

The robot layer's precondition checks (:meth:`~ctm_mcp.robot.KitchenRobot.precheck`) refuse every call that cannot be
made; what is left for the gate is the physics of calls that can. This module makes that physics matter:

* **clutter**: a neighbour moved to within a few centimetres of an object, where the hand or the lifted object
  may knock it (``collision``) or the fingers close on the wrong thing;
* **tipped objects**: a can, bottle or bag lying on its side, which the hand's standing-object grasp may miss or
  let slip;
* **crowded destinations**: a surface already holding several objects, where setting another one down may knock one;
* **edges**: objects moved close to the front edge or to the end of a surface.

The camera sees all four; touch and proprioception feel how the object sits once it is held (a tipped or knocked
object held askew slips on the next move). Heavier loads (a held object's mass raised 1.5–3× while the arm holds
still) were tried and left out: 5 of 5 such worlds diverged in the finger contacts within three calls.

A world is a function of its seed alone (:func:`hazard_world`); the generator applies its perturbations to the
built simulation (object poses set before anything moves, then settled), never during a call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ctm_mcp.schemas.vocabulary import HAND_AUTO, HANDS, TOOL_GRASP, TOOL_MOVE_TO, TOOL_PLACE

SURFACES = ("table", "close counter", "far counter", "user")
SURFACE_WEIGHTS = np.array([0.35, 0.25, 0.25, 0.15])
#: The gap (m) between the footprints of a target and the neighbour moved beside it.
CLUTTER_GAP_M = (0.002, 0.025)
#: How hard a world is: the chance of each perturbation, how many clutter pairs, how deep an edge object stands.
#: With these, 32 % of the feasible calls of 24 scenes did not succeed (387 calls; seed 5, scenes 0-23); with the
#: first mix (clutter 0.8 with 1-3 pairs 2-50 mm apart, tipped 0.45, edge 0.35 at 0-3 cm, 2-6 objects at the start
#: and fewer at the destination), which the shipped gate's data came from, 16-24 % in each part of 50 scenes.
P_CLUTTER, CLUTTER_PAIRS = 0.95, (2, 6)
P_TIPPED = 0.7
P_EDGE, EDGE_DEPTH_M = 0.6, (0.0, 0.015)
START_OBJECTS = (3, 7)
DEST_OBJECTS_P = (0.1, 0.1, 0.15, 0.2, 0.2, 0.25)    # 0-5 objects already on the destination
TIP_SHAPES = ("cylinder", "box")


@dataclass
class HazardWorld:
    """A scene spec and the perturbations to apply to it once built."""

    spec: str
    start: str
    clutter: list[tuple[int, int, float, float]] = field(default_factory=list)  # (target, neighbour, gap, angle)
    tipped: list[tuple[int, float]] = field(default_factory=list)               # (object, roll axis angle)
    edge: list[tuple[int, float]] = field(default_factory=list)                 # (object, depth from front edge)


def _pick(rng: np.random.Generator, items: tuple[str, ...], weights: np.ndarray) -> str:
    return str(items[int(rng.choice(len(items), p=weights / weights.sum()))])


def hazard_world(rng: np.random.Generator) -> HazardWorld:
    """A start surface with 3–6 objects (the grasp targets and their neighbours), a destination with 0–5 more, and
    the perturbations: clutter, tipped objects, edges (their chances: ``P_CLUTTER``, ``P_TIPPED``, ``P_EDGE``)."""
    from ctm_mcp.robot.catalog import OBJECT_KINDS

    kinds = list(OBJECT_KINDS)
    start = _pick(rng, SURFACES[:3], SURFACE_WEIGHTS[:3])       # the user's tray fits one object: no clutter there
    others = tuple(s for s in SURFACES if s != start)
    dest = _pick(rng, others, np.array([SURFACE_WEIGHTS[SURFACES.index(s)] for s in others]))
    n_start = int(rng.integers(*START_OBJECTS))
    n_dest = int(rng.choice(len(DEST_OBJECTS_P), p=DEST_OBJECTS_P))
    n_dest = min(n_dest, 1) if dest == "user" else n_dest
    parts = [f"robot at {start}"]
    placed: list[str] = []
    for _ in range(n_start):
        kind = kinds[int(rng.integers(len(kinds)))]
        parts.append(f"{kind} on {start}")
        placed.append(kind)
    for _ in range(n_dest):
        parts.append(f"{kinds[int(rng.integers(len(kinds)))]} on {dest}")
    world = HazardWorld(", ".join(parts), start)
    idx = list(range(n_start))
    if rng.random() < P_CLUTTER:
        for _ in range(int(rng.integers(*CLUTTER_PAIRS))):
            a, b = rng.choice(idx, size=2, replace=False)
            world.clutter.append((int(a), int(b), float(rng.uniform(*CLUTTER_GAP_M)),
                                  float(rng.uniform(-math.pi, math.pi))))
    if rng.random() < P_TIPPED:
        tippable = [i for i in idx if OBJECT_KINDS[placed[i]].shape in TIP_SHAPES]
        if tippable:
            world.tipped.append((int(rng.choice(tippable)), float(rng.uniform(-0.4, 0.4))))
    if rng.random() < P_EDGE:
        world.edge.append((int(rng.choice(idx)), float(rng.uniform(*EDGE_DEPTH_M))))
    return world


def _quat_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return np.array([math.cos(angle / 2), *(math.sin(angle / 2) * axis)])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    import mujoco

    out = np.zeros(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def apply_hazards(robot: Any, world: HazardWorld) -> list[str]:
    """Move the world's objects as ``world`` says (before anything else happens), let them settle, and say which
    hazards took: a perturbation that would make two objects overlap is skipped."""
    from ctm_mcp.robot.catalog import LOCATIONS
    from ctm_mcp.robot.kitchen import surface_frame

    sim = robot.sim
    m, d = sim.model, sim.data
    on_start = [n for n, o in sim.scene.objects.items() if o.location == world.start]
    loc = LOCATIONS[world.start]
    edge_mid, inward, depth, width = surface_frame(loc)
    along = np.array([-inward[1], inward[0]])
    applied: list[str] = []

    def radius(name: str) -> float:
        return float(sim.scene.objects[name].kind.footprint_radius_m)

    def fits(name: str, xy: np.ndarray) -> bool:
        rel = xy - edge_mid
        dd, lat = float(rel @ inward), float(rel @ along)
        r = radius(name)
        if not (r * 0.5 <= dd <= depth - r and abs(lat) <= width / 2 - r):
            return False
        for other in sim.object_names:
            if other != name and np.linalg.norm(sim.object_position(other)[:2] - xy) < radius(other) + r + 0.001:
                return False
        return True

    def set_xy(name: str, xy: np.ndarray) -> None:
        adr = sim.object_qadr[name]
        d.qpos[adr:adr + 2] = xy
        d.qvel[sim.object_dadr[name]:sim.object_dadr[name] + 6] = 0.0

    for target, neighbour, gap, angle in world.clutter:
        if max(target, neighbour) >= len(on_start):
            continue
        a, b = on_start[target], on_start[neighbour]
        xy = sim.object_position(a)[:2] + (radius(a) + radius(b) + gap) * np.array([math.cos(angle), math.sin(angle)])
        if fits(b, xy):
            set_xy(b, xy)
            applied.append("clutter")
    for i, depth_m in world.edge:
        if i >= len(on_start):
            continue
        name = on_start[i]
        rel = sim.object_position(name)[:2] - edge_mid
        xy = edge_mid + inward * (radius(name) + depth_m) + along * float(rel @ along)
        if fits(name, xy):
            set_xy(name, xy)
            applied.append("edge")
    for i, yaw in world.tipped:
        if i >= len(on_start):
            continue
        name = on_start[i]
        kind = sim.scene.objects[name].kind
        adr = sim.object_qadr[name]
        axis = np.array([*(along * math.cos(yaw) + inward * math.sin(yaw)), 0.0])
        d.qpos[adr + 3:adr + 7] = _quat_mul(_quat_axis_angle(axis, math.pi / 2), d.qpos[adr + 3:adr + 7])
        lying = kind.size_m[0] if kind.shape == "cylinder" else float(min(kind.size_m[:2]))
        d.qpos[adr + 2] = loc.height_m + lying + 0.003
        applied.append("tipped")
    if applied:
        import mujoco

        mujoco.mj_forward(m, d)
        sim.settle(0.6, monitor=False)
        sim.mark_good()
    return applied


def propose_feasible(robot: Any, rng: np.random.Generator, start: str, dest_hint: str | None,
                     refused: set[str] | None = None) -> tuple[str, dict[str, Any]]:
    """The next call of a plausible plan (most pass the precondition checks; the ones that do not are skipped):
    grasp a local object, carry it somewhere, set it down."""
    from ctm_mcp.robot.catalog import LOCATIONS

    state = robot.scene_state()
    here = state.location
    hands = state.holding
    free_hands = [h for h in HANDS if hands.get(h) is None]
    full_hands = [h for h in HANDS if hands.get(h) is not None]
    skip = refused or set()
    local = [o.name for o in state.objects if o.held_by is None and o.location == here and o.name not in skip]
    if free_hands and local and (not full_hands or rng.random() < 0.4):
        hand = str(rng.choice([HAND_AUTO, *free_hands]))
        return TOOL_GRASP, {"object": str(rng.choice(local)), "hand": hand}
    if full_hands:
        if here is not None and rng.random() < (0.3 if here == start else 0.8):
            return TOOL_PLACE, {"location": here, "hand": str(rng.choice([HAND_AUTO, *full_hands]))}
        targets = [n for n in LOCATIONS if n != here]
        if dest_hint in targets and rng.random() < 0.6:
            return TOOL_MOVE_TO, {"target": dest_hint}
        return TOOL_MOVE_TO, {"target": str(rng.choice(targets))}
    targets = [o.location for o in state.objects if o.held_by is None and o.location not in (None, here)]
    if targets:
        return TOOL_MOVE_TO, {"target": str(rng.choice(targets))}
    return TOOL_MOVE_TO, {"target": str(rng.choice([n for n in LOCATIONS if n != here]))}


__all__ = ["HazardWorld", "apply_hazards", "hazard_world", "propose_feasible"]
