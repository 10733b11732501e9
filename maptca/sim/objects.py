"""The object catalogue: every graspable object of the paper's Table I, and the seen/unseen split.

Sizes are half-extents in metres (MuJoCo's convention), with the object's own x axis along its narrower
horizontal side (objects are laid out with that side facing the robot, as a person would set them out for a
hand to close across), masses in kilograms, taken from typical
household specimens (a 75 mm apple, a 340 g SPAM can, a DUPLO-like brick). Shapes are single primitives so
that contacts stay cheap: fruits are spheres or ellipsoids, household items boxes or cylinders.

This module is the one place that says which objects are "seen" (used for demonstrations and training) and
which are held out as "unseen" for the generalisation tests of LH#1 and LH#2.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ObjectSpec:
    """One catalogue object.

    Attributes:
        name: catalogue key, e.g. ``"apple"``.
        kind: ``"fruit"`` or ``"household"``.
        shape: MuJoCo geom type: ``"sphere"``, ``"ellipsoid"``, ``"box"`` or ``"cylinder"``.
        size: MuJoCo geom size (half-extents; a cylinder is ``(radius, half_height)``).
        mass: kilograms.
        rgba: display colour.
    """

    name: str
    kind: str
    shape: str
    size: tuple[float, ...]
    mass: float
    rgba: tuple[float, float, float, float]

    @property
    def half_height(self) -> float:
        """Height of the centre above the surface the object rests on."""
        if self.shape == "sphere":
            return self.size[0]
        if self.shape == "cylinder":
            return self.size[1]
        return self.size[2]

    @property
    def half_extents(self) -> tuple[float, float, float]:
        """Axis-aligned half extents (x, y, z) of the object in its own frame."""
        if self.shape == "sphere":
            return (self.size[0],) * 3
        if self.shape == "cylinder":
            return (self.size[0], self.size[0], self.size[1])
        return tuple(self.size[:3])  # type: ignore[return-value]

    @property
    def grasp_width(self) -> float:
        """The narrower horizontal extent: the span the hand closes across."""
        hx, hy, _ = self.half_extents
        return 2 * min(hx, hy)


CATALOGUE: dict[str, ObjectSpec] = {
    o.name: o
    for o in [
        # fruits (LH#1, LH#4)
        ObjectSpec("strawberry", "fruit", "ellipsoid", (0.024, 0.027, 0.023), 0.035, (0.85, 0.1, 0.15, 1)),
        ObjectSpec("pear", "fruit", "ellipsoid", (0.034, 0.045, 0.033), 0.17, (0.75, 0.8, 0.25, 1)),
        ObjectSpec("orange", "fruit", "sphere", (0.037,), 0.15, (1.0, 0.55, 0.05, 1)),
        ObjectSpec("lemon", "fruit", "ellipsoid", (0.028, 0.038, 0.028), 0.10, (1.0, 0.9, 0.2, 1)),
        ObjectSpec("apple", "fruit", "sphere", (0.036,), 0.18, (0.7, 0.1, 0.1, 1)),
        ObjectSpec("peach", "fruit", "sphere", (0.033,), 0.15, (1.0, 0.7, 0.5, 1)),
        # household items (LH#2)
        ObjectSpec("soap", "household", "box", (0.028, 0.045, 0.016), 0.12, (0.9, 0.9, 1.0, 1)),
        ObjectSpec("cleanser", "household", "cylinder", (0.028, 0.05), 0.25, (0.2, 0.5, 0.9, 1)),
        ObjectSpec("bottle", "household", "cylinder", (0.026, 0.055), 0.20, (0.3, 0.8, 0.6, 1)),
        ObjectSpec("box", "household", "box", (0.03, 0.035, 0.03), 0.10, (0.8, 0.6, 0.35, 1)),
        ObjectSpec("spam", "household", "box", (0.028, 0.05, 0.042), 0.34, (0.2, 0.3, 0.7, 1)),
        ObjectSpec("brick_toy", "household", "box", (0.024, 0.032, 0.02), 0.03, (0.95, 0.15, 0.1, 1)),
    ]
}

# The split, per object kind. Seen objects are used for demonstrations and training; unseen ones only in the
# generalisation tests of LH#1 (fruits) and LH#2 (household items).
SEEN: dict[str, tuple[str, ...]] = {
    "fruit": ("apple", "orange", "peach", "pear"),
    "household": ("box", "soap", "spam", "cleanser"),
}
UNSEEN: dict[str, tuple[str, ...]] = {
    "fruit": ("strawberry", "lemon"),
    "household": ("bottle", "brick_toy"),
}


def get_object(name: str) -> ObjectSpec:
    """Looks an object up by name, with an error that lists the valid names."""
    try:
        return CATALOGUE[name]
    except KeyError:
        raise ValueError(f"unknown object {name!r}; valid objects: {sorted(CATALOGUE)}") from None


def is_seen(name: str) -> bool:
    obj = get_object(name)
    return name in SEEN[obj.kind]
