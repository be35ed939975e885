"""The contact monitor of the control loop: which contacts are part of the motion and which are an accident.

Every ``CONTACT_CHECK_EVERY`` control steps (:mod:`~ctm_mcp.robot.sim`) the monitor reads MuJoCo's contacts and
raises, for the first accident, :class:`UnsafeContact` (the robot against furniture, or against an object its hand
neither holds nor reaches for; a held object against anything but the surface it is being set down on) or
:class:`ObjectDropped` (a held object on the floor). Contacts there when the motion started are not new unless
pressed a centimetre deeper. The rules are applied through a table of every geom pair for the current policy and
holdings (:meth:`ContactMonitor._contact_verdicts`), rebuilt when they change, and then contact by contact for the
few the table flags (:meth:`ContactMonitor._check_contacts_of`; a test checks the two against each other).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from .model import HANDS

#: What a geom belongs to (``Simulation._geom_class``).
_OTHER, _ROBOT, _FURNITURE, _OBJECT = 0, 1, 2, 3


class UnsafeContact(Exception):
    """The robot (or what it carries) touched something it must not."""

    def __init__(self, description: str) -> None:
        super().__init__(description)
        self.description = description


class ObjectDropped(Exception):
    """A held object fell out of the hand and hit the floor."""

    def __init__(self, name: str) -> None:
        super().__init__(f"{name} fell out of the hand")
        self.name = name


@dataclass
class ContactPolicy:
    """Which contacts are part of the motion rather than an accident.

    ``grasp_target`` may touch the hand that reaches for it; a held object may touch ``place_surface`` while it is
    being set down (and the objects already on it).
    """

    grasp_target: str | None = None
    place_surface: str | None = None


def contact_partners(data: mujoco.MjData, geom: int) -> np.ndarray:
    """The geoms in contact with ``geom`` now, in contact order."""
    pairs = data.contact.geom[: data.ncon]
    first = pairs[:, 0] == geom
    return np.where(first, pairs[:, 1], pairs[:, 0])[first | (pairs[:, 1] == geom)]


class ContactMonitor:
    """The contact monitor, a base of :class:`~ctm_mcp.robot.sim.Simulation` (whose model index it reads: each
    geom's class, owner and location)."""

    model: mujoco.MjModel
    data: mujoco.MjData
    contact_policy: ContactPolicy
    held: dict[str, str | None]
    object_names: list[str]
    location_of_geom: dict[int, str]
    _contact_baseline: dict[tuple[int, int], float]
    _verdict_key: tuple | None
    _verdict: np.ndarray | None
    _geom_class: np.ndarray
    _geom_owner: np.ndarray
    _geom_location: np.ndarray
    _is_furniture: np.ndarray
    _location_names: list[str]

    def arm_contact_baseline(self) -> None:
        """Contacts present when a motion starts (the robot left touching a table after a collision) are not new
        collisions; only pressing them more than a centimetre deeper is."""
        d = self.data
        self._contact_baseline = {
            (int(min(g)), int(max(g))): float(dist)
            for g, dist in zip(d.contact.geom[: d.ncon], d.contact.dist[: d.ncon])
        }

    def _check_contacts(self) -> None:
        d = self.data
        ncon = d.ncon
        if ncon == 0:
            return
        pairs = d.contact.geom[:ncon]
        # Which contacts the rules below would call an accident, looked up in a table of every geom pair for the
        # current policy and holdings (rebuilt when they change): the common case, a hand on the object it grasps,
        # costs one indexing instead of a Python loop over the contacts.
        flagged = np.flatnonzero(self._contact_verdicts()[pairs[:, 0], pairs[:, 1]])
        if len(flagged):
            self._check_contacts_of(pairs[flagged], d.contact.dist[:ncon][flagged])

    def _contact_verdicts(self) -> np.ndarray:
        """A boolean (ngeom × ngeom) table: contact (g1, g2) breaks the contact policy, before the baseline is
        considered. The vectorised form of the rules in ``_check_contacts_of`` (a test checks them against each
        other), for the current policy and holdings."""
        policy = self.contact_policy
        key = (policy.grasp_target, policy.place_surface, tuple(self.held.items()))
        if key == self._verdict_key:
            return self._verdict
        cls, owner = self._geom_class, self._geom_owner
        n_obj = len(self.object_names)
        # The hand holding each object (-2: none); the extra last entry answers owner -1 (not an object).
        held_by = np.full(n_obj + 1, -2)
        for h, o in self.held.items():
            if o is not None:
                held_by[self.object_names.index(o)] = HANDS.index(h)
        target = self.object_names.index(policy.grasp_target) if policy.grasp_target in self.object_names else -3
        # Owners split by class: the object a geom belongs to, the hand a robot geom belongs to (-1: none).
        obj_of = np.where(cls == _OBJECT, owner, -1)
        hand_of = np.where(cls == _ROBOT, owner, -1)
        c1, c2 = cls[:, None], cls[None, :]
        # The robot against furniture, or against an object its hand neither holds nor reaches for.
        robot1 = c1 == _ROBOT
        robot_any = robot1 | (c2 == _ROBOT)
        other_cls = np.where(robot1, c2, c1)
        other_obj = np.where(robot1, obj_of[None, :], obj_of[:, None])
        robot_hand = np.where(robot1, hand_of[:, None], hand_of[None, :])
        allowed = (robot_hand >= 0) & ((held_by[other_obj] == robot_hand) | (other_obj == target))
        robot_bad = robot_any & ((other_cls == _FURNITURE) | ((other_cls == _OBJECT) & ~allowed))
        # A held object against anything but the surface it is being set down on (and the objects on it).
        held_geom = held_by[obj_of] >= 0
        on_place = self._is_furniture & (self._geom_location == (self._location_names.index(policy.place_surface)
                                                                   if policy.place_surface in self._location_names
                                                                   else -2))
        tolerated = on_place | ((cls == _OBJECT) & (policy.place_surface is not None))
        held_bad = (held_geom[:, None] & ~tolerated[None, :]) | (held_geom[None, :] & ~tolerated[:, None])
        object_any = (c1 == _OBJECT) | (c2 == _OBJECT)
        self._verdict = robot_bad | (~robot_any & object_any & held_bad)
        self._verdict_key = key
        return self._verdict

    def _check_contacts_of(self, pairs: np.ndarray, dists: np.ndarray) -> None:
        """The contact rules, contact by contact in contact order: raise for the first accident."""
        cls = self._geom_class[pairs]
        held_idx = {self.object_names.index(o): HANDS.index(h) for h, o in self.held.items() if o is not None}
        # Only contacts that involve the robot or a held object can be accidents; objects resting on furniture and
        # on each other are the normal state of the world.
        involved = (cls == _ROBOT).any(axis=1)
        if held_idx:
            owners = self._geom_owner[pairs]
            held_geom = (cls == _OBJECT) & np.isin(owners, list(held_idx))
            involved |= held_geom.any(axis=1)
        if not involved.any():
            return
        pairs = pairs[involved]
        cls = cls[involved]
        dists = dists[involved]
        policy = self.contact_policy
        baseline = self._contact_baseline
        for (g1, g2), (c1, c2), dist in zip(pairs, cls, dists):
            known = baseline.get((min(g1, g2), max(g1, g2)))
            if known is not None and dist > known - 0.01:
                continue
            if c1 == _ROBOT or c2 == _ROBOT:
                rg, og, oc = (g1, g2, c2) if c1 == _ROBOT else (g2, g1, c1)
                if oc == _FURNITURE:
                    raise UnsafeContact(f"{self._body_name(rg)} hit the {self.location_of_geom[og]}")
                if oc == _OBJECT:
                    obj_i, hand_i = self._geom_owner[og], self._geom_owner[rg]
                    name = self.object_names[obj_i]
                    if hand_i >= 0 and (held_idx.get(obj_i) == hand_i or name == policy.grasp_target):
                        continue
                    raise UnsafeContact(f"{self._body_name(rg)} knocked the {name}")
            elif c1 == _OBJECT or c2 == _OBJECT:
                for og, other, oc in ((g1, g2, c2), (g2, g1, c1)):
                    if self._geom_class[og] != _OBJECT or self._geom_owner[og] not in held_idx:
                        continue
                    name = self.object_names[self._geom_owner[og]]
                    if oc == _FURNITURE and self.location_of_geom[other] == policy.place_surface:
                        continue
                    if oc == _OBJECT and policy.place_surface is not None:
                        continue
                    if oc == _OTHER:
                        raise ObjectDropped(name)
                    what = self.location_of_geom.get(other) or self.object_names[self._geom_owner[other]]
                    raise UnsafeContact(f"the held {name} hit the {what}")

    def _body_name(self, geom: int) -> str:
        return self.model.body(self.model.geom_bodyid[geom]).name


__all__ = ["ContactMonitor", "ContactPolicy", "ObjectDropped", "UnsafeContact", "contact_partners"]
