"""The static world a simulator puts the robot in: obstacles (world frame) and a floor."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .types import Obstacle


def yaw_rotation(yaw: float) -> np.ndarray:
    """The rotation matrix (3, 3) of a turn by ``yaw`` [rad] about the world z axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Scene:
    """Static obstacles (world frame) and whether there is a floor. Build it, then simulate it."""

    obstacles: list[Obstacle] = field(default_factory=list)
    floor: bool = True

    def add(self, obstacle: Obstacle) -> Obstacle:
        if any(o.name == obstacle.name for o in self.obstacles):
            raise ValueError(f"name: obstacle {obstacle.name!r} already in the scene")
        self.obstacles.append(obstacle)
        return obstacle

    def add_box(self, name: str, half_extents, position, yaw: float = 0.0) -> Obstacle:
        return self.add(Obstacle(name, "box", half_extents, position, yaw_rotation(yaw)))

    def add_cylinder(self, name: str, radius: float, half_height: float, position) -> Obstacle:
        return self.add(Obstacle(name, "cylinder", (radius, half_height), position))

    def add_wall(self, name: str, start, end, height: float, thickness: float = 0.1, bottom: float = 0.0) -> Obstacle:
        """A vertical wall between two floor points (x, y), from ``bottom`` up to ``bottom + height``."""
        start, end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
        d = end - start
        length = float(np.linalg.norm(d))
        if length <= 0:
            raise ValueError("end: wall start and end coincide")
        centre = 0.5 * (start + end)
        return self.add_box(name, (0.5 * length, 0.5 * thickness, 0.5 * height),
                            (centre[0], centre[1], bottom + 0.5 * height), float(np.arctan2(d[1], d[0])))
