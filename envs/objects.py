"""The object catalogue: every object's language name, MJX-friendly shape and colour.

Names are the constraint language's nouns (``mjx_hj.constraints``). Shapes use MuJoCo's size
convention (box: half-sizes; capsule/cylinder: radius, half-height). Obstacles are kinematic
(mocap) bodies; blocks are free bodies that collide with the table and the finger pads.
A Stack Blocks "cylinder" (OOD suites) is drawn as a cylinder but collides as the cube of the
same footprint (MJX has no cylinder-box routine; see ``mjx_hj.envs.ood``).
"""

from __future__ import annotations

import dataclasses

BLOCK_HALF = 0.025  # 5 cm cubes: the Panda opens to 8 cm


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    name: str
    kind: str  # "box" | "cylinder" | "capsule"
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]

    @property
    def height(self) -> float:
        """Full height when standing upright on the table."""
        if self.kind == "capsule":
            return 2 * (self.size[0] + self.size[1])
        return 2 * (self.size[2] if self.kind == "box" else self.size[1])

    @property
    def footprint_radius(self) -> float:
        """Radius of a circle that covers the object's footprint (for placement)."""
        if self.kind == "box":
            return float((self.size[0] ** 2 + self.size[1] ** 2) ** 0.5)
        return float(self.size[0])


COLORS: dict[str, tuple[float, float, float, float]] = {
    "green": (0.1, 0.75, 0.2, 1),
    "blue": (0.1, 0.3, 0.9, 1),
    "red": (0.9, 0.1, 0.1, 1),
    "white": (0.95, 0.95, 0.95, 1),
    # unseen colours (OOD suites)
    "yellow": (0.95, 0.85, 0.1, 1),
    "purple": (0.55, 0.2, 0.75, 1),
    "orange": (1.0, 0.5, 0.05, 1),
    "pink": (1.0, 0.5, 0.7, 1),
    "cyan": (0.1, 0.85, 0.9, 1),
}

OBSTACLES: dict[str, ObjectSpec] = {
    o.name: o
    for o in (
        ObjectSpec("milk box", "box", (0.035, 0.035, 0.09), (0.95, 0.95, 0.98, 1)),
        ObjectSpec("wine bottle", "cylinder", (0.035, 0.13, 0), (0.35, 0.05, 0.1, 1)),
        ObjectSpec("black book", "box", (0.07, 0.095, 0.02), (0.08, 0.08, 0.08, 1)),
        # unseen (OOD suites): the encoder's pretraining catalogue's pot (gray), book (yellow)
        # and box (white) (mjx_hj/vl/catalogue.py NAMED; tests/test_ood.py checks they agree)
        ObjectSpec("moka pot", "cylinder", (0.05, 0.08, 0), (0.6, 0.6, 0.62, 1)),
        ObjectSpec("yellow book", "box", (0.07, 0.095, 0.02), COLORS["yellow"]),
        ObjectSpec("white box", "box", (0.05, 0.05, 0.05), COLORS["white"]),
    )
}


def obstacle(name: str) -> ObjectSpec:
    if name not in OBSTACLES:
        raise ValueError(f"unknown object {name!r}; accepted objects: {sorted(OBSTACLES)}")
    return OBSTACLES[name]


def block(color: str, shape: str = "cube") -> ObjectSpec:
    if color not in COLORS:
        raise ValueError(f"unknown colour {color!r}; accepted colours: {sorted(COLORS)}")
    if shape == "cube":
        return ObjectSpec(f"{color} cube", "box", (BLOCK_HALF,) * 3, COLORS[color])
    if shape == "cylinder":
        return ObjectSpec(f"{color} cylinder", "cylinder", (BLOCK_HALF, BLOCK_HALF, 0), COLORS[color])
    raise ValueError(f"unknown shape {shape!r}; accepted shapes: ['cube', 'cylinder']")
