"""What the kitchen can hold: the 15 SayCan object kinds and the five named locations.

Sizes, masses and friction are those of the real items (a 355 ml can is 6.6 cm across and about 0.37 kg full);
where the real item is soft (a chip bag) it becomes the box a filled bag roughly occupies. Names are the SayCan
names; aliases are the other words the SayCan instructions and start states use for the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

Shape = Literal["cylinder", "box", "sphere"]


@dataclass(frozen=True)
class ObjectKind:
    """One kind of graspable object, as a single MuJoCo geom.

    ``size_m`` follows MuJoCo's convention for the shape: cylinder (radius, half-height), box (three half-extents),
    sphere (radius,). A box stands with its thin x axis along the direction the robot reaches in, which is the
    axis the G1 hand squeezes (thumb behind, fingers curling round the front).
    """

    name: str
    shape: Shape
    size_m: tuple[float, ...]
    mass_kg: float
    rgba: tuple[float, float, float, float]
    category: Literal["drink", "snack", "fruit", "cleaning"]
    aliases: tuple[str, ...] = ()
    friction: float = 1.0

    @property
    def half_height_m(self) -> float:
        """Half the object's height when it stands upright on a surface."""
        if self.shape == "cylinder":
            return self.size_m[1]
        if self.shape == "box":
            return self.size_m[2]
        return self.size_m[0]

    @property
    def footprint_radius_m(self) -> float:
        """Radius of the smallest circle around the object's footprint, for spacing objects apart."""
        if self.shape == "box":
            return float((self.size_m[0] ** 2 + self.size_m[1] ** 2) ** 0.5)
        return self.size_m[0]


def _can(name: str, rgba: tuple[float, float, float, float], aliases: tuple[str, ...] = ()) -> ObjectKind:
    # A 355 ml aluminium can: 66 mm across, 122 mm tall, about 0.37 kg full.
    return ObjectKind(name, "cylinder", (0.033, 0.061), 0.37, rgba, "drink", aliases)


OBJECT_KINDS: dict[str, ObjectKind] = {
    k.name: k
    for k in (
        _can("coke", (0.75, 0.05, 0.05, 1.0), ("coke can", "coca cola", "cola")),
        _can("pepsi", (0.05, 0.15, 0.6, 1.0), ("pepsi can",)),
        _can("7up", (0.1, 0.6, 0.2, 1.0), ("7up can", "seven up")),
        _can("lime soda", (0.5, 0.85, 0.2, 1.0), ("lime soda can",)),
        _can("grapefruit soda", (0.95, 0.45, 0.4, 1.0), ("grapefruit soda can",)),
        # A 250 ml slim can: 53 mm across, 134 mm tall.
        ObjectKind("redbull", "cylinder", (0.0265, 0.067), 0.27, (0.2, 0.3, 0.7, 1.0), "drink",
                   ("red bull", "redbull can", "red bull can")),
        # A 330 ml tea can.
        ObjectKind("tea", "cylinder", (0.031, 0.07), 0.36, (0.55, 0.35, 0.1, 1.0), "drink",
                   ("tea can", "iced tea", "tea bottle")),
        # A 330 ml plastic bottle.
        ObjectKind("water bottle", "cylinder", (0.032, 0.095), 0.35, (0.6, 0.8, 0.95, 1.0), "drink",
                   ("water", "bottle of water", "water bottles")),
        ObjectKind("apple", "sphere", (0.037,), 0.18, (0.8, 0.1, 0.1, 1.0), "fruit", ("apples",)),
        # A bar in its wrapper stands on its end: 20 mm thick, 45 mm wide, 125 mm tall, 52 g.
        ObjectKind("energy bar", "box", (0.01, 0.0225, 0.0625), 0.052, (0.35, 0.2, 0.1, 1.0), "snack",
                   ("rxbar", "rxbar chocolate", "rxbar blueberry", "energy bars", "protein bar", "granola bar", "bar")),
        # Snack-size chip bags, puffed, standing: 50 mm thick, 90 mm wide, 150 mm tall, 28 g.
        ObjectKind("jalapeno chips", "box", (0.025, 0.045, 0.075), 0.028, (0.1, 0.55, 0.15, 1.0), "snack",
                   ("jalapeno chip bag", "jalapeno chip", "jalapeno chips bag", "jalapeno")),
        ObjectKind("multigrain chips", "box", (0.025, 0.045, 0.075), 0.028, (0.85, 0.65, 0.2, 1.0), "snack",
                   ("multgrain chips", "multigrain chip bag", "multigrain chip", "multigrain")),
        ObjectKind("rice chips", "box", (0.025, 0.045, 0.075), 0.028, (0.95, 0.9, 0.75, 1.0), "snack",
                   ("rice chip bag", "rice chip", "rice crisps")),
        ObjectKind("blue chip bag", "box", (0.025, 0.045, 0.075), 0.028, (0.1, 0.25, 0.85, 1.0), "snack",
                   ("blue chips", "blue chip", "blue bag", "blue chips bag")),
        # A kitchen sponge standing on its side: 45 x 70 x 95 mm, 15 g.
        ObjectKind("sponge", "box", (0.0225, 0.035, 0.0475), 0.015, (0.95, 0.85, 0.2, 1.0), "cleaning",
                   ("sponges", "kitchen sponge")),
    )
}


@dataclass(frozen=True)
class Location:
    """A named place in the kitchen: a surface objects rest on (or a bin they drop into)."""

    name: str
    center_xy_m: tuple[float, float]
    half_extents_m: tuple[float, float]   # the surface, along world x and y
    height_m: float                        # of the top surface (of the bin's rim for the trash can)
    approach_yaw_rad: float                # the heading a robot faces when it stands at this location
    aliases: tuple[str, ...] = field(default=())
    is_bin: bool = False


LOCATIONS: dict[str, Location] = {
    loc.name: loc
    for loc in (
        Location("table", (1.45, 0.0), (0.45, 0.6), 0.72, 0.0, ("the table", "tables")),
        Location("close counter", (0.0, 1.75), (0.8, 0.3), 0.80, 1.5707963267948966,
                 ("near counter", "close counters", "near counters", "counter", "close cuonter", "closer counter")),
        Location("far counter", (2.4, -1.75), (0.8, 0.3), 0.80, -1.5707963267948966,
                 ("far counters", "far cuonter", "farther counter")),
        Location("trash can", (-1.5, 1.5), (0.2, 0.2), 0.45, 2.356194490192345,
                 ("trash", "trashcan", "trash bin", "bin", "garbage", "garbage can", "recycling bin"), is_bin=True),
        Location("user", (-1.35, -0.3), (0.2, 0.2), 0.80, 3.141592653589793,
                 ("me", "you", "operator", "human", "person", "the user", "user tray"), is_bin=False),
    )
}
