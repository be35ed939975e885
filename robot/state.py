"""What the robot answers when asked about the world: typed, immutable snapshots, not nested dicts.

:meth:`KitchenRobot.scene_state` gives a :class:`SceneState` (the base, where it stands, what each hand holds, the
named locations and every object) and :meth:`KitchenRobot.robot_state` a :class:`RobotState` (the joints, the base
and the hand contacts). The server turns them into its reports field by field; the data generator reads them to
propose calls.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ObjectState:
    """One object: its instance name, catalog kind, world position (m, to 0.1 mm), what it rests on, which hand
    holds it."""

    name: str
    kind: str
    position: tuple[float, float, float]
    location: str | None
    held_by: str | None


@dataclass(frozen=True)
class LocationState:
    """A named location and the world x, y, z of its surface centre (m)."""

    name: str
    position: tuple[float, float, float]


@dataclass(frozen=True)
class SceneState:
    """The world at one instant of sim time."""

    x: float                              # the base in the world (m, rad), to 0.1 mm
    y: float
    yaw: float
    location: str | None                  # the named location the base stands at
    holding: Mapping[str, str | None]     # hand -> the object it holds, for every hand (left, right)
    locations: tuple[LocationState, ...]
    objects: tuple[ObjectState, ...]
    sim_time_s: float

    def object(self, name: str) -> ObjectState | None:
        return next((o for o in self.objects if o.name == name), None)

    @property
    def held(self) -> list[str]:
        """The objects in a hand."""
        return [o for o in self.holding.values() if o]


@dataclass(frozen=True)
class RobotState:
    """The robot at one instant of sim time: joint arrays in ``joint_names`` order, the base, the hand contacts."""

    sim_time_s: float
    joint_names: list[str]
    position: list[float]                 # rad
    velocity: list[float]                 # rad/s
    torque_command: list[float]           # N m
    torque_filtered: list[float]          # N m, after the compliance filter
    pwm: list[float]                      # motor duty in [-1, 1]
    x: float                              # the base in the world (m, rad)
    y: float
    yaw: float
    hand_contacts: Mapping[str, float]    # touch link -> normal force (N)
    holding: Mapping[str, str | None]
    balance: Mapping[str, list[float]] | None = None   # the floating body's IMU and foot forces

    @classmethod
    def from_sample(cls, sample: Mapping[str, Any], hand_contacts: Mapping[str, float],
                    holding: Mapping[str, str | None], balance: Mapping[str, list[float]] | None = None
                    ) -> RobotState:
        """From a :meth:`KitchenRobot.joint_state_sample` (the joint-state message's fields)."""
        return cls(sample["sim_time_s"], sample["names"], sample["position"], sample["velocity"],
                   sample["torque_command"], sample["torque_filtered"], sample["pwm"], sample["base_x"],
                   sample["base_y"], sample["base_yaw"], hand_contacts, holding, balance)


__all__ = ["LocationState", "ObjectState", "RobotState", "SceneState"]
