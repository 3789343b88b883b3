"""Static scene geometry for the MJX backend: an optional floor and obstacle primitives.

A :class:`Scene` is a frozen, hashable description (it shapes the compiled model, so it is static
configuration, not traced data). Obstacles are boxes, capsules and spheres; cylinders are given as
capsules on purpose: ``mjx.ray`` skips cylinder geoms, and a
capsule's collision shape is a close, conservative stand-in.
"""

from __future__ import annotations

import dataclasses

Vec3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class Box:
    """An axis-aligned box: centre and half-extents [m] (world frame)."""

    center: Vec3
    half_extents: Vec3


@dataclasses.dataclass(frozen=True)
class Capsule:
    """A vertical capsule (pole, tree trunk): base centre (x, y, z0), radius and height [m]."""

    base: Vec3
    radius: float
    height: float


@dataclasses.dataclass(frozen=True)
class Sphere:
    """A sphere: centre and radius [m]."""

    center: Vec3
    radius: float


@dataclasses.dataclass(frozen=True)
class Scene:
    """Geometry around the vehicle.

    Attributes:
        floor_z: Height of a floor plane [m], or ``None`` for free space.
        boxes: Box obstacles.
        capsules: Vertical capsule obstacles.
        spheres: Sphere obstacles.
    """

    floor_z: float | None = None
    boxes: tuple[Box, ...] = ()
    capsules: tuple[Capsule, ...] = ()
    spheres: tuple[Sphere, ...] = ()

    def __post_init__(self) -> None:
        for box in self.boxes:
            if min(box.half_extents) <= 0:
                raise ValueError(f"Box half_extents must be > 0, got {box.half_extents}")
        for cap in self.capsules:
            if cap.radius <= 0 or cap.height <= 0:
                raise ValueError(f"Capsule radius and height must be > 0, got {cap}")
        for sphere in self.spheres:
            if sphere.radius <= 0:
                raise ValueError(f"Sphere radius must be > 0, got {sphere.radius}")

    @property
    def has_geometry(self) -> bool:
        """True if anything could be collided with (then MJX contacts are enabled)."""
        return self.floor_z is not None or bool(self.boxes or self.capsules or self.spheres)


EMPTY_SCENE = Scene()
