"""Digit's collision set in ``recal.safety`` types: protected primitives and obstacles.

``protected_geometry`` wraps the Pinocchio model and its Coal primitives (plus held boxes on
the hand frames) as a :class:`recal.safety.ProtectedGeometry`; ``primitive_obstacles`` turns
scene obstacles into :class:`recal.safety.PrimitiveObstacles` in the base frame.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin

from recal.safety.geometry import ProtectedGeometry
from recal.safety.obstacles import PrimitiveObstacles

from .held_objects import SLOTS, HeldObjects
from .model import load_pinocchio
from .spec import SPEC
from .types import HELD_OBJECT_DIM, Obstacle

#: Protected names by body part.
ARM_GEOMETRY = tuple(c.name for c in SPEC.collisions if c.region in ("arms", "hands"))
UPPER_BODY_GEOMETRY = tuple(c.name for c in SPEC.collisions if c.region in ("torso", "hips", "arms", "hands"))
ALL_GEOMETRY = tuple(c.name for c in SPEC.collisions)


def held_rows(held: HeldObjects | np.ndarray) -> dict[str, np.ndarray]:
    """Active held-object rows (11,) by slot, from ``HeldObjects`` or its (3, 11) array."""
    arr = held.array() if isinstance(held, HeldObjects) else np.asarray(held, dtype=float)
    if arr.shape != (3, HELD_OBJECT_DIM):
        raise ValueError(f"held: expected shape (3, {HELD_OBJECT_DIM}), got {arr.shape}")
    return {slot: arr[k] for k, slot in enumerate(SLOTS) if arr[k, 10] > 0.5}


def attach_held(geometry: ProtectedGeometry, held: HeldObjects | np.ndarray, inflate: float = 0.0) -> None:
    """Attach the held boxes (grown by ``inflate`` [m]) to ``geometry`` as ``held_<slot>``."""
    from .model import quat_to_matrix

    for slot, row in held_rows(held).items():
        placement = pin.SE3(quat_to_matrix(row[3:7]), row[0:3])
        geometry.attach_box(f"held_{slot}", HeldObjects.hand_of(slot), row[7:10] + inflate, placement)


def protected_geometry(held: HeldObjects | np.ndarray | None = None, names: tuple[str, ...] = ALL_GEOMETRY,
                       model_and_geometry=None, held_inflation: float = 0.0) -> ProtectedGeometry:
    """The Digit primitives ``names`` plus the held boxes (grown by ``held_inflation`` [m]),
    ready for the safety filters."""
    model, geom = model_and_geometry or load_pinocchio()
    geometry = ProtectedGeometry(model, geom, list(names))
    if held is not None:
        attach_held(geometry, held, held_inflation)
    return geometry


def coal_shape(o: Obstacle):
    if o.kind == "box":
        return coal.Box(*(2.0 * o.size))
    if o.kind == "cylinder":
        return coal.Cylinder(o.size[0], 2.0 * o.size[1])
    if o.kind == "capsule":
        return coal.Capsule(o.size[0], 2.0 * o.size[1])
    return coal.Sphere(o.size[0])


def primitive_obstacles(obstacles: tuple[Obstacle, ...] | list[Obstacle]) -> PrimitiveObstacles:
    """Obstacles (already in the base frame) as Coal shapes for the safety filters."""
    shapes = [coal_shape(o) for o in obstacles]
    placements = [pin.SE3(o.rotation, o.position) for o in obstacles]
    return PrimitiveObstacles(shapes, placements, [o.name for o in obstacles])


class WorldObstacles:
    """Scene obstacles converted to Coal once, re-expressed in the base frame each step."""

    def __init__(self, obstacles: tuple[Obstacle, ...] | list[Obstacle]):
        self.source = tuple(obstacles)
        self.world = primitive_obstacles(self.source)

    def in_base(self, base_pose: np.ndarray) -> PrimitiveObstacles:
        """The obstacles seen from the pelvis at (x, y, z, yaw)."""
        x, y, z, yaw = base_pose
        c, s = np.cos(yaw), np.sin(yaw)
        r_bw = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        return self.world.transformed(r_bw, -r_bw @ np.array([x, y, z]))
