"""The bodies the kitchen robot can be built on, by name: ``planar`` (the default: the pelvis rides an actuated x, y,
yaw base at standing height) and ``floating`` (a free pelvis on its own feet)."""

from __future__ import annotations

from .exceptions import InvalidArgumentError
from .kitchen_robot import KitchenRobot
from .model import BASES


def make_robot(scene: str | None = None, seed: int = 0, base: str = "planar") -> KitchenRobot:
    """The kitchen robot on ``base`` (one of :data:`~.model.BASES`)."""
    if base == "planar":
        return KitchenRobot(scene, seed)
    if base == "floating":
        from .floating_kitchen import FloatingKitchenRobot

        return FloatingKitchenRobot(scene, seed)
    raise InvalidArgumentError(f"base must be one of {', '.join(BASES)}, got {base!r}")


__all__ = ["BASES", "make_robot"]
